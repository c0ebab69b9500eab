"""Tests of the PAV kernels in jgranular._pav against scipy.optimize.isotonic_regression."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import ref_pav
from hypothesis import given, settings
from hypothesis import strategies as st
from jax import lax

from jgranular._pav import pav, pav_batched, pav_scipy

# ---------------------------------------------------------------------------
# independent reference and checks
# ---------------------------------------------------------------------------


def check_structure(sol, bid, y, w, start=None, rtol=1e-12):
    """block_id contract: 0 at the start, +1 at each new pool, pools of the
    solution, strictly increasing means except across a barrier."""
    sol = np.asarray(sol, np.float64)
    bid = np.asarray(bid)
    y = np.asarray(y, np.float64)
    w = np.asarray(w, np.float64)
    n = y.size
    start = np.zeros(n, bool) if start is None else np.asarray(start, bool)
    assert bid.dtype == np.int32
    assert bid[0] == 0
    d = np.diff(bid)
    assert set(np.unique(d)) <= {0, 1}
    # a barrier always starts a new block
    assert np.all(d[start[1:]] == 1)
    K = bid[-1] + 1
    num = np.bincount(bid, w * y, K)
    den = np.bincount(bid, w, K)
    means = num / den
    scale = max(1.0, np.abs(y).max())
    np.testing.assert_allclose(sol, means[bid], rtol=rtol, atol=rtol * scale)
    # constant inside each block (exactly: one value written per block)
    assert np.all(np.diff(sol)[d == 0] == 0)
    firsts = np.flatnonzero(np.r_[True, d == 1])
    across_barrier = start[firsts[1:]]
    assert np.all((np.diff(means) > 0) | across_barrier)


def check(y, w, start=None, rtol=1e-12, exact_blocks=True):
    yj, wj = jnp.asarray(y), jnp.asarray(w)
    sol, bid = jax.jit(pav)(yj, wj, None if start is None else jnp.asarray(start))
    assert sol.dtype == yj.dtype and sol.shape == yj.shape
    x_ref, bid_ref = ref_pav(y, w, start)
    scale = max(1.0, np.abs(np.asarray(y, np.float64)).max())
    np.testing.assert_allclose(np.asarray(sol, np.float64), x_ref, rtol=rtol, atol=rtol * scale)
    if exact_blocks:
        np.testing.assert_array_equal(np.asarray(bid), bid_ref)
    check_structure(sol, bid, y, w, start, rtol=rtol)
    return sol, bid


RNG = np.random.default_rng(20240601)

# ---------------------------------------------------------------------------
# single system
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 10, 257, 4000])
def test_random_weighted(n):
    y = RNG.normal(size=n) + np.linspace(0, 2, n)
    w = RNG.uniform(0.05, 5.0, n)
    check(y, w)


def test_special_inputs():
    n = 64
    w = RNG.uniform(0.1, 3.0, n)
    check(np.sort(RNG.normal(size=n)), w)  # already sorted: n blocks
    check(np.sort(RNG.normal(size=n))[::-1].copy(), w)  # reversed: one block
    # constant input: one pool (ties merge).  Integer weights keep every sum
    # exact; with arbitrary weights rounding makes "equal" means differ by an
    # ulp, and then neither scipy nor this kernel need give one pool.
    sol, bid = check(np.full(n, 2.5), RNG.integers(1, 9, n).astype(np.float64))
    assert np.all(np.asarray(bid) == 0)
    sol, bid = jax.jit(pav)(np.full(n, 2.5), w)
    np.testing.assert_allclose(np.asarray(sol), 2.5, rtol=1e-15)
    check(np.array([2.0, 1.0]), np.array([1.0, 3.0]))
    check(np.array([1.0, 2.0]), np.array([1.0, 3.0]))
    check(np.array([4.0]), np.array([0.5]))


def test_ties_pool_maximally():
    # integer data and power-of-two weights: every sum and product is exact
    y = RNG.integers(0, 4, 200).astype(np.float64)
    w = 2.0 ** RNG.integers(0, 3, 200)
    check(y, w)
    sol, bid = check(np.array([1.0, 1.0, 2.0, 2.0, 2.0, 3.0]), np.ones(6))
    np.testing.assert_array_equal(np.asarray(bid), [0, 0, 1, 1, 1, 2])
    # mean(left) == mean(right) after pooling: they merge
    sol, bid = check(np.array([3.0, 1.0, 2.0, 2.0]), np.array([1.0, 1.0, 1.0, 2.0]))
    np.testing.assert_array_equal(np.asarray(bid), [0, 0, 0, 0])


def test_large_dynamic_range():
    n = 300
    y = RNG.normal(size=n) * 10.0 ** RNG.uniform(-8, 8, n)
    w = 10.0 ** RNG.uniform(-6, 6, n)
    check(y, w, rtol=1e-9)


@pytest.mark.parametrize("p", [0.03, 0.3, 1.0])
def test_barriers(p):
    n = 257
    y = RNG.normal(size=n) + np.linspace(0, 1, n)
    w = RNG.uniform(0.1, 2.0, n)
    start = RNG.random(n) < p
    sol, bid = check(y, w, start)
    if p == 1.0:
        np.testing.assert_allclose(np.asarray(sol), y)
        np.testing.assert_array_equal(np.asarray(bid), np.arange(n))


def test_start0_ignored():
    y = RNG.normal(size=50)
    w = RNG.uniform(0.1, 2.0, 50)
    s = RNG.random(50) < 0.2
    s0, s1 = s.copy(), s.copy()
    s0[0], s1[0] = False, True
    a = jax.jit(pav)(y, w, s0)
    b = jax.jit(pav)(y, w, s1)
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))


def test_float32_in_float32_out():
    n = 500
    y = (RNG.normal(size=n) + np.linspace(0, 2, n)).astype(np.float32)
    w = RNG.uniform(0.1, 2.0, n).astype(np.float32)
    sol, bid = check(y, w, rtol=2e-5, exact_blocks=False)
    assert sol.dtype == jnp.float32 and bid.dtype == jnp.int32
    start = RNG.random(n) < 0.05
    sol, bid = check(y, w, start, rtol=2e-5, exact_blocks=False)
    assert sol.dtype == jnp.float32
    # float64 weights are cast to y's dtype
    sol, _ = pav(jnp.asarray(y), jnp.asarray(w, jnp.float64))
    assert sol.dtype == jnp.float32


def test_other_dtypes():
    y = RNG.normal(size=20)
    w = RNG.uniform(0.5, 2.0, 20)
    sol, bid = pav(jnp.asarray(y, jnp.float16), jnp.asarray(w, jnp.float16))
    assert sol.dtype == jnp.float16  # computed in float32, returned as float16
    np.testing.assert_allclose(np.asarray(sol, np.float64), ref_pav(y, w)[0], rtol=2e-2, atol=2e-2)
    yi = RNG.integers(0, 5, 20)
    sol, bid = pav(jnp.asarray(yi), jnp.ones(20))
    assert jnp.issubdtype(sol.dtype, jnp.floating)
    np.testing.assert_allclose(np.asarray(sol), ref_pav(yi, np.ones(20))[0], rtol=1e-12)


def test_eager_and_empty():
    y = RNG.normal(size=9)
    sol, bid = pav(y, np.ones(9))
    x_ref, bid_ref = ref_pav(y, np.ones(9))
    np.testing.assert_allclose(np.asarray(sol), x_ref, rtol=1e-12)
    sol, bid = pav(jnp.zeros(0), jnp.zeros(0))
    assert sol.shape == (0,) and bid.shape == (0,)
    with pytest.raises(ValueError):
        pav(jnp.zeros((2, 3)), jnp.zeros((2, 3)))


def test_inside_scan():
    """Called every step of a scan, as the simulator does."""
    n, T = 200, 20
    x0 = np.sort(RNG.normal(size=n))
    v = RNG.normal(size=n)
    m = RNG.uniform(0.5, 1.5, n)
    gaps = np.full(n, 0.002).cumsum()

    @jax.jit
    def run(x0, v, m):
        def step(x, _):
            s, b = pav(x + 0.05 * v - gaps, m)
            return s + gaps, b[-1]
        return lax.scan(step, x0, None, length=T)

    x, nblocks = run(x0, v, m)
    xr = x0
    for t in range(T):
        s, b = ref_pav(xr + 0.05 * v - gaps, m)
        xr = s + gaps
        assert nblocks[t] == b[-1]
    np.testing.assert_allclose(np.asarray(x), xr, rtol=1e-12, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    n=st.sampled_from([1, 2, 3, 5, 8, 31]),
    seed=st.integers(0, 2**31 - 1),
    ints=st.booleans(),
    p=st.sampled_from([0.0, 0.2]),
)
def test_hypothesis(n, seed, ints, p):
    rng = np.random.default_rng(seed)
    if ints:  # exact arithmetic: block ids must match scipy's
        y = rng.integers(-3, 4, n).astype(np.float64)
        w = 2.0 ** rng.integers(-2, 3, n)
    else:
        y = rng.standard_normal(n) * 10.0 ** rng.uniform(-3, 3)
        w = 10.0 ** rng.uniform(-2, 2, n)
    start = rng.random(n) < p
    check(y, w, start, rtol=1e-10, exact_blocks=ints)


# ---------------------------------------------------------------------------
# batched
# ---------------------------------------------------------------------------


def _loop(y, w, start=None):
    sols, bids = zip(*[ref_pav(y[r], w[r], None if start is None else start[r])
                       for r in range(y.shape[0])], strict=True)
    return np.stack(sols), np.stack(bids)


def _assert_batch(out, ref, rtol=1e-12):
    np.testing.assert_allclose(np.asarray(out[0]), ref[0], rtol=rtol, atol=rtol)
    np.testing.assert_array_equal(np.asarray(out[1]), ref[1])


B, N = 6, 37
YB = RNG.normal(size=(B, N)) + np.linspace(0, 1, N)
WB = RNG.uniform(0.1, 2.0, (B, N))
SB = RNG.random((B, N)) < 0.1


def test_vmap_equals_loop():
    _assert_batch(jax.jit(jax.vmap(pav))(YB, WB), _loop(YB, WB))
    _assert_batch(jax.jit(jax.vmap(pav))(YB, WB, SB), _loop(YB, WB, SB))


def test_vmap_partially_batched():
    bw = np.broadcast_to(WB[0], (B, N))
    by = np.broadcast_to(YB[0], (B, N))
    bs = np.broadcast_to(SB[0], (B, N))
    f = jax.jit(jax.vmap(pav, in_axes=(0, None)))
    _assert_batch(f(YB, WB[0]), _loop(YB, bw))
    f = jax.jit(jax.vmap(pav, in_axes=(None, 0)))
    _assert_batch(f(YB[0], WB), _loop(by, WB))
    f = jax.jit(jax.vmap(pav, in_axes=(0, None, None)))
    _assert_batch(f(YB, WB[0], SB[0]), _loop(YB, bw, bs))
    f = jax.jit(jax.vmap(pav, in_axes=(None, None, 0)))
    _assert_batch(f(YB[0], WB[0], SB), _loop(by, bw, SB))
    # batch axis not in front
    f = jax.jit(jax.vmap(pav, in_axes=(1, 1), out_axes=1))
    out = f(YB.T, WB.T)
    _assert_batch((out[0].T, out[1].T), _loop(YB, WB))


def test_nested_vmap():
    A = 3
    Y3 = RNG.normal(size=(A, B, N))
    S3 = RNG.random((A, B, N)) < 0.1
    flat = lambda a: a.reshape(A * B, N)  # noqa: E731
    f = jax.jit(jax.vmap(jax.vmap(pav)))
    out = f(Y3, np.broadcast_to(WB, (A, B, N)))
    ref = _loop(flat(Y3), flat(np.broadcast_to(WB, (A, B, N))))
    _assert_batch((flat(out[0]), flat(out[1])), ref)
    # inner vmap over rows with shared w, outer over y and start
    f = jax.jit(jax.vmap(jax.vmap(pav, in_axes=(0, None, 0)), in_axes=(0, None, 0)))
    out = f(Y3, WB[0], S3)
    ref = _loop(flat(Y3), np.broadcast_to(WB[0], (A * B, N)), flat(S3))
    _assert_batch((flat(out[0]), flat(out[1])), ref)
    # outer batch over w only
    f = jax.jit(jax.vmap(jax.vmap(pav, in_axes=(0, None)), in_axes=(None, 0)))
    out = f(YB, WB[:A])
    ref = _loop(np.broadcast_to(YB, (A, B, N)).reshape(-1, N),
                np.repeat(WB[:A], B, axis=0))
    _assert_batch((flat(out[0]), flat(out[1])), ref)


@pytest.mark.parametrize("method", ["serial", "lockstep"])
@pytest.mark.slow
def test_batched_methods(method):
    y = np.concatenate([YB, np.sort(YB, axis=1), np.full((1, N), 1.0)])
    w = np.concatenate([WB, WB, np.ones((1, N))])
    s = np.concatenate([SB, np.zeros_like(SB), np.zeros((1, N), bool)])
    f = jax.jit(pav_batched, static_argnames="method")
    _assert_batch(f(y, w, method=method), _loop(y, w))
    _assert_batch(f(y, w, s, method=method), _loop(y, w, s))
    # shared start
    _assert_batch(f(y, w, s[0], method=method), _loop(y, w, np.broadcast_to(s[0], y.shape)))
    out = f(y.astype(np.float32), w.astype(np.float32), method=method)
    assert out[0].dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out[0]), _loop(y, w)[0], rtol=1e-5, atol=1e-5)
    for m in (1, 2):  # shortest rows
        _assert_batch(f(y[:, :m], w[:, :m], method=method), _loop(y[:, :m], w[:, :m]))


def test_vmap_inside_scan():
    T = 5
    v = RNG.normal(size=(B, N))

    @jax.jit
    def run(y):
        def step(x, _):
            s, b = jax.vmap(pav)(x + 0.1 * v, WB)
            return s, b[:, -1]
        return lax.scan(step, y, None, length=T)

    x, nb = run(YB)
    xr = YB
    for t in range(T):
        xr, br = _loop(xr + 0.1 * v, WB)
        np.testing.assert_array_equal(np.asarray(nb[t]), br[:, -1])
    np.testing.assert_allclose(np.asarray(x), xr, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------
# host backend
# ---------------------------------------------------------------------------


def test_pav_scipy_matches():
    y, w, s = YB[0], WB[0], SB[0]
    sol, bid = jax.jit(pav_scipy)(y, w, s)
    x_ref, bid_ref = ref_pav(y, w, s)
    np.testing.assert_allclose(np.asarray(sol), x_ref, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(bid), bid_ref)
    assert bid.dtype == jnp.int32
    out = jax.jit(jax.vmap(pav_scipy, in_axes=(0, None)))(YB, WB[0])
    _assert_batch(out, _loop(YB, np.broadcast_to(WB[0], YB.shape)))
    sol32, _ = pav_scipy(jnp.asarray(y, jnp.float32), jnp.asarray(w, jnp.float32))
    assert sol32.dtype == jnp.float32


# ---------------------------------------------------------------------------
# differentiation contract
# ---------------------------------------------------------------------------


def test_stop_gradient_and_custom_jvp_pattern():
    """The kernel is not differentiated: callers stop gradients and supply
    the block-averaging derivative through a custom_jvp, using block_id."""

    @jax.custom_jvp
    def project(y, w):
        return pav(y, w)[0]

    @project.defjvp
    def project_jvp(primals, tangents):
        y, w = primals
        dy, _ = tangents  # w treated as a constant here
        s, b = pav(lax.stop_gradient(y), lax.stop_gradient(w))
        n = y.shape[0]
        num = jax.ops.segment_sum(w * dy, b, num_segments=n, indices_are_sorted=True)
        den = jax.ops.segment_sum(w, b, num_segments=n, indices_are_sorted=True)
        return s, num[b] / den[b]

    y = jnp.asarray(RNG.normal(size=40))
    w = jnp.asarray(RNG.uniform(0.5, 2.0, 40))
    c = jnp.asarray(RNG.normal(size=40))
    loss = lambda y: jnp.sum(c * project(y, w))  # noqa: E731
    g = jax.grad(loss)(y)
    eps = 1e-6
    fd = np.array([(loss(y.at[i].add(eps)) - loss(y.at[i].add(-eps))) / (2 * eps)
                   for i in range(5)])
    np.testing.assert_allclose(np.asarray(g[:5]), fd, rtol=1e-6, atol=1e-8)
    # gradients through stop_gradient'ed inputs are fine (zero)
    g0 = jax.grad(lambda y: pav(lax.stop_gradient(y), w)[0].sum())(y)
    assert np.all(np.asarray(g0) == 0)


# ---------------------------------------------------------------------------
# compiled-code properties that the speed depends on (XLA:CPU)
# ---------------------------------------------------------------------------


def _hlo(f, *args):
    return jax.jit(f).lower(*args).compile().as_text()


def _big_copies(txt, sizes):
    pat = re.compile(r"= (?:f32|f64|s32|pred)\[([0-9,]+)\][^ ]* copy\(")
    found = []
    for m in pat.finditer(txt):
        numel = int(np.prod([int(d) for d in m.group(1).split(",")]))
        if numel in sizes:
            found.append(m.group(0))
    return found


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU codegen property")
def test_no_whole_array_copies_and_one_kernel_per_loop_nest():
    n = 263
    y, w, s = jnp.zeros(n), jnp.ones(n), jnp.zeros(n, bool)
    Y, W, S = jnp.zeros((3, n)), jnp.ones((3, n)), jnp.zeros((3, n), bool)
    cases = {
        "single": _hlo(pav, y, w),
        "single_barriers": _hlo(pav, y, w, s),
        "single_weights": _hlo(lambda a, b, c: pav(a, b, c, with_weights=True), y, w, s),
        "serial_rows": _hlo(lambda a, b, c: pav_batched(a, b, c, method="serial"), Y, W, S),
        "lockstep": _hlo(lambda a, b, c: pav_batched(a, b, c, method="lockstep"), Y, W, S),
    }
    for name, txt in cases.items():
        assert not _big_copies(txt, {n, 3 * n, 2 * 3 * n}), name
    # The serial loop nests must each compile to a single kernel: XLA:CPU
    # tags them xla_cpu_small_call, and no while op is left in the entry
    # computation.  A canary: if the tag is gone (a new XLA, or a loop body
    # over the byte budget), the kernels run op by op and lose their speed.
    for name in ["single", "single_barriers", "single_weights", "serial_rows"]:
        txt = cases[name]
        assert "xla_cpu_small_call" in txt, (
            f"{name}: XLA:CPU no longer hoists the PAV loop nest into one kernel "
            "(no xla_cpu_small_call in the HLO): check the jax version and the loop's state")
        entry = txt[txt.index("\nENTRY"):]
        assert " while(" not in entry, f"{name}: a PAV loop runs op by op (byte budget exceeded)"


def _fill_buffers(txt):
    """Number of float arrays carried by each hoisted loop nest in the entry computation."""
    entry = txt[txt.index("\nENTRY"):]
    return [len(re.findall(r"f(?:32|64)\[\d", line.split(" call(")[0]))
            for line in entry.splitlines()
            if " call(" in line and "xla_cpu_small_call" in line]


@pytest.mark.parametrize("barriers", [False, True])
@pytest.mark.slow
def test_with_weights_is_the_pool_weight(barriers):
    rng = np.random.default_rng(11)
    n, B = 300, 4
    Y = np.cumsum(rng.normal(size=(B, n)), axis=1) * 0.05 + rng.normal(size=(B, n))
    W = rng.uniform(0.5, 2.0, (B, n))
    S = rng.uniform(size=(B, n)) < 0.05 if barriers else None

    def reference(sol, bid, w):
        return np.asarray(jax.ops.segment_sum(w, bid, num_segments=n))[np.asarray(bid)]

    for r in range(B):
        start = None if S is None else jnp.asarray(S[r])
        sol, bid, wsum = pav(jnp.asarray(Y[r]), jnp.asarray(W[r]), start, with_weights=True)
        sol2, bid2 = pav(jnp.asarray(Y[r]), jnp.asarray(W[r]), start)
        np.testing.assert_array_equal(sol, sol2)  # the flag changes nothing else
        np.testing.assert_array_equal(bid, bid2)
        np.testing.assert_allclose(wsum, reference(sol, bid, W[r]), rtol=1e-13)
    # batched: the serial-rows kernel (vmap on CPU) and the lockstep kernel
    start = None if S is None else jnp.asarray(S)
    args = (jnp.asarray(Y), jnp.asarray(W)) + (() if S is None else (start,))
    out = jax.vmap(lambda *a: pav(*a, with_weights=True))(*args)
    lock = jax.jit(lambda *a: pav_batched(*a, method="lockstep"))  # same contract, no weights
    from jgranular._pav import _batched_fn
    lock_w = _batched_fn("lockstep", barriers, True)(*args)
    for r in range(B):
        ref = reference(out[0][r], out[1][r], W[r])
        np.testing.assert_allclose(out[2][r], ref, rtol=1e-13)
        np.testing.assert_allclose(lock_w[2][r], ref, rtol=1e-13)
        np.testing.assert_array_equal(lock_w[1][r], lock(*args)[1][r])


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU codegen property")
def test_pool_weights_cost_nothing_when_not_asked():
    # without with_weights the fill loop carries sol and nothing else of float type beside w:
    # the weights buffer is not in the loop (XLA would not remove a dead one by itself)
    n = 263
    y, w = jnp.zeros(n), jnp.ones(n)
    plain = _fill_buffers(_hlo(lambda a, b: pav(a, b), y, w))
    weights = _fill_buffers(_hlo(lambda a, b: pav(a, b, with_weights=True), y, w))
    assert plain, "XLA:CPU no longer hoists the fill loop (no xla_cpu_small_call)"
    assert sum(weights) == sum(plain) + 1, (plain, weights)


# ---------------------------------------------------------------------------
# the sorted-chunk skip (n >= _SKIP_MIN, no barriers): the stepper's data
# ---------------------------------------------------------------------------


def _step_like(n, blocks, rng, dtype=np.float64):
    """A step's data: a sorted state (congested blocks = runs of equal values) plus a small
    displacement; inside each block the displacement compresses it (a pool) or not."""
    s = np.linspace(-1, 1, n) + 0.4 / n * rng.uniform(size=n)  # sorted, spacing >= 1.6 / n
    for a, b in blocks:
        s[a:b] = s[a]
    z = s + 0.1 / n * rng.normal(size=n)
    for a, b in blocks:
        z[a:b] = s[a] + 1e-3 * np.linspace(1, -1, b - a)  # compressed: one pool
    return z.astype(dtype), rng.uniform(0.5, 2.0, n).astype(dtype)


def _clean_chunks(y):
    """The chunks that the skip path leaves out of the kernel (its criterion, in numpy)."""
    from jgranular._pav import _CHUNK
    r = -(-y.size // _CHUNK)
    Y = np.pad(np.asarray(y, np.float64), (0, r * _CHUNK - y.size), mode="edge").reshape(r, -1)
    inc = np.all(Y[:, 1:] > Y[:, :-1], axis=1)
    left = np.r_[-np.inf, np.maximum.accumulate(Y.max(1))[:-1]]
    right = np.r_[np.minimum.accumulate(Y.min(1)[::-1])[::-1][1:], np.inf]
    return inc & (left < Y[:, 0]) & (Y[:, -1] < right)


def _kept(y):
    return 1 - np.mean(_clean_chunks(y))


SKIP_CASES = {  # name: (n, congested blocks, range of the fraction of chunks that are not clean)
    # n = 5001 is not a multiple of the chunk
    "sorted": (8192, [], (0, 0)),
    "one_block": (8192, [(1000, 1400)], (0.01, 1 / 8)),
    "blocks_40pc": (5001, [(100, 1100), (2000, 3000)], (1 / 8, 1 / 2)),
    # compressed blocks are runs of descending chunks: one kernel iteration per chunk
    # inside them
    "blocks_80pc": (8192, [(0, 3000), (3100, 6700)], (1 / 2, 1)),
    "block_at_the_end": (5001, [(4700, 5001)], (0.01, 1 / 8)),  # the tail (partial) chunk kept
    "block_at_the_start": (4096, [(0, 50)], (0.001, 1 / 8)),
}


@pytest.mark.parametrize("case", list(SKIP_CASES))
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.slow
def test_skip_path_matches_scipy_on_step_like_data(case, dtype):
    n, blocks, (lo, hi) = SKIP_CASES[case]
    y, w = _step_like(n, blocks, np.random.default_rng(len(case)), dtype)
    assert lo <= _kept(y) <= hi
    rtol = 1e-12 if dtype == np.float64 else 1e-6
    sol, bid = check(y, w, rtol=rtol, exact_blocks=dtype == np.float64)
    # the clean chunks are exactly their own values (the kernel's singleton is w·y / w,
    # which may round)
    from jgranular._pav import _CHUNK
    clean = np.repeat(_clean_chunks(y), _CHUNK)[:n]
    assert np.array_equal(np.asarray(sol)[clean], y[clean])


def _rows_desc(y):
    """Which chunks the kernel takes as one unit (non-increasing throughout; numpy)."""
    from jgranular._pav import _CHUNK
    r = -(-y.size // _CHUNK)
    Y = np.pad(np.asarray(y, np.float64), (0, r * _CHUNK - y.size), mode="edge").reshape(r, -1)
    desc = np.all(Y[:, 1:] <= Y[:, :-1], axis=1)
    desc[-1] &= y.size % _CHUNK == 0
    return desc


# n: the units-only path (512 <= n < 4096) and the skip path; not multiples of the chunk
@pytest.mark.parametrize("n", [600, 3001, 8192, 20_011])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_descending_chunks_as_units(n, dtype):
    # the stepper's congested blocks: inside a compressed block the data descend, so its
    # chunks enter the kernel as units; the pools and means must be those of scipy
    rng = np.random.default_rng(n)
    blocks = [(n // 10, n // 10 + 300), (n // 2, n // 2 + 250), (n - 97, n)]  # one at the end
    y, w = _step_like(n, blocks, rng, dtype)
    assert _rows_desc(y).sum() >= 10  # the case exercises the units
    rtol = 1e-12 if dtype == np.float64 else 1e-6
    check(y, w, rtol=rtol, exact_blocks=dtype == np.float64)
    # a descending run whose last chunk ends where the data rise: a pool boundary exactly at
    # a chunk edge (a unit ends a pool), and the same run made to continue
    z = np.linspace(1.0, 0.0, n)
    z[n // 2 + 32 * 3:] += 2.0
    check(z.astype(dtype), w, rtol=rtol)
    # ties across unit edges (equal values pool), and a descending chunk that one larger
    # element after it splits from nothing
    t = np.repeat(np.arange(n // 64 + 1, dtype=np.float64)[::-1], 64)[:n]
    check(t.astype(dtype), np.ones(n, dtype), rtol=rtol)


def test_units_and_elements_give_the_same_pools():
    # _kernel_rows directly: the same rows with the descending chunks as units (code 2,
    # their mean and weight) and with every chunk element by element (code 0)
    from jgranular._pav import _CHUNK, _kernel_rows, _spread
    rng = np.random.default_rng(7)
    y, w = _step_like(64 * _CHUNK, [(300, 1200), (1500, 1520)], rng)
    Y, W = jnp.asarray(y).reshape(64, _CHUNK), jnp.asarray(w).reshape(64, _CHUNK)
    desc = jnp.asarray(_rows_desc(y))
    assert 10 <= int(desc.sum()) < 64
    weight = W.sum(axis=1)
    mean = (W * Y).sum(axis=1) / weight

    def run(u):
        code = jnp.where(u, 2, 0).astype(jnp.int32)
        return [_spread(u, a.reshape(Y.shape))
                for a in _kernel_rows(Y.reshape(-1), W.reshape(-1), jnp.int32(y.size), True,
                                      False, code, mean, weight)]

    run = jax.jit(run)
    (s1, b1, w1), (s0, b0, w0) = run(desc), run(jnp.zeros_like(desc))
    np.testing.assert_array_equal(b1, b0)
    np.testing.assert_allclose(s1, s0, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(w1, w0, rtol=1e-13)
    x_ref, bid_ref = ref_pav(y, w)
    np.testing.assert_array_equal(np.asarray(b1).reshape(-1), bid_ref)


@pytest.mark.parametrize("n", [4096, 5001, 40_000])
def test_skip_path_adversarial(n):
    rng = np.random.default_rng(n)
    w = rng.uniform(0.1, 3.0, n)
    # sorted with ties; quarters and power-of-two weights: every sum is exact (as in
    # test_ties_pool_maximally: with other weights a pooled tie's mean rounds off the tie)
    check(np.round(4 * np.sort(rng.normal(size=n))) / 4, 2.0 ** rng.integers(0, 3, n))
    cases = [np.arange(n, 0, -1.0),  # all decreasing: one pool
             np.full(n, 0.25),  # all equal: one pool (ties pool)
             np.r_[np.arange(n - 1.0), -1.0],  # sorted but the last element: one pool
             np.r_[n + 1.0, np.arange(n - 1.0)],  # sorted but the first element
             rng.normal(size=n),  # random: nothing to skip
             np.sort(rng.normal(size=n)) + 1e-3 * rng.normal(size=n)]  # nearly sorted
    for y in cases:
        check(y, w)


@pytest.mark.parametrize("n", [4096, 5001, 40_000])
def test_clean_runs_are_one_unit_and_give_every_element_its_pool(n):
    # runs of consecutive clean chunks (free particles in order) enter the kernel as one unit
    # each (code 1, then 3): block ids, start flags and pool weights must still be those of
    # every element, before, between and after the runs, and in the tail (n mod 32)
    from jgranular._pav import _chunks, _classify
    from jgranular._projection import isotonic_with_starts
    rng = np.random.default_rng(n)
    y, w = _step_like(n, [(n // 5, n // 5 + 700), (n // 2, n // 2 + 33), (n - 40, n - 3)], rng)
    code = np.asarray(_classify(*_chunks(jnp.asarray(y), jnp.asarray(w)), True)[0])
    assert np.sum(code == 1) >= 2 and np.sum(code == 3) > np.sum(code == 1)  # runs, not chunks
    sol, bid, wsum = pav(jnp.asarray(y), jnp.asarray(w), with_weights=True)
    x_ref, bid_ref = ref_pav(y, w)
    np.testing.assert_array_equal(bid, bid_ref)
    np.testing.assert_allclose(sol, x_ref, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(wsum, np.bincount(bid_ref, w)[bid_ref], rtol=1e-13)
    starts = np.asarray(isotonic_with_starts(jnp.asarray(y), jnp.asarray(w))[1])
    np.testing.assert_array_equal(starts, np.r_[True, bid_ref[1:] != bid_ref[:-1]])


def test_skip_path_pool_weights_and_plain_kernel_agree():
    from jgranular._pav import _serial_single
    y, w = _step_like(5001, [(100, 700), (3000, 3300)], np.random.default_rng(3))
    yj, wj = jnp.asarray(y), jnp.asarray(w)
    sol, bid, wsum = pav(yj, wj, with_weights=True)
    psol, pbid, pw = jax.jit(lambda a, b: _serial_single(a, b, None, True, skip=False))(yj, wj)
    np.testing.assert_array_equal(bid, pbid)
    np.testing.assert_allclose(sol, psol, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(wsum, pw, rtol=1e-13)
    ref = np.bincount(np.asarray(bid), w)[np.asarray(bid)]
    np.testing.assert_allclose(wsum, ref, rtol=1e-13)


def test_skip_path_under_scan_and_vmap():
    # inside lax.scan (the stepper's use): a drifting state, projected every step
    n = 4500
    y0, w = _step_like(n, [(500, 900)], np.random.default_rng(5))
    v = np.random.default_rng(6).normal(size=n) * 1e-3

    def body(s, _):
        sol, bid = pav(s + v, jnp.asarray(w))
        return sol, (sol, bid)

    _, (sols, bids) = jax.jit(lambda s: lax.scan(body, s, None, length=4))(jnp.asarray(y0))
    s = y0
    for k in range(4):
        x_ref, bid_ref = ref_pav(s + v, w)
        np.testing.assert_allclose(sols[k], x_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(bids[k], bid_ref)
        s = np.asarray(sols[k])
    # vmap at this size runs the batched kernel: the same pools
    Y = np.stack([y0, y0[::-1].copy()])
    sol, bid = jax.vmap(pav, in_axes=(0, None))(jnp.asarray(Y), jnp.asarray(w))
    for r in range(2):
        np.testing.assert_array_equal(bid[r], ref_pav(Y[r], w)[1])


@pytest.mark.slow
def test_accurate_mode_serial_and_lockstep():
    # one pool of 1e5 float32 elements (a plain running sum is off by ~1e-3 relative here),
    # and rows of random data: the accurate serial fill and the lockstep re-sum agree with
    # the float64 reference to a few ulp
    from jgranular._pav import _lockstep_rows, _serial_rows
    n = 100_000
    y = np.linspace(0.1124, 0.1024, n).astype(np.float32)
    w = np.full(n, 2.0 / n, np.float32)
    ref = np.average(y.astype(np.float64), weights=w.astype(np.float64))
    for accurate, tol in ((True, 8), (False, None)):
        S = np.asarray(pav(jnp.asarray(y), jnp.asarray(w), accurate=accurate)[0])
        err = np.max(np.abs(S - ref)) / np.spacing(np.float32(ref))
        assert err <= tol if tol else err > 100, err  # the plain sum is visibly off
    rng = np.random.default_rng(2)
    Y = (np.cumsum(rng.normal(size=(3, 700)), axis=1) * 0.05 + rng.normal(size=(3, 700)))
    W = rng.uniform(0.5, 2.0, (3, 700))
    Y32, W32 = jnp.asarray(Y, jnp.float32), jnp.asarray(W, jnp.float32)
    outs = [jax.jit(lambda a, b, f=f: f(a, b, None, True, accurate=True))(Y32, W32)
            for f in (_serial_rows, _lockstep_rows)]
    for r in range(3):
        x_ref, bid_ref = ref_pav(np.asarray(Y32[r]), np.asarray(W32[r]))
        for sol, bid, wsum in outs:
            np.testing.assert_array_equal(bid[r], bid_ref)
            np.testing.assert_allclose(sol[r], x_ref, rtol=0, atol=4e-7 * np.abs(x_ref).max())
            np.testing.assert_allclose(wsum[r], np.bincount(bid_ref, W32[r])[bid_ref],
                                       rtol=1e-6)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU codegen property")
@pytest.mark.slow
def test_skip_path_kernels_stay_one_loop_nest_each():
    # the chunked kernel reads its units inside the loops and the chunks are classified by
    # serial loops; every loop must still compile to a single kernel (xla_cpu_small_call),
    # in float64 and float32
    from jgranular._pav import _SKIP_MIN
    n = _SKIP_MIN + 7
    for dt in (jnp.float64, jnp.float32):
        for acc in (False, True):
            txt = _hlo(lambda a, b, acc=acc: pav(a, b, accurate=acc), jnp.zeros(n, dt),
                       jnp.ones(n, dt))
            if "xla_cpu_small_call" not in txt:
                pytest.skip("this XLA:CPU does not hoist small while loops")
            # the two classifying loops, the build and the fill
            assert len(re.findall(r"xla_cpu_small_call", txt)) >= 4, (dt, acc)
            # every while op sits in a computation that a small call runs as one kernel
            comp = None
            for line in txt.splitlines():
                if line and not line.startswith(" ") and "{" in line:
                    comp = line.split(" ")[0]
                if " while(" in line:
                    assert re.fullmatch(r"%while\.\d+_computation", comp), (dt, acc, comp)


def test_skip_path_has_no_nan_propagating_min_max():
    # the chunk statistics' min and max are compares and selects: XLA's minimum/maximum
    # propagate NaN, and XLA:CPU's extra compares for it kept the reduction from vectorising
    # (what it cost: docs/implementation.md)
    from jgranular._pav import _SKIP_MIN
    n = _SKIP_MIN + 7
    for dt in (jnp.float64, jnp.float32):
        txt = _hlo(pav, jnp.zeros(n, dt), jnp.ones(n, dt))
        found = re.findall(r"= f(?:32|64)\[[^\n]*? (?:minimum|maximum)\(", txt)
        assert not found, (dt, found[:3])


@pytest.mark.parametrize("n", [300, 3001, 8192, 20_011])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_starts_are_the_pool_starts(n, dtype):
    # pav(..., starts=True) (the stepper's call): the flags of the pools of the ids call, on
    # every path (plain below the chunked sizes; units; clean chunks; a padded last chunk)
    # and under vmap (the batched kernel's ids turned into flags)
    rng = np.random.default_rng(n + 1)
    y, w = _step_like(n, [(n // 10, n // 10 + n // 8), (n // 2, n // 2 + 40), (n - 97, n)], rng,
                      dtype)
    yj, wj = jnp.asarray(y), jnp.asarray(w)
    sol, bid, W = pav(yj, wj, with_weights=True)
    s_sol, starts, s_W = pav(yj, wj, with_weights=True, starts=True)
    _, bid_ref = ref_pav(y, w)
    expect = np.r_[True, np.diff(bid_ref) != 0]
    assert starts.dtype == bool
    np.testing.assert_array_equal(starts, expect)
    np.testing.assert_array_equal(s_sol, sol)
    np.testing.assert_array_equal(s_W, W)
    assert 1 < expect.sum() < n  # pools of several elements and singletons
    vm = jax.vmap(lambda a: pav(a, wj, starts=True)[1])(jnp.stack([yj, yj[::-1]]))
    np.testing.assert_array_equal(vm[0], expect)
    np.testing.assert_array_equal(vm[1], np.r_[True, np.diff(ref_pav(y[::-1], w)[1]) != 0])
