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
# # 02 · A maximal density that varies in space
#
# Sand is not equally packable everywhere: here the maximal density ρ* depends on the
# material, ρ*₀(x) = 1 + 0.2(1 − cos 2π(x − ½)) — loosest in the middle (ρ* = 1) and densest
# at the ends (ρ* = 1.4). ρ* is a property of the grains, so it moves with them: each particle
# carries its own ρ*.
#
# The paper's second test starts at 80 % of the local maximum everywhere, ρ₀ = 0.8 ρ*₀ on
# [0, 1], and pushes everything towards x = ½ with f = ±½. Because ρ₀/ρ*₀ is the same constant
# everywhere, the answer is remarkably clean: a congested zone (ρ = ρ*, at rest, γ < 0) grows
# from the middle as **[½ − t², ½ + t²]** until the whole mass is packed on [0.1, 0.9] at
# t = √0.4 ≈ 0.632; outside it the grains fly in rigidly at u = ±t/2.
#
# We check this picture, then measure how fast the discrete solution converges as the number
# of particles N grows.

# %%
import os
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jgranular as jg
import jgranular.plot as jplot

# Float64 so that the convergence study below is not cut off at float32's 1e-7. (The library
# follows the dtype of its input and never changes this setting; a notebook may.)
jax.config.update("jax_enable_x64", True)

SCALE = os.environ.get("JGRANULAR_NOTEBOOK_SCALE", "default")  # "small": CI-sized runs
if SCALE not in ("default", "small"):
    raise ValueError(f"JGRANULAR_NOTEBOOK_SCALE must be 'default' or 'small', got {SCALE!r}")
SMALL = SCALE == "small"
N = 400 if SMALL else 1000  # the paper: N = 1000
DT = 1e-2 if SMALL else 1e-3
N_SWEEP = (100, 200, 400) if SMALL else (250, 500, 1000, 2000, 4000)
print(f"scale = {SCALE}: N = {N}, dt = {DT}, convergence over N = {N_SWEEP}")

# %% [markdown]
# ## The initial data
#
# `jg.heterogeneous(N)` places N equal-mass particles at the midpoint quantiles of ρ₀ (total
# mass 0.96, so m = 9.6e-4 for N = 1000) and gives each the ρ* of its starting point. The
# force is `jg.SwitchingForce(0.5, inf, x_switch=0.5)`: +½ left of ½, −½ right of it, never
# reversed.

# %%
scene = jg.heterogeneous(N)
force = jg.SwitchingForce(0.5, jnp.inf, x_switch=0.5)
T_FULL = float(np.sqrt(0.4))  # fully congested from here on
T_FINAL = 0.8
print(scene, f" total mass {float(scene.mass):.4f}, m = {float(scene.m[0]):.3g}")

save_at = np.round(np.linspace(0, T_FINAL, 121)[1:], 12)
start = time.perf_counter()
traj = jg.simulate(scene, force, T_FINAL, DT, save_at=save_at)
traj.X.block_until_ready()
print(f"simulate (compile + run): {time.perf_counter() - start:.2f} s for {traj.t.size} frames")
exact = jg.exact.heterogeneous(scene, traj.t)
fields = jg.eulerian(traj, scene)

fig, ax = plt.subplots(figsize=(7, 3.2), constrained_layout=True)
x0 = np.asarray(fields.x[0])
ax.plot(x0, np.asarray(fields.rho[0]), lw=2, label="initial density ρ₀ = 0.8 ρ*₀")
ax.plot(x0, np.asarray(fields.rho_max[0]), lw=2, ls=":", color="C3", label="maximal density ρ*₀")
ax.annotate("", xy=(0.45, 0.45), xytext=(0.2, 0.45),
            arrowprops=dict(arrowstyle="->", lw=2, color="C2"))
ax.annotate("", xy=(0.55, 0.45), xytext=(0.8, 0.45),
            arrowprops=dict(arrowstyle="->", lw=2, color="C2"))
ax.text(0.5, 0.52, "force ±½", ha="center", color="C2")
ax.set(xlabel="x", ylabel="density", ylim=(0, 1.55), title="Initial data")
ax.legend(loc="lower center", fontsize=8)
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# ## The paper's snapshots: t = 0.1, 0.5, 0.8
#
# ρ against ρ* (dotted), u and γ; the exact solution dashed. Inside the congested zone the
# density follows ρ* exactly — the grains are packed as tight as *their own* ρ* allows — and
# the velocity is 0; outside, ρ is still 0.8ρ*, shifted by t²/4.

