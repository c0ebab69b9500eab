"""Trajectory files: an atomic writer and a validating ``.npz`` loader.

Format (one ``np.savez`` archive, no pickled objects):

========== =========== ===================================================================
key        shape       meaning
========== =========== ===================================================================
t          [T]         save times, strictly increasing, t[0] ≥ 0
X          [T, n]      positions
U          [T, n]      velocities (optional)
U_free     [T, n]      free velocities (optional)
Gamma      [T, n]      adhesion potential (optional)
m          [n]         masses
X0         [n]         initial positions
U0         [n]         initial velocities (optional; else U_free[0] when t[0] = 0, else 0)
rho_max    [] or [n]   maximal density ρ* (optional; absent means ρ* = 1)
walls      [2]         left and right wall (optional; −inf / +inf: no wall on that side)
wall_reaction [T, 2]   Γ at the walls (optional)
meta_*     any         numeric metadata (e.g. ``meta_alpha``), returned in ``meta``
========== =========== ===================================================================

Every array is real floating point; on loading they are cast to the dtype of ``X``.

Density files (:func:`load_density_npz`, for ``jgranular fit`` from imaging-like data): one
``np.savez`` archive with ``t`` [T] (observation times, increasing, > 0), ``edges`` [B + 1]
(bin edges, increasing), ``rho`` [T, B] (mass per bin over bin width, as
``jgranular.Density``), the scene ``m``, ``X0`` [n] and optionally ``U0`` [n], ``rho_max``
([] or [n]) and ``sigma`` [] (the noise level of the quantile positions, default 1).
Anything else (missing or unknown keys, pickled objects, wrong shapes, NaN/inf, times out of
order, a scene that violates ρ ≤ ρ*) raises a ``ValueError`` that names the file and the key.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
import zlib
from typing import NamedTuple

import numpy as np

__all__ = ["atomic_write", "save_trajectory_npz", "load_trajectory_npz", "load_scene_npz",
           "TrajectoryFile", "save_density_npz", "load_density_npz", "DensityFile",
           "is_density_npz"]

_FRAMES = ("X", "U", "U_free", "Gamma")
_REQUIRED = ("t", "X", "m", "X0")
_OPTIONAL = ("U", "U_free", "Gamma", "U0", "rho_max", "walls", "wall_reaction")


def atomic_write(path, write):
    """Write a file through a temporary file in the same folder and a rename: after an error
    or Ctrl-C no partial file is left at ``path`` (an older file there is kept intact).

    ``write(fileobj)`` writes the content to a binary file object. The data are flushed to
    disk before the rename, and the file gets the permissions of a plain ``open(path, "w")``
    (0o666 less the umask), not the 0o600 of a temporary file.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.splitext(path)[1])
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class TrajectoryFile(NamedTuple):
    """What :func:`load_trajectory_npz` returns: ``traj, scene, meta = load_trajectory_npz(p)``."""

    traj: object  # jgranular.Trajectory of numpy arrays (absent fields are None)
    scene: object  # jgranular.Scene
    meta: dict


