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
# # 04 · Ensembles: uncertain initial data with `jax.vmap`
#
# In an experiment nobody knows the gap between the two blocks to four digits, nor that they
# start exactly at rest. How uncertain, then, are the moments they collide and come apart?
#
# `jg.simulate` is a pure function of a `Scene` pytree, so `jax.vmap` runs a whole ensemble
# of scenes — different gaps, different initial velocities — as one batched computation. We
#
# 1. check the ensemble machinery on gaps alone, where `jg.exact` knows every contact and
#    release time;
# 2. propagate uncertainty in the gap *and* both velocities, and look at the spread of the
#    contact and release times in both memory models;
# 3. find that a drifting block does not break where the two blocks met.

# %%
import os
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jgranular as jg

# Float64 so that "the blocks touch" can be tested as gap ≤ 1e-9: in a congested pool the
# spacing is exact to round-off. (The library never sets this flag; a notebook may.)
jax.config.update("jax_enable_x64", True)

SCALE = os.environ.get("JGRANULAR_NOTEBOOK_SCALE", "default")  # "small": CI-sized runs
if SCALE not in ("default", "small"):
    raise ValueError(f"JGRANULAR_NOTEBOOK_SCALE must be 'default' or 'small', got {SCALE!r}")
SMALL = SCALE == "small"
N = 32 if SMALL else 64  # particles per member (the blocks move rigidly: few suffice)
B_CHECK = 16 if SMALL else 48  # members of the gap-only check
B = 32 if SMALL else 256  # members of the full ensemble
DT, T_FINAL = 0.01, 4.0
print(f"scale = {SCALE}: N = {N}, ensembles of {B_CHECK} and {B} members, dt = {DT}")

# %% [markdown]
# ## One member, as a function of the uncertain numbers
#
# Start from two touching blocks (`gap=0`) and move them apart by g/2 each; give each block
# its own velocity. Inside `jax.vmap` the arrays are traced, so `Scene` skips its eager
# validation; we keep the gaps positive ourselves.
#
# Each member returns, for every step, the **largest gap between neighbouring particles** and
# where it is. Before contact that is the gap between the blocks; once they are stuck every
# spacing equals the packed spacing m/ρ*, so the largest gap is 0 (to round-off); when any
# crack opens, it becomes positive again. Reducing inside the vmapped function keeps what
# comes back small: [B, T] numbers instead of [B, T, N] positions.

# %%
ALPHA, T_STAR = 0.5, 1.0
force = jg.SwitchingForce(ALPHA, T_STAR)
base = jg.two_blocks(N, gap=0.0)
left = np.asarray(base.X0) < 0
side = jnp.where(left, 1.0, -1.0)  # +1 on the left block
width = float(base.m[0])  # packed spacing m/ρ* (ρ* = 1)
seam = int(left.sum())  # the first particle of the right block


def make_scene(gap, u_left, u_right):
    return base.replace(X0=base.X0 - side * gap / 2, U0=jnp.where(left, u_left, u_right))


def member(gap, u_left, u_right, memory):
    traj = jg.simulate(make_scene(gap, u_left, u_right), force, T_FINAL, DT, outputs="X",
                       memory=memory)
    spacing = jnp.diff(traj.X, axis=1) - width
    return jnp.max(spacing, axis=1), jnp.argmax(spacing, axis=1) + 1, traj.t


def run_ensemble(gap, u_left, u_right, memory):
    start = time.perf_counter()
    out = jax.vmap(lambda g, a, b: member(g, a, b, memory))(gap, u_left, u_right)
    out = jax.tree_util.tree_map(np.asarray, out)
    print(f"  {memory:10s}: {gap.shape[0]} members in {time.perf_counter() - start:.1f} s "
          "(with compile)")
    return out