# %%
fig = jplot.eulerian_panels(traj, scene, exact=exact, times=(0.1, 0.5, 0.8), xlim=(-0.02, 1.02),
                            title=f"Variable ρ* (dotted), N = {N}, dt = {DT}; dashed: exact")
plt.show()

# %% [markdown]
# ## The congested zone grows as [½ − t², ½ + t²]
#
# Left: ρ/ρ* in the (x, t) plane — yellow is congested (ρ/ρ* = 1), the grains outside stay at
# 0.8. The exact zone edges ½ ± t² are drawn dashed; they stop at [0.1, 0.9] when everything
# is packed at t ≈ 0.632. Right: the particle paths, every 25th, stopping dead as they hit
# the zone.

# %%
t = np.asarray(traj.t)
edge_exact = 0.8 * np.minimum(1.25 * t**2, 0.5)  # zone = [½ − edge, ½ + edge] = [½ − t², ½ + t²]
fig, axes = plt.subplots(1, 2, figsize=(13, 4.6), constrained_layout=True)
jplot.density_image(traj, scene, relative=True, xlim=(-0.05, 1.05), nx=440, ax=axes[0],
                    vmax=1.0, title="ρ/ρ* in space and time")
for sign in (-1, 1):
    axes[0].plot(0.5 + sign * edge_exact, t, "w--", lw=1.2)
axes[0].axhline(T_FULL, color="w", lw=0.6, ls=":")
axes[0].text(0.5, T_FULL + 0.01, "fully congested, t = √0.4", color="w", ha="center",
             fontsize=9)
