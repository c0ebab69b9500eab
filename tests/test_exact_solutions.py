"""The stepper against the closed-form solutions of docs/model.md §4.

Two equal blocks under the paper's switching force (both memory models, contact before t*,
after t*, or never), the release times, the order of the ``left`` quadrature, ``midpoint``
where it applies, and the heterogeneous scene's convergence in N.
"""

import functools
import math

import jax.numpy as jnp
import numpy as np
import pytest

import jgranular as jg

ALPHA = 0.5
# (t*, gap): contact before t* (the paper's values: t_c = t1 = 0.64 < t* = 1),
# contact after t* (t1 = 0.632 > t* = 0.5; t_c = 2t* − sqrt(2t*² − g/α) = 1 − sqrt(0.1)),
# and no contact (αt*² = 0.125 < g/2 = 0.15: the blocks turn back 0.05 apart).
# One t_final for all: the same (n, dt) then shares one compiled scan across cases.
CASES = {
    "paper": (1.0, 0.2048),
    "late": (0.5, 0.2),
    "none": (0.5, 0.3),
}
T_FINAL = 4.0  # past every release (lagrangian, paper: 3.2611)


@functools.cache
def run(case, n, dt, memory, quadrature="exact", outputs=("X", "U", "U_free", "Gamma"),
        t_final=None, save_at=None):
    """One simulation and the exact solution at its save times (cached across tests)."""
    t_star, gap = CASES[case]
    scene = jg.two_blocks(n, gap=gap)
    force = jg.SwitchingForce(ALPHA, t_star)
    traj = jg.simulate(scene, force, T_FINAL if t_final is None else t_final, dt, memory=memory,
                       quadrature=quadrature, outputs=outputs,
                       save_at=None if save_at is None else list(save_at))
    exact = jg.exact.two_blocks(scene, force, np.asarray(traj.t), memory=memory)
    return scene, force, traj, exact


def errors(traj, exact, t_c):
    """Max errors per field; U and Γ jump at the contact time, so only X is compared there."""
    t = np.asarray(traj.t)
    off_contact = np.abs(t - t_c) > 1e-9
    out = {"X": np.max(np.abs(np.asarray(traj.X) - exact.X))}
    for k in ("U", "U_free", "Gamma"):
        out[k] = np.max(np.abs(np.asarray(getattr(traj, k))[off_contact]
                               - getattr(exact, k)[off_contact]))
    return out


def test_closed_form_event_times():
    # the numbers quoted in docs/model.md §3 and §4 for the paper's values
    assert jg.exact.contact_time(0.5, 1.0, 0.2048) == pytest.approx(0.64, abs=1e-15)
    assert jg.exact.release_time(0.5, 1.0, 0.2048, "adhesion") == 2.0
    assert jg.exact.release_time(0.5, 1.0, 0.2048, "lagrangian") == pytest.approx(3.2611, abs=1e-4)
    assert jg.exact.contact_time(0.5, 0.5, 0.2) == pytest.approx(1 - math.sqrt(0.1), abs=1e-15)
    assert jg.exact.contact_time(0.5, 0.5, 0.3) == math.inf
    assert jg.exact.release_time(0.5, 0.5, 0.3) == math.inf
    # outside the closed form's assumptions: an error, not a wrong answer
    for alpha, t_star in ((-0.5, 1.0), (0.5, -0.5)):
        with pytest.raises(ValueError, match="closed form"):
            jg.exact.contact_time(alpha, t_star, 0.2)
        with pytest.raises(ValueError, match="closed form"):
            jg.exact.two_blocks(jg.two_blocks(10), jg.SwitchingForce(alpha, t_star), [1.0])
    with pytest.raises(ValueError, match="closed form"):
        jg.exact.contact_time(math.nan, 1.0, 0.2)
    assert jg.exact.block_gap(jg.two_blocks(20, gap=0.3)) == pytest.approx(0.3, abs=1e-14)


# Exactness: with "exact" quadrature the equal-block scene is reproduced to round-off for every
# dt whose grid contains t* and 2t* (all of these). Round-off grows with N (pool sums over
# ~N elements, |X| ≤ 1.1): measured ≤ 6.2e-13 over the full grid, so 1e-10 has margin while any
# O(dt) or O(1/N) modelling error (≥ 1e-4 here) fails it.
DEFAULT_GRID = [(20, 0.01), (200, 0.05), (2000, 0.1)]
FULL_GRID = [(n, dt) for n in (20, 200, 2000) for dt in (0.01, 0.02, 0.05, 0.1)]


