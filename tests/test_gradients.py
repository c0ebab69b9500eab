"""Derivatives of the simulation: closed forms, central differences, both autodiff modes,
vmap/jit consistency and dtypes.

Closed forms (MODEL §4, two equal blocks, the paper's force α = ½, t* = 1, fixed gap):
at T > 2t*, ``adhesion``: ∂X/∂t* = σ·2α(T − 2t*), ∂X/∂α = −σ(T − 2t*)²/2 (±1 and ∓½ at T = 3).
After its release (t_s = 3.2611), ``lagrangian`` has X = X0 + σD(T) with
D = αt*² − α(T − 2t*)²/2, so ∂X/∂t* = σ·2α(T − t*) and ∂X/∂α = σ(t*² − (T − 2t*)²/2)
(±3 and ∓1 at T = 4).
"""

import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_trees_close, central_difference

import jgranular as jg

EPS64 = np.finfo(np.float64).eps
ALPHA, T_STAR = 0.5, 1.0
SCENE = jg.two_blocks(20)
SIGMA = np.where(np.asarray(SCENE.X0) < 0, 1.0, -1.0)


def final_X(alpha, t_star, T, memory="adhesion", quadrature="exact", scene=SCENE):
    traj = jg.simulate(scene, jg.SwitchingForce(alpha, t_star), T, 0.05, save_at=[T],
                       memory=memory, quadrature=quadrature, outputs=("X",))
    return traj.X[-1]


def closed_form(memory, T):
    if memory == "adhesion":
        return SIGMA * 2 * ALPHA * (T - 2 * T_STAR), -SIGMA * (T - 2 * T_STAR) ** 2 / 2
    return SIGMA * 2 * ALPHA * (T - T_STAR), SIGMA * (T_STAR**2 - (T - 2 * T_STAR) ** 2 / 2)


P0 = (jnp.asarray(ALPHA), jnp.asarray(T_STAR))


def test_reverse_mode_matches_closed_form_adhesion():
    # one backward pass of a random functional <c, X(3)>: a full jacrev would vmap the
    # backward scan over 20 cotangents for the same information (all particles of a block
    # share one derivative)
    c = jnp.asarray(np.random.default_rng(0).standard_normal(20))
    g_a, g_t = jax.grad(lambda a, t: jnp.dot(c, final_X(a, t, 3.0)), argnums=(0, 1))(*P0)
    ref_t, ref_a = closed_form("adhesion", 3.0)
    np.testing.assert_allclose(ref_t, SIGMA, atol=1e-15)  # = ±1 at T = 3
    # the derivative of the discrete map is exact here: a few roundings of O(1) terms
    assert float(g_t) == pytest.approx(float(np.dot(c, ref_t)), abs=1e-12)
    assert float(g_a) == pytest.approx(float(np.dot(c, ref_a)), abs=1e-12)


@pytest.mark.parametrize("memory, T", [("adhesion", 3.0), ("lagrangian", 4.0)])
def test_forward_mode_matches_closed_form(memory, T):
    dX_da, dX_dt = jax.jacfwd(final_X, argnums=(0, 1))(*P0, T, memory)
    ref_t, ref_a = closed_form(memory, T)
    np.testing.assert_allclose(np.asarray(dX_dt), ref_t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(dX_da), ref_a, rtol=0, atol=1e-12)
    # and jvp along one direction is the same linear map
    _, tangent = jax.jvp(lambda a, t: final_X(a, t, T, memory), P0,
                         (jnp.asarray(0.3), jnp.asarray(-0.7)))
    np.testing.assert_allclose(np.asarray(tangent), 0.3 * ref_a - 0.7 * ref_t, atol=1e-12)


