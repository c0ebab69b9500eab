"""Argument checks shared by the scene, the forces, the stepper, the fit and the exact
solutions.

Every check raises a ``ValueError`` (a bad value) or a ``TypeError`` (a bad kind) that names
the argument, before anything is traced. The scene's value rules are written once
(:func:`scene_rules`) and enforced either eagerly on concrete arrays or, for traced arrays,
as ``jax.experimental.checkify`` checks.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

VALIDATIONS = ("eager", "checkify", "none")


# ------------------------------------------------------------------ kinds of values

def is_weak(v):
    """True for weakly typed values (Python numbers, ``jnp.asarray(1.0)``): they follow the
    other operand's dtype instead of promoting it.

    >>> is_weak(1.0), is_weak(np.float32(1.0))
    (True, False)
    """
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return True
    aval = getattr(v, "aval", None)
    return bool(getattr(aval if aval is not None else v, "weak_type", False))


def is_concrete(*xs):
    """True when no leaf of ``xs`` is a tracer (so values can be checked now)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def choice(value, name, choices):
    """``value`` if it is one of ``choices``, else a ValueError naming ``name``.

    >>> choice("left", "quadrature", ("exact", "left"))
    'left'
    """
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value


def real_number(value, name):
    """A concrete real scalar as a Python float (TypeError for tracers, bools, arrays).

    >>> real_number(2, "dt")
    2.0
    """
    if isinstance(value, jax.core.Tracer):
        raise TypeError(f"{name} must be a concrete number (it fixes the time grid), got a tracer")
    if isinstance(value, (bool, str, bytes)) or np.dtype(getattr(value, "dtype", float)) == bool:
        raise TypeError(f"{name} must be a real number, got {value!r}")
    if np.ndim(value) != 0:
        raise TypeError(f"{name} must be a scalar, got shape {np.shape(value)}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number, got {value!r}") from None


def integer(value, name, minimum=1):
    """An int ≥ ``minimum`` (bools are refused).

    >>> integer(3, "n")
    3
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {value}")
    return int(value)


def positive(value, name, *, integer=False):
    """A finite number > 0 as a float (an integer-valued one as an int with ``integer=True``).

    >>> positive(3, "n_starts", integer=True), positive(0.5, "dt")
    (3, 0.5)
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        kind = "an integer" if integer else "a real number"
        raise TypeError(f"{name} must be {kind}, got {value!r}")
    if integer and int(value) != value:
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return int(value) if integer else float(value)


def observation_times(t_obs):
    """Concrete observation times: finite, ≥ 0, strictly increasing, the last > 0."""
    t = np.asarray(t_obs, np.float64) if not isinstance(t_obs, jax.core.Tracer) else None
    if t is None or t.ndim != 1 or t.size == 0:
        raise ValueError(f"t_obs must be a concrete non-empty 1-D array of times, got {t_obs!r}")
    if not np.all(np.isfinite(t)) or t[0] < 0 or t[-1] <= 0 or np.any(np.diff(t) <= 0):
        raise ValueError(f"t_obs must be finite, >= 0, strictly increasing, with a last time "
                         f"> 0, got {t}")
    return tuple(float(v) for v in t)


def memory(value, name="memory"):
    """A registered memory name or a memory-model instance (returned as given)."""
    from ._models import MEMORIES, as_memory

    try:
        as_memory(value)
    except ValueError:
        raise ValueError(f"{name} must be one of {MEMORIES} or a memory model instance, got "
                         f"{value!r}") from None
    return value


def save_times(save_at, t_final):
    """``save_at`` as a strictly increasing float64 array in [0, t_final] (None passes)."""
    if save_at is None:
        return None
    if isinstance(save_at, jax.core.Tracer):
        raise TypeError("save_at must be concrete (it fixes the time grid), got a tracer")
    if isinstance(save_at, (str, bytes)):
        raise TypeError(f"save_at must be a sequence of times, got {save_at!r}")
    try:
        arr = np.atleast_1d(np.asarray(save_at, dtype=np.float64))
    except (TypeError, ValueError):
        raise TypeError(f"save_at must be a sequence of real times, got {save_at!r}") from None
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"save_at must be a non-empty 1-D sequence of times, got {save_at!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"save_at must be finite, got {arr}")
    if np.any(np.diff(arr) <= 0):
        raise ValueError(f"save_at must be strictly increasing, got {arr}")
    if arr[0] < 0 or arr[-1] > t_final * (1 + 1e-12):
        raise ValueError(f"save_at must lie in [0, t_final = {t_final}], got {arr}")
    return np.minimum(arr, t_final)