def _validated(arrays, source):
    """Check keys, dtypes, shapes and values; return (arrays cast to X's dtype, meta)."""
    keys = set(arrays)
    meta = {k[len("meta_"):]: arrays[k] for k in keys if k.startswith("meta_")}
    keys -= {f"meta_{k}" for k in meta}
    missing = [k for k in _REQUIRED if k not in keys]
    unknown = sorted(keys - set(_REQUIRED) - set(_OPTIONAL))
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing keys {missing}")
        if unknown:
            parts.append(f"unknown keys {unknown}")
        raise ValueError(
            f"{source}: not a jgranular trajectory file ({'; '.join(parts)}; found "
            f"{sorted(arrays)}, expected {list(_REQUIRED)} and optionally {list(_OPTIONAL)})"
        )
    for k in keys:
        v = arrays[k]
        if v.dtype.kind != "f":
            raise ValueError(
                f"{source}: '{k}' must be a real floating-point array, got dtype {v.dtype}")
    dtype = arrays["X"].dtype
    a = {k: np.asarray(arrays[k], dtype) for k in keys}
    t, X = a["t"], a["X"]
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"{source}: 't' must be a non-empty 1-D array, got shape {t.shape}")
    if X.ndim != 2 or X.shape[0] != t.size or X.shape[1] == 0:
        raise ValueError(f"{source}: 'X' must have shape [T, n] = [{t.size}, n > 0], got {X.shape}")
    n = X.shape[1]
    expected = {k: (t.size, n) for k in _FRAMES} | {"m": (n,), "X0": (n,), "U0": (n,),
                                                   "walls": (2,), "wall_reaction": (t.size, 2)}
    for k, shape in expected.items():
        if k in a and a[k].shape != shape:
            raise ValueError(
                f"{source}: '{k}' must have shape {list(shape)}, got {list(a[k].shape)}")
    if "rho_max" in a and a["rho_max"].shape not in ((), (n,)):
        raise ValueError(f"{source}: 'rho_max' must be a scalar or have shape [{n}], "
                         f"got {list(a['rho_max'].shape)}")
    _check_walls(a, source)
    for k in ("t", "m", "X0", "U0", "wall_reaction", *_FRAMES):
        if k in a and not np.all(np.isfinite(a[k])):
            idx = tuple(int(i) for i in np.unravel_index(int(np.argmax(~np.isfinite(a[k]))),
                                                            a[k].shape))
            where = ", ".join(map(str, idx))
            raise ValueError(f"{source}: '{k}' must be finite; {k}[{where}] = {a[k][idx]}")
    if t[0] < 0 or np.any(np.diff(t) <= 0):
        raise ValueError(f"{source}: 't' must be increasing from t[0] >= 0, got {t}")
    for k, v in meta.items():
        if v.dtype.kind not in "fiub":
            raise ValueError(f"{source}: 'meta_{k}' must be numeric, got dtype {v.dtype}")
    return a, meta


def _check_walls(a, source):
    if "walls" not in a:
        return
    w = a["walls"]
    if w.shape != (2,):
        raise ValueError(f"{source}: 'walls' must have shape [2] (left, right), "
                         f"got {list(w.shape)}")
    if np.isnan(w).any() or w[0] == np.inf or w[1] == -np.inf:
        raise ValueError(f"{source}: 'walls' must be finite, or -inf (no left wall) / inf "
                         f"(no right wall), got {w.tolist()}")


def _walls_of(a):
    if "walls" not in a:
        return None
    return tuple(None if np.isinf(v) else float(v) for v in a["walls"])


def _scene_from(a, source):
    from ._scene import Scene

    if "U0" in a:
        U0 = a["U0"]
    elif "U_free" in a and a["t"][0] == 0:
        U0 = a["U_free"][0]
    else:
        U0 = np.zeros_like(a["X0"])
    try:
        return Scene(a["m"], a["X0"], U0, a.get("rho_max"), walls=_walls_of(a))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: {e}") from None


_SCENE_REQUIRED = ("m", "X0", "U0")
_SCENE_OPTIONAL = ("rho_max", "walls")


def load_scene_npz(path):
    """Read a user's initial data (``jgranular simulate --scene FILE.npz``) as a ``jg.Scene``.

    Keys: m, X0, U0 [n] (required), rho_max ([] or [n]) and walls ([2]: left, right, with
    −inf / +inf for no wall on that side) optional; real floating point, cast to X0's dtype.
    Opened with ``allow_pickle=False``. The scene is validated like ``jg.Scene`` (sorted,
    finite, ρ ≤ ρ*, inside the walls, ...).

    Raises:
      FileNotFoundError: no such file.
      ValueError: not an ``.npz`` archive, missing or unknown keys, or a scene that
        ``jg.Scene`` rejects (the message names the file and the key or the rule).
    """
    source = os.fspath(path)
    with open(source, "rb") as fh:
        if not fh.read(4).startswith((b"PK\x03\x04", b"PK\x05\x06")):
            raise ValueError(f"{source}: not an .npz archive of initial data")
        fh.seek(0)
        arrays = _read_members(fh, source)
    keys = set(arrays)
    missing = [k for k in _SCENE_REQUIRED if k not in keys]
    unknown = sorted(keys - set(_SCENE_REQUIRED) - set(_SCENE_OPTIONAL))
    if missing or unknown:
        raise ValueError(f"{source}: not a scene file (missing keys {missing}, unknown keys "
                         f"{unknown}; expected {list(_SCENE_REQUIRED)} and optionally "
                         f"{list(_SCENE_OPTIONAL)})")
    for k, v in arrays.items():
        if v.dtype.kind != "f":
            raise ValueError(
                f"{source}: '{k}' must be a real floating-point array, got dtype {v.dtype}")
    dtype = arrays["X0"].dtype
    a = {k: np.asarray(v, dtype) for k, v in arrays.items()}
    _check_walls(a, source)
    from ._scene import Scene

    try:
        return Scene(a["m"], a["X0"], a["U0"], a.get("rho_max"), walls=_walls_of(a))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: {e}") from None