jplot.trajectory_fan(traj, every=max(1, N // 40), ax=axes[1], exact=exact,
                     labels=np.where(np.asarray(scene.X0) < 0.5, "x₀ < ½", "x₀ > ½"),
                     title="particle paths (dashed: exact)")
axes[1].set_xlim(0, T_FINAL)
plt.show()


# %% [markdown]
# The zone measured from the simulation: a particle is congested when its cell is packed to
# ρ/ρ* = 1 (to round-off). Its edges follow ½ ± t² from the first few particles on, up to a
# fraction of one cell — the discrete zone can only grow one particle at a time.
# Inside the zone γ = −(t/2)·(mass between the particle and the nearer edge of the zone), so
# the potential deepens both because the zone holds more mass and because the push grows.

# %%
def zone_edges(fields, k, tol=1e-9):
    """(left, right) edge of the congested cells of frame k (NaN when none)."""
    rel = np.asarray(fields.rho[k] / fields.rho_max[k])
    packed = np.flatnonzero(rel > 1 - tol)
    if packed.size < 2:
        return np.nan, np.nan
    edges = np.concatenate([[float(fields.left[k])], np.asarray(fields.edges[k])])
    return edges[packed[0]], edges[packed[-1] + 1]


measured = np.array([zone_edges(fields, k) for k in range(t.size)])
fig, axes = plt.subplots(1, 2, figsize=(13, 4), constrained_layout=True)
ax = axes[0]
ax.plot(t, 0.5 - edge_exact, "k--", lw=1, label="exact ½ ± t² (capped at 0.1, 0.9)")
ax.plot(t, 0.5 + edge_exact, "k--", lw=1)
ax.plot(t[::3], measured[::3, 0], "o", ms=3.5, color="C0", label="simulation: left edge")
ax.plot(t[::3], measured[::3, 1], "o", ms=3.5, color="C1", label="simulation: right edge")
ax.axvline(T_FULL, color="0.5", lw=0.8, ls=":")
ax.set(xlabel="t", ylabel="x", title="edges of the congested zone")
ax.legend(fontsize=8)
ax.grid(alpha=0.3)
ax = axes[1]
G = np.asarray(traj.Gamma)
for j, tk in enumerate((0.2, 0.4, 0.6, 0.8)):
    k = traj.at(tk)
    ax.plot(np.asarray(fields.edges[k]), G[k], color=f"C{j}", lw=2, label=f"t = {tk}")
    ax.plot(np.asarray(fields.edges[k]), exact.Gamma[k], "k--", lw=0.8)
ax.plot([], [], "k--", lw=0.8, label="exact")
ax.set(xlabel="x", ylabel="γ", title="adhesion potential γ (at the cells' right edges)")
ax.legend(fontsize=8)
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# ## Convergence in N
#
# The force is constant on each particle (no grain crosses x = ½), so with
# `quadrature="exact"` the free flights are exact, and a grain that reaches the zone in the
# middle of a step only nudges the whole zone by its tiny overshoot. Refining dt from 1e-2
# to 2e-4 changes none of the errors below by more than 1 %: what is left is the
# discretisation of the initial density into N particles. (We keep N even: with N odd one
# particle sits exactly on x = ½, where the force is −½, and that asymmetry does depend on
# dt.) We take the worst error over 40 frames in [0.1, 0.8] for:
#
# * positions, max |X − X_exact| and the Wasserstein-1 distance Σ mᵢ |Xᵢ − X_exact,ᵢ|;
# * the adhesion potential, max |Γ − Γ_exact|;
# * the zone edges, max distance to ½ ± t².

# %%
frames = np.round(np.linspace(0.1, T_FINAL, 40), 12)
rows = []
for n in N_SWEEP:
    s = jg.heterogeneous(n)
    start = time.perf_counter()
    tr = jg.simulate(s, force, T_FINAL, DT, save_at=frames)
    tr.X.block_until_ready()
    wall = time.perf_counter() - start
    ex = jg.exact.heterogeneous(s, tr.t)
    keep = np.asarray(tr.t) >= 0.1 - 1e-12  # drop t = 0
    dX = np.abs(np.asarray(tr.X) - ex.X)[keep]
    f = jg.eulerian(tr, s)
    ks = np.flatnonzero(keep)
    edges = np.array([zone_edges(f, k) for k in ks])
    edge_ex = 0.8 * np.minimum(1.25 * np.asarray(tr.t)[ks] ** 2, 0.5)
    rows.append({
        "N": n,
        "max |X − X_exact|": dX.max(),
        "W1": (np.asarray(s.m) * dX).sum(axis=1).max(),
        "max |Γ − Γ_exact|": np.abs(np.asarray(tr.Gamma) - ex.Gamma)[keep].max(),
        "zone edge": np.nanmax(np.abs(edges - (0.5 + np.array([-1, 1]) * edge_ex[:, None]))),
        "wall": wall,
    })
    print(f"N = {n:5d}: " + "  ".join(f"{k} {v:.2e}" for k, v in rows[-1].items()
                                      if k not in ("N", "wall")) + f"   ({wall:.1f} s)")

# %%
Ns = np.array([r["N"] for r in rows], float)
fig, ax = plt.subplots(figsize=(7.5, 5), constrained_layout=True)
for j, key in enumerate(("max |X − X_exact|", "W1", "max |Γ − Γ_exact|", "zone edge")):
    err = np.array([r[key] for r in rows])
    slope, icpt = np.polyfit(np.log(Ns), np.log(err), 1)
    ax.loglog(Ns, err, "o-", color=f"C{j}", lw=2, label=f"{key}: slope {slope:.2f}")
    ax.loglog(Ns, np.exp(icpt) * Ns**slope, color=f"C{j}", lw=0.6, ls=":")
ax.set(xlabel="number of particles N", ylabel="worst error over t ∈ [0.1, 0.8]",
       title="Convergence in N (fitted slopes in the legend)")
ax.set_xticks(Ns, [f"{int(n)}" for n in Ns])
ax.xaxis.set_minor_formatter(plt.NullFormatter())
ax.legend(fontsize=9)
ax.grid(alpha=0.3, which="both")
plt.show()

# %% [markdown]
# **Reading the slopes.** Positions converge like N⁻²: the particles sit at midpoint
# quantiles of a smooth density, a second-order quadrature of the Lagrangian map. γ and the
# zone edge converge like N⁻¹: the exact zone edge moves continuously, the discrete one jumps
# by one cell (of size ∝ 1/N) whenever a particle joins, and γ at a particle depends on how
# much mass of the partially filled edge cell is counted. The N⁻¹ curves are a little ragged
# for the same reason: where the edge falls inside its cell at the sampled times is not a
# smooth function of N.
