"""jg.fit_model, the observation pytrees (Positions, Velocities, Density/W2) and
jg.compare_memory, on synthetic data from finer runs of the simulator.

The long fits (each a compilation of a few seconds and a few seconds of solving on the
shared 2-core box) are marked slow; the default run keeps the quantile arithmetic against a
numerical reference, the eager checks (with a check that nothing was compiled), the delta
method, a FunctionForce coverage test and the memory-model attribution.
"""

import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jgranular as jg
from jgranular._cli import main
from jgranular._io import load_density_npz, save_density_npz

SIGMA = 1e-3


def _trap(t, x, p):
    return -p["k"] * (x - p["c"])


def _coarsen(fine, factor):
    """A scene of len(fine) / factor particles, each the mass and centre of mass of `factor`
    consecutive fine ones: the same initial mass distribution, at the coarse labels."""
    n = fine.n // factor
    m = np.asarray(fine.m).reshape(n, factor)
    X0 = (np.asarray(fine.X0).reshape(n, factor) * m).sum(1) / m.sum(1)
    U0 = (np.asarray(fine.U0).reshape(n, factor) * m).sum(1) / m.sum(1)
    rho = None if fine.rho_max is None else np.asarray(fine.rho_max)
    if rho is not None and rho.ndim:
        rho = rho.reshape(n, factor).mean(1)
    return jg.Scene(m.sum(1), X0, U0, rho)


def _histograms(X, m, edges):
    return np.stack([np.histogram(x, edges, weights=m)[0] / np.diff(edges) for x in X])


# --------------------------------------------------------------------------- W2 arithmetic


def _quantile_function(edges, rho):
    """Q(s) of a histogram from its definition: the labels (C_b, C_{b+1}] of a bin with mass
    map linearly onto it; an empty bin has no labels. Numpy, vectorised over s."""
    p = rho * np.diff(edges)
    C = np.concatenate([[0.0], np.cumsum(p)])
    C = C / C[-1]

    def Q(s):
        s = np.asarray(s, float)
        out = np.full(s.shape, np.nan)
        for b in np.flatnonzero(p > 0):
            inside = (s >= C[b]) & (s <= C[b + 1])
            out[inside] = edges[b] + (s[inside] - C[b]) / (C[b + 1] - C[b]) * (edges[b + 1]
                                                                               - edges[b])
        return out

    return Q, C


def _integrate_pieces(f, a, b, knots):
    """∫_a^b f for f polynomial of degree <= 3 between the knots: 2-point Gauss–Legendre on
    each piece (exact), evaluated inside the pieces (away from the jumps of Q)."""
    cuts = np.concatenate([[a], knots[(knots > a) & (knots < b)], [b]])
    lo, hi = cuts[:-1], cuts[1:]
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    g = half / np.sqrt(3.0)
    return float(np.sum(half * (f(mid - g) + f(mid + g))))


def _quantile_means_reference(edges, rho, m):
    """The mean of Q over each particle's labels, piece by piece."""
    Q, C = _quantile_function(edges, rho)
    S = np.concatenate([[0.0], np.cumsum(m)])
    S = S / S[-1]
    return np.array([_integrate_pieces(Q, a, b, C) / (b - a)
                     for a, b in zip(S[:-1], S[1:], strict=True)])


def test_quantile_means_against_brute_force():
    rng = np.random.default_rng(0)
    edges = np.cumsum(rng.uniform(0.5, 1.5, 13)) - 5.0
    rho = rng.uniform(0.0, 2.0, 12)
    rho[[0, 1, 5, 6, 11]] = 0.0  # empty tails and an empty run inside
    m = rng.uniform(0.5, 1.5, 40)
    d = jg.Density(edges, rho[None], mass_rtol=0.9)
    got = np.asarray(d.quantile_means(jnp.asarray(m)))[0]
    ref = _quantile_means_reference(edges, rho, m)
    # round-off of the differences of the antiderivative: ~1e-15 relative, times n
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    # the W2 decomposition: Σ w (X − Q̄)² + ∫ (Q − Q̄)² = ∫ (X(s) − Q(s))² for any X
    Q, C = _quantile_function(edges, rho)
    X = np.sort(rng.normal(0.0, 2.0, m.size))
    S = np.concatenate([[0.0], np.cumsum(m)])
    S = S / S[-1]
    direct = within = 0.0
    for i, (a, b) in enumerate(zip(S[:-1], S[1:], strict=True)):
        direct += _integrate_pieces(lambda s, i=i: (X[i] - Q(s)) ** 2, a, b, C)
        within += _integrate_pieces(lambda s, i=i: (Q(s) - got[i]) ** 2, a, b, C)
    w = m / m.sum()
    assert np.sum(w * (X - got) ** 2) + within == pytest.approx(direct, rel=1e-10)


