"""What was observed: small pytrees that compare a simulated trajectory with data.

Each observation holds data at the fit's observation times ``t_obs`` (first axis [T]) and a
noise level ``sigma``, and turns the simulated frames into a residual vector divided by
``sigma``. :func:`jgranular.fit_model` takes one of them or a list and stacks their
residuals: the fit minimises the sum of their squares, so ``sigma`` weights the
observations against each other (and, for the information criteria of
:func:`jgranular.compare_memory`, fixes the Gaussian likelihood).

- :class:`Positions`: labelled positions X [T, k] of particles ``particles`` (all: k = n).
- :class:`Velocities`: labelled velocities U [T, k] (right limits, as ``simulate``'s U).
- :class:`Density`: a histogram ρ [T, B] on bins ``edges`` [B + 1] (mass per bin over bin
  width), compared through the 1-D Wasserstein-2 distance.

The Wasserstein-2 distance of two mass distributions on the line with the same total mass
M is the L² distance of their quantile functions over the mass label s ∈ [0, 1]:
W2² = ∫₀¹ |X(s) − Q(s)|² ds. The model's quantile function is known particle by particle:
particle i carries the labels s ∈ [S_{i−1}, S_i], S_i = Σ_{j≤i} m_j / M (the particles stay
ordered), and sits at X_i. The histogram's quantile function Q is the inverse of its
piecewise-linear CDF: linear in s inside a bin with mass, and it jumps over empty bins (the
CDF is flat there), so no division by an empty bin's mass happens. Then exactly

    W2² = Σ_i w_i (X_i − Q̄_i)² + Σ_i ∫_{S_{i−1}}^{S_i} (Q − Q̄_i)² ds,   w_i = m_i / M,

with Q̄_i the mean of Q over particle i's labels (from the antiderivative of Q, a
piecewise quadratic: exact). The second sum does not depend on the model's positions, so
the residuals are ``sqrt(n·w_i) (X_i − Q̄_i) / sigma``: ``n × W2²`` (less that constant) per
frame over σ², and with ``sigma=1`` their mean square is W2² (less the constant) averaged
over the frames. Cost per frame: O(n log B + B), and the residuals are smooth in X.

What W2 sees and what it cannot:

- It sees where the mass is at each observation time: the shape, position and spread of the
  density, to the resolution of the bins (a histogram spreads each bin's mass uniformly).
- It sees no velocities: a density at one time says nothing about how fast the mass moves,
  and parameters act through the evolution between frames only (one frame cannot fix an
  initial velocity; a few frames can).
- It sees no labels: which particle is where is lost (any rearrangement of equal masses
  gives the same density). The comparison uses the model's own ordering, which is the
  right one in 1-D (particles never cross), but a tracer's identity cannot be fitted.
- It does not see the total mass: both distributions are normalised to 1 (the histogram's
  total must still agree with the scene's, to ``mass_rtol``, or a ValueError says so).

Noise model: the standard errors of :func:`jgranular.fit_model` treat every residual as
independent with the same variance. For positions of all particles that is an
idealisation; for a density, whose quantile errors are correlated along s, the standard
errors are only indicative (the fit itself is exact).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Positions", "Velocities", "Density", "OBSERVATIONS"]


def _concrete_array(value, name, ndim):
    if isinstance(value, jax.core.Tracer):
        raise TypeError(f"{name} must be a concrete array, got a tracer")
    a = np.asarray(value)
    if a.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a real array, got dtype {a.dtype}")
    if a.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def _check_sigma(sigma, name):
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name}.sigma must be a real number, got {sigma!r}")
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"{name}.sigma must be positive and finite, got {sigma!r}")
    return float(sigma)


def _check_particles(particles, name):
    if particles is None:
        return None
    p = np.asarray(particles)
    if p.dtype.kind not in "iu" or p.ndim != 1 or p.size == 0:
        raise TypeError(f"{name}.particles must be None or a non-empty 1-D sequence of integer "
                        f"indices, got {particles!r}")
    if p.min() < 0:
        raise ValueError(f"{name}.particles must be indices >= 0, got {p.tolist()}")
    if np.unique(p).size != p.size:
        raise ValueError(f"{name}.particles must not repeat, got {p.tolist()}")
    return tuple(int(i) for i in p)


class _Labelled:
    """Shared by Positions and Velocities: data [T, k] of the particles ``particles``."""

    _field = ""  # "X" or "U"
    _output = ""

    def __init__(self, values, particles=None, *, sigma=1.0):
        name = type(self).__name__
        setattr(self, self._field, jnp.asarray(_concrete_array(values, f"{name}.{self._field}",
                                                               2)))
        self.particles = _check_particles(particles, name)
        k = np.shape(self.values)[1]
        if self.particles is not None and len(self.particles) != k:
            raise ValueError(f"{name}.{self._field} has {k} columns but particles names "
                             f"{len(self.particles)}")
        self.sigma = _check_sigma(sigma, name)

    @property
    def values(self):
        return getattr(self, self._field)

    @property
    def n_times(self):
        return int(np.shape(self.values)[0])

    def count(self, n):
        """Number of residuals (observed numbers); ``n``: the scene's particle count."""
        return int(np.size(self.values))

    def check_scene(self, scene, name):
        n = scene.n
        k = np.shape(self.values)[1]
        if self.particles is None and k != n:
            raise ValueError(f"{name}.{self._field} must have one column per particle "
                             f"({n}) when particles is None, got {k}")
        if self.particles is not None and max(self.particles) >= n:
            raise ValueError(f"{name}.particles must be indices in [0, {n}), got "
                             f"{list(self.particles)}")

    def residuals(self, frames, m):
        sim = frames[self._output]
        if self.particles is not None:
            sim = sim[:, np.asarray(self.particles)]
        return ((sim - self.values.astype(sim.dtype)) / self.sigma).ravel()

    def tree_flatten(self):
        return (self.values, self.sigma), self.particles

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        setattr(obj, cls._field, leaves[0])
        obj.sigma, obj.particles = leaves[1], aux
        return obj

    def __repr__(self):
        return (f"{type(self).__name__}({self._field}=array{list(np.shape(self.values))}, "
                f"particles={self.particles}, sigma={self.sigma})")


