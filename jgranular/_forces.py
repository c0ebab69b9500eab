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

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from ._checks import leaf_values, named_leaves, scalar_dtype, scalar_leaf

__all__ = ["Force", "SwitchingForce", "FunctionForce", "ZeroForce", "gravity", "QUADRATURES"]

QUADRATURES = ("exact", "left", "midpoint")


class Force:
    """The protocol every force follows (subclass it for a force of your own).

    A force is a pytree whose leaves are its parameters (differentiable, vmappable) and:

    - ``position_dependent``: False when f ignores x (lets the lagrangian model skip the
      per-step projection);
    - ``__call__(t, x)``: f at time t and positions x [n];
    - ``step(t0, h, X, U_free, quadrature)``: the two integrals ``(dU, dZ)`` of a step
      (module docstring);
    - ``check(dtype, validate)``: raise ValueError/TypeError, naming the leaf, for leaves
      that cannot work with a scene of ``dtype`` (``validate`` as in ``jg.simulate``).
    """

    position_dependent = True

    def __call__(self, t, x):
        raise NotImplementedError

    def step(self, t0, h, X, U_free, quadrature):
        raise NotImplementedError

    def check(self, dtype, validate):
        leaf_values(named_leaves(self, "force"), validate)


def _pytree(cls, data, meta=()):
    """Register a frozen dataclass as a pytree with leaves ``data`` and static ``meta``.

    Unflattening bypasses ``__init__`` (JAX rebuilds pytrees with tracers and sentinels).
    """
    def flatten(obj):
        return tuple(getattr(obj, k) for k in data), tuple(getattr(obj, k) for k in meta)

    def unflatten(aux, leaves):
        obj = object.__new__(cls)
        for k, v in zip(data + meta, tuple(leaves) + tuple(aux)):
            object.__setattr__(obj, k, v)
        return obj

    def flatten_with_keys(obj):
        leaves, aux = flatten(obj)
        return [(jax.tree_util.GetAttrKey(k), v) for k, v in zip(data, leaves)], aux

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


@dataclasses.dataclass(frozen=True, eq=False)
class SwitchingForce(Force):
    """The paper's force: compress until t*, then expand.

    f(t, x) = +α for x < x_switch and −α for x ≥ x_switch while t ≤ t*; reversed for t > t*.
    ``alpha``, ``t_star`` and ``x_switch`` are pytree leaves (differentiable, vmappable).
    Use ``t_star=inf`` for a force that never reverses (the heterogeneous test). Through the
    ``"exact"`` quadrature X depends smoothly on α and t*; it depends on ``x_switch`` only
    through which side each particle is on, so ∂X/∂x_switch = 0 almost everywhere.

    >>> import jgranular as jg
    >>> f = jg.SwitchingForce(alpha=0.5, t_star=1.0)
    >>> f(0.5, jnp.array([-1.0, 1.0])).tolist()
    [0.5, -0.5]
    """

    alpha: jax.Array
    t_star: jax.Array
    x_switch: jax.Array = 0.0

    def __post_init__(self):
        for name, inf in (("alpha", False), ("t_star", True), ("x_switch", True)):
            object.__setattr__(self, name, scalar_leaf(getattr(self, name), name, allow_inf=inf))

    def check(self, dtype, validate):
        leaves = [(f"force.{k}", getattr(self, k)) for k in ("alpha", "t_star", "x_switch")]
        for name, v in leaves:
            scalar_dtype(v, name, dtype)
        leaf_values(leaves, validate, finite=("force.alpha",))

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

    def __repr__(self):
        return f"SwitchingForce(alpha={self.alpha}, t_star={self.t_star}, x_switch={self.x_switch})"


_pytree(SwitchingForce, ("alpha", "t_star", "x_switch"))


@dataclasses.dataclass(frozen=True, eq=False)
class FunctionForce(Force):
    """A force from any function ``fn(t, x, params) -> [n]`` (vectorised over particles).

    ``params`` is a pytree of leaves (differentiable, vmappable); ``fn`` is static. There is
    no exact step integral: ``quadrature="exact"`` uses the second-order midpoint rule.
    Set ``position_dependent=False`` when ``fn`` ignores ``x``.

    >>> import jgranular as jg
    >>> trap = jg.FunctionForce(lambda t, x, p: -p["k"] * (x - p["c"]), {"k": 1.0, "c": 0.0})
    >>> trap(0.0, jnp.array([1.0])).tolist()
    [-1.0]
    """

    fn: Callable
    params: Any = None
    position_dependent: bool = dataclasses.field(default=True, kw_only=True)

    def __post_init__(self):
        if not callable(self.fn):
            raise TypeError(f"fn must be callable fn(t, x, params), got {type(self.fn).__name__}")
        object.__setattr__(self, "position_dependent", bool(self.position_dependent))

    def check(self, dtype, validate):
        leaf_values(named_leaves(self.params, "force.params"), validate)

    def __call__(self, t, x):
        x = jnp.asarray(x)
        return jnp.broadcast_to(jnp.asarray(self.fn(t, x, self.params), x.dtype), x.shape)

    def step(self, t0, h, X, U_free, quadrature):
        if quadrature == "left":
            return h * self(t0, X), 0.0
        f = self(t0 + 0.5 * h, X + 0.5 * h * U_free if self.position_dependent else X)
        return h * f, 0.5 * h * h * f



_pytree(FunctionForce, ("params",), ("fn", "position_dependent"))


@dataclasses.dataclass(frozen=True, eq=False)
class ZeroForce(Force):
    """No external force: pressureless sticky (or congested) free flight.

    >>> import jgranular as jg
    >>> jg.ZeroForce()(0.0, jnp.ones(2)).tolist()
    [0.0, 0.0]
    """

    position_dependent = False

    def __call__(self, t, x):
        return jnp.zeros_like(jnp.asarray(x))

    def step(self, t0, h, X, U_free, quadrature):
        return 0.0, 0.0

    def __repr__(self):
        return "ZeroForce()"


_pytree(ZeroForce, ())


def _gravity(t, x, g):
    return jnp.zeros_like(x) - g


def gravity(g=1.0):
    """A uniform force −g (towards −x, the floor of ``jg.column``): a
    :class:`FunctionForce` blind to positions, whose step integrals are exact (the midpoint
    rule is exact for a constant), with ``g`` its differentiable leaf ``params``.

    >>> import jgranular as jg
    >>> jg.gravity(2.0)(0.0, jnp.zeros(2)).tolist()
    [-2.0, -2.0]
    """
    return FunctionForce(_gravity, scalar_leaf(g, "g", allow_inf=False),
                         position_dependent=False)