def test_density_residuals_are_w2():
    """Mean square of the residuals (σ = 1) = W2² less the model-independent constant."""
    edges = np.linspace(-1.0, 1.0, 9)
    rho = np.array([[0.0, 0.5, 1.0, 2.0, 0.0, 1.0, 0.5, 0.0]])
    rho = rho / (rho @ np.diff(edges)) * 2.0  # total mass 2
    m = jnp.full(16, 2.0 / 16)
    X = jnp.linspace(-0.8, 0.9, 16)[None]
    d = jg.Density(edges, rho)
    r = np.asarray(d.residuals({"X": X}, m))
    ref = _quantile_means_reference(edges, rho[0], np.asarray(m))
    assert np.mean(r**2) == pytest.approx(np.mean((np.asarray(X[0]) - ref) ** 2), rel=1e-8)


# --------------------------------------------------------------------------- eager checks


@pytest.mark.parametrize("edges, rho, match", [
    ([0.0, 1.0, 0.5], [[1.0, 1.0]], "edges must be strictly increasing"),
    ([0.0, np.inf, 2.0], [[1.0, 1.0]], "edges must be finite"),
    ([0.0, 1.0, 2.0], [[1.0, 1.0, 1.0]], "one column per bin"),
    ([[0.0, 1.0]], [[1.0]], "edges must be 1-D"),
    ([0.0, 1.0, 2.0], [[1.0, -1.0]], "rho must be >= 0"),
    ([0.0, 1.0, 2.0], [[1.0, 1.0], [0.0, 0.0]], r"empty frames .* rows \[1\]"),
    ([0.0, 1.0, 2.0], [[1.0, np.nan]], "rho must be finite"),
])
def test_density_construction_errors(edges, rho, match):
    with pytest.raises(ValueError, match=match):
        jg.Density(edges, rho)


def test_observation_construction_errors():
    with pytest.raises(ValueError, match="Positions.sigma"):
        jg.Positions(np.zeros((2, 3)), sigma=0.0)
    with pytest.raises(ValueError, match="Positions.X must be 2-D"):
        jg.Positions(np.zeros(3))
    with pytest.raises(ValueError, match="particles names 2"):
        jg.Velocities(np.zeros((2, 3)), particles=[0, 1])
    with pytest.raises(TypeError, match="Density.sigma"):
        jg.Density([0.0, 1.0], [[1.0]], sigma="big")


class _CompileEvents:
    """Collects the names of JAX's compilation events while active."""

    def __enter__(self):
        self.events = []
        self._cb = lambda event, *a, **k: self.events.append(event)
        jax.monitoring.register_event_duration_secs_listener(self._cb)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._cb)

    @property
    def compiled(self):
        return [e for e in self.events if "compile" in e or "trace" in e]


def test_bad_observations_are_named_before_any_compilation():
    scene = jg.two_blocks(10)
    force = jg.FunctionForce(_trap, {"k": 1.0, "c": 0.0})

    def model(p):
        return scene, jg.FunctionForce(_trap, p)

    t = np.array([0.5, 1.0])
    edges = np.linspace(-2.0, 2.0, 11)
    good = jg.Density(edges, np.full((2, 10), float(scene.mass) / 4.0))
    heavy = jg.Density(edges, np.full((2, 10), float(scene.mass)))  # 4x the scene's mass
    cases = [
        (jg.Positions(np.zeros((2, 10))), dict(t_obs=[0.5]), ValueError, "has 2 rows"),
        (heavy, {}, ValueError, r"observations\[0\].*mass.*mass_rtol"),
        (jg.Positions(np.zeros((2, 3)), particles=[0, 1, 10]), {}, ValueError,
         r"particles must be indices in \[0, 10\)"),
        (jg.Positions(np.zeros((2, 3))), {}, ValueError, "one column per particle"),
        ([good, np.zeros((2, 10))], {}, TypeError, r"observations\[1\] must be"),
        (good, dict(params0={"k": 1.0, "c": np.nan}), ValueError, r"params0\['c'\]"),
        (good, dict(positive={"k": True}), ValueError, "positive"),
        (good, dict(params0={"k": -1.0, "c": 0.0}, positive={"k": True, "c": False}),
         ValueError, "marked positive"),
        (good, dict(memory="sticky"), ValueError, "memory"),
        (good, dict(method="simplex"), ValueError, "method"),
    ]
    assert force is not None
    with _CompileEvents() as ev:
        for obs, kw, exc, match in cases:
            kw = {"params0": {"k": 1.0, "c": 0.0}, "t_obs": t} | kw
            with pytest.raises(exc, match=match):
                jg.fit_model(model, kw.pop("params0"), kw.pop("t_obs"), obs, **kw)
    assert ev.compiled == [], ev.compiled


