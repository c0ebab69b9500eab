"""The stepper against the closed forms at a wall (docs/model.md §3.4), every memory model, float64
with exact quadrature:

- one particle at a left wall under the switching force (Maury's gluey particle): contact at
  t1 = sqrt(2q0/α), release at 2t* (adhesion), t* (none), 2t* + sqrt(2t*² − 2q0/α)
  (lagrangian); X, U, U_free, Γ and the wall's reaction γ;
- a column at density ρ0 < ρ* released at rest above a floor under gravity: the pile grows
  from the floor, particle i landing at t_i = sqrt(2(X0_i − P_i)/g), for any dt.

Measured errors: ≤ 4.5e-15 (one particle), ≤ 5.8e-15 (column, n = 50); 1e-10 has a wide margin
while an O(dt) error (≥ 1e-3 at these steps) fails it.
"""

import math

import numpy as np
import pytest

import jgranular as jg

MEMORIES = ("adhesion", "lagrangian", "none")
FIELDS = ("X", "U", "U_free", "Gamma", "wall_reaction")
ALPHA, T_STAR, Q0 = 0.5, 1.0, 0.1


def _errors(traj, exact, skip=()):
    t = np.asarray(traj.t)
    keep = np.ones(t.size, bool)
    for s in skip:  # U and Γ jump at a contact: the right limit is compared elsewhere
        keep &= np.abs(t - s) > 1e-9
    out = {"X": np.max(np.abs(np.asarray(traj.X) - exact.X))}
    for k in FIELDS[1:]:
        out[k] = np.max(np.abs(np.asarray(getattr(traj, k))[keep] - getattr(exact, k)[keep]))
    return out


def test_wall_release_times():
    t1 = math.sqrt(2 * Q0 / ALPHA)
    assert jg.exact.contact_time(ALPHA, T_STAR, 2 * Q0) == pytest.approx(t1, abs=1e-15)
    assert jg.exact.release_time(ALPHA, T_STAR, 2 * Q0, "adhesion") == 2 * T_STAR
    assert jg.exact.release_time(ALPHA, T_STAR, 2 * Q0, "none") == T_STAR
    assert jg.exact.release_time(ALPHA, T_STAR, 2 * Q0, "lagrangian") == pytest.approx(
        2 * T_STAR + math.sqrt(2 * T_STAR**2 - 2 * Q0 / ALPHA), abs=1e-15)
    with pytest.raises(ValueError, match="memory must be one of"):
        jg.exact.release_time(ALPHA, T_STAR, 0.2, "sticky")


@pytest.mark.parametrize("memory", MEMORIES)
@pytest.mark.parametrize("dt", [0.05, 0.02])
@pytest.mark.slow
def test_one_particle_at_a_wall_exact(memory, dt):
    # m = 2, ρ* = 4 (w = 0.5), floor at 0.3: the particle's lower edge starts q0 above it
    scene = jg.Scene([2.0], [0.3 + 0.25 + Q0], [0.0], rho_max=4.0, walls=(0.3, None))
    force = jg.SwitchingForce(ALPHA, T_STAR, x_switch=0.0)
    traj = jg.simulate(scene, force, 4.0, dt, memory=memory)
    exact = jg.exact.wall_particle(scene, force, np.asarray(traj.t), memory=memory)
    err = _errors(traj, exact)
    assert all(e <= 1e-10 for e in err.values()), err
    # not trivial: the particle lands, rests and leaves at the model's release time
    X = np.asarray(traj.X[:, 0]) - 0.55
    t = np.asarray(traj.t)
    release = jg.exact.release_time(ALPHA, T_STAR, 2 * Q0, memory)
    resting = (t > math.sqrt(2 * Q0 / ALPHA) + 1e-9) & (t <= release)
    assert np.all(X[resting] == 0.0) and np.all(X[t > release + 1e-9] > 0)
    gamma = np.asarray(traj.wall_reaction[:, 0])
    if memory == "none":
        assert np.all(gamma == 0)
    else:  # Maury's γ = m·u_free while stuck: −2α·t at t = 0.9
        k = np.argmin(np.abs(t - 0.9))
        assert gamma[k] == pytest.approx(-2.0 * ALPHA * 0.9, abs=1e-12)
        if memory == "adhesion":
            assert gamma.max() <= 0.0
        else:  # the lagrangian reading pulls on the wall after 2t*
            assert gamma.max() > 0.1


