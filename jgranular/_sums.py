"""Accurate running sums for pools: Kahan-compensated, two-level segmented cumulative sums.

Shared by the adhesion potential Γ (``_observables``) and the low-precision pool means of
the projection (``_projection``). Pure ``lax.scan``: cheap to compile, vmappable.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

__all__ = ["segmented_cumsum"]


def segmented_cumsum(x, starts):
    """Cumulative sum of a [n] vector that restarts at every True in ``starts``.

    Two levels of sequential, Kahan-compensated scans: inside chunks of c ≈ sqrt(n) elements
    (one scan over the c columns, vectorised over the chunks), then across the chunks (a scan
    over the n/c chunk totals) for what flows into each chunk from its left. One plain running
    sum over a segment of k elements is off by up to k·eps of the segment's magnitude; this
    is off by a few eps of Σ|x| over the segment (``tests/test_sums.py`` checks it against
    ``math.fsum``). Restarts stay exact; ~2·sqrt(n) scan iterations instead of n, each one
    vector operation (also under ``vmap`` over frames or ensembles).

    Args:
      x: values [n], floating point.
      starts: bool [n]; True where a segment starts (element 0 always starts one).

    Returns:
      [n], dtype of ``x``: ``out[i] = Σ x[s..i]``, s the start of i's segment.

    Example:
      >>> import jax.numpy as jnp
      >>> from jgranular._sums import segmented_cumsum
      >>> x = jnp.array([1.0, 2.0, 3.0, 4.0, 5.0])
      >>> segmented_cumsum(x, jnp.array([False, False, True, False, False])).tolist()
      [1.0, 3.0, 3.0, 7.0, 12.0]
    """
    n = x.shape[-1]
    c = 1 << ((max(n, 1).bit_length() + 1) // 2)  # a power of two near sqrt(n)
    rows = -(-n // c)
    pad = rows * c - n
    xp = jnp.concatenate([x, jnp.zeros((pad,), x.dtype)]).reshape(rows, c)
    sp = jnp.concatenate([starts, jnp.zeros((pad,), bool)]).reshape(rows, c)

    def add(acc, comp, xi, restart):
        """acc + xi with Kahan compensation; restart: acc = xi."""
        y = xi - comp
        t = acc + y
        comp = jnp.where(restart, jnp.zeros_like(comp), (t - acc) - y)
        return jnp.where(restart, xi, t), comp

    def run(state, xs):
        acc, comp = add(*state, *xs)
        return (acc, comp), acc

    # level 1: each chunk on its own, restarting at its starts (and at its left edge)
    zeros = jnp.zeros((rows,), x.dtype)
    _, local = lax.scan(run, (zeros, zeros), (xp.T, sp.T))
    local = local.T
    # level 2: what enters chunk j from the left, a segmented sum over the chunk totals
    has_start = jnp.any(sp, axis=1)

    def carry(state, xs):
        total, hs = xs
        return add(*state, total, hs), state[0]

    zero = jnp.zeros((), x.dtype)
    _, entering = lax.scan(carry, (zero, zero), (local[:, -1], has_start))
    before_first_start = jnp.cumsum(sp.astype(jnp.int32), axis=1) == 0
    out = local + jnp.where(before_first_start, entering[:, None], jnp.zeros_like(local))
    return out.reshape(-1)[:n]
