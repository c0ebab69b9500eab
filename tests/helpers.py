"""Helpers shared by the tests: finite differences, pytree comparisons, scene makers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jgranular as jg


def central_difference(f, x, eps, direction=1.0):
    """(f(x + eps·d) − f(x − eps·d)) / (2 eps), as numpy: the derivative of f at x along d.

    Truncation error O(eps²·f'''), round-off about eps_mach·|f| / eps: choose eps near
    eps_mach^(1/3)·|x| for smooth f, larger where f is piecewise linear.
    """
    return (np.asarray(f(x + eps * direction)) - np.asarray(f(x - eps * direction))) / (2 * eps)


def assert_trees_close(a, b, *, atol=0.0, rtol=0.0):
    """The two pytrees have the same structure and leaf-wise equal values within atol/rtol
    (both 0: bitwise equal)."""
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        if atol == 0 and rtol == 0:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        else:
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


def positions_with_gaps(m, rho_max, gaps):
    """Sorted positions, centred on 0, whose neighbours are ``gaps`` [n−1] further apart than
    touching (gap 0: the pair is congested, ρ = ρ* between them)."""
    w = np.asarray(m) / np.asarray(rho_max)
    X0 = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) + np.asarray(gaps))])
    return X0 - X0.mean()


def random_scene(rng, n, *, rho_range=(0.5, 2.0), gaps, U0):
    """A scene of n particles with masses ~ U(0.5, 1.5)/n, ρ* ~ U(rho_range) (``None``: no
    maximal density, i.e. ρ* = inf), ``gaps(rng, n − 1)`` between neighbours and
    ``U0(rng, X0)`` the initial velocities."""
    m = rng.uniform(0.5, 1.5, n) / n
    rho = np.full(n, np.inf) if rho_range is None else rng.uniform(*rho_range, n)
    X0 = positions_with_gaps(m, rho, gaps(rng, n - 1))
    return jg.Scene(m, X0, U0(rng, X0), rho)


def free_flight_run(n=12):
    """Two blocks in free flight (before contact) as simulate gives them, built by hand (no
    compilation): ``(scene, Trajectory)`` with 5 frames on t ∈ [0, 0.5]."""
    s = jg.two_blocks(n)
    t = np.linspace(0.0, 0.5, 5)
    sigma = np.where(np.asarray(s.X0) < 0, 1.0, -1.0)
    X = np.asarray(s.X0) + sigma * 0.25 * t[:, None] ** 2
    U = sigma * 0.5 * t[:, None]
    return s, jg.Trajectory(t=jnp.asarray(t), X=jnp.asarray(X), U=jnp.asarray(U),
                            U_free=jnp.asarray(U), Gamma=jnp.zeros_like(jnp.asarray(X)))