@pytest.mark.parametrize("memory", MEMORIES)
@pytest.mark.slow
def test_one_particle_at_a_right_wall_mirrors_the_left(memory):
    left = jg.Scene([1.0], [0.6], [0.0], walls=(0.0, None))
    right = jg.Scene([1.0], [-0.6], [0.0], walls=(None, 0.0))
    fl = jg.SwitchingForce(ALPHA, T_STAR, x_switch=0.0)
    fr = jg.SwitchingForce(ALPHA, T_STAR, x_switch=1e-9)  # x < x_switch: +α towards the wall
    a = jg.simulate(left, fl, 4.0, 0.05, memory=memory)
    b = jg.simulate(right, fr, 4.0, 0.05, memory=memory)
    np.testing.assert_allclose(np.asarray(b.X), -np.asarray(a.X), atol=1e-14)
    np.testing.assert_allclose(np.asarray(b.U), -np.asarray(a.U), atol=1e-14)
    # the same reaction, with Γ's sign; on the right wall it is also Γ at the last edge
    np.testing.assert_allclose(np.asarray(b.wall_reaction[:, 1]),
                               np.asarray(a.wall_reaction[:, 0]), atol=1e-14)
    np.testing.assert_allclose(np.asarray(b.Gamma[:, 0]), np.asarray(b.wall_reaction[:, 1]),
                               atol=0)


@pytest.mark.parametrize("memory", MEMORIES)
@pytest.mark.parametrize("dt", [0.07, 0.013])
@pytest.mark.slow
def test_column_on_a_floor_exact(memory, dt):
    scene = jg.column(50, density=0.5, height=1.0, floor=-0.2, lift=0.3)
    traj = jg.simulate(scene, jg.gravity(1.5), 2.0, dt, memory=memory)
    exact = jg.exact.column(scene, 1.5, np.asarray(traj.t), memory=memory)
    err = _errors(traj, exact)
    assert all(e <= 1e-10 for e in err.values()), err
    # the pile grows: part of it has landed half-way, all of it by t = 2
    landed = np.asarray(exact.U) == 0
    k = np.argmin(np.abs(np.asarray(traj.t) - 1.0))
    assert 0 < landed[k].sum() < scene.n and landed[-1].all()
    if memory != "none":
        assert exact.wall_reaction[-1, 0] == pytest.approx(-1.5 * 2.0 * 0.5, abs=1e-12)
        assert np.asarray(traj.Gamma).max() <= 0.0


def test_column_builder():
    s = jg.column(4, density=0.25, height=2.0, floor=1.0, lift=0.5, ceiling=5.0)
    np.testing.assert_allclose(np.asarray(s.X0), [1.75, 2.25, 2.75, 3.25])
    np.testing.assert_allclose(np.asarray(s.m), 0.125)
    assert float(s.walls[0]) == 1.0 and float(s.walls[1]) == 5.0
    for kw, word in ((dict(density=0.0), "density"), (dict(lift=-1.0), "lift"),
                     (dict(height=np.inf), "height"), (dict(density=2.0), "maximal density")):
        with pytest.raises(ValueError, match=word):
            jg.column(4, **kw)
    with pytest.raises(ValueError, match="right wall"):
        jg.column(4, ceiling=0.5)


def test_exact_wall_arguments_are_checked():
    s = jg.Scene([1.0], [0.6], [0.0], walls=(0.0, None))
    f = jg.SwitchingForce(ALPHA, T_STAR, x_switch=0.0)
    with pytest.raises(ValueError, match="left wall"):
        jg.exact.wall_particle(jg.Scene([1.0], [0.6], [0.0]), f, [1.0])
    with pytest.raises(ValueError, match="x_switch"):
        jg.exact.wall_particle(s, jg.SwitchingForce(ALPHA, T_STAR, x_switch=1.0), [1.0])
    with pytest.raises(ValueError, match="g must be"):
        jg.exact.column(jg.column(3), -1.0, [1.0])
    with pytest.raises(ValueError, match="floor"):
        jg.exact.column(jg.Scene([1.0], [0.6], [0.0]), 1.0, [1.0])


@pytest.mark.slow
def test_reproduce_reports_the_wall_cases():
    from jgranular._reproduce import _wall_cases

    report = {"cases": {}}
    table = _wall_cases(report, 0.01, n_column=20)
    assert set(report["cases"]) == {"wall_particle_adhesion", "wall_particle_lagrangian",
                                    "wall_particle_none", "column_adhesion"}
    for case in report["cases"].values():
        for row in case["errors"]:
            assert all(v is None or v <= 1e-10 for k, v in row.items() if k != "t"), row
            assert "wall_reaction" in row
    assert len(table) == 3 * 6 + 5  # t = 0 is saved too