def detect(max_gap, crack, t, tol=1e-9):
    """Contact = first saved time with no gap left; release = first time after it with one."""
    closed = max_gap <= tol
    touched = closed.any(axis=1)
    i_c = np.argmax(closed, axis=1)
    reopened = ~closed & (np.arange(t.shape[-1]) > i_c[:, None])
    released = touched & reopened.any(axis=1)
    i_r = np.argmax(reopened, axis=1)
    rows = np.arange(max_gap.shape[0])
    return {
        "contact": np.where(touched, t[0, i_c], np.nan),
        "release": np.where(released, t[0, i_r], np.nan),
        "crack": np.where(released, crack[rows, i_r], -1),  # first particle right of it
    }


# %% [markdown]
# ## 1 · A check: uncertain gap, blocks at rest
#
# With both blocks at rest the exact times are known: contact at t_c = √(g/α) (for
# t_c ≤ t*), release at 2t* in the adhesion model — independent of g — and at
# 2t* + √(2t*² − g/α) in the lagrangian model. Our detection reads them off the saved steps,
# so it is good to one step, dt = 0.01.

# %%
gaps_check = jnp.linspace(0.08, 0.45, B_CHECK)
zeros = jnp.zeros(B_CHECK)
check = {m: detect(*run_ensemble(gaps_check, zeros, zeros, m)) for m in ("adhesion", "lagrangian")}
g_fine = np.linspace(0.08, 0.45, 200)
exact_times = {
    "contact": [jg.exact.contact_time(ALPHA, T_STAR, g) for g in g_fine],
    "adhesion": [jg.exact.release_time(ALPHA, T_STAR, g, "adhesion") for g in g_fine],
    "lagrangian": [jg.exact.release_time(ALPHA, T_STAR, g, "lagrangian") for g in g_fine],
}
for m in check:
    exact_c = np.array([jg.exact.contact_time(ALPHA, T_STAR, float(g)) for g in gaps_check])
    exact_r = np.array([jg.exact.release_time(ALPHA, T_STAR, float(g), m) for g in gaps_check])
    worst_c = np.max(np.abs(check[m]["contact"] - exact_c))
    worst_r = np.max(np.abs(check[m]["release"] - exact_r))
    print(f"{m:10s}: worst |detected − exact|: contact {worst_c:.3f}, release {worst_r:.3f}"
          f"  (dt = {DT})")

fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
ax.plot(g_fine, exact_times["contact"], "k-", lw=1, label="exact")
ax.plot(g_fine, exact_times["adhesion"], "k-", lw=1)
ax.plot(g_fine, exact_times["lagrangian"], "k-", lw=1)
ax.plot(gaps_check, check["adhesion"]["contact"], "o", color="C2", ms=5,
        label="contact (both models)")
ax.plot(gaps_check, check["adhesion"]["release"], "s", color="C0", ms=5,
        label="release, adhesion")
ax.plot(gaps_check, check["lagrangian"]["release"], "^", color="C1", ms=5,
        label="release, lagrangian")
ax.axhline(T_STAR, color="0.5", lw=0.6, ls=":")
ax.text(0.45, T_STAR + 0.04, "t* (force reverses)", ha="right", color="0.4", fontsize=8)
ax.set(xlabel="gap g between the blocks", ylabel="time",
       title="Detected from the ensemble (markers) vs jg.exact (lines)")
ax.legend(fontsize=8, loc="center left")
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# ## 2 · Uncertain gap and velocities
#
# Now the gap is g ~ 𝒩(0.2048, 0.03²) (kept above 0.05) and each block starts with its own
# velocity, u_left, u_right ~ 𝒩(0, 0.05²), independently. One `vmap` per memory model.