@pytest.mark.parametrize("memory, T", [("adhesion", 3.0), ("lagrangian", 4.0)])
def test_central_differences_match_closed_form(memory, T):
    eps = np.sqrt(EPS64)  # parameters are O(1)
    fd_t = central_difference(lambda t: final_X(ALPHA, t, T, memory), T_STAR, eps)
    fd_a = central_difference(lambda a: final_X(a, T_STAR, T, memory), ALPHA, eps)
    ref_t, ref_a = closed_form(memory, T)
    # moving t* by eps moves the release 2t* off the time grid by 2eps: the scheme's error
    # there is O(eps²), so FD error is O(eps) ≈ 1e-8, plus round-off |X|·eps_mach/eps ≈ 1e-8
    np.testing.assert_allclose(fd_t, ref_t, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fd_a, ref_a, rtol=0, atol=1e-6)


def test_left_quadrature_has_zero_t_star_derivative():
    """The boolean switch is tested at grid times only: ∂X/∂t* = 0 exactly with "left"."""
    dX_da, dX_dt = jax.jacfwd(final_X, argnums=(0, 1))(*P0, 3.0, "adhesion", "left")
    assert np.all(np.asarray(dX_dt) == 0.0)
    # ... while α still matters (non-vacuous): the first-order release drift, ≈ ∓0.38
    assert np.min(np.abs(np.asarray(dX_da))) > 0.1


# ---------------------------------------------------------------------------------------
# gradients with respect to the initial state


def wave_trap(t, x, p):
    return -p["k"] * (x - p["c"]) + p["a"] * jnp.sin(p["om"] * t + 3.0 * x)


FORCE = jg.FunctionForce(wave_trap, {"k": 2.0, "c": 0.05, "a": 0.3, "om": 2.0})


def loose_scene(seed, n=10):
    """Particles with gaps (so X0 can be perturbed and stay admissible) heading into
    collisions under the trap."""
    return helpers.random_scene(
        np.random.default_rng(seed), n, rho_range=(0.8, 1.5),
        gaps=lambda rng, k: rng.uniform(0.02, 0.1, k),
        U0=lambda rng, X0: -0.8 * X0 + 0.3 * rng.standard_normal(n))


def every_step(scene):
    return jg.simulate(scene, FORCE, 1.0, 0.05, outputs=("X", "U"))


def contact_pattern(traj, scene):
    w = np.asarray(scene.m) / np.asarray(scene.rho_max)
    return np.diff(np.asarray(traj.X), axis=1) <= 0.5 * (w[1:] + w[:-1]) * (1 + 1e-9)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.slow
def test_initial_state_gradients_match_central_differences(seed):
    scene = loose_scene(seed)
    rng = np.random.default_rng(100 + seed)
    cX, cU = jnp.asarray(rng.standard_normal(10)), jnp.asarray(rng.standard_normal(10))
    vX, vU = rng.standard_normal(10), rng.standard_normal(10)

    def loss(X0, U0):
        traj = every_step(scene.replace(X0=X0, U0=U0))
        return jnp.dot(cX, traj.X[-1]) + jnp.dot(cU, traj.U[-1])

    base = every_step(scene)
    pattern = contact_pattern(base, scene)
    assert pattern[-1].sum() >= 3  # pools have formed: the derivative goes through them

    eps = np.sqrt(EPS64) * float(np.max(np.abs(np.asarray(scene.X0))))
    X0, U0 = np.asarray(scene.X0), np.asarray(scene.U0)
    fd = []
    for dX, dU in ((vX, 0 * vU), (0 * vX, vU)):
        vals = []
        for s in (+1, -1):
            pert = scene.replace(X0=X0 + s * eps * dX, U0=U0 + s * eps * dU)
            # FD validity: the same contacts at every step (no event within ±eps)
            np.testing.assert_array_equal(contact_pattern(every_step(pert), pert), pattern)
            vals.append(float(loss(jnp.asarray(pert.X0), jnp.asarray(pert.U0))))
        fd.append((vals[0] - vals[1]) / (2 * eps))

    args = (jnp.asarray(X0), jnp.asarray(U0))
    gX, gU = jax.grad(loss, argnums=(0, 1))(*args)
    _, jX = jax.jvp(loss, args, (jnp.asarray(vX), jnp.zeros(10)))
    _, jU = jax.jvp(loss, args, (jnp.zeros(10), jnp.asarray(vU)))
    # smooth in (X0, U0) for fixed contacts: truncation O(eps²); round-off ≈ |loss|·1e-16/eps
    # ≈ 1e-8; 1e-6 absolute on O(1) directional derivatives
    for ad, ref in ((float(jnp.dot(gX, vX)), fd[0]), (float(jnp.dot(gU, vU)), fd[1]),
                    (float(jX), fd[0]), (float(jU), fd[1])):
        assert ad == pytest.approx(ref, abs=1e-6)
    assert abs(fd[0]) > 1e-2 and abs(fd[1]) > 1e-2


