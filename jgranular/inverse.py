"""Inverse problems for the paper's case: fit a :class:`SwitchingForce` (and optionally initial
data) to observed positions. A thin layer over the general :func:`jgranular.fit_model`
(``jgranular._fit``: solvers, loop, standard errors), which holds what is specific to the
switching force: the parameter names, the refusals below, and the FitResult layout.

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

Solvers and stopping: those of :func:`jgranular.fit_model` (Gauss–Newton from jaxopt,
jaxopt's Levenberg–Marquardt algorithm, L-BFGS and Adam from optax; stop on a step ≤
``xtol``).

Standard errors: ``σ̂² (JᵀJ)⁻¹`` with ``σ̂² = RSS / (n_obs − n_params)``, J the Jacobian of the
raw residuals at the estimate (``jax.jacfwd``) with respect to θ, mapped to φ by the delta
method (``se(φ) = |dφ/dθ| se(θ)``, i.e. ``φ·se(θ)`` for the log ones). They assume i.i.d.
noise and a model that is smooth near the estimate (no contact event changing with φ there).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks as checks
from . import _fit
from ._fit import METHODS, _import_jaxopt, _method_key
from ._forces import QUADRATURES, SwitchingForce
from ._observations import Positions, Velocities
from ._scene import Scene
from ._simulate import MEMORIES

__all__ = ["FitResult", "fit", "loss_landscape", "METHODS"]

_FORCE_PARAMS = ("alpha", "t_star")
_SCENE_PARAMS = {"gap": ("gap",), "U0": ("U0_left", "U0_right")}
_LOG_PARAMS = frozenset({"alpha", "t_star", "gap"})
_import_jaxopt = _import_jaxopt  # re-exported: the tests import it from here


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


@jax.tree_util.register_pytree_node_class
class _SwitchingModel:
    """``params -> (scene, force)`` for ``fit``: params is a tuple in the order of ``names``;
    what is not fitted comes from the initial scene and force. A pytree (the names static),
    so that new data or initial values reuse the compiled fit."""

    def __init__(self, names, scene, force, left, gap0):
        self.names, self.scene, self.force, self.left, self.gap0 = (names, scene, force, left,
                                                                    gap0)

    def __call__(self, params):
        params = dict(zip(self.names, params, strict=True))
        f = self.force
        force = SwitchingForce(params.get("alpha", f.alpha), params.get("t_star", f.t_star),
                               f.x_switch)
        scene = self.scene
        X0, U0 = scene.X0, scene.U0
        if "gap" in params:
            X0 = X0 + jnp.where(self.left, -0.5, 0.5) * (params["gap"] - self.gap0)
        if "U0_left" in params:
            U0 = jnp.where(self.left, params["U0_left"], params["U0_right"])
        return scene.replace(X0=X0, U0=U0), force

    def tree_flatten(self):
        return (self.scene, self.force, self.left, self.gap0), self.names

    @classmethod
    def tree_unflatten(cls, names, leaves):
        return cls(names, *leaves)


# jit-traced, so the constructors skip their eager checks: a diverged fit (α = inf) comes
# back with converged=False instead of raising in SwitchingForce
_call_unchecked = jax.jit(lambda model, params: model(params))


# --------------------------------------------------------------------------- validation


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
    t_obs = checks.observation_times(t_obs)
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
        checks.choice(v, "fit_scene entries", tuple(_SCENE_PARAMS))
    return tuple(n for key in _SCENE_PARAMS if key in requested for n in _SCENE_PARAMS[key])


def _force_names(fit_force, quadrature):
    requested = (fit_force,) if isinstance(fit_force, str) else tuple(fit_force)
    if "x_switch" in requested:
        raise ValueError(
            "fit_force cannot include 'x_switch': X depends on it only through the boolean "
            "side test, so the loss is piecewise constant in it and its gradient is 0 almost "
            "everywhere; hold it fixed in init_force and compare fits at a few values instead")
    for v in requested:
        checks.choice(v, "fit_force entries", _FORCE_PARAMS)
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
    memory = checks.choice(memory, "memory", MEMORIES)
    quadrature = checks.choice(quadrature, "quadrature", QUADRATURES)
    names = _force_names(fit_force, quadrature) + _scene_names(fit_scene)
    if not names:
        raise ValueError("nothing to fit: fit_force and fit_scene are both empty")
    dt = checks.positive(dt, "dt")
    u_weight = checks.positive(u_weight, "u_weight")
    n_starts = checks.positive(n_starts, "n_starts", integer=True)
    method = _method_key(method)
    if maxiter is not None:
        checks.positive(maxiter, "maxiter", integer=True)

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

    model = _SwitchingModel(names, scene, init_force, jnp.asarray(left),
                            jnp.asarray(gap0, scene.dtype))
    observations = [Positions(X_obs, particles)]
    if U_obs is not None:
        observations.append(Velocities(U_obs, particles, sigma=1.0 / u_weight))
    res = _fit.fit_model(
        model, tuple(init[n] for n in names), t_obs, observations, dt=dt, memory=memory,
        quadrature=quadrature, method=method, positive=tuple(n in _LOG_PARAMS for n in names),
        n_starts=n_starts, maxiter=maxiter, xtol=xtol, start_spread=start_spread, seed=seed,
        start_batch=start_batch)
    return _result(model, names, res)


def _result(model, names, res):
    dtype = model.scene.dtype
    scene, force = _call_unchecked(model, res.params)
    natural = dict(zip(names, res.params, strict=True))
    se = dict(zip(names, res.stderr, strict=True))
    stderr = jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(force),
        [jnp.asarray(se.get(leaf, 0.0), dtype) for leaf in ("alpha", "t_star", "x_switch")])
    history = {"loss": res.history["loss"],
               **{n: np.asarray(v) for n, v in zip(names, res.history["params"], strict=True)}}
    scene_names = [n for n in names if n not in _FORCE_PARAMS]
    return FitResult(
        force=force, stderr=stderr, loss=res.loss, n_iter=res.n_iter, converged=res.converged,
        history=history, scene=scene, scene_params={n: natural[n] for n in scene_names},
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
    memory = checks.choice(memory, "memory", MEMORIES)
    quadrature = checks.choice(quadrature, "quadrature", QUADRATURES)
    dt = checks.positive(dt, "dt")
    u_weight = checks.positive(u_weight, "u_weight")
    t_obs, particles, X_obs, U_obs = _check_data(scene, t_obs, particles, X_obs, U_obs)
    grids = []
    for name, values in (("alphas", alphas), ("t_stars", t_stars)):
        v = np.atleast_1d(np.asarray(values, np.float64))
        if v.ndim != 1 or not np.all(np.isfinite(v) & (v > 0)):
            raise ValueError(f"{name} must be a 1-D array of positive finite values, got {values}")
        grids.append(v)
    A, S = np.meshgrid(*grids, indexing="ij")
    model = _SwitchingModel(_FORCE_PARAMS, scene, force, jnp.zeros(scene.n, bool),
                            jnp.asarray(0.0, scene.dtype))
    observations = [Positions(X_obs, particles)]
    if U_obs is not None:
        observations.append(Velocities(U_obs, particles, sigma=1.0 / u_weight))
    losses = _fit._grid_losses(model, (A.ravel(), S.ravel()), t_obs, observations, dt=dt,
                               memory=memory, quadrature=quadrature, positive=(True, True))
    return losses.reshape(A.shape)