# %%
k_gap, k_left, k_right = jax.random.split(jax.random.PRNGKey(42), 3)
gap = jnp.clip(0.2048 + 0.03 * jax.random.normal(k_gap, (B,)), 0.05, None)
u_left = 0.05 * jax.random.normal(k_left, (B,))
u_right = 0.05 * jax.random.normal(k_right, (B,))
raw = {m: run_ensemble(gap, u_left, u_right, m) for m in ("adhesion", "lagrangian")}
times = {m: detect(*raw[m]) for m in raw}
for m in times:
    c, r = times[m]["contact"], times[m]["release"]
    print(f"{m:10s}: contact {np.nanmean(c):.3f} ± {np.nanstd(c):.3f}, release "
          f"{np.nanmean(r):.3f} ± {np.nanstd(r):.3f}  ({np.isnan(r).sum()} never released)")

# %% [markdown]
# Left: the ensemble's largest gap over time, median and 5–95 % band. All members close up
# around t ≈ 0.64; the adhesion members reopen around t = 2, the lagrangian ones more than a
# second later and with a much wider spread. Right: the distributions of the detected times.
# Contact happens before the force reverses, so both models share it.

# %%
t = raw["adhesion"][2][0]
fig, axes = plt.subplots(1, 2, figsize=(14, 4.5), constrained_layout=True)
ax = axes[0]
for m, color in (("adhesion", "C0"), ("lagrangian", "C1")):
    lo, mid, hi = np.percentile(raw[m][0], [5, 50, 95], axis=0)
    ax.fill_between(t, lo, hi, color=color, alpha=0.25, lw=0)
    ax.plot(t, mid, color=color, lw=2, label=f"{m}: median, 5–95 % band")
ax.set(xlabel="t", ylabel="largest gap between neighbours", yscale="symlog",
       title=f"Ensemble of {B}: largest gap over time")
ax.set_yscale("symlog", linthresh=1e-3)
ax.legend(fontsize=8, loc="upper left")
ax.grid(alpha=0.3)
ax = axes[1]
bins = np.arange(0.3, T_FINAL + 0.05, 0.05)
ax.hist(times["adhesion"]["contact"], bins=bins, color="C2", alpha=0.7, label="contact")
ax.hist(times["adhesion"]["release"], bins=bins, color="C0", alpha=0.7, label="release, adhesion")
ax.hist(times["lagrangian"]["release"], bins=bins, color="C1", alpha=0.7,
        label="release, lagrangian")
for x, name in ((2 * T_STAR, "2t*"), (jg.exact.release_time(ALPHA, T_STAR, 0.2048, "lagrangian"),
                                       "tₛ(g = 0.2048)")):
    ax.axvline(x, color="k", lw=0.8, ls="--")
    ax.text(x, ax.get_ylim()[1] * 0.95, f" {name}", fontsize=8, va="top")
ax.set(xlabel="time", ylabel="members", title="Detected contact and release times")
ax.legend(fontsize=8, loc="upper center")
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# **What sets the release time?** In the adhesion model, a pool breaks as soon as the free
# velocities inside it stop pointing inwards. For blocks that merge without drifting this
# gives t_release = 2t* + (u_left − u_right)/(2α): the extra momentum the blocks brought into
# the collision has to be cancelled by the reversed force first, and the gap does not matter
# at all. The lagrangian model instead remembers *positions*: it releases when the free paths
# stop overlapping, so the gap enters too (here less than the velocities do).

# %%
pred = 2 * T_STAR + np.asarray(u_left - u_right) / (2 * ALPHA)
fig, axes = plt.subplots(1, 2, figsize=(13, 4.3), constrained_layout=True)
ax = axes[0]
sc = ax.scatter(pred, times["adhesion"]["release"], c=np.asarray(u_left + u_right), s=14,
                cmap="coolwarm", vmin=-0.15, vmax=0.15)
lims = [np.nanmin(pred) - 0.02, np.nanmax(pred) + 0.02]
ax.plot(lims, lims, "k--", lw=0.8, label="t = 2t* + (u_left − u_right)/(2α)")
ax.set(xlabel="2t* + (u_left − u_right)/(2α)", ylabel="detected release (adhesion)",
       title="Adhesion: the release follows the momentum brought in")
