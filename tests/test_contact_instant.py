"""U and Γ at the instant of a contact: right limits everywhere except at a saved time where
a contact is made exactly (docs/model.md §5).

On the paper's two blocks the contact t1 = sqrt(g/α) = 0.64 is a grid time for these dt. The
gaps there (between the blocks, and between the touching particles inside each block) are
zero up to round-off, and their signs decide which particles the projection pools: U and Γ
come out as the right limit (all merged: U = 0), the left limit (apart: U = σαt1 = ±0.32,
Γ = 0), or neither (a pool of part of each block moves with its mean velocity). Any saved
time after t1 gets the right limit.
"""

import functools

import numpy as np
import pytest

import jgranular as jg

ALPHA, T_STAR = 0.5, 1.0
CASES = [(n, 0.04, memory) for memory in ("adhesion", "lagrangian") for n in (20, 200)]


@functools.cache
def run(n, dt, memory):
    scene, force = jg.two_blocks(n), jg.SwitchingForce(ALPHA, T_STAR)
    t1 = jg.exact.contact_time(ALPHA, T_STAR, jg.exact.block_gap(scene))
    traj = jg.simulate(scene, force, 0.7, dt, save_at=[t1, t1 + 1e-3], memory=memory)
    exact = jg.exact.two_blocks(scene, force, np.asarray(traj.t), memory=memory)
    return scene, t1, traj, exact


def limit_at_contact(n, dt, memory):
    """'right', 'left' or 'neither': what U and Γ take at the saved contact instant."""
    scene, t1, traj, exact = run(n, dt, memory)
    sigma = np.where(np.asarray(scene.X0) < 0, 1.0, -1.0)
    m = np.asarray(scene.m)
    U, G = np.asarray(traj.U)[1], np.asarray(traj.Gamma)[1]
    tol = 1e-12  # float64 round-off of |U|, |Γ| ≤ 0.32 over ≤ 200 particles
    # whatever the pools: |U| at most the jump, momentum conserved, Γ ≤ 0
    assert np.max(np.abs(U)) <= ALPHA * t1 + tol
    assert abs(float(np.sum(m * U))) < tol and np.max(G) < tol
    if np.max(np.abs(U - exact.U[1])) < tol and np.max(np.abs(G - exact.Gamma[1])) < tol:
        return "right"
    if np.max(np.abs(U - sigma * ALPHA * t1)) < tol and np.max(np.abs(G)) < tol:
        return "left"
    return "neither"


@pytest.mark.parametrize("n, dt, memory", CASES)
@pytest.mark.slow
def test_contact_instant_is_bounded_and_right_after_it_is_right(n, dt, memory):
    scene, t1, traj, exact = run(n, dt, memory)
    assert np.isclose(float(traj.t[1]), t1, rtol=0, atol=1e-12)
    limit_at_contact(n, dt, memory)
    np.testing.assert_allclose(np.asarray(traj.X)[1], exact.X[1], rtol=0, atol=1e-12)
    # just after the contact: the right limit
    np.testing.assert_allclose(np.asarray(traj.U)[2], exact.U[2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(traj.Gamma)[2], exact.Gamma[2], rtol=0, atol=1e-12)
    assert np.min(exact.Gamma[2]) < -0.1  # the right limit is not trivial


@pytest.mark.slow  # default-suite time (measured 6-14 s each)
def test_the_right_limit_claim_does_fail_at_the_contact_instant():
    # the reason docs/model.md §5 restricts the right-limit claim: if every case here gave
    # the right limit, the restriction (and this test) would need revisiting
    seen = {case: limit_at_contact(*case) for case in CASES}
    assert set(seen.values()) != {"right"}, seen
