"""Closed-form solutions to test against (numpy float64, whatever JAX's precision).

- :func:`two_blocks`: two equal blocks under the paper's switching force, every memory
  model, any t* (contact before or after t*, or no contact at all).
- :func:`heterogeneous`: the paper's variable-ρ* scene and its growing congested zone.
- :func:`wall_particle`: one particle at a wall under the switching force (Maury's gluey
  particle), every memory model.
- :func:`column`: a column released at rest above a floor under gravity; the pile grows.

Each returns a :class:`jgranular.Trajectory` of numpy arrays with the fields of a simulation.
Derivations: ``docs/model.md`` §4.
"""

from __future__ import annotations

import math

import numpy as np

from ._checks import choice
from ._trajectory import Trajectory

__all__ = ["two_blocks", "heterogeneous", "wall_particle", "column", "contact_time",
           "release_time", "block_gap"]

MEMORIES = ("adhesion", "lagrangian", "none")


def _free_displacement(alpha, t_star, t):
    """D(t) and D'(t): free displacement of the left block towards the switch point."""
    t = np.asarray(t, float)
    before = t <= t_star
    late = alpha * t_star**2 - 0.5 * alpha * (t - 2 * t_star) ** 2
    D = np.where(before, 0.5 * alpha * t**2, late)
    dD = np.where(before, alpha * t, -alpha * (t - 2 * t_star))
    if math.isinf(t_star):
        D, dD = 0.5 * alpha * t**2, alpha * t
    return D, dD


def _check_closed_form(alpha, t_star):
    # the formulas assume a force that first compresses (α ≥ 0) from t = 0 (t* ≥ 0)
    if not alpha >= 0:
        raise ValueError(f"the closed form needs alpha >= 0 (compression first), got {alpha}")
    if not t_star >= 0:
        raise ValueError(f"the closed form needs t_star >= 0, got {t_star}")


def contact_time(alpha, t_star, gap):
    """First time the two blocks touch: D(t_c) = g/2, or inf when they never do.

    Args:
      alpha: the force's magnitude α ≥ 0.
      t_star: the switching time t* ≥ 0 (inf: never switches).
      gap: the gap g between the blocks (0 or less: they touch at t = 0).

    Returns:
      t_c as a float: sqrt(g/α) if that is ≤ t*, else 2t* − sqrt(2t*² − g/α), or inf.

    Raises:
      ValueError: α < 0 or t* < 0 (outside the closed form's assumptions), or NaN.

    Example:
      >>> import jgranular as jg
      >>> round(jg.exact.contact_time(0.5, 1.0, 0.2048), 6)
      0.64
      >>> jg.exact.contact_time(0.5, 0.5, 0.3)  # the free paths turn back first
      inf
    """
    _check_closed_form(alpha, t_star)
    if gap <= 0:
        return 0.0
    if alpha <= 0:
        return math.inf
    t1 = math.sqrt(gap / alpha)
    if t1 <= t_star:
        return t1
    disc = 2 * t_star**2 - gap / alpha
    return math.inf if disc < 0 else 2 * t_star - math.sqrt(disc)


def release_time(alpha, t_star, gap, memory="adhesion"):
    """When the stuck blocks separate: 2t* (adhesion), 2t* + sqrt(2t*² − g/α) (lagrangian),
    t* (none; or the contact time itself when the blocks meet after t*, already pulled apart).

    Args:
      alpha, t_star, gap: as in :func:`contact_time`.
      memory: "adhesion", "lagrangian" or "none".

    Returns:
      The release time as a float; inf when the blocks never touch or t* = inf.

    Raises:
      ValueError: as :func:`contact_time`, or an unknown ``memory``.

    Example:
      >>> import jgranular as jg
      >>> jg.exact.release_time(0.5, 1.0, 0.2048)
      2.0
      >>> round(jg.exact.release_time(0.5, 1.0, 0.2048, "lagrangian"), 4)
      3.2611
      >>> jg.exact.release_time(0.5, 1.0, 0.2048, "none")
      1.0
    """
    choice(memory, "memory", MEMORIES)
    tc = contact_time(alpha, t_star, gap)
    if math.isinf(tc) or math.isinf(t_star):
        return math.inf
    if memory == "none":
        return max(t_star, tc)
    if memory == "adhesion":
        return 2 * t_star
    return 2 * t_star + math.sqrt(max(2 * t_star**2 - gap / alpha, 0.0))


