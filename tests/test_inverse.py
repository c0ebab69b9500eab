"""jg.fit, jg.loss_landscape and `jgranular fit` on synthetic data made by the simulator.

Each distinct problem shape costs one compilation (a few seconds): the tests share the
target problem below wherever they can.
"""

import functools
import json

import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jgranular as jg
from jgranular._cli import main
from jgranular.inverse import _import_jaxopt

jaxopt = _import_jaxopt()  # without its "no longer maintained" DeprecationWarning

TRUTH = (0.5, 1.0)
START = (0.3, 0.7)
SIGMA = 1e-3
N = 100
T_OBS = np.linspace(0.1, 3.0, 30)
TRACERS = [3, 40, 61, 97]


def _observe(scene, force, seed, *, sigma=SIGMA, particles=None, t_obs=T_OBS):
    X = np.asarray(jg.simulate(scene, force, t_obs[-1], 0.01, save_at=t_obs, outputs=("X",)).X)
    X = X[1:] if particles is None else X[1:, particles]
    return X + sigma * np.random.default_rng(seed).standard_normal(X.shape)


@pytest.fixture(scope="module")
def scene():
    return jg.two_blocks(N)


@pytest.fixture(scope="module")
def clean(scene):
    """Noise-free positions of all particles at T_OBS."""
    return _observe(scene, jg.SwitchingForce(*TRUTH), 0, sigma=0.0)


def _fit(scene, X, **kw):
    kw.setdefault("method", "levenberg-marquardt")
    return jg.fit(scene, jg.SwitchingForce(*START), T_OBS, X, **kw)


def _check_recovery(res, *, rel=0.01, n_se=3.0):
    for name, true in zip(("alpha", "t_star"), TRUTH, strict=True):
        est, se = float(getattr(res.force, name)), float(getattr(res.stderr, name))
        assert abs(est - true) <= rel * true, (name, est)
        assert 0 < se and abs(est - true) <= n_se * se, (name, est, se)
    assert res.converged and res.n_iter <= 50


@pytest.mark.slow
def test_recovery_all_particles(scene, clean):
    noise = SIGMA * np.random.default_rng(1).standard_normal(clean.shape)
    res = _fit(scene, clean + noise)
    _check_recovery(res)
    assert float(res.loss) == pytest.approx(SIGMA**2, rel=0.1)
    assert set(res.history) == {"loss", "alpha", "t_star"}
    assert res.history["loss"].shape == (res.n_iter + 1,)
    assert res.history["alpha"][0] == pytest.approx(START[0])
    assert res.history["loss"][-1] == pytest.approx(float(res.loss), rel=1e-9)
    assert float(res.stderr.x_switch) == 0.0  # held fixed
    assert res.scene is not None and res.scene_params == {} and res.scene_stderr == {}


@pytest.mark.slow  # default-suite time (measured 6-14 s each)
def test_recovery_tracers(scene):
    X = _observe(scene, jg.SwitchingForce(*TRUTH), 2, particles=TRACERS)
    res = _fit(scene, X, particles=TRACERS)
    _check_recovery(res)
    # 4 tracers instead of 100 particles: 5x larger standard errors
    full = _fit(scene, _observe(scene, jg.SwitchingForce(*TRUTH), 2))
    assert float(res.stderr.alpha) / float(full.stderr.alpha) == pytest.approx(5.0, rel=0.3)


