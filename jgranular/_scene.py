"""The initial state: a pytree of particle arrays, its validation, and the paper's scenes."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import integer, is_concrete, scene_arrays, scene_values, scene_walls

__all__ = ["Scene", "two_blocks", "heterogeneous", "from_density", "column"]


def _project(X0, m, rho_max, walls):
    """``jg.project`` (bounded by the walls), jit-compiled (op by op, the first call took
    seconds)."""
    global _project_jit
    if _project_jit is None:
        _project_jit = jax.jit(_project_bounded)
    return _project_jit(X0, m, rho_max, walls)


def _project_bounded(X0, m, rho_max, walls):
    from . import _memory as mem

    sys_ = mem.system(_Fields(m, X0, rho_max, walls))
    return mem.project(sys_, X0 - sys_.Xt)[0] + sys_.Xt


class _Fields:  # what _memory.system reads of a scene
    def __init__(self, m, X0, rho_max, walls):
        self.m, self.X0, self.rho_max, self.walls = m, X0, rho_max, walls


_project_jit = None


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
      walls: (left, right), the positions of two walls; either may be None (no wall on
        that side). Default None: no walls, stored as (None, None). Particle i occupies
        [X_i − w_i/2, X_i + w_i/2], w_i = m_i/ρ*_i, so the scene needs
        left ≤ X_0 − w_0/2 and X_{n−1} + w_{n−1}/2 ≤ right. A wall given is a scalar
        pytree leaf of the scene's dtype (differentiable, vmappable); a missing one is
        static structure.

    All array attributes are pytree leaves, so a Scene can be differentiated (w.r.t. ``X0``,
    ``U0``, the walls) and vmapped. Concrete inputs are validated on construction (sorted,
    finite, m > 0, ρ* > 0, spacing compatible with ρ*, walls finite and ordered with room
    for the particles, X0 inside them); traced inputs are not (see
    ``simulate(..., validate="checkify")``).

    ``project=True`` replaces X0 by its mass-weighted projection onto the admissible set
    (``jg.project``, bounded by the walls) before validating: overlapping particles (initial
    density above ρ*) are pushed apart by the least mass-weighted displacement, and an X0
    out of order is put in order the same way (as a sticky collision would). It works on
    traced inputs too.

    >>> import jgranular as jg
    >>> s = jg.Scene(m=[0.5, 0.5], X0=[0.0, 1.0], U0=[1.0, -1.0])
    >>> s.n
    2
    >>> jg.Scene(m=[0.5], X0=[0.25], U0=[0.0], walls=(0.0, None)).walls[1] is None
    True
    """

    __slots__ = ("m", "X0", "U0", "rho_max", "walls")

    def __init__(self, m, X0, U0, rho_max=None, walls=None, *, project=False):
        if is_concrete(m, X0, U0, rho_max, walls):
            # constants stay constants (and get checked) also when the Scene is built inside
            # a jit trace
            with jax.ensure_compile_time_eval():
                m, X0, U0, rho_max = scene_arrays(m, X0, U0, rho_max)
                walls = scene_walls(walls, X0.dtype)
                if project:
                    X0 = _project(X0, m, rho_max, walls)
                scene_values(m, X0, U0, rho_max, walls=walls)
        else:  # traced: no value checks, but the same arrays and the same projection
            m, X0, U0 = jnp.asarray(m), jnp.asarray(X0), jnp.asarray(U0)
            rho_max = None if rho_max is None else jnp.asarray(rho_max)
            walls = scene_walls(walls, X0.dtype)
            if project:
                X0 = _project(X0, m, rho_max, walls)
        self.m, self.X0, self.U0, self.rho_max, self.walls = m, X0, U0, rho_max, walls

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

    @property
    def has_walls(self) -> bool:
        """True when at least one wall is set (static: it is the pytree structure)."""
        return any(w is not None for w in self.walls)

    def tree_flatten(self):
        # a missing wall is None: pytree structure, not a leaf
        return (self.m, self.X0, self.U0, self.rho_max, self.walls), None

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj.m, obj.X0, obj.U0, obj.rho_max, obj.walls = leaves
        return obj

    def __repr__(self):
        rho = "1" if self.rho_max is None else f"array{np.shape(self.rho_max)}"
        walls = ""
        if self.has_walls:
            shown = ["None" if w is None else (f"{float(w):g}" if is_concrete(w) and np.ndim(w) == 0
                                               else "array") for w in self.walls]
            walls = f", walls=({shown[0]}, {shown[1]})"
        return f"Scene(n={self.n}, dtype={self.dtype}, rho_max={rho}{walls})"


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
    n = integer(n, "n", minimum=2)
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


def column(n=100, *, density=0.5, height=1.0, floor=0.0, lift=0.0, ceiling=None,
           rho_max=None, dtype=None):
    """A column of n equal particles at rest above a floor (a left wall), at uniform density.

    The column fills [floor + lift, floor + lift + height] at ``density`` (each particle's
    cell is height/n wide, m = density·height/n), so under gravity (``jg.gravity(g)``) it
    falls and packs on the floor from the bottom up (``jg.exact.column``).

    Args:
      n: number of particles (≥ 1).
      density: ρ0 ≤ ρ* of the column.
      height: its length (> 0).
      floor: the position of the floor (the left wall).
      lift: the gap (≥ 0) between the floor and the column's lowest cell edge.
      ceiling: an optional right wall (≥ the column's top); None: none.
      rho_max: ρ* (None: 1).
      dtype: float dtype (default: JAX's default float).

    >>> import jgranular as jg
    >>> s = jg.column(4, density=0.5, height=1.0)
    >>> s.X0.tolist(), float(s.walls[0])
    ([0.125, 0.375, 0.625, 0.875], 0.0)
    """
    n = integer(n, "n")
    for name, v in (("density", density), ("height", height)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive and finite, got {v}")
    for name, v in (("floor", floor), ("lift", lift)):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
    if lift < 0:
        raise ValueError(f"lift must be >= 0, got {lift}")
    dt = _default_dtype(dtype)
    X0 = floor + lift + (np.arange(n) + 0.5) * (height / n)
    m = np.full(n, density * height / n)
    rho = None if rho_max is None else jnp.asarray(rho_max, dt)
    return Scene(jnp.asarray(m, dt), jnp.asarray(X0, dt), jnp.zeros(n, dt), rho,
                 walls=(floor, ceiling))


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
    >>> round(float(s.m[0]), 6)
    0.05
    """
    n = integer(n, "n")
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
