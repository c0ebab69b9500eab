"""Plotting helpers (matplotlib only; the core never imports this module).

- :func:`eulerian_panels`: ρ, u, γ against x, one row per saved time, exact solution dashed.
- :func:`trajectory_fan`: particle paths X(t), every k-th particle, coloured by label.
- :func:`density_on_grid` / :func:`density_image`: ρ (or ρ/ρ*) sampled on an (x, t) grid
  from the Lagrangian cells, and its space–time image.
- :func:`animate`: ρ, u, γ frame by frame, written as a GIF (matplotlib's PillowWriter; no
  system tools needed).

>>> import jgranular as jg, jgranular.plot as jplot
>>> s = jg.two_blocks(20); f = jg.SwitchingForce(0.5, 1.0)
>>> traj = jg.simulate(s, f, 3.0, 0.1, save_at=[1.0, 3.0])
>>> fig = jplot.eulerian_panels(traj, s, exact=jg.exact.two_blocks(s, f, traj.t))
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._observables import eulerian

__all__ = ["eulerian_panels", "field_axes", "trajectory_fan", "density_on_grid",
           "density_image", "animate"]

_SIM = dict(color="C0", lw=1.6)
_EXACT = dict(color="k", lw=1.0, ls="--")


def _fields(traj, scene):
    """Eulerian fields of ``traj``; an exact (numpy float64) trajectory is cast to the scene's
    dtype first, so float32 runs without x64 do not warn about float64 requests."""
    dtype = np.dtype(scene.dtype)

    def cast(v):
        return v if v is None or np.asarray(v).dtype == dtype else np.asarray(v, dtype)

    fields = eulerian(type(traj)(**{k: cast(getattr(traj, k)) for k in
                                    ("t", "X", "U", "U_free", "Gamma")}), scene)
    return type(fields)(*(None if v is None else np.asarray(v) for v in fields))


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
    fields = _fields(traj, scene)
    fex = _fields(exact, scene) if exact is not None else None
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



def _new_axes(ax, figsize):
    import matplotlib.pyplot as plt

    if ax is not None:
        return ax.figure, ax
    fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
    return fig, ax


def _label_runs(labels):
    """(start, stop, label) for each run of equal consecutive labels."""
    labels = np.asarray(labels)
    cut = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    bounds = np.concatenate([[0], cut, [labels.size]])
    return [(int(a), int(b), labels[a]) for a, b in zip(bounds[:-1], bounds[1:])]


def trajectory_fan(traj, *, every=None, labels=None, exact=None, ax=None, title=None,
                   colors=None, lw=0.8):
    """Particle paths X_i(t) for every k-th particle, coloured by label.

    The first and last particle of each run of equal labels (e.g. the edges of each block)
    are always drawn, so block boundaries show even when ``every`` skips them.

    Args:
      traj: Trajectory with t [T] and X [T, n].
      every: draw every k-th particle (default: about 40 paths in all).
      labels: optional labels [n] (ints or strings, e.g. which block a particle started in);
        one colour and one legend entry per distinct label. None: one colour.
      exact: optional Trajectory on the same times, drawn dashed black on the same particles.
      ax: axes to draw on (default: a new figure).
      title: axes title.
      colors: optional {label: colour}.
      lw: line width.

    Returns:
      The matplotlib Figure.

    >>> import jgranular as jg, jgranular.plot as jplot
    >>> s = jg.two_blocks(20); f = jg.SwitchingForce(0.5, 1.0)
    >>> traj = jg.simulate(s, f, 3.0, 0.1, save_at=[0.5, 1, 1.5, 2, 2.5, 3])
    >>> fig = jplot.trajectory_fan(traj, every=2, labels=s.X0 > 0)
    >>> len(fig.axes)
    1
    """
    t = np.asarray(traj.t)
    X = np.asarray(traj.X)
    n = X.shape[-1]
    every = max(1, n // 40) if every is None else int(every)
    if every < 1:
        raise ValueError(f"every must be a positive integer, got {every}")
    lab = np.zeros(n, int) if labels is None else np.asarray(labels)
    if lab.shape != (n,):
        raise ValueError(f"labels must have shape ({n},), got {lab.shape}")
    fig, ax = _new_axes(ax, (7, 4.2))
    keep = np.zeros(n, bool)
    keep[::every] = True
    for a, b, _ in _label_runs(lab):
        keep[a] = keep[b - 1] = True
    distinct = list(dict.fromkeys(lab.tolist()))
    palette = {v: f"C{k % 10}" for k, v in enumerate(distinct)}
    palette.update(colors or {})
    Xex = None if exact is None else np.asarray(exact.X)
    for v in distinct:
        idx = np.flatnonzero(keep & (lab == v))
        name = None if labels is None else str(v)
        lines = ax.plot(t, X[:, idx], color=palette[v], lw=lw)
        if name is not None and lines:
            lines[0].set_label(name)
        if Xex is not None:
            ax.plot(t, Xex[:, idx], color="k", lw=0.6, ls="--")
    if Xex is not None:
        ax.plot([], [], color="k", lw=0.6, ls="--", label="exact")
    ax.set_xlabel("t")
    ax.set_ylabel("particle position X(t)")
    ax.set_xlim(t[0], t[-1])
    ax.grid(alpha=0.3)
    if labels is not None or Xex is not None:
        ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def density_on_grid(traj, scene, x, *, relative=False):
    """ρ (or ρ/ρ*) of every saved frame, sampled at the points ``x``.

    Each particle owns a cell (see :func:`jgranular.eulerian`) of density m_i / width; a
    point takes the density of the cell that contains it, 0 outside all cells. Across a void
    the two bordering cells stretch over it, so their density is small but not 0.

    Args:
      traj: Trajectory with X [T, n] (or [n]).
      scene: the Scene that produced it (masses, ρ*).
      x: sample points [nx].
      relative: return ρ/ρ* (1 where congested) instead of ρ.

    Returns:
      numpy float64 array [T, nx] ([nx] for a single frame).

    >>> import jgranular as jg, jgranular.plot as jplot, numpy as np
    >>> s = jg.two_blocks(20)
    >>> traj = jg.simulate(s, jg.SwitchingForce(0.5, 1.0), 1.0, 0.1, save_at=[1.0])
    >>> jplot.density_on_grid(traj, s, np.linspace(-1, 1, 5)).shape
    (2, 5)
    """
    fields = _fields(traj, scene)
    x = np.asarray(x, float)
    rho = np.asarray(fields.rho, float)
    if relative:
        rho = rho / np.asarray(fields.rho_max, float)
    single = rho.ndim == 1
    edges = np.concatenate([np.asarray(fields.left, float)[..., None],
                            np.asarray(fields.edges, float)], axis=-1)
    rho, edges = np.atleast_2d(rho), np.atleast_2d(edges)
    n = rho.shape[-1]
    out = np.zeros((rho.shape[0], x.size))
    for k in range(rho.shape[0]):
        idx = np.searchsorted(edges[k], x, side="right") - 1
        inside = (idx >= 0) & (idx < n)
        out[k] = np.where(inside, rho[k][np.clip(idx, 0, n - 1)], 0.0)
    return out[0] if single else out


def _centres_to_edges(c):
    c = np.asarray(c, float)
    if c.size == 1:
        return np.array([c[0] - 0.5, c[0] + 0.5])
    mid = 0.5 * (c[1:] + c[:-1])
    return np.concatenate([[c[0] - (mid[0] - c[0])], mid, [c[-1] + (c[-1] - mid[-1])]])


def density_image(traj, scene, *, nx=400, xlim=None, relative=False, ax=None, title=None,
                  cmap="viridis", vmax=None, colorbar=True):
    """Space–time image of the density: x across, t upwards, colour ρ (or ρ/ρ*).

    Built with :func:`density_on_grid` on ``nx`` points and one row per saved frame, so save
    many frames (e.g. ``save_at=np.linspace(0, T, 200)[1:]``) for a smooth image.

    Args:
      traj: Trajectory with t [T] and X [T, n].
      scene: the Scene (masses, ρ*).
      nx: number of x samples.
      xlim: (x_min, x_max); default: the extent of all cells over all frames.
      relative: show ρ/ρ* (1 = congested) instead of ρ.
      ax: axes to draw on (default: a new figure).
      title: axes title.
      cmap, vmax: colour map and top of the colour scale (default: max of the data, at least 1).
      colorbar: add a colour bar.

    Returns:
      The matplotlib Figure.

    >>> import jgranular as jg, jgranular.plot as jplot, numpy as np
    >>> s = jg.two_blocks(20); f = jg.SwitchingForce(0.5, 1.0)
    >>> traj = jg.simulate(s, f, 3.0, 0.1, save_at=np.linspace(0.1, 3, 30))
    >>> fig = jplot.density_image(traj, s, nx=100)
    """
    t = np.asarray(traj.t)
    if xlim is None:
        fields = _fields(traj, scene)
        xlim = (float(np.min(fields.left)), float(np.max(fields.edges)))
    x = np.linspace(xlim[0], xlim[1], int(nx))
    img = density_on_grid(traj, scene, x, relative=relative)
    fig, ax = _new_axes(ax, (7, 4.2))
    top = max(1.0, float(np.max(img))) if vmax is None else vmax
    mesh = ax.pcolormesh(_centres_to_edges(x), _centres_to_edges(t), np.atleast_2d(img),
                         cmap=cmap, vmin=0.0, vmax=top, shading="flat", rasterized=True)
    if colorbar:
        fig.colorbar(mesh, ax=ax, label="ρ/ρ*" if relative else "density ρ")
    ax.set_xlabel("x")
    ax.set_ylabel("t")
    if title:
        ax.set_title(title)
    return fig


def animate(traj, scene, path, *, exact=None, fps=10, every=1, xlim=None, dpi=72, title=None):
    """Write an animated GIF of ρ, u and γ (three panels), one frame per saved time.

    Needs only matplotlib and pillow (a matplotlib dependency; the same route as
    ``matplotlib.animation.PillowWriter``), no ffmpeg or ImageMagick. The axes are drawn once
    and each frame redraws only the data (blitting).

    Args:
      traj: Trajectory with t [T] and X, U, Gamma [T, n].
      scene: the Scene (masses, ρ*).
      path: output file (``.gif``); its folder is created.
      exact: optional exact Trajectory on the same times, dashed.
      fps: frames per second.
      every: use every k-th saved frame.
      xlim: x range (default: the extent of all cells).
      dpi: resolution.
      title: text before the time in each frame's title.

    Returns:
      The path written (a ``pathlib.Path``).

    >>> import jgranular as jg, jgranular.plot as jplot, numpy as np, tempfile, os
    >>> s = jg.two_blocks(20); f = jg.SwitchingForce(0.5, 1.0)
    >>> traj = jg.simulate(s, f, 3.0, 0.1, save_at=np.linspace(0.5, 3, 6))
    >>> path = jplot.animate(traj, s, os.path.join(tempfile.mkdtemp(), "blocks.gif"))
    >>> path.suffix, path.stat().st_size > 0
    ('.gif', True)
    """
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"path must end in .gif, got {str(path)!r}")
    t = np.asarray(traj.t)
    ks = list(range(0, len(t), max(1, int(every))))
    runs = [(_fields(traj, scene), _SIM, "jgranular")]
    if exact is not None:
        runs.append((_fields(exact, scene), _EXACT, "exact"))
    fields = runs[0][0]
    if xlim is None:
        xlim = (float(np.min(fields.left)), float(np.max(fields.edges)))
    rho_top = 1.15 * max(1.0, float(np.max(fields.rho_max)))
    limits = (0.0, rho_top), _range(fields.u, ks), _range(fields.gamma, ks)

    def frame_data(f, k):
        fr = _frame(f, k)
        gaps = np.diff(fr["x"])
        void = gaps > 5 * np.median(gaps) if gaps.size else np.zeros(0, bool)
        return (fr["rho"], np.concatenate([[fr["left"]], fr["edges"]]),
                (_broken(fr["x"], void), _broken(fr["u"], void)),
                (_broken(fr["edges"], void), _broken(fr["gamma"], void)))

    fig = plt.figure(figsize=(11, 3.2), dpi=dpi)
    FigureCanvasAgg(fig)  # draw off-screen whatever the backend
    try:
        axes = fig.subplots(1, 3)
        fig.subplots_adjust(left=0.06, right=0.99, bottom=0.16, top=0.8, wspace=0.25)
        names = ("density ρ", "velocity u", "adhesion potential γ")
        for ax, lim, name in zip(axes, limits, names):
            ax.set_xlim(*xlim)
            ax.set_ylim(*lim)
            ax.set_xlabel("x")
            ax.set_title(name, fontsize=10)
            ax.grid(alpha=0.3)
        moving, updates = [], []
        for f, style, label in runs:
            rho, edges, u, g = frame_data(f, ks[0])
            stairs = axes[0].stairs(rho, edges, label=label, animated=True, **style)
            (line_u,) = axes[1].plot(*u, label=label, animated=True, **style)
            (line_g,) = axes[2].plot(*g, label=label, animated=True, **style)
            moving += [stairs, line_u, line_g]
            updates.append((f, stairs, line_u, line_g))
        has_rho_max = not np.allclose(fields.rho_max, 1.0)
        if has_rho_max:
            rho_max_stairs = axes[0].stairs(fields.rho_max[ks[0]], frame_data(fields, ks[0])[1],
                                            color="C3", lw=0.8, ls=":", label="ρ*",
                                            animated=True)
            moving.append(rho_max_stairs)
        if len(runs) > 1 or has_rho_max:
            axes[0].legend(loc="lower center", fontsize=8)
        heading = fig.text(0.5, 0.93, "", ha="center", fontsize=12, animated=True)
        moving.append(heading)
        fig.canvas.draw()
        background = fig.canvas.copy_from_bbox(fig.bbox)
        frames = []
        for k in ks:
            fig.canvas.restore_region(background)
            for f, stairs, line_u, line_g in updates:
                rho, edges, u, g = frame_data(f, k)
                stairs.set_data(rho, edges)
                line_u.set_data(*u)
                line_g.set_data(*g)
            if has_rho_max:
                rho_max_stairs.set_data(fields.rho_max[k], frame_data(fields, k)[1])
            heading.set_text(f"{title + ',  ' if title else ''}t = {t[k]:.3f}")
            for artist in moving:
                fig.draw_artist(artist)
            frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB"))
    finally:
        plt.close(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps),
                   loop=0)
    return path
