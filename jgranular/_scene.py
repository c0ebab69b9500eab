"""The initial state: a pytree of particle arrays, its validation, and the paper's scenes."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Scene", "two_blocks", "heterogeneous", "from_density"]


def _project(X0, m, rho_max):
    """``jg.project``, jit-compiled (op by op, the first call took seconds)."""
    global _project_jit
    if _project_jit is None:
        from ._projection import project

        _project_jit = jax.jit(project)
    return _project_jit(X0, m, rho_max)


_project_jit = None


def _is_weak(v):
    """True for weakly typed values (Python numbers, jnp.asarray(1.0)): they follow the other
    operand's dtype instead of promoting it."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return True
    aval = getattr(v, "aval", None)
    return bool(getattr(aval if aval is not None else v, "weak_type", False))


def _is_concrete(*xs):
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


@jax.tree_util.register_pytree_node_class
class Scene:
    """Lagrangian initial data of n particles, sorted by position.

    Attributes:
      m: masses [n], positive.
      X0: initial positions [n], sorted.
      U0: initial velocities [n].
      rho_max: maximal density ρ* carried by each particle: None (ρ* = 1, no array is
        stored), a scalar, or [n]. ``inf`` removes the spacing constraint (pressureless
        sticky particles). ρ* is a Lagrangian label: it travels with its particle.

    All array attributes are pytree leaves, so a Scene can be differentiated (w.r.t. ``X0``,
    ``U0``) and vmapped. Concrete inputs are validated on construction (sorted, finite,
    m > 0, ρ* > 0, spacing compatible with ρ*); traced inputs are not (see
    ``simulate(..., validate="checkify")``).

    ``project=True`` replaces X0 by its mass-weighted projection onto the admissible set
    (``jg.project``) before validating: overlapping particles (initial density above ρ*)
    are pushed apart by the least mass-weighted displacement, and an X0 out of order is put
    in order the same way (as a sticky collision would). It works on traced inputs too.

    >>> import jgranular as jg
    >>> s = jg.Scene(m=[0.5, 0.5], X0=[0.0, 1.0], U0=[1.0, -1.0])
    >>> s.n
    2
    """

    __slots__ = ("m", "X0", "U0", "rho_max")

    def __init__(self, m, X0, U0, rho_max=None, *, project=False):
        if _is_concrete(m, X0, U0, rho_max):
            m, X0, U0, rho_max = _checked_arrays(m, X0, U0, rho_max)
            if project:
                X0 = _project(X0, m, rho_max)
            validate_scene_values(m, X0, U0, rho_max)
        else:  # traced: no value checks, but the same arrays and the same projection
            m, X0, U0 = jnp.asarray(m), jnp.asarray(X0), jnp.asarray(U0)
            rho_max = None if rho_max is None else jnp.asarray(rho_max)
            if project:
                X0 = _project(X0, m, rho_max)
        self.m, self.X0, self.U0, self.rho_max = m, X0, U0, rho_max

    @property
    def n(self) -> int:
        return int(np.shape(self.X0)[-1])

    @property
    def dtype(self):
        return jnp.asarray(self.X0).dtype

    @property
    def mass(self):
        """Total mass."""
        return jnp.sum(self.m, axis=-1)

    def replace(self, **changes):
        """A copy with some fields replaced (validated like a new Scene)."""
        fields = {k: getattr(self, k) for k in self.__slots__}
        fields.update(changes)
        return Scene(**fields)

    def tree_flatten(self):
        return (self.m, self.X0, self.U0, self.rho_max), None

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj.m, obj.X0, obj.U0, obj.rho_max = leaves
        return obj

    def __repr__(self):
        rho = "1" if self.rho_max is None else f"array{np.shape(self.rho_max)}"
        return f"Scene(n={self.n}, dtype={self.dtype}, rho_max={rho})"


