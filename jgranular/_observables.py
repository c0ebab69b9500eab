"""Quantities derived from positions and pools: U, Γ, Eulerian fields, diagnostics."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._projection import block_mean, isotonic_with_pools
from ._sums import segmented_cumsum

__all__ = ["EulerianFields", "eulerian", "momentum"]


def ids_from_starts(starts):
    return jnp.cumsum(starts.astype(jnp.int32), axis=-1) - 1


def contact_starts(S, m, rho_max=None):
    """Pools of an admissible configuration by contact: S = X − X̃ constant to round-off.

    Used at t = 0, where no projection has been done yet; afterwards the pools come from the
    projection itself.
    """
    eps = jnp.finfo(S.dtype).eps
    width = m if rho_max is None else m / rho_max
    scale = jnp.max(jnp.abs(S)) + jnp.sum(jnp.where(jnp.isfinite(width), width, 0.0))
    gap = jnp.diff(S)
    return jnp.concatenate([jnp.ones((1,), bool), gap > 64 * eps * scale])




def pool_velocity(U_free, m, starts, memory):
    """Velocity U from the free velocity and the pools of X (one frame, [n]).

    ``"adhesion"``: the projection of U_free onto the tangent cone of K̃ at X, i.e. the
    weighted isotonic regression of U_free inside each pool (the right-limit velocity).
    ``"lagrangian"``: the mass-weighted mean of U_free over each pool (= dX/dt of
    X_t = P(X0 + ∫U_free)). Particles alone in their pool keep U = U_free exactly.
    """
    ids = ids_from_starts(starts)
    if memory == "adhesion":
        U = isotonic_with_pools(U_free, m, starts)[0]
    else:
        U = block_mean(U_free, m, ids)
    return jnp.where(congested(starts), U, U_free)


def congested(starts):
    """True for particles whose pool holds more than one particle, from the pool-start flags
    (no scatter, no cumsum: a particle is alone iff it and its right neighbour both start a
    pool)."""
    nxt = jnp.concatenate([starts[..., 1:], jnp.ones(starts.shape[:-1] + (1,), bool)], axis=-1)
    return ~(starts & nxt)


def adhesion_potential(U, U_free, m, starts):
    """Γ_i = Σ_{j ≤ i, j in i's pool} m_j (U_j − U_free_j), at the right edge of cell i.

    The sum restarts at every pool (a global cumsum would let round-off leak from one pool to
    the next); Γ is exactly 0 off congested pools.
    """
    G = segmented_cumsum(m * (U - U_free), starts)
    return jnp.where(congested(starts), G, jnp.zeros_like(G))


class EulerianFields(NamedTuple):
    """Eulerian fields per particle cell, arrays [..., n].

    x: cell centres (= X). edges: right cell edges [..., n]; the left edge of cell 0 is
    ``left``. rho: density m / cell width. rho_max: ρ* of each cell. u: velocity U.
    gamma: adhesion potential, located at the right edges.
    """

    x: jax.Array
    left: jax.Array
    edges: jax.Array
    rho: jax.Array
    rho_max: jax.Array
    u: jax.Array
    gamma: jax.Array


def cell_edges(X, m, rho_max=None):
    """Cell edges: each gap X_{i+1} − X_i is split in proportion to the compressed widths
    w = m/ρ* of its two particles, so a cell of a congested pool is exactly w wide (ρ = ρ*).
    The outer half-cells of the first and last particle mirror their inner halves.
    Returns (left edge of cell 0 [...], right edges [..., n]).
    """
    w = jnp.broadcast_to(m, X.shape)
    w = w if rho_max is None else w / jnp.broadcast_to(rho_max, X.shape)
    wf = jnp.where(w > 0, w, 1.0)  # sticky particles (w = m/inf = 0): split gaps in half
    frac = wf[..., :-1] / (wf[..., :-1] + wf[..., 1:])
    inner = X[..., :-1] + frac * (X[..., 1:] - X[..., :-1])
    if X.shape[-1] == 1:
        half = 0.5 * wf[..., 0]
        return X[..., 0] - half, X[..., -1:] + half[..., None]
    last = X[..., -1:] + (X[..., -1:] - inner[..., -1:])
    first_left = X[..., 0] - (inner[..., 0] - X[..., 0])
    return first_left, jnp.concatenate([inner, last], axis=-1)


def eulerian(traj, scene):
    """ρ, u, γ on the physical line, per particle cell, for every saved frame.

    Args:
      traj: a Trajectory (or anything with X, U, Gamma [T, n] or [n]).
      scene: the Scene that produced it (masses and ρ*).

    Returns:
      EulerianFields with arrays shaped like ``traj.X``. ρ ≤ ρ* holds iff the positions are
      admissible.

    Example:
      Two touching blocks of density 1 (ρ* = 1): the density is 1 in every cell.

    >>> import jgranular as jg
    >>> s = jg.two_blocks(20)
    >>> f = jg.eulerian(jg.simulate(s, jg.SwitchingForce(0.5, 1.0), 1.0, 0.1), s)
    >>> f.rho.shape
    (11, 20)
    >>> bool(abs(float(f.rho[0].max()) - 1.0) < 1e-5)
    True
    """
    X = jnp.asarray(traj.X)  # canonical dtype (a float64 numpy exact solution without x64)
    m = jnp.broadcast_to(scene.m, X.shape)
    left, edges = cell_edges(X, m, scene.rho_max)
    lefts = jnp.concatenate([left[..., None], edges[..., :-1]], axis=-1)
    rho = m / (edges - lefts)
    rho_max = jnp.broadcast_to(
        jnp.ones((), X.dtype) if scene.rho_max is None else scene.rho_max, X.shape
    )
    U, G = jnp.asarray(traj.U), jnp.asarray(traj.Gamma)
    return EulerianFields(X, left, edges, rho, rho_max, U, G)


def momentum(traj, scene):
    """Total momentum Σ m U and Σ m U_free per frame; they agree (projections conserve
    momentum).

    Args:
      traj: a Trajectory with U and U_free [T, n].
      scene: the Scene that produced it (its masses).

    Returns:
      ``(Σ m U, Σ m U_free)``, each [T].

    Example:
      >>> import jgranular as jg
      >>> s = jg.two_blocks(20)
      >>> p, p_free = jg.momentum(jg.simulate(s, jg.SwitchingForce(0.5, 1.0), 1.0, 0.1), s)
      >>> p.shape, bool(abs(p - p_free).max() < 1e-6)
      ((11,), True)
    """
    m = jnp.broadcast_to(scene.m, traj.U.shape)
    return jnp.sum(m * traj.U, axis=-1), jnp.sum(m * traj.U_free, axis=-1)


def relative_density_excess(X, m, rho_max=None):
    """max over neighbour pairs of ρ_{i+1/2}/ρ*_{i+1/2} − 1 (≤ 0 iff admissible), per frame."""
    w = jnp.broadcast_to(m if rho_max is None else m / rho_max, X.shape)
    need = 0.5 * (w[..., 1:] + w[..., :-1])
    d = jnp.diff(X, axis=-1)
    # d ≤ 0 is a violation (inf) unless both are 0: merged sticky particles (ρ* = ∞, need = 0)
    ratio = jnp.where(d > 0, need / jnp.where(d > 0, d, 1.0),
                      jnp.where((need > 0) | (d < 0), jnp.inf, 0.0))
    return jnp.max(ratio, axis=-1, initial=-jnp.inf) - 1.0