# --------------------------------------------------------------------------- standard errors


@pytest.fixture(scope="module")
def trap_positions():
    """A trap (k, c) seen through all positions of 30 particles, and the model."""
    scene = jg.from_density(lambda x: 0.3 + 0 * x, (-1.0, 1.0), 30)
    t = np.linspace(0.2, 2.0, 10)

    def model(p):
        return scene, jg.FunctionForce(_trap, p)

    clean = np.asarray(jg.simulate(*model({"k": 1.5, "c": 0.3}), 2.0, 0.01, save_at=t,
                                   outputs="X").X[1:])
    return model, t, clean


@pytest.mark.slow
def test_delta_method_and_pytree_layout(trap_positions):
    """The same estimate fitted with k free and with k log-parametrised: the delta-method
    standard errors agree with the plain ones (J_θ = J_φ·φ at the same point)."""
    model, t, clean = trap_positions
    X = clean + SIGMA * np.random.default_rng(0).standard_normal(clean.shape)
    obs = jg.Positions(X, sigma=SIGMA)
    kw = dict(method="levenberg-marquardt")
    a = jg.fit_model(model, {"k": 1.0, "c": 0.0}, t, obs, **kw)
    b = jg.fit_model(model, {"k": 1.0, "c": 0.0}, t, obs, positive={"k": True, "c": False},
                     **kw)
    assert set(a.params) == set(a.stderr) == {"k", "c"}
    assert a.converged and b.converged
    for name in ("k", "c"):
        np.testing.assert_allclose(float(b.params[name]), float(a.params[name]), rtol=1e-7)
        np.testing.assert_allclose(float(b.stderr[name]), float(a.stderr[name]), rtol=1e-5)
    # the covariance against an independent σ̂²(JᵀJ)⁻¹ from jax.jacfwd of the residuals
    def resid(v):
        sim = jg.simulate(*model({"c": v[0], "k": v[1]}), 2.0, 0.01, save_at=t, outputs="X")
        return (sim.X[1:] - X).ravel()
    v = jnp.array([a.params["c"], a.params["k"]])  # ravel_pytree order: sorted keys
    J, r = np.asarray(jax.jacfwd(resid)(v)), np.asarray(resid(v))
    cov = np.sum(r**2) / (r.size - 2) * np.linalg.inv(J.T @ J)
    np.testing.assert_allclose(a.covariance, cov, rtol=1e-6)
    assert a.n_obs == X.size and a.chi2 == pytest.approx(np.sum(r**2) / SIGMA**2, rel=1e-9)
    assert a.history["params"]["k"].shape == (a.n_iter + 1,)
    assert a.history["loss"][-1] == pytest.approx(float(a.loss), rel=1e-9)


