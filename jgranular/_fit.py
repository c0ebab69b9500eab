"""The general fit: any pytree of parameters of a model ``params -> (scene, force[, memory])``
to observations (:mod:`jgranular._observations`), and the choice of a memory model.

Least squares. The residuals of all the observations, each divided by its ``sigma``, are
stacked into r [n_obs] and ``loss = Σ r² / n_obs`` is minimised (the mean squared
standardised residual: ≈ 1 for a good fit at the right σ; with σ = 1, the mean squared
residual). The solvers work on an unconstrained flat vector θ: the leaves of ``params0`` are
flattened with ``jax.flatten_util.ravel_pytree``, and the leaves marked in ``positive`` enter
as θ = log φ.

Solvers (one code path: each proposes a step, one ``lax.while_loop`` drives them all):

- ``"gauss-newton"``: ``jaxopt.GaussNewton`` (matrix-free: CG on JᵀJ from ``jvp``/``vjp``).
- ``"levenberg-marquardt"``: jaxopt's Levenberg–Marquardt algorithm (Madsen–Nielsen
  damping, the Jacobian materialised by ``jax.jacfwd``: one forward-mode pass for a few
  parameters), written here so that the compiled program holds one residual+Jacobian pass
  (jaxopt's holds three simulations per iteration; see :func:`_LevenbergMarquardt`). The
  first fit of a model is compile-bound: ``benchmarks/bench_fit.py --general`` times both;
  ``jaxopt.LevenbergMarquardt`` itself can still be passed as the method (and is the
  reference of ``tests/test_fit_model.py::test_levenberg_marquardt_matches_jaxopt``).
- ``"lbfgs"``, ``"adam"``: ``optax.lbfgs()`` and ``optax.adam`` on the loss, reverse mode.

jaxopt's Gauss–Newton and the Levenberg–Marquardt algorithm are kept (not optimistix)
because they are what the landed fit used and reproduce its results; optimistix is not a
dependency.

The loop stops when the proposed step is at most ``xtol`` in every θ coordinate (relative
changes, for the log-parametrised ones), or after ``maxiter`` steps.

Standard errors: ``cov(θ) = σ̂² (JᵀJ)⁻¹`` with J the Jacobian (``jax.jacfwd``; for
Levenberg–Marquardt, the one its state holds) of the standardised residuals at the
estimate and ``σ̂² = χ² / (n_obs − p)`` (the scale of the
residuals is estimated: a σ off by a constant factor changes no standard error), mapped to
the natural parameters by the delta method, ``cov(φ) = D cov(θ) D`` with D = dφ/dθ
(φ for the log-parametrised coordinates, 1 for the others). They assume independent
residuals and a model smooth near the estimate (no contact event that moves with φ there).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.flatten_util import ravel_pytree

from . import _checks as checks
from ._forces import QUADRATURES
from ._models import MEMORIES, as_memory
from ._observations import OBSERVATIONS
from ._scene import Scene
from ._simulate import simulate

__all__ = ["FitModelResult", "MemoryComparison", "fit_model", "compare_memory", "METHODS"]

METHODS = ("gauss-newton", "levenberg-marquardt", "lbfgs", "adam")
_DEFAULT_MAXITER = {"gauss-newton": 50, "levenberg-marquardt": 50, "lbfgs": 100, "adam": 500}
_ADAM_LEARNING_RATE = 0.02


class FitModelResult(NamedTuple):
    """The outcome of :func:`fit_model` (a pytree).

    Attributes:
      params: the estimate, a pytree shaped like ``params0``.
      stderr: standard errors, shaped like ``params0`` (NaN where the covariance is singular).
      loss: χ² / n_obs, the mean squared standardised residual at the estimate.
      n_iter: solver steps taken by the best start.
      converged: whether the best start stopped on ``xtol`` (not on ``maxiter`` or a
        non-finite iterate) at a point where the Jacobian has full rank
        (cond ≤ 1/sqrt(eps)): a start on a plateau of the loss stops with False.
      history: ``{"loss": [n_iter + 1], "params": pytree of [n_iter + 1, ...]}``, the iterates
        of the best start (natural parameters, not θ).
      n_obs: number of residuals (observed numbers).
      covariance: [p, p] numpy covariance of the flattened natural parameters, in the order
        of ``jax.flatten_util.ravel_pytree(params0)``.
    """

    params: object
    stderr: object
    loss: jax.Array
    n_iter: int
    converged: bool
    history: dict
    n_obs: int
    covariance: np.ndarray

    @property
    def chi2(self):
        """χ² = Σ ((model − data)/σ)² at the estimate."""
        return float(self.loss) * self.n_obs

    @property
    def n_params(self):
        return int(self.covariance.shape[0])


class _Spec(NamedTuple):
    """Static (hashable) description of the problem."""

    treedef: object
    shapes: tuple
    positive: tuple  # per leaf
    t_obs: tuple
    dt: float
    memory: str | None  # a name, or None when the memory is a traced pytree
    quadrature: str
    outputs: tuple
    n_obs: int


# --------------------------------------------------------------------------- model


def _natural(theta, spec):
    """θ [p] → the params pytree (exp on the positive leaves)."""
    template = jax.tree.unflatten(spec.treedef, [jnp.zeros(s, theta.dtype) for s in spec.shapes])
    leaves = jax.tree.leaves(ravel_pytree(template)[1](theta))
    leaves = [jnp.exp(v) if pos else v for v, pos in zip(leaves, spec.positive, strict=True)]
    return jax.tree.unflatten(spec.treedef, leaves)


def _unpack(out, memory):
    scene, force = out[0], out[1]
    return scene, force, (out[2] if len(out) == 3 else memory)


def _residuals(theta, model, observations, memory, spec):
    """Standardised residuals [n_obs] over sqrt(n_obs): their squared sum is the loss."""
    scene, force, mem = _unpack(model(_natural(theta, spec)),
                                spec.memory if memory is None else memory)
    # the value checks ran eagerly in _prepare, on the concrete model(params0); inside the
    # trace they could only see a mix of constants and tracers (a memory model's scene check
    # on a constant scene stages jnp ops: Lubrication.check_scene then fails on a tracer)
    traj = simulate(scene, force, spec.t_obs[-1], spec.dt, save_at=spec.t_obs, memory=mem,
                    quadrature=spec.quadrature, outputs=spec.outputs, validate="none")
    rows = slice(1, None) if spec.t_obs[0] > 0 else slice(None)  # simulate adds t = 0
    frames = {k: getattr(traj, k)[rows] for k in spec.outputs}
    r = jnp.concatenate([o.residuals(frames, scene.m) for o in observations])
    return r / np.sqrt(spec.n_obs)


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
    if name == "levenberg-marquardt":
        return _LevenbergMarquardt
    return _import_jaxopt().GaussNewton


class _Solver(NamedTuple):
    """A method as the loop sees it.

    ``init(θ) -> state``; ``step(θ, state) -> (θ, state, size of the proposed step)``;
    ``value(θ, state)``: the loss ½|r|² at θ; ``final(θ, state) -> (r, J)`` at θ.
    ``primed``: the state from ``init`` has not evaluated anything yet, and the first call
    of ``step`` only evaluates θ0 (no step taken)."""

    init: object
    step: object
    value: object
    final: object
    primed: bool = False


def _solver(method, residual_fun, loss_fun, n_obs):
    import optax

    if isinstance(method, str):
        method = _named_method(method)

    def value(theta, state):
        return loss_fun(theta)

    def final(theta, state):
        return _value_and_jacfwd(residual_fun, theta)

    if method is _LevenbergMarquardt:
        return _LevenbergMarquardt(residual_fun, n_obs)
    if isinstance(method, optax.GradientTransformation):
        init, step = _optax_solver(optax.with_extra_args_support(method), loss_fun)
    else:
        init, step = _jaxopt_solver(method(residual_fun=residual_fun))
    return _Solver(init, step, value, final)


class _LMState(NamedTuple):
    r: jax.Array  # residuals [n] at the current θ
    J: jax.Array  # their Jacobian [n, p]
    value: jax.Array  # ½|r|²
    damping: jax.Array  # μ; NaN before θ0 is evaluated
    increase: jax.Array  # ν, the factor of μ after a rejected step
    delta: jax.Array  # the last proposed step [p]


def _LevenbergMarquardt(residual_fun, n_obs, damping_parameter=1e-6):
    """Levenberg–Marquardt with the materialised Jacobian: jaxopt's algorithm
    (``jaxopt.LevenbergMarquardt(materialize_jac=True, solver="cholesky")``, Madsen & Nielsen's
    damping: μ0 = 1e-6·max diag JᵀJ; an accepted step multiplies μ by
    max(1/3, 1 − (2ρ − 1)³), a rejected one by ν, which then doubles), written for the
    compiler: the residuals and the Jacobian are evaluated in one forward-mode pass at one
    place in the program, the loop's body (its first pass evaluates θ0), and kept on
    acceptance; the loss of the history and the (r, J) of the standard errors come from the
    state. jaxopt's LM evaluates the residuals at the trial point twice and the Jacobian
    once more per iteration, and once more each at the start; with the fit's own loss per
    iteration and final Jacobian, the compiled program held eight copies of the simulation
    (``benchmarks/bench_fit.py --general`` times the first calls of both). A trial
    with non-finite residuals is rejected (jaxopt's blend by multiplication carries its NaN
    on)."""
    value_and_jac = partial(_value_and_jacfwd, residual_fun)

    def init(theta):
        p = theta.shape[0]
        return _LMState(jnp.zeros(n_obs, theta.dtype), jnp.zeros((n_obs, p), theta.dtype),
                        jnp.asarray(jnp.inf, theta.dtype), jnp.asarray(jnp.nan, theta.dtype),
                        jnp.asarray(2.0, theta.dtype), jnp.zeros_like(theta))

    def step(theta, s):
        first = jnp.isnan(s.damping)
        g = s.J.T @ s.r
        mu = jnp.where(first, 1.0, s.damping)
        A = s.J.T @ s.J + mu * jnp.eye(theta.shape[0], dtype=theta.dtype)
        delta = jnp.where(first, 0.0, -jax.scipy.linalg.solve(A, g, assume_a="pos"))
        trial = theta + delta
        r, J = value_and_jac(trial)
        value = 0.5 * jnp.sum(jnp.square(r))
        gain = (s.value - value) / (0.5 * delta @ (mu * delta - g))
        ok = first | ((gain > 0) & jnp.isfinite(value) & jnp.all(jnp.isfinite(J)))
        cap = jnp.asarray(2.0**32, theta.dtype)
        damping = jnp.where(ok, mu * jnp.maximum(1 / 3, 1 - (2 * gain - 1) ** 3),
                            jnp.minimum(mu * s.increase, cap))
        damping = jnp.where(first, damping_parameter * jnp.max(jnp.sum(jnp.square(J), axis=0)),
                            damping)
        increase = jnp.where(ok, jnp.asarray(2.0, theta.dtype),
                             jnp.minimum(2 * s.increase, cap))

        def keep(new, old):
            return jnp.where(ok, new, old)

        state = _LMState(keep(r, s.r), keep(J, s.J), keep(value, s.value), damping, increase,
                         delta)
        err = jnp.where(first, jnp.inf, jnp.max(jnp.abs(delta)))
        return keep(trial, theta), state, err

    return _Solver(init, step, lambda theta, s: s.value, lambda theta, s: (s.r, s.J),
                   primed=True)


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


def _iterate(theta0, solver, maxiter, xtol):
    """Run one start. Returns (θ, steps taken, converged, history [maxiter + 1, p + 1],
    final solver state)."""
    p = theta0.shape[0]
    state = solver.init(theta0)
    if not solver.primed:  # our LM's state has its final dtypes: no second trace of step
        state = _as_step_output(solver.step, theta0, state)
    hist = jnp.full((maxiter + 1, p + 1), jnp.nan, theta0.dtype)
    if not solver.primed:
        hist = hist.at[0].set(jnp.append(theta0, solver.value(theta0, state)))

    def cond(c):
        theta, _, k, err, _ = c
        return (k < maxiter) & (err > xtol) & jnp.all(jnp.isfinite(theta))

    def body(c):
        theta, state, k, _, hist = c
        theta, state, err = solver.step(theta, state)
        row = jnp.append(theta, solver.value(theta, state))
        return theta, state, k + 1, err, hist.at[k + 1].set(row)

    # a primed solver's first pass evaluates θ0 (k = -1 → 0) and fills hist[0]
    carry = (theta0, state, -1 if solver.primed else 0, jnp.asarray(jnp.inf, theta0.dtype),
             hist)
    theta, state, k, err, hist = lax.while_loop(cond, body, carry)
    k = jnp.maximum(k, 0)  # (a non-finite θ0 is never evaluated: k stays -1 when primed)
    converged = (err <= xtol) & jnp.all(jnp.isfinite(theta)) & jnp.isfinite(hist[k, -1])
    return theta, k, converged, hist, state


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
def _fit_starts(theta0s, model, observations, memory, *, spec, method, maxiter, xtol,
                start_batch):
    """All starts [B, p] through the solver; the best one's residuals and Jacobian."""
    fun = partial(_residuals, model=model, observations=observations, memory=memory, spec=spec)

    def loss_fun(theta):
        return 0.5 * jnp.sum(jnp.square(fun(theta)))

    solver = _solver(method, fun, loss_fun, spec.n_obs)
    thetas, ks, conv, hists, states = lax.map(
        lambda th: _iterate(th, solver, maxiter, xtol), theta0s,
        batch_size=None if start_batch == 1 else start_batch)  # None: a plain scan, no vmap
    final = hists[jnp.arange(ks.shape[0]), ks, -1]
    best = jnp.argmin(jnp.where(jnp.isfinite(final), final, jnp.inf))
    r, J = solver.final(thetas[best], jax.tree.map(lambda a: a[best], states))
    return thetas[best], ks[best], conv[best], hists[best], r, J


