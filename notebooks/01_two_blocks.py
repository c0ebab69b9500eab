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
# # 01 · Two blocks: four phases, and two memories
#
# Two congested blocks of sand (density ρ = ρ* = 1) sit at rest with a gap g = 0.2048 between
# them. A force pushes both towards x = 0 with strength α = ½ until t* = 1, then pulls them
# apart with the same strength. What happens is the paper's first test:
#
# 1. **free flight** (0 ≤ t ≤ t₁ = √(g/α) = 0.64): the blocks accelerate towards each other;
# 2. **compression** (t₁ ≤ t ≤ t*): they touch and stop; the force keeps pressing, and the
#    *adhesion potential* γ < 0 stores how hard;
# 3. **memory** (t* ≤ t ≤ 2t*): the force has reversed but the blocks stay stuck — they first
#    have to "forget" the momentum they were pushed with;
# 4. **separation** (t ≥ 2t*): they fly apart.
#
# We simulate this with `jg.simulate`, lay the exact solution from `jg.exact` on top, and then
# switch on the *other* memory model the paper writes down, which releases the blocks not at
# t = 2 but at t = 3.26 and, on the way, makes γ positive — which the paper's own proposition
# says cannot happen. That is erratum 1 in the project README, made visible.

# %%
import os
import time
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np

import jgranular as jg
import jgranular.plot as jplot

# Float64: the point of the exact overlay is that the errors are round-off (1e-13), which
# float32 would hide under its own 1e-6. The library never flips this switch; a notebook may.
jax.config.update("jax_enable_x64", True)

SCALE = os.environ.get("JGRANULAR_NOTEBOOK_SCALE", "default")  # "small": CI-sized runs
if SCALE not in ("default", "small"):
    raise ValueError(f"JGRANULAR_NOTEBOOK_SCALE must be 'default' or 'small', got {SCALE!r}")
SMALL = SCALE == "small"
N = 400 if SMALL else 2000  # the paper: N = 2000
DT = 1e-2 if SMALL else 1e-3  # the paper: dt = 1e-3
OUT = Path(os.environ.get("JGRANULAR_NOTEBOOK_OUT", "_output"))
print(f"scale = {SCALE}: N = {N}, dt = {DT}")

# %% [markdown]
# ## The set-up
#
# `jg.two_blocks(N)` puts N/2 equal-mass particles in each block, at the centres of equal
# cells; `jg.SwitchingForce(alpha, t_star)` is the paper's force, +α left of 0 and −α right
# of 0 until t*, reversed afterwards. `jg.exact` knows the closed-form contact and release
# times.

# %%
ALPHA, T_STAR = 0.5, 1.0
scene = jg.two_blocks(N)
force = jg.SwitchingForce(ALPHA, T_STAR)
gap = jg.exact.block_gap(scene)
t1 = jg.exact.contact_time(ALPHA, T_STAR, gap)
release = {m: jg.exact.release_time(ALPHA, T_STAR, gap, m) for m in ("adhesion", "lagrangian")}
print(f"gap g = {gap:.4f};  contact t1 = {t1:.4f};  force reverses at t* = {T_STAR}")
print(f"release: adhesion {release['adhesion']:.4f},  lagrangian {release['lagrangian']:.4f}")

# %% [markdown]
# ## Simulate both memory models
#
# We save 200 frames up to t = 4 (every 0.02, which lands on t₁ = 0.64, t* and 2t* exactly).
# The first call of each model compiles; the second one shows the running time.

# %%
T_FINAL = 4.0
save_at = np.round(np.arange(1, 201) * (T_FINAL / 200), 12)
runs = {}
for memory in ("adhesion", "lagrangian"):
    for attempt in ("compile + run", "run"):
        start = time.perf_counter()
        traj = jg.simulate(scene, force, T_FINAL, DT, save_at=save_at, memory=memory)
        traj.X.block_until_ready()
        print(f"{memory:10s} {attempt:14s} {time.perf_counter() - start:6.2f} s")
    runs[memory] = traj
exact = {m: jg.exact.two_blocks(scene, force, runs[m].t, memory=m) for m in runs}
left = np.asarray(scene.X0) < 0
labels = np.where(left, "left block", "right block")


