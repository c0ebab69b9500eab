"""simulate() options that must not change results: checkpoint=, progress=, outputs=, and the
direct evaluation of the lagrangian model for position-blind forces."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_trees_close

import jgranular as jg
from jgranular._simulate import time_grid

SCENE = jg.two_blocks(40)
FORCE = jg.SwitchingForce(0.5, 1.0)
SAVE = [1.0, 2.5, 3.0]


def _loss(force, **kw):
    traj = jg.simulate(SCENE, force, 3.0, 0.01, save_at=SAVE, outputs=("X",), **kw)
    return jnp.sum(traj.X**2)


@pytest.mark.parametrize("checkpoint", [True, 7])
@pytest.mark.slow
def test_checkpoint_same_forward_and_gradient(checkpoint):
    g0 = jax.grad(_loss)(FORCE)
    g1 = jax.grad(lambda f: _loss(f, checkpoint=checkpoint))(FORCE)
    np.testing.assert_allclose(_loss(FORCE, checkpoint=checkpoint), _loss(FORCE), rtol=0)
    assert_trees_close(g0, g1, rtol=1e-12, atol=1e-12)
    # a real sensitivity (not identically zero), so the comparison above means something
    assert float(g0.t_star) != 0.0


def test_checkpoint_rejects_bad_values():
    with pytest.raises(ValueError, match="checkpoint"):
        jg.simulate(SCENE, FORCE, 1.0, 0.1, checkpoint=0)


@pytest.mark.slow  # default-suite time (measured 6-14 s each)
def test_progress_prints_and_changes_nothing(capfd):
    a = jg.simulate(SCENE, FORCE, 3.0, 0.01, save_at=SAVE)
    b = jg.simulate(SCENE, FORCE, 3.0, 0.01, save_at=SAVE, progress=True)
    jax.block_until_ready(b.X)
    jax.effects_barrier()
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("jgranular.simulate: step")]
    assert 10 <= len(lines) <= 25, err
    assert lines[-1].startswith("jgranular.simulate: step 300/300")
    assert_trees_close(a, b)  # bitwise


def test_outputs_subset_matches_full_run():
    full = jg.simulate(SCENE, FORCE, 3.0, 0.05)
    only_x = jg.simulate(SCENE, FORCE, 3.0, 0.05, outputs=("X",))
    assert only_x.U is None and only_x.Gamma is None and only_x.U_free is None
    np.testing.assert_array_equal(only_x.X, full.X)


@pytest.mark.slow
def test_direct_lagrangian_equals_stepping():
    """A force blind to positions: the lagrangian model projects only the saved frames; the
    same force declared position-dependent is stepped. Same scheme, same numbers."""
    rng = np.random.default_rng(3)
    X0 = np.sort(rng.uniform(0, 1, 30))
    X0 = X0 + 0.02 * np.arange(30)  # spacing above the compressed spacing m = 0.01
    scene = jg.Scene(np.full(30, 0.01), X0, rng.normal(size=30))

    def fn(t, x, p):
        return p * jnp.sin(3 * t) + 0 * x

    blind = jg.FunctionForce(fn, 0.7, position_dependent=False)
    stepped = jg.FunctionForce(fn, 0.7)
    a = jg.simulate(scene, blind, 1.0, 0.01, memory="lagrangian")
    b = jg.simulate(scene, stepped, 1.0, 0.01, memory="lagrangian")
    for name in ("X", "U", "U_free", "Gamma"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-13,
                                   err_msg=name)
    # collisions did happen (else the check above is vacuous): some pool has > 1 particle
    assert bool(jnp.any(b.Gamma != 0))


def _plan_by_interval(save, dt):
    """Reference: the step plan built one save interval at a time."""
    starts, sizes, slots = [], [], []
    for i in range(len(save) - 1):
        a, b = save[i], save[i + 1]
        c = max(1, round((b - a) / dt)) if abs((b - a) / dt - round((b - a) / dt)) < 1e-9 \
            else math.ceil((b - a) / dt)
        edges = a + (b - a) * np.arange(c + 1) / c
        edges[-1] = b
        starts.append(edges[:-1])
        sizes.append(np.diff(edges))
        slots.append(np.r_[np.full(c - 1, len(save)), i + 1])
    cat = (lambda x: np.concatenate(x) if x else np.zeros(0))  # noqa: E731
    return cat(starts), cat(sizes), cat(slots)


@pytest.mark.parametrize("t_final, dt, save_at, K", [
    (3.0, 1e-3, None, 3000), (3.0, 0.07, None, 43), (1.0, 0.3, None, 4), (0.0, 0.1, None, 0),
    (1.0, 1e-5, None, 100_000), (100.0, 1e-3, None, 100_000),
    (3.0, 0.01, (0.64, 1.0, 1.5, 2.0, 3.0), 300), (2.0, 0.5, (0.0, 0.1, 0.1001, 2.0), 6),
    (1.0, 2.0, (0.25, 1.0), 2), (3.0, 2.0 ** -7, (1.0 / 3.0, 2.0, 3.0), 385)])
@pytest.mark.slow
def test_time_grid(t_final, dt, save_at, K):
    save, starts, sizes, slots = time_grid(t_final, dt, None if save_at is None
                                           else np.asarray(save_at))
    if save_at is None:  # every step saved, a shorter last step onto t_final
        expected = np.minimum(np.arange(K + 1) * dt, t_final)
        expected[-1] = t_final
    else:
        expected = np.asarray(save_at if save_at[0] == 0 else (0.0,) + save_at)
    np.testing.assert_array_equal(save, expected)
    assert len(starts) == K  # no extra steps from the rounding of long grids
    for g, r in zip((starts, sizes, slots), _plan_by_interval(save, dt), strict=True):
        np.testing.assert_array_equal(g, r)  # bitwise
    assert np.all(sizes <= dt * (1 + 1e-10)) and np.all(sizes > 0)
    np.testing.assert_array_equal(slots[slots < len(save)], np.arange(1, len(save)))
    np.testing.assert_allclose((starts + sizes)[slots < len(save)], save[1:], rtol=1e-15)


def test_trajectory_times_are_the_save_times():
    traj = jg.simulate(SCENE, FORCE, 3.0, 0.01, save_at=SAVE, outputs=("X",))
    np.testing.assert_array_equal(np.asarray(traj.t), [0.0, *SAVE])
    traj = jg.simulate(SCENE, FORCE, 0.05, 0.01, outputs=("X",))
    np.testing.assert_allclose(np.asarray(traj.t), np.arange(6) * 0.01, rtol=0, atol=1e-15)