@partial(jax.jit, static_argnames=("spec",))
def _losses(thetas, model, observations, memory, *, spec):
    """Loss at each θ [G, p] → [G], 16 simulations at a time (``lax.map`` over ``vmap``)."""
    return lax.map(
        lambda th: jnp.sum(jnp.square(_residuals(th, model, observations, memory, spec))),
        thetas, batch_size=min(16, thetas.shape[0]))


def _natural_np(theta, spec, dtype):
    """:func:`_natural` on the host, over leading axes: θ [..., p] (numpy) → the params
    pytree of arrays of ``dtype`` [..., *shape]. Eager jnp here would compile a small
    program per operation (split, reshape, exp: ~0.5 s on the first fit)."""
    theta = np.asarray(theta)
    lead = theta.shape[:-1]
    cuts = np.cumsum([math.prod(shape) for shape in spec.shapes])[:-1]
    leaves = [v.reshape(lead + shape) for v, shape in
              zip(np.split(theta, cuts, axis=-1), spec.shapes, strict=True)]
    leaves = [jnp.asarray(np.exp(v) if pos else v, dtype)
              for v, pos in zip(leaves, spec.positive, strict=True)]
    return jax.tree.unflatten(spec.treedef, leaves)


# --------------------------------------------------------------------------- statistics