@jax.tree_util.register_pytree_node_class
class Positions(_Labelled):
    """Observed positions X [T, k] of the particles ``particles`` at the fit's times.

    Args:
      X: positions [T, k], finite; T = len(t_obs).
      particles: indices [k] of the observed particles (tracers), or None for all (k = n).
      sigma: noise level (standard deviation) of each position.

    >>> import jgranular as jg
    >>> jg.Positions([[0.0, 1.0]], particles=[0, 5], sigma=1e-3).count(10)
    2
    """

    _field = "X"
    _output = "X"

    def __init__(self, X, particles=None, *, sigma=1.0):
        super().__init__(X, particles, sigma=sigma)


@jax.tree_util.register_pytree_node_class
class Velocities(_Labelled):
    """Observed velocities U [T, k] (right limits) of the particles ``particles``.

    Args:
      U: velocities [T, k], finite; T = len(t_obs).
      particles: indices [k] of the observed particles, or None for all (k = n).
      sigma: noise level of each velocity (in velocity units: it weights them against
        positions).

    >>> import jgranular as jg
    >>> jg.Velocities([[0.0], [0.1]], particles=[3]).count(10)
    2
    """

    _field = "U"
    _output = "U"

    def __init__(self, U, particles=None, *, sigma=1.0):
        super().__init__(U, particles, sigma=sigma)


