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
# # 03 · Gradients, loss landscapes and fitting
#
# `jg.simulate` is an ordinary JAX function of its inputs, so `jax.jacfwd`, `jax.grad` and
# `jax.vmap` go straight through it — through every projection of every time step. This
# notebook asks the simulator a question the paper's method cannot answer: *from noisy
# observations of the two blocks, what were the force strength α and the switching time t*?*
#
# 1. **Sensitivities.** ∂X/∂t* and ∂X/∂α at t = 3, against their closed forms — and why the
#    paper's left-rectangle quadrature says ∂X/∂t* = 0.
# 2. **The loss landscape** in (α, t*), a 2-D grid evaluated in one `jax.vmap`.
# 3. **A fit with error bars**: least squares with `jg.fit`, an error ellipse from the Jacobian
#    of `jax.jacfwd`, and a check that the error bars are honest.

# %%
import os
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Ellipse

import jgranular as jg

# Float64: the sensitivities are compared with closed forms to 1e-10, and the fit's
# Gauss-Newton covariance σ̂²(JᵀJ)⁻¹ is better conditioned in double precision. The library
# follows the input dtype and never sets this flag; a notebook may.
jax.config.update("jax_enable_x64", True)

SCALE = os.environ.get("JGRANULAR_NOTEBOOK_SCALE", "default")  # "small": CI-sized runs
if SCALE not in ("default", "small"):
    raise ValueError(f"JGRANULAR_NOTEBOOK_SCALE must be 'default' or 'small', got {SCALE!r}")
SMALL = SCALE == "small"
N_SENS = 100 if SMALL else 400  # particles for the sensitivities
N_FIT = 40 if SMALL else 100  # particles for the landscape and the fits
GRID = 13 if SMALL else 25  # landscape points along α (odd); 2·GRID − 1 along t*
N_REPEAT = 3 if SMALL else 12  # noise draws for the error-bar check
print(f"scale = {SCALE}: N = {N_SENS} / {N_FIT}, grid {GRID}×{2 * GRID - 1}, "
      f"{N_REPEAT} repeated fits")

ALPHA, T_STAR = 0.5, 1.0

# %% [markdown]
# ## 1 · Sensitivities with `jax.jacfwd`
#
# The force is a pytree whose leaves are α, t* and the switch point, so
# `jax.jacfwd(run)(force)` returns a `SwitchingForce` whose `.t_star` is ∂X/∂t* for every
# particle. For t > 2t* the exact answers are ∂X/∂t* = σ·2α(t − 2t*) and
# ∂X/∂α = −σ(t − 2t*)²/2 (σ = +1 on the left block, −1 on the right): at t = 3, ±1 and ∓½.

# %%
scene = jg.two_blocks(N_SENS)
force = jg.SwitchingForce(ALPHA, T_STAR)
T_OBS_SENS, DT_SENS = 3.0, 1e-2
sigma = np.where(np.asarray(scene.X0) < 0, 1.0, -1.0)
closed_form = {"t_star": sigma * 2 * ALPHA * (T_OBS_SENS - 2 * T_STAR),
               "alpha": -sigma * (T_OBS_SENS - 2 * T_STAR) ** 2 / 2}

jac = {}
for quadrature in ("exact", "left"):
    def final_positions(f, quadrature=quadrature):
        traj = jg.simulate(scene, f, T_OBS_SENS, DT_SENS, save_at=[T_OBS_SENS], outputs="X",
                           quadrature=quadrature)
        return traj.X[-1]

    start = time.perf_counter()
    jac[quadrature] = jax.jacfwd(final_positions)(force)
    print(f"jacfwd, quadrature={quadrature!r}: {time.perf_counter() - start:.1f} s (with compile)")

for leaf in ("t_star", "alpha"):
    for quadrature in ("exact", "left"):
        err = np.max(np.abs(np.asarray(getattr(jac[quadrature], leaf)) - closed_form[leaf]))
        print(f"∂X/∂{leaf:6s} {quadrature:5s}: max deviation from the closed form {err:.2e}")

fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), constrained_layout=True)
x0 = np.asarray(scene.X0)
for ax, leaf, name in zip(axes, ("t_star", "alpha"), ("∂X/∂t*", "∂X/∂α")):
    ax.plot(x0, closed_form[leaf], color="k", lw=5, alpha=0.25, label="closed form")
    ax.plot(x0, np.asarray(getattr(jac["exact"], leaf)), "C0", lw=1.8,
            label='quadrature="exact"')
    ax.plot(x0, np.asarray(getattr(jac["left"], leaf)), "C3", lw=1.8, ls="--",
            label='quadrature="left"')
    ax.set(xlabel="initial position X₀ of the particle", ylabel=name,
           title=f"{name} at t = {T_OBS_SENS:g}, via jax.jacfwd")
    ax.grid(alpha=0.3)
axes[0].legend(fontsize=8, loc="center left")
plt.show()

# %% [markdown]
# `"exact"` gets both right to round-off. `"left"` gets ∂X/∂α roughly right (a first-order
# error of a few percent) but returns **exactly 0** for ∂X/∂t*.
#
# ## 2 · Why the left rule has no derivative in t*
#
# The left rectangle rule integrates the force over a step [tₙ, tₙ + dt] as dt·f(tₙ), and
# f(tₙ) asks a yes/no question: is tₙ ≤ t*? Moving t* a little between two grid times
# changes no answer, so the whole trajectory does not change at all: X is a **staircase** in
# t*, flat between grid times and jumping at them. Automatic differentiation differentiates
# the flat treads, and gets 0; a finite difference gets either 0 or a jump divided by ε.
#
# `"exact"` instead splits the step at t* and integrates each piece exactly. The fraction of
# the step that lies after t*, τ = clip(tₙ + dt − t*, 0, dt), is a real number that enters
# the update smoothly — so X is a smooth function of t* and its derivative is the true one.
#
# Below: the position of the left block's inner particle at t = 3 as t* sweeps over
# [0.9, 1.1], with a deliberately coarse dt = 0.05 so the steps are visible (one `jax.vmap`
# over 161 forces per quadrature). The red tangent has the slope that `jacfwd` reported for
# "exact" in part 1.

# %%
i_inner = int(np.flatnonzero(x0 < 0)[-1])
t_stars = jnp.linspace(0.9, 1.1, 161)
DT_COARSE = 0.05


def inner_position(t_star, quadrature):
    traj = jg.simulate(scene, jg.SwitchingForce(ALPHA, t_star), T_OBS_SENS, DT_COARSE,
                       save_at=[T_OBS_SENS], outputs="X", quadrature=quadrature)
    return traj.X[-1, i_inner]


sweep = {q: np.asarray(jax.vmap(lambda ts, q=q: inner_position(ts, q))(t_stars))
         for q in ("exact", "left")}
true_curve = [jg.exact.two_blocks(scene, jg.SwitchingForce(ALPHA, float(ts)),
                                  [T_OBS_SENS]).X[0, i_inner] for ts in np.asarray(t_stars)]
slope = float(jac["exact"].t_star[i_inner])

fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
ax.plot(t_stars, true_curve, color="k", lw=5, alpha=0.2, label="exact solution")
ax.plot(t_stars, sweep["exact"], "C0", lw=1.8, label='quadrature="exact"')
ax.plot(t_stars, sweep["left"], "C3", lw=1.5, drawstyle="steps-post",
        label=f'quadrature="left" (dt = {DT_COARSE})')
x_at = float(inner_position(T_STAR, "exact"))
ts_line = np.array([0.93, 1.07])
ax.plot(ts_line, x_at + slope * (ts_line - T_STAR), "C2-", lw=1.2,
        label=f"tangent, slope ∂X/∂t* = {slope:+.3f} (jacfwd)")
for tn in np.arange(0.9, 1.1 + 1e-9, DT_COARSE):
    ax.axvline(tn, color="0.6", lw=0.5, ls=":")
ax.set(xlabel="switching time t*", ylabel=f"X of the inner left particle at t = {T_OBS_SENS:g}",
       title="The left rule is a staircase in t* (dotted: grid times)")