def _covariance(r, J, dphi):
    """Delta-method covariance [p, p] (numpy) of φ, from the residuals r [n] and Jacobian
    J [n, p] (both divided by sqrt(n)) in θ, and dφ/dθ [p] at the estimate."""
    r, J = np.asarray(r, np.float64), np.asarray(J, np.float64)
    n, p = J.shape
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J)) and np.all(np.isfinite(dphi))):
        return np.full((p, p), np.nan)
    # the 1/sqrt(n) scale cancels in σ̂²(JᵀJ)⁻¹ except for n itself
    s2 = n * np.sum(r**2) / (n - p)
    try:
        cov = s2 * np.linalg.inv(n * (J.T @ J))
    except np.linalg.LinAlgError:
        return np.full((p, p), np.nan)
    return dphi[:, None] * cov * dphi[None, :]


def _stderr(cov):
    var = np.diag(cov)
    return np.sqrt(np.where(var >= 0, var, np.nan))


# --------------------------------------------------------------------------- validation


def _method_key(method):
    """The static solver description; validated."""
    import optax

    if isinstance(method, str):
        return checks.choice(method, "method", METHODS)
    if isinstance(method, optax.GradientTransformation) or callable(method):
        return method
    raise TypeError(f"method must be one of {METHODS}, an optax GradientTransformation, or a "
                    f"jaxopt least-squares solver class/factory, got {type(method).__name__}")