def _checked_arrays(m, X0, U0, rho_max):
    arrays = {"m": m, "X0": X0, "U0": U0}
    if rho_max is not None:
        arrays["rho_max"] = rho_max
    np_arrays = {}
    for name, value in arrays.items():
        a = np.asarray(value)
        if a.dtype.kind not in "fiu":
            raise TypeError(f"Scene.{name} must be a real array, got dtype {a.dtype}")
        np_arrays[name] = a
    float_dtypes = {
        np.dtype(v.dtype).name for v in arrays.values()
        if hasattr(v, "dtype") and np.dtype(v.dtype).kind == "f"
    }
    if len(float_dtypes) > 1:
        raise TypeError(f"Scene arrays have mixed dtypes {sorted(float_dtypes)}; cast them to one")
    dtype = jnp.result_type(float_dtypes.pop()) if float_dtypes else jnp.result_type(float)
    out = {k: jnp.asarray(v, dtype=dtype) for k, v in arrays.items()}
    n = out["X0"].shape
    if out["X0"].ndim != 1 or n[0] < 1:
        raise ValueError(f"Scene.X0 must be a non-empty 1-D array, got shape {out['X0'].shape}")
    for name in ("m", "U0"):
        if out[name].shape != n:
            raise ValueError(f"Scene.{name} must have the shape of X0 {n}, got {out[name].shape}")
    if "rho_max" in out and out["rho_max"].shape not in ((), n):
        raise ValueError(
            f"Scene.rho_max must be a scalar or have the shape of X0 {n}, "
            f"got {out['rho_max'].shape}"
        )
    return out["m"], out["X0"], out["U0"], out.get("rho_max")


def spacing_slack(X0, m, rho_max):
    """(X_{i+1} − X_i) − (minimal spacing), and the round-off tolerance for it. numpy, [n−1]."""
    X = np.asarray(X0, np.float64)
    w = np.asarray(m, np.float64) / (1.0 if rho_max is None else np.asarray(rho_max, np.float64))
    w = np.broadcast_to(w, X.shape)
    slack = np.diff(X) - 0.5 * (w[1:] + w[:-1])
    eps = np.finfo(np.asarray(X0).dtype).eps
    scale = np.max(np.abs(X), initial=0.0) + np.sum(w[np.isfinite(w)])
    return slack, 64 * eps * max(scale, 1e-300)


def validate_scene_values(m, X0, U0, rho_max):
    """Eager checks on concrete arrays; raises ValueError naming the field and the value."""
    for name, a in (("m", m), ("X0", X0), ("U0", U0)):
        a = np.asarray(a)
        bad = ~np.isfinite(a)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"Scene.{name} must be finite; {name}[{i}] = {a[i]}")
    mm = np.asarray(m)
    if (mm <= 0).any():
        i = int(np.argmax(mm <= 0))
        raise ValueError(f"Scene.m must be positive; m[{i}] = {mm[i]}")
    if rho_max is not None:
        r = np.asarray(rho_max)
        if np.isnan(r).any() or (r <= 0).any():
            i = int(np.argmax(np.isnan(r) | (r <= 0))) if r.ndim else 0
            v = r.reshape(-1)[i]
            raise ValueError(f"Scene.rho_max must be positive (inf allowed); rho_max[{i}] = {v}")
    X = np.asarray(X0)
    if X.size > 1:
        d = np.diff(X)
        if (d < 0).any():
            i = int(np.argmax(d < 0))
            raise ValueError(
                f"Scene.X0 must be sorted; X0[{i}] = {X[i]} > X0[{i + 1}] = {X[i + 1]}"
            )
        slack, tol = spacing_slack(X0, m, rho_max)
        if (slack < -tol).any():
            i = int(np.argmin(slack))
            raise ValueError(
                f"Scene.X0 violates the maximal density: particles {i} and {i + 1} are "
                f"{d[i]:.6g} apart, less than the compressed spacing {d[i] - slack[i]:.6g} "
                "(initial density above rho_max); pass project=True to project X0 onto the "
                "admissible set first"
            )


