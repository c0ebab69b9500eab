"""``memory="adhesion"``: the incremental (Moreau catching-up) reading of the paper.

X^{n+1} = P(X^n + ∫ U_free ds): each step projects the previous admissible state moved by the
free flight. The velocity is the tangent-cone projection of U_free, and Γ ≤ 0. This is the
dynamics of the paper's printed four-phase solution (release at 2t*); ``docs/model.md``.
"""

from __future__ import annotations

import dataclasses

import jax

from . import _memory as mem


@dataclasses.dataclass(frozen=True, eq=False)
class Adhesion(mem.MemoryModel):
    """The adhesion memory model (the default; ``memory="adhesion"``).

    >>> import jgranular as jg
    >>> traj = jg.simulate(jg.two_blocks(20), jg.SwitchingForce(0.5, 1.0), 1.0, 0.1,
    ...                    memory=Adhesion())
    >>> traj.X.shape
    (11, 20)
    """

    name = "adhesion"

    def init(self, sys, force, S0, U0, outputs):
        keep_U, keep_pools = mem.wants(outputs)
        pools = mem.initial_pools(sys, S0) if keep_pools else None
        return (S0, U0), (S0, U0 if keep_U else None, pools)

    def step(self, sys, state, t0, h, force, quadrature, outputs):
        S, U_free = state
        keep_U, keep_pools = mem.wants(outputs)
        dU, dZ = force.step(t0, h, S + sys.Xt, U_free, quadrature)
        S, starts = mem.project(sys, S + h * U_free + dZ)
        U_free = U_free + dU
        return (S, U_free), (S, U_free if keep_U else None, starts if keep_pools else None)

    def observe(self, sys, force, frames, outputs):
        S, U_free, starts = frames
        U, G, W = mem.velocities(sys, mem.tangent_velocity, U_free, starts, outputs)
        return {"S": S, "U": U, "U_free": U_free, "Gamma": G, "walls": W}


jax.tree_util.register_dataclass(Adhesion, data_fields=[], meta_fields=[])
