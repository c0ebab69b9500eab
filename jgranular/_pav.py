"""Pool-adjacent-violators forward kernel (no autodiff: callers pass stop-gradient data).

A plain stack PAV in ``lax.while_loop``; the tuned kernels replace it.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax


def pav(y, w, start=None):
    """Weighted isotonic regression; returns ``(solution [n], block_id int32 [n])``.

    ``start[i]`` True forbids pooling element i with i − 1. Adjacent blocks merge when
    mean(left) ≥ mean(right), so the pools are maximal.
    """
    n = y.shape[0]
    if start is None:
        start = jnp.zeros((n,), bool)
    start = start.at[0].set(True)
    # stack of blocks: weighted mean, total weight, first element. Carrying means (not sums
    # of w·y) keeps round-off relative to the spread inside a pool, not to its magnitude: a
    # congested block of 1000 equal values stays exactly equal in float32.
    mean = jnp.zeros((n,), y.dtype)
    sw = jnp.zeros((n,), y.dtype)
    first = jnp.zeros((n,), jnp.int32)

    def push(i, st):
        mean, sw, first, top = st
        a, b, f = y[i], w[i], i

        def violates(c):
            a, b, f, top = c
            return (top > 0) & ~start[f] & (mean[top - 1] >= a)

        def merge(c):
            a, b, f, top = c
            W = b + sw[top - 1]
            return mean[top - 1] + (a - mean[top - 1]) * (b / W), W, first[top - 1], top - 1

        a, b, f, top = lax.while_loop(violates, merge, (a, b, f, top))
        return mean.at[top].set(a), sw.at[top].set(b), first.at[top].set(f), top + 1

    mean, sw, first, top = lax.fori_loop(0, n, push, (mean, sw, first, jnp.int32(0)))
    valid = jnp.arange(n) < top
    flags = jnp.zeros((n,), jnp.int32).at[jnp.where(valid, first, n)].set(1, mode="drop")
    ids = jnp.cumsum(flags) - 1
    return mean[ids], ids.astype(jnp.int32)