def test_stderr_coverage_function_force(trap_positions):
    """20 noise seeds: about 95 % of the 2-stderr intervals of (k, c) hold the truth; one
    compilation serves all the fits (same model, data as arguments)."""
    model, t, clean = trap_positions
    rng = np.random.default_rng(2024)
    est, se = [], []
    for _ in range(20):
        obs = jg.Positions(clean + SIGMA * rng.standard_normal(clean.shape), sigma=SIGMA)
        res = jg.fit_model(model, {"k": 1.0, "c": 0.0}, t, obs, method="levenberg-marquardt",
                           positive={"k": True, "c": False})
        assert res.converged
        est.append([float(res.params["k"]), float(res.params["c"])])
        se.append([float(res.stderr["k"]), float(res.stderr["c"])])
    est, se = np.array(est), np.array(se)
    covered = np.abs(est - np.array([1.5, 0.3])) <= 2 * se
    assert covered.sum(axis=0).min() >= 16, covered.sum(axis=0)  # P(<= 15 of 20 | 95%) = 0.3%
    ratio = est.std(axis=0, ddof=1) / se.mean(axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


def test_levenberg_marquardt_matches_jaxopt(trap_positions):
    """fit_model's Levenberg–Marquardt (one residual+Jacobian pass in the program) against
    ``jaxopt.LevenbergMarquardt`` itself, the independent reference of the same algorithm:
    the same iterates, from a start where the first six trial steps are rejected (the loss
    stays at 1.55e5 while the damping grows) before it converges. Measured: loss histories
    agree to 1e-12 relative, estimates to 1e-15."""
    model, t, clean = trap_positions
    obs = jg.Positions(clean + SIGMA * np.random.default_rng(0).standard_normal(clean.shape),
                       sigma=SIGMA)
    jaxopt = jg._fit._import_jaxopt()
    kw = dict(positive={"k": True, "c": False})
    ours = jg.fit_model(model, {"k": 0.05, "c": 1.0}, t, obs, method="levenberg-marquardt",
                        **kw)
    ref = jg.fit_model(model, {"k": 0.05, "c": 1.0}, t, obs, **kw,
                       method=partial(jaxopt.LevenbergMarquardt, materialize_jac=True,
                                      solver="cholesky"))
    assert ours.converged and ref.converged and ours.n_iter == ref.n_iter
    loss = ref.history["loss"]
    assert np.sum(loss[1:] == loss[0]) >= 3  # rejected steps: θ (and the loss) kept
    np.testing.assert_allclose(ours.history["loss"], loss, rtol=1e-10)
    for name in ("k", "c"):
        np.testing.assert_allclose(np.asarray(ours.history["params"][name]),
                                   np.asarray(ref.history["params"][name]), rtol=1e-10)
        np.testing.assert_allclose(float(ours.params[name]), float(ref.params[name]),
                                   rtol=1e-12)
        np.testing.assert_allclose(float(ours.stderr[name]), float(ref.stderr[name]),
                                   rtol=1e-10)
    assert float(ours.params["k"]) == pytest.approx(1.5, rel=0.01)


# --------------------------------------------------------------------------- memory model


@pytest.mark.slow
def test_compare_memory_attributes_unequal_blocks():
    """Data made by each memory model on unequal blocks are attributed to it (σ = 1e-3):
    3/3 with 'none' (no memory)."""
    scene = jg.two_blocks(40, lengths=(1.0, 0.5))
    t = np.linspace(0.2, 4.0, 20)

    def model(p):
        return scene, jg.SwitchingForce(p["alpha"], p["t_star"])

    memories = ("adhesion", "lagrangian", "none")
    rng = np.random.default_rng(5)
    for truth in memories:
        X = np.asarray(jg.simulate(*model({"alpha": 0.5, "t_star": 1.0}), 4.0, 0.01, save_at=t,
                                   memory=truth, outputs="X").X[1:])
        obs = jg.Positions(X + SIGMA * rng.standard_normal(X.shape), sigma=SIGMA)
        cmp = jg.compare_memory(model, {"alpha": 0.4, "t_star": 0.9}, t, obs,
                                memories=memories, positive=True,
                                method="levenberg-marquardt")
        assert cmp.memories[cmp.best] == truth, cmp.table()
        others = [i for i in range(len(memories)) if i != cmp.best]
        assert np.all(cmp.aic[others] - cmp.aic[cmp.best] > 10), cmp.table()
        fit = cmp.fits[cmp.best]
        assert abs(float(fit.params["alpha"]) - 0.5) < 3 * float(fit.stderr["alpha"]) + 1e-12
        assert "dAIC" in cmp.table()


# --------------------------------------------------------------------------- targets (slow)


@pytest.mark.slow
def test_trap_from_density_histograms():
    """Trap (k, c) from 6 histograms of 100 bins (empty tails: 34–69 per frame) of a run
    with 10x the particles and dt/10, fitted at dt = 0.01: k within 1 %, c within 1e-3."""
    truth = {"k": 1.5, "c": 0.3}
    T = np.linspace(0.15, 0.9, 6)
    edges = np.linspace(-1.5, 1.5, 101)
    fine = jg.from_density(lambda x: 0.4 + 0 * x, (-1.0, 1.0), 2000)
    scene = _coarsen(fine, 10)
    X = np.asarray(jg.simulate(fine, jg.FunctionForce(_trap, truth), T[-1], 1e-3, save_at=T,
                               outputs="X").X[1:])
    rho = _histograms(X, np.asarray(fine.m), edges)
    assert np.all((rho == 0).sum(axis=1) >= 30)

    def model(p):
        return scene, jg.FunctionForce(_trap, p)

    res = jg.fit_model(model, {"k": 1.0, "c": 0.0}, T, jg.Density(edges, rho, sigma=SIGMA),
                       positive={"k": True, "c": False}, method="levenberg-marquardt")
    assert res.converged
    assert abs(float(res.params["k"]) - 1.5) < 0.01 * 1.5
    assert abs(float(res.params["c"]) - 0.3) < 1e-3


@pytest.mark.slow
def test_rho_max_field_from_densities():
    """ρ*(x) = r0 + r1 x + r2 x² (a label field) from densities of the congested block that a
    compressing force makes (its profile is ρ*), data from a 10x finer run."""
    truth = np.array([0.8, 0.2, 0.3])
    T = np.array([2.0, 2.5, 3.0, 3.5])
    edges = np.linspace(-1.0, 1.0, 101)

    def field(r, x):
        return r[0] + r[1] * x + r[2] * x**2

    fine = jg.from_density(lambda x: 0.3 + 0 * x, (-1.0, 1.0), 1000,
                           rho_max=lambda x: field(truth, x))
    force = jg.SwitchingForce(1.0, np.inf)
    X = np.asarray(jg.simulate(fine, force, T[-1], 1e-3, save_at=T, outputs="X").X[1:])
    rho = _histograms(X, np.asarray(fine.m), edges)
    base = _coarsen(fine, 10)

    def model(r):
        return base.replace(rho_max=field(r, base.X0)), force

    res = jg.fit_model(model, jnp.array([1.0, 0.0, 0.0]), T, jg.Density(edges, rho, sigma=SIGMA),
                       method="levenberg-marquardt")
    assert res.converged
    np.testing.assert_allclose(np.asarray(res.params), truth, atol=0.02)


@pytest.mark.slow
def test_initial_velocity_profile_from_densities():
    """U0(x) = u0 + u1 x + u2 x² from 4 density frames of free flight (no labels seen)."""
    truth = np.array([0.1, -0.3, 0.2])
    T = np.array([0.5, 1.0, 1.5, 2.0])
    edges = np.linspace(-1.5, 1.5, 101)

    def profile(u, x):
        return u[0] + u[1] * x + u[2] * x**2

    fine = jg.from_density(lambda x: 0.3 + 0 * x, (-1.0, 1.0), 1000,
                           u0=lambda x: profile(truth, x))
    X = np.asarray(jg.simulate(fine, jg.ZeroForce(), T[-1], 1e-3, save_at=T, outputs="X").X[1:])
    rho = _histograms(X, np.asarray(fine.m), edges)
    base = _coarsen(fine, 10)

    def model(u):
        return base.replace(U0=profile(u, base.X0)), jg.ZeroForce()

    res = jg.fit_model(model, jnp.zeros(3), T, jg.Density(edges, rho, sigma=SIGMA),
                       method="levenberg-marquardt")
    assert res.converged
    np.testing.assert_allclose(np.asarray(res.params), truth, atol=0.01)


def _legendre_force(t, x, a):
    """Σ_j a_j P_j(x), by the three-term recurrence."""
    p0, p1 = jnp.ones_like(x), x
    f = a[0] * p0 + a[1] * p1
    for k in range(1, a.shape[0] - 1):
        p0, p1 = p1, ((2 * k + 1) * x * p1 - k * p0) / (k + 1)
        f = f + a[k + 1] * p1
    return f


@pytest.mark.slow
def test_function_force_with_ten_parameters():
    """f(x) = Σ_{j<10} a_j P_j(x) (Legendre) from all positions of 60 particles, σ = 1e-3:
    every coefficient within 4 standard errors of the truth."""
    truth = 0.05 * np.array([1.0, -2.0, 0.5, 1.0, -0.5, 0.3, -0.2, 0.2, 0.1, -0.1])
    scene = jg.from_density(lambda x: 0.2 + 0 * x, (-1.0, 1.0), 60)
    t = np.linspace(0.2, 2.0, 10)

    def model(a):
        return scene, jg.FunctionForce(_legendre_force, a, position_dependent=True)

    X = np.asarray(jg.simulate(*model(jnp.asarray(truth)), 2.0, 1e-3, save_at=t,
                               outputs="X").X[1:])
    X = X + SIGMA * np.random.default_rng(3).standard_normal(X.shape)
    res = jg.fit_model(model, jnp.zeros(10), t, jg.Positions(X, sigma=SIGMA),
                       method="levenberg-marquardt")
    assert res.converged and np.asarray(res.stderr).shape == (10,)
    z = np.abs(np.asarray(res.params) - truth) / np.asarray(res.stderr)
    assert np.all(z < 4), z


@pytest.mark.slow
def test_switching_force_from_tracers_of_a_finer_run():
    """α, t* within 1 % and within 3 stderr from 20 tracers of the paper's equal blocks
    simulated at dt = 1e-3, fitted at dt = 0.01.

    (On unequal blocks, lengths 1 and 0.6, the same fit is still within 1 % but 4.8 stderr
    off in α: the contact inside a step of 0.01 is a first-order model error. On equal
    blocks the "exact" quadrature makes the scheme exact for any dt.)"""
    scene = jg.two_blocks(100)
    t = np.linspace(0.1, 4.0, 30)
    tracers = np.linspace(0, 99, 20).astype(int)
    X = np.asarray(jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), 4.0, 1e-3, save_at=t,
                               outputs="X").X[1:, tracers])
    X = X + SIGMA * np.random.default_rng(8).standard_normal(X.shape)

    def model(p):
        return scene, jg.SwitchingForce(p["alpha"], p["t_star"])

    res = jg.fit_model(model, {"alpha": 0.3, "t_star": 0.7}, t,
                       jg.Positions(X, particles=tracers, sigma=SIGMA), positive=True,
                       method="levenberg-marquardt")
    assert res.converged
    for name, true in (("alpha", 0.5), ("t_star", 1.0)):
        est, se = float(res.params[name]), float(res.stderr[name])
        assert abs(est - true) < 0.01 * true and abs(est - true) < 3 * se, (name, est, se)


