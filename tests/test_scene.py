"""Scene builders against independent references, validation errors, pytree behaviour."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

import jgranular as jg


@pytest.mark.parametrize("n, lengths, gap, density", [
    (30, (1.0, 0.5), 0.3, 1.0),
    (2000, (1.0, 1.0), 0.2048, 1.0),
    (7, (0.4, 1.0), 0.0, 0.6),
])
def test_two_blocks_geometry(n, lengths, gap, density):
    L1, L2 = lengths
    s = jg.two_blocks(n, lengths, gap, density)
    n1 = int(round(n * L1 / (L1 + L2)))  # n split in proportion to the lengths
    n2 = n - n1
    X0, m = np.asarray(s.X0), np.asarray(s.m)
    # particles at the centres of equal cells tiling [−g/2 − L1, −g/2] and [g/2, g/2 + L2]
    left = np.linspace(-gap / 2 - L1, -gap / 2, n1 + 1)
    right = np.linspace(gap / 2, gap / 2 + L2, n2 + 1)
    centres = np.concatenate([0.5 * (left[1:] + left[:-1]), 0.5 * (right[1:] + right[:-1])])
    np.testing.assert_allclose(X0, centres, rtol=0, atol=1e-14)
    np.testing.assert_allclose(m[:n1], density * L1 / n1, rtol=1e-15)
    np.testing.assert_allclose(m[n1:], density * L2 / n2, rtol=1e-15)
    assert float(s.mass) == pytest.approx(density * (L1 + L2), rel=1e-13)
    assert s.n == n and s.rho_max is None
    np.testing.assert_array_equal(np.asarray(s.U0), 0.0)
    if L1 == L2:
        assert jg.exact.block_gap(s) == pytest.approx(gap, abs=1e-13)


def test_two_blocks_dtype_and_rho_max():
    s = jg.two_blocks(10, dtype=jnp.float32, rho_max=2.0)
    for leaf in jax.tree_util.tree_leaves(s):
        assert leaf.dtype == jnp.float32
    assert float(s.rho_max) == 2.0
    with pytest.raises(ValueError, match="maximal density"):
        jg.two_blocks(10, rho_max=0.5)  # density 1 > ρ* = 0.5
    with pytest.raises(ValueError):
        jg.two_blocks(10, gap=-0.1)
    with pytest.raises(TypeError):
        jg.two_blocks(10.0)


def bump(x):
    return 1.0 + 0.5 * np.sin(3.0 * x) + 0.3 * x


def test_from_density_midpoint_quantiles():
    a, b, n = 0.0, 2.0, 25
    s = jg.from_density(bump, (a, b), n, rho_max=10.0)  # ρ0 ≤ 2.1 < ρ*
    total = quad(bump, a, b, epsabs=1e-13, epsrel=1e-13)[0]
    F = lambda x: quad(bump, a, x, epsabs=1e-13, epsrel=1e-13)[0]  # noqa: E731
    targets = (np.arange(n) + 0.5) * total / n
    ref = np.array([brentq(lambda x, c=c: F(x) - c, a, b, xtol=1e-15) for c in targets])
    # both solve F(x) = target to ~1e-15; the density is O(1)
    np.testing.assert_allclose(np.asarray(s.X0), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.m), total / n, rtol=1e-13)


def test_from_density_velocity_and_rho_max_sampling():
    s = jg.from_density(bump, (0.0, 2.0), 12, u0=lambda x: x**2, rho_max=lambda x: 5.0 + x)
    X0 = np.asarray(s.X0)
    np.testing.assert_allclose(np.asarray(s.U0), X0**2, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(s.rho_max), 5.0 + X0, rtol=1e-15)
    s2 = jg.from_density(bump, (0.0, 2.0), 12, u0=0.25, rho_max=7.0)
    with pytest.raises(ValueError, match="maximal density"):
        jg.from_density(bump, (0.0, 2.0), 12)  # ρ0 up to 2.1 > the default ρ* = 1
    np.testing.assert_array_equal(np.asarray(s2.U0), 0.25)
    assert np.shape(s2.rho_max) == ()
    with pytest.raises(ValueError):
        jg.from_density(bump, (2.0, 0.0), 12)
    with pytest.raises(TypeError):
        jg.from_density(1.0, (0.0, 1.0), 12)


def test_heterogeneous_scene():
    n = 400
    s = jg.heterogeneous(n)
    X0 = np.asarray(s.X0)
    # ρ* is carried per particle: ρ*_0 sampled at the initial positions
    np.testing.assert_allclose(np.asarray(s.rho_max),
                               1 + 0.2 * (1 - np.cos(2 * np.pi * (X0 - 0.5))), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(s.m), 0.96 / n, rtol=1e-13)  # total mass 0.96
    # midpoint quantiles of ρ_0 = 0.8ρ*_0: F(X0_k) = (k + ½)·0.96/n, F in closed form
    F = 0.8 * (1.2 * X0 - (0.1 / np.pi) * np.sin(2 * np.pi * (X0 - 0.5)))
    np.testing.assert_allclose(F, (np.arange(n) + 0.5) * 0.96 / n, rtol=0, atol=1e-14)
    # symmetric about ½
    np.testing.assert_allclose(X0 + X0[::-1], 1.0, atol=1e-14)


# ---------------------------------------------------------------------------------------
# validation


def test_overlap_escape_hatch_projects():
    m, X0 = np.array([1.0, 1.0, 1.0]), np.array([0.0, 0.5, 3.0])
    s = jg.Scene(m, X0, np.zeros(3), project=True)
    # the m-weighted projection of the overlapping pair: centred on 0.25, one unit apart
    np.testing.assert_allclose(np.asarray(s.X0), [-0.25, 0.75, 3.0], atol=1e-15)
    np.testing.assert_allclose(np.asarray(s.X0), np.asarray(jg.project(X0, m)), atol=1e-15)


def test_replace_revalidates():
    # (the constructor's checks, with their messages, are in test_validation.py)
    with pytest.raises(ValueError, match="replace|sorted|density"):
        jg.Scene([1.0, 1.0], [0.0, 1.0], [0.0, 0.0]).replace(X0=jnp.array([0.0, 0.9]))


# ---------------------------------------------------------------------------------------
# pytree


@pytest.mark.parametrize("rho_max", [None, 2.0, [1.5, 2.5, 3.5]])
def test_pytree_round_trip(rho_max):
    s = jg.Scene([0.1, 0.2, 0.3], [0.0, 1.0, 2.0], [1.0, -1.0, 0.5], rho_max=rho_max)
    leaves, treedef = jax.tree_util.tree_flatten(s)
    assert len(leaves) == (3 if rho_max is None else 4)
    back = jax.tree_util.tree_unflatten(treedef, leaves)
    assert isinstance(back, jg.Scene)
    for name in ("m", "X0", "U0"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(s, name)))
    assert (back.rho_max is None) == (rho_max is None)
    # through jit and tree_map the structure survives
    doubled = jax.jit(lambda sc: jax.tree_util.tree_map(lambda x: 2 * x, sc))(s)
    assert isinstance(doubled, jg.Scene)
    np.testing.assert_allclose(np.asarray(doubled.X0), 2 * np.asarray(s.X0))
    assert jax.tree_util.tree_structure(doubled) == treedef
