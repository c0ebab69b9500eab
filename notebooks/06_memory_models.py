# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 06 · Memory models: the lubrication family and its ε → 0 limit
#
# The paper's granular system remembers contacts through an adhesion potential Γ. Its
# neighbour, the suspension with singular lubrication (eq. `suspension`, Lefebvre-Lepot &
# Maury), has none: across each gap q acts the force ε q̇/q, and once integrated in time
# m (U − U_free) = ΔG with G = ε ln(q/q(0)). The paper calls the convergence of this system to
# the granular one as ε → 0 an open problem, and it has two memory readings to converge to:
# `"adhesion"` (release at 2t*) and `"lagrangian"` (release at 3.26 on the paper's blocks).
#
# `memory=jg.Lubrication(eps)` solves the ε-system with an implicit step in G that becomes the
# adhesion step as ε → 0 at fixed dt. Here we measure:
#
# 1. one particle against a wall: the error to Maury's limit against ε/m, and to a stiff ODE
#    solver where it copes;
# 2. the paper's two blocks at density 0.99: release time and W1 distance to both readings;
# 3. the cost of a step against ε.

# %%
import math
import os
import time

import jax
import matplotlib.pyplot as plt
import numpy as np

import jgranular as jg

jax.config.update("jax_enable_x64", True)

SCALE = os.environ.get("JGRANULAR_NOTEBOOK_SCALE", "default")  # "small": CI-sized runs
if SCALE not in ("default", "small"):
    raise ValueError(f"JGRANULAR_NOTEBOOK_SCALE must be 'default' or 'small', got {SCALE!r}")
SMALL = SCALE == "small"
EPS_WALL = [1.0, 1e-2, 1e-4, 1e-6, 1e-8] if SMALL else [1.0, 0.3, 0.1, 3e-2, 1e-2, 3e-3,
                                                        1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8]
EPS_BLOCKS = [1e-1, 1e-3, 1e-6, 1e-9, 1e-12] if SMALL else [10.0**-k for k in range(13)]
N = 60 if SMALL else 200
print(f"scale = {SCALE}: N = {N}")

# %% [markdown]
# ## 1. One particle at a wall
#
# Maury's gluey particle: a particle of mass m at rest at gap q0 = 0.05 from a wall, pushed
# towards it with acceleration α = 0.2 until t* = 1 and pulled away after. The limit ε → 0
# (the adhesion model) hits the wall at sqrt(2q0/α), sticks until 2t* and then flies off.
# The wall is a real one, `jg.Scene(..., walls=(0.0, None))`: the particle occupies
# [X − w/2, X + w/2] with w = m/ρ* = 1, so its gap to the floor is q = X − 1/2. The
# lubrication force acts across that gap like across any other.

# %%
ALPHA, T_STAR, Q0 = 0.2, 1.0, 0.05
wall_scene = jg.Scene([1.0], [0.5 + Q0], [0.0], walls=(0.0, None))  # left edge at q0
wall_force = jg.SwitchingForce(ALPHA, T_STAR, x_switch=-10.0)  # −α (towards the floor) until t*


def gap(eps, dt=1e-3):
    memory = "adhesion" if eps == 0 else jg.Lubrication(eps)
    traj = jg.simulate(wall_scene, wall_force, 3.0, dt, memory=memory)
    return np.asarray(traj.t), np.asarray(traj.X)[:, 0] - 0.5  # X − w/2 − wall


def maury(t):
    q = np.where(t < math.sqrt(2 * Q0 / ALPHA), Q0 - ALPHA * t**2 / 2, 0.0)
    return np.where(t > 2 * T_STAR, ALPHA * (t - 2 * T_STAR) ** 2 / 2, q)


try:  # an independent stiff solver for m q̈ = m f − ε q̇/q, in y = ln q (scipy, optional)
    from scipy.integrate import solve_ivp
except ImportError:
    solve_ivp = None


def radau(eps, t):
    if solve_ivp is None:
        return None
    y0, out, y = math.log(Q0), np.full_like(t, Q0), [math.log(Q0)]

    def rhs(s, y):
        uf = -ALPHA * s if s <= T_STAR else ALPHA * (s - 2 * T_STAR)
        return [math.exp(-y[0]) * (uf - eps * (y[0] - y0))]

    for a, b in ((0.0, T_STAR), (T_STAR, t[-1])):
        sel = (t > a) & (t <= b)
        pts = t[sel] if t[sel][-1] == b else np.append(t[sel], b)
        sol = solve_ivp(rhs, (a, b), y, method="Radau", rtol=1e-10, atol=1e-12, t_eval=pts)
        if sol.status != 0:
            return None
        out[sel], y = np.exp(sol.y[0][: sel.sum()]), [sol.y[0][-1]]
    return out


rows = []
fig, ax = plt.subplots(1, 2, figsize=(11, 4))
for eps in EPS_WALL:
    t, q = gap(eps)
    ref = radau(eps, t)
    rows.append((eps, np.max(np.abs(q - maury(t))),
                 None if ref is None else np.max(np.abs(q - ref))))
    if eps in (1.0, 1e-2, 1e-4, 1e-8):
        ax[0].plot(t, q, label=f"ε/m = {eps:g}")
ax[0].plot(t, maury(t), "k--", label="Maury's limit (adhesion)")
ax[0].set(xlabel="t", ylabel="gap q", title="one particle at a wall")
ax[0].legend()
e = np.array([r[0] for r in rows])
ax[1].loglog(e, [r[1] for r in rows], "o-", label="to Maury's limit")
ode = [(r[0], r[2]) for r in rows if r[2] is not None]
ax[1].loglog(*zip(*ode, strict=True), "s-", label="to Radau (where it copes)")
ax[1].set(xlabel="ε/m", ylabel="max |q − reference|", title="dt = 1e-3")
ax[1].legend()
plt.tight_layout()
for eps, em, eo in rows:
    print(f"ε/m = {eps:7.0e}: to Maury {em:.2e}, to Radau " +
          ("(Radau fails)" if eo is None else f"{eo:.2e}"))