def _check_observations(observations, n_times):
    obs = list(observations) if isinstance(observations, (list, tuple)) else [observations]
    if not obs:
        raise ValueError("observations must not be empty")
    for i, o in enumerate(obs):
        if not isinstance(o, OBSERVATIONS):
            raise TypeError(f"observations[{i}] must be a jgranular.Positions, Velocities or "
                            f"Density, got {type(o).__name__}")
        if o.n_times != n_times:
            raise ValueError(f"observations[{i}] ({type(o).__name__}) has {o.n_times} rows but "
                             f"t_obs has {n_times} times")
    return obs


def _check_params(params0, positive):
    """(numpy leaves of params0, treedef, positive flag per leaf)."""
    leaves, treedef = jax.tree.flatten(params0)
    if not leaves:
        raise ValueError("params0 has no leaves: nothing to fit")
    out = []
    for path, v in jax.tree_util.tree_flatten_with_path(params0)[0]:
        name = "params0" + jax.tree_util.keystr(path)
        if isinstance(v, jax.core.Tracer):
            raise TypeError(f"{name} must be concrete, got a tracer")
        a = np.asarray(v)
        if a.dtype.kind not in "fiu" or isinstance(v, bool):
            raise TypeError(f"{name} must be a real number or array, got {v!r}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite, got {a}")
        out.append(a)
    if positive is None:
        flags = [False] * len(leaves)
    elif isinstance(positive, bool):
        flags = [positive] * len(leaves)
    else:
        try:
            flags = treedef.flatten_up_to(positive)
        except (ValueError, TypeError) as e:
            raise ValueError(f"positive must be None, a bool, or a pytree of bools shaped like "
                             f"params0 ({treedef}), got {positive!r} ({e})") from None
        for f in flags:
            if not isinstance(f, (bool, np.bool_)):
                raise TypeError(f"positive must hold bools (one per leaf of params0), got {f!r}")
        flags = [bool(f) for f in flags]
    for (path, _), a, pos in zip(jax.tree_util.tree_flatten_with_path(params0)[0], out, flags,
                                 strict=True):
        if pos and not np.all(a > 0):
            raise ValueError(f"params0{jax.tree_util.keystr(path)} is marked positive (log-"
                             f"parametrised) but is not > 0: {a}")
    return out, treedef, tuple(flags)


