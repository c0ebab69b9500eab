"""The simulator at the extremes: tiny and huge forces, huge steps, touching and fully
congested starts, N from 1 to 1e6, float32 at N = 1e5, 1e5 steps, inadmissible velocities.

Every case checks: no NaN/inf in X, U, U_free, Γ (and in gradients where asked); the density
constraint, measured honestly (see ``density_report`` and docs/extremes.md); Γ ≤ 0 for
``memory="adhesion"``; the error against the closed-form solution within a stated tolerance.

``python tests/test_extremes.py`` prints the measured table of docs/extremes.md.
"""

from __future__ import annotations

import math
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import isotonic_regression as scipy_isotonic

import jgranular as jg
from jgranular._projection import compressed_map, isotonic_with_pools

# --------------------------------------------------------------------------------------
# the honest density check
# --------------------------------------------------------------------------------------


def density_report(X, scene):
    """How far the saved positions are from violating ρ ≤ ρ*, and what round-off allows.

    The scan carries S = X − X̃ and the projection makes it exactly non-decreasing; the
    returned positions are X = fl(S + X̃), rounded once. So, evaluated in float64 from the
    stored arrays:

    - ``s_ratio``: max over i of −(ΔS'_i) / ((ulp(X_i) + ulp(X_{i+1}))/2), S' = X − X̃ with
      the library's own X̃ (same dtype). ≤ 1 means S was monotone up to the output rounding.
    - ``rel_excess``: max over i of (w̄_i − ΔX_i)/w̄_i, the relative density excess of the
      saved positions (w̄ the exact minimal spacing, in float64).
    - ``rel_bound``: what rounding alone can produce: (ulp(X_i) + ulp(X_{i+1}))/2 plus the
      error of the dtype's X̃ increments, over w̄_i. A density computed from positions cannot
      be trusted below this: in float32 at N = 1e5 it is ~1e-2.
    """
    X = np.asarray(X)
    dtype = X.dtype
    m = np.asarray(scene.m, np.float64)
    rho = 1.0 if scene.rho_max is None else np.asarray(scene.rho_max, np.float64)
    w = np.broadcast_to(m / rho, m.shape)
    out = {"s_ratio": 0.0, "rel_excess": -np.inf, "rel_bound": 0.0}
    if X.shape[-1] < 2:
        return out
    wbar = 0.5 * (w[1:] + w[:-1])
    Xt = np.asarray(compressed_map(jnp.asarray(scene.m), scene.rho_max)).astype(np.float64)
    Xt64 = np.concatenate([[0.0], np.cumsum(wbar)])
    Xt64 -= 0.5 * Xt64[-1]
    Xd = X.astype(np.float64)
    u = np.spacing(np.abs(X).astype(dtype)).astype(np.float64)
    ulp_pair = 0.5 * (u[..., 1:] + u[..., :-1])
    dS = np.diff(Xd - Xt, axis=-1)
    finite = np.isfinite(wbar) & (wbar > 0)
    out["s_ratio"] = float(np.max(-dS / ulp_pair, initial=0.0))
    if finite.any():
        xt_err = np.abs(np.diff(Xt - Xt64))
        excess = (wbar - np.diff(Xd, axis=-1)) / np.where(finite, wbar, 1.0)
        out["rel_excess"] = float(np.max(np.where(finite, excess, -np.inf)))
        out["rel_bound"] = float(np.max(np.where(finite, (ulp_pair + xt_err) / wbar, 0.0)))
    return out


RHO_RTOL = {np.dtype(np.float64): 1e-12, np.dtype(np.float32): 1e-5}


def assert_sane(traj, scene, memory="adhesion"):
    """No NaN/inf, ρ ≤ ρ* (to the stated tolerance or the round-off bound), Γ ≤ 0 (adhesion)."""
    for name in ("X", "U", "U_free", "Gamma"):
        a = getattr(traj, name)
        if a is not None:
            assert np.all(np.isfinite(np.asarray(a))), f"{name} has NaN/inf"
    rep = density_report(traj.X, scene)
    assert rep["s_ratio"] <= 1.0, rep
    rtol = RHO_RTOL[np.asarray(traj.X).dtype]
    assert rep["rel_excess"] <= max(rtol, rep["rel_bound"]), rep
    if memory == "adhesion" and traj.Gamma is not None:
        G = np.asarray(traj.Gamma, np.float64)
        scale = np.sum(np.asarray(scene.m, np.float64)
                       * np.abs(np.asarray(traj.U, np.float64) - np.asarray(traj.U_free)),
                       axis=-1, keepdims=True)
        eps = np.finfo(np.asarray(traj.Gamma).dtype).eps
        assert np.all(G <= 16 * eps * scale + 1e-300), float(np.max(G - 16 * eps * scale))
    return rep