# ------------------------------------------------------------------ pytree leaves

def scalar_leaf(value, name, *, allow_inf):
    """A real scalar (or array) leaf of a parameter pytree, checked when concrete.

    Python numbers stay weakly typed, so they follow the scene's dtype.
    """
    if isinstance(value, jax.core.Tracer):
        return value
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a real number, got {value!r}")
    ok = ~np.isnan(arr) & (np.isfinite(arr) | allow_inf)
    if not ok.all():
        kind = "not NaN" if allow_inf else "finite"
        raise ValueError(f"{name} must be {kind}, got {float(arr) if arr.ndim == 0 else arr}")
    if isinstance(value, (float, int)):
        return jnp.asarray(float(value))  # weakly typed
    return jnp.asarray(value)


def scalar_dtype(value, name, dtype):
    """A scalar leaf must be real and, unless weakly typed, of the scene's float dtype."""
    if np.ndim(value) != 0:
        raise ValueError(f"{name} must be a scalar, got shape {np.shape(value)}")
    vdt = jnp.result_type(value)
    if not (jnp.issubdtype(vdt, jnp.floating) or jnp.issubdtype(vdt, jnp.integer)):
        raise TypeError(f"{name} must be a real number, got dtype {vdt}")
    if jnp.issubdtype(vdt, jnp.floating) and not is_weak(value) and vdt != dtype:
        raise TypeError(
            f"{name} has dtype {np.dtype(vdt).name} but the scene is {np.dtype(dtype).name}; "
            "cast one of them (or pass a Python float, which follows the scene)"
        )


def leaf_values(named_leaves, validate, *, finite=()):
    """No NaN in any float leaf (and no ±inf in the leaves named in ``finite``).

    Concrete leaves are checked now (ValueError); traced ones only with
    ``validate="checkify"``. ``named_leaves`` is a list of (name, leaf).
    """
    if validate == "none":
        return
    for name, v in named_leaves:
        if not hasattr(v, "dtype") and not isinstance(v, (int, float)):
            continue
        kind = "finite" if name in finite else "not NaN"
        if isinstance(v, jax.core.Tracer):
            if validate == "checkify" and jnp.issubdtype(v.dtype, jnp.floating):
                from jax.experimental import checkify

                ok = jnp.all(jnp.isfinite(v)) if name in finite else ~jnp.any(jnp.isnan(v))
                checkify.check(ok, f"{name} must be {kind}, got {{}}", v)
            continue
        a = np.asarray(v)
        if a.dtype.kind == "f" and (np.isnan(a).any() or (name in finite
                                                          and not np.isfinite(a).all())):
            raise ValueError(f"{name} must be {kind}, got {a if a.ndim else float(a)}")


def named_leaves(tree, base):
    """(name, leaf) pairs of a pytree, named like ``base['k'][0]``."""
    return [(base + jax.tree_util.keystr(path), leaf)
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]]


# ------------------------------------------------------------------ the scene

def scene_arrays(m, X0, U0, rho_max):
    """Concrete scene inputs as arrays of one float dtype, with their shapes checked."""
    arrays = {"m": m, "X0": X0, "U0": U0}
    if rho_max is not None:
        arrays["rho_max"] = rho_max
    for name, value in arrays.items():
        a = np.asarray(value)
        if a.dtype.kind not in "fiu":
            raise TypeError(f"Scene.{name} must be a real array, got dtype {a.dtype}")
    float_dtypes = {
        np.dtype(v.dtype).name for v in arrays.values()
        if hasattr(v, "dtype") and np.dtype(v.dtype).kind == "f"
    }
    if len(float_dtypes) > 1:
        raise TypeError(f"Scene arrays have mixed dtypes {sorted(float_dtypes)}; cast them to one")
    dtype = jnp.result_type(float_dtypes.pop()) if float_dtypes else jnp.result_type(float)
    out = {k: jnp.asarray(v, dtype=dtype) for k, v in arrays.items()}
    _scene_shapes({k: v.shape for k, v in out.items()})
    return out["m"], out["X0"], out["U0"], out.get("rho_max")