def check_exact(case, n, dt, memory):
    t_star, gap = CASES[case]
    scene, force, traj, exact = run(case, n, dt, memory)
    err = errors(traj, exact, jg.exact.contact_time(ALPHA, t_star, gap))
    assert all(e <= 1e-10 for e in err.values()), err
    # the exact solution is not trivial here: the blocks move by O(0.1) and Γ is O(0.1)
    assert np.max(np.abs(exact.X - exact.X[0])) > 0.04
    if case != "none" and memory != "none":
        assert np.min(exact.Gamma) < -0.05


@pytest.mark.parametrize("n, dt, memory", [
    (n, dt, mem) for n, dt in DEFAULT_GRID for mem in ("adhesion", "lagrangian")
    if n < 2000  # N = 2000: in the slow grid only (compile time)
])
def test_paper_blocks_exact(n, dt, memory):
    check_exact("paper", n, dt, memory)


@pytest.mark.parametrize("memory", ["adhesion", "lagrangian"])
@pytest.mark.parametrize("case", ["late", "none"])
def test_contact_after_t_star_and_no_contact_exact(case, memory):
    check_exact(case, 200, 0.05, memory)


# memory="none": the velocity is reset at contact, the blocks separate at t* from rest. Exact
# to round-off when the contact is before t* (t* on the grid) and without contact; a contact
# after t* (immediate release) is resolved to O(dt) by the step that makes it.
@pytest.mark.parametrize("case, n, dt", [("paper", 20, 0.01), ("paper", 200, 0.05),
                                         ("none", 200, 0.05)])
def test_no_memory_blocks_exact(case, n, dt):
    check_exact(case, n, dt, "none")
    _, _, traj, _ = run(case, n, dt, "none")
    assert np.all(np.asarray(traj.Gamma) == 0)


def test_no_memory_late_contact_is_first_order():
    errs = []
    for dt in (0.02, 0.01):
        _, _, traj, exact = run("late", 20, dt, "none", outputs=("X",), t_final=1.5,
                                save_at=(1.5,))
        errs.append(np.max(np.abs(np.asarray(traj.X[-1]) - exact.X[-1])))
    assert errs[1] < 0.7 * errs[0] and errs[0] < 0.05, errs


def test_no_memory_releases_at_t_star_and_conserves_momentum():
    dt = 0.01
    scene, _, traj, _ = run("paper", 20, dt, "none")
    t_moving, _ = first_moving_time(traj, after=0.64 + 1e-9)
    assert 1.0 < t_moving <= 1.0 + dt + 1e-9  # t*, against 2t* (adhesion)
    assert jg.exact.release_time(ALPHA, 1.0, 0.2048, "none") == 1.0
    p, p_free = jg.momentum(traj, scene)
    assert np.max(np.abs(np.asarray(p) - np.asarray(p_free))) <= 1e-12
    assert np.max(np.abs(np.asarray(p))) <= 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("memory", ["adhesion", "lagrangian"])
@pytest.mark.parametrize("n, dt", FULL_GRID)
@pytest.mark.parametrize("case", list(CASES))
def test_two_blocks_exact_full_grid(case, n, dt, memory):
    check_exact(case, n, dt, memory)


def test_no_contact_blocks_never_touch():
    scene, _, traj, _ = run("none", 200, 0.05, "adhesion")
    n1 = scene.n // 2
    X = np.asarray(traj.X)
    gap = (X[:, n1] - X[:, n1 - 1]) - float(scene.m[0])  # edge-to-edge distance
    # closest approach g − 2αt*² = 0.05 at t = 2t* = 1
    np.testing.assert_allclose(gap.min(), 0.05, atol=1e-12)
    # each block is its own congested pool with a uniform U_free: Γ is round-off only
    assert np.max(np.abs(np.asarray(traj.Gamma))) <= 1e-13


def first_moving_time(traj, after):
    """First save time > ``after`` at which some particle has U ≠ 0 (detected, not looked up)."""
    t = np.asarray(traj.t)
    moving = np.max(np.abs(np.asarray(traj.U)), axis=1) > 1e-9
    idx = np.flatnonzero(moving & (t > after))
    return t[idx[0]], idx[0]


