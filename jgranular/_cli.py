"""Command line: ``jgranular reproduce | simulate | fit | bench``.

Bad arguments exit with code 2 and one line on stderr (no traceback): argparse errors,
:class:`UsageError`, and the ValueError/TypeError the library raises on bad input (it
validates before tracing, so these are input errors), and OSError (a missing or unwritable
file). Anything else is a bug and keeps its traceback; set JGRANULAR_TRACEBACK=1 to see
the traceback of the input errors too.
"""

from __future__ import annotations

import argparse
import os
import sys

from . import _cache, _commands
from ._commands import UsageError as UsageError
from ._io import atomic_write as atomic_write  # kept importable from here (older callers)

# the function of jgranular._commands that runs each command (looked up when called)
_RUNS = {"reproduce": "reproduce", "simulate": "simulate_to_file", "fit": "cli_fit",
         "bench": "bench"}


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(f"{self.prog}: {message}")


def _floats(text):
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers like 1,1.5, got {text!r}") from None


SCENES = ("two-blocks", "heterogeneous", "column")


def _scene(text):
    if text in SCENES or text.endswith(".npz"):
        return text
    raise argparse.ArgumentTypeError(
        f"expected one of {', '.join(SCENES)} or a FILE.npz of initial data, got {text!r}")


def _walls(text):
    parts = [v.strip() for v in text.split(",")]
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(
            f"expected LEFT,RIGHT (either may be 'none'), got {text!r}")
    try:
        return tuple(None if v.lower() == "none" else float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected LEFT,RIGHT as numbers or 'none', got {text!r}") from None


def build_parser():
    p = _Parser(prog="jgranular", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("reproduce", help="write the paper's figures, errors.json and a table")
    r.add_argument("--out", default="figures", help="output folder (default: figures)")
    r.add_argument("--n", type=int, default=2000, help="particles in the two-block scene")
    r.add_argument("--dt", type=float, default=1e-3, help="time step (default 1e-3)")
    r.add_argument("--n-hetero", type=int, default=1000, help="particles, heterogeneous scene")

    s = sub.add_parser("simulate", help="run one scene and save the trajectory as .npz")
    s.add_argument("--scene", type=_scene, default="two-blocks",
                   help="two-blocks, heterogeneous, column (at rest above a floor, under "
                        "gravity) or FILE.npz: your own initial data with keys m, X0, U0 and "
                        "optionally rho_max and walls [2] (-inf / inf: no wall on that side)")
    s.add_argument("--n", type=int, default=None, help="particles (2000 / 1000 / 100)")
    s.add_argument("--dt", type=float, default=1e-3)
    s.add_argument("--t-final", type=float, default=None, help="(3.0 / 0.8 / 2.0 / 3.0)")
    s.add_argument("--save-at", type=_floats, default=None, help="e.g. 1,1.5,2,3")
    s.add_argument("--memory", choices=["adhesion", "lagrangian", "none", "lubrication"],
                   default="adhesion")
    s.add_argument("--epsilon", type=float, default=None,
                   help="lubrication ε (with --memory lubrication)")
    s.add_argument("--density", type=float, default=None,
                   help="two-blocks initial density (1; 0.99 with --memory lubrication)")
    s.add_argument("--walls", type=_walls, default=None,
                   help="LEFT,RIGHT wall positions, either may be 'none' (column: 0,none)")
    s.add_argument("--gravity", type=float, default=None,
                   help="a uniform force -G instead of the switching force (column: 1.0)")
    s.add_argument("--quadrature", choices=["exact", "left", "midpoint"], default="exact")
    s.add_argument("--alpha", type=float, default=0.5)
    s.add_argument("--t-star", type=float, default=None, help="(1.0 / inf)")
    s.add_argument("--x-switch", type=float, default=None,
                   help="the switching force's switch point (0 / 0.5)")
    s.add_argument("--x64", action="store_true", help="run in float64")
    s.add_argument("--out", required=True, help="output FILE.npz")

    f = sub.add_parser("fit", help="fit alpha and t* to an observed trajectory or density (.npz)")
    f.add_argument("observed", help="OBSERVED.npz: a trajectory with keys t, X, m, X0 (as "
                   "written by simulate), or density histograms with keys t [T], edges "
                   "[B+1], rho [T, B] (mass per bin / width), m, X0 [n], optional U0, "
                   "rho_max, sigma (fitted through the Wasserstein-2 distance)")
    f.add_argument("--particles", default=None, help="comma-separated particle indices")
    f.add_argument("--init", type=_floats, default=[0.3, 0.7], help="initial alpha,t_star")
    f.add_argument("--dt", type=float, default=0.01)
    f.add_argument("--memory", choices=["adhesion", "lagrangian"], default="adhesion")
    f.add_argument("--x-switch", type=float, default=0.0,
                   help="the force's switch point (held fixed, default 0)")
    f.add_argument("--method", default="gauss-newton",
                   help="gauss-newton, levenberg-marquardt, lbfgs or adam")
    f.add_argument("--out", default=None, help="write the estimates as JSON here")

    b = sub.add_parser("bench", help="run the benchmarks (from a source checkout)")
    b.add_argument("name", nargs="?", default="all", help="projection, simulation, ... or all")
    b.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    return p


def main(argv=None):
    """Run ``jgranular ARGS`` (``argv``: the arguments, default ``sys.argv[1:]``).

    Returns:
      The exit code: 0, 2 for an input error (one line on stderr), 130 on Ctrl-C.

    Example:
      >>> from jgranular._cli import main
      >>> main(["simulate", "--out", "run.txt"])
      2
    """
    parser = build_parser()
    args = None
    try:
        args = parser.parse_args(argv)
        if args.command != "bench":  # benchmarks time compilation: no cache for them
            _cache.enable_compilation_cache()
        getattr(_commands, _RUNS[args.command])(args)
    except UsageError as e:
        print(_one_line(str(e)), file=sys.stderr)
        return 2
    except (ValueError, TypeError, OSError) as e:
        if os.environ.get("JGRANULAR_TRACEBACK"):
            raise
        prog = f"jgranular {args.command}" if args is not None else "jgranular"
        print(_one_line(f"{prog}: error: {e}"), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jgranular: interrupted", file=sys.stderr)
        return 130
    return 0


def _one_line(text):
    return " ".join(str(text).split())

