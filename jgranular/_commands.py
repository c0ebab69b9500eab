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

from ._io import (
    atomic_write,
    is_density_npz,
    load_density_npz,
    load_trajectory_npz,
    save_trajectory_npz,
)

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
    rho_max, and walls, wall_reaction for a scene with walls).

    ``--scene`` is a built-in scene or a FILE.npz of initial data read by
    :func:`jgranular._io.load_scene_npz`; ``--walls`` replaces the scene's walls;
    ``--gravity G`` replaces the switching force by a uniform −G (the column's default)."""
    if not str(args.out).endswith(".npz"):
        raise UsageError(f"jgranular simulate: --out must name a .npz file, got {args.out!r}")
    if args.x64:
        _enable_x64()
    import jgranular as jg

    from ._io import load_scene_npz
    from ._reproduce import T_STAR

    kind = args.scene
    memory = _memory_arg(jg, args)
    density = getattr(args, "density", None)
    if density is not None and kind != "two-blocks":
        raise UsageError("jgranular simulate: --density only goes with --scene two-blocks")
    if kind == "two-blocks":
        if density is None:
            density = 0.99 if args.memory == "lubrication" else 1.0
        scene = jg.two_blocks(args.n if args.n is not None else 2000, density=density)
        defaults = (3.0, T_STAR, 0.0)
    elif kind == "heterogeneous":
        scene = jg.heterogeneous(args.n if args.n is not None else 1000)
        defaults = (0.8, math.inf, 0.5)
    elif kind == "column":
        scene = jg.column(args.n if args.n is not None else 100)
        defaults = (2.0, T_STAR, 0.0)
    else:
        if args.n is not None:
            raise UsageError("jgranular simulate: --n does not apply to --scene FILE.npz "
                             "(the file sets the particles)")
        scene = load_scene_npz(kind)
        defaults = (3.0, T_STAR, 0.0)
    if args.walls is not None:
        try:
            scene = scene.replace(walls=args.walls)
        except (TypeError, ValueError) as e:
            raise ValueError(f"--walls {args.walls}: {e}") from None
    t_final = args.t_final if args.t_final is not None else defaults[0]
    gravity = args.gravity if args.gravity is not None else (1.0 if kind == "column" else None)
    if gravity is not None:
        force = jg.gravity(gravity)
    else:
        t_star = args.t_star if args.t_star is not None else defaults[1]
        x_switch = args.x_switch if args.x_switch is not None else defaults[2]
        force = jg.SwitchingForce(args.alpha, t_star, x_switch=x_switch)
    traj = jg.simulate(scene, force, t_final, args.dt, save_at=args.save_at,
                       memory=memory, quadrature=args.quadrature)
    save_trajectory_npz(args.out, traj, scene)
    print(f"wrote {args.out}: {len(traj.t)} frames of {scene.n} particles")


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

    Two kinds of file. A trajectory (written by ``jgranular simulate``) is read by
    :func:`jgranular._io.load_trajectory_npz` (the one reader: real floating-point arrays
    only; the scene's U0 is the stored U0, else U_free[0] when t[0] = 0, else 0); the
    observations are the positions X at the saved times t > 0 of the particles
    ``--particles`` (all by default). A density file (keys t, edges, rho, m, X0, and
    optionally U0, rho_max, sigma: :func:`jgranular._io.load_density_npz`) is fitted through
    the Wasserstein-2 distance of ``jgranular.Density`` with ``jgranular.fit_model``.
    """
    import jgranular as jg

    if len(args.init) != 2:
        raise UsageError(f"jgranular fit: --init needs two numbers alpha,t_star, got {args.init}")
    if is_density_npz(args.observed):
        if args.particles is not None:
            raise UsageError("jgranular fit: --particles does not apply to a density file "
                             "(a density has no labels)")
        t_obs, density, scene = load_density_npz(args.observed)
        particles, kind = None, "density"

        def model(p, scene=scene):
            return scene, jg.SwitchingForce(p[0], p[1], args.x_switch)

        general = jg.fit_model(model, tuple(args.init), t_obs, density, dt=args.dt,
                               memory=args.memory, method=args.method, positive=True)
        values = dict(zip(_FIT_PARAMS, general.params, strict=True))
        errors = dict(zip(_FIT_PARAMS, general.stderr, strict=True))
        res, n_obs = general, density.count(scene.n)
    else:
        traj, scene, _ = load_trajectory_npz(args.observed)
        particles = _parse_particles(args.particles, scene.n)
        keep = traj.t > 0
        X = traj.X[keep] if particles is None else traj.X[keep][:, particles]
        force = jg.SwitchingForce(args.init[0], args.init[1], args.x_switch)
        res = jg.fit(scene, force, traj.t[keep], X, particles=particles, dt=args.dt,
                     memory=args.memory, method=args.method)
        values = {name: getattr(res.force, name) for name in _FIT_PARAMS}
        errors = {name: getattr(res.stderr, name) for name in _FIT_PARAMS}
        n_obs, kind = int(X.size), "positions"

    estimates = {name: {"value": _finite_or_none(values[name]),
                        "stderr": _finite_or_none(errors[name])} for name in _FIT_PARAMS}
    for name in estimates:
        print(f"{name:8s} = {float(values[name]):.6g} +/- {float(errors[name]):.2g}")
    what = "W2^2 / sigma^2 per particle" if kind == "density" else "mean squared residual"
    status = "converged" if res.converged else "NOT converged"
    print(f"loss ({what}) {float(res.loss):.3e}, {res.n_iter} iterations, {status}")
    if args.out is not None:
        payload = {
            "observed": str(args.observed), "observations": kind, "method": args.method,
            "memory": args.memory, "dt": args.dt, "init": list(args.init),
            "x_switch": args.x_switch, "particles": particles, "n_obs": n_obs,
            "estimates": estimates, "loss": _finite_or_none(res.loss), "n_iter": res.n_iter,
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