# --------------------------------------------------------------------------- lubrication ε

EPS_TRUE, LUB_MASS, LUB_G = 0.01, 0.1, 0.1


def _lubricated_column(n=3):
    """n particles of mass 0.1 (width 0.1 at ρ* = 1) at rest above a floor, gaps 0.2 to the
    floor and 0.1 between them, falling under gravity g = 0.1 against ε q̇/q."""
    X0 = 0.5 * LUB_MASS + 0.2 + np.arange(n) * (LUB_MASS + 0.1)
    return jg.Scene(np.full(n, LUB_MASS), X0, np.zeros(n), walls=(0.0, None))


def test_lubrication_eps_from_gaps_to_a_wall():
    """ε of ``jg.Lubrication`` from the positions of three particles falling onto a floor
    (12 times in [0.25, 2.5], σ = 1e-3), simulated at dt = 1e-3 and fitted at dt = 0.01.

    ε/m = 0.1 against g = 0.1: without lubrication the bottom particle would reach the
    floor at t = 2; with it the floor gap shrinks from 0.2 to 7e-3 at t = 2.5 (and the gaps
    between the particles from 0.1 to 0.03), so ε is seen through how the fall slows down:
    a 1 % change of ε moves the particles by up to 3e-4 (0.3 σ). Measured: ε −1.07 %
    (−1.26 stderr); the same fit to noise-free data is −0.81 % off, the first-order model
    error of the coarse run (implicit Euler in G; −0.42 % at dt = 0.005); over 20 noise
    seeds the error is −2.8 % … +0.6 %, z = (ε̂ − ε)/stderr −3.0 … +0.5 (mean −1.3, sd 1.0).

    The Jacobian the fit used (jax.jacfwd through the lubrication step's implicit function)
    against central differences of the simulation in log ε: the standard error (∝ 1/|J|)
    and the stationarity of the estimate (J_fd·r = 0, to the fit's xtol) hold to 1e-6
    relative (measured 2.5e-8 and 2e-8 at h = 1e-3; 1e-6 at h = 1e-2, the O(h²)
    truncation; below h ~ 1e-4 the Newton tolerance √eps/100 of each step shows)."""
    scene = _lubricated_column()
    t = np.linspace(0.25, 2.5, 12)

    def model(p):
        return scene, jg.gravity(LUB_G), jg.Lubrication(p["eps"])

    def positions(eps, dt):
        return np.asarray(jg.simulate(scene, jg.gravity(LUB_G), 2.5, dt, save_at=t,
                                      memory=jg.Lubrication(eps), outputs="X").X[1:])

    fine = positions(EPS_TRUE, 1e-3)
    gaps = fine[:, 0] - 0.5 * LUB_MASS
    assert gaps[0] > 0.19 and gaps[-1] < 0.05 * gaps[0]  # the floor gap shrinks by > 20
    X = fine + SIGMA * np.random.default_rng(0).standard_normal(fine.shape)
    res = jg.fit_model(model, {"eps": 0.5 * EPS_TRUE}, t, jg.Positions(X, sigma=SIGMA),
                       dt=0.01, positive={"eps": True}, method="levenberg-marquardt")
    est, se = float(res.params["eps"]), float(res.stderr["eps"])
    assert res.converged
    assert abs(est - EPS_TRUE) < 0.05 * EPS_TRUE, est
    assert abs(est - EPS_TRUE) < 3 * se, (est, se)
    assert se < 0.02 * EPS_TRUE  # the data constrain ε to better than 2 %

    # the Jacobian, by central differences in θ = log ε at the estimate
    h = 1e-3
    J_fd = (positions(est * np.exp(h), 0.01) - positions(est * np.exp(-h), 0.01)) / (2 * h)
    r = positions(est, 0.01) - X
    assert res.chi2 == pytest.approx(np.sum(r**2) / SIGMA**2, rel=1e-9)
    se_fd = est * np.sqrt(np.sum(r**2) / (r.size - 1) / np.sum(J_fd**2))
    assert se == pytest.approx(se_fd, rel=1e-6)
    assert abs(np.sum(J_fd * r)) < 1e-6 * np.linalg.norm(J_fd) * np.linalg.norm(r)