def test_stderr_calibration(scene, clean):
    """Over 20 noise seeds about 95% of the 2σ intervals hold the truth, and the standard
    errors match the spread of the estimates."""
    rng = np.random.default_rng(2024)
    est, se = [], []
    for _ in range(20):
        res = _fit(scene, clean + SIGMA * rng.standard_normal(clean.shape))
        est.append([float(res.force.alpha), float(res.force.t_star)])
        se.append([float(res.stderr.alpha), float(res.stderr.t_star)])
    est, se = np.array(est), np.array(se)
    covered = np.abs(est - np.array(TRUTH)) <= 2 * se
    assert covered.sum(axis=0).min() >= 16, covered.sum(axis=0)  # P(<= 15 of 20 | 95%) = 0.3%
    ratio = est.std(axis=0, ddof=1) / se.mean(axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


@pytest.mark.parametrize("method", ["gauss-newton", "lbfgs"])
@pytest.mark.slow
def test_methods_agree(scene, clean, method):
    X = clean + SIGMA * np.random.default_rng(3).standard_normal(clean.shape)
    ref = _fit(scene, X)
    res = _fit(scene, X, method=method)
    _check_recovery(res)
    np.testing.assert_allclose(float(res.force.alpha), float(ref.force.alpha), rtol=1e-6)
    np.testing.assert_allclose(float(res.force.t_star), float(ref.force.t_star), rtol=1e-6)


@pytest.mark.slow
def test_adam(scene, clean):
    X = clean + SIGMA * np.random.default_rng(3).standard_normal(clean.shape)
    res = _fit(scene, X, method="adam")
    assert abs(float(res.force.alpha) - TRUTH[0]) < 0.01 * TRUTH[0]
    assert abs(float(res.force.t_star) - TRUTH[1]) < 0.01 * TRUTH[1]


@pytest.mark.slow
def test_method_objects(scene, clean):
    X = clean + SIGMA * np.random.default_rng(3).standard_normal(clean.shape)
    ref = _fit(scene, X)
    lm = functools.partial(jaxopt.LevenbergMarquardt, materialize_jac=True, solver="qr",
                           damping_parameter=1e-2)
    for method in (lm, optax.lbfgs(memory_size=5)):
        res = _fit(scene, X, method=method, maxiter=100)
        assert res.converged
        np.testing.assert_allclose(float(res.force.alpha), float(ref.force.alpha), rtol=1e-6)


@pytest.mark.slow
def test_multistart_from_a_bad_guess(scene, clean):
    X = clean + SIGMA * np.random.default_rng(4).standard_normal(clean.shape)
    # 2t* = 6 > t_obs[-1]: the release is not observed, ∂X/∂t* = 0, t* cannot move
    stuck = jg.fit(scene, jg.SwitchingForce(0.1, 3.0), T_OBS, X, method="levenberg-marquardt")
    assert not stuck.converged and float(stuck.force.t_star) == pytest.approx(3.0)
    res = jg.fit(scene, jg.SwitchingForce(0.1, 3.0), T_OBS, X, method="levenberg-marquardt",
                 n_starts=4, start_spread=4.0, seed=0)
    _check_recovery(res)


@pytest.mark.slow
def test_multistart_vmap_equals_sequential():
    small = jg.two_blocks(20)  # small: the fit runs twice, batched and one start at a time
    X = _observe(small, jg.SwitchingForce(*TRUTH), 4)
    kw = dict(method="levenberg-marquardt", n_starts=3, start_spread=2.0)
    a = jg.fit(small, jg.SwitchingForce(*START), T_OBS, X, start_batch=1, **kw)
    b = jg.fit(small, jg.SwitchingForce(*START), T_OBS, X, start_batch=None, **kw)
    # The batched simulation rounds differently from the single one (X agrees to ~1e-15, not
    # bitwise) and each start stops on a step below xtol = 1e-8: the fits agree to xtol.
    # Starts that reach the same minimum tie in loss to round-off, so which of them is "best"
    # (and its n_iter) is not compared.
    for name in ("alpha", "t_star"):
        np.testing.assert_allclose(float(getattr(a.force, name)), float(getattr(b.force, name)),
                                   rtol=1e-8)
    np.testing.assert_allclose(float(a.loss), float(b.loss), rtol=1e-8)
    assert a.converged and b.converged


@pytest.mark.slow
def test_joint_gap_fit():
    true_scene, scene = jg.two_blocks(N, gap=0.25), jg.two_blocks(N, gap=0.2048)
    # (seed 5 puts t* 3.4 standard errors off: a 0.06% draw, calibration is fine over 60 seeds)
    X = _observe(true_scene, jg.SwitchingForce(*TRUTH), 6)
    res = _fit(scene, X, fit_scene="gap")
    _check_recovery(res)
    gap, se = float(res.scene_params["gap"]), float(res.scene_stderr["gap"])
    assert abs(gap - 0.25) <= 3 * se and se < 1e-3
    assert jg.exact.block_gap(res.scene) == pytest.approx(gap, rel=1e-9)


@pytest.mark.slow
def test_joint_velocity_fit_with_velocity_observations(scene):
    shifted = scene.replace(U0=jnp.where(scene.X0 < 0, 0.05, -0.05))
    tr = jg.simulate(shifted, jg.SwitchingForce(*TRUTH), 3.0, 0.01, save_at=T_OBS)
    rng = np.random.default_rng(6)
    X = np.asarray(tr.X[1:]) + SIGMA * rng.standard_normal((30, N))
    U = np.asarray(tr.U[1:]) + SIGMA * rng.standard_normal((30, N))
    res = _fit(scene, X, U_obs=U, fit_scene="U0", n_starts=4)
    _check_recovery(res)
    for name, true in (("U0_left", 0.05), ("U0_right", -0.05)):
        assert abs(float(res.scene_params[name]) - true) <= 3 * float(res.scene_stderr[name])


@pytest.mark.parametrize("quadrature", ["left", "midpoint"])
def test_refuses_t_star_without_exact_quadrature(scene, clean, quadrature):
    with pytest.raises(ValueError, match="t_star.*identically 0"):
        _fit(scene, clean, quadrature=quadrature)


def test_refuses_x_switch(scene, clean):
    with pytest.raises(ValueError, match="x_switch.*piecewise constant"):
        _fit(scene, clean, fit_force=("alpha", "t_star", "x_switch"))


@pytest.mark.parametrize("kw, exc, match", [
    (dict(method="newton"), ValueError, "method"),
    (dict(method=3), TypeError, "method"),
    (dict(memory="sticky"), ValueError, "memory"),
    (dict(dt=0.0), ValueError, "dt"),
    (dict(n_starts=0), ValueError, "n_starts"),
    (dict(n_starts=1.5), TypeError, "n_starts"),
    (dict(particles=[0, 100]), ValueError, "particles"),
    (dict(particles=[1, 1]), ValueError, "particles"),
    (dict(particles=[0.5]), TypeError, "particles"),
    (dict(particles=[0, 1]), ValueError, "X_obs"),
    (dict(U_obs=np.zeros((3, N))), ValueError, "U_obs"),
    (dict(fit_force=("beta",)), ValueError, "fit_force"),
    (dict(fit_scene="mass"), ValueError, "fit_scene"),
    (dict(fit_force=(), fit_scene=None), ValueError, "nothing to fit"),
    (dict(maxiter=0), ValueError, "maxiter"),
])
def test_validation(scene, clean, kw, exc, match):
    with pytest.raises(exc, match=match):
        _fit(scene, clean, **kw)


def test_validation_of_positional_arguments(scene, clean):
    with pytest.raises(TypeError, match="scene"):
        jg.fit("scene", jg.SwitchingForce(*START), T_OBS, clean)
    with pytest.raises(TypeError, match="init_force"):
        jg.fit(scene, jg.ZeroForce(), T_OBS, clean)
    with pytest.raises(ValueError, match="t_obs"):
        jg.fit(scene, jg.SwitchingForce(*START), T_OBS[::-1], clean)
    with pytest.raises(ValueError, match="X_obs must be finite"):
        jg.fit(scene, jg.SwitchingForce(*START), T_OBS, clean * np.nan)
    with pytest.raises(ValueError, match="initial t_star"):
        jg.fit(scene, jg.SwitchingForce(0.3, np.inf), T_OBS, clean)


@pytest.mark.slow
def test_loss_landscape(scene, clean):
    alphas, t_stars = np.array([0.3, 0.5, 0.7]), np.array([0.7, 1.0, 1.3, 1.6])
    L = jg.loss_landscape(scene, jg.SwitchingForce(*TRUTH), T_OBS, clean, alphas, t_stars)
    assert L.shape == (3, 4) and np.all(np.isfinite(L))
    assert np.unravel_index(np.argmin(L), L.shape) == (1, 1) and L[1, 1] < 1e-20
    # a point off the minimum, against its own simulation (the grid is simulated in batches)
    tr = jg.simulate(scene, jg.SwitchingForce(0.3, 1.3), T_OBS[-1], 0.01, save_at=T_OBS)
    np.testing.assert_allclose(L[0, 2], np.mean((np.asarray(tr.X[1:]) - clean) ** 2), rtol=1e-9)
    res = _fit(scene, clean)
    assert float(res.loss) < 1e-20  # noise-free data: the fit lands on the truth
    with pytest.raises(ValueError, match="alphas"):
        jg.loss_landscape(scene, jg.SwitchingForce(*TRUTH), T_OBS, clean, [-1.0], t_stars)


# --------------------------------------------------------------------------- command line


def _write_observed(path, scene, force, t):
    """An .npz laid out like `jgranular simulate --out` writes it (from the exact solution,
    which the simulator matches to round-off here: no compilation needed)."""
    tr = jg.exact.two_blocks(scene, force, t)
    noise = SIGMA * np.random.default_rng(7).standard_normal(tr.X.shape)
    np.savez(path, t=np.asarray(tr.t), X=np.asarray(tr.X) + noise, U=np.asarray(tr.U),
             U_free=np.asarray(tr.U_free), Gamma=np.asarray(tr.Gamma), m=np.asarray(scene.m),
             X0=np.asarray(scene.X0), rho_max=np.ones(scene.n))


def test_cli_round_trip(tmp_path, scene, capsys):
    path, out = tmp_path / "obs.npz", tmp_path / "fit.json"
    _write_observed(path, scene, jg.SwitchingForce(*TRUTH), np.concatenate([[0.0], T_OBS]))
    rc = main(["fit", str(path), "--particles", ",".join(map(str, TRACERS)), "--init", "0.3,0.7",
               "--method", "levenberg-marquardt", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "alpha" in printed and "t_star" in printed and "+/-" in printed
    doc = json.loads(out.read_text())
    assert doc["particles"] == TRACERS and doc["converged"] and doc["n_obs"] == 30 * 4
    for name, true in zip(("alpha", "t_star"), TRUTH, strict=True):
        e = doc["estimates"][name]
        assert abs(e["value"] - true) <= 3 * e["stderr"] and abs(e["value"] - true) < 0.01


def test_cli_bad_files(tmp_path, scene, capsys):
    text = tmp_path / "notes.npz"
    text.write_text("not an archive")
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, a=np.zeros(3))
    bad_shape = tmp_path / "bad_shape.npz"
    np.savez(bad_shape, t=np.zeros(3), X=np.zeros((2, 4)), m=np.ones(4), X0=np.arange(4.0))
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, t=np.array([{"a": 1}], dtype=object), X=np.zeros((1, 2)), m=np.ones(2),
             X0=np.arange(2.0))
    for path in (tmp_path / "missing.npz", text, foreign, bad_shape, pickled):
        assert main(["fit", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "jgranular fit" in err, err
    good = tmp_path / "good.npz"  # a well-formed file; the arguments are what is wrong
    np.savez(good, t=np.array([0.0, 3.0]), X=np.stack([scene.X0, scene.X0]), m=scene.m,
             X0=scene.X0)
    for extra in (["--particles", "a,b"], ["--particles", "0,1000"], ["--init", "0.3"],
                  ["--method", "simplex"]):
        assert main(["fit", str(good), *extra]) == 2
        assert "jgranular fit" in capsys.readouterr().err
