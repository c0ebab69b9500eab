"""Invariants of the scheme on random scenes, checked at every saved step.

Random masses, random per-particle ρ*, random admissible positions with congested runs,
random velocities (so particles collide), random forces (the switching force and a
position- and time-dependent FunctionForce). Contacts are detected here from the positions
alone, independently of the library's pools.
"""

import helpers
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import isotonic_regression as scipy_isotonic

import jgranular as jg
from jgranular._observables import relative_density_excess

N = 24  # one size, one time grid: each (force kind, memory) compiles once
T_FINAL, DT = 1.5, 0.05
HYP = settings(max_examples=10, deadline=None, database=None, derandomize=True)


def random_scene(seed, p_congested, sticky=False):
    return helpers.random_scene(
        np.random.default_rng(seed), N, rho_range=None if sticky else (0.5, 2.0),
        gaps=lambda rng, k: np.where(rng.random(k) < p_congested, 0.0,
                                     rng.exponential(1.0 / N, k)),
        # O(1) speeds over T = 1.5 on a ~1.5 wide scene: collisions
        U0=lambda rng, X0: rng.standard_normal(N))


def wave_trap(t, x, p):
    return -p["k"] * (x - p["c"]) + p["a"] * jnp.sin(p["om"] * t + 3.0 * x)


def random_force(kind, seed, scene):
    rng = np.random.default_rng(seed + 1)
    X0 = np.asarray(scene.X0)
    if kind == "switching":
        return jg.SwitchingForce(rng.uniform(0, 1.5), rng.uniform(0, T_FINAL),
                                 rng.uniform(X0.min(), X0.max()))
    params = {k: jnp.asarray(v) for k, v in
              dict(k=rng.uniform(0, 4), c=rng.uniform(-0.3, 0.3), a=rng.uniform(0, 1),
                   om=rng.uniform(0, 6)).items()}
    return jg.FunctionForce(wave_trap, params)


def contacts(X, m, rho):
    """Touching neighbour pairs [T, n−1]: spacing equal to the compressed one (to 1e-9 rel.).

    Inside a pool the spacing is exact up to the round-off of X = S + X̃ (≲ 1e-13 relative here);
    separated particles are O(1/N) apart, so the threshold is unambiguous.
    """
    w = np.asarray(m) / np.asarray(rho)
    need = 0.5 * (w[1:] + w[:-1])
    return np.diff(X, axis=-1) <= need * (1 + 1e-9)


def check_invariants(scene, traj, memory):
    m = np.asarray(scene.m)
    rho = np.asarray(scene.rho_max)
    X, U, Uf, G = (np.asarray(a) for a in (traj.X, traj.U, traj.U_free, traj.Gamma))
    w = m / rho
    need = 0.5 * (w[1:] + w[:-1])
    scale = np.sum(m * np.abs(Uf), axis=1, keepdims=True) + 1e-300  # momentum scale per frame

    # ordered positions and ρ ≤ ρ*: X_{i+1} − X_i ≥ (w_i + w_{i+1})/2 up to round-off of X
    assert np.all(np.diff(X, axis=1) > 0)
    assert np.max(need / np.diff(X, axis=1)) - 1 <= 1e-12
    assert float(jnp.max(relative_density_excess(traj.X, scene.m, scene.rho_max))) <= 1e-12

    # the projections conserve momentum: Σ m U = Σ m U_free (pool sums, round-off 1e-13 rel.)
    p, p_free = (np.asarray(a) for a in jg.momentum(traj, scene))
    np.testing.assert_allclose(p, np.sum(m * U, axis=1), rtol=1e-13, atol=1e-15)
    assert np.all(np.abs(p - p_free) <= 1e-13 * scale[:, 0])

    touch = contacts(X, m, rho)
    isolated = np.ones_like(X, bool)
    isolated[:, :-1] &= ~touch
    isolated[:, 1:] &= ~touch
    # off congested pools nothing happens: U = U_free and Γ = 0, both exactly
    assert np.all(G[isolated] == 0)
    assert np.all(U[isolated] == Uf[isolated])
    # Γ at the last particle of every contact group (a union of whole pools) is the group's
    # total momentum change: 0 in both memory models
    last = np.zeros_like(X, bool)  # particle j + 1 ends a group when pair j touches, j + 1 not
    last[:, 1:] = touch & ~np.concatenate([touch[:, 1:], np.zeros_like(touch[:, :1])], axis=1)
    assert np.all(np.abs(G[last]) <= 1e-13 * np.broadcast_to(scale, G.shape)[last])
    if memory == "adhesion":
        # Γ ≤ 0 (to round-off) and the velocity is in the tangent cone: touching pairs do not
        # approach, U_{i+1} ≥ U_i
        assert np.all(G <= 1e-13 * scale)
        dU = np.diff(U, axis=1)
        assert np.all(dU[touch] >= -1e-13 * np.broadcast_to(scale, dU.shape)[touch])
    return touch


