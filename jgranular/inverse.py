"""Inverse problems: fit a :class:`SwitchingForce` (and optionally initial data) to observations.

Model. The observations are ``X_obs[j, i] = X_{p_i}(t_j; φ) + ε_ji`` (and optionally the
velocities ``U_obs``, weighted by ``u_weight``) with ε i.i.d. of variance σ². ``fit`` minimises
the mean squared residual ``loss = RSS / n_obs`` over φ.

Parameters and their reparametrisation (the solvers work on unconstrained θ):

- ``alpha``, ``t_star`` (the force), ``gap`` (``fit_scene="gap"``): positive, θ = log φ.
- ``U0_left``, ``U0_right`` (``fit_scene="U0"``): one initial velocity for each side of the
  force's switch point, θ = φ.

What is not fitted, and why:

- ``x_switch``: X depends on it only through the boolean side test ``x < x_switch``, so the
  loss is piecewise constant in it (constant while it moves between two particles) and
  ∂X/∂x_switch = 0 almost everywhere. A gradient method cannot move it and its Gauss–Newton
  variance is undefined (a zero column of J), so ``fit`` refuses it; it is held at the value
  in ``init_force``. To choose it, compare the ``loss`` of fits at a few values.
- ``t_star`` with ``quadrature="left"`` or ``"midpoint"``: both test the switch ``t <= t*``
  at fixed grid times, so ∂X/∂t* is identically 0. Only ``"exact"`` (the step split at t*)
  gives the true derivative.

Solvers (one code path: each proposes a step, one ``lax.while_loop`` drives them all):

- ``"gauss-newton"``: ``jaxopt.GaussNewton`` (matrix-free: CG on JᵀJ from ``jvp``/``vjp``).
- ``"levenberg-marquardt"``: ``jaxopt.LevenbergMarquardt`` with the Jacobian materialised by
  ``jax.jacfwd`` (forward mode: one pass per parameter, cheap for a few parameters).
- ``"lbfgs"``, ``"adam"``: ``optax.lbfgs()`` and ``optax.adam`` on the loss, reverse mode.

The loop stops when the proposed step is at most ``xtol`` in every θ coordinate (relative
changes, for the log-parametrised ones), or after ``maxiter`` steps.

Standard errors: ``σ̂² (JᵀJ)⁻¹`` with ``σ̂² = RSS / (n_obs − n_params)``, J the Jacobian of the
raw residuals at the estimate (``jax.jacfwd``) with respect to θ, mapped to φ by the delta
method (``se(φ) = |dφ/dθ| se(θ)``, i.e. ``φ·se(θ)`` for the log ones). They assume i.i.d.
noise and a model that is smooth near the estimate (no contact event changing with φ there).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._forces import QUADRATURES, SwitchingForce
from ._scene import Scene
from ._simulate import MEMORIES, simulate

__all__ = ["FitResult", "fit", "loss_landscape", "METHODS"]

METHODS = ("gauss-newton", "levenberg-marquardt", "lbfgs", "adam")
_FORCE_PARAMS = ("alpha", "t_star")
_SCENE_PARAMS = {"gap": ("gap",), "U0": ("U0_left", "U0_right")}
_LOG_PARAMS = frozenset({"alpha", "t_star", "gap"})
_DEFAULT_MAXITER = {"gauss-newton": 50, "levenberg-marquardt": 50, "lbfgs": 100, "adam": 500}
_ADAM_LEARNING_RATE = 0.02


class FitResult(NamedTuple):
    """The outcome of :func:`fit` (a pytree).

    Attributes:
      force: the fitted :class:`SwitchingForce` (parameters not fitted keep their initial value).
      stderr: standard errors in a :class:`SwitchingForce` of the same structure; 0 for the
        leaves held fixed, NaN where the covariance is singular.
      loss: mean squared residual RSS / n_obs at the estimate (≈ σ² for a good fit).
      n_iter: solver steps taken by the best start.
      converged: whether the best start stopped on ``xtol`` (not on ``maxiter`` or a
        non-finite iterate) at a point where the Jacobian has full rank (cond ≤ 1/sqrt(eps)).
        A start on a plateau of the loss stops with False: from t* ≥ t_obs[-1]/2 the release
        at 2t* is not observed, ∂X/∂t* = 0 and t* stays where it started (use n_starts).
      history: ``{"loss": [n_iter + 1], name: [n_iter + 1] for each fitted parameter}``, the
        iterates of the best start (natural parameters, not θ).
      scene: the scene with the fitted initial data (the input scene if none was fitted).
      scene_params: ``{name: value}`` of the fitted initial data (``gap``, ``U0_left``,
        ``U0_right``); empty without ``fit_scene``.
      scene_stderr: ``{name: standard error}`` for the same names.
    """

    force: SwitchingForce
    stderr: SwitchingForce
    loss: jax.Array
    n_iter: int
    converged: bool
    history: dict
    scene: Scene
    scene_params: dict
    scene_stderr: dict


class _Spec(NamedTuple):
    """Static (hashable) description of the problem: what is fitted and the time grid."""

    names: tuple
    t_obs: tuple
    particles: tuple | None
    dt: float
    memory: str
    quadrature: str
    with_U: bool


class _Data(NamedTuple):
    """Traced inputs of the residual: initial guesses of what is held fixed, and the data."""

    scene: Scene
    force: SwitchingForce
    left: jax.Array  # [n] bool, X0 < x_switch
    gap0: jax.Array  # the scene's gap between the two sides
    X_obs: jax.Array  # [T_obs, k]
    U_obs: jax.Array | None
    u_weight: jax.Array


# --------------------------------------------------------------------------- model


def _natural(theta, names):
    """θ [p] → {name: φ}: exp for the positive parameters."""
    return {n: jnp.exp(theta[i]) if n in _LOG_PARAMS else theta[i] for i, n in enumerate(names)}


def _unconstrained(values, names):
    """{name: φ} → θ [p] (numpy)."""
    return np.array([math.log(values[n]) if n in _LOG_PARAMS else values[n] for n in names])


def _model(params, data):
    """The force and scene for natural parameters ``params`` (others from ``data``)."""
    f = data.force
    force = SwitchingForce(params.get("alpha", f.alpha), params.get("t_star", f.t_star),
                           f.x_switch)
    scene = data.scene
    X0, U0 = scene.X0, scene.U0
    if "gap" in params:
        X0 = X0 + jnp.where(data.left, -0.5, 0.5) * (params["gap"] - data.gap0)
    if "U0_left" in params:
        U0 = jnp.where(data.left, params["U0_left"], params["U0_right"])
    return force, Scene(scene.m, X0, U0, scene.rho_max)


def _residuals(theta, spec, data):
    """Residuals [n_obs] divided by sqrt(n_obs), so that their squared sum is the loss."""
    force, scene = _model(_natural(theta, spec.names), data)
    traj = simulate(scene, force, spec.t_obs[-1], spec.dt, save_at=spec.t_obs,
                    memory=spec.memory, quadrature=spec.quadrature,
                    outputs=("X", "U") if spec.with_U else ("X",))
    rows = slice(1, None) if spec.t_obs[0] > 0 else slice(None)  # simulate adds t = 0
    cols = slice(None) if spec.particles is None else np.asarray(spec.particles)
    r = [(traj.X[rows][:, cols] - data.X_obs).ravel()]
    if spec.with_U:
        r.append(data.u_weight * (traj.U[rows][:, cols] - data.U_obs).ravel())
    r = jnp.concatenate(r)
    return r / np.sqrt(r.size)


# --------------------------------------------------------------------------- solvers


# jaxopt and optax are imported where used: together they add ~1 s to `import jgranular`.


def _import_jaxopt():
    """jaxopt, without its import-time DeprecationWarning ("no longer maintained"): the
    Gauss–Newton and Levenberg–Marquardt steps still come from it (a maintained successor
    is optimistix)."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "JAXopt is no longer maintained", DeprecationWarning)
        import jaxopt
    return jaxopt


