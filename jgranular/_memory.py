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
from ._projection import block_mean, compressed_map, isotonic_with_pools

__all__ = ["MemoryModel", "System", "system"]


class System(NamedTuple):
    """What every step of a run sees that does not change in time.

    Attributes:
      m: masses [n].
      Xt: the maximally compressed map X̃ [n] (X = S + X̃).
      rho_max: ρ* (None, a scalar or [n]), as in the scene.
      lo, hi: bounds on S from the walls (S_0 ≥ lo, S_{n−1} ≤ hi); −inf / +inf without walls.
    """

    m: jax.Array
    Xt: jax.Array
    rho_max: jax.Array | None
    lo: jax.Array
    hi: jax.Array


def system(scene):
    """The :class:`System` of a scene."""
    Xt = compressed_map(scene.m, scene.rho_max)
    inf = jnp.asarray(jnp.inf, Xt.dtype)
    return System(scene.m, Xt, scene.rho_max, -inf, inf)


class MemoryModel:
    """The protocol of a memory model (subclass it as a frozen dataclass pytree).

    ``outputs`` (a tuple of "X", "U", "U_free", "Gamma") says which fields the caller wants:
    a model may skip the work for the others. ``frame`` pytrees must have the same structure
    at every step (None leaves are fine).
    """

    name: ClassVar[str]

    def check(self, dtype, validate):
        """Raise ValueError/TypeError naming the leaf for unusable parameters."""

    def init(self, sys, force, S0, U0, outputs):
        """(state, frame) at t = 0 from the initial S0 and velocities U0."""
        raise NotImplementedError

    def step(self, sys, state, t0, h, force, quadrature, outputs):
        """One step from t0 to t0 + h: (state, frame)."""
        raise NotImplementedError

    def observe(self, sys, force, frames, outputs):
        """The saved fields from the stacked frames [T, ...]: a dict with "S" (positions in
        S-coordinates), "U", "U_free" and "Gamma" [T, n] (None where not asked for)."""
        raise NotImplementedError


def wants(outputs):
    """(velocities needed, pools needed) for the requested outputs."""
    return (any(k in outputs for k in ("U", "U_free", "Gamma")),
            any(k in outputs for k in ("U", "Gamma")))


# ----------------------------------------------------------------- contact geometry

def project(sys, Z):
    """The projection of Z onto {S non-decreasing}: (S, pool-start flags)."""
    S, ids = isotonic_with_pools(Z, sys.m)
    return S, obs.starts_from_ids(ids)


def initial_pools(sys, S0):
    """Pool-start flags of an admissible S0 (by contact, to round-off)."""
    return obs.contact_starts(S0, sys.m, sys.rho_max)


def tangent_velocity(sys, U_free, starts):
    """The projection of U_free onto the tangent cone at the pools ``starts`` (one frame):
    the isotonic regression of U_free inside each congested pool."""
    U = isotonic_with_pools(U_free, sys.m, starts)[0]
    return jnp.where(obs.congested(starts), U, U_free)


def pool_mean_velocity(sys, U_free, starts):
    """The mass-weighted mean of U_free over each pool (one frame)."""
    U = block_mean(U_free, sys.m, obs.ids_from_starts(starts))
    return jnp.where(obs.congested(starts), U, U_free)


def potential(sys, U, U_free, starts):
    """Γ_i = Σ_{j ≤ i, same pool} m_j (U_j − U_free,j) (one frame), 0 off congested pools."""
    return obs.adhesion_potential(U, U_free, sys.m, starts)


def velocities(sys, velocity, U_free, starts, outputs):
    """U and Γ of stacked frames [T, n], with the velocity rule ``velocity(sys, U_free,
    starts)``; None where not asked for."""
    if not wants(outputs)[1]:
        return None, None
    U = jax.vmap(lambda u, s: velocity(sys, u, s))(U_free, starts)
    G = None
    if "Gamma" in outputs:
        G = jax.vmap(lambda u, uf, s: potential(sys, u, uf, s))(U, U_free, starts)
    return U, G