@pytest.mark.parametrize("memory, t_release", [
    ("adhesion", 2.0),                                 # 2t*
    ("lagrangian", 2.0 + math.sqrt(2.0 - 0.2048 / ALPHA)),  # 2t* + sqrt(2t*² − g/α) = 3.2611
])
def test_release_time_detected_in_velocity(memory, t_release):
    dt = 0.01
    scene, _, traj, _ = run("paper", 20, dt, memory)
    t = np.asarray(traj.t)
    U = np.asarray(traj.U)
    X = np.asarray(traj.X)
    stuck = (t > 0.64 + 1e-9) & (t <= t_release)
    # the merged pool's mean velocity: ±D' cancel up to the round-off of the pool sums
    assert np.max(np.abs(U[stuck])) <= 1e-14
    np.testing.assert_allclose(X[stuck], np.broadcast_to(X[stuck][0], X[stuck].shape), atol=1e-13)
    t_moving, k = first_moving_time(traj, after=0.64 + 1e-9)
    assert t_release < t_moving <= t_release + dt + 1e-9
    sigma = np.where(np.asarray(scene.X0) < 0, 1.0, -1.0)
    if memory == "lagrangian":
        # the velocity jumps from 0 to ∓α·sqrt(2t*² − g/α) (then grows like α(t − 2t*))
        jump = ALPHA * math.sqrt(2.0 - 0.2048 / ALPHA)
        np.testing.assert_allclose(U[k] * -sigma, jump + ALPHA * (t_moving - t_release),
                                   rtol=1e-12)
    else:
        np.testing.assert_allclose(U[k] * -sigma, ALPHA * (t_moving - 2.0), rtol=1e-9)


# "left" quadrature (the paper's rule): first order. The X error after the release comes from the
# O(dt) error in the free displacement. Rigid blocks: one particle each (n = 2) is enough.
# Measured orders: 0.93 (adhesion, T = 3) and 0.99 (lagrangian, T = 4) from dt = 0.1 … 0.025
# (0.95 with dt = 0.0125 added: the fit approaches 1); the bounds reject orders 0 and 2.
@pytest.mark.parametrize("memory, T", [("adhesion", 3.0), ("lagrangian", 4.0)])
def test_left_quadrature_is_first_order(memory, T):
    dts = np.array([0.1, 0.05, 0.025])
    errs = []
    for dt in dts:
        _, _, traj, exact = run("paper", 2, float(dt), memory, quadrature="left",
                                outputs=("X",), t_final=T, save_at=(T,))
        errs.append(np.max(np.abs(np.asarray(traj.X[-1]) - exact.X[-1])))
    order = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert 0.8 < order < 1.2, (order, errs)


@pytest.mark.parametrize("memory", ["adhesion", "lagrangian"])
def test_midpoint_is_exact_when_the_grid_holds_t_star(memory):
    # f is constant in time on each step when t* is a grid time, so the midpoint rule integrates
    # it exactly: the same round-off level as "exact"
    _, _, traj, exact = run("paper", 20, 0.1, memory, quadrature="midpoint",
                            outputs=("X", "U_free"))
    assert np.max(np.abs(np.asarray(traj.X) - exact.X)) <= 1e-12
    assert np.max(np.abs(np.asarray(traj.U_free) - exact.U_free)) <= 1e-12


def test_midpoint_differs_from_exact_when_a_step_straddles_t_star():
    # No contact, dt = 0.3: t* = 0.5 falls inside the step [0.3, 0.6]; midpoint puts the whole
    # step on the post-switch side, "exact" splits it. Guards against "exact" being midpoint.
    _, _, mid, exact = run("none", 2, 0.3, "adhesion", quadrature="midpoint",
                           outputs=("X",), t_final=0.6, save_at=(0.6,))
    _, _, exa, _ = run("none", 2, 0.3, "adhesion", quadrature="exact",
                       outputs=("X",), t_final=0.6, save_at=(0.6,))
    np.testing.assert_allclose(np.asarray(exa.X), exact.X, atol=1e-12)
    assert np.max(np.abs(np.asarray(mid.X) - exact.X)) > 1e-3


def harmonic(t, x, p):
    return -p["k"] * x