def _named_method(name):
    import optax

    if name == "lbfgs":
        return optax.lbfgs()
    if name == "adam":
        return optax.adam(_ADAM_LEARNING_RATE)
    jaxopt = _import_jaxopt()
    if name == "gauss-newton":
        return jaxopt.GaussNewton
    return partial(jaxopt.LevenbergMarquardt, materialize_jac=True, solver="cholesky")


def _solver(method, residual_fun, loss_fun):
    """``(init, step)`` for a method; ``step(θ, state) -> (θ, state, size of the step)``."""
    import optax

    if isinstance(method, str):
        method = _named_method(method)
    if isinstance(method, optax.GradientTransformation):
        return _optax_solver(optax.with_extra_args_support(method), loss_fun)
    return _jaxopt_solver(method(residual_fun=residual_fun))


def _jaxopt_solver(solver):
    def step(theta, state):
        theta, state = solver.update(theta, state)
        # the proposed step: LM keeps θ on a rejected step, so |Δθ| would stop it falsely
        return theta, state, jnp.max(jnp.abs(state.delta))

    return solver.init_state, step


def _optax_solver(opt, loss_fun):
    import optax

    def step(theta, state):
        if optax.tree_utils.tree_get(state, "value") is not None:  # L-BFGS caches them
            value, grad = optax.value_and_grad_from_state(loss_fun)(theta, state=state)
        else:
            value, grad = jax.value_and_grad(loss_fun)(theta)
        updates, state = opt.update(grad, state, theta, value=value, grad=grad,
                                    value_fn=loss_fun)
        return theta + updates, state, jnp.max(jnp.abs(updates))

    return opt.init, step