# --------------------------------------------------------------------------------------
# the projection below float64: pool means re-summed (jgranular._projection._pav_accurate)
# --------------------------------------------------------------------------------------


_iso = jax.jit(isotonic_with_pools)  # one compilation per size: the sizes below repeat
N_BIG = 100_000


def _segments_reference(y, w, start):
    bounds = np.flatnonzero(np.concatenate([[True], start[1:]]))
    ends = list(bounds[1:]) + [len(y)]
    return np.concatenate([scipy_isotonic(y[a:b], weights=w[a:b]).x for a, b in zip(bounds, ends)])


def test_float32_projection_large_pool_is_accurate_and_monotone():
    # one pool of 1e5 elements: a single running float32 sum is off by ~1e-3 relative here
    n = N_BIG
    y = np.linspace(0.1124, 0.1024, n).astype(np.float32)
    w = np.full(n, 2.0 / n, np.float32)
    S, ids = _iso(jnp.asarray(y), jnp.asarray(w), jnp.zeros(n, bool))
    S = np.asarray(S)
    assert S.dtype == np.float32
    ref = np.average(y.astype(np.float64), weights=w.astype(np.float64))
    assert int(ids[-1]) == 0
    assert np.max(np.abs(S - ref)) <= 8 * np.spacing(np.float32(ref))


def test_float32_projection_near_tie_is_merged_and_exactly_monotone():
    # a long pool, then one element between the kernel's running-sum mean of the pool and its
    # true mean. If the kernel's mean is low, the kernel keeps the element apart, the
    # re-summed mean comes out above it, and the second PAV pass must merge them. If it is
    # high, the kernel merges them wrongly; that merge is not undone (documented), and the
    # error stays within the kernel's own error.
    from jgranular import _pav

    n = N_BIG - 1
    y = np.linspace(0.1124, 0.1024, n).astype(np.float32)
    w = np.full(n, 1.0 / n, np.float32)
    true = np.average(y.astype(np.float64), weights=w.astype(np.float64))
    kernel = float(jax.jit(_pav.pav)(jnp.asarray(y), jnp.asarray(w), jnp.zeros(n, bool))[0][0])
    y2 = np.append(y, np.float32(0.5 * (kernel + true))).astype(np.float32)
    w2 = np.append(w, w[0]).astype(np.float32)
    S = np.asarray(_iso(jnp.asarray(y2), jnp.asarray(w2), jnp.zeros(n + 1, bool))[0])
    ref = scipy_isotonic(y2.astype(np.float64), weights=w2.astype(np.float64)).x
    assert np.all(np.diff(S) >= 0)
    allowed = 1e-6 if kernel <= true else abs(kernel - true) + 1e-6
    assert np.max(np.abs(S - ref)) <= allowed


@pytest.mark.parametrize("seed", range(4))
def test_float32_projection_matches_scipy_with_segments_and_ties(seed):
    rng = np.random.default_rng(seed)
    n = 2048
    y = rng.standard_normal(n) + np.cumsum(rng.standard_normal(n)) * 0.02
    if seed % 2:
        y = np.round(y, 1)  # many ties
    w = (rng.random(n) + 0.1).astype(np.float32)
    start = rng.random(n) < 0.02
    y32 = y.astype(np.float32)
    S, ids = _iso(jnp.asarray(y32), jnp.asarray(w), jnp.asarray(start))
    S, ids = np.asarray(S), np.asarray(ids)
    ref = _segments_reference(y32.astype(np.float64), w.astype(np.float64), start)
    assert np.max(np.abs(S - ref)) <= 1e-6 * max(1.0, np.max(np.abs(ref)))
    seg = np.cumsum(np.concatenate([[True], start[1:]]))
    for k in np.unique(seg):
        assert np.all(np.diff(S[seg == k]) >= 0)  # exactly isotonic inside each segment
    for k in np.unique(ids):
        assert np.ptp(S[ids == k]) == 0  # constant on each pool


def test_float32_projection_state_is_exactly_monotone_at_1e5():
    # what ρ ≤ ρ* means for the scan's state: S non-decreasing, exactly, in float32
    s = jg.two_blocks(N_BIG, dtype=jnp.float32)
    Xt = compressed_map(s.m, s.rho_max)
    X0 = np.asarray(s.X0)
    sigma = np.where(X0 < 0, 1.0, -1.0).astype(np.float32)
    for shift in (0.05, 0.1024, 0.3):  # free flights short of, at and past contact
        Z = (s.X0 - Xt) + jnp.asarray(shift * sigma)
        S = np.asarray(_iso(Z, s.m, jnp.zeros(N_BIG, bool))[0])
        assert S.dtype == np.float32
        assert np.all(np.diff(S) >= 0)