def _read_archive(source, what="a trajectory"):
    """{key: numpy array} of the .npz archive at ``source`` (no pickles)."""
    with open(source, "rb") as fh:  # FileNotFoundError etc. pass through as they are
        magic = fh.read(6)
        if magic.startswith(b"\x93NUMPY"):
            raise ValueError(f"{source}: a single .npy array, not an .npz archive of {what}")
        if not magic.startswith((b"PK\x03\x04", b"PK\x05\x06")):
            raise ValueError(f"{source}: not an .npz archive (no zip header; "
                             f"the file starts with {magic!r})")
        fh.seek(0)
        return _read_members(fh, source)


def _read_members(fh, source):
    try:
        archive = np.load(fh, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise ValueError(f"{source}: not a readable .npz archive ({e})") from None
    arrays = {}
    with archive:
        for k in archive.files:
            try:
                arrays[k] = np.asarray(archive[k])
            except ValueError as e:
                if "allow_pickle" in str(e):
                    raise ValueError(f"{source}: '{k}' holds pickled Python objects, which are "
                                     "not loaded (allow_pickle=False)") from None
                raise ValueError(f"{source}: '{k}' is not readable ({e})") from None
            except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
                raise ValueError(f"{source}: '{k}' is damaged ({e})") from None
    return arrays


def load_trajectory_npz(path):
    """Read and validate a trajectory file written by :func:`save_trajectory_npz`.

    Opened with ``allow_pickle=False``: no code from the file is ever run.

    Returns:
      :class:`TrajectoryFile` ``(traj, scene, meta)``: a ``jg.Trajectory`` of numpy arrays
      (fields absent from the file are None), the ``jg.Scene`` it started from, and the
      ``meta_*`` entries as a dict without the prefix.

    Raises:
      FileNotFoundError: no such file.
      ValueError: not an ``.npz`` archive, or not a valid trajectory (the message names the
        file and the key).

    >>> import jgranular as jg, tempfile, os
    >>> from jgranular._io import save_trajectory_npz, load_trajectory_npz
    >>> s = jg.two_blocks(20)
    >>> traj = jg.simulate(s, jg.SwitchingForce(0.5, 1.0), 1.0, 0.1)
    >>> p = os.path.join(tempfile.mkdtemp(), "run.npz")
    >>> save_trajectory_npz(p, traj, s, meta={"alpha": 0.5})
    >>> back, scene, meta = load_trajectory_npz(p)
    >>> back.X.shape, float(meta["alpha"])
    ((11, 20), 0.5)
    """
    from ._trajectory import Trajectory

    source = os.fspath(path)
    arrays = _read_archive(source)
    a, meta = _validated(arrays, source)
    scene = _scene_from(a, source)
    traj = Trajectory(t=a["t"], X=a["X"], U=a.get("U"), U_free=a.get("U_free"),
                      Gamma=a.get("Gamma"), wall_reaction=a.get("wall_reaction"))
    return TrajectoryFile(traj, scene, meta)


def save_trajectory_npz(path, traj, scene, *, meta=None):
    """Write a trajectory and its scene to ``path`` (``np.savez``, atomically).

    Keys: t, X, and U, U_free, Gamma when not None; m, X0, U0 and rho_max from the scene
    (rho_max 1.0 when the scene has None). ``meta``: optional dict of numbers or numeric
    arrays, stored as ``meta_<name>``. The same checks as :func:`load_trajectory_npz` run
    before anything is written, so every file written can be read back; on an error no
    file (and no partial file) is left at ``path``.

    Raises:
      ValueError: the trajectory and the scene do not fit together, or hold NaN/inf.
    """
    if getattr(traj, "t", None) is None or getattr(traj, "X", None) is None:
        raise ValueError("traj must have t and X (simulate with 'X' in outputs)")
    arrays = {"t": np.asarray(traj.t), "X": np.asarray(traj.X)}
    for k in ("U", "U_free", "Gamma", "wall_reaction"):
        if getattr(traj, k, None) is not None:
            arrays[k] = np.asarray(getattr(traj, k))
    arrays["m"] = np.asarray(scene.m)
    arrays["X0"] = np.asarray(scene.X0)
    arrays["U0"] = np.asarray(scene.U0)
    rho = 1.0 if scene.rho_max is None else scene.rho_max
    arrays["rho_max"] = np.asarray(rho, dtype=arrays["X"].dtype)
    walls = getattr(scene, "walls", (None, None))
    if any(w is not None for w in walls):
        arrays["walls"] = np.asarray([-np.inf if walls[0] is None else float(walls[0]),
                                      np.inf if walls[1] is None else float(walls[1])],
                                     dtype=arrays["X"].dtype)
    for k, v in (meta or {}).items():
        if not (isinstance(k, str) and k.isidentifier()):
            raise ValueError(f"meta keys must be identifiers, got {k!r}")
        arrays[f"meta_{k}"] = np.asarray(v)
    source = os.fspath(path)
    _validated(arrays, source)
    atomic_write(source, lambda fh: np.savez(fh, **arrays))


_DENSITY_REQUIRED = ("t", "edges", "rho", "m", "X0")
_DENSITY_OPTIONAL = ("U0", "rho_max", "sigma")


class DensityFile(NamedTuple):
    """What :func:`load_density_npz` returns."""

    t: np.ndarray  # [T]
    density: object  # jgranular.Density
    scene: object  # jgranular.Scene


def is_density_npz(path):
    """Whether the .npz archive at ``path`` holds a density (an ``rho`` key), not a
    trajectory; False for anything that is not a readable archive."""
    try:
        with np.load(os.fspath(path), allow_pickle=False) as z:
            return "rho" in z.files and "edges" in z.files
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, AttributeError):
        return False