# --------------------------------------------------------------------------- command line


def _density_file(path, scene, t, edges, sigma=SIGMA):
    X = np.asarray(jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), float(t[-1]), 0.01,
                               save_at=t, outputs="X").X[1:])
    rho = _histograms(X, np.asarray(scene.m), edges)
    save_density_npz(path, t, edges, rho, scene, sigma=sigma)


@pytest.mark.slow
def test_cli_fit_from_a_density_file(tmp_path, capsys):
    scene = jg.two_blocks(200, lengths=(1.0, 0.5))
    path, out = tmp_path / "density.npz", tmp_path / "fit.json"
    _density_file(path, scene, np.linspace(0.25, 3.0, 12), np.linspace(-1.5, 1.5, 121))
    rc = main(["fit", str(path), "--init", "0.3,0.7", "--method", "levenberg-marquardt",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert "alpha" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["observations"] == "density" and doc["converged"] and doc["n_obs"] == 12 * 200
    for name, true in (("alpha", 0.5), ("t_star", 1.0)):
        assert abs(doc["estimates"][name]["value"] - true) < 0.01 * true, doc["estimates"]


def test_cli_density_file_errors(tmp_path, capsys):
    scene = jg.two_blocks(10)
    edges = np.linspace(-1.5, 1.5, 7)
    rho = np.full((2, 6), float(scene.mass) / 3.0)
    good = tmp_path / "good.npz"
    save_density_npz(good, [0.5, 1.0], edges, rho, scene)
    bad_edges = tmp_path / "bad_edges.npz"
    np.savez(bad_edges, t=np.array([0.5, 1.0]), edges=edges[::-1].copy(), rho=rho,
             m=np.asarray(scene.m), X0=np.asarray(scene.X0))
    heavy = tmp_path / "heavy.npz"
    np.savez(heavy, t=np.array([0.5, 1.0]), edges=edges, rho=3 * rho, m=np.asarray(scene.m),
             X0=np.asarray(scene.X0))
    extra = tmp_path / "extra.npz"
    np.savez(extra, t=np.array([0.5, 1.0]), edges=edges, rho=rho, m=np.asarray(scene.m),
             X0=np.asarray(scene.X0), colour=np.ones(1))
    cases = [(bad_edges, [], "edges must be strictly increasing"),
             (heavy, [], "mass_rtol"), (extra, [], "unknown"),
             (good, ["--particles", "0,1"], "no labels"),
             (good, ["--init=-0.3,0.7"], "positive")]
    for path, more, match in cases:
        assert main(["fit", str(path), *more]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "jgranular fit" in err and match in err, err
    assert load_density_npz(good).density.n_times == 2
