"""Speed/accuracy benchmark: error against an exact solution (or a converged fine run) vs wall
time, over dt, N, quadrature, memory model and dtype, on four scenes.

Scenes
------
- ``equal_blocks``: the paper's two equal blocks (L = 1, gap 0.2048), SwitchingForce(0.5, 1),
  T = 4 (past the adhesion release at 2t* = 2 and the lagrangian release at 3.26).
  Reference: ``jg.exact.two_blocks`` (exact for the discrete particles at every N).
- ``unequal_blocks``: lengths 0.55 / 0.45, same force, T = 3. No closed form (the merged
  block drifts, particles cross x = 0). Reference: a fine run (N_ref, dt_ref below).
- ``heterogeneous``: the paper's variable-ρ* scene, SwitchingForce(0.5, inf, x_switch=0.5),
  T = 0.8. Reference: ``jg.exact.heterogeneous`` (the continuum solution at each particle's
  label). Both memory models coincide here (checked once, see ``checks``).
- ``trap``: a smooth force, the harmonic trap f = −k(x − c) (k = 1, c = 0.1) through
  ``jg.FunctionForce``; dilute data ρ0 = 0.45 + 0.25 cos(πx) on [−1, 1] (ρ* = 1),
  u0 = −0.4 sin(πx); it congests progressively from the centre (0 → 32 → 77 → 100 % of the
  gaps closed at t = 0, 0.25, 0.5, 1.25). T = 1.5. Reference: a fine run. For a FunctionForce
  quadrature "exact" is the midpoint rule (checked once), and the memory models coincide
  (no block ever splits in a convex trap; checked once), so only adhesion × {left, midpoint}
  is swept.

Each scene has two sweeps: ``"dt"`` (N = n_dt fixed, dt halving) and ``"n"`` (dt = dt_n
fixed, N tripling; N doubling for the heterogeneous scene, whose reference is exact). Every
row is a (scene, sweep, memory, quadrature, dtype, n, dt) run. Grid: every quadrature of the
scene × float64 × each memory model; float32 for memory "adhesion" only, on the whole dt sweep
and on the n sweep of the scene's first ("best") quadrature. Lagrangian rows exist only for
the two-block scenes (elsewhere the models coincide, checked once).

How errors are compared across different N (the Eulerian comparison problem)
---------------------------------------------------------------------------
All errors are Lagrangian, at equal mass labels, so nothing is interpolated. Particles sit at
the midpoint quantiles of the mass, and N_ref / N is an odd integer k (N = 60·3^j), so coarse
particle i carries exactly the label of reference particle k·i + (k−1)/2 (checked at t = 0),
and the right edge of coarse cell i is the right edge of reference cell k(i+1) − 1 (where Γ
lives). In 1D, W1 between two measures is the L1 distance of their quantile functions, so

- ``err_X``  = max over save times (t > 0) and particles of |X_i − X_ref(label_i)|
  (the sup-norm distance of quantile functions at the particles' labels);
- ``err_W1`` = max over save times of Σ_i m_i |X_i − X_ref(label_i)|: W1 between the
  particles and the reference quantile function sampled at their labels (midpoint rule in
  the mass variable);
- ``err_Gamma`` = max |Γ_i − Γ_ref| at the matched right cell edges (only on the n sweep,
  float64, the scene's best quadrature: asking for Γ costs a separate, 4× longer compile;
  null elsewhere).

Why not W1 between the two particle (Dirac) measures, or ρ on a fixed x grid: the Dirac
W1 between N and N_ref particles has an O(1/N) floor (≈ M·width/4) whatever the scheme does,
and any reconstruction of ρ or of the quantile function between particles smears mass across
vacuum gaps by O(m·gap), again first order; both would hide the O(N⁻²) of the positions.

``err_X`` is against the scene's truth (exact, or the fine run at (N_ref, dt_ref)): it is the
total error used in the Pareto plot. ``err_X_dt`` (dt sweep only) is against a run at the SAME
N with a fine dt (exact/midpoint quadrature, float64): the pure time error, used for the order
in dt. The n sweep runs at dt_n = dt_ref, so its ``err_X`` is the space error (same dt) for the
fine-run scenes and for the exact scenes whenever the time error at dt_n is small.

Orders are least-squares slopes of log(err) against log(dt) (dt sweep, ``err_X_dt``) or
log(1/N) (n sweep, ``err_X``, ``err_W1``, ``err_Gamma``), over the points above the round-off
floor 20·eps·sqrt(steps)·max(1, max|X|); null when fewer than 3 points remain.

Timing: ``wall_s`` = median of 3 steady calls of ``jg.simulate(..., outputs=("X",))`` (1 call
when a call takes over 0.25 s), after a first call that compiles (``compile_s`` = first −
median). Positions only: that is what every error but err_Gamma needs, and U/Γ roughly
quadruple the compile time.
Float64 mode is turned on by this script (user code; the library never does).

JSON (benchmarks/results/speed_accuracy.json; ``speed_accuracy_quick.json`` with --quick)
---------------------------------------------------------------------------------------
{
  "schema_version": 1,
  "machine": {...}, "quick": bool, "x64": true,
  "scenes": {name: {"t_final", "save_at", "reference", "n_dt", "dts", "dt_n", "ns",
                    "time_reference"}},
  "rows": [{"scene": str, "sweep": "dt"|"n", "memory": "adhesion"|"lagrangian",
            "quadrature": "exact"|"left"|"midpoint", "dtype": "float64"|"float32",
            "n": int, "dt": float, "steps": int,
            "wall_s": float, "wall_s_min": float, "wall_s_max": float, "repeats": int,
            "compile_s": float,
            "err_X": float, "err_W1": float, "err_Gamma": float|null,
            "err_X_dt": float|null,     # dt sweep only: vs same-N fine-dt run
            "ref": str}],               # what err_X was measured against
  "orders": [{"scene", "sweep", "memory", "quadrature", "dtype",
              "metric": "err_X_dt"|"err_X"|"err_W1"|"err_Gamma",
              "order": float|null, "r2": float|null, "points": int, "note": str}],
  "checks": {...}
}

Usage: ``python benchmarks/bench_speed_accuracy.py [--quick]`` or
``jgranular bench speed_accuracy``. Also writes benchmarks/results/speed_accuracy.png.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # user code: float64 available (stated in output)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import describe, machine_info, wall_times, write_results  # noqa: E402

import jgranular as jg  # noqa: E402

SLOW_CALL_S = 0.25


# --------------------------------------------------------------------------------------------
# scenes


def _trap_fn(t, x, p):
    return -p["k"] * (x - p["c"])


TRAP_FORCE = jg.FunctionForce(_trap_fn, {"k": 1.0, "c": 0.1})


def _trap_scene(n, dtype):
    return jg.from_density(lambda x: 0.45 + 0.25 * np.cos(np.pi * x), (-1.0, 1.0), n,
                           u0=lambda x: -0.4 * np.sin(np.pi * x), dtype=dtype)


def scene_specs(quick):
    """Per scene: builder, force, horizon, sweeps, truth and time reference."""
    p2 = [2.0 ** -k for k in range(4, 10)]  # 0.0625 … 0.00195
    ns3 = [60, 180, 540, 1620]
    specs = {
        "equal_blocks": dict(
            build=lambda n, dt: jg.two_blocks(n, dtype=dt),
            force=jg.SwitchingForce(0.5, 1.0), t_final=4.0,
            save_at=[0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0],
            memories=("adhesion", "lagrangian"), quadratures=("exact", "left", "midpoint"),
            n_dt=540, dts=p2, dt_n=2.0 ** -9, ns=ns3,
            truth="exact", exact=lambda s, f, t, mem: jg.exact.two_blocks(s, f, t, memory=mem),
            time_ref="exact"),
        "unequal_blocks": dict(
            build=lambda n, dt: jg.two_blocks(n, lengths=(0.55, 0.45), dtype=dt),
            force=jg.SwitchingForce(0.5, 1.0), t_final=3.0,
            save_at=[0.5, 1.0, 1.5, 2.0, 2.5, 3.0],
            memories=("adhesion", "lagrangian"), quadratures=("exact", "left", "midpoint"),
            n_dt=540, dts=p2, dt_n=2.0 ** -11, ns=ns3,
            truth=dict(n=4860, dt=2.0 ** -11, quadrature="exact"),
            time_ref=dict(dt=2.0 ** -13, quadrature="exact")),
        "heterogeneous": dict(
            build=lambda n, dt: jg.heterogeneous(n, dtype=dt),
            force=jg.SwitchingForce(0.5, math.inf, x_switch=0.5), t_final=0.8,
            save_at=[0.1, 0.3, 0.5, 0.8],
            memories=("adhesion",), quadratures=("exact", "left", "midpoint"),
            n_dt=1000, dts=[0.1 * 2.0 ** -k for k in range(1, 7)], dt_n=0.1 * 2.0 ** -6,
            ns=[125, 250, 500, 1000, 2000],
            truth="exact", exact=lambda s, f, t, mem: jg.exact.heterogeneous(s, t),
            time_ref=dict(dt=0.1 * 2.0 ** -10, quadrature="exact")),
        "trap": dict(
            build=_trap_scene, force=TRAP_FORCE, t_final=1.5,
            save_at=[0.25, 0.5, 0.75, 1.0, 1.25, 1.5],
            memories=("adhesion",), quadratures=("left", "midpoint"),
            n_dt=540, dts=[2.0 ** -k for k in range(3, 9)], dt_n=2.0 ** -10, ns=ns3,
            truth=dict(n=4860, dt=2.0 ** -10, quadrature="midpoint"),
            time_ref=dict(dt=2.0 ** -12, quadrature="midpoint")),
    }
    if quick:
        for name, s in specs.items():
            s["dts"] = s["dts"][1:3]
            s["ns"] = s["ns"][:2]
            s["n_dt"] = s["ns"][1]
            s["quadratures"] = s["quadratures"][:1]
            s["memories"] = s["memories"][:1]
            if isinstance(s["truth"], dict):
                s["truth"] = dict(s["truth"], n=s["ns"][1] * 3, dt=2.0 ** -9)
                s["time_ref"] = dict(s["time_ref"], dt=2.0 ** -10)
                s["dt_n"] = 2.0 ** -9
            else:
                s["dt_n"] = s["dts"][-1]
            if name == "heterogeneous":
                s["time_ref"] = dict(s["time_ref"], dt=0.1 * 2.0 ** -6)
    return specs


# --------------------------------------------------------------------------------------------
# running and comparing


def n_steps(t_final, dt, save_at):
    save = np.concatenate([[0.0], save_at])
    return int(sum(max(1, math.ceil((b - a) / dt * (1 - 1e-12))) for a, b in
                   zip(save[:-1], save[1:])))


def run_timed(scene, force, spec, dt, memory, quadrature):
    def call():
        return jax.block_until_ready(jg.simulate(scene, force, spec["t_final"], dt,
                                                 save_at=spec["save_at"], memory=memory,
                                                 quadrature=quadrature, outputs=("X",)))

    (first,), _ = wall_times(call, 1)
    times, traj = wall_times(call, 1)
    if times[0] < SLOW_CALL_S:
        more, traj = wall_times(call, 2)
        times += more
    med = statistics.median(times)
    return traj, dict(wall_s=med, wall_s_min=min(times), wall_s_max=max(times),
                      repeats=len(times), compile_s=max(first - med, 0.0))


def as_np(traj):
    return {k: None if getattr(traj, k) is None else np.asarray(getattr(traj, k), np.float64)
            for k in ("t", "X", "Gamma")}


def label_match(ref, n, scene, ref_scene):
    """Indices of the reference particles (and right cell edges) carrying the labels of the
    n coarse particles; N_ref / n must be odd."""
    n_ref = ref["X"].shape[1]
    k = n_ref // n
    if k * n != n_ref or k % 2 == 0:
        raise ValueError(f"N_ref / N must be an odd integer, got {n_ref} / {n}")
    idx = k * np.arange(n) + (k - 1) // 2
    edge = k * (np.arange(n) + 1) - 1
    dX0 = np.max(np.abs(np.asarray(scene.X0, np.float64) - np.asarray(ref_scene.X0)[idx]))
    tol = 1e-10 if scene.dtype == jnp.float64 else 1e-6
    if dX0 > tol:
        raise AssertionError(f"labels do not match: max|X0 − X0_ref| = {dX0:.2e}")
    return idx, edge


def errors(traj, ref, m, idx=None, edge=None):
    X, Xr = traj["X"][1:], ref["X"][1:]
    if idx is not None:
        Xr = Xr[:, idx]
    dX = np.abs(X - Xr)
    return dict(err_X=float(dX.max()), err_W1=float(np.max(dX @ m)))


def gamma_error(traj, ref, idx=None, edge=None):
    G, Gr = traj["Gamma"][1:], ref["Gamma"][1:]
    if edge is not None:
        Gr = Gr[:, edge]
    return float(np.max(np.abs(G - Gr)))


def fit_order(xs, errs, eps_floors, invert):
    """Least-squares slope of log err vs log x over points above the floor."""
    pts = [(x, e) for x, e, f in zip(xs, errs, eps_floors) if e is not None and e > f]
    if len(pts) < 3:
        note = "all at round-off" if not pts else f"only {len(pts)} points above round-off"
        return None, None, len(pts), note
    lx = np.log([p[0] for p in pts])
    le = np.log([p[1] for p in pts])
    A = np.stack([lx, np.ones_like(lx)], axis=1)
    coef, *_ = np.linalg.lstsq(A, le, rcond=None)
    pred = A @ coef
    ss = np.sum((le - le.mean()) ** 2)
    r2 = float(1 - np.sum((le - pred) ** 2) / ss) if ss > 0 else 1.0
    slope = float(coef[0])
    return (-slope if invert else slope), r2, len(pts), ""


# --------------------------------------------------------------------------------------------


def run(quick):
    info = machine_info()
    specs = scene_specs(quick)
    print(f"bench_speed_accuracy{' --quick' if quick else ''}: this script enables "
          "jax_enable_x64 (float64 and float32 runs; the library never sets it)")
    print(describe(info))
    t_start = time.perf_counter()
    rows, checks, scenes_out = [], {}, {}
    dtypes = ("float64",) if quick else ("float64", "float32")
    for name, spec in specs.items():
        force = spec["force"]
        scene_cache = {}

        def scene_for(n, dtype, spec=spec, cache=scene_cache):
            if (n, dtype) not in cache:
                cache[(n, dtype)] = spec["build"](n, jnp.dtype(dtype))
            return cache[(n, dtype)]

        def sim(n, dt, memory, quadrature, dtype="float64", outputs=("X",), spec=spec,
                force=force):
            s = scene_for(n, dtype)
            tr = jg.simulate(s, force, spec["t_final"], dt, save_at=spec["save_at"],
                             memory=memory, quadrature=quadrature, outputs=outputs)
            return as_np(jax.block_until_ready(tr))

        # references, per memory model
        truths, time_refs = {}, {}
        for memory in spec["memories"]:
            if isinstance(spec["truth"], dict):
                tr = spec["truth"]
                truths[memory] = sim(tr["n"], tr["dt"], memory, tr["quadrature"],
                                     outputs=("X",) if quick else ("X", "Gamma"))
            if isinstance(spec["time_ref"], dict):
                tr = spec["time_ref"]
                time_refs[memory] = sim(spec["n_dt"], tr["dt"], memory, tr["quadrature"])
        truth_desc = ("exact" if spec["truth"] == "exact" else
                      "fine run n={n} dt={dt:g} quadrature={quadrature} float64".format(
                          **spec["truth"]))
        scenes_out[name] = {"t_final": spec["t_final"], "save_at": spec["save_at"],
                            "reference": truth_desc, "n_dt": spec["n_dt"], "dts": spec["dts"],
                            "dt_n": spec["dt_n"], "ns": spec["ns"],
                            "time_reference": ("exact" if spec["time_ref"] == "exact" else
                                               "same n, dt={dt:g}, quadrature={quadrature}, "
                                               "float64".format(**spec["time_ref"]))}

        points = [("dt", spec["n_dt"], dt) for dt in spec["dts"]]
        points += [("n", n, spec["dt_n"]) for n in spec["ns"]]
        best_q = spec["quadratures"][0]
        run_cache = {}
        for memory in spec["memories"]:
            for dtype in dtypes:
                if dtype == "float32" and memory != "adhesion":
                    continue
                for quadrature in spec["quadratures"]:
                    for sweep, n, dt in points:
                        if sweep == "n" and dtype == "float32" and quadrature != best_q:
                            continue  # float32: n sweep for the best quadrature only
                        # Γ (its own compile, untimed): n sweep, float64, best quadrature
                        with_gamma = (sweep == "n" and dtype == "float64" and not quick
                                      and quadrature == best_q and memory == "adhesion")
                        s = scene_for(n, dtype)
                        key = (n, dt, memory, quadrature, dtype)
                        if key not in run_cache:  # (n_dt, dt_n) is on both sweeps: run once
                            traj, timing = run_timed(s, force, spec, dt, memory, quadrature)
                            run_cache[key] = (as_np(traj), timing)
                        tj, timing = run_cache[key]
                        m = np.asarray(s.m, np.float64)
                        if spec["truth"] == "exact":
                            ref = as_np(spec["exact"](s, force, tj["t"], memory))
                            idx = edge = None
                        else:
                            ref = truths[memory]
                            ref_scene = scene_for(spec["truth"]["n"], "float64")
                            idx, edge = label_match(ref, n, s, ref_scene)
                        err = errors(tj, ref, m, idx, edge)
                        err["err_Gamma"] = None
                        if with_gamma:
                            tg = sim(n, dt, memory, quadrature, dtype, outputs=("X", "Gamma"))
                            err["err_Gamma"] = gamma_error(tg, ref, idx, edge)
                        err_dt = None
                        if sweep == "dt":
                            if spec["time_ref"] == "exact":
                                err_dt = err["err_X"]
                            else:
                                tref = time_refs[memory]
                                err_dt = float(np.max(np.abs(tj["X"][1:] - tref["X"][1:])))
                        steps = n_steps(spec["t_final"], dt, spec["save_at"])
                        rows.append(dict(scene=name, sweep=sweep, memory=memory,
                                         quadrature=quadrature, dtype=dtype, n=int(n),
                                         dt=float(dt), steps=steps, **timing, **err,
                                         err_X_dt=err_dt, ref=truth_desc,
                                         max_abs_X=float(np.max(np.abs(tj["X"])))))
        # one-off checks of the claims that let us skip parts of the grid
        if quick:
            pass
        elif name == "heterogeneous":
            n, dt = spec["n_dt"], spec["dts"][-1]
            a = sim(n, dt, "adhesion", "exact")
            b = sim(n, dt, "lagrangian", "exact")
            checks["heterogeneous_adhesion_vs_lagrangian_max_abs_X"] = float(
                np.max(np.abs(a["X"] - b["X"])))
        if name == "trap":
            n, dt = spec["n_dt"], spec["dts"][-1]
            a = sim(n, dt, "adhesion", "midpoint")
            b = sim(n, dt, "adhesion", "exact")
            c = sim(n, dt, "lagrangian", "midpoint")
            checks["trap_exact_vs_midpoint_max_abs_X"] = float(np.max(np.abs(a["X"] - b["X"])))
            checks["trap_adhesion_vs_lagrangian_max_abs_X"] = float(
                np.max(np.abs(a["X"] - c["X"])))
            s = scene_for(n, "float64")
            w = np.asarray(s.m)[:, None]
            gaps = np.diff(a["X"], axis=1)
            closed = gaps <= 0.5 * (w[1:, 0] + w[:-1, 0]) * (1 + 1e-9)
            checks["trap_fraction_of_gaps_closed_per_save_time"] = {
                f"{t:g}": float(v) for t, v in zip(a["t"], closed.mean(axis=1))}
        print(f"  {name}: done ({time.perf_counter() - t_start:.0f} s elapsed)", flush=True)

    orders = compute_orders(rows)
    total = time.perf_counter() - t_start
    res = {"schema_version": 1, "machine": info, "quick": quick, "x64": True,
           "total_wall_s": total, "scenes": scenes_out, "rows": rows, "orders": orders,
           "checks": checks}
    report(res)
    path = write_results("speed_accuracy", quick, res)
    png = path.with_suffix(".png")
    pareto_plot(rows, png, info)
    print(f"\nwrote {path} and {png} (total {total:.0f} s)")
    return res


def compute_orders(rows):
    groups = {}
    for r in rows:
        key = (r["scene"], r["sweep"], r["memory"], r["quadrature"], r["dtype"])
        groups.setdefault(key, []).append(r)
    out = []
    for (scene, sweep, memory, quadrature, dtype), rs in groups.items():
        eps = float(np.finfo(np.dtype(dtype)).eps)
        floors = [20 * eps * math.sqrt(r["steps"]) * max(1.0, r["max_abs_X"]) for r in rs]
        metrics = ("err_X_dt",) if sweep == "dt" else ("err_X", "err_W1", "err_Gamma")
        for metric in metrics:
            xs = [r["dt"] for r in rs] if sweep == "dt" else [r["n"] for r in rs]
            errs = [r[metric] for r in rs]
            if all(e is None for e in errs):
                continue
            order, r2, npts, note = fit_order(xs, errs, floors, invert=(sweep == "n"))
            out.append(dict(scene=scene, sweep=sweep, memory=memory, quadrature=quadrature,
                            dtype=dtype, metric=metric, order=order, r2=r2, points=npts,
                            note=note))
    return out


def _e(x):
    return "-" if x is None else f"{x:.2e}"


def report(res):
    print(f"\n{'scene':15s} {'sweep':5s} {'memory':10s} {'quad':8s} {'dtype':7s} {'n':>5s} "
          f"{'dt':>9s} {'steps':>6s} {'wall':>9s} {'err_X':>9s} {'err_W1':>9s} {'err_Γ':>9s} "
          f"{'err_X_dt':>9s}")
    for r in res["rows"]:
        w = r["wall_s"]
        wall = f"{w * 1e3:.2f}ms" if w < 1 else f"{w:.2f}s"
        print(f"{r['scene']:15s} {r['sweep']:5s} {r['memory']:10s} {r['quadrature']:8s} "
              f"{r['dtype']:7s} {r['n']:5d} {r['dt']:9.3g} {r['steps']:6d} {wall:>9s} "
              f"{_e(r['err_X']):>9s} {_e(r['err_W1']):>9s} {_e(r['err_Gamma']):>9s} "
              f"{_e(r['err_X_dt']):>9s}")
    print("\nobserved orders (least-squares slope on log-log; dt sweep: err_X_dt vs dt, "
          "n sweep: err vs 1/N; points above round-off only):")
    print(f"{'scene':15s} {'sweep':5s} {'memory':10s} {'quad':8s} {'dtype':7s} {'metric':10s} "
          f"{'order':>6s} {'r2':>5s} {'pts':>3s}")
    for o in res["orders"]:
        od = "-" if o["order"] is None else f"{o['order']:.2f}"
        r2 = "-" if o["r2"] is None else f"{o['r2']:.2f}"
        print(f"{o['scene']:15s} {o['sweep']:5s} {o['memory']:10s} {o['quadrature']:8s} "
              f"{o['dtype']:7s} {o['metric']:10s} {od:>6s} {r2:>5s} {o['points']:3d} {o['note']}")
    print("\nchecks:", json.dumps(res["checks"], indent=1))


def pareto_front(points):
    """Indices of the points not dominated in (wall, err), sorted by wall time."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def pareto_plot(rows, path, info):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    ncol = 2
    nrow = math.ceil(len(scenes) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(11, 4.2 * nrow), squeeze=False)
    markers = {"exact": "o", "left": "s", "midpoint": "^"}
    colors = {"float64": "tab:blue", "float32": "tab:orange"}
    floor = 1e-16
    for ax, scene in zip(axes.ravel(), scenes):
        rs = [r for r in rows if r["scene"] == scene and r["memory"] == "adhesion"]
        pts = [(r["wall_s"], max(r["err_X"], floor)) for r in rs]
        for q in markers:
            for d in colors:
                sel = [p for p, r in zip(pts, rs) if r["quadrature"] == q and r["dtype"] == d]
                if sel:
                    ax.scatter(*zip(*sel), marker=markers[q], s=28, facecolor="none",
                               edgecolor=colors[d], label=f"{q} / {d}")
        front = pareto_front(pts)
        fx = [pts[i][0] for i in front]
        fy = [pts[i][1] for i in front]
        ax.step(fx, fy, where="post", color="k", lw=1.2, alpha=0.7, label="Pareto front")
        for i in front:
            r = rs[i]
            ax.scatter([pts[i][0]], [pts[i][1]], marker=markers[r["quadrature"]], s=36,
                       color=colors[r["dtype"]])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time per simulate call [s] (median, after compile)")
        ax.set_ylabel("err_X (max |X − X_ref|)")
        ax.set_title(f"{scene} (memory = adhesion)\nref: {rs[0]['ref'] if rs else ''}",
                     fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(scenes):]:
        ax.axis("off")
    fig.suptitle(f"jgranular speed vs accuracy — {info['cpu_model']}, {info['os_cpu_count']} "
                 f"CPUs, jax {info['jax']} (filled: on the Pareto front; errors < 1e-16 "
                 f"drawn at 1e-16)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small sweeps, a smoke run (< 30 s)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    run(args.quick)


if __name__ == "__main__":
    main()
