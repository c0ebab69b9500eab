"""The paper's figures and a table of errors against the exact solutions (``jgranular reproduce``
is a thin caller of :func:`reproduce`, in :mod:`jgranular._commands`)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from ._io import atomic_write

TWO_BLOCK_TIMES = (0.64, 1.0, 1.5, 2.0, 3.0)
HETERO_TIMES = (0.1, 0.5, 0.8)
WALL_TIMES = (0.5, 1.0, 1.5, 2.5, 3.5)  # one particle at a wall: lands at 0.632, leaves ≥ 1
COLUMN_TIMES = (0.5, 1.0, 1.5, 2.0)  # jg.column(n_column) under gravity 1: landed by t = 1
Q0 = 0.1  # the wall particle's initial gap
ALPHA, T_STAR = 0.5, 1.0


def _errors(traj, ex, jumps=()):
    """Max-norm errors per saved time; U and Γ are skipped at jump times (only X is defined)."""
    rows = []
    for k, t in enumerate(np.asarray(traj.t)):
        row = {"t": float(t)}
        names = ("X", "U", "U_free", "Gamma")
        if getattr(traj, "wall_reaction", None) is not None:
            names += ("wall_reaction",)
        for name in names:
            if name != "X" and name != "U_free" and any(abs(t - j) < 1e-12 for j in jumps):
                row[name] = None
                continue
            diff = np.asarray(getattr(traj, name), np.float64)[k] - np.asarray(getattr(ex, name))[k]
            row[name] = float(np.max(np.abs(diff)))
        rows.append(row)
    return rows


def _save_png(fig, path):
    import matplotlib.pyplot as plt

    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110))
    plt.close(fig)


def reproduce(out="figures", *, n=2000, dt=1e-3, n_hetero=1000, quiet=False):
    """Write the paper's figures (two blocks, both memory models; heterogeneous scene) as PNG
    in ``out``, plus ``errors.json``; print a table of errors against the exact solutions.

    Runs in the dtype JAX gives (``jgranular reproduce`` turns float64 on first; the library
    never does).

    Args:
      out: output folder (created).
      n: particles in the two-block scene (≥ 2).
      dt: time step (finite, > 0).
      n_hetero: particles in the heterogeneous scene (≥ 1).
      quiet: print nothing.

    Returns:
      The report written to ``errors.json`` (a dict: n, dt, and per case the wall time and
      the max-norm errors of X, U, U_free and Γ at each saved time; U and Γ are None at the
      contact instant, where they jump).

    Raises:
      ValueError: n < 2, n_hetero < 1, or dt not finite and positive.
    """
    import matplotlib

    matplotlib.use("Agg")
    import jax.numpy as jnp

    import jgranular as jg
    from jgranular import plot as jplot

    if n < 2 or n_hetero < 1 or not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"reproduce needs n >= 2, n_hetero >= 1 and a finite dt > 0, got "
                         f"n = {n}, n_hetero = {n_hetero}, dt = {dt}")
    out = Path(out)
    say = (lambda *a: None) if quiet else print
    say(f"reproduce: {jnp.zeros(()).dtype}, n = {n}, dt = {dt}")
    report = {"n": n, "dt": dt, "alpha": ALPHA, "t_star": T_STAR, "cases": {}}
    scene = jg.two_blocks(n)
    force = jg.SwitchingForce(ALPHA, T_STAR)
    g = jg.exact.block_gap(scene)
    t1 = jg.exact.contact_time(ALPHA, T_STAR, g)
    table = []
    for memory in ("adhesion", "lagrangian"):
        start = time.perf_counter()
        traj = jg.simulate(scene, force, TWO_BLOCK_TIMES[-1], dt, save_at=TWO_BLOCK_TIMES,
                           memory=memory)
        traj.X.block_until_ready()
        wall = time.perf_counter() - start
        ex = jg.exact.two_blocks(scene, force, traj.t, memory=memory)
        rows = _errors(traj, ex, jumps=(t1,))
        release = jg.exact.release_time(ALPHA, T_STAR, g, memory)
        report["cases"][f"two_blocks_{memory}"] = {
            "wall_s_with_compile": wall, "release_time_exact": release, "errors": rows}
        table += [(f"two blocks, {memory}", r) for r in rows]
        fig = jplot.eulerian_panels(
            traj, scene, exact=ex, times=TWO_BLOCK_TIMES, xlim=(-1.45, 1.45),
            notes={t1: "= t1: U, Γ jump\n(exact: right limit)"},
            title=f"Two blocks, memory = {memory!r} (release at t = {release:.4g}); "
                  f"n = {n}, dt = {dt}, dashed: exact")
        _save_png(fig, out / f"two_blocks_{memory}.png")

    report["cases"]["four_models"] = _four_models(jg, out, min(n, 400), dt)
    say("four models on the two blocks at density 0.99: release "
        + ", ".join(f"{k} {v:.3g}" for k, v in report["cases"]["four_models"]["release"].items()))

    hscene = jg.heterogeneous(n_hetero)
    hforce = jg.SwitchingForce(ALPHA, jnp.inf, x_switch=0.5)
    start = time.perf_counter()
    traj = jg.simulate(hscene, hforce, HETERO_TIMES[-1], dt, save_at=HETERO_TIMES)
    traj.X.block_until_ready()
    wall = time.perf_counter() - start
    ex = jg.exact.heterogeneous(hscene, traj.t, alpha=ALPHA)
    rows = _errors(traj, ex)
    report["cases"]["heterogeneous"] = {"n": n_hetero, "wall_s_with_compile": wall,
                                        "errors": rows}
    table += [("heterogeneous", r) for r in rows]
    fig = jplot.eulerian_panels(
        traj, hscene, exact=ex, xlim=(-0.02, 1.02),
        title=f"Variable maximal density (ρ* dotted), n = {n_hetero}, dt = {dt}; dashed: "
              "exact congested zone [1/2 − t², 1/2 + t²]")
    _save_png(fig, out / "heterogeneous.png")

    table += _wall_cases(report, dt)

    text = json.dumps(report, indent=2)
    atomic_write(out / "errors.json", lambda fh: fh.write(text.encode()))
    say(_format_table(table))
    say("(U, Γ are not compared at t = t1, where they jump; heterogeneous errors are "
        "discretisation errors in 1/N.)")
    say(f"wrote {out}/two_blocks_adhesion.png, two_blocks_lagrangian.png, four_models.png, "
        "heterogeneous.png, errors.json (with the exact cases at a wall)")
    return report


def _wall_cases(report, dt, n_column=100):
    """The exact cases at a wall (errors only, no figure): one particle under the switching
    force in every memory model, and a column packing on a floor under gravity."""
    import jgranular as jg

    table = []
    scene = jg.Scene([1.0], [0.5 + Q0], [0.0], walls=(0.0, None))
    force = jg.SwitchingForce(ALPHA, T_STAR, x_switch=0.0)
    t1 = jg.exact.contact_time(ALPHA, T_STAR, 2 * Q0)
    for memory in ("adhesion", "lagrangian", "none"):
        traj = jg.simulate(scene, force, WALL_TIMES[-1], dt, save_at=WALL_TIMES, memory=memory)
        ex = jg.exact.wall_particle(scene, force, traj.t, memory=memory)
        rows = _errors(traj, ex, jumps=(t1,))
        report["cases"][f"wall_particle_{memory}"] = {
            "q0": Q0, "release_time_exact": jg.exact.release_time(ALPHA, T_STAR, 2 * Q0, memory),
            "errors": rows}
        table += [(f"wall particle, {memory}", r) for r in rows]
    col = jg.column(n_column)
    traj = jg.simulate(col, jg.gravity(1.0), COLUMN_TIMES[-1], dt, save_at=COLUMN_TIMES)
    ex = jg.exact.column(col, 1.0, traj.t)
    rows = _errors(traj, ex)
    report["cases"]["column_adhesion"] = {"n": n_column, "g": 1.0, "errors": rows}
    table += [("column on a floor", r) for r in rows]
    return table


FOUR_MODEL_EPS = (1e-2, 1e-4, 1e-6, 1e-9)


def _four_models(jg, out, n, dt):
    """The memory models side by side on the two blocks at density 0.99 (the lubrication
    family needs open gaps): particle paths per model and the central gap against t, with
    the release times t* (none), 2t* (adhesion), 2t* + sqrt(2t*² − g/α) (lagrangian), and
    the lubrication family converging to adhesion."""
    import matplotlib.pyplot as plt
    import numpy as np

    from ._models import MEMORIES

    scene, force = jg.two_blocks(n, density=0.99), jg.SwitchingForce(ALPHA, T_STAR)
    times = np.linspace(0.0, 4.0, 401)[1:]
    models = [m for m in ("none", "adhesion", "lagrangian") if m in MEMORIES]
    models += [jg.Lubrication(e) for e in FOUR_MODEL_EPS]
    w = np.asarray(scene.m) / 1.0  # ρ* = 1
    g = jg.exact.block_gap(scene)
    fig, axes = plt.subplots(1, len(models) - len(FOUR_MODEL_EPS) + 2, figsize=(18, 4.2))
    release, w1 = {}, {}
    runs = {}
    for mm in models:
        name = mm if isinstance(mm, str) else f"lubrication {mm.epsilon:g}"
        traj = jg.simulate(scene, force, 4.0, dt, save_at=times, memory=mm, outputs=("X",))
        X = np.asarray(traj.X)
        runs[name] = X
        gap = X[:, n // 2] - X[:, n // 2 - 1] - 0.5 * (w[n // 2] + w[n // 2 - 1])
        k = int(np.argmin(gap))
        after = np.nonzero(gap[k:] > 1e-6)[0]
        release[name] = float(traj.t[k + after[0]]) if after.size else float("inf")
        axes[-1].plot(traj.t, gap, label=f"{name} (release {release[name]:.3g})")
        if isinstance(mm, str) or mm.epsilon == FOUR_MODEL_EPS[-2]:
            ax = axes[len(release) - 1 if isinstance(mm, str) else -2]
            ax.plot(traj.t, X[:, :: max(1, n // 20)], "k", lw=0.6)
            ax.set(title=name, xlabel="t", ylabel="X")
    for name, X in runs.items():
        w1[name] = float(np.max(np.abs(X - runs["adhesion"]) @ np.asarray(scene.m)))
    axes[-1].set(xlabel="t", ylabel="central gap", ylim=(0, None),
                 title="central gap (density 0.99)")
    axes[-1].legend(fontsize=7)
    exact = {"none": T_STAR, "adhesion": 2 * T_STAR,
             "lagrangian": jg.exact.release_time(ALPHA, T_STAR, g, "lagrangian")}
    for name, t in exact.items():
        if name in release:
            axes[-1].axvline(t, color="0.6", ls=":", lw=0.8)
    fig.suptitle(f"Memory models on two blocks, n = {n}, dt = {dt}; lubrication paths at "
                 f"ε = {FOUR_MODEL_EPS[-2]:g}")
    _save_png(fig, out / "four_models.png")
    return {"n": n, "dt": dt, "density": 0.99, "release": release,
            "release_exact_density_1": {k: v for k, v in exact.items() if k in release},
            "w1_to_adhesion": w1}


def _format_table(table):
    def fmt(v):
        return "   jump  " if v is None else f"{v:9.2e}"

    lines = [f"{'case':26s} {'t':>6s} {'|X|':>9s} {'|U|':>9s} {'|U_free|':>9s} {'|Gamma|':>9s}"]
    for case, r in table:
        lines.append(f"{case:26s} {r['t']:6.3g} " + " ".join(
            fmt(r[k]) for k in ("X", "U", "U_free", "Gamma")))
    return "\n".join(lines)

