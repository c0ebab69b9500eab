"""Weighted isotonic regression by pool-adjacent-violators (PAV), forward kernel only.

Public functions
----------------
``pav(y, w, start=None)``
    Pure-JAX kernel (no host callback), jit-able, usable inside ``lax.scan`` and
    ``jax.vmap`` (any nesting, any subset of batched arguments).
``pav_batched(y, w, start=None, method="auto")``
    The batched kernel that ``jax.vmap(pav)`` routes to, callable directly on
    ``[B, n]`` arrays (``method`` picks the implementation, see below).
``pav_scipy(y, w, start=None)``
    Optional host backend: ``jax.pure_callback`` around
    ``scipy.optimize.isotonic_regression``. Never used by default.

Nothing here is differentiable on purpose: the kernels contain data-dependent
``while_loop``s, which reverse-mode autodiff rejects. The caller wraps ``pav`` in
a ``jax.custom_jvp``/``custom_vjp`` and calls it on ``lax.stop_gradient``-ed
inputs; ``block_id`` gives what that rule needs (inside a pool B,
``dS_i/dy_j = w_j / w(B)``, i.e. a ``segment_sum`` over ``block_id``).

How the kernels are made fast on XLA:CPU (see comments at each site)
--------------------------------------------------------------------
1. *One LLVM kernel per loop nest.*  XLA:CPU runs a ``while`` op as a sequence of
   "thunks" (about 0.3-1 us of dispatch per op per iteration) unless its
   ``SmallWhileLoopHoistingPass`` compiles the whole loop into a single function.
   That pass only fires when the summed ``bytes_accessed`` of one iteration of
   the loop *including its nested loops* stays below
   ``xla_cpu_small_while_loop_byte_threshold`` (1 kB by default in jax 0.10)
   and the body has no scatter.  The serial kernel is written to fit: scalar
   carries only, ``dynamic_slice``/``dynamic_update_slice`` of one element
   (``allow_negative_indices=False`` removes the index-wrapping ops), no
   prefetched copy of the next element, no block counter, one nested loop
   (merges) instead of two (how close it is to the threshold, and what the
   pass is worth: ``docs/implementation.md``; ``tests/test_pav.py`` fails if
   the pass stops firing).
2. *Branch-free advance.*  Each element costs one outer iteration: the current
   block is recorded unconditionally (dead writes if it then grows) and
   "absorb the element" versus "push a new block" is a select.  Merges, which
   only ever follow an absorb, run in the nested loop; its condition is
   recomputed from the carry rather than carried.
3. *No scratch memory.*  The block stack lives inside the two output buffers
   (layout below), so a call touches only ``y``, ``w`` (read) and the outputs:
   fresh memory costs page faults comparable to the regression itself.
4. *No whole-array copies inside loops.*  A value read from a buffer that a
   loop later updates in place must feed that loop (data dependence), or XLA
   copies the buffer every iteration (O(n^2)).  Each such site is commented.
5. *No cumsum / gather to rebuild the solution.*  A second serial loop walks the
   blocks from right to left and fills the outputs in place.

Stack layout of the serial kernel (inside ``sol`` and ``bid``)
--------------------------------------------------------------
A block ``[f, e]`` that has been pushed keeps: its weighted sum ``S`` in
``sol[e]``, its first index ``f`` in ``bid[e]``, its total weight ``W`` in
``sol[f]`` when ``f < e`` (a one-element block has ``W = w[e]``).  Positions of
blocks still to the right of it are only ever written at indices ``> e``, so a
block's record stays valid while it is on the stack, and the reverse fill only
overwrites records it has already consumed.

Units and sorted chunks (single system, no barriers)
----------------------------------------------------
A simulation step projects the previous, sorted state plus a small displacement: most
elements are pools of their own, and the congested blocks are compressed (their data
descend).  From 512 elements (``_serial_chunked``) the data are cut into chunks of 32
elements and classified by one vectorised reduction and two serial loops over the chunks.
A chunk that never rises enters the kernel as one *unit* (its mean and weight: the data
rise at every pool boundary, so such a chunk lies inside one pool); from 4096 elements a
chunk that is certainly pools of its own (strictly increasing, above everything before,
below everything after) also enters it as one unit, its first element standing for it,
and gets its own values back exactly; a run of such chunks (free particles in order) is
one unit, however long.  The kernel's loops look a slot's unit up from the
chunk index, so its cost is one iteration per unit plus one per element of the other
chunks; there is one loop nest, whatever the data.  Same pools as the plain kernel.  The
chunks are views of the data (a reshape of the whole chunks; the last, partial chunk, the
tail, always enters element by element), and the results of the whole chunks are written
over the kernel's output in place: no padded copy of the data, no concatenation.
``accurate=True`` (used below float64) re-sums each pool in the fill with compensation, a
chunk that lies inside the pool at a time from the chunk's own sums (the classification's).

Batched kernels
---------------
``"serial"`` (default on CPU)
    The rows are concatenated and handled by the serial kernel in one pass, with
    a barrier at every row start; an ``[B, n]`` problem costs about
    ``B * n`` serial steps and no per-row dispatch.
``"lockstep"`` (default on other backends)
    One loop over "trips" for all rows at once: in each trip every row either
    merges its top two blocks, absorbs its next element, or pushes a block.
    The current and the top block of every row are ``[B]`` vectors in the
    carry; per trip only one scatter (the push) and two gathers (next element,
    new top) touch ``[B * n]`` arrays; the loop exits early in chunks of trips.
    Scratch memory: the packed elements (``[B * n, 2]``) and the slot stack
    (``[B * n, 3]``).  On XLA:CPU the per-trip gathers and scatters (split
    across threads by XLA's cost model) make this slower than ``"serial"``
    (``benchmarks/bench_projection.py``); on a GPU a serial loop is the slow one, hence the
    platform-dependent default (chosen when lowering, ``lax.platform_dependent``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["pav", "pav_batched", "pav_scipy"]

# dynamic_slice / dynamic_update_slice without JAX's negative-index wrapping
# (three extra scalar ops per access, which count against the 1 kB budget).
# XLA clamps out-of-range starts, which the kernels rely on at the edges.
_NN = dict(allow_negative_indices=False)
_I32 = jnp.int32


def _rd(a, i):
    """``a[i]`` for a 1-D array and a scalar int32 index (clamped)."""
    return lax.dynamic_slice(a, (i,), (1,), **_NN)[0]


def _wr(a, i, v):
    """``a.at[i].set(v)`` for a 1-D array, in place inside loops."""
    return lax.dynamic_update_slice(a, jnp.reshape(v, (1,)).astype(a.dtype), (i,), **_NN)


# min / max as a comparison and a select. XLA's minimum and maximum propagate NaN, which
# XLA:CPU emits as extra compares and selects per element that keep its reductions from
# vectorising (measured: docs/implementation.md). The kernels only compare with what these
# return, and a NaN in a chunk already keeps it from being a unit (every comparison with it
# is false), so which operand a NaN-free select returns is enough.
def _min(a, b):
    return lax.select(a < b, a, b)


def _max(a, b):
    return lax.select(a > b, a, b)


# ---------------------------------------------------------------------------
# Serial kernel
# ---------------------------------------------------------------------------


class _Units:
    """Chunks of ``_CHUNK`` slots that the serial kernel takes as one element each.

    ``code`` [r] int32 per chunk: 0 its slots are elements, 1 a unit that its first slot
    stands for with its own value and weight, 2 a unit that stands for with the chunk's
    ``mean`` and ``weight`` [r], 3 a chunk that the unit of code 1 before it spans (a run
    of clean chunks is one unit; never visited).  ``span`` [r] (optional; else every unit
    is one chunk): the slots a unit starting at chunk k spans.  Looked up from the slot
    index inside the loops (a few scalar ops; full-size jump and head arrays would cost
    passes over the data).  ``dev`` [r] (needed by the accurate fill): every chunk's
    Σ w·(y − its first y), the ``weight`` being every chunk's total weight (``_classify``).
    """

    def __init__(self, code, mean, weight, dev=None, span=None):
        self.code, self.mean, self.weight, self.dev, self.span = code, mean, weight, dev, span

    def _span(self, k):
        return _I32(_CHUNK) if self.span is None else _rd(self.span, k)

    def read(self, y, w, i):
        """(y, w, slots spanned) of the element or unit at slot i (a unit's first slot)."""
        k = lax.shift_right_logical(i, _I32(_SHIFT))
        cd = jnp.where((i & (_CHUNK - 1)) == 0, _rd(self.code, k), 0)
        pooled = cd == 2
        return (jnp.where(pooled, _rd(self.mean, k), _rd(y, i)),
                jnp.where(pooled, _rd(self.weight, k), _rd(w, i)),
                jnp.where(cd != 0, self._span(k), _I32(1)))

    def own(self, i):
        """(whether slot i starts a unit that stands for its chunks with its own value, the
        unit's last slot)."""
        k = lax.shift_right_logical(i, _I32(_SHIFT))
        return ((i & (_CHUNK - 1)) == 0) & (_rd(self.code, k) == 1), i + self._span(k) - 1

    def first(self, e, f):
        """Where the fill's walk over the block [f, e] starts: the head of the element or
        unit at e; f when e lies in a clean unit (always a block of its own)."""
        cd = _rd(self.code, lax.shift_right_logical(e, _I32(_SHIFT)))
        return jnp.where((cd & 1) == 1, f, jnp.where(cd != 0, e & ~(_CHUNK - 1), e))

    def head(self, i):
        """The first slot of the element or unit that slot i belongs to."""
        unit = _rd(self.code, lax.shift_right_logical(i, _I32(_SHIFT))) != 0
        return jnp.where(unit, i & ~(_CHUNK - 1), i)


def _value(y, w, units, i):
    """The value of the element or unit at slot i (a block's anchor in ``resid`` mode)."""
    return _rd(y, i) if units is None else units.read(y, w, i)[0]


def _serial_build(y, w, start, row_len=None, length=None, units=None, resid=False):
    """Stack-based PAV over a 1-D sequence; blocks recorded in (sol, bid).

    ``start`` is None or a bool array of the same length (True: the element
    starts a new segment).  ``row_len`` (static int) adds a barrier at every
    multiple of it (concatenated rows).  ``length`` (traced int32, >= 1):
    only the first ``length`` elements are regressed (the rest of the buffers
    is left as garbage).  ``units`` (a ``_Units``, without barriers): the loop
    takes one iteration per unit (the unit's other slots are never read).  Returns the
    two buffers in the layout described in the module docstring, with every final block
    but the last recorded, and the first index, mean and weight of the last block.

    ``resid`` (static; the accurate mode): a block's running sum is Σ w·(y − a) about its
    anchor a, the value of its first element (or unit), instead of Σ w·y: its rounding is
    then k·eps of the spread inside the block, not of the data's magnitude, so the build's
    pooling decisions are those of the exact means but for true near-ties.  The records
    hold the residual sums (``_serial_fill`` adds the anchors back).
    """
    n = y.shape[0]
    dt = y.dtype
    n_i = _I32(n) if length is None else length
    barriers = start is not None or row_len is not None

    def merge_loop(floor, carry):
        # Merge the current block (f, S, W) with the top of the stack
        # (ft, St, Wt) while mean(top) >= mean(cur); cross-multiplied, W > 0.
        # The merge decision is recomputed from the carry (no extra state).
        def cond(c):
            f, S, W, St, Wt, _, _, _, *anchors = c
            if resid:  # at + St/Wt >= a + S/W
                a, at = anchors
                return (f > floor) & (St * W - S * Wt >= W * Wt * (a - at))
            return (f > floor) & (St * W >= S * Wt)

        def body(c):
            f, S, W, St, Wt, ft, sol, bid, *anchors = c
            if resid:  # the merged block's sum about the top's anchor
                a, at = anchors
                S = S + St + W * (a - at)
                a = at
            else:
                S = S + St
            W = W + Wt
            f = ft
            # New top: the block ending just before the merged block.  Only
            # reads here; the writes happen in the outer body, after this loop
            # has returned the buffers (so no copy is needed).  At f == 0 the
            # index -1 clamps to 0 and the garbage is never used (f > floor fails).
            e = f - 1
            St = _rd(sol, e)
            ft = _rd(bid, e)
            Wt = jnp.where(ft < e, _rd(sol, ft), _rd(w, e))
            if resid:
                anchors = [a, _value(y, w, units, ft)]
            return f, S, W, St, Wt, ft, sol, bid, *anchors

        return lax.while_loop(cond, body, carry)

    def outer_body(c):
        i, f, floor, S, W, St, Wt, ft, sol, bid, *anchors = c
        # Record the current block [f, i-1] unconditionally.  If the block
        # then absorbs element i these writes are dead (the block's real
        # record is rewritten when it is eventually pushed, and nothing reads
        # inside the current block), so absorb and push share one branch-free
        # path.
        e = i - 1
        sol = _wr(sol, f, W)
        sol = _wr(sol, e, S)  # after the W write: a one-element block keeps S
        bid = _wr(bid, e, f)
        if units is None:
            yi, wi, step = _rd(y, i), _rd(w, i), 1
        else:
            yi, wi, step = units.read(y, w, i)
        if resid:
            a, at = anchors
            absorb = W * (yi - a) <= S  # a + S/W >= y_i
        else:
            absorb = yi * W <= S  # mean(cur) >= y_i: pool (ties pool too)
        if barriers:
            if start is None:
                si = i % row_len == 0  # row_len is static: a multiply and shift
            else:
                si = _rd(start, i)
                if row_len is not None:
                    si = si | (i % row_len == 0)
            absorb = absorb & ~si
            # merges may not reach below a barrier
            floor = jnp.where(si, i, floor)
        # push: the current block becomes the top, element i the current block
        St = jnp.where(absorb, St, S)
        Wt = jnp.where(absorb, Wt, W)
        ft = jnp.where(absorb, ft, f)
        if resid:
            S = jnp.where(absorb, S + wi * (yi - a), jnp.zeros_like(S))
            anchors = [jnp.where(absorb, a, yi), jnp.where(absorb, at, a)]
        else:
            wyi = wi * yi
            S = jnp.where(absorb, S + wyi, wyi)
        W = jnp.where(absorb, W + wi, wi)
        f = jnp.where(absorb, f, i)
        # After a push, mean(top) < y_i, so merges only follow absorbs.
        f, S, W, St, Wt, ft, sol, bid, *anchors = merge_loop(
            floor, (f, S, W, St, Wt, ft, sol, bid, *anchors))
        return i + step, f, floor, S, W, St, Wt, ft, sol, bid, *anchors

    zero = jnp.zeros((), dt)
    i0 = _I32(0)
    y0, w0, i1 = (y[0], w[0], _I32(1)) if units is None else units.read(y, w, i0)
    S0, anchors = (zero, [y0, zero]) if resid else (w0 * y0, [])
    carry = (i1, i0, i0, S0, w0, zero, zero, i0, jnp.zeros(n, dt), jnp.zeros(n, _I32),
             *anchors)
    carry = lax.while_loop(lambda c: c[0] < n_i, outer_body, carry)
    _, f, _, S, W, _, _, _, sol, bid, *anchors = carry
    # The last block [f, n-1] is not recorded: it is handed to the fill as is.
    return sol, bid, f, (anchors[0] + S / W) if resid else S / W, W


def _two_sum(s, c, x):
    """``s + x`` and the running sum ``c`` of the rounding errors: the sum is ``s + c``.

    Knuth's TwoSum gives the exact error of ``s + x`` without a branch, and the errors are
    summed on their own (Ogita, Rump and Oishi's Sum2): as accurate as Kahan's compensated
    sum, but the loop-carried chain through ``s`` is one addition instead of Kahan's four
    (the next term waits for the compensation there), so a serial loop runs at the adds'
    throughput rather than their latency.
    """
    t = s + x
    b = t - s
    return t, c + ((s - (t - b)) + (x - b))


def _serial_fill(sol, bid, w, f, m, W, with_weights, y=None, length=None, units=None,
                 starts=False, check=False, resid=False):
    """Walk the recorded blocks right to left; write means and block ids (and pool weights).

    With ``starts`` (static) the second buffer gets pool-start flags (1 at the first slot of
    each pool, 0 elsewhere) instead of block ids.  ``check`` (accurate mode, no barriers):
    also return whether two neighbouring re-summed means came out of order (a unit of code 1
    counts with its own first and last values), found on the way instead of by a pass over
    the result.

    ``f, m, W``: first index, mean and weight of the last block (not recorded
    in the buffers).  Block ids are written as 0, -1, -2, ... from the right
    (the number of blocks is not tracked, to keep the build loop small);
    callers shift them with ``bid - bid[first element of the row]``.  With
    ``with_weights`` (static) a third buffer gets each element's pool weight;
    without, that buffer is a [1] dummy (XLA does not remove a dead loop
    buffer by itself, so it is kept out of the loop instead).

    ``y`` given (the accurate mode, used below float64): before a block is
    written, a nested loop re-sums its weight and the weighted residuals
    ``w (y - m)`` with compensation (``_two_sum``), and the block gets ``m + Σw(y-m)/Σw``
    and the re-summed weight.  The build's running sums are off by up to
    k·eps of the data's magnitude for a pool of k elements; the residuals are
    as small as the spread inside the pool and their compensated sum is off by
    a few eps of it.  ``length``: only the first ``length`` elements are filled.
    ``units`` (the build's): only a unit's first slot is read and written (the caller
    broadcasts a unit's values over its slots).  ``resid``: the records hold residual sums
    about each block's first value (``_serial_build``; ``y`` given); a block of one element
    or unit then has its exact mean, and only longer blocks are re-summed.
    """
    n = sol.shape[0]
    accurate = y is not None
    chunkwise = accurate and units is not None  # units carry their chunks' sums (dev)
    assert not chunkwise or units.dev is not None

    def first(e, f):  # the slot the walk over the block [f, e] starts at
        return e if units is None else units.first(e, f)

    def prev(i, f):  # the next slot to the left inside the block [f, .], or f - 1
        return i - 1 if units is None else jnp.where(i > f, units.head(i - 1), f - 1)

    def block_body(c):
        e, f, m, W, j, sol, bid, wsum, *order = c
        if accurate:
            def acc_body(c):
                i, sw, cw, sr, cr = c
                if chunkwise:
                    # a whole chunk inside the block (its last slot, its first >= f) adds its
                    # own sums, Σ w·(y − m) = dev + weight·(y_first − m); any other slot is an
                    # element.  A unit is a whole chunk, and a block ends where a unit does.
                    k = lax.shift_right_logical(i, _I32(_SHIFT))
                    whole = ((i & (_CHUNK - 1)) == _CHUNK - 1) & (i - (_CHUNK - 1) >= f)
                    wk, yi, wi = _rd(units.weight, k), _rd(y, i), _rd(w, i)
                    y0 = _rd(y, i - (_CHUNK - 1))
                    x_w = jnp.where(whole, wk, wi)
                    x_r = jnp.where(whole, _rd(units.dev, k) + wk * (y0 - m), wi * (yi - m))
                    nxt = jnp.where(whole, i - _CHUNK, i - 1)
                else:  # no units: element by element
                    yi, wi = _rd(y, i), _rd(w, i)
                    x_w, x_r, nxt = wi, wi * (yi - m), i - 1
                sw, cw = _two_sum(sw, cw, x_w)
                sr, cr = _two_sum(sr, cr, x_r)
                return nxt, sw, cw, sr, cr

            z = jnp.zeros((), sol.dtype)
            i0 = first(e, f)
            one = None
            if resid:
                # a block of one element or unit is exact already (its anchor, or the
                # unit's vectorised mean): no re-sum
                one = i0 == f
            if chunkwise:  # the walk starts at the block's last slot, not its unit's head
                i0 = e
            if resid:
                i0 = jnp.where(one, f - 1, i0)
            _, sw, cw, sr, cr = lax.while_loop(lambda c: c[0] >= f, acc_body, (i0, z, z, z, z))
            sw, sr = sw + cw, sr + cr
            if resid:
                m = jnp.where(one, m, m + sr / jnp.where(one, 1, sw))
                W = jnp.where(one, W, sw)
            else:
                m = m + sr / sw
                W = sw
            if check:  # the value to the right of this block, and whether one was out of order
                right, bad = order
                lo_v = hi_v = m
                if units is not None:
                    own, end = units.own(f)
                    lo_v = jnp.where(own, _rd(y, f), m)
                    hi_v = jnp.where(own, _rd(y, end), m)
                order = [lo_v, bad | (hi_v > right)]

        def fill_body(c):
            i, sol, bid, wsum = c
            if with_weights:
                wsum = _wr(wsum, i, W)
            return prev(i, f), _wr(sol, i, m), _wr(bid, i, (i == f) if starts else j), wsum

        e, sol, bid, wsum = lax.while_loop(lambda c: c[0] >= f, fill_body,
                                           (first(e, f), sol, bid, wsum))
        # e = f - 1 ends the next block.  Its record is read from the buffers
        # the fill loop returned (positions < f, not written yet): reading the
        # buffers from before the in-place fill would make XLA copy them.
        # At e = -1 the clamped read is garbage and the loop ends.
        S = _rd(sol, e)
        f = _rd(bid, e)
        W = jnp.where(f < e, _rd(sol, f), _rd(w, e))
        m = S / W
        if resid:  # the residual sum about the block's anchor
            m = m + _value(y, w, units, f)
        return e, f, m, W, j - 1, sol, bid, wsum, *order

    # every element is written; ones, not zeros: a second zeros broadcast would be merged with
    # the one that initialised sol, and XLA would then copy it to get two buffers
    wsum = jnp.ones(n if with_weights else 1, sol.dtype)
    e0 = _I32(n - 1) if length is None else length - 1
    order = [jnp.asarray(jnp.inf, sol.dtype), jnp.zeros((), bool)] if check else []
    carry = (e0, f, m, W, _I32(0), sol, bid, wsum, *order)
    _, _, _, _, _, sol, bid, wsum, *order = lax.while_loop(lambda c: c[0] >= 0, block_body,
                                                           carry)
    return (sol, bid, *([wsum] if with_weights else []), *order[1:])


def _resid(accurate, y):
    """Whether the build keeps residual sums (``_serial_build``): in the accurate mode below
    float64.  In float64 the plain sums decide the pools well enough, and the residual
    build's body would exceed XLA:CPU's small-loop budget (it would run op by op)."""
    return bool(accurate) and jnp.finfo(y.dtype).bits < 64


def _serial_flat(y, w, start, row_len=None, with_weights=False, accurate=False):
    """Serial PAV of a 1-D sequence (segments split at ``start`` and at
    multiples of ``row_len``).

    Returns (solution, descending block ids[, pool weights]); see ``_serial_fill``.
    """
    resid = _resid(accurate, y)
    sol, bid, f, m, W = _serial_build(y, w, start, row_len, resid=resid)
    return _serial_fill(sol, bid, w, f, m, W, with_weights, y if accurate else None,
                        resid=resid)


# Chunks of _CHUNK elements (``_serial_chunked``): from _UNITS_MIN elements the descending
# chunks enter the kernel as units, from _SKIP_MIN the clean chunks too (static choices, by
# shape; benchmarks/bench_projection.py times the paths).
_CHUNK = 32
_SHIFT = 5  # log2(_CHUNK)
_UNITS_MIN = 512
_SKIP_MIN = 4096


def _chunks(y, w):
    """The whole chunks of the data as [r, _CHUNK] rows, and the elements after them (the
    tail, fewer than _CHUNK; its y and w).

    Views, not copies: the rows are a reshape of the leading elements. (The kernel used to read
    a padded copy of the data; XLA:CPU fused the free flight's arithmetic into the padding, a
    scalar loop: the adhesion step of two blocks took 16.6 µs at N = 2000 against 12.4 µs at
    N = 2016, whose chunks are whole.)"""
    n = y.shape[0]
    c = _CHUNK
    r = n // c
    return (y[:r * c].reshape(r, c), w[:r * c].reshape(r, c), (y[r * c:], w[r * c:]))


def _chunk_stats(Y, Wp):
    """Per chunk [r]: (rises, min, max, total weight, Σ w·(y − y_first)).

    One variadic reduction (one pass over the data with five accumulators; XLA:CPU does not
    merge five separate reductions into one pass).  The results must be consumed by a
    loop (``_classify``): fused into a consumer over the elements, the reductions would be
    recomputed for every element.
    """
    r = Y.shape[0]
    up = jnp.concatenate([jnp.zeros((r, 1), _I32), (Y[:, 1:] > Y[:, :-1]).astype(_I32)], axis=1)

    def combine(a, b):
        return (a[0] + b[0], _min(a[1], b[1]), _max(a[2], b[2]), a[3] + b[3],
                a[4] + b[4])

    z = jnp.zeros((), Y.dtype)
    inf = jnp.asarray(jnp.inf, Y.dtype)
    return lax.reduce((up, Y, Y, Wp, Wp * (Y - Y[:, :1])), (_I32(0), inf, -inf, z, z),
                      combine, (1,))


def _classify(Y, Wp, tail, clean):
    """Each chunk's part in the kernel: [r] arrays (code, the pools that the clean runs before
    it add to the kernel's blocks, the chunk's mean and weight, its Σ w·(y − y_first), the
    slots a unit starting there spans, the first chunk of its run), ``code`` as in
    ``_Units``; the tail (``_chunks``), when there is one, is the last chunk, always of code
    0 (its elements enter the kernel one by one).

    *Pooled* (code 2): the chunk never rises; *clean* (only with ``clean``): it rises
    throughout, its first element lies above the maximum of everything before it and its
    last below the minimum of everything after it.  A run of consecutive clean chunks is one
    unit (code 1 at its first chunk, 3 at the others): it too is pools of its own, one
    kernel block that stands for L·_CHUNK pools.  Serial loops over the chunks (hoisted
    kernels; XLA:CPU runs a cumulative max/min as a reduce-window, several times slower):
    the running minimum from the right, then the running maximum, the codes, the runs, the
    counts and the means from the left (materialised: what the per-element passes read).
    """
    r, c = Y.shape
    rises, lo, hi, wsum, dev = _chunk_stats(Y, Wp)
    first, last = Y[:, 0], Y[:, -1]
    yt = tail[0]
    if yt.shape[0]:  # the tail: its min and max count for the chunks before it; never a unit
        def extend(a, v):
            return jnp.concatenate([a, jnp.reshape(v, (1,)).astype(a.dtype)])

        rises, wsum, dev = extend(rises, 0), extend(wsum, 1), extend(dev, 0)
        lo = extend(lo, lax.reduce(yt, jnp.asarray(jnp.inf, yt.dtype), _min, (0,)))
        hi = extend(hi, lax.reduce(yt, jnp.asarray(-jnp.inf, yt.dtype), _max, (0,)))
        first, last = extend(first, yt[0]), extend(last, yt[-1])
    last_full = _I32(r)  # chunks below this index are whole
    r = rises.shape[0]  # the chunks, the tail included
    big = jnp.asarray(jnp.inf, Y.dtype)
    if clean:
        def sweep(s):
            j, mn, right = s
            j = j - 1
            return j, _min(mn, _rd(lo, j)), _wr(right, j, mn)  # min after chunk j

        right = lax.while_loop(lambda s: s[0] > 0, sweep, (_I32(r), big, jnp.empty_like(lo)))[2]

    def flags(s):
        # ex: the pools that the clean runs so far add; h, exh: the current run's first chunk
        # and ex there; was: whether chunk i - 1 was clean
        i, mx, ex, h, exh, was, code, extra, mean, weight, span, head = s
        ri = _rd(rises, i)
        pooled = (ri == 0) & (i < last_full)
        if clean:
            cl = (ri == c - 1) & (mx < _rd(first, i)) & (_rd(last, i) < _rd(right, i))
            mx = _max(mx, _rd(hi, i))
        else:
            cl = jnp.zeros((), bool)
        run = cl & was  # chunk i continues the run that starts at chunk h
        h = jnp.where(run, h, i)
        exh = jnp.where(run, exh, ex)
        wi = _rd(wsum, i)
        cd = jnp.where(pooled, _I32(2), jnp.where(cl, jnp.where(run, _I32(3), _I32(1)), 0))
        # the run's L chunks are one kernel block and L·c pools: c per chunk, one less
        # after it
        ahead = exh + c * (i - h)
        return (i + 1, mx, jnp.where(cl, ahead + (c - 1), ex), h, exh, cl,
                _wr(code, i, cd), _wr(extra, i, jnp.where(cl, ahead, ex)),
                _wr(mean, i, _rd(first, i) + _rd(dev, i) / wi), _wr(weight, i, wi),
                _wr(span, h, c * (i - h + 1)), _wr(head, i, h))

    z = _I32(0)
    out = lax.while_loop(lambda s: s[0] < r, flags,
                         (z, -big, z, z, z, jnp.zeros((), bool), jnp.empty(r, _I32),
                          jnp.empty(r, _I32), jnp.empty_like(wsum), jnp.empty_like(wsum),
                          jnp.empty(r, _I32), jnp.empty(r, _I32)))
    code, extra, mean, weight, span, head = out[6:]
    return code, extra, mean, weight, dev, span, head


def _kernel_rows(y, w, length, with_weights, accurate, code, mean, weight, starts=False,
                 check=False, dev=None, span=None):
    """The serial kernel on the data [n] cut in chunks of _CHUNK (the last may be partial),
    up to ``length`` (>= 1) elements, each chunk as ``code`` says (``_Units``; ``mean``,
    ``weight`` [r] for the units of code 2, ``span`` the slots of each unit).

    Returns (solution, block ids from 0 (``starts``: pool-start flags as int32), [pool
    weights], [with ``check``: ``_serial_fill``'s flag]) as [n] arrays with a unit's values
    at its first slot only (``_spread`` copies them over its row).
    """
    units = _Units(code, mean, weight, dev if accurate else None, span)
    resid = _resid(accurate, y)
    sol, bid, f, m, W = _serial_build(y, w, None, length=length, units=units, resid=resid)
    sol, bid, *rest = _serial_fill(sol, bid, w, f, m, W, with_weights,
                                   y if accurate else None, length=length, units=units,
                                   starts=starts, check=check, resid=resid)
    return (sol, bid if starts else bid - bid[0], *rest)


def _spread(unit, a):
    """A unit's value (at its first slot) over its row: [r, c]."""
    return jnp.where(unit[:, None], a[:, :1], a)


def _serial_chunked(y, w, with_weights, accurate, clean=True, starts=False, check=False):
    """``_serial_single`` without barriers, one kernel iteration per chunk where a chunk
    must lie inside one pool or be pools of its own.

    The data are cut into chunks of ``_CHUNK`` elements, and each chunk is classified by
    vectorised tests (``_chunk_stats``):

    - *descending* (non-increasing, ``y[i+1] <= y[i]`` throughout): the chunk lies inside
      one pool.  A pool boundary between i and i + 1 needs ``y[i+1] > y[i]`` (the last
      element of a pool is at most its mean, the first of the next at least its own, and
      the means increase), so the chunk enters the kernel as one *unit*: its mean and
      total weight, one iteration instead of ``_CHUNK``.
    - *clean* (with ``clean``): strictly increasing, its first element above every element
      before it and its last below every element after it (``_classify``).  A pool's mean
      lies between its elements, so no pool can reach into a clean chunk: each of its
      elements is its own pool.  It too enters the kernel as one unit, its first element
      (value and weight) standing for the chunk: the unit is compared with the block
      before it exactly as that element would be, and every block after it has a mean
      above the chunk's last element, so it merges with nothing, as its elements would
      not, and no other pool changes.  Its elements then get their own values back
      (exactly) and a pool id each.  Ties are never clean (PAV pools them).
    - otherwise the chunk enters the kernel element by element.

    A step's data are the previous, sorted state plus a small displacement: free particles
    are clean chunks, a congested block that is compressed is a run of descending chunks,
    so the cost is a few vectorised passes plus the kernel over the edges of the congested
    blocks (``benchmarks/bench_projection.py``: the stepper's data).  Same pools as the
    plain kernel; the means to round-off.  ``starts``: pool-start flags (bool) instead of
    block ids; ``check``: the fill's order flag last (see ``_serial_fill``).
    """
    n = y.shape[0]
    c = _CHUNK
    Y, Wp, tail = _chunks(y, w)
    r = Y.shape[0]  # whole chunks
    code, extra, mean, weight, dev, span, head = _classify(Y, Wp, tail, clean)
    flat = _kernel_rows(y, w, jnp.asarray(n, _I32), with_weights, accurate, code, mean,
                        weight, starts, check, dev, span)
    order = flat[2 + int(with_weights):]
    flat = list(flat[:2 + int(with_weights)])
    if starts:
        flat[1] = flat[1] != 0
    sol, ids, *wsum = (a[:r * c].reshape(r, c) for a in flat)  # the whole chunks' rows
    # the kernel's output under them is final for the tail, but for the tail's ids, which
    # follow the extra pools of every clean run
    if clean and not starts and n > r * c:
        flat[1] = flat[1] + extra[r]
    unit = (code != 0)[:r]
    col = jnp.arange(c, dtype=_I32)[None, :]
    sol = _spread(unit, sol)
    wsum = [_spread(unit, v) for v in wsum]
    if starts:  # a unit's pool can only start at its first slot
        ids = jnp.where(unit[:, None], (col == 0) & ids[:, :1], ids)
    elif clean:  # a run's block id is at its first chunk's first slot
        ids = jnp.where(unit[:, None], ids[:, 0][head[:r]][:, None], ids)
    else:
        ids = _spread(unit, ids)
    if clean:
        # a clean run is one pool in the kernel and L·c pools here, exactly its own values
        is_clean = ((code & 1) == 1)[:r, None]
        sol = jnp.where(is_clean, Y, sol)
        wsum = [jnp.where(is_clean, Wp, v) for v in wsum]
        if starts:
            ids = ids | is_clean
        else:
            ids = ids + extra[:r, None] + jnp.where(is_clean, col, 0)
    rows = (sol, ids, *wsum)
    if n == r * c:
        return (*(a.reshape(-1) for a in rows), *order)
    # the rows written over the kernel's own output, whose tail is final (in place: no
    # concatenation, which XLA:CPU would fuse into the consumers as scalar loops)
    return (*(lax.dynamic_update_slice(f, a.reshape(-1), (0,)) for f, a in zip(flat, rows,
                                                                             strict=True)),
            *order)


def _serial_single(y, w, start, with_weights, accurate=False, skip=True, starts=False,
                   check=False):
    """One system: (solution, block ids from 0 or, with ``starts``, pool-start flags
    [, pool weights] [, with ``check`` (accurate, no barriers): whether the solution
    decreases somewhere])."""
    if skip and start is None and y.shape[0] >= _UNITS_MIN:
        out = _serial_chunked(y, w, with_weights, accurate, clean=y.shape[0] >= _SKIP_MIN,
                              starts=starts, check=check and accurate)
        return out + ((_decreases(out[0]),) if check and not accurate else ())
    sol, bid, *wsum = _serial_flat(y, w, start, with_weights=with_weights, accurate=accurate)
    out = (sol, _starts(bid) if starts else bid - bid[0], *wsum)
    return out + ((_decreases(sol),) if check else ())


def _decreases(sol):
    """Whether ``sol`` [..., n] decreases somewhere (per row)."""
    return jnp.any(sol[..., 1:] < sol[..., :-1], axis=-1)


def _starts(ids):
    """Pool-start flags [..., n] from block ids."""
    first = jnp.ones(ids.shape[:-1] + (1,), bool)
    return jnp.concatenate([first, ids[..., 1:] != ids[..., :-1]], axis=-1)


def _serial_rows(y, w, start, with_weights, accurate=False):
    """[B, n] problem as one serial pass over the concatenated rows."""
    B, n = y.shape
    flags = None if start is None else jnp.broadcast_to(start, (B, n)).reshape(B * n)
    sol, bid, *wsum = (a.reshape(B, n) for a in _serial_flat(
        y.reshape(B * n), w.reshape(B * n), flags, row_len=n, with_weights=with_weights,
        accurate=accurate))
    return (sol, bid - bid[:, :1], *wsum)


# ---------------------------------------------------------------------------
# Lockstep batched kernel
# ---------------------------------------------------------------------------

_LOCKSTEP_CHUNK = 16
_PIB = "promise_in_bounds"


def _resum_rows(y, w, sol, bid):
    """[B, n]: each pool's mean and weight re-summed with compensation, vectorised.

    The lockstep kernel's accurate mode (the serial kernel does this in its fill): the
    mean is corrected by the weighted mean of the residuals ``y - sol``, both sums over
    each pool taken by Kahan-compensated two-level scans (``_sums.segmented_cumsum``).
    """
    from ._sums import segmented_cumsum

    n = y.shape[1]
    ones = jnp.ones(y.shape[:1] + (1,), bool)
    first = jnp.concatenate([ones, bid[:, 1:] != bid[:, :-1]], axis=1)
    last = jnp.concatenate([first[:, 1:], ones], axis=1)

    def row(y, w, S, ids, first, last):
        totals = jax.vmap(segmented_cumsum, in_axes=(0, None))(jnp.stack([w, w * (y - S)]),
                                                                first)
        totals = jnp.where(last, totals, jnp.zeros_like(totals))
        sw, swr = (jax.ops.segment_sum(t, ids, num_segments=n, indices_are_sorted=True)
                   for t in totals)
        sw = jnp.where(sw > 0, sw, jnp.ones_like(sw))
        return S + (swr / sw)[ids], sw[ids]

    return jax.vmap(row)(y, w, sol, bid, first, last)


def _lockstep_rows(y, w, start, with_weights, accurate=False):
    """[B, n] problem with all rows advanced together, one action per trip."""
    B, n = y.shape
    dt = y.dtype
    if dt == jnp.float32 and n > 2**24:
        raise ValueError("lockstep PAV stores indices as float32: n must be <= 2**24")
    # Packed per-element data (one gather per trip): w*y and w, with the
    # barrier flag carried as the sign of w (weights are > 0).
    ws = w if start is None else jnp.where(start, -w, w)
    xdata = jnp.stack([w * y, ws], axis=-1).reshape(B * n, 2)
    base = jnp.arange(B, dtype=_I32) * n
    n_i = _I32(n)

    def can_merge(f, floor, S, W, St, Wt):
        return (f > floor) & (St * W >= S * Wt)

    def trip(c):
        # Per row: i next element, f first index of the current block, floor
        # last barrier, k blocks on the stack, (S, W) current block,
        # (St, Wt, ft) top block, x the next element's packed data.
        i, f, floor, k, S, W, St, Wt, ft, x, stack = c
        xwy, xw = x[:, 0], x[:, 1]
        wx = jnp.abs(xw)
        barrier = xw < 0
        merge = can_merge(f, floor, S, W, St, Wt)
        adv = ~merge & (i < n_i)
        absorb = adv & ~barrier & (xwy * W <= S * wx)
        push = adv & ~absorb
        # Write every row's current block at its slot k: for pushing rows this
        # is the push; for the others slot k is above the top and gets
        # overwritten before it is read.  One scatter, no masking.
        rec = jnp.stack([S, W, f.astype(dt)], axis=-1)
        stack = stack.at[base + k].set(rec, mode=_PIB)
        S2 = jnp.where(merge, S + St, jnp.where(push, xwy, jnp.where(absorb, S + xwy, S)))
        W2 = jnp.where(merge, W + Wt, jnp.where(push, wx, jnp.where(absorb, W + wx, W)))
        f2 = jnp.where(merge, ft, jnp.where(push, i, f))
        floor2 = jnp.where(push & barrier, i, floor)
        k2 = k + push.astype(_I32) - merge.astype(_I32)
        i2 = i + adv.astype(_I32)
        # New top for every row, gathered from the updated stack (after a push
        # it is the block just written, after a merge the one below).
        top = stack.at[base + jnp.maximum(k2 - 1, 0)].get(mode=_PIB)
        ft2 = top[:, 2].astype(_I32)
        # The next trip's scatter must come after this gather or XLA copies
        # the stack every trip.  Make its index depend on the gather: ft2 >= 0,
        # so the shift adds 0, but XLA cannot prove it.
        k2 = k2 + (ft2 >> 31)
        x2 = xdata.at[base + jnp.minimum(i2, n_i - 1)].get(mode=_PIB)
        return i2, f2, floor2, k2, S2, W2, top[:, 0], top[:, 1], ft2, x2, stack

    def any_active(c):
        i, f, floor, _, S, W, St, Wt = c[:8]
        return jnp.any((i < n_i) | can_merge(f, floor, S, W, St, Wt))

    def chunk(ct):
        # A rolled inner loop: unrolling lets XLA fuse across trips and
        # duplicate the gathers into every consumer.
        c, t = ct
        return lax.fori_loop(0, _LOCKSTEP_CHUNK, lambda _, c: trip(c), c), t + _LOCKSTEP_CHUNK

    zb = jnp.zeros(B, dt)
    ib = jnp.zeros(B, _I32)
    x0 = xdata[base]
    x1 = xdata.at[base + min(1, n - 1)].get(mode=_PIB)
    carry = (ib + 1, ib, ib, ib, x0[:, 0], jnp.abs(x0[:, 1]), zb, zb, ib, x1,
             jnp.zeros((B * n, 3), dt))
    max_trips = 2 * n  # every row needs at most n - 1 advances and n - 1 merges
    carry, _ = lax.while_loop(
        lambda ct: any_active(ct[0]) & (ct[1] < max_trips), chunk, (carry, _I32(0)))
    _, f, _, k, S, W, _, _, _, _, stack = carry
    stack = stack.at[base + k].set(jnp.stack([S, W, f.astype(dt)], axis=-1), mode=_PIB)
    # Rebuild: slot j < K holds block j (its first index in column 2).
    stack = stack.reshape(B, n, 3)
    means = stack[:, :, 0] / stack[:, :, 1]
    weights = stack[:, :, 1]
    slot = jnp.arange(n, dtype=_I32)
    first = stack[:, :, 2].astype(_I32)
    first = jnp.where((slot[None, :] >= 1) & (slot[None, :] <= k[:, None]), first, n)
    flags = jnp.zeros((B, n + 1), _I32).at[jnp.arange(B)[:, None], first].set(1, mode="drop")
    bid = jnp.cumsum(flags[:, :n], axis=1, dtype=_I32)
    sol = jnp.take_along_axis(means, bid, axis=1, mode="clip")
    if accurate:
        sol, wsum = _resum_rows(y, w, sol, bid)
        return (sol, bid, wsum) if with_weights else (sol, bid)
    if not with_weights:
        return sol, bid
    return sol, bid, jnp.take_along_axis(weights, bid, axis=1, mode="clip")


# ---------------------------------------------------------------------------
# vmap plumbing
# ---------------------------------------------------------------------------

_METHODS = {"serial": _serial_rows, "lockstep": _lockstep_rows}


def _batched_auto(y, w, start, with_weights, accurate=False):
    # Chosen when lowering: the serial kernel on CPU, lockstep elsewhere.
    kw = dict(with_weights=with_weights, accurate=accurate)
    return lax.platform_dependent(
        y, w, start, cpu=functools.partial(_serial_rows, **kw),
        default=functools.partial(_lockstep_rows, **kw))


def _bcast(x, batched, shape):
    return x if batched else jnp.broadcast_to(x, shape)


@functools.cache
def _batched_fn(method, barriers, with_weights, accurate=False):
    """custom_vmap'd kernel on [B, n] arrays: ``fn(y, w)`` or ``fn(y, w, start)``.

    A vmap over it (nested vmap of ``pav``) folds the new batch axis into the
    row axis and calls ``fn`` again, so any depth of nesting ends up in one
    batched kernel call.
    """
    impl = _batched_auto if method == "auto" else _METHODS[method]

    def raw(*args):
        y, w = args[:2]
        return impl(y, w, args[2] if barriers else None, with_weights, accurate)

    fn = jax.custom_batching.custom_vmap(raw)

    @fn.def_vmap
    def rule(axis_size, in_batched, *args):
        if not any(in_batched):  # a vmap that batches only something else (e.g. tangents)
            out = raw(*args)
            return out, (False,) * len(out)
        # arguments are [A, B, n] (batched) or [B, n] (broadcast here)
        B, n = next(a.shape[1:] for a, b in zip(args, in_batched, strict=True) if b)
        shape = (axis_size, B, n)
        args = [_bcast(a, b, shape).reshape(axis_size * B, n)
                for a, b in zip(args, in_batched, strict=True)]
        out = tuple(a.reshape(shape) for a in fn(*args))
        return out, (True,) * len(out)

    return fn


@functools.cache
def _core(barriers, with_weights, accurate=False, starts=False, check=False):
    """custom_vmap'd single-system kernel: ``fn(y, w)`` or ``fn(y, w, start)``."""

    def raw(*args):
        return _serial_single(args[0], args[1], args[2] if barriers else None, with_weights,
                              accurate, starts=starts, check=check)

    fn = jax.custom_batching.custom_vmap(raw)

    @fn.def_vmap
    def rule(axis_size, in_batched, *args):
        # vmap of the single-system kernel: broadcast what is not batched, then
        # one call of the batched kernel on [axis_size, n] arrays.
        if not any(in_batched):
            out = raw(*args)
            return out, (False,) * len(out)
        shape = (axis_size, args[0].shape[-1])
        args = [_bcast(a, b, shape) for a, b in zip(args, in_batched, strict=True)]
        out = _batched_fn("auto", barriers, with_weights, accurate)(*args)
        if starts:
            out = (out[0], _starts(out[1]), *out[2:])
        if check:
            out = (*out, _decreases(out[0]))
        return out, (True,) * len(out)

    return fn


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------


def _compute_dtype(dtype):
    """float32/float64 are used as is; narrower floats compute in float32 and
    integers in the default float type."""
    if dtype in (jnp.float32, jnp.float64):
        return jnp.dtype(dtype)
    if jnp.issubdtype(dtype, jnp.floating):
        return jnp.dtype(jnp.float32)
    return jnp.dtype(jax.dtypes.canonicalize_dtype(jnp.float64))


def _prepare(y, w, start, ndim):
    y = jnp.asarray(y)
    w = jnp.asarray(w)
    if y.ndim != ndim or w.shape != y.shape:
        raise ValueError(f"pav: expected y and w of the same {ndim}-D shape, "
                         f"got {y.shape} and {w.shape}")
    cdt = _compute_dtype(y.dtype)
    out_dt = y.dtype if jnp.issubdtype(y.dtype, jnp.floating) else cdt
    if start is not None:
        start = jnp.asarray(start).astype(bool)
        if start.shape != y.shape[-1:] and start.shape != y.shape:
            raise ValueError(f"pav: start must have shape {y.shape[-1:]} or {y.shape}, "
                             f"got {start.shape}")
    return y.astype(cdt), w.astype(cdt), start, out_dt


def pav(y, w, start=None, *, with_weights=False, accurate=False, starts=False, check=False):
    """Weighted L2 isotonic (non-decreasing) regression by pool-adjacent-violators.

    Solves ``min_x sum_i w_i (x_i - y_i)^2`` subject to ``x`` non-decreasing
    (independently on each segment when ``start`` is given).

    Args:
      y, w: ``[n]`` float arrays, ``w > 0``, finite; float32 or float64
        (output dtype follows ``y``; ``w`` is cast to it).
      start: optional bool ``[n]``.  ``start[i]`` True forbids pooling element
        ``i`` with element ``i - 1`` (a barrier: the regression is then done
        independently on each segment).  ``start[0]`` is ignored.
      with_weights: also return each element's pool weight (what a derivative
        rule divides by; the kernel has it, a segment sum would cost a scatter).
      accurate: re-sum each pool's weight and mean with compensation (the
        serial kernel does it while it writes the pools, the lockstep kernel with
        vectorised scans); meant for float32, where one running sum over a pool
        of k elements is off by up to k·eps of the data's magnitude.  The means
        of two neighbouring pools may then come out of order by round-off (a
        near-tie the build's rounding split): the caller merges those.
      starts: return pool-start flags (bool ``[n]``, True at the first element of each
        pool) instead of block ids: what a stepper needs, one pass over the data cheaper
        on the path for large unsegmented data.
      check: also return (last) whether the solution decreases somewhere (only without
        ``start``): the accurate mode's caller repairs that; on the path for large data the
        kernel finds it on the way.

    Returns:
      ``(solution, block_id)``: ``solution`` ``[n]`` with ``y``'s dtype;
      ``block_id`` int32 ``[n]``, non-decreasing, 0 at element 0, incremented
      by 1 at the first element of each pool, so
      ``jax.ops.segment_sum(v, block_id, num_segments=n, indices_are_sorted=True)``
      sums over pools.  With ``with_weights``, a third array ``[n]``: the
      pool's total weight ``sum_{j in pool(i)} w_j`` at every element i (in
      the compute dtype, summed in the kernel's order).

    Pools are maximal: adjacent blocks merge when ``mean(left) >= mean(right)``
    (tested cross-multiplied, without division), so block means are strictly
    increasing except across a barrier.

    Not differentiable (data-dependent loops): call it on
    ``lax.stop_gradient``-ed inputs inside your own ``custom_jvp``/``custom_vjp``.
    Under ``jax.vmap`` (nested or with only some arguments batched) it runs a
    batched kernel, see ``pav_batched``.
    """
    y, w, start, out_dt = _prepare(y, w, start, 1)
    if check and start is not None:
        raise ValueError("pav: check is only for data without start")
    if y.shape[0] == 0:
        out = (y.astype(out_dt), jnp.zeros(0, bool if starts else _I32),
               *([w] if with_weights else []), *([jnp.zeros((), bool)] if check else []))
    else:
        out = _pav_jit(y, w, start, bool(with_weights), bool(accurate), bool(starts),
                       bool(check))
    return (out[0].astype(out_dt),) + tuple(out[1:])


@functools.partial(jax.jit, static_argnums=(3, 4, 5, 6))
def _pav_jit(y, w, start, with_weights, accurate, starts, check):
    # One compiled program per shape also for eager calls (un-jitted, the
    # loops and the ops around them would be dispatched one by one).
    if start is None:
        return _core(False, with_weights, accurate, starts, check)(y, w)
    return _core(True, with_weights, accurate, starts)(y, w, start)


def pav_batched(y, w, start=None, method="auto"):
    """``pav`` on each row of ``[B, n]`` arrays (what ``jax.vmap(pav)`` runs).

    Args:
      y, w: ``[B, n]``.
      start: None, ``[n]`` (shared by all rows) or ``[B, n]``.
      method: ``"auto"`` (``"serial"`` on CPU, ``"lockstep"`` elsewhere),
        ``"serial"`` or ``"lockstep"``; see the module docstring.
    """
    if method not in ("auto", *_METHODS):
        raise ValueError(f"pav_batched: unknown method {method!r}")
    y, w, start, out_dt = _prepare(y, w, start, 2)
    B, n = y.shape
    if B == 0 or n == 0:
        return y.astype(out_dt), jnp.zeros(y.shape, _I32)
    if start is not None:
        start = jnp.broadcast_to(start, (B, n))
    sol, bid = _batched_jit(y, w, start, method)
    return sol.astype(out_dt), bid


@functools.partial(jax.jit, static_argnums=3)
def _batched_jit(y, w, start, method):
    if start is None:
        return _batched_fn(method, False, False)(y, w)
    return _batched_fn(method, True, False)(y, w, start)


# ---------------------------------------------------------------------------
# Host backend (optional)
# ---------------------------------------------------------------------------


def _scipy_rows(y, w, start):
    """numpy: per row, per segment scipy isotonic regression; returns (x, block_id)."""
    from scipy.optimize import isotonic_regression

    shape = y.shape
    n = shape[-1]
    y2 = np.asarray(y, dtype=np.float64).reshape(-1, n)
    w2 = np.broadcast_to(np.asarray(w, dtype=np.float64), shape).reshape(-1, n)
    s2 = np.broadcast_to(np.asarray(start, dtype=bool), shape).reshape(-1, n)
    x = np.empty_like(y2)
    bid = np.empty(y2.shape, dtype=np.int32)
    for r in range(y2.shape[0]):
        cuts = np.flatnonzero(s2[r, 1:]) + 1
        bounds = np.concatenate([[0], cuts, [n]])
        nblocks = 0
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            res = isotonic_regression(y2[r, a:b], weights=w2[r, a:b])
            x[r, a:b] = res.x
            lengths = np.diff(res.blocks)
            bid[r, a:b] = nblocks + np.repeat(np.arange(lengths.size), lengths)
            nblocks += lengths.size
    return x.reshape(shape).astype(np.asarray(y).dtype), bid.reshape(shape)


def pav_scipy(y, w, start=None):
    """``pav`` (no ``with_weights``) computed on the host by scipy's ``isotonic_regression``.

    Optional backend (``jax.pure_callback``; needs scipy; each call is a
    device-host round trip, timed in ``benchmarks/bench_projection.py``).  Segments are solved
    one scipy call each.  Under ``vmap`` the callback receives the whole batch
    at once (``vmap_method="broadcast_all"``).
    """
    y, w, start, out_dt = _prepare(y, w, start, 1)  # the dtypes and checks of ``pav``
    start = jnp.zeros(y.shape, bool) if start is None else start
    out = (jax.ShapeDtypeStruct(y.shape, y.dtype), jax.ShapeDtypeStruct(y.shape, jnp.int32))
    sol, bid = jax.pure_callback(_scipy_rows, out, y, w, start, vmap_method="broadcast_all")
    return sol.astype(out_dt), bid