def check_scene_structure(scene):
    """Dtype and shape checks that need no values, so they hold for traced scenes too.

    A Scene rebuilt by ``jax.tree_util`` (``tree_map``, ``tree_unflatten``) skips
    ``__init__``; without these checks a float32 ``m`` beside a float64 ``X0`` reports a
    false density violation and a wrong shape fails deep inside the scan.
    """
    fields = [("m", scene.m), ("X0", scene.X0), ("U0", scene.U0)]
    if scene.rho_max is not None:
        fields.append(("rho_max", scene.rho_max))
    dtypes = {}
    for name, v in fields:
        if name == "rho_max" and isinstance(v, (int, float)) and not isinstance(v, bool):
            continue  # a Python number: weakly typed, follows the scene
        if not hasattr(v, "dtype") or not hasattr(v, "shape"):
            raise TypeError(f"Scene.{name} must be an array, got {type(v).__name__}")
        if not jnp.issubdtype(v.dtype, jnp.floating):
            raise TypeError(f"Scene.{name} must be a float array, got dtype {v.dtype}")
        if not (name == "rho_max" and _is_weak(v)):
            dtypes[name] = np.dtype(v.dtype)
    if len(set(dtypes.values())) > 1:
        found = ", ".join(f"{k}: {v.name}" for k, v in dtypes.items())
        raise TypeError(f"Scene arrays have mixed dtypes ({found}); cast them to one")
    shape = np.shape(scene.X0)
    if len(shape) != 1 or shape[0] < 1:
        raise ValueError(f"Scene.X0 must be a non-empty 1-D array, got shape {shape}")
    for name in ("m", "U0"):
        got = np.shape(getattr(scene, name))
        if got != shape:
            raise ValueError(f"Scene.{name} must have the shape of X0 {shape}, got {got}")
    if scene.rho_max is not None and np.shape(scene.rho_max) not in ((), shape):
        raise ValueError(
            f"Scene.rho_max must be a scalar or have the shape of X0 {shape}, "
            f"got {np.shape(scene.rho_max)}"
        )


def checkify_scene_values(m, X0, U0, rho_max):
    """The checks of :func:`validate_scene_values` as ``jax.experimental.checkify`` checks,
    for traced scenes (the caller must functionalize them with ``checkify.checkify``)."""
    from jax.experimental import checkify

    for name, a in (("m", m), ("X0", X0), ("U0", U0)):
        bad = ~jnp.isfinite(a)
        i = jnp.argmax(bad)
        checkify.check(~jnp.any(bad), f"Scene.{name} must be finite; {name}[{{}}] = {{}}", i, a[i])
    i = jnp.argmin(m)
    checkify.check(jnp.all(m > 0), "Scene.m must be positive; m[{}] = {}", i, m[i])
    if rho_max is not None:
        r = jnp.reshape(rho_max, (-1,))
        bad = jnp.isnan(r) | (r <= 0)
        i = jnp.argmax(bad)
        checkify.check(~jnp.any(bad), "Scene.rho_max must be positive (inf allowed); "
                       "rho_max[{}] = {}", i, r[i])
    if X0.shape[-1] > 1:
        d = jnp.diff(X0)
        i = jnp.argmin(d)
        checkify.check(jnp.all(d >= 0), "Scene.X0 must be sorted; X0[{}] = {} > X0[{}] = {}",
                       i, X0[i], i + 1, X0[i + 1])
        w = jnp.broadcast_to(m if rho_max is None else m / rho_max, X0.shape)
        slack = d - 0.5 * (w[1:] + w[:-1])
        finite_w = jnp.where(jnp.isfinite(w), w, jnp.zeros_like(w))
        scale = jnp.max(jnp.abs(X0)) + jnp.sum(finite_w)
        tol = 64 * jnp.finfo(X0.dtype).eps * jnp.maximum(scale, jnp.finfo(X0.dtype).tiny)
        i = jnp.argmin(slack)
        checkify.check(jnp.all(slack >= -tol),
                       "Scene.X0 violates the maximal density: particles {} and {} are {} apart, "
                       "less than the compressed spacing {} (initial density above rho_max)",
                       i, i + 1, d[i], d[i] - slack[i])


