"""``memory="lagrangian"``: the paper's definition X_t = P(X0 + ∫_0^t U_free ds).

The whole free path is projected at every step; the velocity is the pool mean of U_free, and
Γ may be > 0 (the paper's Proposition on Γ ≤ 0 fails for this reading; ``docs/model.md``).
With a force blind to positions the free path needs no projection while it is integrated:
only the saved frames are projected.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import _memory as mem


@dataclasses.dataclass(frozen=True, eq=False)
class Lagrangian(mem.MemoryModel):
    """The lagrangian memory model (``memory="lagrangian"``).

    >>> import jgranular as jg
    >>> traj = jg.simulate(jg.two_blocks(20), jg.SwitchingForce(0.5, 1.0), 1.0, 0.1,
    ...                    memory=Lagrangian())
    >>> traj.X.shape
    (11, 20)
    """

    name = "lagrangian"

    @staticmethod
    def direct(force):
        """True when the free path can be integrated without projecting every step."""
        return not force.position_dependent

    def init(self, sys, force, S0, U0, outputs):
        keep_U, keep_pools = mem.wants(outputs)
        pools = mem.initial_pools(sys, S0) if keep_pools and not self.direct(force) else None
        return (S0, S0, U0), (S0, U0 if keep_U else None, pools)

    def step(self, sys, state, t0, h, force, quadrature, outputs):
        S, S_free, U_free = state
        keep_U, keep_pools = mem.wants(outputs)
        dU, dZ = force.step(t0, h, S + sys.Xt, U_free, quadrature)
        S_free = S_free + h * U_free + dZ
        if self.direct(force):
            S, starts = S_free, None
        else:
            S, starts = mem.project(sys, S_free)
        U_free = U_free + dU
        frame = (S, U_free if keep_U else None, starts if keep_pools else None)
        return (S, S_free, U_free), frame

    def observe(self, sys, force, frames, outputs):
        S, U_free, starts = frames
        if self.direct(force):  # project the saved free paths (frame 0 is admissible)
            S_rest, starts_rest = jax.vmap(lambda z: mem.project(sys, z))(S[1:])
            starts = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]),
                                            mem.initial_pools(sys, S[0]), starts_rest)
            S = jnp.concatenate([S[:1], S_rest])
        if not mem.wants(outputs)[1]:
            return {"S": S, "U": None, "U_free": U_free, "Gamma": None, "walls": None}
        # t = 0: the right-limit velocity is the tangent-cone projection in every model
        first = jax.tree_util.tree_map(lambda a: a[:1], starts)
        rest = jax.tree_util.tree_map(lambda a: a[1:], starts)
        U0, G0, W0 = mem.velocities(sys, mem.tangent_velocity, U_free[:1], first, outputs)
        U, G, W = mem.velocities(sys, mem.pool_mean_velocity, U_free[1:], rest, outputs)
        U = jnp.concatenate([U0, U])
        if G is not None:
            G, W = jnp.concatenate([G0, G]), jnp.concatenate([W0, W])
        return {"S": S, "U": U, "U_free": U_free, "Gamma": G, "walls": W}


jax.tree_util.register_dataclass(Lagrangian, data_fields=[], meta_fields=[])