def _blocks(scene, x_switch):
    X0 = np.asarray(scene.X0, float)
    m = np.asarray(scene.m, float)
    left = X0 < x_switch
    n1 = int(left.sum())
    if n1 == 0 or n1 == X0.size:
        raise ValueError("scene must have particles on both sides of the force's switch point")
    rho = 1.0 if scene.rho_max is None else np.broadcast_to(np.asarray(scene.rho_max, float),
                                                             X0.shape)
    width = np.broadcast_to(m / rho, X0.shape)

    def cell(idx):
        return (X0[idx[1]] - X0[idx[0]]) if len(idx) > 1 else width[idx[0]]

    wl = cell(np.flatnonzero(left)[-2:]) if n1 > 1 else width[n1 - 1]
    wr = cell(np.flatnonzero(~left)[:2]) if X0.size - n1 > 1 else width[n1]
    a2, b1 = X0[n1] - wr / 2, X0[n1 - 1] + wl / 2
    ml, mr = m[:n1].sum(), m[n1:].sum()
    if abs(ml - mr) > 1e-9 * (ml + mr):
        raise ValueError(f"the exact solution needs blocks of equal mass, got {ml} and {mr}")
    if abs(0.5 * (a2 + b1) - x_switch) > 1e-9 * max(1.0, abs(x_switch)):
        raise ValueError("the gap must be centred on the switch point")
    return left, a2 - b1, m


def block_gap(scene, x_switch=0.0):
    """The gap g between the two blocks of ``scene`` (cell edge to cell edge).

    Args:
      scene: two blocks of equal mass on either side of ``x_switch``.
      x_switch: the force's switch point, the centre of the gap.

    Returns:
      g as a float.

    Raises:
      ValueError: no particle on one side, unequal masses, or a gap not centred on
        ``x_switch``.

    Example:
      >>> import jgranular as jg
      >>> round(jg.exact.block_gap(jg.two_blocks(20, gap=0.3)), 6)
      0.3
    """
    return float(_blocks(scene, x_switch)[1])