def _default_dtype(dtype):
    return jnp.result_type(float) if dtype is None else jnp.dtype(dtype)


def two_blocks(n=2000, lengths=(1.0, 1.0), gap=0.2048, density=1.0, *, rho_max=None,
               dtype=None):
    """The paper's first test: two blocks at rest, [−g/2 − L1, −g/2] and [g/2, g/2 + L2].

    Particles sit at the centres of equal cells, n split between the blocks in proportion to
    their lengths (each block's particles share one mass, density·L/n_block). With the
    default density 1 = ρ* each block is congested from the start.

    Args:
      n: total number of particles (≥ 2).
      lengths: (L1, L2), block lengths.
      gap: g ≥ 0, distance between the blocks; they meet at x = 0 under the paper's force.
      density: initial density of both blocks (≤ ρ*).
      rho_max: ρ* (None: 1).
      dtype: float dtype (default: JAX's default float).

    >>> import jgranular as jg
    >>> jg.two_blocks(200).n
    200
    """
    n = _check_int(n, "n", minimum=2)
    L1, L2 = (float(v) for v in lengths)
    for name, v in (("lengths", L1), ("lengths", L2), ("density", density)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive and finite, got {v}")
    if not (math.isfinite(gap) and gap >= 0):
        raise ValueError(f"gap must be non-negative and finite, got {gap}")
    n1 = min(max(int(round(n * L1 / (L1 + L2))), 1), n - 1)
    n2 = n - n1
    left = -gap / 2 - L1 + (np.arange(n1) + 0.5) * (L1 / n1)
    right = gap / 2 + (np.arange(n2) + 0.5) * (L2 / n2)
    m = np.concatenate([np.full(n1, density * L1 / n1), np.full(n2, density * L2 / n2)])
    X0 = np.concatenate([left, right])
    dt = _default_dtype(dtype)
    rho = None if rho_max is None else jnp.asarray(rho_max, dt)
    return Scene(jnp.asarray(m, dt), jnp.asarray(X0, dt), jnp.zeros(n, dt), rho)


def _check_int(n, name, minimum=1):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {n!r}")
    if n < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {n}")
    return int(n)


_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


def _integrate(f, a, b):
    """8-point Gauss–Legendre on each [a_k, b_k] (vectorised)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    half = 0.5 * (b - a)
    mid = 0.5 * (b + a)
    x = mid[..., None] + half[..., None] * _GL_X
    return half * np.sum(_GL_W * np.asarray(f(x), float), axis=-1)


def _midpoint_quantiles(rho0, a, b, n, grid=4096):
    """Positions of n equal-mass particles at the midpoint quantiles of the density rho0.

    Cumulative mass on a fine grid by Gauss–Legendre, then Newton (safeguarded by bisection)
    in the bracketing cell: accurate to round-off for smooth densities.
    """
    nodes = np.linspace(a, b, grid + 1)
    cum = np.concatenate([[0.0], np.cumsum(_integrate(rho0, nodes[:-1], nodes[1:]))])
    total = cum[-1]
    if not (np.isfinite(total) and total > 0):
        raise ValueError(f"rho0 must have positive finite mass on the support, got {total}")
    targets = (np.arange(n) + 0.5) * (total / n)
    k = np.clip(np.searchsorted(cum, targets, side="right") - 1, 0, grid - 1)
    lo, hi = nodes[k], nodes[k + 1]
    base = cum[k]
    x = lo + (hi - lo) * np.clip((targets - base) / np.maximum(cum[k + 1] - base, 1e-300), 0, 1)
    for _ in range(60):
        F = base + _integrate(rho0, lo * 0 + nodes[k], x) - targets
        lo = np.where(F < 0, x, lo)
        hi = np.where(F >= 0, x, hi)
        dens = np.asarray(rho0(x), float)
        step = np.where(dens > 0, F / np.where(dens > 0, dens, 1.0), np.inf)
        x_new = x - step
        x_new = np.where((x_new > lo) & (x_new < hi), x_new, 0.5 * (lo + hi))
        if np.max(np.abs(x_new - x)) <= 4 * np.finfo(float).eps * max(abs(a), abs(b), 1.0):
            x = x_new
            break
        x = x_new
    return x, total


def from_density(rho0, support, n, u0=None, rho_max=None, *, dtype=None, project=False):
    """Equal-mass particles at the midpoint quantiles of a density ρ0 on ``support``.

    Args:
      rho0: callable ρ0(x) (numpy-vectorised), non-negative on the support.
      support: (a, b), the interval holding the mass.
      n: number of particles.
      u0: initial velocity: None (0), a scalar, a callable u0(x), or an array [n].
      rho_max: ρ*: None (1), a scalar, a callable ρ*0(x) (sampled at the initial positions
        and carried by the particles), or an array [n].
      dtype: float dtype (default: JAX's default float).
      project: project the positions onto the admissible set (``Scene(..., project=True)``).
        Needed for a density equal to ρ* (a fully congested start): the midpoint quantiles
        and the compressed spacing (m/ρ*_i + m/ρ*_{i+1})/2, with ρ* sampled at the
        particles, differ at second order, so some neighbours come out closer than allowed
        (by ~1e-6 relative at n = 1000) and the Scene is rejected without it.

    >>> import jgranular as jg
    >>> s = jg.from_density(lambda x: 0.5 + 0 * x, (0.0, 1.0), 10)
    >>> float(s.m[0])
    0.05
    """
    n = _check_int(n, "n")
    a, b = (float(v) for v in support)
    if not (math.isfinite(a) and math.isfinite(b) and a < b):
        raise ValueError(f"support must be a finite interval (a, b) with a < b, got {support}")
    if not callable(rho0):
        raise TypeError(f"rho0 must be a callable rho0(x), got {type(rho0).__name__}")
    X0, total = _midpoint_quantiles(rho0, a, b, n)
    m = np.full(n, total / n)

    def sample(v, name):
        if v is None:
            return None
        if callable(v):
            return np.broadcast_to(np.asarray(v(X0), float), (n,))
        arr = np.asarray(v, float)
        if arr.shape not in ((), (n,)):
            raise ValueError(
                f"{name} must be a scalar, a callable or an array [{n}], got shape {arr.shape}")
        return arr

    U0 = sample(u0, "u0")
    U0 = np.zeros(n) if U0 is None else np.broadcast_to(U0, (n,))
    rho = sample(rho_max, "rho_max")
    dt = _default_dtype(dtype)
    rho = None if rho is None else jnp.asarray(rho, dt)
    return Scene(jnp.asarray(m, dt), jnp.asarray(X0, dt), jnp.asarray(U0, dt), rho,
                 project=project)


def heterogeneous_rho_max(x):
    """The paper's ρ*_0(x) = 1 + 0.2(1 − cos 2π(x − ½))."""
    return 1.0 + 0.2 * (1.0 - np.cos(2 * np.pi * (np.asarray(x) - 0.5)))


def heterogeneous(n=1000, *, dtype=None):
    """The paper's second test: ρ_0 = 0.8 ρ*_0 on [0, 1], ρ*_0 = 1 + 0.2(1 − cos 2π(x − ½)).

    Total mass 0.96, so n = 1000 gives m = 9.6e-4 (the paper's "m = 1e-3, N = 1000" is
    inconsistent, see the README's errata). ρ* is carried per particle. Use with
    ``jg.SwitchingForce(0.5, jnp.inf, x_switch=0.5)``.

    >>> import jgranular as jg
    >>> jg.heterogeneous(100).n
    100
    """
    return from_density(
        lambda x: 0.8 * heterogeneous_rho_max(x), (0.0, 1.0), n,
        rho_max=heterogeneous_rho_max, dtype=dtype,
    )