fig.colorbar(sc, ax=ax, label="u_left + u_right (drift of the merged block)")
ax.legend(fontsize=8)
ax.grid(alpha=0.3)
ax = axes[1]
sc = ax.scatter(np.asarray(gap), times["lagrangian"]["release"], c=np.asarray(u_left - u_right),
                s=14, cmap="viridis")
g_line = np.linspace(float(gap.min()), float(gap.max()), 50)
ax.plot(g_line, [jg.exact.release_time(ALPHA, T_STAR, g, "lagrangian") for g in g_line], "k--",
        lw=0.8, label="blocks at rest: 2t* + √(2t*² − g/α)")
ax.set(xlabel="gap g", ylabel="detected release (lagrangian)",
       title="Lagrangian: the gap matters too")
fig.colorbar(sc, ax=ax, label="u_left − u_right (closing speed)")
ax.legend(fontsize=8)
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# The points scatter off the line when the merged block drifts (colour): a drifting block has
# part of its mass on the "wrong" side of x = 0, where the force points the other way.
#
# ## 3 · Where does the block break?
#
# If the blocks were glued, they would come apart at the seam where they met. They are not:
# in the adhesion model a pool splits where the free velocity inside it changes direction,
# which after t* is where the force changes sign, x = 0. A block that drifted while stuck
# carries some grains of one block across x = 0, and those leave with the other block.

# %%
fig, ax = plt.subplots(figsize=(8, 4.2), constrained_layout=True)
for m, color in (("adhesion", "C0"), ("lagrangian", "C1")):
    offset = times[m]["crack"] - seam  # > 0: the crack is inside the original right block
    ok = times[m]["crack"] >= 0
    ax.scatter(np.asarray(u_left + u_right)[ok], offset[ok], s=12, color=color, alpha=0.7,
               label=m)
ax.axhline(0, color="k", lw=0.8, ls="--")
ax.text(ax.get_xlim()[0], 0.3, " the seam between the blocks", fontsize=8, va="bottom")
ax.set(xlabel="u_left + u_right (drift of the merged block)",
       ylabel="crack position − seam (particles)",
       title=f"The block breaks away from the seam when it drifts (N = {N})")
ax.legend(fontsize=8)
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# ## 4 · Sharding the ensemble over devices (placeholder)
#
# A helper that splits an ensemble over several devices (`shard_map`; issue 4) is being
# written. This cell runs only if the installed `jgranular` has one, and then checks it
# against the `vmap` run above; otherwise it says so and does nothing.
# TODO(issue 4): adjust the call below to the helper's actual name and signature once merged.

# %%
helper_name = next((name for name in ("simulate_sharded", "simulate_ensemble", "ensemble")
                    if hasattr(jg, name)), None)
if helper_name is None:
    print("no sharded-ensemble helper in this jgranular (expected as jg.simulate_sharded, "
          f"issue 4); {len(jax.devices())} device(s) visible: {jax.devices()}")
else:
    scenes = jax.vmap(make_scene)(gap, u_left, u_right)  # a Scene with [B, N] leaves
    start = time.perf_counter()
    sharded = getattr(jg, helper_name)(scenes, force, T_FINAL, DT, outputs="X")
    jax.block_until_ready(sharded.X)
    spacing = np.max(np.diff(np.asarray(sharded.X), axis=-1) - width, axis=-1)
    same = np.allclose(spacing, raw["adhesion"][0], atol=1e-12)
    print(f"jg.{helper_name}: {B} members in {time.perf_counter() - start:.1f} s on "
          f"{len(jax.devices())} device(s); agrees with vmap: {same}")
    assert same

# %% [markdown]
# **What to take away.** An ensemble is one `jax.vmap` away: write the member as a function
# of the uncertain numbers, build the `Scene` inside it, reduce to what you need before it
# leaves the function. Under these uncertainties the contact time is tight (it is set by the
# free flight), while the release time is uncertain — mostly through the initial velocities
# in the adhesion model, through the gap as well in the lagrangian one.
