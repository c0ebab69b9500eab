"""Memory models as strategies: what a model carries, one step, and its observables.

A memory model is a small frozen-dataclass pytree (its leaves are its parameters, e.g. the
lubrication ε) that implements :class:`MemoryModel`. The driver in ``_simulate.py`` knows
nothing of the models: it scans ``step`` over the time grid, stores the frames the model
returns at the save times, and hands the stacked frames to ``observe``. A new model is one
new module and one line in the registry of ``_models.py``.

All models work in the shifted coordinates S = X − X̃ (X̃ the maximally compressed map), in
which the density constraint reads "S is non-decreasing" and the projection is an isotonic
regression (``docs/model.md``). The contact geometry every model shares — the projection
with its pools, the tangent-cone velocity, the adhesion potential — is in the functions
below, which take the :class:`System` so that walls can bound S.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from . import _observables as obs
from ._projection import block_mean, compressed_map, isotonic_with_pools, isotonic_with_starts
from ._sums import segmented_cumsum

__all__ = ["MemoryModel", "Pools", "System", "system"]


class System(NamedTuple):
    """What every step of a run sees that does not change in time.

    Attributes:
      m: masses [n].
      Xt: the maximally compressed map X̃ [n] (X = S + X̃).
      rho_max: ρ* (None, a scalar or [n]), as in the scene.
      lo, hi: bounds on S from the walls (S_0 ≥ lo, S_{n−1} ≤ hi); −inf / +inf without walls.
      walled: whether there is a wall at all (static; without one no step pays for clipping).
        A left wall a gives lo = a + w_0/2 − X̃_0, a right wall b gives
        hi = b − w_{n−1}/2 − X̃_{n−1} (w = m/ρ*).
    """

    m: jax.Array
    Xt: jax.Array
    rho_max: jax.Array | None
    lo: jax.Array
    hi: jax.Array
    walled: bool = True  # static; False (no wall at all) lets the projection skip clipping


def widths(m, rho_max):
    """w_i = m_i/ρ*_i [n] (ρ* None: 1)."""
    return m if rho_max is None else jnp.broadcast_to(m / rho_max, m.shape)


def system(scene):
    """The :class:`System` of a scene (its walls turned into bounds on S)."""
    Xt = compressed_map(scene.m, scene.rho_max)
    inf = jnp.asarray(jnp.inf, Xt.dtype)
    left, right = getattr(scene, "walls", (None, None))
    w = widths(scene.m, scene.rho_max)
    lo = -inf if left is None else (left + 0.5 * w[0] - Xt[0]).astype(Xt.dtype)
    hi = inf if right is None else (right - 0.5 * w[-1] - Xt[-1]).astype(Xt.dtype)
    return System(scene.m, Xt, scene.rho_max, lo, hi, left is not None or right is not None)


class Pools(NamedTuple):
    """The contact structure of one frame (leading frame axes through ``vmap``).

    Attributes:
      starts: [n] bool, True at the first particle of each pool (a pool is a maximal run of
        particles in contact, S constant on it). The particles against a wall form one pool
        with it.
      left, right: [] bool, whether the first (last) pool rests on the left (right) wall.
    """

    starts: jax.Array
    left: jax.Array
    right: jax.Array


class MemoryModel:
    """The protocol of a memory model (subclass it as a frozen dataclass pytree).

    ``outputs`` (a tuple of "X", "U", "U_free", "Gamma") says which fields the caller wants:
    a model may skip the work for the others. ``frame`` pytrees must have the same structure
    at every step (None leaves are fine).
    """

    name: ClassVar[str]

    def check(self, dtype, validate):
        """Raise ValueError/TypeError naming the leaf for unusable parameters."""

    def check_scene(self, scene, validate):
        """Raise ValueError for a scene the model cannot start from (concrete scenes only)."""

    def init(self, sys, force, S0, U0, outputs):
        """(state, frame) at t = 0 from the initial S0 and velocities U0."""
        raise NotImplementedError

    def step(self, sys, state, t0, h, force, quadrature, outputs):
        """One step from t0 to t0 + h: (state, frame)."""
        raise NotImplementedError

    def observe(self, sys, force, frames, outputs):
        """The saved fields from the stacked frames [T, ...]: a dict with "S" (positions in
        S-coordinates), "U", "U_free" and "Gamma" [T, n], and "walls" [T, 2], the values of
        Γ at the left and right walls (None where not asked for; the driver keeps "walls"
        only for a scene with walls)."""
        raise NotImplementedError


def wants(outputs):
    """(velocities needed, pools needed) for the requested outputs."""
    return (any(k in outputs for k in ("U", "U_free", "Gamma")),
            any(k in outputs for k in ("U", "Gamma")))


# ----------------------------------------------------------------- contact geometry
#
# Walls bound S: lo ≤ S_0 ≤ … ≤ S_{n−1} ≤ hi. The bounded isotonic regression is the clipped
# unbounded one (standard; its derivative is 0 on the clipped elements, which jnp.clip has),
# and the clipped elements are one pool with their wall. Without walls lo = −inf, hi = +inf
# and nothing is clipped.

def project(sys, Z):
    """The projection of Z onto {lo ≤ S non-decreasing ≤ hi}: (S, :class:`Pools`)."""
    S, starts = isotonic_with_starts(Z, sys.m)
    if not sys.walled:
        free = jnp.zeros((), bool)
        return S, Pools(starts, free, free)
    at_lo, at_hi = S <= sys.lo, S >= sys.hi
    S = jnp.clip(S, sys.lo, sys.hi)
    return S, _wall_pools(starts, at_lo, at_hi)


def _wall_pools(starts, at_lo, at_hi):
    """Merge the prefix ``at_lo`` (the suffix ``at_hi``) into one pool with its wall."""
    prev_hi = jnp.concatenate([jnp.zeros((1,), bool), at_hi[:-1]])
    starts = (starts & ~at_lo & ~(at_hi & prev_hi)) | (at_hi & ~prev_hi)
    starts = starts.at[0].set(True)
    return Pools(starts, at_lo[0], at_hi[-1])


def initial_pools(sys, S0):
    """The :class:`Pools` of an admissible S0 (by contact, to round-off; a particle within
    round-off of a wall rests on it)."""
    starts = obs.contact_starts(S0, sys.m, sys.rho_max)
    eps = jnp.finfo(S0.dtype).eps
    w = widths(sys.m, sys.rho_max)
    scale = jnp.max(jnp.abs(S0)) + jnp.max(jnp.abs(sys.Xt)) \
        + jnp.sum(jnp.where(jnp.isfinite(w), w, 0.0))
    tol = 64 * eps * scale
    first = obs.ids_from_starts(starts)
    left = S0[0] - sys.lo <= tol
    right = sys.hi - S0[-1] <= tol
    at_lo = left & (first == 0)
    at_hi = right & (first == first[-1])
    return _wall_pools(starts, at_lo, at_hi)


def wall_masks(pools):
    """([n], [n]) bool: the particles of the pool on the left wall, and on the right wall."""
    ids = obs.ids_from_starts(pools.starts)
    return pools.left & (ids == 0), pools.right & (ids == ids[-1])


def in_contact(pools):
    """[n] bool: the particles in a pool of more than one particle or against a wall."""
    at_lo, at_hi = wall_masks(pools)
    return obs.congested(pools.starts) | at_lo | at_hi


def tangent_velocity(sys, U_free, pools):
    """The projection of U_free onto the tangent cone at ``pools`` (one frame): the isotonic
    regression of U_free inside each congested pool, bounded by U ≥ 0 in a pool on the left
    wall and by U ≤ 0 in a pool on the right wall (the clipped regression again)."""
    U = isotonic_with_pools(U_free, sys.m, pools.starts)[0]
    at_lo, at_hi = wall_masks(pools)
    zero = jnp.zeros_like(U)
    U = jnp.where(at_lo, jnp.maximum(U, zero), U)
    U = jnp.where(at_hi, jnp.minimum(U, zero), U)
    return jnp.where(obs.congested(pools.starts) | at_lo | at_hi, U, U_free)


def pool_mean_velocity(sys, U_free, pools):
    """The mass-weighted mean of U_free over each pool (one frame); 0 in a pool held by a
    wall (the clipped projection does not move with its data there)."""
    U = block_mean(U_free, sys.m, obs.ids_from_starts(pools.starts))
    at_lo, at_hi = wall_masks(pools)
    U = jnp.where(at_lo | at_hi, jnp.zeros_like(U), U)
    return jnp.where(obs.congested(pools.starts) | at_lo | at_hi, U, U_free)


def potential(sys, U, U_free, pools):
    """Γ [n] at the right cell edges and its values at the walls [2] (one frame).

    Γ_i = Σ_{j ≤ i, same pool} m_j (U_j − U_free,j), 0 off congested pools: 0 at every free
    edge of a pool (to round-off: the tangent-cone projection keeps a free pool's momentum).
    A pool on the left wall is summed from its free end, Γ_i = −Σ_{j > i, same pool}
    m_j (U_j − U_free,j), and its value at the wall (the left edge of cell 0) is the wall's
    accumulated reaction −Σ_pool m (U − U_free). A pool on the right wall is summed from its
    free (left) end as usual, and its value at the wall is Γ_{n−1}. A pool held by both
    walls has no free end: its constant is fixed so that max Γ = 0 (the least reactions
    that keep Γ ≤ 0; a packed column between floor and ceiling puts its weight on the
    floor). Wall values are 0 where no pool rests on the wall.
    """
    d = sys.m * (U - U_free)
    G = segmented_cumsum(d, pools.starts)
    at_lo, at_hi = wall_masks(pools)
    zero = jnp.zeros_like(G)
    # the pool's total is its running sum at its last particle, so Γ is exactly 0 at its top
    last_lo = at_lo & ~jnp.concatenate([at_lo[1:], jnp.zeros((1,), bool)])
    total = jnp.sum(jnp.where(last_lo, G, zero))
    both = at_lo[-1] & pools.right  # one pool from wall to wall
    top = jnp.maximum(jnp.max(jnp.where(at_lo, G, -jnp.inf)), 0.0)
    reaction = jnp.where(both, -top, -total)
    G = jnp.where(at_lo, G + reaction, G)
    G = jnp.where(obs.congested(pools.starts) | at_lo | at_hi, G, zero)
    walls = jnp.stack([jnp.where(pools.left, reaction, 0.0),
                       jnp.where(pools.right, G[-1], 0.0)]).astype(G.dtype)
    return G, walls


def velocities(sys, velocity, U_free, pools, outputs):
    """U, Γ [T, n] and the wall values of Γ [T, 2] of stacked frames, with the velocity rule
    ``velocity(sys, U_free, pools)``; None where not asked for."""
    if not wants(outputs)[1]:
        return None, None, None
    U = jax.vmap(lambda u, p: velocity(sys, u, p))(U_free, pools)
    G = W = None
    if "Gamma" in outputs:
        G, W = jax.vmap(lambda u, uf, p: potential(sys, u, uf, p))(U, U_free, pools)
    return U, G, W