# ---------------------------------------------------------------------------------------
# vmap, jit, dtypes

SAVE = [1.0, 2.0, 3.0]


def frames(scene, force, outputs=("X", "U")):
    traj = jg.simulate(scene, force, 3.0, 0.05, save_at=SAVE, outputs=outputs)
    return tuple(getattr(traj, k) for k in outputs)


ALPHAS = jnp.array([0.5, 0.3, 0.8])
T_STARS = jnp.array([1.0, 0.7, 1.3])


@pytest.mark.slow  # default-suite time (measured 6-14 s each)
def test_vmap_over_forces_equals_loop():
    loop = [frames(SCENE, jg.SwitchingForce(a, t)) for a, t in zip(ALPHAS, T_STARS, strict=True)]
    loop = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *loop)
    # α and t* batched, x_switch shared, through an in_axes prefix with a None leaf. (Built
    # with tree_unflatten: SwitchingForce(0, 0, None) raises, __init__ rejects None.)
    treedef = jax.tree_util.tree_structure(jg.SwitchingForce(0.5, 1.0))
    axes = jax.tree_util.tree_unflatten(treedef, [0, 0, None])
    batched = jax.vmap(lambda f: frames(SCENE, f), in_axes=(axes,))(
        jg.SwitchingForce(ALPHAS, T_STARS, 0.0))
    # batching rules may reorder sums: round-off only
    assert_trees_close(batched, loop, atol=1e-13)
    # the three runs differ (so equality is not trivial)
    assert float(jnp.max(jnp.abs(loop[0][0] - loop[0][1]))) > 1e-2


def test_vmap_over_scenes_equals_loop():
    scenes = [jg.two_blocks(20, gap=g) for g in (0.2048, 0.3, 0.1)]
    force = jg.SwitchingForce(ALPHA, T_STAR)
    loop = jax.tree_util.tree_map(lambda *x: jnp.stack(x),
                                  *[frames(s, force, ("X",)) for s in scenes])
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *scenes)
    assert isinstance(stacked, jg.Scene)
    batched = jax.vmap(lambda s: frames(s, force, ("X",)))(stacked)
    assert_trees_close(batched, loop, atol=1e-13)


def test_jit_equals_eager():
    force = jg.SwitchingForce(ALPHA, T_STAR)
    # X only: the eager run is then the compiled scan of the vmap-over-scenes loop
    eager = frames(SCENE, force, ("X",))
    jitted = jax.jit(frames, static_argnums=(2,))(SCENE, force, ("X",))
    # the outer jit inlines the inner one; XLA may fuse differently: round-off only
    assert_trees_close(jitted, eager, atol=1e-14)


