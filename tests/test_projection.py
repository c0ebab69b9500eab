"""Weighted isotonic regression (PAV), its derivative rule, and the projection onto K̃.

References, all independent of the code under test:
- the forward map: ``scipy.optimize.isotonic_regression`` (C++ PAV);
- the derivative: the closed-form block averaging, with the pools read off scipy's solution,
  and central differences;
- ``project``: scipy's isotonic regression of Z − X̃ with X̃ built here in numpy.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax import lax
from scipy.optimize import isotonic_regression as scipy_isotonic

import jgranular as jg
from jgranular._observables import relative_density_excess
from jgranular._projection import isotonic_with_pools

EPS64 = np.finfo(np.float64).eps
# Few distinct sizes: every new shape compiles the PAV loop once (≈0.5 s).
SIZES = [1, 2, 3, 7, 31]
HYP = settings(max_examples=40, deadline=None, database=None, derandomize=True)

iso_jit = jax.jit(jg.isotonic_regression)


def scipy_iso(y, w=None):
    return scipy_isotonic(np.asarray(y, np.float64), weights=w, increasing=True).x


def scipy_pools(y, w):
    """Pool ids from scipy's solution: a new pool wherever the fitted value steps up.

    The test data are drawn so that distinct pools have means ≥ 1e-6 apart (checked), far
    above the ≈1e-15 round-off of equal means, so the split is unambiguous.
    """
    S = scipy_iso(y, w)
    steps = np.diff(S)
    assert np.all((steps < 1e-12) | (steps > 1e-6)), "degenerate test data: near-tied pools"
    return np.concatenate([[0], np.cumsum(steps > 1e-6)]), S


def closed_form_jacobians(y, w):
    """J_y[i, j] = w_j / w(B) and J_w[i, j] = (y_j − S_B) / w(B) for i, j in one pool B."""
    ids, S = scipy_pools(y, w)
    same = ids[:, None] == ids[None, :]
    WB = np.array([w[ids == ids[i]].sum() for i in range(len(y))])
    Jy = np.where(same, w[None, :] / WB[:, None], 0.0)
    Jw = np.where(same, (y[None, :] - S[:, None]) / WB[:, None], 0.0)
    return Jy, Jw


def separated_data(rng, n, n_pools):
    """Data whose pools are well separated: a rising staircase of pool levels (steps ≥ 1),
    each pool a random decreasing-on-average run that PAV must merge into one block."""
    cuts = np.sort(rng.choice(np.arange(1, n), n_pools - 1, replace=False))
    y = np.empty(n)
    for k, seg in enumerate(np.split(np.arange(n), cuts)):
        # a strictly decreasing run pools entirely; its mean sits at level 3k
        y[seg] = 3.0 * k + np.linspace(0.5, -0.5, len(seg)) * (len(seg) > 1)
    y += 0.05 * rng.standard_normal(n)  # keeps runs violating: slopes ≈ −1/len ≫ noise/len
    w = rng.uniform(0.2, 3.0, n)
    return y, w


# ---------------------------------------------------------------------------------------
# forward map vs scipy


@st.composite
def iso_data(draw):
    n = draw(st.sampled_from(SIZES))
    ties = draw(st.booleans())
    if ties:  # few distinct values: many exact ties inside and between pools
        y = draw(st.lists(st.integers(-3, 3), min_size=n, max_size=n))
    else:
        y = draw(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=n, max_size=n))
    w = draw(st.lists(st.floats(1e-2, 1e2), min_size=n, max_size=n))
    return np.asarray(y, np.float64), np.asarray(w, np.float64)


@HYP
@given(iso_data())
def test_matches_scipy_weighted(data):
    y, w = data
    S = np.asarray(iso_jit(jnp.asarray(y), jnp.asarray(w)))
    ref = scipy_iso(y, w)
    # both compute pool means Σwy/Σw: round-off ≲ n·eps·max|y|, n ≤ 31
    np.testing.assert_allclose(S, ref, rtol=0, atol=64 * EPS64 * (1 + np.abs(y).max()))
    assert np.all(np.diff(S) >= 0)


def test_matches_scipy_unweighted_default():
    rng = np.random.default_rng(1)
    y = rng.standard_normal(31)
    S = np.asarray(iso_jit(jnp.asarray(y)))
    np.testing.assert_allclose(S, scipy_iso(y), rtol=0, atol=1e-14)


def test_sorted_input_is_unchanged():
    rng = np.random.default_rng(2)
    y = np.sort(rng.standard_normal(31))
    y[10:13] = y[10]  # a tie inside a sorted input stays as it is
    w = rng.uniform(0.1, 5, 31)
    S = np.asarray(iso_jit(jnp.asarray(y), jnp.asarray(w)))
    # single-element pools return (w·y)/w: one rounding either way
    np.testing.assert_allclose(S, y, rtol=4 * EPS64, atol=0)


def test_reversed_input_is_one_pool_at_the_weighted_mean():
    rng = np.random.default_rng(3)
    y = np.sort(rng.standard_normal(31))[::-1].copy()
    w = rng.uniform(0.1, 5, 31)
    S = np.asarray(iso_jit(jnp.asarray(y), jnp.asarray(w)))
    np.testing.assert_allclose(S, np.full(31, np.average(y, weights=w)), rtol=0, atol=1e-14)


def test_single_element():
    S = iso_jit(jnp.array([2.5]), jnp.array([0.3]))
    assert S.shape == (1,)
    np.testing.assert_allclose(np.asarray(S), [2.5], rtol=4 * EPS64)


def test_float32_in_float32_out():
    rng = np.random.default_rng(4)
    y = rng.standard_normal(31).astype(np.float32)
    w = rng.uniform(0.1, 5, 31).astype(np.float32)
    S = jg.isotonic_regression(jnp.asarray(y), jnp.asarray(w))
    assert S.dtype == jnp.float32
    # float32 pool sums over ≤ 31 elements: relative round-off ≲ 31·6e-8
    np.testing.assert_allclose(np.asarray(S), scipy_iso(y, w.astype(np.float64)), atol=1e-5)


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16])
@pytest.mark.slow
def test_narrow_floats_in_and_out(dtype):
    # computed in float32 (kernel and correction), returned in the input's dtype; the
    # derivative rule and the projection too
    rng = np.random.default_rng(5)
    y = jnp.asarray(rng.standard_normal(40), dtype)
    w = jnp.asarray(rng.uniform(0.5, 2.0, 40), dtype)
    S = jg.isotonic_regression(y, w)
    assert S.dtype == dtype
    ref = scipy_iso(np.asarray(y, np.float64), np.asarray(w, np.float64))
    np.testing.assert_allclose(np.asarray(S, np.float64), ref, atol=4 * float(jnp.finfo(dtype).eps))
    g = jax.grad(lambda y: jnp.sum(jg.isotonic_regression(y, w) ** 2).astype(jnp.float32))(y)
    assert g.dtype == dtype and np.all(np.isfinite(np.asarray(g, np.float32)))
    assert jg.project(y, w).dtype == dtype


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_empty_input(dtype):
    S = jg.isotonic_regression(jnp.zeros(0, dtype))
    assert S.shape == (0,) and S.dtype == dtype


def test_integer_input_gives_default_float():
    S = jg.isotonic_regression(jnp.array([3, 1, 2]))
    assert jnp.issubdtype(S.dtype, jnp.floating)
    np.testing.assert_allclose(np.asarray(S), [2.0, 2.0, 2.0])


@pytest.mark.parametrize(
    "y, w, exc",
    [
        (np.ones((2, 3)), None, ValueError),       # not one-dimensional
        (np.ones(3), np.ones(4), ValueError),      # weights of the wrong shape
        (np.array(["a", "b"]), None, TypeError),   # not a real array
    ],
)
def test_bad_arguments_raise(y, w, exc):
    with pytest.raises(exc):
        jg.isotonic_regression(y, w)


def test_segments_pool_independently():
    """``start[i]`` True cuts the problem in two: each segment is its own regression."""
    rng = np.random.default_rng(5)
    y, w = rng.standard_normal(31), rng.uniform(0.1, 3, 31)
    start = np.zeros(31, bool)
    start[[9, 20]] = True
    S, ids = isotonic_with_pools(jnp.asarray(y), jnp.asarray(w), jnp.asarray(start))
    ref = np.concatenate([scipy_iso(y[a:b], w[a:b]) for a, b in ((0, 9), (9, 20), (20, 31))])
    np.testing.assert_allclose(np.asarray(S), ref, atol=1e-14)
    ids = np.asarray(ids)
    assert ids[9] != ids[8] and ids[20] != ids[19]


def test_vmap_equals_loop():
    rng = np.random.default_rng(6)
    Y, W = rng.standard_normal((5, 31)), rng.uniform(0.1, 3, (5, 31))
    batched = np.asarray(jax.vmap(jg.isotonic_regression)(jnp.asarray(Y), jnp.asarray(W)))
    ref = np.stack([scipy_iso(y, w) for y, w in zip(Y, W, strict=True)])
    np.testing.assert_allclose(batched, ref, atol=1e-14)


# ---------------------------------------------------------------------------------------
# derivative rule


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pools_match_scipy(seed):
    rng = np.random.default_rng(seed)
    y, w = separated_data(rng, 31, 6)
    ids, _ = scipy_pools(y, w)
    _, jids = isotonic_with_pools(jnp.asarray(y), jnp.asarray(w))
    np.testing.assert_array_equal(np.asarray(jids), ids)
    assert ids[-1] == 5  # the staircase produced the intended six pools


@pytest.mark.parametrize("mode", ["fwd", "rev"])
@pytest.mark.parametrize("seed", [0, 1])
def test_jacobian_is_block_averaging(mode, seed):
    rng = np.random.default_rng(seed)
    y, w = separated_data(rng, 31, 6)
    Jy, Jw = closed_form_jacobians(y, w)
    jac = jax.jacfwd if mode == "fwd" else jax.jacrev
    Jy_ad, Jw_ad = jac(jg.isotonic_regression, argnums=(0, 1))(jnp.asarray(y), jnp.asarray(w))
    # entries are w_j/w(B) and (y_j − S_B)/w(B), formed by one or two roundings
    np.testing.assert_allclose(np.asarray(Jy_ad), Jy, rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(Jw_ad), Jw, rtol=0, atol=1e-13)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_derivatives_match_central_differences(seed):
    rng = np.random.default_rng(seed)
    y, w = separated_data(rng, 31, 6)
    dy, dw = rng.standard_normal(31), rng.standard_normal(31)
    ids0, _ = scipy_pools(y, w)
    f = lambda y, w: np.asarray(iso_jit(jnp.asarray(y), jnp.asarray(w)))  # noqa: E731
    eps_y = np.sqrt(EPS64) * np.abs(y).max()
    eps_w = np.sqrt(EPS64) * np.abs(w).max()
    for yy, ww in ((y + eps_y * dy, w), (y - eps_y * dy, w),
                   (y, w + eps_w * dw), (y, w - eps_w * dw)):
        np.testing.assert_array_equal(scipy_pools(yy, ww)[0], ids0)  # FD validity: same pools
    fd_y = (f(y + eps_y * dy, w) - f(y - eps_y * dy, w)) / (2 * eps_y)
    fd_w = (f(y, w + eps_w * dw) - f(y, w - eps_w * dw)) / (2 * eps_w)
    _, jvp_y = jax.jvp(jg.isotonic_regression, (jnp.asarray(y), jnp.asarray(w)),
                       (jnp.asarray(dy), jnp.zeros(31)))
    _, jvp_w = jax.jvp(jg.isotonic_regression, (jnp.asarray(y), jnp.asarray(w)),
                       (jnp.zeros(31), jnp.asarray(dw)))
    # S is linear in y for fixed pools (FD has no truncation error) and rational in w
    # (truncation ~eps² ≈ 1e-16); what remains is round-off ≈ eps_mach·|S|/eps ≈ 1e-7 here.
    np.testing.assert_allclose(np.asarray(jvp_y), fd_y, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jvp_w), fd_w, rtol=0, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jvp_and_vjp_are_transposes(seed):
    rng = np.random.default_rng(seed)
    y, w = separated_data(rng, 31, 6)
    dy, dw, u = (jnp.asarray(rng.standard_normal(31)) for _ in range(3))
    y, w = jnp.asarray(y), jnp.asarray(w)
    _, Jv = jax.jvp(jg.isotonic_regression, (y, w), (dy, dw))
    _, vjp = jax.vjp(jg.isotonic_regression, y, w)
    gy, gw = vjp(u)
    lhs = float(jnp.dot(u, Jv))
    rhs = float(jnp.dot(gy, dy) + jnp.dot(gw, dw))
    # two O(n) sums of O(1) terms
    assert abs(lhs - rhs) <= 1e-12 * (1 + abs(lhs))
    assert abs(lhs) > 1e-3  # not a vacuous 0 = 0


def test_grad_inside_jit_and_scan():
    """L(y) = Σ_k <c_k, S(y + k·d)>: grad through lax.scan, eager and jitted, vs closed form."""
    rng = np.random.default_rng(7)
    y, w = separated_data(rng, 31, 6)
    d = 0.01 * rng.standard_normal(31)  # small shifts: every step keeps the pools of y
    C = rng.standard_normal((4, 31))

    def loss(y, w):
        def body(acc, xs):
            k, c = xs
            return acc + jnp.dot(c, jg.isotonic_regression(y + k * jnp.asarray(d), w)), None

        return lax.scan(body, jnp.zeros((), y.dtype), (jnp.arange(4.0), jnp.asarray(C)))[0]

    gy_ref = np.zeros(31)
    gw_ref = np.zeros(31)
    for k in range(4):
        Jy, Jw = closed_form_jacobians(y + k * d, w)
        gy_ref += C[k] @ Jy
        gw_ref += C[k] @ Jw
    args = (jnp.asarray(y), jnp.asarray(w))
    g_eager = jax.grad(loss, argnums=(0, 1))(*args)
    g_jit = jax.jit(jax.grad(loss, argnums=(0, 1)))(*args)
    for g in (g_eager, g_jit):
        np.testing.assert_allclose(np.asarray(g[0]), gy_ref, atol=1e-12)
        np.testing.assert_allclose(np.asarray(g[1]), gw_ref, atol=1e-12)


# ---------------------------------------------------------------------------------------
# projection onto K̃


def reference_project(Z, m, rho_max):
    wd = m / rho_max
    Xt = np.concatenate([[0.0], np.cumsum(0.5 * (wd[1:] + wd[:-1]))])
    return scipy_iso(Z - Xt, m) + Xt, Xt


def random_projection_problem(seed, n=31):
    rng = np.random.default_rng(seed)
    m = rng.uniform(0.5, 1.5, n) / n
    rho = rng.uniform(0.5, 2.0, n)
    Z = np.sort(rng.uniform(-0.3, 0.3, n)) + 0.02 * rng.standard_normal(n)  # overlapping
    return Z, m, rho


project_jit = jax.jit(jg.project)


@pytest.mark.parametrize("seed", range(4))
def test_project_matches_reference_and_is_admissible(seed):
    Z, m, rho = random_projection_problem(seed)
    X = np.asarray(project_jit(jnp.asarray(Z), jnp.asarray(m), jnp.asarray(rho)))
    ref, Xt = reference_project(Z, m, rho)
    assert relative_density_excess(jnp.asarray(Z), jnp.asarray(m), jnp.asarray(rho)) > 0.1
    np.testing.assert_allclose(X, ref, rtol=0, atol=1e-14)
    # admissible: X − X̃ non-decreasing (to round-off), i.e. ρ ≤ ρ*
    assert np.all(np.diff(X - Xt) >= -1e-15)
    assert float(relative_density_excess(jnp.asarray(X), jnp.asarray(m), jnp.asarray(rho))) <= 1e-12
    # the projection preserves Σ m Z, so the mass-weighted momentum Σ m X is conserved
    assert abs(np.dot(m, X) - np.dot(m, Z)) <= 1e-15 * (1 + np.dot(m, np.abs(Z))) * 10


@pytest.mark.parametrize("seed", range(3))
def test_project_is_idempotent_and_fixes_admissible_points(seed):
    Z, m, rho = random_projection_problem(seed)
    args = (jnp.asarray(m), jnp.asarray(rho))
    X = project_jit(jnp.asarray(Z), *args)
    XX = project_jit(X, *args)
    np.testing.assert_allclose(np.asarray(XX), np.asarray(X), rtol=0, atol=1e-15)


def test_project_rho_max_conventions():
    Z, m, _ = random_projection_problem(0)
    Z, m = jnp.asarray(Z), jnp.asarray(m)
    X_none = np.asarray(jg.project(Z, m))
    np.testing.assert_allclose(np.asarray(jg.project(Z, m, jnp.ones(31))), X_none, atol=1e-15)
    np.testing.assert_allclose(np.asarray(jg.project(Z, m, 2.0)),
                               reference_project(np.asarray(Z), np.asarray(m), 2.0)[0],
                               atol=1e-14)
    # ρ* = ∞: no spacing at all, the projection is the plain isotonic regression of Z
    np.testing.assert_allclose(np.asarray(jg.project(Z, m, jnp.inf)),
                               scipy_iso(np.asarray(Z), np.asarray(m)), atol=1e-14)


def test_project_float32():
    Z, m, rho = random_projection_problem(1)
    X = jg.project(jnp.asarray(Z, jnp.float32), jnp.asarray(m, jnp.float32),
                   jnp.asarray(rho, jnp.float32))
    assert X.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(X), reference_project(Z, m, rho)[0], atol=1e-6)


def test_project_jacobian_is_block_averaging():
    Z, m, rho = random_projection_problem(2)
    J = np.asarray(jax.jacfwd(jg.project)(jnp.asarray(Z), jnp.asarray(m), jnp.asarray(rho)))
    _, Xt = reference_project(Z, m, rho)
    Jy, _ = closed_form_jacobians(Z - Xt, m)
    np.testing.assert_allclose(J, Jy, atol=1e-13)
    assert (Jy > 0).sum() > 31  # at least one non-trivial pool


@pytest.mark.parametrize("n", [700, 5003])
def test_stepper_call_derivatives_on_the_chunked_paths(n):
    # isotonic_with_starts (the stepper's call) on data that take the kernel's chunked paths
    # (n ≥ 512: never-rising chunks as units; n ≥ 4096: clean chunks too): the pools are
    # scipy's, S matches isotonic_with_pools, the JVP is the block averaging over those
    # pools, the VJP its transpose, and vmap gives the same rows
    from jgranular._projection import isotonic_with_starts

    rng = np.random.default_rng(n)
    y = np.sort(rng.uniform(0, 1, n))
    for a in (n // 5, n // 2):  # compressed blocks: descending runs inside sorted data
        b = a + n // 10
        y[a:b] = np.linspace(y[a] + 0.02, y[a] - 0.02, b - a)
    w = rng.uniform(0.5, 2.0, n)
    ref = scipy_isotonic(y, weights=w)
    yj, wj = jnp.asarray(y), jnp.asarray(w)
    S, starts = jax.jit(isotonic_with_starts)(yj, wj)
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(starts)), ref.blocks[:-1])
    np.testing.assert_allclose(np.asarray(S), ref.x, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(np.asarray(S), np.asarray(isotonic_with_pools(yj, wj)[0]))
    ids = np.cumsum(np.asarray(starts)) - 1
    dy, dw, u = (rng.standard_normal(n) for _ in range(3))
    W = np.bincount(ids, w)
    expected = (np.bincount(ids, w * dy + dw * (y - ref.x)) / W)[ids]
    f = jax.jit(lambda y, w: isotonic_with_starts(y, w)[0])
    _, Jv = jax.jvp(f, (yj, wj), (jnp.asarray(dy), jnp.asarray(dw)))
    np.testing.assert_allclose(np.asarray(Jv), expected, rtol=0, atol=1e-12)
    gy, gw = jax.vjp(f, yj, wj)[1](jnp.asarray(u))
    lhs, rhs = float(np.dot(u, np.asarray(Jv))), float(np.dot(gy, dy) + np.dot(gw, dw))
    assert abs(lhs - rhs) <= 1e-11 * (1 + abs(lhs)) and abs(lhs) > 1e-3
    Y = jnp.stack([yj, yj[::-1], yj + 0.5])
    Sb, startsb = jax.vmap(isotonic_with_starts, in_axes=(0, None))(Y, wj)
    for r in range(3):
        Sr, sr = isotonic_with_starts(Y[r], wj)
        np.testing.assert_allclose(np.asarray(Sb[r]), np.asarray(Sr), rtol=0, atol=1e-13)
        np.testing.assert_array_equal(np.asarray(startsb[r]), np.asarray(sr))