def _iterate(theta0, init, step, loss_fun, maxiter, xtol):
    """Run one start. Returns (θ, steps taken, converged, history [maxiter + 1, p + 1])."""
    p = theta0.shape[0]
    hist = jnp.full((maxiter + 1, p + 1), jnp.nan, theta0.dtype)
    hist = hist.at[0].set(jnp.append(theta0, loss_fun(theta0)))
    state = _as_step_output(step, theta0, init(theta0))

    def cond(c):
        theta, _, k, err, _ = c
        return (k < maxiter) & (err > xtol) & jnp.all(jnp.isfinite(theta))

    def body(c):
        theta, state, k, _, hist = c
        theta, state, err = step(theta, state)
        return theta, state, k + 1, err, hist.at[k + 1].set(jnp.append(theta, loss_fun(theta)))

    carry = (theta0, state, 0, jnp.asarray(jnp.inf, theta0.dtype), hist)
    theta, _, k, err, hist = lax.while_loop(cond, body, carry)
    converged = (err <= xtol) & jnp.all(jnp.isfinite(theta)) & jnp.isfinite(hist[k, -1])
    return theta, k, converged, hist


def _as_step_output(step, theta, state):
    """``state`` cast to the dtypes ``step`` returns (jaxopt's initial states hold Python
    ints where the updates return floats), so that it can be a loop carry."""
    out = jax.eval_shape(step, theta, state)[1]
    return jax.tree.map(lambda a, s: jnp.asarray(a, s.dtype), state, out)


def _value_and_jacfwd(fun, theta):
    """(fun(θ), ∂fun/∂θ) in one forward-mode pass."""
    jac, value = jax.jacfwd(lambda th: (lambda r: (r, r))(fun(th)), has_aux=True)(theta)
    return value, jac


