"""Walls: the Scene field, its validation, the bounded projection in every memory model, and
the invariants (ρ ≤ ρ*, inside the walls, Γ ≤ 0 and 0 at free edges, momentum while no
wall is touched), gradients through the walls and vmap over walled scenes.

The exact solutions at a wall (one particle, the column on a floor) are in
``test_exact_walls.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental import checkify

import jgranular as jg
from jgranular import _memory as mem

MEMORIES = ("adhesion", "lagrangian", "none")
ONE = dict(m=[1.0], X0=[1.0], U0=[0.0])


# ---------------------------------------------------------------- the Scene field

def test_default_no_walls_and_structure():
    s = jg.Scene(**ONE)
    assert s.walls == (None, None) and not s.has_walls
    assert jg.Scene(**ONE, walls=(None, None)).walls == (None, None)
    w = jg.Scene(**ONE, walls=(0.0, None))
    assert w.has_walls and w.walls[1] is None and float(w.walls[0]) == 0.0
    # a wall is a leaf, a missing wall is structure
    assert len(jax.tree_util.tree_leaves(w)) == len(jax.tree_util.tree_leaves(s)) + 1
    back = jax.tree_util.tree_unflatten(*reversed(jax.tree_util.tree_flatten(w)))
    assert float(back.walls[0]) == 0.0 and back.walls[1] is None
    assert "walls=(0, None)" in repr(w)
    assert w.replace(X0=jnp.array([2.0])).walls[1] is None


@pytest.mark.parametrize(
    "walls, exc, words",
    [
        ((np.nan, None), ValueError, ["left wall must be finite", "nan"]),
        ((None, np.inf), ValueError, ["right wall must be finite", "inf"]),
        ((2.0, 0.0), ValueError, ["ordered", "left = 2.0", "right = 0.0"]),
        ((0.0, 0.5), ValueError, ["no room", "need a length 1.0", "0.5 apart"]),
        ((0.6, None), ValueError, ["inside the walls", "particle 0", "left wall 0.6"]),
        ((None, 1.4), ValueError, ["inside the walls", "last particle", "right wall 1.4"]),
        ((0.0,), TypeError, ["Scene.walls", "pair"]),
        ("ab", TypeError, ["Scene.walls", "pair"]),
        (("a", None), TypeError, ["left wall must be a real number"]),
        (([0.0, 1.0], None), ValueError, ["left wall must be a scalar"]),
    ],
)
def test_bad_walls_are_named(walls, exc, words):
    with pytest.raises(exc) as info:
        jg.Scene(**ONE, walls=walls)
    for w in words:
        assert w in str(info.value), (w, str(info.value))


def test_walls_touching_to_round_off_are_accepted():
    # particle 0 exactly on the floor, the last exactly under the ceiling, zero room left
    s = jg.Scene(m=[0.3, 0.7], X0=[0.15, 0.65], U0=[0.0, 0.0], walls=(0.0, 1.0))
    assert s.has_walls
    f = 0.1 + 0.2  # 0.30000000000000004: within round-off
    jg.Scene(m=[1.0], X0=[f + 0.5], U0=[0.0], walls=(0.3, None))


def test_project_true_respects_walls():
    s = jg.Scene(m=[1.0, 1.0], X0=[-0.5, 0.2], U0=[0.0, 0.0], walls=(0.0, None), project=True)
    np.testing.assert_allclose(np.asarray(s.X0), [0.5, 1.5], atol=1e-15)


def test_traced_walls_under_checkify():
    def run(left):
        s = jg.Scene(jnp.ones(1), jnp.array([1.0]), jnp.zeros(1), walls=(left, None))
        return jg.simulate(s, jg.ZeroForce(), 0.1, 0.1, validate="checkify").X
    err, _ = checkify.checkify(jax.jit(run))(0.0)
    err.throw()
    err, _ = checkify.checkify(jax.jit(run))(0.7)
    with pytest.raises(checkify.JaxRuntimeError, match="inside the walls"):
        err.throw()


def test_traced_scene_rebuilt_with_bad_walls_is_rejected_eagerly():
    s = jg.Scene(**ONE, walls=(0.0, None))
    leaves, treedef = jax.tree_util.tree_flatten(s)
    bad = jax.tree_util.tree_unflatten(treedef, leaves[:-1] + [jnp.asarray(0.9)])
    with pytest.raises(ValueError, match="inside the walls"):
        jg.simulate(bad, jg.ZeroForce(), 0.1, 0.1)
    bad = jax.tree_util.tree_unflatten(treedef, leaves[:-1] + [jnp.zeros(2)])
    with pytest.raises(ValueError, match="left wall must be a scalar"):
        jg.simulate(bad, jg.ZeroForce(), 0.1, 0.1)


def test_system_bounds():
    s = jg.Scene(m=[0.2, 0.4], X0=[1.0, 2.0], U0=[0.0, 0.0], rho_max=2.0, walls=(0.5, 3.0))
    sys_ = mem.system(s)
    # S_0 ≥ lo ⟺ X_0 − w_0/2 ≥ left; S_1 ≤ hi ⟺ X_1 + w_1/2 ≤ right (w = m/ρ*)
    assert float(sys_.lo + sys_.Xt[0]) == pytest.approx(0.5 + 0.05, abs=1e-15)
    assert float(sys_.hi + sys_.Xt[1]) == pytest.approx(3.0 - 0.1, abs=1e-15)
    free = mem.system(jg.Scene(**ONE))
    assert float(free.lo) == -np.inf and float(free.hi) == np.inf


# ---------------------------------------------------------------- the bounded projection

def _bounded_reference(z, m, lo, hi):
    """Brute force: the mass-weighted projection onto lo ≤ S non-decreasing ≤ hi by a dense
    QP (scipy), independent of the PAV kernel and of clipping."""
    from scipy.optimize import minimize

    n = len(z)
    cons = [{"type": "ineq", "fun": lambda s, i=i: s[i + 1] - s[i]} for i in range(n - 1)]
    cons += [{"type": "ineq", "fun": lambda s: s[0] - lo},
             {"type": "ineq", "fun": lambda s: hi - s[-1]}]
    res = minimize(lambda s: 0.5 * np.sum(m * (s - z) ** 2), np.clip(np.sort(z), lo, hi),
                   jac=lambda s: m * (s - z), constraints=cons, method="SLSQP",
                   options={"ftol": 1e-14, "maxiter": 500})
    return res.x


def test_bounded_projection_matches_a_qp():
    rng = np.random.default_rng(0)
    for _ in range(5):
        n = 12
        z, m = rng.normal(size=n), rng.uniform(0.5, 2.0, n)
        sys_ = mem.System(jnp.asarray(m), jnp.zeros(n), None, jnp.asarray(-0.4), jnp.asarray(0.5))
        S, pools = mem.project(sys_, jnp.asarray(z))
        np.testing.assert_allclose(np.asarray(S), _bounded_reference(z, m, -0.4, 0.5), atol=1e-6)
        at_lo, at_hi = (np.asarray(a) for a in mem.wall_masks(pools))
        np.testing.assert_array_equal(at_lo, np.asarray(S) == -0.4)
        np.testing.assert_array_equal(at_hi, np.asarray(S) == 0.5)


def test_tangent_velocity_at_walls_is_a_cone_projection():
    # a pool on the left wall keeps only what moves right; on the right wall, what moves left
    m = jnp.ones(4)
    sys_ = mem.System(m, jnp.zeros(4), None, jnp.asarray(0.0), jnp.asarray(1.0))
    pools = mem.Pools(jnp.array([True, False, True, False]), jnp.array(True), jnp.array(True))
    U = mem.tangent_velocity(sys_, jnp.array([-1.0, 3.0, 2.0, -4.0]), pools)
    np.testing.assert_allclose(np.asarray(U), [0.0, 3.0, -1.0, -1.0])
    U = mem.tangent_velocity(sys_, jnp.array([-3.0, 1.0, 2.0, 1.0]), pools)
    np.testing.assert_allclose(np.asarray(U), [0.0, 1.0, 0.0, 0.0])


# ---------------------------------------------------------------- invariants in every model

def _box(n=40, seed=1):
    """Random particles in a box [0, 1] at density ≤ ρ* = 1, random velocities."""
    rng = np.random.default_rng(seed)
    m = np.full(n, 0.5 / n)
    gaps = rng.uniform(0.0, 1.0, n + 1)
    gaps = gaps / gaps.sum() * 0.5  # free space 0.5 split at random
    edges = np.cumsum(gaps[:-1]) + np.arange(n) * m[0]
    X0 = edges + 0.5 * m
    return jg.Scene(m, X0, rng.normal(size=n), walls=(0.0, 1.0))


def _inside(traj, scene, tol=1e-12):
    w = np.asarray(scene.m)
    X = np.asarray(traj.X)
    left, right = (None if v is None else float(v) for v in scene.walls)
    if left is not None:
        assert np.all(X[:, 0] - 0.5 * w[0] >= left - tol)
    if right is not None:
        assert np.all(X[:, -1] + 0.5 * w[-1] <= right + tol)
    excess = np.asarray(jg._observables.relative_density_excess(traj.X, scene.m))
    assert np.all(excess <= 1e-9)


@pytest.mark.parametrize("memory", MEMORIES)
@pytest.mark.slow
def test_box_invariants(memory):
    scene = _box()
    f = jg.SwitchingForce(2.0, 0.6, x_switch=0.5)
    traj = jg.simulate(scene, f, 1.5, 0.01, memory=memory)
    _inside(traj, scene)
    G = np.asarray(traj.Gamma)
    W = np.asarray(traj.wall_reaction)
    assert W.shape == (traj.t.shape[0], 2)
    if memory == "none":
        assert np.all(G == 0) and np.all(W == 0)
        return
    if memory == "adhesion":
        assert G.max() <= 1e-12 and W.max() <= 1e-12
    assert W.min() < -1e-3  # the walls are hit
    # Γ = 0 at every free edge: the right edge of a pool's last cell not on the right wall
    for k in range(len(traj.t)):
        pools = mem.initial_pools(mem.system(scene), jnp.asarray(traj.X[k]) - mem.system(scene).Xt)
        starts = np.asarray(pools.starts)
        last = np.append(starts[1:], True)
        free_edge = last.copy()
        if bool(pools.right):
            free_edge[-1] = False
        assert np.all(np.abs(G[k][free_edge]) <= 1e-12), (k, G[k][free_edge])


@pytest.mark.parametrize("memory", MEMORIES)
@pytest.mark.slow
def test_momentum_conserved_while_no_wall_is_touched(memory):
    # walls far away: the same run as without walls, and momentum to round-off
    base = jg.two_blocks(40)
    far = base.replace(walls=(-5.0, 5.0))
    f = jg.SwitchingForce(0.5, 1.0)
    a = jg.simulate(base, f, 3.0, 0.05, memory=memory)
    b = jg.simulate(far, f, 3.0, 0.05, memory=memory)
    for k in ("X", "U", "Gamma"):  # two compiled programs: equal to round-off, not bitwise
        np.testing.assert_allclose(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)),
                                   rtol=0, atol=1e-13)
    p, p_free = jg.momentum(b, far)
    np.testing.assert_allclose(np.asarray(p), np.asarray(p_free), atol=1e-13)
    np.testing.assert_array_equal(np.asarray(b.wall_reaction), 0.0)


# ---------------------------------------------------------------- derivatives and vmap

def _floor_final(left, X0, memory, dt=0.05):
    n = X0.shape[0]
    s = jg.Scene(jnp.full(n, 0.1), X0, jnp.zeros(n), walls=(left, None))
    g = jg.FunctionForce(lambda t, x, p: -p + 0 * x, 1.0, position_dependent=False)
    traj = jg.simulate(s, g, 0.8, dt, memory=memory, save_at=[0.8], validate="none")
    return jnp.sum(traj.X[-1] * jnp.arange(1, n + 1)) + jnp.sum(traj.U[-1] ** 2)


@pytest.mark.parametrize("memory", MEMORIES)
@pytest.mark.slow
def test_gradients_through_walls_match_finite_differences(memory):
    X0 = jnp.array([0.35, 0.6, 0.85, 1.3])
    left = 0.1
    gl, gx = jax.grad(_floor_final, argnums=(0, 1))(left, X0, memory)
    eps = 1e-6
    fd = (_floor_final(left + eps, X0, memory) - _floor_final(left - eps, X0, memory)) / (2 * eps)
    assert float(gl) == pytest.approx(float(fd), abs=1e-6)
    assert abs(float(gl)) > 0.5  # the pile moves with the floor
    e = jnp.zeros(4).at[3].set(eps)
    fdx = (_floor_final(left, X0 + e, memory) - _floor_final(left, X0 - e, memory)) / (2 * eps)
    assert float(gx[3]) == pytest.approx(float(fdx), abs=1e-6)
    # forward mode agrees with reverse mode
    _, jl = jax.jvp(lambda L: _floor_final(L, X0, memory), (left,), (1.0,))
    assert float(jl) == pytest.approx(float(gl), abs=1e-10)


@pytest.mark.parametrize("memory", MEMORIES)
@pytest.mark.slow
def test_vmap_over_walled_scenes(memory):
    lefts = jnp.array([0.0, 0.05, 0.1])
    X0 = jnp.array([0.35, 0.6, 0.85, 1.3])

    def final(left):
        s = jg.Scene(jnp.full(4, 0.1), X0, jnp.zeros(4), walls=(left, None))
        g = jg.FunctionForce(lambda t, x, p: -p + 0 * x, 1.0, position_dependent=False)
        return jg.simulate(s, g, 2.0, 0.1, memory=memory, save_at=[2.0], validate="none").X[-1]

    batched = jax.vmap(final)(lefts)
    for k, L in enumerate(lefts):
        np.testing.assert_allclose(np.asarray(batched[k]), np.asarray(final(L)), atol=1e-14)
    # all landed: packed on each floor
    np.testing.assert_allclose(np.asarray(batched[:, 0]), np.asarray(lefts) + 0.05, atol=1e-12)