@pytest.mark.parametrize("quadrature, lo, hi", [("midpoint", 1.8, 2.2), ("left", 0.8, 1.2)])
def test_smooth_force_orders(quadrature, lo, hi):
    """One particle in a harmonic trap, X = cos t: midpoint is second order, left first.

    Measured orders 2.00 and 0.94 from dt = 0.1 … 0.025.
    """
    scene = jg.Scene([1.0], [1.0], [0.0])
    force = jg.FunctionForce(harmonic, {"k": 1.0})
    dts = np.array([0.1, 0.05, 0.025])
    errs = [abs(float(jg.simulate(scene, force, 2.0, float(dt), save_at=[2.0],
                                  quadrature=quadrature, outputs=("X",)).X[-1, 0]) - math.cos(2.0))
            for dt in dts]
    order = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert lo < order < hi, (order, errs)


# Heterogeneous scene: the force is constant in time (t* = ∞), so the scheme is exact in time and
# only the particle discretisation remains. MODEL: max|X| error ~ N⁻², Γ ~ N⁻¹.
HET_N = (250, 500, 1000)
HET_T = np.linspace(0.05, 0.7, 14)  # through full congestion at t = sqrt(0.4) ≈ 0.632


@functools.cache
def run_heterogeneous(n, memory):
    scene = jg.heterogeneous(n)
    force = jg.SwitchingForce(0.5, jnp.inf, x_switch=0.5)
    traj = jg.simulate(scene, force, 0.7, 0.05, save_at=list(HET_T), memory=memory)
    return scene, traj, jg.exact.heterogeneous(scene, np.asarray(traj.t))


@pytest.mark.slow
def test_heterogeneous_converges_in_n():
    eX, eG = [], []
    for n in HET_N:
        scene, traj, exact = run_heterogeneous(n, "adhesion")
        eX.append(np.max(np.abs(np.asarray(traj.X) - exact.X)))
        # U is exact: inside the zone the pool is symmetric (U = 0), outside U = ±αt
        np.testing.assert_allclose(np.asarray(traj.U), exact.U, rtol=0, atol=1e-13)
        np.testing.assert_allclose(np.asarray(traj.U_free), exact.U_free, rtol=0, atol=1e-13)
        # Γ: the discrete pool starts at a cell boundary, the exact zone anywhere inside a cell,
        # so |ΔΓ| ≤ α·t·(one particle's mass); measured ≤ 0.46 of that bound.
        dG = np.abs(np.asarray(traj.Gamma) - exact.Gamma)[1:] / (0.5 * HET_T[:, None])
        eG.append(dG.max())
        assert eG[-1] <= float(scene.m[0])
        # the congested zone is really there: Γ ≈ −0.5·0.7·0.48 at the centre at t = 0.7
        assert exact.Gamma[-1].min() < -0.1
    order_X = np.polyfit(np.log(HET_N), np.log(eX), 1)[0]
    order_G = np.polyfit(np.log(HET_N), np.log(eG), 1)[0]
    # measured −2.000 (X) and −0.98 (Γ, max over 14 times; the phase within a cell varies)
    assert -2.2 < order_X < -1.8, (order_X, eX)
    assert -1.4 < order_G < -0.6, (order_G, eG)
    assert eX[-1] < 1e-7


def test_heterogeneous_congested_zone_edge():
    """At t = 0.5 the zone is x ∈ [½ − t², ½ + t²] = [0.25, 0.75], ρ = ρ* inside."""
    scene, traj, _ = run_heterogeneous(1000, "adhesion")
    k = int(np.argmin(np.abs(HET_T - 0.5)))
    t = HET_T[k]
    X = np.asarray(traj.X[k + 1])
    stuck = np.abs(np.asarray(traj.U[k + 1])) <= 1e-13  # free particles move at ±αt = ±0.25
    # one cell (≈ 1e-3 wide) of slack at each edge of the zone
    assert X[stuck].min() == pytest.approx(0.5 - t**2, abs=2e-3)
    assert X[stuck].max() == pytest.approx(0.5 + t**2, abs=2e-3)


def test_heterogeneous_memory_models_coincide():
    """MODEL §2: both memory models give the same solution on this scene (no block splits)."""
    scene, a, _ = run_heterogeneous(HET_N[0], "adhesion")
    b = jg.simulate(scene, jg.SwitchingForce(0.5, jnp.inf, x_switch=0.5), 0.7, 0.05,
                    save_at=list(HET_T), memory="lagrangian", outputs=("X",))
    np.testing.assert_allclose(np.asarray(b.X), np.asarray(a.X), rtol=0, atol=1e-13)