def _call_model(model, params0):
    if not callable(model):
        raise TypeError(f"model must be a callable params -> (scene, force) or (scene, force, "
                        f"memory), got {type(model).__name__}")
    out = model(params0)
    if not isinstance(out, (tuple, list)) or len(out) not in (2, 3):
        raise TypeError(f"model(params0) must return (scene, force) or (scene, force, memory), "
                        f"got {type(out).__name__}")
    scene, force = out[0], out[1]
    if not isinstance(scene, Scene):
        raise TypeError(f"model(params0)[0] must be a jgranular.Scene, got "
                        f"{type(scene).__name__}")
    if not callable(getattr(force, "step", None)):
        raise TypeError(f"model(params0)[1] must be a jgranular force, got "
                        f"{type(force).__name__}")
    if len(out) == 3:
        checks.memory(out[2], "model(params0)[2] (the memory)")
    return out


class _Problem(NamedTuple):
    spec: _Spec
    model: object  # a pytree (jax.tree_util.Partial around a plain function)
    observations: list
    memory: object  # None (a named memory, in spec) or a memory pytree
    theta0: np.ndarray  # [p] float64
    log_mask: np.ndarray  # [p] bool
    dtype: object


def _prepare(model, params0, t_obs, observations, dt, memory, quadrature, positive):
    """Every check on the problem, eager (nothing is compiled); the static spec."""
    dt = checks.positive(dt, "dt")
    quadrature = checks.choice(quadrature, "quadrature", QUADRATURES)
    memory = checks.memory(memory)
    t_obs = checks.observation_times(t_obs)
    obs = _check_observations(observations, len(t_obs))
    leaves, treedef, flags = _check_params(params0, positive)
    out = _call_model(model, params0)
    scene = out[0]
    # the memory model against the starting scene (e.g. Lubrication refuses a zero gap), eager
    as_memory(out[2] if len(out) == 3 else memory).check_scene(scene, "eager")
    for i, o in enumerate(obs):
        o.check_scene(scene, f"observations[{i}]")
    n_obs = sum(o.count(scene.n) for o in obs)
    p = sum(a.size for a in leaves)
    if n_obs <= p:
        raise ValueError(f"need more observations ({n_obs}) than parameters ({p})")
    outputs = tuple(k for k in ("X", "U") if any(
        getattr(o, "_output", "X") == k for o in obs))
    spec = _Spec(treedef, tuple(a.shape for a in leaves), flags, t_obs, dt,
                 memory if isinstance(memory, str) else None, quadrature, outputs, n_obs)
    theta0 = np.concatenate([(np.log(a) if pos else a).astype(np.float64).ravel()
                             for a, pos in zip(leaves, flags, strict=True)])
    log_mask = np.concatenate([np.full(a.size, pos) for a, pos in zip(leaves, flags,
                                                                         strict=True)])
    if isinstance(model, jax.tree_util.Partial) or jax.tree.structure(model).num_nodes > 1:
        model_tree = model
    else:
        model_tree = jax.tree_util.Partial(model)
    return _Problem(spec, model_tree, obs, None if isinstance(memory, str) else memory,
                    theta0, log_mask, scene.dtype)