ax.legend(fontsize=8)
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# ## 3 · A loss landscape in (α, t*)
#
# Synthetic data: we run the default model (`memory="adhesion"`) with the true α = ½ and
# t* = 1, and observe four tracer particles (the outer and inner edge of each block) at 20
# times in (0, 4], with Gaussian noise of standard deviation 0.01. The loss is
# ½ Σ (residual / 0.01)², half a chi-square.
#
# The data pin down the parameters through different phases: the free flight before contact
# measures α (X − X₀ = ±αt²/2), the release at 2t* measures t*.

# %%
scene_fit = jg.two_blocks(N_FIT)
T_OBS = np.round(np.linspace(0.2, 4.0, 20), 12)
tracers = np.array([0, N_FIT // 2 - 1, N_FIT // 2, N_FIT - 1])
NOISE, DT_FIT = 0.01, 0.02
TRUE = jnp.array([ALPHA, T_STAR])


def observe(theta, quadrature="exact"):
    """Tracer positions [20, 4] at the observation times for θ = (α, t*)."""
    f = jg.SwitchingForce(theta[0], theta[1])
    traj = jg.simulate(scene_fit, f, T_OBS[-1], DT_FIT, save_at=T_OBS, outputs="X",
                       quadrature=quadrature)
    return traj.X[1:, tracers]  # drop the t = 0 frame


def residuals(theta, data, quadrature="exact"):
    return ((observe(theta, quadrature) - data) / NOISE).ravel()


def loss(theta, data, quadrature="exact"):
    return 0.5 * jnp.sum(residuals(theta, data, quadrature) ** 2)


clean = observe(TRUE)
data = clean + NOISE * jax.random.normal(jax.random.PRNGKey(0), clean.shape)

fig, ax = plt.subplots(figsize=(8, 4), constrained_layout=True)
dense = jg.simulate(scene_fit, jg.SwitchingForce(*TRUE), 4.0, DT_FIT, outputs="X")
for j, i in enumerate(tracers):
    ax.plot(dense.t, np.asarray(dense.X)[:, i], color=f"C{j}", lw=1)
    ax.errorbar(T_OBS, np.asarray(data)[:, j], yerr=NOISE, fmt="o", ms=3, color=f"C{j}")
ax.set(xlabel="t", ylabel="tracer position",
       title="Observations: 4 tracers × 20 times, noise 0.01 (lines: the truth)")
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# The landscape: `jax.vmap` over a grid of forces, about a thousand simulations in one call
# per quadrature. With "exact" the loss has one clean, slightly tilted valley (α and t* are
# correlated: a weaker push can be traded for a later release). With "left" the same picture
# is cut into terraces along t*: the flat treads are exactly where a gradient method stalls.

# %%
alphas = jnp.linspace(0.35, 0.65, GRID)  # GRID is odd: α = ½ is on the grid
tstars = jnp.linspace(0.8, 1.2, 2 * GRID - 1)  # finer in t*, to resolve the terraces
AA, TT = jnp.meshgrid(alphas, tstars, indexing="ij")
landscape = {}
for quadrature in ("exact", "left"):
    start = time.perf_counter()
    batched = jax.vmap(lambda a, ts, q=quadrature: loss(jnp.stack([a, ts]), data, q))
    landscape[quadrature] = np.asarray(batched(AA.ravel(), TT.ravel())).reshape(AA.shape)
    print(f"landscape, {quadrature!r}: {AA.size} simulations in "
          f"{time.perf_counter() - start:.1f} s (with compile)")
k_half = GRID // 2  # the row α = ½

fig, axes = plt.subplots(1, 3, figsize=(15, 4.3), constrained_layout=True)
for ax, quadrature in zip(axes[:2], ("exact", "left")):
    cs = ax.contourf(AA, TT, np.log10(landscape[quadrature]), levels=30, cmap="viridis")
    ax.plot(*TRUE, "w*", ms=12, label="truth")
    ax.plot(0.4, 1.15, "wx", ms=9, label="starting guess of the fit below")
    ax.set(xlabel="α", ylabel="t*", title=f'log₁₀ loss, quadrature="{quadrature}"')
    ax.legend(loc="upper right", fontsize=8)
fig.colorbar(cs, ax=axes[1], label="log₁₀ loss")
axes[2].plot(tstars, landscape["exact"][k_half], "C0", lw=2, label='"exact"')
axes[2].plot(tstars, landscape["left"][k_half], "C3", lw=1.5, label='"left"')
axes[2].set(yscale="log", xlabel="t*", ylabel="loss", title="slice at α = ½")
axes[2].legend(fontsize=8)
axes[2].grid(alpha=0.3)
plt.show()


# %% [markdown]
# ## 4 · A fit with error bars
#
# `jg.fit` does the least squares (Gauss-Newton on the residuals, `method="gauss-newton"`,
# the default, with their Jacobian from JAX) and returns the fitted force and its standard
# errors, both as `SwitchingForce` pytrees. The errors come from the Gauss-Newton covariance
# σ̂²(JᵀJ)⁻¹ at the optimum, with the noise variance σ̂² = RSS/(n − 2) estimated from the
# residuals: the fit is not told that σ = 0.01, so σ̂ is a check too.
#
# The error ellipses also need the correlation of α and t*, which `jg.fit` does not return: we
# take it from (JᵀJ)⁻¹, J the `jax.jacfwd` Jacobian of this notebook's `residuals` at the
# estimate, and scale it by `jg.fit`'s standard errors, which gives exactly the σ̂²(JᵀJ)⁻¹
# behind them (the assert checks it).

# %%
theta0 = jnp.array([0.4, 1.15])  # the cross on the landscape


def fit(data):
    """jg.fit of (α, t*) to the tracer data, from the starting guess θ0."""
    return jg.fit(scene_fit, jg.SwitchingForce(*theta0), T_OBS, data, particles=tracers,
                  dt=DT_FIT)


start = time.perf_counter()
result = fit(data)
print(f"jg.fit in {time.perf_counter() - start:.1f} s (with compile): {result.n_iter} "
      f"iterations, converged = {result.converged}")
theta_hat = jnp.array([result.force.alpha, result.force.t_star])
stderr = np.array([result.stderr.alpha, result.stderr.t_star])
for name, value, err, true in zip(("α", "t*"), np.asarray(theta_hat), stderr, TRUE):
    print(f"  {name:2s} = {value:.4f} ± {err:.4f}   (true {float(true)}, "
          f"{abs(value - float(true)) / err:.1f} σ away)")
n_obs, dof = data.size, data.size - 2
sigma_hat = np.sqrt(n_obs * float(result.loss) / dof)  # result.loss = RSS / n_obs
print(f"  χ² = {n_obs * float(result.loss) / NOISE**2:.1f} for {dof} degrees of freedom, "
      f"σ̂ = {sigma_hat:.4f} (true {NOISE})")

J = np.asarray(jax.jacfwd(residuals)(theta_hat, data))  # [n_obs, 2], in units of NOISE
cov_unit = np.linalg.inv(J.T @ J)  # the covariance if σ were known to be NOISE
sd_unit = np.sqrt(np.diag(cov_unit))
corr = cov_unit / np.outer(sd_unit, sd_unit)
cov = corr * np.outer(stderr, stderr)
np.testing.assert_allclose(sd_unit * sigma_hat / NOISE, stderr, rtol=1e-6)
print(f"  correlation of α and t*: {corr[0, 1]:+.3f}")

# %% [markdown]
# A single fit can land a couple of σ from the truth (look at the numbers above: this noise
# draw pulls the estimate along the valley, where α and t* trade off). Whether that is bad
# luck or bad error bars is a question one fit cannot answer.


# %% [markdown]
# Are the error bars honest? If they are, fits to fresh noise should scatter around the truth
# as the covariance says: for two parameters, 68 % of them inside the ellipse
# (θ − θ_true)ᵀ cov⁻¹ (θ − θ_true) ≤ 2.30 and 95 % inside ≤ 6.18. We repeat the fit for a few
# noise draws (few, so expect a ragged count).

# %%
def ellipse(ax, center, cov, nsig, **kw):
    vals, vecs = np.linalg.eigh(np.asarray(cov))
    angle = np.degrees(np.arctan2(vecs[1, -1], vecs[0, -1]))
    w, h = 2 * nsig * np.sqrt(vals[::-1])
    ax.add_patch(Ellipse(np.asarray(center), w, h, angle=angle, fill=False, **kw))


start = time.perf_counter()
repeats = [fit(clean + NOISE * jax.random.normal(jax.random.PRNGKey(k), clean.shape))
           for k in range(1, N_REPEAT + 1)]
print(f"{N_REPEAT} more fits in {time.perf_counter() - start:.1f} s, all converged: "
      f"{all(r.converged for r in repeats)}")
est = np.array([[float(r.force.alpha), float(r.force.t_star)] for r in repeats])
icov = np.linalg.inv(cov)
mahal = np.einsum("ki,ij,kj->k", est - np.asarray(TRUE), icov, est - np.asarray(TRUE))
print(f"inside the 68 % region: {np.mean(mahal < 2.30):.0%}, "
      f"inside the 95 % region: {np.mean(mahal < 6.18):.0%}")

fig, axes = plt.subplots(1, 2, figsize=(13, 4.6), constrained_layout=True)
ax = axes[0]
for nsig, ls in ((1.52, "-"), (2.49, "--")):  # √χ²₂ at 68 % and 95 %
    ellipse(ax, TRUE, cov, nsig, color="k", ls=ls, lw=1.2)
ax.plot(est[:, 0], est[:, 1], "o", color="C1", ms=5, label=f"{N_REPEAT} fits to fresh noise")
ax.errorbar(*np.asarray(theta_hat), xerr=stderr[0], yerr=stderr[1], fmt="s", color="C0",
            capsize=3, label="the fit above")
ax.plot(*TRUE, "k*", ms=12, label="truth")
pad = 8 * stderr  # half-widths of the view
ax.set(xlim=(ALPHA - pad[0], ALPHA + pad[0]), ylim=(T_STAR - pad[1], T_STAR + pad[1]),
       xlabel="α", ylabel="t*", title="estimates and the 68 % / 95 % regions around the truth")
ax.legend(fontsize=8, loc="upper left")
ax.grid(alpha=0.3)

ax = axes[1]
best = jg.simulate(scene_fit, result.force, 4.0, DT_FIT, outputs="X")
for j, i in enumerate(tracers):
    ax.errorbar(T_OBS, np.asarray(data)[:, j], yerr=NOISE, fmt="o", ms=3, color=f"C{j}")
    ax.plot(best.t, np.asarray(best.X)[:, i], color=f"C{j}", lw=1)
ax.set(xlabel="t", ylabel="tracer position",
       title=f"fitted model: α = {float(result.force.alpha):.3f} ± {stderr[0]:.3f}, "
             f"t* = {float(result.force.t_star):.3f} ± {stderr[1]:.3f}")
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# **What to take away.** Differentiate through the simulator with `quadrature="exact"`
# (the default): its sensitivities to t* and α are the true ones, and the fitted error bars
# are honest. The paper's left rule gives ∂X/∂t* = 0 — not a bug in autodiff, but the true
# derivative of a staircase — so gradient-based fitting of a switching time needs a
# quadrature that knows where the switch is.

# %% [markdown]
# ## 5 · Any parameters, density data, and which memory model
#
# `jg.fit` is the paper's special case of `jg.fit_model`, which fits any pytree of
# parameters of a model `params -> (scene, force)`: here a harmonic trap
# f = −k(x − c), a `FunctionForce`. Its observations are density histograms (what imaging
# gives), `jg.Density(edges, rho)`, compared with the model through the 1-D
# Wasserstein-2 distance: the model's particles at their mass labels against the
# histogram's inverse CDF at the same labels. A density has no labels and no velocities;
# the trap's k and c act through how the density moves and narrows between the frames.

# %%
N_TRAP = 50 if SMALL else 200


def trap(t, x, p):
    return -p["k"] * (x - p["c"])


fine = jg.from_density(lambda x: 0.4 + 0 * x, (-1.0, 1.0), 10 * N_TRAP)  # the "experiment"
m_fine = np.asarray(fine.m).reshape(N_TRAP, 10)
scene_trap = jg.Scene(m_fine.sum(1), np.asarray(fine.X0).reshape(N_TRAP, 10).mean(1),
                      np.zeros(N_TRAP))  # the model: 10x fewer particles, the same mass
T_TRAP = np.linspace(0.15, 0.9, 6)
edges = np.linspace(-1.5, 1.5, 101)
X_fine = np.asarray(jg.simulate(fine, jg.FunctionForce(trap, {"k": 1.5, "c": 0.3}), 0.9, 1e-3,
                                save_at=T_TRAP, outputs="X").X[1:])
rho_obs = np.stack([np.histogram(x, edges, weights=np.asarray(fine.m))[0] / np.diff(edges)
                    for x in X_fine])


def trap_model(p):
    return scene_trap, jg.FunctionForce(trap, p)


start = time.perf_counter()
trap_fit = jg.fit_model(trap_model, {"k": 1.0, "c": 0.0}, T_TRAP,
                        jg.Density(edges, rho_obs, sigma=1e-3), dt=0.01,
                        positive={"k": True, "c": False}, method="levenberg-marquardt")
print(f"fit_model from 6 histograms in {time.perf_counter() - start:.1f} s (with compile): "
      f"k = {float(trap_fit.params['k']):.4f} (true 1.5), "
      f"c = {float(trap_fit.params['c']):.4f} (true 0.3), converged = {trap_fit.converged}")

fig, ax = plt.subplots(figsize=(8, 3.5), constrained_layout=True)
X_model = np.asarray(jg.simulate(*trap_model(trap_fit.params), 0.9, 0.01, save_at=T_TRAP,
                                 outputs="X").X[1:])
centres = 0.5 * (edges[1:] + edges[:-1])
for j in range(len(T_TRAP)):
    ax.stairs(rho_obs[j], edges, color=f"C{j}", alpha=0.6)
    model_rho = np.histogram(X_model[j], edges, weights=np.asarray(scene_trap.m))[0]
    ax.plot(centres, model_rho / np.diff(edges), ".", color=f"C{j}", ms=3)
ax.set(xlabel="x", ylabel="density", title="observed histograms (steps) and the fitted model "
       "(dots), t = 0.15 … 0.9")
plt.show()

# %% [markdown]
# **Which memory model explains the data?** `jg.compare_memory` fits the same model under
# each memory model and tabulates χ² and the information criteria AIC = χ² + 2p and
# BIC = χ² + p ln n (Gaussian likelihood at the observations' σ; p is the same for each
# model here, so they rank by χ², and ΔAIC > 10 is decisive). The data must be able to
# tell: on *equal* blocks the memory models are reparametrisations of each other (without
# memory, t* = 2 mimics adhesion with t* = 1), so we use unequal blocks (lengths 1 and
# 0.5), data made with `memory="lagrangian"`.

# %%
scene_uneq = jg.two_blocks(N_FIT // 2, lengths=(1.0, 0.5))
T_UNEQ = np.linspace(0.2, 4.0, 20)


def switching_model(p):
    return scene_uneq, jg.SwitchingForce(p["alpha"], p["t_star"])


X_uneq = np.asarray(jg.simulate(*switching_model({"alpha": 0.5, "t_star": 1.0}), 4.0, 0.01,
                                save_at=T_UNEQ, memory="lagrangian", outputs="X").X[1:])
X_uneq = X_uneq + 1e-3 * np.random.default_rng(1).standard_normal(X_uneq.shape)
start = time.perf_counter()
comparison = jg.compare_memory(switching_model, {"alpha": 0.4, "t_star": 0.9}, T_UNEQ,
                               jg.Positions(X_uneq, sigma=1e-3),
                               memories=("adhesion", "lagrangian"), positive=True,
                               method="levenberg-marquardt")
print(f"compare_memory in {time.perf_counter() - start:.1f} s (with compile); best: "
      f"{comparison.memories[comparison.best]!r}")
print(comparison.table())
