"""``memory="none"``: the pressureless Euler system under ρ ≤ ρ* without memory (the
paper's eq. ``stickyblocks``; Bouchut et al., Berthelin; numerics by Maury–Preux).

The velocity is reset at every contact: Moreau's catching-up with the *current* velocity,

    Z = S^n + h U^n + ∫∫f,   S^{n+1} = P(Z),
    U^{n+1} = the tangent-cone projection at S^{n+1} of U^n + ∫f,

so a contact keeps no record of the free velocity it destroyed. There is a pressure (the
contact impulse m (U^{n+1} − (U^n + ∫f)) of each step, ≥ 0 in compression) but no adhesion
potential: Γ ≡ 0 (and the wall values are 0). ``U_free = U0 + ∫f`` is still reported.
On equal blocks under the switching force the blocks separate at t* (adhesion: 2t*);
``docs/model.md`` §3.3.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import _memory as mem


@dataclasses.dataclass(frozen=True, eq=False)
class NoMemory(mem.MemoryModel):
    """The memory-free model (``memory="none"``): velocities reset at contacts, Γ ≡ 0.

    >>> import jgranular as jg
    >>> traj = jg.simulate(jg.two_blocks(20), jg.SwitchingForce(0.5, 1.0), 1.0, 0.1,
    ...                    memory=NoMemory())
    >>> float(abs(traj.Gamma).max())
    0.0
    """

    name = "none"

    def init(self, sys, force, S0, U0, outputs):
        keep_U = mem.wants(outputs)[0]
        # the right-limit velocity at t = 0: U0 projected onto the tangent cone at S0
        U = mem.tangent_velocity(sys, U0, mem.initial_pools(sys, S0))
        return (S0, U, U0), (S0, U if "U" in outputs else None, U0 if keep_U else None)

    def step(self, sys, state, t0, h, force, quadrature, outputs):
        S, U, U_free = state
        keep_U = mem.wants(outputs)[0]
        dU, dZ = force.step(t0, h, S + sys.Xt, U, quadrature)
        S, pools = mem.project(sys, S + h * U + dZ)
        U = mem.tangent_velocity(sys, U + dU, pools)
        U_free = U_free + dU
        frame = (S, U if "U" in outputs else None, U_free if keep_U else None)
        return (S, U, U_free), frame

    def observe(self, sys, force, frames, outputs):
        S, U, U_free = frames
        G = W = None
        if "Gamma" in outputs:
            G = jnp.zeros_like(S)
            W = jnp.zeros(S.shape[:-1] + (2,), S.dtype)
        return {"S": S, "U": U, "U_free": U_free, "Gamma": G, "walls": W}


jax.tree_util.register_dataclass(NoMemory, data_fields=[], meta_fields=[])
