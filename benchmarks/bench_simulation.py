"""Full-simulation benchmark: jgranular vs a numpy+scipy loop vs the paper's CVXOPT QP.

Scene: the paper's two equal blocks (N = 2000, gap 0.2048), SwitchingForce(α = 0.5, t* = 1),
dt = 1e-3, T = 3 (3000 steps), memory "adhesion", quadratures "left" and "exact", float64,
frames saved at the paper's figure times t = 0.64, 1, 1.5, 2, 3 (all implementations).

What is measured, all in the same run (ratios are between numbers of this run only):

1. jgranular ``simulate`` (one jit-compiled ``lax.scan``): compile time (first call minus a
   steady call) and run time (median of several calls, min–max spread).
2. A plain numpy loop of the same scheme (free flight, then ``scipy.optimize.
   isotonic_regression`` of Z − X̃ with weights m each step; U and Γ from the pools at the
   save times). Checked against jgranular: the max abs difference of X, U, U_free, Γ is
   printed (expected ~1e-12 or below).
3. The paper's method: one CVXOPT QP per step, ``cvxopt.solvers.qp`` with P = diag(m) (the
   mass-weighted objective ½ Σ m (X − Z)²) and the (N−1)×N sparse difference matrix G
   (docs/model.md §6, erratum 4: the paper's N×N G adds a false constraint). Only a few
   steps are solved (spread over the run, each fed the exact pre-projection state of the
   numpy loop); the total for all steps is EXTRAPOLATED from their median, and the output
   says so. The QP's position error against the exact (PAV) projection of the same Z, at
   CVXOPT's default tolerances, is reported.
4. Gradient of a trajectory loss L = Σ_{t ∈ {1.5, 2.5, 3}} Σ_i X_i(t)² w.r.t. the
   SwitchingForce leaves (α, t*, x_switch): ``jit(grad(L))`` vs ``jit(L)``, as a ratio, with
   the gradient checked against the closed form of docs/model.md §4 (quadrature "exact").
5. Ensembles at N = 200: ``jit(vmap(simulate))`` over B forces (α and t* varied) vs a
   Python loop of B calls of the (already compiled) single-run ``simulate``.

Targets (from the issue): jgranular ≤ 1.5× the numpy+scipy loop, ≥ 500× faster than CVXOPT,
gradient ≤ 4× forward.

This script is user code: it turns on JAX's float64 mode (``jax_enable_x64``) and says so.

Usage: ``python benchmarks/bench_simulation.py [--quick]`` or ``jgranular bench simulation``.
Writes ``benchmarks/results/simulation.json`` (``simulation_quick.json`` with --quick).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # user code: float64 benchmark (stated in output)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
from _common import describe, machine_info, write_results  # noqa: E402
from _common import wall_times as timed  # noqa: E402
from scipy.optimize import isotonic_regression  # noqa: E402

import jgranular as jg  # noqa: E402
from jgranular._simulate import time_grid  # noqa: E402

TARGETS = {"vs_numpy_max": 1.5, "vs_cvxopt_min": 500.0, "grad_over_forward_max": 4.0}


# --------------------------------------------------------------------------------------------
# machine and timing helpers


def block(x):
    return jax.block_until_ready(x)


def summary(times):
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
            "repeats": len(times)}


def fmt_s(x):
    if x is None:
        return "-"
    if x >= 1:
        return f"{x:.3g} s"
    if x >= 1e-3:
        return f"{x * 1e3:.3g} ms"
    return f"{x * 1e6:.3g} µs"


def spread(s):
    return f"{fmt_s(s['median_s'])} [{fmt_s(s['min_s'])}–{fmt_s(s['max_s'])}] ×{s['repeats']}"


# --------------------------------------------------------------------------------------------
# the same scheme in plain numpy + scipy


def step_plan(t_final, dt, save_at):
    """jgranular's own time grid (each interval between save times cut into ceil(length/dt)
    equal steps), so the numpy reference steps exactly the same times. Returns (save [T],
    starts [K], sizes [K], slot [K]); slot[j] = frame index the step ends on, or -1."""
    save, starts, sizes, slots = time_grid(t_final, dt, np.asarray(save_at, float))
    return save, starts, sizes, np.where(slots == len(save), -1, slots)


def compressed_map_np(m):
    gaps = 0.5 * (m[1:] + m[:-1])
    Xt = np.concatenate([[0.0], np.cumsum(gaps)])
    return Xt - 0.5 * Xt[-1]


def pools_by_contact(S, m):
    """Pool starts of an admissible configuration (t = 0): S = X − X̃ equal to round-off."""
    eps = np.finfo(float).eps
    scale = np.max(np.abs(S)) + np.sum(m)
    return np.concatenate([[True], np.diff(S) > 64 * eps * scale])


def velocity_and_gamma(U_free, m, starts):
    """Adhesion model: U = isotonic regression of U_free inside each congested pool;
    Γ = pool-restarted cumsum of m (U − U_free), 0 on single-particle pools."""
    U = U_free.copy()
    G = np.zeros_like(U_free)
    edges = np.concatenate([np.flatnonzero(starts), [U_free.size]])
    for a, b in zip(edges[:-1], edges[1:]):
        if b - a > 1:
            U[a:b] = isotonic_regression(U_free[a:b], weights=m[a:b]).x
            G[a:b] = np.cumsum(m[a:b] * (U[a:b] - U_free[a:b]))
    return U, G


def numpy_simulate(m, X0, U0, alpha, t_star, x_switch, t_final, dt, save_at, quadrature,
                   record_steps=()):
    """Plain numpy + scipy loop of the adhesion (catching-up) scheme.

    Returns (dict of frames t, X, U, U_free, Gamma, {step: Z − X̃ before its projection}).
    """
    save, t0s, hs, slots = step_plan(t_final, dt, save_at)
    Xt = compressed_map_np(m)
    S = X0 - Xt
    Uf = U0.copy()
    T = save.size
    out = {k: np.zeros((T, m.size)) for k in ("X", "U", "U_free", "Gamma")}
    starts0 = pools_by_contact(S, m)
    U, G = velocity_and_gamma(Uf, m, starts0)
    out["X"][0], out["U"][0], out["U_free"][0], out["Gamma"][0] = X0, U, Uf, G
    record = set(record_steps)
    recorded = {}
    for j in range(t0s.size):
        t0, h = t0s[j], hs[j]
        X = S + Xt
        a = alpha * np.where(X < x_switch, 1.0, -1.0)
        if quadrature == "exact":
            tau = min(max(t0 + h - t_star, 0.0), h)
            dU = a * (h - 2 * tau)
            Z = S + h * Uf + a * (0.5 * h * h - tau * tau)
        else:  # "left"
            f = a if t0 <= t_star else -a
            dU = h * f
            Z = S + h * Uf
        if j in record:
            recorded[j] = Z.copy()
        res = isotonic_regression(Z, weights=m)
        S = res.x
        Uf = Uf + dU
        k = slots[j]
        if k >= 0:
            starts = np.zeros(m.size, bool)
            starts[res.blocks[:-1]] = True
            U, G = velocity_and_gamma(Uf, m, starts)
            out["X"][k], out["U"][k], out["U_free"][k], out["Gamma"][k] = S + Xt, U, Uf, G
    out["t"] = save
    return out, recorded


# --------------------------------------------------------------------------------------------
# the paper's method: one CVXOPT QP per step


def cvxopt_projection_setup(m):
    import cvxopt

    n = m.size
    P = cvxopt.spdiag(cvxopt.matrix(m))
    rows = np.repeat(np.arange(n - 1), 2)
    cols = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1).ravel()
    vals = np.tile([1.0, -1.0], n - 1)  # X_i − X_{i+1} ≤ −(X̃_{i+1} − X̃_i)
    G = cvxopt.spmatrix(vals.tolist(), rows.tolist(), cols.tolist(), (n - 1, n))
    h = cvxopt.matrix(-np.diff(compressed_map_np(m)))
    return P, G, h


def cvxopt_project(P, G, h, m, Zpos):
    """Solve min ½ Σ m (X − Z)² s.t. G X ≤ h with CVXOPT at its default tolerances."""
    import cvxopt

    q = cvxopt.matrix(-m * Zpos)
    sol = cvxopt.solvers.qp(P, q, G, h)
    return np.asarray(sol["x"]).ravel(), sol


# --------------------------------------------------------------------------------------------


def run(quick):
    try:
        import cvxopt
    except ImportError:
        cvxopt = None
    info = machine_info(scipy=scipy, cvxopt=cvxopt)
    n = 200 if quick else 2000
    dt = 1e-2 if quick else 1e-3
    T = 3.0
    save_at = [0.64, 1.0, 1.5, 2.0, 3.0]
    repeats = 3 if quick else 7
    alpha, t_star = 0.5, 1.0
    scene = jg.two_blocks(n, dtype=jnp.float64)
    force = jg.SwitchingForce(alpha, t_star)
    m, X0, U0 = (np.asarray(a, float) for a in (scene.m, scene.X0, scene.U0))
    _, t0s, _, _ = step_plan(T, dt, save_at)
    steps = t0s.size
    res = {"machine": info, "quick": quick, "config": {
        "scene": "two_blocks equal (paper)", "n": n, "dt": dt, "t_final": T, "steps": steps,
        "save_at": save_at, "memory": "adhesion", "dtype": "float64", "alpha": alpha,
        "t_star": t_star, "repeats": repeats}, "targets": TARGETS}

    print(f"bench_simulation{' --quick' if quick else ''}: float64 (this script enables "
          "jax_enable_x64; the library never does)")
    print(f"{describe(info)} | scipy {info['scipy']} | cvxopt {info['cvxopt']}")
    print(f"scene: two equal blocks, N = {n}, dt = {dt}, T = {T} ({steps} steps), memory "
          f"adhesion, save_at = {save_at}\n")

    # ---- 1 + 2: jgranular vs numpy+scipy, both quadratures ---------------------------------
    n_cvx = 3 if quick else 12
    cvx_steps = np.unique(np.linspace(0, steps - 1, n_cvx).round().astype(int))
    quad_rows = {}
    recorded_Z = None
    for quadrature in ("left", "exact"):
        def jg_run(quadrature=quadrature):
            return jg.simulate(scene, force, T, dt, save_at=save_at, memory="adhesion",
                               quadrature=quadrature)

        t0 = time.perf_counter()
        traj = block(jg_run())
        first = time.perf_counter() - t0
        jg_times, traj = timed(jg_run, repeats)
        jg_s = summary(jg_times)
        compile_s = max(first - jg_s["median_s"], 0.0)

        np_times, ref = [], None
        for r in range(repeats):
            t0 = time.perf_counter()
            ref, rec = numpy_simulate(m, X0, U0, alpha, t_star, 0.0, T, dt, save_at, quadrature,
                                      record_steps=cvx_steps if (r == 0 and quadrature == "exact")
                                      else ())
            np_times.append(time.perf_counter() - t0)
            if rec:
                recorded_Z = rec
        np_s = summary(np_times)
        # U and Γ jump at the contact instant t1 = sqrt(g/α) (= 0.64, a save time): there the
        # pool is decided by a round-off tie, so they are compared on the other frames only
        t1 = jg.exact.contact_time(alpha, t_star, jg.exact.block_gap(scene))
        generic = np.abs(np.asarray(traj.t) - t1) > 1e-9
        diff = {k: float(np.max(np.abs(np.asarray(getattr(traj, k)) - ref[k])))
                for k in ("X", "U_free")}
        diff_at_t1 = {}
        for k in ("U", "Gamma"):
            d = np.abs(np.asarray(getattr(traj, k)) - ref[k])
            diff[k] = float(np.max(d[generic]))
            diff_at_t1[k] = float(np.max(d[~generic], initial=0.0))
        exact = jg.exact.two_blocks(scene, force, traj.t, memory="adhesion")
        err_exact = float(np.max(np.abs(np.asarray(traj.X) - exact.X)))
        quad_rows[quadrature] = {
            "jgranular_compile_s": compile_s, "jgranular_first_call_s": first,
            "jgranular_run": jg_s, "numpy_scipy_run": np_s,
            "ratio_jgranular_over_numpy": jg_s["median_s"] / np_s["median_s"],
            "jgranular_per_step_s": jg_s["median_s"] / steps,
            "numpy_per_step_s": np_s["median_s"] / steps,
            "max_abs_diff_jgranular_vs_numpy": diff,
            "U_Gamma_compared_at": "save times other than the contact instant t1",
            "t1": t1, "max_abs_diff_U_Gamma_at_t1": diff_at_t1,
            "max_abs_err_X_vs_exact": err_exact,
        }

    # save-every-step variant (default save_at=None), exact quadrature, for the cost of saving
    if not quick:
        def jg_all():
            return jg.simulate(scene, force, T, dt, quadrature="exact")

        t0 = time.perf_counter()
        block(jg_all())
        first_all = time.perf_counter() - t0
        all_s = summary(timed(jg_all, max(3, repeats // 2))[0])
        res["jgranular_save_every_step"] = {"run": all_s, "first_call_s": first_all,
                                            "frames": steps + 1}

    # ---- 3: CVXOPT QP per step (sampled, extrapolated) -------------------------------------
    import cvxopt

    cvxopt.solvers.options["show_progress"] = False
    P, G, h = cvxopt_projection_setup(m)
    Xt = compressed_map_np(m)
    qp_times, qp_err, qp_viol, qp_iters, qp_status = [], [], [], [], []
    for j in cvx_steps:
        Z = recorded_Z[j]  # S-space (Z − X̃) before projection at step j
        Zpos = Z + Xt
        t0 = time.perf_counter()
        Xqp, sol = cvxopt_project(P, G, h, m, Zpos)
        qp_times.append(time.perf_counter() - t0)
        Xpav = isotonic_regression(Z, weights=m).x + Xt
        qp_err.append(float(np.max(np.abs(Xqp - Xpav))))
        qp_viol.append(float(np.max(np.diff(Xt) - np.diff(Xqp))))
        qp_iters.append(int(sol["iterations"]))
        qp_status.append(sol["status"])
    qp_s = summary(qp_times)
    qp_total = qp_s["median_s"] * steps
    jg_exact = quad_rows["exact"]["jgranular_run"]["median_s"]
    pav_once = summary(timed(lambda: isotonic_regression(recorded_Z[cvx_steps[-1]], weights=m),
                             max(repeats, 20))[0])
    res["cvxopt"] = {
        "steps_timed": [int(j) for j in cvx_steps], "per_step": qp_s,
        "extrapolated_total_s": qp_total, "extrapolated": True,
        "ratio_cvxopt_over_jgranular_exact": qp_total / jg_exact,
        "max_abs_X_error_vs_exact_projection": max(qp_err),
        "per_step_X_error": qp_err, "max_constraint_violation": max(qp_viol),
        "iterations": qp_iters, "status": qp_status,
        "scipy_pav_same_projection": pav_once,
        "ratio_cvxopt_over_scipy_pav_per_projection": qp_s["median_s"] / pav_once["median_s"],
        "options": "cvxopt.solvers.qp defaults (abstol 1e-7, reltol 1e-6, feastol 1e-7), "
                   "P = spdiag(m), G sparse (N-1)xN",
    }

    # ---- 4: gradient vs forward -------------------------------------------------------------
    loss_times = [1.5, 2.5, 3.0]
    grad_rows = {}
    for quadrature in ("exact", "left"):
        def loss(f, quadrature=quadrature):
            tr = jg.simulate(scene, f, T, dt, save_at=loss_times, quadrature=quadrature,
                             outputs=("X",))
            return jnp.sum(tr.X[1:] ** 2)

        fwd = jax.jit(loss)
        grad = jax.jit(jax.grad(loss))
        t0 = time.perf_counter()
        block(fwd(force))
        fwd_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        g = block(grad(force))
        grad_first = time.perf_counter() - t0
        fwd_s = summary(timed(lambda fwd=fwd: fwd(force), repeats)[0])
        grad_s = summary(timed(lambda grad=grad: grad(force), repeats)[0])
        row = {"forward": fwd_s, "gradient": grad_s,
               "forward_compile_s": max(fwd_first - fwd_s["median_s"], 0.0),
               "gradient_compile_s": max(grad_first - grad_s["median_s"], 0.0),
               "ratio_gradient_over_forward": grad_s["median_s"] / fwd_s["median_s"],
               "grad": {"alpha": float(g.alpha), "t_star": float(g.t_star),
                        "x_switch": float(g.x_switch)}}
        if quadrature == "exact":
            # closed form (docs/model.md §4), stuck at 1.5;
            # at t > 2t*: X = X0 + σ(g/2 − α(t−2t*)²/2)
            ex = jg.exact.two_blocks(scene, force, loss_times)
            sig = np.where(X0 < 0, 1.0, -1.0)
            dA = dT = 0.0
            for k, t in enumerate(loss_times):
                if t > 2 * t_star:
                    dA += np.sum(2 * ex.X[k] * (-sig * (t - 2 * t_star) ** 2 / 2))
                    dT += np.sum(2 * ex.X[k] * (sig * 2 * alpha * (t - 2 * t_star)))
            row["grad_closed_form"] = {"alpha": float(dA), "t_star": float(dT), "x_switch": 0.0}
            row["grad_rel_err"] = {
                "alpha": abs(float(g.alpha) - dA) / abs(dA),
                "t_star": abs(float(g.t_star) - dT) / abs(dT),
            }
        grad_rows[quadrature] = row
    res["gradient"] = {"loss": "sum of X^2 at t = 1.5, 2.5, 3 (outputs=('X',))",
                       "wrt": "SwitchingForce leaves (alpha, t_star, x_switch)", **grad_rows}

    # ---- 5: vmapped ensembles --------------------------------------------------------------
    n_ens = 200
    dt_ens = 1e-2 if quick else 1e-3
    scene_e = jg.two_blocks(n_ens, dtype=jnp.float64)
    ens = {}
    for B in ((2, 4) if quick else (16, 64)):
        alphas = np.linspace(0.4, 0.6, B)
        tstars = np.linspace(0.9, 1.1, B)
        forces = jg.SwitchingForce(jnp.asarray(alphas), jnp.asarray(tstars), jnp.zeros(B))
        batched = jax.jit(jax.vmap(lambda f: jg.simulate(scene_e, f, T, dt_ens, save_at=save_at,
                                                         outputs=("X",)).X))
        singles = [jg.SwitchingForce(float(a), float(b)) for a, b in zip(alphas, tstars)]

        def loop(singles=singles):
            return [jg.simulate(scene_e, f, T, dt_ens, save_at=save_at, outputs=("X",)).X
                    for f in singles]

        t0 = time.perf_counter()
        Xb = block(batched(forces))
        vm_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        Xl = block(loop())
        loop_first = time.perf_counter() - t0
        r = max(2, repeats // 2)
        vm_s = summary(timed(lambda forces=forces, batched=batched: batched(forces), r)[0])
        lp_s = summary(timed(loop, r)[0])
        ens[str(B)] = {"vmap": vm_s, "loop": lp_s,
                       "vmap_compile_s": max(vm_first - vm_s["median_s"], 0.0),
                       "loop_first_call_s": loop_first,
                       "ratio_vmap_over_loop": vm_s["median_s"] / lp_s["median_s"],
                       "max_abs_diff": float(np.max(np.abs(np.asarray(Xb) - np.stack(Xl))))}
    res["ensembles"] = {"n": n_ens, "dt": dt_ens, "t_final": T, "quadrature": "exact",
                        "steps": int(step_plan(T, dt_ens, save_at)[1].size), **ens}
    res["quadratures"] = quad_rows
    report(res)
    path = write_results("simulation", quick, res)
    print(f"\nwrote {path}")
    return res


def report(res):
    c = res["config"]
    steps = c["steps"]
    print(f"{'implementation':44s} {'quadrature':9s} {'run: median [min–max] ×reps':34s} "
          f"{'per step':>9s} {'compile':>8s}")
    for q, row in res["quadratures"].items():
        print(f"{'jgranular simulate (jit, lax.scan)':44s} {q:9s} "
              f"{spread(row['jgranular_run']):34s} {fmt_s(row['jgranular_per_step_s']):>9s} "
              f"{fmt_s(row['jgranular_compile_s']):>8s}")
        print(f"{'numpy loop + scipy isotonic_regression':44s} {q:9s} "
              f"{spread(row['numpy_scipy_run']):34s} {fmt_s(row['numpy_per_step_s']):>9s} "
              f"{'-':>8s}")
    if "jgranular_save_every_step" in res:
        s = res["jgranular_save_every_step"]
        print(f"{'jgranular, save_at=None (every step saved)':44s} {'exact':9s} "
              f"{spread(s['run']):34s} {fmt_s(s['run']['median_s'] / steps):>9s}")
    cv = res["cvxopt"]
    extrap = (f"{fmt_s(cv['extrapolated_total_s'])} (= median of {len(cv['steps_timed'])} "
              f"steps × {steps})")
    print(f"{'CVXOPT qp per step (paper), EXTRAPOLATED':44s} {'exact':9s} {extrap:34s} "
          f"{fmt_s(cv['per_step']['median_s']):>9s}")
    print()
    print("checks:")
    for q, row in res["quadratures"].items():
        d = row["max_abs_diff_jgranular_vs_numpy"]
        print(f"  {q:5s}: max|jgranular − numpy| X {d['X']:.1e}, U {d['U']:.1e}, U_free "
              f"{d['U_free']:.1e}, Γ {d['Gamma']:.1e} (U, Γ off t1 = {row['t1']:.4g});  "
              f"max|X − exact| = {row['max_abs_err_X_vs_exact']:.1e}")
        a = row["max_abs_diff_U_Gamma_at_t1"]
        print(f"         at t1 itself (contact exactly at a save time, the pool is a round-off "
              f"tie): U {a['U']:.1e}, Γ {a['Gamma']:.1e}")
    print(f"  CVXOPT at default tolerances: max|X_qp − X_PAV| = "
          f"{cv['max_abs_X_error_vs_exact_projection']:.2e} over steps {cv['steps_timed']}, "
          f"max constraint violation {cv['max_constraint_violation']:.1e}, iterations "
          f"{min(cv['iterations'])}–{max(cv['iterations'])}")
    print(f"  CVXOPT per projection {fmt_s(cv['per_step']['median_s'])} vs scipy PAV "
          f"{fmt_s(cv['scipy_pav_same_projection']['median_s'])} "
          f"({cv['ratio_cvxopt_over_scipy_pav_per_projection']:.0f}×)")
    g = res["gradient"]
    print(f"\ngradient of L = {g['loss']} w.r.t. {g['wrt']}:")
    for q in ("exact", "left"):
        row = g[q]
        extra = ""
        if "grad_rel_err" in row:
            extra = (f"; vs closed form: rel err α {row['grad_rel_err']['alpha']:.1e}, "
                     f"t* {row['grad_rel_err']['t_star']:.1e}")
        print(f"  {q:5s}: forward {spread(row['forward'])}, grad {spread(row['gradient'])}, "
              f"ratio {row['ratio_gradient_over_forward']:.2f} (compile fwd "
              f"{fmt_s(row['forward_compile_s'])}, grad {fmt_s(row['gradient_compile_s'])}); "
              f"dL/dα = {row['grad']['alpha']:.4g}, dL/dt* = {row['grad']['t_star']:.4g}{extra}")
    e = res["ensembles"]
    print(f"\nensembles (N = {e['n']}, dt = {e['dt']}, {e['steps']} steps, exact quadrature):")
    for B, row in e.items():
        if not isinstance(row, dict):
            continue
        print(f"  B = {B:>3s}: jit(vmap(simulate)) {spread(row['vmap'])} (compile "
              f"{fmt_s(row['vmap_compile_s'])}) | loop of single runs {spread(row['loop'])} | "
              f"vmap/loop = {row['ratio_vmap_over_loop']:.2f} | max diff {row['max_abs_diff']:.1e}")
    print("\nagainst the targets (ratios of medians, same run):")
    for q, row in res["quadratures"].items():
        r = row["ratio_jgranular_over_numpy"]
        ok = "MET" if r <= TARGETS["vs_numpy_max"] else "MISSED"
        print(f"  jgranular / numpy+scipy ({q:5s}) = {r:.2f}×   (target ≤ "
              f"{TARGETS['vs_numpy_max']}×)  {ok}")
    r = cv["ratio_cvxopt_over_jgranular_exact"]
    ok = "MET" if r >= TARGETS["vs_cvxopt_min"] else "MISSED"
    print(f"  CVXOPT (extrapolated) / jgranular (exact) = {r:.0f}×   (target ≥ "
          f"{TARGETS['vs_cvxopt_min']:.0f}×)  {ok}")
    for q in ("exact", "left"):
        r = g[q]["ratio_gradient_over_forward"]
        ok = "MET" if r <= TARGETS["grad_over_forward_max"] else "MISSED"
        print(f"  gradient / forward ({q:5s}) = {r:.2f}×   (target ≤ "
              f"{TARGETS['grad_over_forward_max']}×)  {ok}")


# --------------------------------------------------------------------------------------------
# at scale: the same scene and steps in jgranular (float64 and float32) and in numpy + scipy


def compressed_map_rho(m, rho_max):
    """X̃ of ``jg.compressed_map`` for per-particle ρ* (numpy)."""
    width = m / rho_max
    Xt = np.concatenate([[0.0], np.cumsum(0.5 * (width[1:] + width[:-1]))])
    return Xt - 0.5 * Xt[-1]


def numpy_loop(m, rho_max, X0, U0, t0s, hs, force_step, keep_steps):
    """Adhesion scheme in numpy + scipy, ``force_step(t0, h, X, Uf) -> (dU, dZ)`` (numpy);
    returns the positions after each step in ``keep_steps`` (an index set)."""
    Xt = compressed_map_rho(m, rho_max)
    S, Uf, out = X0 - Xt, U0.copy(), []
    for j in range(t0s.size):
        dU, dZ = force_step(t0s[j], hs[j], S + Xt, Uf)
        S = isotonic_regression(S + hs[j] * Uf + dZ, weights=m).x
        Uf = Uf + dU
        if j in keep_steps:
            out.append(S + Xt)
    return np.stack(out)


def switching_np(alpha, t_star, x_switch):
    def step(t0, h, X, Uf):  # the "exact" quadrature of jg.SwitchingForce
        a = alpha * np.where(X < x_switch, 1.0, -1.0)
        tau = min(max(t0 + h - t_star, 0.0), h)
        return a * (h - 2 * tau), a * (0.5 * h * h - tau * tau)
    return step


def trap_np(k):
    def step(t0, h, X, Uf):  # jg.FunctionForce's "exact" quadrature: the midpoint rule
        f = -k * (X + 0.5 * h * Uf)
        return h * f, 0.5 * h * h * f
    return step


def scale_cases(quick):
    n_het = 10_000 if quick else 100_000
    n_tb = 200 if quick else 2000
    k = 1.0
    return [
        ("heterogeneous", f"jg.heterogeneous({n_het}), SwitchingForce(0.5, inf, x_switch=0.5)",
         lambda dt: jg.heterogeneous(n_het, dtype=dt),
         jg.SwitchingForce(0.5, jnp.inf, x_switch=0.5), switching_np(0.5, np.inf, 0.5),
         1e-2, 0.5, [0.5]),
        ("two_blocks", f"jg.two_blocks({n_tb}), SwitchingForce(0.5, 1.0)",
         lambda dt: jg.two_blocks(n_tb, dtype=dt), jg.SwitchingForce(0.5, 1.0),
         switching_np(0.5, 1.0, 0.0), 1e-3, 3.0, [0.64, 1.0, 1.5, 2.0, 3.0]),
        # dilute (ρ = 0.3 ρ*) in a harmonic trap: everything reaches x = 0 near t = π/2,
        # so the congested block at the centre grows from nothing to all particles
        ("harmonic_trap", f"jg.from_density(0.3 on [-1, 1], {n_het}), trap -{k}·x",
         lambda dt: jg.from_density(lambda x: 0.3 + 0 * x, (-1.0, 1.0), n_het, dtype=dt),
         jg.FunctionForce(lambda t, x, p: -p * x, k), trap_np(k), 1e-2, 2.0,
         [0.5, 1.0, 1.5, 2.0]),
    ]


def scale(quick):
    """jgranular (float64, float32) against the numpy + scipy loop on the same scenes, steps
    and save times, in interleaved rounds; ratios are medians of the per-round ratios."""
    info = machine_info(scipy=scipy)
    rounds = 3 if quick else 7
    rows = []
    print(f"bench_simulation scale{' --quick' if quick else ''}: {describe(info)}")
    print(f"{'scene':14s} {'N':>7s} {'steps':>6s} {'numpy+scipy':>12s} {'jg float64':>11s} "
          f"{'jg float32':>11s} {'f64/numpy':>10s} {'f32/f64':>8s} {'max|ΔX| f64':>12s} "
          f"{'max|ΔX| f32':>12s}")
    for name, desc, make, force, force_np, dt, T, save_at in scale_cases(quick):
        sc64, sc32 = make(jnp.float64), make(jnp.float32)
        save, t0s, hs, slots = step_plan(T, dt, save_at)
        keep = set(np.flatnonzero(slots >= 0).tolist())
        m, X0, U0 = (np.asarray(a, float) for a in (sc64.m, sc64.X0, sc64.U0))
        rho = np.broadcast_to(1.0 if sc64.rho_max is None else np.asarray(sc64.rho_max, float),
                              m.shape)

        def jg_run(scene):
            return jg.simulate(scene, force, T, dt, save_at=save_at, outputs=("X",)).X

        fns = {"numpy": lambda: numpy_loop(m, rho, X0, U0, t0s, hs, force_np, keep),
               "f64": lambda: jg_run(sc64), "f32": lambda: jg_run(sc32)}
        first = {}
        for k, f in fns.items():  # the first calls (jgranular's include compilation)
            t1 = time.perf_counter()
            block(f())
            first[k] = time.perf_counter() - t1
        X_np, X64, X32 = fns["numpy"](), np.asarray(fns["f64"]()), np.asarray(fns["f32"]())
        samples = {k: [] for k in fns}
        for r in range(rounds):
            order = list(fns)[r % 3:] + list(fns)[:r % 3]
            for k in order:
                t1 = time.perf_counter()
                block(fns[k]())
                samples[k].append(time.perf_counter() - t1)
        med = {k: statistics.median(v) for k, v in samples.items()}
        r64 = statistics.median(a / b for a, b in zip(samples["f64"], samples["numpy"]))
        r32 = statistics.median(a / b for a, b in zip(samples["f32"], samples["f64"]))
        d64 = float(np.max(np.abs(X64[1:] - X_np)))
        d32 = float(np.max(np.abs(X32[1:] - X_np)))
        row = {"scene": name, "description": desc, "n": int(m.size), "dt": dt, "t_final": T,
               "steps": int(t0s.size), "save_at": save_at, "quadrature": "exact",
               "outputs": ["X"], "rounds": rounds, "seconds": samples, "median_s": med,
               "ratio_f64_over_numpy": r64, "ratio_f32_over_f64": r32,
               "max_abs_dX_f64_vs_numpy": d64, "max_abs_dX_f32_vs_numpy": d32,
               "first_call_s": first}
        rows.append(row)
        print(f"{name:14s} {m.size:7d} {t0s.size:6d} {fmt_s(med['numpy']):>12s} "
              f"{fmt_s(med['f64']):>11s} {fmt_s(med['f32']):>11s} {r64:10.2f} {r32:8.2f} "
              f"{d64:12.1e} {d32:12.1e}")
    info["load_avg_1min_at_end"] = os.getloadavg()[0]
    path = write_results("simulation_scale", quick, {"machine": info, "rows": rows})
    print(f"wrote {path}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes, a smoke run (< 30 s)")
    p.add_argument("--only", choices=("paper", "scale"),
                   help="only the paper's scene (simulation.json) or only the runs at scale "
                        "(simulation_scale.json); both by default")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.only != "scale":
        run(args.quick)
    if args.only != "paper":
        scale(args.quick)


if __name__ == "__main__":
    main()