def _start_points(theta0, log_mask, n_starts, start_spread, seed):
    """[n_starts, p]: θ0 first, then log-uniform factors in [1/spread, spread] on the
    positive coordinates (the others keep their initial value)."""
    rng = np.random.default_rng(seed)
    jitter = rng.uniform(-1.0, 1.0, (n_starts - 1, theta0.size)) * math.log(start_spread)
    return np.concatenate([theta0[None], theta0 + jitter * log_mask])


# --------------------------------------------------------------------------- public


def fit_model(model, params0, t_obs, observations, *, dt=0.01, memory="adhesion",
              quadrature="exact", method="gauss-newton", positive=None, n_starts=1,
              maxiter=None, xtol=1e-8, start_spread=2.0, seed=0, start_batch=1):
    """Fit any parameters of a model to observations by least squares.

    ``model(params)`` builds the initial state and the force (and optionally the memory
    model) from a pytree of parameters; the fit simulates it to the times ``t_obs`` (landed
    on exactly) and compares the frames with each observation. See the module
    ``jgranular._fit`` for the loss, the solvers and the standard errors.

    Args:
      model: ``params -> (scene, force)`` or ``(scene, force, memory)``, traceable (it is
        called once eagerly with ``params0`` for the checks, then inside ``jit``). A plain
        function compiles once per function object; to fit new data with the same model
        without recompiling, keep the function and pass the data through ``observations``
        (or pass a ``jax.tree_util.Partial`` whose arguments are arrays).
      params0: the starting guess, any pytree of real scalars or arrays.
      t_obs: observation times [T], increasing, in [0, ∞) with the last > 0.
      observations: a :class:`Positions`, :class:`Velocities` or :class:`Density` with T
        rows, or a list of them (each with its ``sigma``: the residuals are divided by it).
      dt: largest simulation step.
      memory: the memory model when ``model`` returns none: a registered name ("adhesion",
        "lagrangian", ...) or a memory-model instance (anything :func:`simulate` accepts).
      quadrature: force quadrature (``"exact"`` for the true derivative in a switching time).
      method: "gauss-newton", "levenberg-marquardt", "lbfgs", "adam"; or an
        ``optax.GradientTransformation`` (run on the loss); or a jaxopt least-squares solver
        class or factory called as ``method(residual_fun=...)``.
      positive: None (no constraint), True (all leaves), or a pytree of bools shaped like
        ``params0``: the True leaves must start > 0 and are fitted as θ = log φ.
      n_starts: number of starting points: ``params0`` and n_starts − 1 random ones (the
        positive leaves multiplied by log-uniform factors in [1/start_spread,
        start_spread]); the fit with the smallest final loss is kept.
      maxiter: most solver steps per start; None: 50 (Gauss–Newton, Levenberg–Marquardt),
        100 (L-BFGS), 500 (Adam, or any method object).
      xtol: stop when no θ coordinate of the proposed step exceeds it.
      start_spread: see ``n_starts``.
      seed: seed of the random starts.
      start_batch: starts run ``start_batch`` at a time under ``vmap``; None: all at once;
        1 (default): one after another.

    Returns:
      :class:`FitModelResult`.

    Raises:
      TypeError, ValueError: bad arguments or observations, named in the message, before
        anything is compiled.

    >>> import numpy as np, jgranular as jg
    >>> scene, t = jg.two_blocks(40), np.linspace(0.2, 3.0, 15)
    >>> def model(p):
    ...     return scene, jg.SwitchingForce(p["alpha"], p["t_star"])
    >>> X = jg.simulate(*model({"alpha": 0.5, "t_star": 1.0}), 3.0, 0.01, save_at=t).X[1:]
    >>> res = jg.fit_model(model, {"alpha": 0.3, "t_star": 0.7}, t, jg.Positions(X),
    ...                    positive=True, method="levenberg-marquardt")
    >>> {k: round(float(v), 4) for k, v in res.params.items()}
    {'alpha': 0.5, 't_star': 1.0}
    """
    method = _method_key(method)
    n_starts = checks.positive(n_starts, "n_starts", integer=True)
    start_spread = checks.positive(start_spread, "start_spread")
    if start_spread < 1:
        raise ValueError(f"start_spread must be >= 1, got {start_spread}")
    start_batch = n_starts if start_batch is None else min(
        checks.positive(start_batch, "start_batch", integer=True), n_starts)
    xtol = checks.positive(xtol, "xtol")
    if maxiter is None:
        maxiter = _DEFAULT_MAXITER.get(method, 500) if isinstance(method, str) else 500
    maxiter = checks.positive(maxiter, "maxiter", integer=True)
    prob = _prepare(model, params0, t_obs, observations, dt, memory, quadrature, positive)

    theta0s = _start_points(prob.theta0, prob.log_mask, n_starts, start_spread, seed)
    theta, k, converged, hist, r, J = _fit_starts(
        jnp.asarray(theta0s, prob.dtype), prob.model, prob.observations, prob.memory,
        spec=prob.spec, method=method, maxiter=maxiter, xtol=xtol, start_batch=start_batch)
    return _result(prob, theta, int(k), bool(converged), hist, r, J)


