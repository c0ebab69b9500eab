"""Closed-form solutions to test against (numpy float64, whatever JAX's precision).

- :func:`two_blocks`: two equal blocks under the paper's switching force, both memory models,
  any t* (contact before or after t*, or no contact at all).
- :func:`heterogeneous`: the paper's variable-ρ* scene and its growing congested zone.

Each returns a :class:`jgranular.Trajectory` of numpy arrays with the fields of a simulation.
Derivations: ``docs/model.md`` §4.
"""

from __future__ import annotations

import math

import numpy as np

from ._trajectory import Trajectory

__all__ = ["two_blocks", "heterogeneous", "contact_time", "release_time", "block_gap"]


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
    """When the stuck blocks separate: 2t* (adhesion), 2t* + sqrt(2t*² − g/α) (lagrangian).

    Args:
      alpha, t_star, gap: as in :func:`contact_time`.
      memory: "adhesion" or "lagrangian".

    Returns:
      The release time as a float; inf when the blocks never touch or t* = inf.

    Raises:
      ValueError: as :func:`contact_time`.

    Example:
      >>> import jgranular as jg
      >>> jg.exact.release_time(0.5, 1.0, 0.2048)
      2.0
      >>> round(jg.exact.release_time(0.5, 1.0, 0.2048, "lagrangian"), 4)
      3.2611
    """
    if math.isinf(contact_time(alpha, t_star, gap)) or math.isinf(t_star):
        return math.inf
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
    At t = t_c, U and Γ jump (the right limit is returned).

    Args:
      scene: two equal blocks (e.g. from :func:`jgranular.two_blocks`).
      force: the SwitchingForce (α, t*, x_switch).
      t: times [T].
      memory: "adhesion" or "lagrangian".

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
    if memory not in ("adhesion", "lagrangian"):
        raise ValueError(f"memory must be 'adhesion' or 'lagrangian', got {memory!r}")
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
    if memory == "adhesion":
        after = sigma * (0.5 * g - 0.5 * alpha * (tt - 2 * t_star) ** 2)
        disp = np.where(tt < tc, sigma * D, np.where(stuck, sigma * 0.5 * g, after))
    else:
        disp = sigma * np.where(tt >= tc, np.minimum(D, 0.5 * g), D)
    X = X0 + disp
    U = np.where(stuck, 0.0, U_free)
    Gamma = np.where(stuck, -dD * lever, 0.0)
    return Trajectory(t=t, X=X, U=U, U_free=U_free, Gamma=Gamma + 0.0 * X)


def _hetero_mass(y):
    """F(y) = ∫_0^y ρ_0: cumulative mass of the heterogeneous scene at label y."""
    return 0.8 * (1.2 * y - (0.1 / np.pi) * np.sin(2 * np.pi * (y - 0.5)))


def heterogeneous(scene, t, *, alpha=0.5):
    """Exact solution of the paper's heterogeneous scene (ρ_0 = 0.8ρ*_0 on [0, 1]).

    Force +α for x < ½, −α for x > ½ (use ``SwitchingForce(alpha, inf, x_switch=0.5)``).
    Since ρ_0/ρ*_0 = 0.8, the labels y (initial positions) with ``|y − ½| ≤ a``,
    a = min(2.5αt², ½), form the congested zone [½ − 0.8a, ½ + 0.8a], where ρ = ρ*, U = 0 and X = ½ + 0.8(y − ½);
    the others translate freely, X = y ± αt²/2. Inside the zone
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
