"""Bad input: a clear ValueError/TypeError naming the argument and the value, before tracing.

"Before tracing" is checked with a tripwire force whose function fails the test if it is
ever called: simulate calls it only while tracing the scan.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental import checkify

import jgranular as jg
from jgranular._simulate import MAX_STEPS

GOOD = dict(m=[0.5, 0.5], X0=[0.0, 1.0], U0=[1.0, -1.0])


def _tripwire(t, x, p):
    raise AssertionError("simulate traced the scan before rejecting its input")


TRIP = jg.FunctionForce(_tripwire, None, position_dependent=False)
F = jg.SwitchingForce(0.5, 1.0)


@pytest.fixture(scope="module")
def scene():
    return jg.two_blocks(10)


def _rebuilt(scene, m=None, X0=None, U0=None, rho_max=None):
    """A Scene assembled as jax.tree_util does it: __init__ (and its checks) is skipped."""
    leaves = [scene.m if m is None else m, scene.X0 if X0 is None else X0,
              scene.U0 if U0 is None else U0]
    if rho_max is not None:  # a treedef with a rho_max leaf
        leaves.append(rho_max)
        return jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(jg.Scene(**GOOD, rho_max=1.0)), leaves)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(scene), leaves)


# ---------------------------------------------------------------- the Scene itself


@pytest.mark.parametrize(
    "kwargs, exc, words",
    [
        (dict(GOOD, X0=[1.0, 0.0]), ValueError, ["X0 must be sorted", "X0[0] = 1.0"]),
        (dict(GOOD, X0=[0.0, 0.3]), ValueError, ["maximal density", "0.3 apart", "project=True"]),
        (dict(GOOD, m=[0.0, 0.5]), ValueError, ["m must be positive", "m[0] = 0.0"]),
        (dict(GOOD, m=[0.5, -1.0]), ValueError, ["m must be positive", "m[1] = -1.0"]),
        (dict(GOOD, rho_max=0.0), ValueError, ["rho_max must be positive", "0.0"]),
        (dict(GOOD, rho_max=[1.0, -2.0]), ValueError, ["rho_max must be positive", "-2.0"]),
        (dict(GOOD, rho_max=[1.0, np.nan]), ValueError, ["rho_max", "nan"]),
        (dict(GOOD, m=[np.nan, 0.5]), ValueError, ["m must be finite", "m[0] = nan"]),
        (dict(GOOD, m=[np.inf, 0.5]), ValueError, ["m must be finite", "inf"]),
        (dict(GOOD, X0=[0.0, np.inf]), ValueError, ["X0 must be finite", "X0[1] = inf"]),
        (dict(GOOD, X0=[-np.inf, 1.0]), ValueError, ["X0 must be finite", "-inf"]),
        (dict(GOOD, U0=[np.nan, 0.0]), ValueError, ["U0 must be finite", "U0[0] = nan"]),
        (dict(GOOD, U0=[0.0, np.inf]), ValueError, ["U0 must be finite", "inf"]),
        (dict(GOOD, m=[0.5]), ValueError, ["m must have the shape of X0", "(2,)", "(1,)"]),
        (dict(GOOD, U0=[1.0, 2.0, 3.0]), ValueError, ["U0 must have the shape of X0"]),
        (dict(GOOD, rho_max=[1.0, 1.0, 1.0]), ValueError, ["rho_max must be a scalar or"]),
        (dict(m=[[0.5, 0.5]], X0=[[0.0, 1.0]], U0=[[0.0, 0.0]]), ValueError, ["1-D", "(1, 2)"]),
        (dict(m=[], X0=[], U0=[]), ValueError, ["non-empty", "(0,)"]),
        (dict(GOOD, m=[True, True]), TypeError, ["Scene.m", "bool"]),
        (dict(GOOD, X0=[0j, 1.0]), TypeError, ["Scene.X0", "complex"]),
        (dict(GOOD, U0=["a", "b"]), TypeError, ["Scene.U0"]),
        (dict(m=np.ones(2, np.float32) / 2, X0=np.array([0.0, 1.0]), U0=np.zeros(2)),
         TypeError, ["mixed dtypes", "float32", "float64"]),
    ],
)
def test_scene_rejects(kwargs, exc, words):
    with pytest.raises(exc) as info:
        jg.Scene(**kwargs)
    for w in words:
        assert w in str(info.value), (w, str(info.value))


def test_scene_accepts_touching_and_inf_rho_max():
    jg.Scene(**dict(GOOD, X0=[0.0, 0.5]))  # exactly congested: spacing = m/ρ*
    s = jg.Scene(m=[1.0, 1.0], X0=[0.0, 0.0], U0=[1.0, -1.0], rho_max=np.inf)  # sticky
    traj = jg.simulate(s, jg.ZeroForce(), 1.0, 0.5, outputs=("X",))
    np.testing.assert_allclose(np.asarray(traj.X[-1]), [0.0, 0.0], atol=1e-15)


def test_project_true_resolves_overlaps():
    X0 = [0.0, 0.2, 0.3, 2.0]
    s = jg.Scene(m=np.ones(4), X0=X0, U0=np.zeros(4), project=True)  # same size as below
    np.testing.assert_allclose(np.asarray(s.X0),
                               np.asarray(jg.project(jnp.asarray(X0), jnp.ones(4))))
    assert np.all(np.diff(np.asarray(s.X0)) >= 1.0 - 1e-12)
    np.testing.assert_allclose(float(jnp.sum(s.X0)), sum(X0))  # centre of mass kept


def test_project_true_orders_an_unsorted_X0():
    # documented: the projection puts particles in index order (a sticky collision)
    s = jg.Scene(m=np.ones(4), X0=[3.0, 0.5, 5.0, 6.0], U0=np.zeros(4), project=True)
    np.testing.assert_allclose(np.asarray(s.X0), [1.25, 2.25, 5.0, 6.0])


def test_project_true_works_on_traced_inputs():
    # it was silently skipped for traced X0 before
    @jax.jit
    def build(X0):
        return jg.Scene(m=jnp.ones(2), X0=X0, U0=jnp.zeros(2), project=True).X0

    np.testing.assert_allclose(np.asarray(build(jnp.array([0.0, 0.5]))), [-0.25, 0.75])


def test_builders_reject_bad_arguments():
    with pytest.raises(ValueError, match="n must be at least 2, got 1"):
        jg.two_blocks(1)
    with pytest.raises(TypeError, match="n must be an integer"):
        jg.two_blocks(10.0)
    with pytest.raises(ValueError, match="gap must be non-negative and finite, got nan"):
        jg.two_blocks(10, gap=math.nan)
    with pytest.raises(ValueError, match="gap must be non-negative and finite, got -1"):
        jg.two_blocks(10, gap=-1.0)
    with pytest.raises(ValueError, match="lengths must be positive and finite"):
        jg.two_blocks(10, lengths=(1.0, math.inf))
    with pytest.raises(ValueError, match="maximal density"):
        jg.two_blocks(10, density=2.0)  # initial density above ρ* = 1
    with pytest.raises(ValueError, match="rho0 must have positive finite mass"):
        jg.from_density(lambda x: np.nan + 0 * x, (0.0, 1.0), 10)
    with pytest.raises(ValueError, match="support must be a finite interval"):
        jg.from_density(lambda x: 1 + 0 * x, (1.0, 0.0), 10)
    with pytest.raises(TypeError, match="rho0 must be a callable"):
        jg.from_density(1.0, (0.0, 1.0), 10)


# ---------------------------------------------------------------- forces


@pytest.mark.parametrize(
    "kwargs, exc, words",
    [
        (dict(alpha=math.nan, t_star=1.0), ValueError, ["alpha must be finite", "nan"]),
        (dict(alpha=math.inf, t_star=1.0), ValueError, ["alpha must be finite", "inf"]),
        (dict(alpha=0.5, t_star=math.nan), ValueError, ["t_star", "NaN"]),
        (dict(alpha=0.5, t_star=1.0, x_switch=math.nan), ValueError, ["x_switch", "NaN"]),
        (dict(alpha="a", t_star=1.0), TypeError, ["alpha must be a real number"]),
        (dict(alpha=True, t_star=1.0), TypeError, ["alpha must be a real number"]),
    ],
)
def test_switching_force_rejects(kwargs, exc, words):
    with pytest.raises(exc) as info:
        jg.SwitchingForce(**kwargs)
    for w in words:
        assert w in str(info.value)


def test_function_force_rejects_non_callable():
    with pytest.raises(TypeError, match="fn must be callable"):
        jg.FunctionForce(1.0)


@pytest.mark.parametrize(
    "force, exc, words",
    [
        (jax.tree_util.tree_map(lambda a: a * jnp.nan, F), ValueError,
         ["force.alpha must be finite", "nan"]),
        (jax.tree_util.tree_map(lambda a: a + jnp.inf, F), ValueError, ["force.alpha", "inf"]),
        (jg.FunctionForce(_tripwire, {"k": jnp.nan, "c": 0.0}), ValueError,
         ["force.params['k'] must be not NaN", "nan"]),
        (jg.SwitchingForce(jnp.ones(3), 1.0), ValueError,
         ["force.alpha must be a scalar", "(3,)"]),
    ],
)
def test_simulate_rejects_bad_force_leaves(scene, force, exc, words):
    with pytest.raises(exc) as info:
        jg.simulate(scene, force, 1.0, 0.1)
    for w in words:
        assert w in str(info.value), str(info.value)


def test_simulate_rejects_force_of_another_dtype():
    s32 = jg.two_blocks(10, dtype=jnp.float32)
    with pytest.raises(TypeError, match="force.alpha has dtype float64 but the scene is float32"):
        jg.simulate(s32, jg.SwitchingForce(jnp.asarray(0.5, jnp.float64), 1.0), 1.0, 0.1)
    with pytest.raises(TypeError, match="force.t_star has dtype float32 but the scene is float64"):
        jg.simulate(jg.two_blocks(10), jg.SwitchingForce(0.5, jnp.float32(1.0)), 1.0, 0.1)
    # Python floats are weakly typed and follow the scene
    traj = jg.simulate(s32, jg.SwitchingForce(0.5, 1.0), 1.0, 0.5, outputs=("X",))
    assert traj.X.dtype == jnp.float32


# ---------------------------------------------------------------- simulate's arguments


@pytest.mark.parametrize(
    "kwargs, exc, words",
    [
        (dict(dt=0.0), ValueError, ["dt must be finite and > 0, got 0.0"]),
        (dict(dt=-0.1), ValueError, ["dt must be finite and > 0, got -0.1"]),
        (dict(dt=math.nan), ValueError, ["dt must be finite and > 0, got nan"]),
        (dict(dt=math.inf), ValueError, ["dt must be finite and > 0, got inf"]),
        (dict(dt="0.1"), TypeError, ["dt must be a real number", "'0.1'"]),
        (dict(dt=None), TypeError, ["dt must be a real number", "None"]),
        (dict(dt=True), TypeError, ["dt must be a real number"]),
        (dict(dt=np.array([0.1])), TypeError, ["dt must be a scalar", "(1,)"]),
        (dict(dt=1e-300), ValueError, ["steps", f"{MAX_STEPS:.0e}", "larger dt"]),
        (dict(t_final=-1.0), ValueError, ["t_final must be finite and >= 0, got -1.0"]),
        (dict(t_final=math.nan), ValueError, ["t_final must be finite and >= 0, got nan"]),
        (dict(t_final=math.inf), ValueError, ["t_final must be finite and >= 0, got inf"]),
        (dict(t_final="3"), TypeError, ["t_final must be a real number", "'3'"]),
        (dict(save_at=[0.5, 0.2]), ValueError, ["save_at must be strictly increasing"]),
        (dict(save_at=[0.5, 0.5]), ValueError, ["save_at must be strictly increasing"]),
        (dict(save_at=[-0.1, 0.5]), ValueError, ["save_at must lie in [0, t_final = 1.0]"]),
        (dict(save_at=[0.5, 1.5]), ValueError, ["save_at must lie in [0, t_final = 1.0]", "1.5"]),
        (dict(save_at=[0.5, math.nan]), ValueError, ["save_at must be finite", "nan"]),
        (dict(save_at=[0.5, math.inf]), ValueError, ["save_at must be finite", "inf"]),
        (dict(save_at=[]), ValueError, ["save_at must be a non-empty 1-D sequence"]),
        (dict(save_at=[[0.5, 1.0]]), ValueError, ["save_at must be a non-empty 1-D sequence"]),
        (dict(save_at=["a"]), TypeError, ["save_at must be a sequence of real times", "'a'"]),
        (dict(save_at="0.5"), TypeError, ["save_at must be a sequence of times"]),
        (dict(memory="sticky"), ValueError, ["memory must be one of", "'sticky'"]),
        (dict(memory=None), ValueError, ["memory must be one of", "None"]),
        (dict(quadrature="simpson"), ValueError, ["quadrature must be one of", "'simpson'"]),
        (dict(outputs=("X", "rho")), ValueError, ["outputs must be a non-empty subset", "rho"]),
        (dict(outputs=()), ValueError, ["outputs must be a non-empty subset"]),
        (dict(validate="strict"), ValueError, ["validate must be one of", "'strict'"]),
    ],
)
def test_simulate_rejects_bad_arguments_before_tracing(scene, kwargs, exc, words):
    args = dict(t_final=1.0, dt=0.1)
    args.update(kwargs)
    t_final, dt = args.pop("t_final"), args.pop("dt")
    with pytest.raises(exc) as info:
        jg.simulate(scene, TRIP, t_final, dt, **args)
    for w in words:
        assert w in str(info.value), str(info.value)


def test_simulate_rejects_wrong_kinds_of_scene_and_force(scene):
    with pytest.raises(TypeError, match="scene must be a jgranular.Scene, got dict"):
        jg.simulate(dict(GOOD), F, 1.0, 0.1)
    with pytest.raises(TypeError, match="force must be a jgranular force .* got function"):
        jg.simulate(scene, lambda t, x: x, 1.0, 0.1)


def test_too_many_saved_values_is_a_clear_error(monkeypatch, scene):
    import jgranular._simulate as sim

    monkeypatch.setattr(sim, "MAX_SAVED", 100)
    with pytest.raises(ValueError, match="saving 11 frames of 10 particles .* pass save_at="):
        jg.simulate(scene, TRIP, 1.0, 0.1)


@pytest.mark.parametrize(
    "fields, exc, words",
    [
        (dict(m=jnp.full(5, 0.1)), ValueError, ["Scene.m must have the shape of X0 (10,)", "(5,)"]),
        (dict(U0=jnp.zeros((10, 1))), ValueError, ["Scene.U0 must have the shape of X0"]),
        (dict(m=jnp.full(10, 0.2, jnp.float32)), TypeError,
         ["mixed dtypes", "m: float32", "X0: float64"]),
        (dict(X0=jnp.arange(10)), TypeError, ["Scene.X0 must be a float array", "int"]),
        (dict(X0=jnp.zeros((1, 10))), ValueError, ["Scene.X0 must be a non-empty 1-D array"]),
        (dict(rho_max=jnp.ones(3)), ValueError, ["rho_max must be a scalar or have the shape"]),
    ],
)
def test_simulate_checks_scenes_rebuilt_by_tree_util(scene, fields, exc, words):
    bad = _rebuilt(scene, **fields)
    with pytest.raises(exc) as info:
        jg.simulate(bad, TRIP, 1.0, 0.1)
    for w in words:
        assert w in str(info.value), str(info.value)


def test_simulate_revalidates_values_of_rebuilt_scenes(scene):
    bad = jax.tree_util.tree_map(lambda a: a.at[3].set(jnp.nan), scene)
    with pytest.raises(ValueError, match=r"Scene.m must be finite; m\[3\] = nan"):
        jg.simulate(bad, TRIP, 1.0, 0.1)
    unsorted = _rebuilt(scene, X0=scene.X0[::-1])
    with pytest.raises(ValueError, match="Scene.X0 must be sorted"):
        jg.simulate(unsorted, TRIP, 1.0, 0.1)
    # validate="none" skips the value checks but not the structural ones
    jg.simulate(unsorted, jg.ZeroForce(), 0.2, 0.1, outputs=("X",), validate="none")
    with pytest.raises(TypeError, match="mixed dtypes"):
        jg.simulate(_rebuilt(scene, m=scene.m.astype(jnp.float32)), TRIP, 1.0, 0.1,
                    validate="none")


# ---------------------------------------------------------------- traced inputs: validate=


def _run_x(scene, validate):
    return jg.simulate(scene, F, 0.3, 0.1, save_at=[0.3], outputs=("X",), validate=validate).X


def test_eager_validation_lets_traced_inputs_through(scene):
    # documented: with the default, a NaN hidden behind jit is not caught (NaN comes out)
    run = jax.jit(lambda X0: _run_x(jg.Scene(scene.m, X0, scene.U0), "eager"))
    assert np.isnan(np.asarray(run(scene.X0.at[0].set(jnp.nan)))).any()


def _run_traced(X0, U0, alpha):
    s = jg.Scene(SCENE10.m, X0, U0)
    return jg.simulate(s, jg.SwitchingForce(alpha, 1.0), 0.3, 0.1, save_at=[0.3],
                       outputs=("X",), validate="checkify").X


SCENE10 = jg.two_blocks(10)
CHECKED = checkify.checkify(jax.jit(_run_traced))  # compiled once for all cases below


@pytest.mark.parametrize(
    "change, words",
    [
        (dict(X0=lambda x: x.at[2].set(jnp.nan)), ["Scene.X0 must be finite", "X0[2] = nan"]),
        (dict(U0=lambda u: u.at[1].set(jnp.inf)), ["Scene.U0 must be finite", "U0[1] = inf"]),
        (dict(X0=lambda x: x[::-1]), ["Scene.X0 must be sorted"]),
        (dict(X0=lambda x: x * 0.5), ["maximal density"]),
        (dict(alpha=lambda a: a * jnp.nan), ["force.alpha must be finite"]),
    ],
)
def test_checkify_validation_catches_traced_bad_inputs(scene, change, words):
    args = {"X0": scene.X0, "U0": scene.U0, "alpha": jnp.asarray(0.5)}
    for k, fn in change.items():
        args[k] = fn(args[k])
    err, _ = CHECKED(args["X0"], args["U0"], args["alpha"])
    msg = err.get()
    assert msg is not None
    for w in words:
        assert w in msg, msg
    with pytest.raises(Exception, match=words[0]):
        err.throw()


def test_checkify_validation_passes_good_inputs_and_vmaps(scene):
    err, X = CHECKED(scene.X0, scene.U0, jnp.asarray(0.5))
    assert err.get() is None
    ref = jg.simulate(scene, F, 0.3, 0.1, save_at=[0.3], outputs=("X",)).X
    np.testing.assert_allclose(np.asarray(X), np.asarray(ref), atol=1e-14)
    # a batch where one member is bad: under a plain vmap (no jit around it) the checks run
    # at once and raise. (checkify(vmap(...)) is refused by JAX for the batched while-loops,
    # and vmap(checkify(...)) fails inside JAX 0.10 on the PAV loop: see docs/extremes.md.)
    U0s = jnp.stack([scene.U0, scene.U0.at[4].set(jnp.nan)])
    X0s = jnp.stack([scene.X0, scene.X0])
    with pytest.raises(Exception, match=r"Scene.U0 must be finite; U0\[4\] = nan"):
        jax.vmap(_run_traced)(X0s, U0s, jnp.array([0.5, 0.5]))


def test_checkify_validation_needs_functionalizing(scene):
    with pytest.raises(ValueError, match="checkify"):
        jax.jit(lambda X0: _run_x(jg.Scene(scene.m, X0, scene.U0), "checkify"))(scene.X0)


def test_checkify_validation_on_concrete_inputs_is_eager(scene):
    bad = jax.tree_util.tree_map(lambda a: a.at[0].set(-1.0), scene)
    with pytest.raises(ValueError, match=r"Scene.m must be positive; m\[0\] = -1.0"):
        jg.simulate(bad, TRIP, 1.0, 0.1, validate="checkify")