# %% [markdown]
# ## The four phases, particle by particle
#
# Every 50th particle's path X(t) (and both edges of each block), with the exact solution
# dashed. The shading marks the four phases of the default model, `memory="adhesion"`.

# %%
def shade_phases(ax, t_release):
    spans = [(0, t1, "phase 1\nfree flight"), (t1, T_STAR, "phase 2\ncompression"),
             (T_STAR, t_release, "phase 3\nmemory"), (t_release, T_FINAL, "phase 4\nseparation")]
    for k, (a, b, name) in enumerate(spans):
        ax.axvspan(a, b, color=f"C{k + 2}", alpha=0.08, lw=0)
        ax.text(0.5 * (a + b), 0.98, name, transform=ax.get_xaxis_transform(), ha="center",
                va="top", fontsize=8)


fig, ax = plt.subplots(figsize=(10, 4.8), constrained_layout=True)
jplot.trajectory_fan(runs["adhesion"], every=max(1, N // 40), labels=labels,
                     exact=exact["adhesion"], ax=ax,
                     title=f"Two blocks, memory='adhesion' (N = {N}, dt = {DT})")
shade_phases(ax, release["adhesion"])
ax.set_ylim(-1.25, 1.25)
plt.show()

# %% [markdown]
# ## The paper's figures: ρ, u and γ at t = 0.64, 1, 1.5, 2, 3
#
# `jplot.eulerian_panels` turns the Lagrangian particles into fields on the line: each
# particle owns a cell, ρ = m / (cell width), u = U and γ = Γ at the cell's right edge.
# At t₁ = 0.64 velocity and γ jump (the blocks have just hit); the simulation and the exact
# solution both show the right limit. γ is a tent: it is most negative in the middle of the
# merged block, where the most mass presses on either side; it shrinks through Phase 3 and
# vanishes exactly when the blocks part at t = 2.

# %%
fig = jplot.eulerian_panels(runs["adhesion"], scene, exact=exact["adhesion"],
                            times=(0.64, 1.0, 1.5, 2.0, 3.0), xlim=(-1.45, 1.45),
                            notes={t1: "= t1 (jump)"},
                            title="memory='adhesion'; dashed: exact solution")
plt.show()

# %% [markdown]
# How close? With `quadrature="exact"` (the default) the force is integrated exactly over each
# step, so the simulation agrees with the closed form to round-off at every time (U and Γ are
# not compared at t₁, where they jump and only X is defined).

# %%
print(f"{'memory':11s} {'max|X - X_exact|':>17s} {'max|U - U_exact|':>17s} "
      f"{'max|Γ - Γ_exact|':>17s}")
for memory, traj in runs.items():
    t = np.asarray(traj.t)
    ok = np.abs(t - t1) > 1e-9
    errs = [np.max(np.abs(np.asarray(getattr(traj, k)) - getattr(exact[memory], k))[ok])
            for k in ("X", "U", "Gamma")]
    print(f"{memory:11s} " + " ".join(f"{e:17.2e}" for e in errs))

# %% [markdown]
# ## Adhesion vs lagrangian: the erratum made visible
#
# The paper *defines* the flow as the projection of the whole free path,
# `X_t = P(X₀ + ∫₀ᵗ U_free ds)` — our `memory="lagrangian"` — but its printed Phases 3–4 are
# those of the incremental scheme `X ← P(X + ∫ U_free ds)`, our `memory="adhesion"`. They are
# different dynamics:
#
# * **adhesion**: the blocks part as soon as their free velocities point apart, at t = 2t*;
# * **lagrangian**: the free paths of the two blocks have overlapped by more than the gap, and
#   the projection keeps them stuck until that overlap is undone, at
#   t_s = 2t* + √(2t*² − g/α) = 3.26. Then the velocity jumps from 0 to ∓α√(2t*² − g/α).
#
# During (2, 3.26) the lagrangian blocks are held together although their free velocities
# point apart: the constraint *pulls*, and γ = Σ m (U − U_free) becomes positive. The paper's
# Proposition (γ ≤ 0) is true for the adhesion model only.

# %%
i_left = int(np.flatnonzero(left)[-1])  # innermost particle of each block
width = float(scene.m[0])  # cell width m/ρ* with ρ* = 1
fig, axes = plt.subplots(1, 3, figsize=(14, 4), constrained_layout=True)
for memory, color in (("adhesion", "C0"), ("lagrangian", "C1")):
    traj, ex = runs[memory], exact[memory]
    t = np.asarray(traj.t)
    X = np.asarray(traj.X)
    gap_t = X[:, i_left + 1] - X[:, i_left] - width
    gap_ex = ex.X[:, i_left + 1] - ex.X[:, i_left] - width
    axes[0].plot(t, gap_t, color=color, lw=2, label=memory)
    axes[0].plot(t, gap_ex, "k--", lw=0.8)
    axes[1].plot(t, np.asarray(traj.U)[:, i_left], color=color, lw=2, label=memory)
    axes[1].plot(t, ex.U[:, i_left], "k--", lw=0.8)
    G = np.asarray(traj.Gamma)
    axes[2].plot(t, G.max(axis=1), color=color, lw=2, label=f"{memory}: max Γ")
    axes[2].plot(t, G.min(axis=1), color=color, lw=1, ls=":", label=f"{memory}: min Γ")
    for ax in axes:
        ax.axvline(release[memory], color=color, lw=0.8, ls="-.")
axes[0].plot([], [], "k--", lw=0.8, label="exact")
axes[0].set(title="gap between the blocks", xlabel="t", ylabel="gap")
axes[1].set(title="velocity of the left block's inner particle", xlabel="t", ylabel="U")
axes[2].axhline(0, color="k", lw=0.6)
axes[2].axvspan(2 * T_STAR, release["lagrangian"], color="C3", alpha=0.1, lw=0)
axes[2].text(2 * T_STAR + 0.05, 0.95, "Γ > 0 in the\nlagrangian model", ha="left", va="top",
             transform=axes[2].get_xaxis_transform(), color="C3")
axes[2].set(title="adhesion potential: extremes over the particles", xlabel="t", ylabel="Γ")
for ax, where in zip(axes, ("upper left", "lower left", "lower left")):
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc=where)
fig.suptitle(f"Release at t = {release['adhesion']:.2f} (adhesion) vs "
             f"{release['lagrangian']:.2f} (lagrangian); dash-dotted: exact release times")