def _scene_shapes(shapes):
    n = shapes["X0"]
    if len(n) != 1 or n[0] < 1:
        raise ValueError(f"Scene.X0 must be a non-empty 1-D array, got shape {n}")
    for name in ("m", "U0"):
        if shapes[name] != n:
            raise ValueError(f"Scene.{name} must have the shape of X0 {n}, got {shapes[name]}")
    if shapes.get("rho_max", ()) not in ((), n):
        raise ValueError(
            f"Scene.rho_max must be a scalar or have the shape of X0 {n}, "
            f"got {shapes['rho_max']}"
        )


def scene_walls(walls, dtype):
    """``Scene(walls=...)`` as a pair (left, right) of None or scalar leaves of ``dtype``.

    None means no walls: (None, None). A concrete wall must be a real scalar (its value is
    checked with the other scene rules); a traced one is kept as it is.
    """
    if walls is None:
        return (None, None)
    if isinstance(walls, (str, bytes)) or not hasattr(walls, "__len__") or len(walls) != 2:
        raise TypeError(f"Scene.walls must be None or a pair (left, right) of numbers or None, "
                        f"got {walls!r}")
    out = []
    for side, v in zip(("left", "right"), walls):
        if v is None:
            out.append(None)
            continue
        if isinstance(v, jax.core.Tracer):
            out.append(v)
            continue
        if isinstance(v, (bool, str, bytes)) or np.asarray(v).dtype.kind not in "fiu":
            raise TypeError(f"Scene.walls: the {side} wall must be a real number or None, "
                            f"got {v!r}")
        if np.ndim(v) != 0:
            raise ValueError(f"Scene.walls: the {side} wall must be a scalar, got shape "
                             f"{np.shape(v)}")
        out.append(jnp.asarray(v, dtype))
    return tuple(out)


