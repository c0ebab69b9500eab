"""Plotting helpers (matplotlib only; the core never imports this module).

>>> import jgranular as jg, jgranular.plot as jplot
>>> s = jg.two_blocks(200); f = jg.SwitchingForce(0.5, 1.0)
>>> traj = jg.simulate(s, f, 3.0, 0.01, save_at=[1.0, 3.0])
>>> fig = jplot.eulerian_panels(traj, s, exact=jg.exact.two_blocks(s, f, traj.t))
"""

from __future__ import annotations

import numpy as np

from ._observables import eulerian

__all__ = ["eulerian_panels", "field_axes"]

_SIM = dict(color="C0", lw=1.6)
_EXACT = dict(color="k", lw=1.0, ls="--")


def _frame(fields, k):
    return {name: np.asarray(v)[k] for name, v in fields._asdict().items()}


def field_axes(axes, fields, k, *, label=None, style=None, show_rho_max=True):
    """Draw ρ (cells as stairs), u and γ of frame ``k`` of ``fields`` (EulerianFields) on
    three axes."""
    style = style or _SIM
    fr = _frame(fields, k)
    edges = np.concatenate([[fr["left"]], fr["edges"]])
    ax_rho, ax_u, ax_g = axes
    ax_rho.stairs(fr["rho"], edges, label=label, **style)
    if show_rho_max and not np.allclose(fr["rho_max"], 1.0):
        ax_rho.stairs(fr["rho_max"], edges, color="C3", lw=0.8, ls=":", label="ρ*")
    # break the lines across voids instead of drawing ramps through them
    gaps = np.diff(fr["x"])
    void = gaps > 5 * np.median(gaps) if gaps.size else np.zeros(0, bool)
    ax_u.plot(_broken(fr["x"], void), _broken(fr["u"], void), label=label, **style)
    ax_g.plot(_broken(fr["edges"], void), _broken(fr["gamma"], void), label=label, **style)


def _broken(values, void):
    """Insert NaN between i and i + 1 wherever ``void[i]``, so a line stops there."""
    return np.insert(np.asarray(values, float), np.flatnonzero(void) + 1, np.nan)


def _range(values, ks):
    """A y-range shared by all rows, so round-off (1e-17) is not blown up to full scale."""
    v = np.asarray(values)[ks]
    lo, hi = float(np.min(v, initial=0.0)), float(np.max(v, initial=0.0))
    pad = max(0.08 * (hi - lo), 1e-3)
    return lo - pad, hi + pad


def eulerian_panels(traj, scene, *, exact=None, times=None, title=None, xlim=None, notes=None):
    """A grid of panels: one row per saved time, columns ρ, u, γ against x; the exact
    solution (a Trajectory, e.g. from :mod:`jgranular.exact`) dashed on top.

    Args:
      traj: Trajectory [T, n].
      scene: the Scene (masses, ρ*).
      exact: optional exact Trajectory on the same save times.
      times: which save times to show (default: all but t = 0 if more than one).
      title: figure title.
      xlim: x range.
      notes: optional {time: text} shown in the row labels (e.g. "jump" at a contact time).

    Returns:
      The matplotlib Figure.
    """
    import matplotlib.pyplot as plt

    t = np.asarray(traj.t)
    ks = list(range(len(t))) if times is None else [int(np.argmin(np.abs(t - s))) for s in times]
    fields = eulerian(traj, scene)
    fex = eulerian(exact, scene) if exact is not None else None
    fig, axes = plt.subplots(len(ks), 3, figsize=(12, 2.3 * len(ks) + 0.6), squeeze=False,
                             sharex=True, constrained_layout=True)
    for row, k in zip(axes, ks):
        field_axes(row, fields, k, label="jgranular")
        if fex is not None:
            field_axes(row, fex, k, label="exact", style=_EXACT, show_rho_max=False)
        note = next((v for s, v in (notes or {}).items() if abs(s - t[k]) < 1e-9), "")
        row[0].set_ylabel(f"t = {t[k]:.3g}" + (f"\n{note}" if note else ""))
        rho_top = max(1.0, float(np.max(np.asarray(fields.rho_max)[k])))
        row[0].set_ylim(0, 1.15 * rho_top)
        row[1].set_ylim(*_range(fields.u, ks))
        row[2].set_ylim(*_range(fields.gamma, ks))
        for ax in row:
            ax.grid(alpha=0.3)
            if xlim is not None:
                ax.set_xlim(*xlim)
    for ax, name in zip(axes[0], ("density ρ", "velocity u", "adhesion potential γ")):
        ax.set_title(name)
    for ax in axes[-1]:
        ax.set_xlabel("x")
    axes[0][1].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    return fig