def _result(prob, theta, k, converged, hist, r, J):
    """The result, on the host (numpy: no small eager programs to compile)."""
    spec, dtype = prob.spec, prob.dtype
    theta_np = np.asarray(theta, np.float64)
    dphi = np.where(prob.log_mask, np.exp(theta_np), 1.0)
    cov = _covariance(r, J, dphi)
    # a flat direction (e.g. t* while the release 2t* lies after the last observation) stops
    # every solver: a stationary point, but not an estimate
    J = np.asarray(J)
    converged = converged and bool(np.all(np.isfinite(J))) and bool(
        np.linalg.cond(J) <= 1 / np.sqrt(np.finfo(dtype).eps))
    hist = np.asarray(hist)[: k + 1]
    r = np.asarray(r)
    # the natural parameters from θ as the device had them (θ in the problem's dtype)
    params = _natural_np(np.asarray(theta), spec, dtype)
    stderr = _natural_np(_stderr(cov), spec._replace(positive=(False,) * len(spec.shapes)),
                         dtype)
    history = {"loss": 2 * hist[:, -1], "params": _natural_np(hist[:, :-1], spec, dtype)}
    return FitModelResult(params=params, stderr=stderr,
                          loss=jnp.asarray(np.sum(np.square(r)), dtype), n_iter=k,
                          converged=converged, history=history, n_obs=spec.n_obs,
                          covariance=cov)


def _grid_losses(model, params_grid, t_obs, observations, *, dt, memory, quadrature,
                 positive):
    """The loss (χ²/n_obs) at each of G parameter points [G] (numpy), simulated 16 at a time.

    ``params_grid``: a pytree shaped like the model's parameters with a leading axis [G] on
    every leaf."""
    leaves = jax.tree.leaves(params_grid)
    G = np.shape(leaves[0])[0]
    points = [jax.tree.map(lambda v, i=i: np.asarray(v, np.float64)[i], params_grid)
              for i in range(G)]
    prob = _prepare(model, points[0], t_obs, observations, dt, memory, quadrature, positive)
    flat = np.stack([np.asarray(ravel_pytree(pt)[0], np.float64) for pt in points])
    thetas = np.where(prob.log_mask, np.log(np.where(prob.log_mask, flat, 1.0)), flat)
    return np.asarray(_losses(jnp.asarray(thetas, prob.dtype), prob.model, prob.observations,
                              prob.memory, spec=prob.spec))


# --------------------------------------------------------------------------- model choice