@partial(jax.jit, static_argnames=("spec", "method", "maxiter", "xtol", "start_batch"))
def _fit_starts(theta0s, data, *, spec, method, maxiter, xtol, start_batch):
    """All starts [B, p] through the solver; the best one's residuals and Jacobian."""
    fun = partial(_residuals, spec=spec, data=data)

    def loss_fun(theta):
        return 0.5 * jnp.sum(jnp.square(fun(theta)))

    init, step = _solver(method, fun, loss_fun)
    thetas, ks, conv, hists = lax.map(
        lambda th: _iterate(th, init, step, loss_fun, maxiter, xtol), theta0s,
        batch_size=None if start_batch == 1 else start_batch)  # None: a plain scan, no vmap
    final = hists[jnp.arange(ks.shape[0]), ks, -1]
    best = jnp.argmin(jnp.where(jnp.isfinite(final), final, jnp.inf))
    r, J = _value_and_jacfwd(fun, thetas[best])
    return thetas[best], ks[best], conv[best], hists[best], r, J


@partial(jax.jit, static_argnames=("spec",))
def _losses(thetas, data, *, spec):
    """Loss at each θ [B, p] → [B], 16 simulations at a time (see ``loss_landscape``)."""
    return lax.map(lambda th: jnp.sum(jnp.square(_residuals(th, spec, data))), thetas,
                   batch_size=min(16, thetas.shape[0]))


# --------------------------------------------------------------------------- statistics


def _standard_errors(r, J, dphi):
    """Delta-method standard errors [p] (numpy) of φ, from the residuals r [n] and Jacobian
    J [n, p] (both divided by sqrt(n)) in θ, and dφ/dθ [p] at the estimate."""
    r, J = np.asarray(r, np.float64), np.asarray(J, np.float64)
    n, p = J.shape
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J)) and np.all(np.isfinite(dphi))):
        return np.full(p, np.nan)
    # the 1/sqrt(n) scale cancels in σ̂²(JᵀJ)⁻¹ except for n itself
    s2 = n * np.sum(r**2) / (n - p)
    try:
        cov = s2 * np.linalg.inv(n * (J.T @ J))
    except np.linalg.LinAlgError:
        return np.full(p, np.nan)
    var = np.diag(cov)
    return np.abs(dphi) * np.sqrt(np.where(var >= 0, var, np.nan))


# --------------------------------------------------------------------------- validation