@pytest.mark.parametrize("memory", ["adhesion", "lagrangian"])
@pytest.mark.parametrize("kind", ["switching", "function"])
@HYP
@given(seed=st.integers(0, 2**31 - 1), p_congested=st.sampled_from([0.0, 0.5, 0.9]))
@pytest.mark.slow
def test_invariants_random_scenes(kind, memory, seed, p_congested):
    scene = random_scene(seed, p_congested)
    force = random_force(kind, seed, scene)
    traj = jg.simulate(scene, force, T_FINAL, DT, memory=memory)
    touch = check_invariants(scene, traj, memory)
    assert traj.X.shape == (int(round(T_FINAL / DT)) + 1, N)
    if p_congested == 0.9:
        assert touch[0].sum() >= 10  # congested runs really are present at t = 0


@pytest.mark.slow  # default-suite time (measured 6-14 s each)
def test_some_scene_collides_and_lagrangian_gamma_can_be_positive():
    """Non-vacuity: the random scenes do collide, and for "lagrangian" Γ > 0 does occur
    (MODEL §5.1), so the adhesion-only Γ ≤ 0 check is not trivially true."""
    seen_collision = seen_positive = False
    for seed in range(6):
        scene = random_scene(seed, 0.0)
        force = random_force("switching", seed, scene)
        traj = jg.simulate(scene, force, T_FINAL, DT, memory="lagrangian")
        touch = check_invariants(scene, traj, "lagrangian")
        seen_collision |= bool(touch[1:].any())
        seen_positive |= bool(np.max(np.asarray(traj.Gamma)) > 1e-6)
    assert seen_collision and seen_positive


@pytest.mark.parametrize("memory", ["adhesion", "lagrangian"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sticky_particles_are_a_projected_free_flight(memory, seed):
    """ρ* = ∞, f = 0: X_t = P(X0 + t·U0), P the m-weighted isotonic regression (MODEL §2).

    f = 0 as the wave trap with zero parameters (exactly 0.0), which reuses the compiled scan
    of the random-scene tests; ZeroForce itself runs in test_eulerian.
    """
    scene = random_scene(seed, 0.0, sticky=True)
    zero = jg.FunctionForce(wave_trap, {k: jnp.asarray(0.0) for k in ("k", "c", "a", "om")})
    traj = jg.simulate(scene, zero, T_FINAL, DT, memory=memory)
    t = np.asarray(traj.t)
    m, X0, U0 = (np.asarray(a) for a in (scene.m, scene.X0, scene.U0))
    ref = np.stack([scipy_isotonic(X0 + tk * U0, weights=m).x for tk in t])
    np.testing.assert_allclose(np.asarray(traj.X), ref, rtol=0, atol=1e-13)
    # the particles do stick: by T the free flight has crossed many times
    assert np.sum(np.diff(ref[-1]) < 1e-12) >= 5
    # momentum conserved, U_free never changes (no force), and ordering holds
    p, p_free = jg.momentum(traj, scene)
    np.testing.assert_allclose(np.asarray(p), np.dot(m, U0), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(p_free), np.dot(m, U0), rtol=1e-13)
    assert np.all(np.asarray(traj.U_free) == U0)
    assert np.all(np.diff(np.asarray(traj.X), axis=1) >= 0)