@jax.tree_util.register_pytree_node_class
class Density:
    """Observed density histograms ρ [T, B] on the bins ``edges`` [B + 1].

    ``rho[j, b]`` is the mass in bin b at the j-th observation time over the bin width
    ``edges[b + 1] − edges[b]``. Compared with the model through the 1-D Wasserstein-2
    distance (see the module ``jgranular._observations``): exact, differentiable, O(n log B
    + B) per frame. Empty bins (tails, holes) are fine; an empty frame is not.

    Args:
      edges: bin edges [B + 1], finite and strictly increasing.
      rho: densities [T, B], finite and >= 0, each frame with positive mass; T = len(t_obs).
      sigma: noise level of the quantile positions (a length): each frame contributes
        ``n × W2² / sigma²`` to the sum of squares (n particles), as n positions would.
      mass_rtol: the mass of every frame (Σ ρ·width) must equal the scene's total mass to
        this relative tolerance (checked by ``fit_model``); the comparison itself normalises
        both to 1.

    >>> import jgranular as jg
    >>> d = jg.Density([0.0, 0.5, 1.0], [[1.0, 1.0], [2.0, 0.0]])
    >>> d.masses().tolist()
    [1.0, 1.0]
    """

    def __init__(self, edges, rho, *, sigma=1.0, mass_rtol=1e-3):
        e = _concrete_array(edges, "Density.edges", 1)
        r = _concrete_array(rho, "Density.rho", 2)
        if e.size < 2 or not np.all(np.diff(e) > 0):
            raise ValueError(f"Density.edges must be strictly increasing with at least 2 edges, "
                             f"got {e}")
        if r.shape[1] != e.size - 1:
            raise ValueError(f"Density.rho must have one column per bin (len(edges) - 1 = "
                             f"{e.size - 1}), got shape {list(r.shape)}")
        if np.any(r < 0):
            raise ValueError("Density.rho must be >= 0")
        mass = r @ np.diff(e)
        empty = np.flatnonzero(~(mass > 0))
        if empty.size:
            raise ValueError(f"Density.rho has empty frames (no mass) at rows {empty.tolist()}")
        if isinstance(mass_rtol, bool) or not (isinstance(mass_rtol, (int, float))
                                               and 0 < mass_rtol < 1):
            raise ValueError(f"Density.mass_rtol must be a number in (0, 1), got {mass_rtol!r}")
        self.edges, self.rho = jnp.asarray(e), jnp.asarray(r)
        self.sigma = _check_sigma(sigma, "Density")
        self.mass_rtol = float(mass_rtol)

    @property
    def n_times(self):
        return int(np.shape(self.rho)[0])

    def masses(self):
        """Mass of each frame [T] (numpy)."""
        return np.asarray(self.rho, np.float64) @ np.diff(np.asarray(self.edges, np.float64))

    def count(self, n):
        """Number of residuals: n per frame (the quantile positions of n particles)."""
        return self.n_times * n

    def check_scene(self, scene, name):
        m = np.asarray(scene.m, np.float64)
        if m.ndim != 1:
            raise ValueError(f"{name} needs a scene with masses [n], got shape {m.shape}")
        total, masses = float(m.sum()), self.masses()
        bad = np.flatnonzero(np.abs(masses - total) > self.mass_rtol * total)
        if bad.size:
            raise ValueError(
                f"{name}: the histogram's mass (sum of rho * bin width) disagrees with the "
                f"scene's total mass {total:.6g} beyond mass_rtol = {self.mass_rtol:g} at rows "
                f"{bad.tolist()} (masses {masses[bad][:5].tolist()})")

    def quantile_means(self, m):
        """Q̄_i: the histogram's quantile function averaged over each particle's labels, [T, n]."""
        return _quantile_means_frames(self.edges.astype(m.dtype), self.rho.astype(m.dtype), m)

    def residuals(self, frames, m):
        X = frames["X"]
        w = m / jnp.sum(m)
        scale = jnp.sqrt(w.shape[0] * w) / self.sigma
        return ((X - self.quantile_means(m)) * scale[None, :]).ravel()

    def tree_flatten(self):
        return (self.edges, self.rho, self.sigma), self.mass_rtol

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj.edges, obj.rho, obj.sigma = leaves
        obj.mass_rtol = aux
        return obj

    def __repr__(self):
        return (f"Density(edges=array[{np.shape(self.edges)[0]}], "
                f"rho=array{list(np.shape(self.rho))}, sigma={self.sigma})")


def _quantile_means(edges, rho, m):
    """Mean of a histogram's quantile function over each particle's mass labels [n].

    The CDF C (normalised to 1) is piecewise linear on the edges; its inverse Q is linear on
    [C_{b−1}, C_b] for a bin b with mass p_b > 0. The antiderivative P(s) = ∫₀ˢ Q is known
    at the knots (P(C_b) = Σ_{j≤b} p_j (e_{j−1} + e_j)/2, empty bins add 0) and quadratic in
    between, so the mean over [S_{i−1}, S_i] is (P(S_i) − P(S_{i−1})) / w_i, exactly."""
    width = jnp.diff(edges)
    p = rho * width
    p = p / jnp.sum(p)
    C = jnp.concatenate([jnp.zeros(1, p.dtype), jnp.cumsum(p)])  # [B + 1]
    C = C / C[-1]  # exactly 1 at the end
    P_knots = jnp.concatenate([jnp.zeros(1, p.dtype),
                               jnp.cumsum(p * 0.5 * (edges[:-1] + edges[1:]))])
    B = p.shape[0]

    def P(s):
        # bin b (1-based) with C_{b−1} < s <= C_b: a bin with mass (s = 0: the first bin)
        b = jnp.clip(jnp.searchsorted(C, s, side="left"), 1, B)
        lo = b - 1
        ds = jnp.maximum(s - C[lo], 0.0)
        pb = p[lo]
        safe = jnp.where(pb > 0, pb, 1.0)
        return P_knots[lo] + ds * edges[lo] + jnp.where(pb > 0, ds * ds / (2 * safe), 0.0) * \
            width[lo]

    w = m / jnp.sum(m)
    S = jnp.cumsum(w)
    S = S / S[-1]
    S_prev = jnp.concatenate([jnp.zeros(1, S.dtype), S[:-1]])
    return (P(S) - P(S_prev)) / w


# one compiled program for all frames (op by op, the eager calls took seconds)
_quantile_means_frames = jax.jit(jax.vmap(_quantile_means, in_axes=(None, 0, None)))

OBSERVATIONS = (Positions, Velocities, Density)