def scene_structure(scene):
    """Dtype and shape checks that need no values, so they hold for traced scenes too.

    A Scene rebuilt by ``jax.tree_util`` (``tree_map``, ``tree_unflatten``) skips
    ``__init__``; without these checks mixed dtypes or a wrong shape would fail deep inside
    the scan.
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
        if not (name == "rho_max" and is_weak(v)):
            dtypes[name] = np.dtype(v.dtype)
    if len(set(dtypes.values())) > 1:
        found = ", ".join(f"{k}: {v.name}" for k, v in dtypes.items())
        raise TypeError(f"Scene arrays have mixed dtypes ({found}); cast them to one")
    _scene_shapes({name: np.shape(v) for name, v in fields})
    walls = getattr(scene, "walls", (None, None))
    if not isinstance(walls, tuple) or len(walls) != 2:
        raise TypeError(f"Scene.walls must be a pair (left, right), got {walls!r}")
    for side, v in zip(("left", "right"), walls):
        if v is None:
            continue
        if not hasattr(v, "dtype") or not jnp.issubdtype(v.dtype, jnp.floating):
            raise TypeError(f"Scene.walls: the {side} wall must be a float scalar, got {v!r}")
        if np.shape(v) != ():
            raise ValueError(f"Scene.walls: the {side} wall must be a scalar, got shape "
                             f"{np.shape(v)}")
        if dtypes and np.dtype(v.dtype) != next(iter(dtypes.values())) and not is_weak(v):
            raise TypeError(f"Scene.walls: the {side} wall has dtype {np.dtype(v.dtype).name}"
                            f" but the scene is {next(iter(dtypes.values())).name}")


def spacing_slack(X0, m, rho_max, xp=np):
    """(X_{i+1} − X_i) − (compressed spacing) [n−1], and the round-off tolerance for it."""
    w = xp.broadcast_to(m if rho_max is None else m / rho_max, X0.shape)
    slack = xp.diff(X0) - 0.5 * (w[1:] + w[:-1])
    finite_w = xp.where(xp.isfinite(w), w, xp.zeros_like(w))
    scale = xp.max(xp.abs(X0)) + xp.sum(finite_w)
    info = np.finfo(X0.dtype)
    return slack, 64 * info.eps * xp.maximum(scale, info.tiny)


def scene_rules(m, X0, U0, rho_max, xp, walls=(None, None)):
    """The value rules of a scene, written once for numpy (``xp=np``) and traced jnp.

    Yields ``(ok, message, args)``: ``ok`` a boolean scalar, ``message`` a template with
    ``{}`` placeholders filled from ``args()`` (the offending index and values; a function,
    so that a passing check on concrete arrays does not pay for locating a failure).
    """
    for name, a in (("m", m), ("X0", X0), ("U0", U0)):
        bad = ~xp.isfinite(a)
        yield (~xp.any(bad), f"Scene.{name} must be finite; {name}[{{}}] = {{}}",
               lambda a=a, bad=bad: _at(a, xp.argmax(bad)))
    yield xp.all(m > 0), "Scene.m must be positive; m[{}] = {}", lambda: _at(m, xp.argmin(m))
    if rho_max is not None:
        r = xp.reshape(rho_max, (-1,))
        bad = xp.isnan(r) | (r <= 0)
        yield (~xp.any(bad), "Scene.rho_max must be positive (inf allowed); rho_max[{}] = {}",
               lambda: _at(r, xp.argmax(bad)))
    if X0.shape[-1] > 1:
        d = xp.diff(X0)

        def unsorted():
            i = xp.argmin(d)
            return i, X0[i], i + 1, X0[i + 1]

        yield xp.all(d >= 0), "Scene.X0 must be sorted; X0[{}] = {} > X0[{}] = {}", unsorted
        slack, tol = spacing_slack(X0, m, rho_max, xp)

        def too_close():
            i = xp.argmin(slack)
            return i, i + 1, d[i], d[i] - slack[i]

        yield (xp.all(slack >= -tol),
               "Scene.X0 violates the maximal density: particles {} and {} are {} apart, less "
               "than the compressed spacing {} (initial density above rho_max); pass "
               "project=True to project X0 onto the admissible set first", too_close)
    yield from _wall_rules(m, X0, rho_max, xp, walls)


def _wall_rules(m, X0, rho_max, xp, walls):
    left, right = walls
    if left is None and right is None:
        return
    w = xp.broadcast_to(m if rho_max is None else m / rho_max, X0.shape)
    w = xp.where(xp.isfinite(w), w, xp.zeros_like(w))
    scale = xp.max(xp.abs(X0)) + xp.sum(w)
    info = np.finfo(X0.dtype)
    tol = 64 * info.eps * xp.maximum(scale, info.tiny)
    for side, v in (("left", left), ("right", right)):
        if v is not None:
            yield (xp.isfinite(v), f"Scene.walls: the {side} wall must be finite (or None), "
                   "got {}", lambda v=v: (v,))
    if left is not None and right is not None:
        yield (left < right, "Scene.walls must be ordered: left = {} is not < right = {}",
               lambda: (left, right))
        need = xp.sum(w)
        yield (right - left >= need - tol, "Scene.walls leave no room: the particles need a "
               "length {} (the sum of m/rho_max) but the walls are {} apart",
               lambda: (need, right - left))
    if left is not None:
        edge = X0[0] - 0.5 * w[0]
        yield (edge >= left - tol, "Scene.X0 must lie inside the walls: particle 0 occupies "
               "[{}, ...], below the left wall {}", lambda edge=edge: (edge, left))
    if right is not None:
        edge = X0[-1] + 0.5 * w[-1]
        yield (edge <= right + tol, "Scene.X0 must lie inside the walls: the last particle "
               "occupies [..., {}], above the right wall {}", lambda edge=edge: (edge, right))


def _at(a, i):
    return i, a[i]


def _fmt(v):
    v = np.asarray(v)[()]
    return str(int(v)) if np.issubdtype(type(v), np.integer) else str(v)


def scene_values(m, X0, U0, rho_max, *, walls=(None, None), traced=False):
    """Enforce :func:`scene_rules`: now (ValueError) on concrete arrays, or as checkify checks
    on traced ones (``traced=True``)."""
    if traced:
        from jax.experimental import checkify

        for ok, message, args in scene_rules(m, X0, U0, rho_max, jnp, walls):
            checkify.check(ok, message, *args())
        return
    arrays = [np.asarray(a) for a in (m, X0, U0)]
    r = None if rho_max is None else np.asarray(rho_max)
    walls = tuple(None if v is None else np.asarray(v) for v in walls)
    for ok, message, args in scene_rules(*arrays, r, np, walls):
        if not ok:
            raise ValueError(message.format(*[_fmt(a) for a in args()]))