err = np.array([r[1] for r in rows])
t0, q_adh = gap(0)  # the ε = 0 step (memory="adhesion"): its own error is the floor at this dt
floor = np.max(np.abs(q_adh - maury(t0)))
ax[1].axhline(floor, color="k", ls=":", label="floor: the adhesion step at this dt")
ax[1].legend()
sel = (e <= 1e-2) & (err > 10 * floor)  # ε, not dt, sets the error (above 1e-2 it saturates)
if sel.sum() >= 2:
    slope = np.polyfit(np.log(e[sel]), np.log(err[sel]), 1)[0]
    print(f"floor (adhesion at dt = 1e-3) {floor:.1e}; rate for ε/m ≤ 1e-2 with error > 10× "
          f"the floor ({sel.sum()} points): {slope:.2f}")

# %% [markdown]
# Radau follows the ε-system down to ε/m ≈ 1e-2 and fails below (the gap falls under what it
# can step through). jgranular agrees with it to a few 1e-5 where both run, and its gap
# approaches Maury's limit about linearly in ε/m (the printed rate), all the way to
# ε/m = 1e-8: the floor, the ε = 0 step's own error at this dt, is at round-off, because the
# adhesion step at a wall is exact for this force (`quadrature="exact"`, a grid containing t*
# and 2t*). The error is the ε-system's distance to its limit, not the scheme's.

# %% [markdown]
# ## 2. The two blocks at density 0.99: which memory does the limit select?

# %%
scene, force = jg.two_blocks(N, density=0.99), jg.SwitchingForce(0.5, 1.0)
runs = {mm: jg.simulate(scene, force, 4.0, 1e-2, memory=mm) for mm in ("adhesion",
                                                                     "lagrangian")}
w = float(scene.m[0])  # ρ* = 1: widths = masses


def release(traj):
    X = np.asarray(traj.X)
    g = X[:, N // 2] - X[:, N // 2 - 1] - w
    k = int(np.argmin(g))
    after = np.nonzero(g[k:] > 1e-6)[0]
    return float(traj.t[k + after[0]]) if after.size else math.inf


def w1(a, b):
    return float(np.max(np.abs(np.asarray(a.X) - np.asarray(b.X)) @ np.asarray(scene.m)))


table = []
for eps in EPS_BLOCKS:
    tr = jg.simulate(scene, force, 4.0, 1e-2, memory=jg.Lubrication(eps))
    table.append((eps, release(tr), w1(tr, runs["adhesion"]), w1(tr, runs["lagrangian"])))
print(f"release: adhesion {release(runs['adhesion']):.3f}, lagrangian "
      f"{release(runs['lagrangian']):.3f}")
for eps, rel, wa, wl in table:
    print(f"ε = {eps:7.0e}: release {rel:6.3f}, W1 to adhesion {wa:.2e}, to lagrangian {wl:.2e}")
fig, ax = plt.subplots(1, 2, figsize=(11, 4))
E = [r[0] for r in table]
ax[0].semilogx(E, [r[1] for r in table], "o-", label="lubrication")
ax[0].axhline(release(runs["adhesion"]), color="C1", ls="--", label="adhesion")
ax[0].axhline(release(runs["lagrangian"]), color="C2", ls=":", label="lagrangian")
ax[0].set(xlabel="ε", ylabel="release time", title="central gap > 1e-6")
ax[0].legend()
ax[1].loglog(E, [r[2] for r in table], "o-", label="to adhesion")
ax[1].loglog(E, [r[3] for r in table], "s-", label="to lagrangian")
ax[1].set(xlabel="ε", ylabel="max_t W1", title="distance to the two readings")
ax[1].legend()
plt.tight_layout()

# %% [markdown]
# **Numerical evidence on the open question.** As ε → 0 the release time tends to the
# adhesion model's 2t* and the W1 distance to the adhesion run falls about linearly in ε
# (to 1e-10 at ε = 1e-12), while the distance to the lagrangian run stays O(1): the
# vanishing-lubrication limit of these computations selects the **adhesion** (incremental)
# reading of the memory, as Maury proved for one particle. This is evidence at fixed dt and
# N, not a proof: the scheme is built so that its ε = 0 step *is* the adhesion step.

# %% [markdown]
# ## 3. Cost per step against ε

# %%
cost_scene = jg.two_blocks(200 if SMALL else 2000, density=0.99)


def timed(memory, repeats=3):
    fn = lambda: jg.simulate(cost_scene, force, 4.0, 1e-2, memory=memory, save_at=[4.0]).X  # noqa: E731
    jax.block_until_ready(fn())
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return np.median(out) / 400


base = timed("adhesion")
for eps in (1.0, 1e-6, 1e-12):
    print(f"ε = {eps:7.0e}: {1e6 * timed(jg.Lubrication(eps)):8.1f} µs/step, "
          f"{timed(jg.Lubrication(eps)) / base:.1f}× the adhesion step ({1e6 * base:.1f} µs)")

# %% [markdown]
# The lubrication step is about one tridiagonal Newton solve (1.0–1.6 a step on average
# here, from a cubic prediction in time; up to ~20 at contacts and releases for small ε,
# where it starts again from the ε = 0 solution, one projection);
# `benchmarks/bench_memory_models.py` times it interleaved with the adhesion step and
# records the load of the shared machine.