def two_blocks(scene, force, t, *, memory="adhesion"):
    """Exact solution for two equal blocks under a :class:`~jgranular.SwitchingForce`.

    Free displacement of the left block D(t) = αt²/2 (t ≤ t*), αt*² − α(t − 2t*)²/2 after;
    σ = +1 on the left block, −1 on the right. Contact at D(t_c) = g/2 (if ever). While
    stuck U = 0 and Γ = −D'(t)·min(M_i, M − M_i) (M_i: mass up to the right edge of cell i).
    ``adhesion``: stuck on [t_c, 2t*], then X = X0 + σ(g/2 − α(t − 2t*)²/2).
    ``lagrangian``: X = X0 + σ·min(D, g/2), released at 2t* + sqrt(2t*² − g/α).
    ``none``: the velocity is reset at contact, so the blocks are released at t_r = t* (or
    at t_c, when they meet after t*) from rest: X = X0 + σ(g/2 − α(t − t_r)²/2); Γ ≡ 0. The
    scheme reproduces this to round-off when t* is on the time grid and t_c ≤ t* (a contact
    after t* is resolved to O(dt) by the step that makes it).
    At t = t_c, U and Γ jump (the right limit is returned).

    Args:
      scene: two equal blocks (e.g. from :func:`jgranular.two_blocks`).
      force: the SwitchingForce (α, t*, x_switch).
      t: times [T].
      memory: "adhesion", "lagrangian" or "none".

    Returns:
      A :class:`jgranular.Trajectory` of numpy float64 arrays: t [T], X, U, U_free, Gamma
      [T, n]. At t = t_c, U and Γ are the right limits.

    Raises:
      ValueError: an unknown ``memory``, a scene that is not two equal blocks centred on the
        switch point, or α < 0, t* < 0.

    Example:
      >>> import jgranular as jg
      >>> s = jg.two_blocks(100)
      >>> ex = jg.exact.two_blocks(s, jg.SwitchingForce(0.5, 1.0), [0.0, 3.0])
      >>> round(float(ex.X[1, 0] - ex.X[0, 0]), 4)  # g/2 − α(3 − 2t*)²/2, after the release
      -0.1476
    """
    choice(memory, "memory", MEMORIES)
    alpha, t_star, xs = (float(np.asarray(v)) for v in (force.alpha, force.t_star, force.x_switch))
    _check_closed_form(alpha, t_star)
    left, g, m = _blocks(scene, xs)
    sigma = np.where(left, 1.0, -1.0)
    X0 = np.asarray(scene.X0, float)
    t = np.atleast_1d(np.asarray(t, float))
    D, dD = _free_displacement(alpha, t_star, t)
    D, dD = D[:, None], dD[:, None]
    tc = contact_time(alpha, t_star, g)
    tr = release_time(alpha, t_star, g, memory)
    tt = t[:, None]
    stuck = (tt >= tc) & (tt < tr)
    M = np.cumsum(m)
    lever = np.minimum(M, M[-1] - M)
    U_free = sigma * dD
    U = np.where(stuck, 0.0, U_free)
    if memory == "adhesion":
        after = sigma * (0.5 * g - 0.5 * alpha * (tt - 2 * t_star) ** 2)
        disp = np.where(tt < tc, sigma * D, np.where(stuck, sigma * 0.5 * g, after))
    elif memory == "lagrangian":
        disp = sigma * np.where(tt >= tc, np.minimum(D, 0.5 * g), D)
    else:  # none: from rest at t_r, pulled apart by −σα
        late = tt - (tr if math.isfinite(tr) else 0.0)
        after = sigma * (0.5 * g - 0.5 * alpha * late**2)
        disp = np.where(tt < tc, sigma * D, np.where(stuck, sigma * 0.5 * g, after))
        U = np.where(tt < tc, U_free, np.where(stuck, 0.0, -sigma * alpha * late))
    X = X0 + disp
    Gamma = np.where(stuck, -dD * lever, 0.0) if memory != "none" else np.zeros_like(X)
    return Trajectory(t=t, X=X, U=U, U_free=U_free, Gamma=Gamma + 0.0 * X)


def _hetero_mass(y):
    """F(y) = ∫_0^y ρ_0: cumulative mass of the heterogeneous scene at label y."""
    return 0.8 * (1.2 * y - (0.1 / np.pi) * np.sin(2 * np.pi * (y - 0.5)))


def heterogeneous(scene, t, *, alpha=0.5):
    """Exact solution of the paper's heterogeneous scene (ρ_0 = 0.8ρ*_0 on [0, 1]).

    Force +α for x < ½, −α for x > ½ (use ``SwitchingForce(alpha, inf, x_switch=0.5)``).
    Since ρ_0/ρ*_0 = 0.8, the labels y (initial positions) with ``|y − ½| ≤ a``,
    a = min(2.5αt², ½), form the congested zone [½ − 0.8a, ½ + 0.8a], where ρ = ρ*, U = 0
    and X = ½ + 0.8(y − ½); the others translate freely, X = y ± αt²/2. Inside the zone
    Γ = −αt·min(F(y) − F(½ − a), F(½ + a) − F(y)), F the cumulative mass. With α = ½ the zone
    is [½ − t², ½ + t²], fully congested at t = sqrt(0.4) on [0.1, 0.9].

    Args:
      scene: from :func:`jgranular.heterogeneous`.
      t: times [T].
      alpha: force magnitude (the paper: 0.5).

    Returns:
      A :class:`jgranular.Trajectory` of numpy float64 arrays: t [T], X, U, U_free, Gamma
      [T, n].

    Example:
      At t = 0.5 the zone is [¼, ¾]; the particle nearest ½ is in it and at rest:

      >>> import jgranular as jg
      >>> s = jg.heterogeneous(100)
      >>> ex = jg.exact.heterogeneous(s, [0.5])
      >>> float(ex.U[0, 50]), bool(ex.Gamma[0, 50] < 0)
      (0.0, True)
    """
    t = np.atleast_1d(np.asarray(t, float))[:, None]
    y = np.asarray(scene.X0, float)
    m = np.asarray(scene.m, float)
    sigma = np.where(y < 0.5, 1.0, -1.0)
    # free particles move 0.5·α·t²; a label y joins when its free position meets the zone
    # edge ½ − 0.8·a: ½ − a + αt²/2 = ½ − 0.8a  ⇒  a = 2.5·αt²
    a = np.minimum(2.5 * alpha * t**2, 0.5)
    inside = np.abs(y - 0.5) <= a
    X = np.where(inside, 0.5 + 0.8 * (y - 0.5), y + sigma * 0.5 * alpha * t**2)
    U_free = sigma * alpha * t + 0.0 * X
    U = np.where(inside, 0.0, U_free)
    M = np.cumsum(m)
    Gamma = np.where(
        inside,
        -alpha * t * np.minimum(M - _hetero_mass(0.5 - a), _hetero_mass(0.5 + a) - M),
        0.0,
    )
    return Trajectory(t=t[:, 0], X=X, U=U, U_free=U_free, Gamma=Gamma)