# float32 round-off: |X| ≤ 1.1 and 400 steps of O(1) updates, each rounding at eps32 ≈ 6e-8
# relative: between sqrt(400) and 400 roundings, 1e-6 … 2.4e-5; measured 7e-6 for X and 2.4e-7
# for U and Γ. (float64 with these shapes is the compiled scan of test_exact_solutions.)
@pytest.mark.parametrize("dtype, tol", [(jnp.float32, 5e-5), (jnp.float64, 1e-12)])
@pytest.mark.slow
def test_dtypes(dtype, tol):
    scene = jg.two_blocks(20, dtype=dtype)
    force = jg.SwitchingForce(ALPHA, T_STAR)
    traj = jg.simulate(scene, force, 4.0, 0.01)
    for leaf in (traj.t, traj.X, traj.U, traj.U_free, traj.Gamma):
        assert leaf.dtype == dtype
    exact = jg.exact.two_blocks(scene, force, np.asarray(traj.t, np.float64))
    off = np.abs(np.asarray(traj.t, np.float64) - 0.64) > 1e-6
    assert np.max(np.abs(np.asarray(traj.X, np.float64) - exact.X)) <= tol
    for k in ("U", "Gamma"):
        assert np.max(np.abs(np.asarray(getattr(traj, k), np.float64)[off]
                             - getattr(exact, k)[off])) <= tol
    # derivatives follow the dtype too
    t_star = jnp.asarray(T_STAR, dtype)
    dX = jax.jacfwd(lambda t: final_X(ALPHA, t, 3.0, scene=scene))(t_star)
    assert dX.dtype == dtype
    sigma = np.where(np.asarray(scene.X0) < 0, 1.0, -1.0)
    np.testing.assert_allclose(np.asarray(dX, np.float64), sigma,
                               atol=1e3 * float(jnp.finfo(dtype).eps))


# --------------------------------------------------------------------------- second order


@pytest.mark.slow
def test_hessian_of_the_projection_forward_over_reverse():
    """S is piecewise linear, so the Hessian of ½|S|² is JᵀJ (J the block-average Jacobian);
    jax.hessian (forward over reverse) and jacfwd∘jacfwd reach it through the derivative rule,
    and under vmap (the custom_vmap rules see calls where only tangents are batched)."""
    rng = np.random.default_rng(4)
    y = jnp.asarray(rng.normal(size=15))
    w = jnp.asarray(rng.uniform(0.5, 2.0, 15))

    def loss(y, w):
        return 0.5 * jnp.sum(jg.isotonic_regression(y, w) ** 2)

    J = jax.jacfwd(lambda y: jg.isotonic_regression(y, w))(y)
    assert np.linalg.matrix_rank(np.asarray(J)) < 15  # some pools, or the test is vacuous
    np.testing.assert_allclose(jax.hessian(loss)(y, w), J.T @ J, atol=1e-14)
    np.testing.assert_allclose(jax.jacfwd(jax.jacfwd(loss))(y, w), J.T @ J, atol=1e-14)
    Y = jnp.stack([y, -y])
    H = jax.vmap(jax.hessian(loss), (0, None))(Y, w)
    np.testing.assert_allclose(H[0], J.T @ J, atol=1e-14)
    # second derivative in the weights, against central differences of the gradient
    g = jax.grad(loss, argnums=1)
    eps = 1e-6
    fd = np.stack([(g(y, w + eps * e) - g(y, w - eps * e)) / (2 * eps) for e in np.eye(15)], 1)
    np.testing.assert_allclose(jax.jacfwd(g, argnums=1)(y, w), fd, atol=1e-8)


@pytest.mark.slow
def test_second_derivative_of_a_simulation_in_alpha():
    scene = jg.two_blocks(20)

    def loss(a):
        tr = jg.simulate(scene, jg.SwitchingForce(a, 1.0), 3.0, 0.05, save_at=[2.5, 3.0],
                         outputs=("X",))
        return jnp.sum(tr.X[1:] ** 2)

    d2 = float(jax.jacfwd(jax.grad(loss))(0.45))
    eps = 1e-5
    fd = float(central_difference(jax.grad(loss), 0.45, eps))
    assert abs(d2) > 1.0 and d2 == pytest.approx(fd, rel=1e-6)