class MemoryComparison(NamedTuple):
    """The outcome of :func:`compare_memory`.

    Attributes:
      memories: the memory models compared (as given).
      fits: a :class:`FitModelResult` for each.
      chi2: χ² = Σ ((model − data)/σ)² at each estimate [M] (numpy).
      aic: Akaike's criterion χ² + 2p [M].
      bic: the Bayesian (Schwarz) criterion χ² + p·ln(n_obs) [M].
      best: index of the smallest AIC (with p the same for all models, also the smallest
        χ² and BIC).
    """

    memories: tuple
    fits: tuple
    chi2: np.ndarray
    aic: np.ndarray
    bic: np.ndarray
    best: int

    def table(self):
        """The comparison as text: one row per memory model, ΔAIC from the best."""
        lines = [f"{'memory':>12s} {'loss':>10s} {'chi2':>12s} {'AIC':>12s} {'dAIC':>10s} "
                 f"{'BIC':>12s} {'conv':>5s}"]
        for i, mem in enumerate(self.memories):
            f = self.fits[i]
            lines.append(f"{str(mem):>12s} {float(f.loss):10.4g} {self.chi2[i]:12.6g} "
                         f"{self.aic[i]:12.6g} {self.aic[i] - self.aic[self.best]:10.4g} "
                         f"{self.bic[i]:12.6g} {str(f.converged):>5s}")
        return "\n".join(lines)


def compare_memory(model, params0, t_obs, observations, *, memories=MEMORIES, **fit_kwargs):
    """Fit the same model under each memory model and rank them by an information criterion.

    Each memory model gets its own :func:`fit_model` (same ``params0``, observations and
    options). Under a Gaussian likelihood with the observations' σ (taken as the true noise
    levels: set them), −2 log L = χ² + const, the constant being the same for all the
    memory models, so the criteria are AIC = χ² + 2p and BIC = χ² + p·ln(n_obs), with p the
    number of fitted numbers (the same for every memory model here: the ranking is by χ²,
    and ΔAIC says by how much; ΔAIC > 10 is decisive by the usual rule).

    Which data can tell them apart: on two equal blocks under the switching force, the
    models all give the same trajectory up to a reparametrisation (for instance, without
    memory, ``memory="none"``, t* = 2 mimics adhesion with t* = 1: the blocks separate
    at the same time), so only unequal blocks, or a heterogeneous scene, discriminate.

    Args:
      model, params0, t_obs, observations: as in :func:`fit_model`; ``model`` must return
        (scene, force), with no memory of its own.
      memories: the memory models to compare (names or memory-model pytrees).
      **fit_kwargs: passed to :func:`fit_model` (dt, quadrature, method, positive, ...).

    Returns:
      :class:`MemoryComparison`; ``.table()`` formats it.

    >>> import numpy as np, jgranular as jg
    >>> scene, t = jg.two_blocks(30, lengths=(1.0, 0.5)), np.linspace(0.2, 3.0, 15)
    >>> def model(p):
    ...     return scene, jg.SwitchingForce(p[0], p[1])
    >>> X = jg.simulate(*model((0.5, 1.0)), 3.0, 0.01, save_at=t, memory="lagrangian").X[1:]
    >>> cmp = jg.compare_memory(model, (0.4, 0.9), t, jg.Positions(X, sigma=1e-3),
    ...                         memories=("adhesion", "lagrangian"), positive=True,
    ...                         method="levenberg-marquardt")
    >>> cmp.memories[cmp.best]
    'lagrangian'
    """
    if "memory" in fit_kwargs:
        raise TypeError("compare_memory takes memories=, not memory=")
    memories = (memories,) if isinstance(memories, str) else tuple(memories)
    if len(memories) < 1:
        raise ValueError("memories must name at least one memory model")
    for i, mem in enumerate(memories):
        checks.memory(mem, f"memories[{i}]")
    out = _call_model(model, params0)
    if len(out) == 3:
        raise ValueError("compare_memory needs a model that returns (scene, force): the memory "
                         "model is what it varies")
    fits = tuple(fit_model(model, params0, t_obs, observations, memory=mem, **fit_kwargs)
                 for mem in memories)
    chi2 = np.array([f.chi2 for f in fits])
    p = np.array([f.n_params for f in fits])
    n = np.array([f.n_obs for f in fits])
    aic = chi2 + 2 * p
    bic = chi2 + p * np.log(n)
    finite = np.where(np.isfinite(aic), aic, np.inf)
    return MemoryComparison(memories, fits, chi2, aic, bic, int(np.argmin(finite)))
