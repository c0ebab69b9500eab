"""The commands behind ``jgranular reproduce | simulate | fit | bench``.

Imports run one way: :mod:`jgranular._cli` (argument parsing, exit codes) calls this module,
which calls the library. No library module imports this module or :mod:`jgranular._cli`; the
library raises ``ValueError``/``TypeError`` and the command line turns them into exit code 2.
Each command takes the ``argparse.Namespace`` that :func:`jgranular._cli.build_parser` makes.
This is the only place that turns on JAX's float64 mode (``jgranular reproduce`` and
``jgranular simulate --x64``): the library never does.
"""

from __future__ import annotations

import json
import math
import runpy
import sys
from pathlib import Path

from ._io import atomic_write, load_trajectory_npz, save_trajectory_npz

__all__ = ["UsageError", "reproduce", "simulate_to_file", "cli_fit", "bench"]


class UsageError(Exception):
    """A bad argument or input file: reported as one line, exit code 2."""


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def reproduce(args):
    """``jgranular reproduce``: the paper's figures, ``errors.json`` and a table, in float64."""
    from ._reproduce import reproduce as run

    _enable_x64()
    print("jgranular reproduce: float64 (x64 enabled by this command)")
    run(args.out, n=args.n, dt=args.dt, n_hetero=args.n_hetero)


def simulate_to_file(args):
    """``jgranular simulate ... --out FILE.npz``: one scene, written by
    :func:`jgranular._io.save_trajectory_npz` (keys t, X, U, U_free, Gamma, m, X0, U0,
    rho_max)."""
    if not str(args.out).endswith(".npz"):
        raise UsageError(f"jgranular simulate: --out must name a .npz file, got {args.out!r}")
    if args.x64:
        _enable_x64()
    import jgranular as jg

    from ._reproduce import T_STAR

    two = args.scene == "two-blocks"
    n = args.n if args.n is not None else (2000 if two else 1000)
    t_final = args.t_final if args.t_final is not None else (3.0 if two else 0.8)
    t_star = args.t_star if args.t_star is not None else (T_STAR if two else math.inf)
    memory = _memory_arg(jg, args)
    density = getattr(args, "density", None)
    if density is None:
        density = 0.99 if args.memory == "lubrication" else 1.0
    scene = jg.two_blocks(n, density=density) if two else jg.heterogeneous(n)
    force = jg.SwitchingForce(args.alpha, t_star, x_switch=0.0 if two else 0.5)
    traj = jg.simulate(scene, force, t_final, args.dt, save_at=args.save_at,
                       memory=memory, quadrature=args.quadrature)
    save_trajectory_npz(args.out, traj, scene)
    print(f"wrote {args.out}: {len(traj.t)} frames of {n} particles")


def _memory_arg(jg, args):
    """The memory model of ``--memory`` (``--epsilon`` for lubrication)."""
    eps = getattr(args, "epsilon", None)
    if args.memory == "lubrication":
        if eps is None:
            raise UsageError("jgranular simulate: --memory lubrication needs --epsilon EPS")
        try:
            return jg.Lubrication(eps)
        except ValueError as err:
            raise UsageError(f"jgranular simulate: --epsilon: {err}") from None
    if eps is not None:
        raise UsageError("jgranular simulate: --epsilon only goes with --memory lubrication")
    return args.memory


def _parse_particles(text, n):
    """``--particles 0,5,9`` -> [0, 5, 9] (None when not given), each index in [0, n)."""
    if text is None:
        return None
    try:
        particles = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"jgranular fit: --particles must be comma-separated integers, "
                         f"got {text!r}") from None
    bad = [i for i in particles if not 0 <= i < n]
    if not particles or bad:
        raise UsageError(f"jgranular fit: --particles must be indices in [0, {n}), got {text!r}")
    return particles


def _finite_or_none(x):
    """A float for JSON: NaN and inf become None (JSON has no literal for them)."""
    x = float(x)
    return x if math.isfinite(x) else None


_FIT_PARAMS = ("alpha", "t_star")


def cli_fit(args):
    """``jgranular fit OBSERVED.npz``: print the estimates and standard errors; JSON to --out.

    The file is read by :func:`jgranular._io.load_trajectory_npz` (the one reader: real
    floating-point arrays only; the scene's U0 is the stored U0, else U_free[0] when
    t[0] = 0, else 0). The observations are the positions X at the saved times t > 0 of the
    particles ``--particles`` (all by default).
    """
    import jgranular as jg

    if len(args.init) != 2:
        raise UsageError(f"jgranular fit: --init needs two numbers alpha,t_star, got {args.init}")
    traj, scene, _ = load_trajectory_npz(args.observed)
    particles = _parse_particles(args.particles, scene.n)
    keep = traj.t > 0
    X = traj.X[keep] if particles is None else traj.X[keep][:, particles]
    force = jg.SwitchingForce(args.init[0], args.init[1], args.x_switch)
    res = jg.fit(scene, force, traj.t[keep], X, particles=particles, dt=args.dt,
                 memory=args.memory, method=args.method)

    estimates = {name: {"value": _finite_or_none(getattr(res.force, name)),
                        "stderr": _finite_or_none(getattr(res.stderr, name))}
                 for name in _FIT_PARAMS}
    for name, e in estimates.items():
        print(f"{name:8s} = {e['value']:.6g} +/- {getattr(res.stderr, name):.2g}")
    status = "converged" if res.converged else "NOT converged"
    print(f"loss (mean squared residual) {float(res.loss):.3e}, {res.n_iter} iterations, {status}")
    if args.out is not None:
        payload = {
            "observed": str(args.observed), "method": args.method, "memory": args.memory,
            "dt": args.dt, "init": list(args.init), "x_switch": args.x_switch,
            "particles": particles, "n_obs": int(X.size), "estimates": estimates,
            "loss": _finite_or_none(res.loss), "n_iter": res.n_iter,
            "converged": res.converged,
        }
        atomic_write(args.out, lambda fh: fh.write(json.dumps(payload, indent=2).encode()))


def _benchmarks_folder():
    """``benchmarks/`` of the current folder, else of the source checkout this package is in."""
    candidates = [Path.cwd() / "benchmarks", Path(__file__).resolve().parents[1] / "benchmarks"]
    return next((c for c in candidates if c.is_dir()), None)


def bench(args):
    """``jgranular bench [NAME|all] [--quick]``: run ``benchmarks/bench_NAME.py`` as a script."""
    folder = _benchmarks_folder()
    if folder is None:
        raise UsageError("jgranular bench: no benchmarks/ folder (run it from a source checkout)")
    names = sorted(p.stem[len("bench_"):] for p in folder.glob("bench_*.py"))
    chosen = names if args.name == "all" else [args.name]
    for name in chosen:
        if name not in names:
            raise UsageError(f"jgranular bench: unknown benchmark {name!r}; have {names}")
    sys.path.insert(0, str(folder))  # the scripts import their shared helpers (_common.py)
    for name in chosen:
        sys.argv = [f"bench_{name}.py"] + (["--quick"] if args.quick else [])
        runpy.run_path(str(folder / f"bench_{name}.py"), run_name="__main__")