def wall_particle(scene, force, t, *, memory="adhesion"):
    """Exact solution for one particle at a left wall under a :class:`~jgranular.SwitchingForce`
    (Maury's gluey particle, eq. ``glueyparticle``).

    The particle starts at rest at the gap q0 = X0 − w/2 − left (w = m/ρ*), on the side
    x ≥ x_switch where the force is −α (towards the wall) until t* and +α after. It is half
    of the equal two-block problem with g = 2q0 (the wall is the blocks' mirror plane): free
    gap q0 − D(t), contact at t1 = sqrt(2q0/α) (:func:`contact_time` with g = 2q0), release
    at 2t* (adhesion), t* (none), 2t* + sqrt(2t*² − 2q0/α) (lagrangian, where
    q(t) = max(0, q0 − D(t))). While stuck U = 0 and the wall's reaction is Maury's
    γ = m·u_free ≤ 0 (adhesion; 0 for none). Γ at the particle's right (free) edge is 0.

    Args:
      scene: one particle, at rest, with a left wall (``Scene(..., walls=(left, ...))``).
      force: the SwitchingForce, with x_switch ≤ left + w/2 (the particle never crosses it).
      t: times [T].
      memory: "adhesion", "lagrangian" or "none".

    Returns:
      :class:`jgranular.Trajectory` with X, U, U_free, Gamma [T, 1] and wall_reaction [T, 2].

    >>> import jgranular as jg
    >>> s = jg.Scene([1.0], [0.6], [0.0], walls=(0.0, None))
    >>> ex = jg.exact.wall_particle(s, jg.SwitchingForce(0.5, 1.0, x_switch=0.0), [1.0])
    >>> float(ex.X[0, 0]), float(ex.wall_reaction[0, 0])
    (0.5, -0.5)
    """
    choice(memory, "memory", MEMORIES)
    alpha, t_star, xs = (float(np.asarray(v)) for v in (force.alpha, force.t_star, force.x_switch))
    _check_closed_form(alpha, t_star)
    if np.shape(scene.X0) != (1,) or scene.walls[0] is None:
        raise ValueError("the closed form needs one particle and a left wall")
    m = float(np.asarray(scene.m)[0])
    rho = 1.0 if scene.rho_max is None else float(np.reshape(np.asarray(scene.rho_max), -1)[0])
    w = m / rho
    left = float(np.asarray(scene.walls[0]))
    X0 = float(np.asarray(scene.X0)[0])
    if float(np.asarray(scene.U0)[0]) != 0.0:
        raise ValueError("the closed form needs the particle at rest (U0 = 0)")
    if xs > left + 0.5 * w:
        raise ValueError(f"the closed form needs x_switch <= left + w/2 = {left + 0.5 * w}, "
                         f"got {xs}")
    q0 = X0 - 0.5 * w - left
    t = np.atleast_1d(np.asarray(t, float))
    D, dD = _free_displacement(alpha, t_star, t)
    tc = contact_time(alpha, t_star, 2 * q0)
    tr = release_time(alpha, t_star, 2 * q0, memory)
    u_free = -dD
    stuck = (t >= tc) & (t < tr)
    if memory == "lagrangian":
        q = np.maximum(q0 - D, 0.0)
        U = np.where(stuck, 0.0, u_free)
    else:
        late = t - (tr if math.isfinite(tr) else 0.0)
        if memory == "adhesion":
            q_after, u_after = 0.5 * alpha * late**2, u_free
        else:
            q_after, u_after = 0.5 * alpha * late**2, alpha * late
        q = np.where(t < tc, q0 - D, np.where(stuck, 0.0, q_after))
        U = np.where(t < tc, u_free, np.where(stuck, 0.0, u_after))
    gamma = np.where(stuck, m * u_free, 0.0) if memory != "none" else np.zeros_like(t)
    X = left + 0.5 * w + q
    walls = np.stack([gamma, np.zeros_like(t)], axis=-1)
    return Trajectory(t=t, X=X[:, None], U=U[:, None], U_free=u_free[:, None],
                      Gamma=np.zeros((t.size, 1)), wall_reaction=walls)


