"""The result of a simulation: saved frames as a pytree."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import numpy as np

__all__ = ["Trajectory"]


@partial(jax.tree_util.register_dataclass, data_fields=["t", "X", "U", "U_free", "Gamma",
                                                          "wall_reaction"],
         meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Saved frames of a simulation (a pytree).

    Attributes:
      t: save times [T] (t[0] = 0).
      X: positions [T, n].
      U: velocities [T, n]: the right limit (the velocity just after t), except at a saved
        time at which a contact is made exactly: there round-off decides the pools and U
        (and Gamma) may lie anywhere within the jump (``docs/model.md`` §5).
      U_free: free velocities U0 + ∫ f ds [T, n].
      Gamma: adhesion potential at the right cell edges [T, n]; 0 off congested pools and at
        every free edge of a congested pool. A pool resting on a left wall is summed from its
        free end, Γ_i = −Σ_{j > i, same pool} m_j (U_j − U_free,j).
      wall_reaction: the values of Γ at the walls [T, 2] (left, right): the wall's
        accumulated reaction, with Γ's sign (≤ 0 in the adhesion model, where the left
        entry is −(the impulse the left wall has given the particles along +x) and the right
        entry is +(the impulse of the right wall along +x)); 0 while no pool rests on that
        wall. For one particle at a wall it is Maury's γ (γ = m·u_free while stuck). The
        right entry equals Gamma[:, −1] while a pool rests on the right wall. None when the
        scene has no walls (or Gamma was not asked for).

    Fields not asked for through ``simulate(..., outputs=...)`` are None.

    >>> import jax.numpy as jnp
    >>> tr = Trajectory(t=jnp.array([0.0, 1.0]), X=jnp.zeros((2, 3)), U=None, U_free=None,
    ...                 Gamma=None)
    >>> tr.at(1.0)
    1
    """

    t: jax.Array
    X: jax.Array | None
    U: jax.Array | None
    U_free: jax.Array | None
    Gamma: jax.Array | None
    wall_reaction: jax.Array | None = None

    def at(self, t):
        """The index of the frame saved at time ``t``.

        Args:
          t: a save time (to 1e-9 relative).

        Returns:
          int: the frame index k with ``self.t[k] == t``.

        Raises:
          ValueError: ``t`` is not a save time.
        """
        times = np.asarray(self.t)
        k = int(np.argmin(np.abs(times - t)))
        if abs(times[k] - t) > 1e-9 * max(1.0, abs(t)):
            raise ValueError(f"t = {t} is not a save time; saved: {times}")
        return k