def _check_choice(value, name, choices):
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def _check_positive(value, name, *, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        kind = "an integer" if integer else "a real number"
        raise TypeError(f"{name} must be {kind}, got {value!r}")
    if integer and int(value) != value:
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return int(value) if integer else float(value)


def _check_scene_force(scene, force):
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a jgranular.Scene, got {type(scene).__name__}")
    if not isinstance(force, SwitchingForce):
        raise TypeError(
            f"init_force must be a jgranular.SwitchingForce, got {type(force).__name__}")
    for leaf in ("alpha", "t_star", "x_switch"):
        v = getattr(force, leaf)
        if isinstance(v, jax.core.Tracer) or np.ndim(v) != 0:
            raise ValueError(f"init_force.{leaf} must be a concrete scalar (use n_starts for "
                             f"several starts), got {v!r}")


def _check_times(t_obs):
    t = np.asarray(t_obs, np.float64) if not isinstance(t_obs, jax.core.Tracer) else None
    if t is None or t.ndim != 1 or t.size == 0:
        raise ValueError(f"t_obs must be a concrete non-empty 1-D array of times, got {t_obs!r}")
    if not np.all(np.isfinite(t)) or t[0] < 0 or t[-1] <= 0 or np.any(np.diff(t) <= 0):
        raise ValueError(f"t_obs must be finite, >= 0, strictly increasing, with a last time "
                         f"> 0, got {t}")
    return tuple(float(v) for v in t)


def _check_particles(particles, n):
    if particles is None:
        return None
    p = np.asarray(particles)
    if p.dtype.kind not in "iu" or p.ndim != 1 or p.size == 0:
        raise TypeError(f"particles must be None or a non-empty 1-D sequence of integer "
                        f"indices, got {particles!r}")
    if p.min() < 0 or p.max() >= n:
        raise ValueError(f"particles must be indices in [0, {n}), got {p.tolist()}")
    if np.unique(p).size != p.size:
        raise ValueError(f"particles must not repeat, got {p.tolist()}")
    return tuple(int(i) for i in p)


def _check_data(scene, t_obs, particles, X_obs, U_obs):
    """Observation times, observed particles and the [T, P] observations (U_obs optional)."""
    t_obs = _check_times(t_obs)
    particles = _check_particles(particles, scene.n)
    shape = (len(t_obs), scene.n if particles is None else len(particles))
    X_obs = _check_observations(X_obs, "X_obs", shape, scene.dtype)
    if U_obs is not None:
        U_obs = _check_observations(U_obs, "U_obs", shape, scene.dtype)
    return t_obs, particles, X_obs, U_obs


def _check_observations(values, name, shape, dtype):
    if isinstance(values, jax.core.Tracer):
        raise TypeError(f"{name} must be a concrete array, got a tracer")
    a = np.asarray(values)
    if a.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a real array, got dtype {a.dtype}")
    if a.shape != shape:
        raise ValueError(f"{name} must have shape [T_obs, k] = {list(shape)} (times in t_obs, "
                         f"particles in `particles`), got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return jnp.asarray(a, dtype)


def _scene_names(fit_scene):
    if fit_scene is None:
        return ()
    requested = (fit_scene,) if isinstance(fit_scene, str) else tuple(fit_scene)
    for v in requested:
        _check_choice(v, "fit_scene entries", tuple(_SCENE_PARAMS))
    return tuple(n for key in _SCENE_PARAMS if key in requested for n in _SCENE_PARAMS[key])


def _force_names(fit_force, quadrature):
    requested = (fit_force,) if isinstance(fit_force, str) else tuple(fit_force)
    if "x_switch" in requested:
        raise ValueError(
            "fit_force cannot include 'x_switch': X depends on it only through the boolean "
            "side test, so the loss is piecewise constant in it and its gradient is 0 almost "
            "everywhere; hold it fixed in init_force and compare fits at a few values instead")
    for v in requested:
        _check_choice(v, "fit_force entries", _FORCE_PARAMS)
    if "t_star" in requested and quadrature != "exact":
        raise ValueError(
            f"cannot fit t_star with quadrature={quadrature!r}: it tests the switch t <= t* at "
            "fixed grid times, so dX/dt* is identically 0; use quadrature='exact'")
    return tuple(n for n in _FORCE_PARAMS if n in requested)


def _sides(scene, x_switch):
    """(left mask [n], gap between the two sides, mass-weighted mean U0 of each side)."""
    X0, m, U0 = (np.asarray(a, np.float64) for a in (scene.X0, scene.m, scene.U0))
    left = X0 < float(x_switch)
    if left.all() or not left.any():
        return left, math.nan, (math.nan, math.nan)
    rho = 1.0 if scene.rho_max is None else np.broadcast_to(np.asarray(scene.rho_max), X0.shape)
    w = m / rho
    i = int(left.sum())
    gap = (X0[i] - 0.5 * w[i]) - (X0[i - 1] + 0.5 * w[i - 1])
    u = tuple(float(np.sum(m[s] * U0[s]) / np.sum(m[s])) for s in (left, ~left))
    return left, gap, u


def _method_key(method):
    """The static solver description; validated."""
    import optax

    if isinstance(method, str):
        return _check_choice(method, "method", METHODS)
    if isinstance(method, optax.GradientTransformation) or callable(method):
        return method
    raise TypeError(f"method must be one of {METHODS}, an optax GradientTransformation, or a "
                    f"jaxopt least-squares solver class/factory, got {type(method).__name__}")


def _start_points(theta0, names, n_starts, start_spread, seed):
    """[n_starts, p]: θ0 first, then log-uniform factors in [1/spread, spread] on the
    positive parameters (the others keep their initial value)."""
    rng = np.random.default_rng(seed)
    log_mask = np.array([n in _LOG_PARAMS for n in names])
    jitter = rng.uniform(-1.0, 1.0, (n_starts - 1, len(names))) * math.log(start_spread)
    return np.concatenate([theta0[None], theta0 + jitter * log_mask])


# --------------------------------------------------------------------------- public


def fit(scene, init_force, t_obs, X_obs, *, particles=None, U_obs=None, u_weight=1.0, dt=0.01,
        memory="adhesion", quadrature="exact", method="gauss-newton",
        fit_force=("alpha", "t_star"), fit_scene=None, n_starts=1, start_spread=2.0, seed=0,
        start_batch=1, maxiter=None, xtol=1e-8):
    """Fit a switching force (and optionally initial data) to observed positions.

    Least squares on the positions of ``particles`` at the times ``t_obs`` (the simulation
    lands exactly on them): see the module docstring for the model, the reparametrisation
    (log for α, t* and the gap), what cannot be fitted, and the standard errors.

    Args:
      scene: the initial state; its initial data are the starting guess for ``fit_scene``.
      init_force: a :class:`SwitchingForce` with scalar leaves: the starting guess; the leaves
        not fitted (``x_switch`` always) are held at their values.
      t_obs: observation times [T_obs], increasing, in (0, ∞) (0 allowed, uninformative).
      X_obs: observed positions [T_obs, k] of the particles ``particles`` (all: k = n).
      particles: indices [k] of the observed particles (tracers), or None for all.
      U_obs: observed velocities [T_obs, k] (right limits), extra observations, or None.
      u_weight: the velocity residuals are multiplied by it (≈ σ_X / σ_U, so that all the
        residuals have the same variance, which the standard errors assume).
      dt: largest simulation step.
      memory: "adhesion" or "lagrangian" (see :func:`simulate`).
      quadrature: force quadrature; must be "exact" to fit t_star.
      method: "gauss-newton", "levenberg-marquardt", "lbfgs", "adam"; or an
        ``optax.GradientTransformation`` (run on the loss); or a jaxopt least-squares solver
        class or factory called as ``method(residual_fun=...)`` (e.g.
        ``functools.partial(jaxopt.LevenbergMarquardt, damping_parameter=1e-2)``).
      fit_force: the force leaves to fit, a subset of ("alpha", "t_star").
      fit_scene: None, "gap" (the distance between the particles on either side of
        ``x_switch``, both sides moved symmetrically), "U0" (one initial velocity per side,
        replacing ``scene.U0``), or both as a tuple.
      n_starts: number of starting points: ``init_force`` and n_starts − 1 random ones; the
        fit with the smallest final loss is kept.
      start_spread: the random starts multiply each positive parameter by a log-uniform
        factor in [1/start_spread, start_spread].
      seed: seed of the random starts.
      start_batch: starts run ``start_batch`` at a time under ``vmap`` (``lax.map``'s
        ``batch_size``); None: all at once. The default 1 runs them one after another: a
        batch iterates until its slowest start stops (``benchmarks/bench_fit.py`` compares
        the two).
      maxiter: most solver steps per start; None: 50 (Gauss–Newton, Levenberg–Marquardt),
        100 (L-BFGS), 500 (Adam, or any method object).
      xtol: stop when no θ coordinate of the proposed step exceeds it.

    Returns:
      :class:`FitResult`.

    Raises:
      TypeError, ValueError: bad arguments, named in the message (checked before tracing).

    >>> import jax.numpy as jnp, numpy as np, jgranular as jg
    >>> scene, t = jg.two_blocks(50), np.linspace(0.2, 3.0, 15)
    >>> X = jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), 3.0, 0.01, save_at=t).X[1:]
    >>> res = jg.fit(scene, jg.SwitchingForce(0.3, 0.7), t, X, method="levenberg-marquardt")
    >>> round(float(res.force.alpha), 4), round(float(res.force.t_star), 4)
    (0.5, 1.0)
    """
    _check_scene_force(scene, init_force)
    memory = _check_choice(memory, "memory", MEMORIES)
    quadrature = _check_choice(quadrature, "quadrature", QUADRATURES)
    names = _force_names(fit_force, quadrature) + _scene_names(fit_scene)
    if not names:
        raise ValueError("nothing to fit: fit_force and fit_scene are both empty")
    dt = _check_positive(dt, "dt")
    u_weight = _check_positive(u_weight, "u_weight")
    n_starts = _check_positive(n_starts, "n_starts", integer=True)
    start_spread = _check_positive(start_spread, "start_spread")
    if start_spread < 1:
        raise ValueError(f"start_spread must be >= 1, got {start_spread}")
    start_batch = n_starts if start_batch is None else min(
        _check_positive(start_batch, "start_batch", integer=True), n_starts)
    xtol = _check_positive(xtol, "xtol")
    method = _method_key(method)
    if maxiter is None:
        maxiter = _DEFAULT_MAXITER.get(method, 500) if isinstance(method, str) else 500
    maxiter = _check_positive(maxiter, "maxiter", integer=True)

    t_obs, particles, X_obs, U_obs = _check_data(scene, t_obs, particles, X_obs, U_obs)
    n_obs = X_obs.size * (2 if U_obs is not None else 1)
    if n_obs <= len(names):
        raise ValueError(f"need more observations ({n_obs}) than parameters {names}")

    left, gap0, (u_left, u_right) = _sides(scene, init_force.x_switch)
    if "gap" in names and not gap0 > 0:
        raise ValueError(f"fit_scene='gap' needs particles on both sides of x_switch = "
                         f"{float(init_force.x_switch)} with a positive gap, got {gap0}")
    if "U0_left" in names and math.isnan(u_left):
        raise ValueError(f"fit_scene='U0' needs particles on both sides of x_switch = "
                         f"{float(init_force.x_switch)}")
    init = {"alpha": float(init_force.alpha), "t_star": float(init_force.t_star),
            "gap": gap0, "U0_left": u_left, "U0_right": u_right}
    for n in names:
        if n in _LOG_PARAMS and not (math.isfinite(init[n]) and init[n] > 0):
            raise ValueError(f"the initial {n} must be positive and finite to be fitted, "
                             f"got {init[n]}")

    spec = _Spec(names, t_obs, particles, dt, memory, quadrature, U_obs is not None)
    data = _Data(scene, init_force, jnp.asarray(left), jnp.asarray(gap0, scene.dtype), X_obs,
                 U_obs, jnp.asarray(u_weight, scene.dtype))
    theta0s = _start_points(_unconstrained(init, names), names, n_starts, start_spread, seed)
    theta, k, converged, hist, r, J = _fit_starts(
        jnp.asarray(theta0s, scene.dtype), data, spec=spec, method=method, maxiter=maxiter,
        xtol=xtol, start_batch=start_batch)
    return _result(spec, data, theta, int(k), bool(converged), hist, r, J)


# jit-traced, so the constructors skip their eager checks: a diverged fit (α = inf) comes
# back with converged=False instead of raising in SwitchingForce
_model_unchecked = jax.jit(lambda theta, data, names: _model(_natural(theta, names), data),
                           static_argnums=2)


def _result(spec, data, theta, k, converged, hist, r, J):
    names, dtype = spec.names, data.scene.dtype
    natural = _natural(theta, names)
    dphi = np.array([float(natural[n]) if n in _LOG_PARAMS else 1.0 for n in names])
    se = dict(zip(names, _standard_errors(r, J, dphi), strict=True))
    # a flat direction (e.g. t* while the release 2t* lies after the last observation) stops
    # every solver: a stationary point, but not an estimate
    J = np.asarray(J)
    converged = converged and bool(np.all(np.isfinite(J))) and bool(
        np.linalg.cond(J) <= 1 / np.sqrt(np.finfo(dtype).eps))
    force, scene = _model_unchecked(theta, data, names)
    hist = hist[: k + 1]
    history = {n: np.asarray(v) for n, v in _natural(hist[:, :-1].T, names).items()}
    stderr = jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(force),
        [jnp.asarray(se.get(leaf, 0.0), dtype) for leaf in ("alpha", "t_star", "x_switch")])
    scene_names = [n for n in names if n not in _FORCE_PARAMS]
    return FitResult(
        force=force, stderr=stderr, loss=jnp.sum(jnp.square(r)), n_iter=k,
        converged=converged, history={"loss": np.asarray(2 * hist[:, -1]), **history},
        scene=scene, scene_params={n: natural[n] for n in scene_names},
        scene_stderr={n: jnp.asarray(se[n], dtype) for n in scene_names})


def loss_landscape(scene, force, t_obs, X_obs, alphas, t_stars, *, particles=None, U_obs=None,
                   u_weight=1.0, dt=0.01, memory="adhesion", quadrature="exact"):
    """The fit's loss (mean squared residual) on a grid of (α, t*), for landscape plots.

    The other leaves of ``force`` (``x_switch``) and the scene are held fixed. The grid
    points are simulated 16 at a time (``lax.map`` over ``vmap``-ed batches, cheaper than as
    many single runs: ``benchmarks/bench_simulation.py``).

    Args:
      scene: the initial state.
      force: a :class:`SwitchingForce` (its α and t* are replaced by the grid values).
      t_obs, X_obs, particles, U_obs, u_weight, dt, memory, quadrature: as in :func:`fit`.
      alphas: α values [A], positive.
      t_stars: t* values [S], positive.

    Returns:
      loss [A, S] (numpy), ``loss[a, s]`` at ``(alphas[a], t_stars[s])``.

    >>> import numpy as np, jgranular as jg
    >>> scene, t = jg.two_blocks(50), np.linspace(0.2, 3.0, 15)
    >>> X = jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), 3.0, 0.01, save_at=t).X[1:]
    >>> L = jg.loss_landscape(scene, jg.SwitchingForce(0.5, 1.0), t, X, [0.4, 0.5], [1.0])
    >>> L.shape, float(L[1, 0]) < 1e-20
    ((2, 1), True)
    """
    _check_scene_force(scene, force)
    memory = _check_choice(memory, "memory", MEMORIES)
    quadrature = _check_choice(quadrature, "quadrature", QUADRATURES)
    dt = _check_positive(dt, "dt")
    u_weight = _check_positive(u_weight, "u_weight")
    t_obs, particles, X_obs, U_obs = _check_data(scene, t_obs, particles, X_obs, U_obs)
    grids = []
    for name, values in (("alphas", alphas), ("t_stars", t_stars)):
        v = np.atleast_1d(np.asarray(values, np.float64))
        if v.ndim != 1 or not np.all(np.isfinite(v) & (v > 0)):
            raise ValueError(f"{name} must be a 1-D array of positive finite values, got {values}")
        grids.append(v)
    A, S = np.meshgrid(*grids, indexing="ij")
    spec = _Spec(_FORCE_PARAMS, t_obs, particles, dt, memory, quadrature, U_obs is not None)
    data = _Data(scene, force, jnp.zeros(scene.n, bool), jnp.asarray(0.0, scene.dtype), X_obs,
                 U_obs, jnp.asarray(u_weight, scene.dtype))
    thetas = jnp.asarray(np.log(np.stack([A.ravel(), S.ravel()], axis=1)), scene.dtype)
    return np.asarray(_losses(thetas, data, spec=spec)).reshape(A.shape)

