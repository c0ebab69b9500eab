"""The result of a simulation: saved frames as a pytree."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import numpy as np

__all__ = ["Trajectory"]


@partial(jax.tree_util.register_dataclass, data_fields=["t", "X", "U", "U_free", "Gamma"],
         meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Saved frames of a simulation (a pytree).

    Attributes:
      t: save times [T] (t[0] = 0).
      X: positions [T, n].
      U: velocities [T, n]: the velocity just after t (see ``docs/model.md`` for when this
        right limit is exact at a contact instant).
      U_free: free velocities U0 + ∫ f ds [T, n].
      Gamma: adhesion potential at the right cell edges [T, n]; 0 off congested pools.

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