plt.show()

# %% [markdown]
# The same story as space–time pictures of the density: x across, t upwards. Bright is
# congested (ρ = ρ* = 1), dark is void. In the lagrangian model the merged block survives
# more than a second longer.

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True, constrained_layout=True)
for ax, memory in zip(axes, runs):
    jplot.density_image(runs[memory], scene, xlim=(-1.6, 1.6), nx=480, ax=ax,
                        colorbar=ax is axes[-1], title=f"density ρ(x, t), memory='{memory}'")
    ax.axhline(release[memory], color="w", lw=0.8, ls="--")
    ax.text(1.55, release[memory] + 0.05, f"release t = {release[memory]:.2f}", color="w",
            ha="right", fontsize=9)
plt.show()

# %% [markdown]
# ## An animation
#
# `jplot.animate` writes a GIF with matplotlib and pillow only. Here the lagrangian run, with
# the exact solution dashed: watch γ flip sign after t = 2 while the blocks stay together.

# %%
gif = jplot.animate(runs["lagrangian"], scene, OUT / "two_blocks_lagrangian.gif",
                    exact=exact["lagrangian"], every=4 if SMALL else 2, fps=12,
                    xlim=(-1.6, 1.6), title="memory='lagrangian'")
print(f"wrote {gif} ({gif.stat().st_size / 1e3:.0f} kB)")
try:
    from IPython.display import Image, display

    display(Image(filename=str(gif)))
except ImportError:  # running as a plain script without IPython
    pass

# %% [markdown]
# **What to take away.** The default `memory="adhesion"` reproduces the paper's printed
# four-phase solution to round-off, with γ ≤ 0 throughout. `memory="lagrangian"` is the
# paper's written definition; it is a different, equally well-defined dynamics with a later
# release and a positive γ. Pick the one your physics needs, by name.