def column(scene, g, t, *, memory="adhesion"):
    """Exact solution for a column released at rest above a floor under gravity g.

    Everything falls together, X_i = X0_i − g t²/2, and the pile grows from the floor:
    particle i lands, at rest for good, when its free fall meets its packed position
    P_i = left + Σ_{j<i} w_j + w_i/2 (w = m/ρ*), at t_i = sqrt(2(X0_i − P_i)/g). In the pile
    U = 0 and U_free = −g t; Γ is summed from the pile's free top,
    Γ_i = −g t Σ_{j > i, landed} m_j, and the floor's reaction is −g t·(landed mass)
    (adhesion and lagrangian alike: nothing is ever released). ``none``: Γ ≡ 0. The scheme
    is exact to round-off for any dt (free flight exact, a landing is a clipping).

    Args:
      scene: at rest with a left wall (the floor), e.g. :func:`jgranular.column`.
      g: gravity (> 0), the force −g of ``jgranular.gravity(g)``.
      t: times [T].
      memory: "adhesion", "lagrangian" or "none".

    Returns:
      :class:`jgranular.Trajectory` with X, U, U_free, Gamma [T, n] and wall_reaction [T, 2].

    >>> import jgranular as jg
    >>> ex = jg.exact.column(jg.column(4, density=0.5, height=1.0), 1.0, [0.0, 2.0])
    >>> [round(float(x), 4) for x in ex.X[1]]
    [0.0625, 0.1875, 0.3125, 0.4375]
    """
    choice(memory, "memory", MEMORIES)
    g = float(g)
    if not (math.isfinite(g) and g > 0):
        raise ValueError(f"g must be finite and > 0, got {g}")
    if scene.walls[0] is None:
        raise ValueError("the closed form needs a left wall (the floor)")
    if np.any(np.asarray(scene.U0) != 0):
        raise ValueError("the closed form needs the column at rest (U0 = 0)")
    m = np.asarray(scene.m, float)
    rho = 1.0 if scene.rho_max is None else np.asarray(scene.rho_max, float)
    w = np.broadcast_to(m / rho, m.shape)
    left = float(np.asarray(scene.walls[0]))
    X0 = np.asarray(scene.X0, float)
    P = left + np.cumsum(w) - 0.5 * w
    t_land = np.sqrt(np.maximum(2 * (X0 - P) / g, 0.0))
    t = np.atleast_1d(np.asarray(t, float))
    tt = t[:, None]
    landed = tt >= t_land
    X = np.where(landed, P, X0 - 0.5 * g * tt**2)
    U_free = -g * tt + 0.0 * X
    U = np.where(landed, 0.0, U_free)
    pile = np.where(landed, m, 0.0)
    above = np.sum(pile, axis=-1, keepdims=True) - np.cumsum(pile, axis=-1)
    if memory == "none":
        Gamma = np.zeros_like(X)
        floor = np.zeros(t.size)
    else:
        Gamma = np.where(landed, -g * tt * above, 0.0)
        floor = -g * t * pile.sum(axis=-1)
    walls = np.stack([floor, np.zeros_like(floor)], axis=-1)
    return Trajectory(t=t, X=X, U=U, U_free=U_free, Gamma=Gamma, wall_reaction=walls)
