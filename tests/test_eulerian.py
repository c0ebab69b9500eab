"""Eulerian fields: ρ = ρ* inside congested blocks, ρ ≤ ρ*, fields aligned with the trajectory.

The simulations use the same shapes and options as test_exact_solutions, so a whole-suite run
reuses their compiled scans.
"""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jgranular as jg

# one compiled computation per shape instead of op-by-op dispatch (compile time)
eulerian = jax.jit(jg.eulerian)


def touching(X, m, rho_max):
    w = np.asarray(m) / np.asarray(rho_max)
    return np.diff(X, axis=-1) <= 0.5 * (w[1:] + w[:-1]) * (1 + 1e-9)


def test_two_blocks_fields():
    scene = jg.two_blocks(200)
    traj = jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), 4.0, 0.05)
    f = eulerian(traj, scene)
    T, n = traj.X.shape
    for a in (f.x, f.edges, f.rho, f.rho_max, f.u, f.gamma):
        assert a.shape == (T, n)
    assert f.left.shape == (T,)
    np.testing.assert_array_equal(np.asarray(f.x), np.asarray(traj.X))
    np.testing.assert_array_equal(np.asarray(f.u), np.asarray(traj.U))
    np.testing.assert_array_equal(np.asarray(f.gamma), np.asarray(traj.Gamma))
    np.testing.assert_array_equal(np.asarray(f.rho_max), 1.0)

    rho, t = np.asarray(f.rho), np.asarray(traj.t)
    # ρ ≤ ρ* everywhere (cell widths are ≥ m/ρ* up to the round-off of X, ~1e-13 relative)
    assert rho.max() <= 1 + 1e-12
    # at t = 0 each block is congested: ρ = ρ* in every cell except the two facing the gap
    inner = np.ones(n, bool)
    inner[[99, 100]] = False
    np.testing.assert_allclose(rho[0, inner], 1.0, rtol=1e-12)
    assert rho[0, 99] < 0.9 and rho[0, 100] < 0.9
    # stuck as one block on [t_c, 2t*] = [0.64, 2]: ρ = ρ* in every cell, and the cells tile
    # [−1, 1] exactly (the merged block is centred, total length L1 + L2 = 2)
    stuck = (t > 0.7) & (t <= 2.0)
    np.testing.assert_allclose(rho[stuck], 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(f.left)[stuck], -1.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(f.edges)[stuck, -1], 1.0, atol=1e-12)
    # cells tile the line: each left edge is the previous right edge, widths positive
    widths = np.diff(np.concatenate([np.asarray(f.left)[:, None], np.asarray(f.edges)], 1), axis=1)
    assert widths.min() > 0


def test_heterogeneous_fields():
    n = 250
    scene = jg.heterogeneous(n)
    force = jg.SwitchingForce(0.5, jnp.inf, x_switch=0.5)
    traj = jg.simulate(scene, force, 0.7, 0.05, save_at=list(np.linspace(0.05, 0.7, 14)))
    f = eulerian(traj, scene)
    X = np.asarray(traj.X)
    ratio = np.asarray(f.rho) / np.asarray(f.rho_max)
    np.testing.assert_allclose(np.asarray(f.rho_max),
                               np.broadcast_to(np.asarray(scene.rho_max), X.shape), rtol=0)
    assert ratio.max() <= 1 + 1e-12
    touch = touching(X, scene.m, scene.rho_max)
    pad = np.zeros((X.shape[0], 1), bool)
    both = np.concatenate([pad, touch], 1) & np.concatenate([touch, pad], 1)
    neither = ~np.concatenate([pad, touch], 1) & ~np.concatenate([touch, pad], 1)
    # inside the congested zone (both neighbours in contact): ρ = ρ*, the per-particle ρ*
    np.testing.assert_allclose(ratio[both], 1.0, rtol=1e-12)
    assert both[-1].sum() > 0.5 * n  # the zone is large by t = 0.7
    # free particles away from the zone keep ρ = 0.8ρ* (rigid translation), up to the O(N⁻²)
    # error of locating ρ from particle spacings: 1.2e-5 at N = 250
    free = neither.copy()
    free[:, 1:] &= neither[:, :-1]
    free[:, :-1] &= neither[:, 1:]
    assert free[0].all() and free[5].sum() > 10
    np.testing.assert_allclose(ratio[free], 0.8, atol=5e-5)


def test_single_frame_and_sticky():
    Frame = collections.namedtuple("Frame", "X U Gamma")
    scene = jg.Scene([1.0, 1.0], [0.0, 1.0], [1.0, -1.0], rho_max=np.inf)
    traj = jg.simulate(scene, jg.ZeroForce(), 1.0, 0.25)
    f = eulerian(traj, scene)
    # ρ* = ∞: gaps split in half; two unit masses 1 − 2t apart, then merged (a Dirac: ρ = ∞)
    rho = np.asarray(f.rho)
    np.testing.assert_allclose(rho[:2], [[1.0, 1.0], [2.0, 2.0]], rtol=1e-15)
    assert np.all(np.isinf(rho[2:])) and np.all(np.isfinite(np.asarray(f.left)))
    one = eulerian(Frame(traj.X[1], traj.U[1], traj.Gamma[1]), scene)
    assert one.rho.shape == (2,) and one.left.shape == ()
    np.testing.assert_allclose(np.asarray(one.rho), rho[1], rtol=1e-15)


@pytest.mark.parametrize("n", [1, 2])
def test_tiny_scenes(n):
    scene = jg.Scene(np.full(n, 0.5), np.arange(n) * 1.0, np.zeros(n))
    f = eulerian(jg.simulate(scene, jg.ZeroForce(), 0.1, 0.1), scene)
    # one particle: a cell of its compressed width; two 1 apart: each cell 1 wide
    expected = 1.0 if n == 1 else 0.5
    np.testing.assert_allclose(np.asarray(f.rho), expected, rtol=1e-15)