def load_density_npz(path):
    """Read and validate a density file (see the module docstring for its keys).

    Returns:
      :class:`DensityFile` ``(t, density, scene)``.

    Raises:
      FileNotFoundError: no such file.
      ValueError: not an .npz archive or not a valid density file (names the file and key).
    """
    from ._observations import Density
    from ._scene import Scene

    source = os.fspath(path)
    arrays = _read_archive(source, "a density")
    keys = set(arrays)
    missing = [k for k in _DENSITY_REQUIRED if k not in keys]
    unknown = sorted(keys - set(_DENSITY_REQUIRED) - set(_DENSITY_OPTIONAL))
    if missing or unknown:
        raise ValueError(f"{source}: not a jgranular density file (missing {missing}, unknown "
                         f"{unknown}; expected {list(_DENSITY_REQUIRED)} and optionally "
                         f"{list(_DENSITY_OPTIONAL)})")
    for k, v in arrays.items():
        if v.dtype.kind != "f":
            raise ValueError(f"{source}: '{k}' must be a real floating-point array, got dtype "
                             f"{v.dtype}")
    t, m, X0 = arrays["t"], arrays["m"], arrays["X0"]
    if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)) or t[0] <= 0 or np.any(
            np.diff(t) <= 0):
        raise ValueError(f"{source}: 't' must be a non-empty 1-D array of finite times, "
                         f"increasing from t[0] > 0, got {t}")
    if arrays["rho"].ndim != 2 or arrays["rho"].shape[0] != t.size:
        raise ValueError(f"{source}: 'rho' must have shape [T, B] with T = {t.size}, got "
                         f"{list(arrays['rho'].shape)}")
    sigma = arrays.get("sigma", np.asarray(1.0))
    if sigma.shape != ():
        raise ValueError(f"{source}: 'sigma' must be a scalar, got shape {list(sigma.shape)}")
    try:
        scene = Scene(m, X0, arrays.get("U0", np.zeros_like(X0)), arrays.get("rho_max"))
        density = Density(arrays["edges"], arrays["rho"], sigma=float(sigma))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: {e}") from None
    return DensityFile(t, density, scene)


def save_density_npz(path, t, edges, rho, scene, *, sigma=1.0):
    """Write a density file (atomically); checked as :func:`load_density_npz` reads it."""
    from ._observations import Density

    Density(edges, rho, sigma=sigma)  # the same checks as on loading
    arrays = {"t": np.asarray(t, float), "edges": np.asarray(edges, float),
              "rho": np.asarray(rho, float), "m": np.asarray(scene.m),
              "X0": np.asarray(scene.X0), "U0": np.asarray(scene.U0),
              "sigma": np.asarray(float(sigma))}
    if scene.rho_max is not None:
        arrays["rho_max"] = np.asarray(scene.rho_max)
    atomic_write(os.fspath(path), lambda fh: np.savez(fh, **arrays))
