"""The ε → 0 study of ``memory=jg.Lubrication(ε)`` (issue 10 §4): accuracy against a stiff
ODE solver and against the adhesion limit, the two-block release, and the cost per step.

1. One particle at a wall, m q̈ = m f − ε q̇/q, f = −α until t*, +α after (α = 0.2, t* = 1,
   q0 = 0.05, at rest, dt = 1e-3, T = 3): ``jg.Scene([m], [w/2 + q0], [0], walls=(0, None))``,
   the particle's left edge X − w/2 (w = m/ρ* = 1) at gap q0 from the floor. Errors (max
   over the grid of the gap): to Maury's limit (contact at sqrt(2q0/α), stuck until 2t*, the
   adhesion solution) and to scipy's Radau for y = ln q (rtol 1e-10) where Radau succeeds.
   The floor is the error of ``memory="adhesion"`` (the ε = 0 step) to Maury's limit on the
   same grid; the rate is fitted on the ε/m ≤ 1e-2 (above it the error saturates at q0) whose
   error exceeds 10× that floor (where ε, not dt, sets the error).
2. Two blocks at density 0.99 (N = 200, SwitchingForce(0.5, 1), dt = 1e-2, T = 4): release
   time (first save time after the closest approach where the central gap exceeds 1e-6) and
   the W1 distance max_t Σ m |X − X_ref| to the adhesion and the lagrangian runs.
3. Cost: wall time per step at N = 2000 (same scene and force, 400 steps) against ε, and the
   adhesion step, timed interleaved in one run (medians and minima of ``repeats``), and the
   mean Newton iterations per step (``jgranular._lubrication.newton_iterations``, the same
   step).

    PYTHONPATH=$PWD python3 benchmarks/bench_memory_models.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from _common import describe, machine_info, write_results  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import jgranular as jg  # noqa: E402
from jgranular._lubrication import newton_iterations  # noqa: E402  (a diagnostic)

ALPHA, T_STAR, Q0 = 0.2, 1.0, 0.05
WALL_FORCE = jg.SwitchingForce(ALPHA, T_STAR, x_switch=-10.0)  # −α at x ≥ −10 until t*


def wall_scene(m=1.0):
    """One particle of width w = m/ρ* = 1 (ρ* = m), its left edge at gap q0 from a floor."""
    return jg.Scene([m], [0.5 + Q0], [0.0], rho_max=[m], walls=(0.0, None))


def wall_gap(eps, dt=1e-3, T=3.0, m=1.0):
    """(t, the gap from the positions X − w/2 − wall, log10 of the carried gap
    q0·e^{G/ε}, which positions cannot resolve; None at ε = 0)."""
    memory = "adhesion" if eps == 0 else jg.Lubrication(eps)
    traj = jg.simulate(wall_scene(m), WALL_FORCE, T, dt, memory=memory,
                       outputs=("X",) if eps == 0 else ("X", "Gamma"))
    log10_gap = None if eps == 0 else (
        math.log10(Q0) + np.asarray(traj.wall_reaction)[:, 0] / (eps * math.log(10)))
    return np.asarray(traj.t), np.asarray(traj.X)[:, 0] - 0.5, log10_gap


def maury_gap(t):
    q = np.where(t < math.sqrt(2 * Q0 / ALPHA), Q0 - ALPHA * t**2 / 2, 0.0)
    return np.where(t > 2 * T_STAR, ALPHA * (t - 2 * T_STAR) ** 2 / 2, q)


def ode_gap(eps_over_m, t_eval):
    """Radau for y = ln q: ẏ = e^{−y}(u_free(t) − (ε/m)(y − ln q0)); None where it fails."""
    y0 = math.log(Q0)

    def rhs(t, y):
        uf = -ALPHA * t if t <= T_STAR else ALPHA * (t - 2 * T_STAR)
        return [math.exp(-y[0]) * (uf - eps_over_m * (y[0] - y0))]

    out, y = np.empty_like(t_eval), [y0]
    out[0] = Q0
    for a, b in ((0.0, T_STAR), (T_STAR, t_eval[-1])):
        sel = (t_eval > a) & (t_eval <= b)
        pts = t_eval[sel]
        sol = solve_ivp(rhs, (a, b), y, method="Radau", rtol=1e-10, atol=1e-12,
                        t_eval=pts if pts[-1] == b else np.append(pts, b))
        if sol.status != 0:
            return None
        out[sel] = np.exp(sol.y[0][: sel.sum()])
        y = [sol.y[0][-1]]
    return out


def release_time(traj, n):
    X = np.asarray(traj.X)
    w = np.asarray(traj.X[0, 1] - traj.X[0, 0]) / 0.99  # the widths (density 0.99, ρ* = 1)
    gap = X[:, n // 2] - X[:, n // 2 - 1] - w
    k = int(np.argmin(gap))
    after = np.nonzero(gap[k:] > 1e-6)[0]
    return float(traj.t[k + after[0]]) if after.size else math.inf


def w1(a, b, m):
    return float(np.max(np.abs(np.asarray(a.X) - np.asarray(b.X)) @ np.asarray(m)))


def rate(eps, err):
    """Least-squares slope of log err against log ε."""
    return float(np.polyfit(np.log(eps), np.log(err), 1)[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smoke run: fewer ε, small N")
    args = ap.parse_args()
    info = machine_info()
    print(describe(info))

    # 1. one particle at a wall
    eps_wall = ([1.0, 1e-2, 1e-4, 1e-6, 1e-8] if args.quick else
                [1.0, 0.3, 0.1, 3e-2, 1e-2, 3e-3, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8])
    wall = []
    print("\n1. one particle at a wall (dt = 1e-3): max |gap − reference|")
    print(f"{'eps/m':>8} {'to Maury':>10} {'to Radau':>10}")
    for eps in eps_wall:
        t, q, log10_gap = wall_gap(eps)
        ode = ode_gap(eps, t)
        row = {"eps_over_m": eps, "err_maury": float(np.max(np.abs(q - maury_gap(t)))),
               "err_ode": None if ode is None else float(np.max(np.abs(q - ode))),
               "min_gap_log10": float(np.min(log10_gap))}
        wall.append(row)
        ode_s = "  (fails)" if ode is None else f"{row['err_ode']:10.2e}"
        print(f"{eps:8.0e} {row['err_maury']:10.2e} {ode_s}")
    # the floor: the ε = 0 step's own error at this dt; the rate on the points 10× above it
    t, q, _ = wall_gap(0)
    floor = float(np.max(np.abs(q - maury_gap(t))))
    print(f"{'adhesion':>8} {floor:10.2e}   (the floor: the eps = 0 step at this dt)")
    small = [r for r in wall if r["eps_over_m"] <= 1e-2 and r["err_maury"] > 10 * floor]
    wall_rate = rate([r["eps_over_m"] for r in small], [r["err_maury"] for r in small])
    print(f"rate of the error to Maury's limit for 1e-2 >= eps/m (error > 10 x the floor "
          f"{floor:.2e}, {len(small)} points): {wall_rate:.2f}")

    # 2. two blocks at density 0.99
    n = 60 if args.quick else 200
    scene, force = jg.two_blocks(n, density=0.99), jg.SwitchingForce(0.5, 1.0)
    ref = {mm: jg.simulate(scene, force, 4.0, 1e-2, memory=mm) for mm in ("adhesion",
                                                                        "lagrangian")}
    eps_blocks = ([1e-1, 1e-3, 1e-6, 1e-9, 1e-12] if args.quick else
                  [1.0, 1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11,
                   1e-12])
    blocks = {"release_adhesion": release_time(ref["adhesion"], n),
              "release_lagrangian": release_time(ref["lagrangian"], n), "rows": []}
    print(f"\n2. two blocks, density 0.99, N = {n}, dt = 1e-2: release (gap > 1e-6) and W1 "
          f"= max_t Σ m|X − X_ref|; adhesion releases at {blocks['release_adhesion']:.3f}, "
          f"lagrangian at {blocks['release_lagrangian']:.3f}")
    print(f"{'eps':>8} {'release':>8} {'W1 adh':>10} {'W1 lag':>10}")
    for eps in eps_blocks:
        traj = jg.simulate(scene, force, 4.0, 1e-2, memory=jg.Lubrication(eps))
        row = {"eps": eps, "release": release_time(traj, n),
               "w1_adhesion": w1(traj, ref["adhesion"], scene.m),
               "w1_lagrangian": w1(traj, ref["lagrangian"], scene.m)}
        blocks["rows"].append(row)
        print(f"{eps:8.0e} {row['release']:8.3f} {row['w1_adhesion']:10.2e} "
              f"{row['w1_lagrangian']:10.2e}")
    small = [r for r in blocks["rows"] if r["eps"] <= 1e-4]
    blocks["w1_rate"] = rate([r["eps"] for r in small], [r["w1_adhesion"] for r in small])
    print(f"rate of W1 to the adhesion run for eps <= 1e-4: {blocks['w1_rate']:.2f}")

    # 3. cost per step, interleaved
    N = 400 if args.quick else 2000
    repeats = 3 if args.quick else 7
    scene = jg.two_blocks(N, density=0.99)
    eps_cost = [1.0, 1e-3, 1e-6, 1e-9, 1e-12]
    models = [("adhesion", "adhesion")] + [(f"lubrication {e:g}", jg.Lubrication(e))
                                           for e in eps_cost]
    steps = 400

    def run(mm):
        return jg.simulate(scene, force, 4.0, 1e-2, memory=mm, save_at=[4.0]).X

    for _, mm in models:  # compile
        jax.block_until_ready(run(mm))
    times = {name: [] for name, _ in models}
    for _ in range(repeats):
        for name, mm in models:
            t0 = time.perf_counter()
            jax.block_until_ready(run(mm))
            times[name].append(time.perf_counter() - t0)
    base = statistics.median(times["adhesion"])
    base_min = min(times["adhesion"])
    cost = []
    print(f"\n3. cost per step, N = {N}, {steps} steps, {repeats} interleaved runs: median "
          f"(min); Newton iterations per step")
    print(f"{'model':>20} {'us/step':>9} {'x adhesion':>11} {'x (min)':>8} {'newton':>7}")
    for (name, _), eps in zip(models, [None] + eps_cost, strict=True):
        med, low = statistics.median(times[name]), min(times[name])
        newton = None if eps is None else float(np.mean(
            newton_iterations(scene, force, 4.0, 1e-2, eps)))
        cost.append({"model": name, "us_per_step": 1e6 * med / steps, "ratio": med / base,
                     "ratio_min": low / base_min, "newton_mean": newton})
        print(f"{name:>20} {1e6 * med / steps:9.1f} {med / base:11.2f} {low / base_min:8.2f} "
              + ("" if newton is None else f"{newton:7.2f}"))

    path = write_results("memory_models", args.quick, {
        "machine": info, "wall": {"rows": wall, "rate_above_floor": wall_rate, "floor": floor,
                                  "alpha": ALPHA, "t_star": T_STAR, "q0": Q0, "dt": 1e-3},
        "two_blocks": dict(blocks, n=n, dt=1e-2), "cost": {"n": N, "steps": steps,
                                                           "rows": cost}})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
