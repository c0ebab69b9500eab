"""External forces f(t, x) and their integrals over one time step.

A step from t0 to t1 = t0 + h keeps f at the positions X of the step's start and needs two
integrals of it: the velocity impulse ``dU = ∫ f ds`` and the position term
``dZ = ∫ (t1 − s) f ds``, so that the free flight is ``Z = X + h·U_free + dZ`` and
``U_free ← U_free + dU``. ``quadrature`` chooses how they are computed:

- ``"exact"``: exact in time for piecewise-constant-in-time forces (the step is split at the
  switching time t*); for a :class:`FunctionForce`, which has no closed form, the same as
  ``"midpoint"``.
- ``"left"``: the paper's left rectangle, ``dU = h f(t0, X)``, ``dZ = 0``. First order. With a
  boolean switch in time, ∂/∂t* of the result is identically 0: the switch is tested at grid
  times only, and moving t* a little changes no test.
- ``"midpoint"``: ``f`` at ``(t0 + h/2, X + h/2·U_free)`` (free-flight predictor), ``dU = h f``,
  ``dZ = h² f / 2``: second order for smooth forces. Like ``"left"``, it tests a switch in
  time at one point per step, so for :class:`SwitchingForce` its ∂/∂t* is identically 0 too.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["SwitchingForce", "FunctionForce", "ZeroForce", "QUADRATURES"]

QUADRATURES = ("exact", "left", "midpoint")


def _scalar_leaf(value, name, *, allow_inf):
    if isinstance(value, jax.core.Tracer):
        return value
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a real number, got {value!r}")
    if arr.ndim == 0:
        v = float(arr)
        if math.isnan(v) or (math.isinf(v) and not allow_inf):
            kind = "not NaN" if allow_inf else "finite"
            raise ValueError(f"{name} must be {kind}, got {v}")
    elif not np.all(np.isfinite(arr) | (allow_inf & ~np.isnan(arr))):
        raise ValueError(f"{name} must be {'not NaN' if allow_inf else 'finite'}, got {arr}")
    if isinstance(value, (float, int)):
        return jnp.asarray(float(value))  # weakly typed: follows the scene's dtype
    return jnp.asarray(value)


@jax.tree_util.register_pytree_node_class
class SwitchingForce:
    """The paper's force: compress until t*, then expand.

    f(t, x) = +α for x < x_switch and −α for x ≥ x_switch while t ≤ t*; reversed for t > t*.
    ``alpha``, ``t_star`` and ``x_switch`` are pytree leaves (differentiable, vmappable).
    Use ``t_star=inf`` for a force that never reverses (the heterogeneous test). Through the
    ``"exact"`` quadrature X depends smoothly on α and t*; it depends on ``x_switch`` only
    through which side each particle is on, so ∂X/∂x_switch = 0 almost everywhere.

    >>> import jgranular as jg
    >>> f = jg.SwitchingForce(alpha=0.5, t_star=1.0)
    >>> f(0.5, jnp.array([-1.0, 1.0]))
    Array([ 0.5, -0.5], dtype=float32)
    """

    position_dependent = True

    def __init__(self, alpha, t_star, x_switch=0.0):
        self.alpha = _scalar_leaf(alpha, "alpha", allow_inf=False)
        self.t_star = _scalar_leaf(t_star, "t_star", allow_inf=True)
        self.x_switch = _scalar_leaf(x_switch, "x_switch", allow_inf=True)

    def _side(self, x):
        return jnp.where(x < self.x_switch, 1.0, -1.0).astype(x.dtype)

    def __call__(self, t, x):
        x = jnp.asarray(x)
        sign = jnp.where(t <= self.t_star, 1.0, -1.0)
        return (self.alpha * sign * self._side(x)).astype(x.dtype)

    def step(self, t0, h, X, U_free, quadrature):
        a = self.alpha * self._side(X)
        if quadrature == "exact":
            # time spent after t* inside [t0, t0 + h]
            tau = jnp.minimum(jnp.maximum(t0 + h - self.t_star, 0.0), h)
            return a * (h - 2 * tau), a * (0.5 * h * h - tau * tau)
        t = t0 if quadrature == "left" else t0 + 0.5 * h
        f = jnp.where(t <= self.t_star, a, -a)
        return h * f, (0.0 if quadrature == "left" else 0.5 * h * h) * f

    def tree_flatten(self):
        return (self.alpha, self.t_star, self.x_switch), None

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj.alpha, obj.t_star, obj.x_switch = leaves
        return obj

    def __repr__(self):
        return f"SwitchingForce(alpha={self.alpha}, t_star={self.t_star}, x_switch={self.x_switch})"


@jax.tree_util.register_pytree_node_class
class FunctionForce:
    """A force from any function ``fn(t, x, params) -> [n]`` (vectorised over particles).

    ``params`` is a pytree of leaves (differentiable, vmappable); ``fn`` is static. There is
    no exact step integral: ``quadrature="exact"`` uses the second-order midpoint rule.
    Set ``position_dependent=False`` when ``fn`` ignores ``x``.

    >>> import jgranular as jg
    >>> trap = jg.FunctionForce(lambda t, x, p: -p["k"] * (x - p["c"]), {"k": 1.0, "c": 0.0})
    >>> trap(0.0, jnp.array([1.0]))
    Array([-1.], dtype=float32)
    """

    def __init__(self, fn, params=None, *, position_dependent=True):
        if not callable(fn):
            raise TypeError(f"fn must be callable fn(t, x, params), got {type(fn).__name__}")
        self.fn = fn
        self.params = params
        self.position_dependent = bool(position_dependent)

    def __call__(self, t, x):
        x = jnp.asarray(x)
        return jnp.broadcast_to(jnp.asarray(self.fn(t, x, self.params), x.dtype), x.shape)

    def step(self, t0, h, X, U_free, quadrature):
        if quadrature == "left":
            return h * self(t0, X), 0.0
        f = self(t0 + 0.5 * h, X + 0.5 * h * U_free if self.position_dependent else X)
        return h * f, 0.5 * h * h * f

    def tree_flatten(self):
        return (self.params,), (self.fn, self.position_dependent)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj.fn, obj.position_dependent = aux
        (obj.params,) = leaves
        return obj


@jax.tree_util.register_pytree_node_class
class ZeroForce:
    """No external force: pressureless sticky (or congested) free flight.

    >>> import jgranular as jg
    >>> jg.ZeroForce()(0.0, jnp.ones(2))
    Array([0., 0.], dtype=float32)
    """

    position_dependent = False

    def __call__(self, t, x):
        return jnp.zeros_like(jnp.asarray(x))

    def step(self, t0, h, X, U_free, quadrature):
        return 0.0, 0.0

    def tree_flatten(self):
        return (), None

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        return cls()

    def __repr__(self):
        return "ZeroForce()"
