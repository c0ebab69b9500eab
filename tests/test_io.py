"""jgranular._io: atomic writes, and the one reader of trajectory files
(``load_trajectory_npz``): the round trip, and every rejection with its message."""

from __future__ import annotations

import os
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import free_flight_run

import jgranular as jg
from jgranular._io import TrajectoryFile, atomic_write, load_trajectory_npz, save_trajectory_npz


@pytest.fixture(scope="module")
def run64():
    return free_flight_run()


# ---------------------------------------------------------------- atomic writes


class Boom(Exception):
    pass


def _listing(folder):
    return sorted(os.listdir(folder))


def test_atomic_write_leaves_nothing_after_an_error_mid_write(tmp_path):
    target = tmp_path / "out.npz"

    def write(fh):
        fh.write(b"x" * 100_000)  # half a file
        raise Boom

    with pytest.raises(Boom):
        atomic_write(target, write)
    assert _listing(tmp_path) == []  # no partial file, no temporary file


def test_atomic_write_keeps_the_old_file_after_an_error(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")

    def write(fh):
        fh.write(b"new, half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, write)
    assert target.read_bytes() == b"old"
    assert _listing(tmp_path) == ["out.bin"]


def test_atomic_write_success_replaces_and_has_normal_permissions(tmp_path):
    target = tmp_path / "sub" / "dir" / "out.bin"  # folders are created
    atomic_write(target, lambda fh: fh.write(b"first"))
    atomic_write(target, lambda fh: fh.write(b"second"))
    assert target.read_bytes() == b"second"
    umask = os.umask(0)
    os.umask(umask)
    assert (target.stat().st_mode & 0o777) == (0o666 & ~umask)  # not mkstemp's 0o600
    assert _listing(target.parent) == ["out.bin"]


def test_save_trajectory_leaves_nothing_when_numpy_fails_mid_write(tmp_path, monkeypatch, run64):
    s, traj = run64

    def broken_savez(fh, **arrays):
        fh.write(b"PK\x03\x04 partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        save_trajectory_npz(tmp_path / "run.npz", traj, s)
    assert _listing(tmp_path) == []


# ---------------------------------------------------------------- trajectory files


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
@pytest.mark.parametrize("rho_max", [None, 2.0, "array"])
def test_save_load_round_trip(tmp_path, dtype, rho_max):
    n = 6
    rho = np.linspace(1.0, 2.0, n) if rho_max == "array" else rho_max
    s = jg.Scene(m=np.full(n, 0.1, dtype), X0=np.arange(n, dtype=dtype), U0=np.ones(n, dtype),
                 rho_max=None if rho is None else np.asarray(rho, dtype))
    t = np.array([0.0, 0.25, 0.5], dtype)
    X = np.asarray(s.X0)[None, :] + t[:, None] * np.asarray(s.U0)[None, :]
    traj = jg.Trajectory(t=t, X=X, U=np.ones_like(X), U_free=np.ones_like(X),
                         Gamma=np.zeros_like(X))  # free flight, as simulate would give
    p = tmp_path / "run.npz"
    save_trajectory_npz(p, traj, s, meta={"alpha": 0.5, "seed": 3})
    back = load_trajectory_npz(p)
    assert isinstance(back, TrajectoryFile)
    t2, s2, meta = back
    for k in ("t", "X", "U", "U_free", "Gamma"):
        a, b = np.asarray(getattr(traj, k)), getattr(t2, k)
        assert b.dtype == a.dtype
        np.testing.assert_array_equal(a, b)
    for k in ("m", "X0", "U0"):
        np.testing.assert_array_equal(np.asarray(getattr(s, k)), np.asarray(getattr(s2, k)))
    expect_rho = 1.0 if rho is None else rho
    np.testing.assert_allclose(np.asarray(s2.rho_max), expect_rho, rtol=1e-7)
    assert float(meta["alpha"]) == 0.5 and int(meta["seed"]) == 3
    with zipfile.ZipFile(p) as z:  # plain arrays only
        assert sorted(z.namelist()) == sorted(f"{k}.npy" for k in (
            "t", "X", "U", "U_free", "Gamma", "m", "X0", "U0", "rho_max", "meta_alpha",
            "meta_seed"))


def test_round_trip_with_fields_left_out(tmp_path, run64):
    s, full = run64
    traj = jg.Trajectory(t=full.t, X=full.X, U=None, U_free=None, Gamma=None)
    p = tmp_path / "x_only.npz"
    save_trajectory_npz(p, traj, s)
    t2, s2, meta = load_trajectory_npz(p)
    assert t2.U is None and t2.U_free is None and t2.Gamma is None and meta == {}


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def _valid_arrays(run64):
    s, traj = run64
    return {"t": np.asarray(traj.t), "X": np.asarray(traj.X), "U": np.asarray(traj.U),
            "U_free": np.asarray(traj.U_free), "Gamma": np.asarray(traj.Gamma),
            "m": np.asarray(s.m), "X0": np.asarray(s.X0), "U0": np.asarray(s.U0),
            "rho_max": np.asarray(1.0)}


@pytest.mark.parametrize(
    "change, words",
    [
        (dict(drop="X"), ["not a jgranular trajectory file", "missing keys ['X']"]),
        (dict(drop="m"), ["missing keys ['m']"]),
        (dict(extra=("velocity", np.zeros(3))), ["unknown keys ['velocity']"]),
        (dict(set=("X", np.zeros((4, 12)))), ["'X' must have shape [T, n] = [5, n > 0]"]),
        (dict(set=("m", np.full(11, 1 / 12))), ["'m' must have shape [12]", "[11]"]),
        (dict(set=("U", np.zeros((5, 3)))), ["'U' must have shape [5, 12]"]),
        (dict(set=("rho_max", np.ones(3))), ["'rho_max' must be a scalar or have shape [12]"]),
        (dict(set=("t", np.array([0.0, 0.5, 0.25, 0.75, 1.0]))), ["'t' must be increasing"]),
        (dict(set=("t", np.zeros((5, 1)))), ["'t' must be a non-empty 1-D array"]),
        (dict(set=("t", np.zeros(0))), ["'t' must be a non-empty 1-D array", "(0,)"]),
        (dict(set=("X", np.zeros((5, 0)))), ["'X' must have shape [T, n] = [5, n > 0]"]),
        (dict(set=("X", np.zeros(5))), ["'X' must have shape [T, n]", "(5,)"]),
        (dict(set=("U0", np.zeros(3))), ["'U0' must have shape [12]"]),
        (dict(set=("t", np.array([-0.1, 0.1, 0.2, 0.3, 0.4]))),
         ["'t' must be increasing from t[0] >= 0"]),
        (dict(set=("t", np.array([0.0, 0.1, 0.1, 0.3, 0.4]))), ["'t' must be increasing"]),
        (dict(nan=("t", (4,))), ["'t' must be finite", "t[4] = nan"]),
        (dict(set=("U0", np.full(12, np.inf))), ["'U0' must be finite", "U0[0] = inf"]),
        (dict(extra=("meta_name", np.asarray("run 1"))), ["'meta_name' must be numeric", "<U5"]),
        (dict(nan=("X", (2, 3))), ["'X' must be finite", "X[2, 3] = nan"]),
        (dict(nan=("Gamma", (0, 0))), ["'Gamma' must be finite"]),
        (dict(set=("t", np.arange(5))), ["'t' must be a real floating-point array", "int64"]),
        (dict(set=("X0", np.asarray(["a"] * 12))), ["'X0' must be a real floating-point array"]),
        (dict(set=("m", np.full(12, 1 + 0j))), ["'m' must be a real floating-point array"]),
        (dict(set=("m", -np.full(12, 1 / 12))), ["Scene.m must be positive"]),
        (dict(set=("X0", np.zeros(12))), ["Scene.X0 violates the maximal density"]),
    ],
)
def test_load_rejects_foreign_or_malformed_content(tmp_path, run64, change, words):
    a = _valid_arrays(run64)
    if "drop" in change:
        a.pop(change["drop"])
    if "extra" in change:
        a[change["extra"][0]] = change["extra"][1]
    if "set" in change:
        a[change["set"][0]] = change["set"][1]
    if "nan" in change:
        k, idx = change["nan"]
        a[k] = a[k].copy()
        a[k][idx] = np.nan
    p = _write(tmp_path / "bad.npz", **a)
    with pytest.raises(ValueError) as info:
        load_trajectory_npz(p)
    msg = str(info.value)
    assert str(p) in msg
    for w in words:
        assert w in msg, msg


def test_load_never_unpickles(tmp_path, run64):
    a = _valid_arrays(run64)
    a["t"] = np.array([object()] * 5, dtype=object)
    p = tmp_path / "pickled.npz"
    np.savez(p, **a)
    with pytest.raises(ValueError, match="'t' holds pickled Python objects"):
        load_trajectory_npz(p)


@pytest.mark.parametrize(
    "content, words",
    [
        (b"", ["not an .npz archive", "no zip header"]),
        (b"hello, world", ["not an .npz archive", "b'hello,'"]),
        (b"\x80\x04\x95 pickle stream", ["not an .npz archive"]),
        ("npy", ["a single .npy array"]),
        ("truncated", ["not a readable .npz archive"]),
        ("damaged", ["damaged"]),
    ],
)
def test_load_rejects_files_that_are_not_npz(tmp_path, run64, content, words):
    p = tmp_path / "file.npz"
    if content == "npy":
        with open(p, "wb") as fh:
            np.save(fh, np.zeros(3))
    elif content in ("truncated", "damaged"):
        good = tmp_path / "good.npz"
        save_trajectory_npz(good, run64[1], run64[0])
        data = bytearray(good.read_bytes())
        if content == "truncated":
            data = data[: len(data) // 2]
        else:  # flip bytes inside the first member's data: its CRC no longer matches
            data[200:260] = bytes(b ^ 0xFF for b in data[200:260])
        p.write_bytes(bytes(data))
    else:
        p.write_bytes(content)
    with pytest.raises(ValueError) as info:
        load_trajectory_npz(p)
    for w in words:
        assert w in str(info.value), str(info.value)


def test_load_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_trajectory_npz(tmp_path / "nope.npz")


def test_save_refuses_what_load_would_refuse(tmp_path, run64):
    s, traj = run64
    bad = jg.Trajectory(t=traj.t, X=traj.X.at[1, 1].set(jnp.nan), U=None, U_free=None, Gamma=None)
    with pytest.raises(ValueError, match="'X' must be finite"):
        save_trajectory_npz(tmp_path / "bad.npz", bad, s)
    other = jg.two_blocks(6)
    with pytest.raises(ValueError, match="'m' must have shape"):
        save_trajectory_npz(tmp_path / "bad.npz", traj, other)
    with pytest.raises(ValueError, match="traj must have t and X"):
        save_trajectory_npz(tmp_path / "bad.npz", jg.Trajectory(traj.t, None, traj.U, None, None),
                            s)
    with pytest.raises(ValueError, match="meta keys must be identifiers"):
        save_trajectory_npz(tmp_path / "bad.npz", traj, s, meta={"a b": 1})
    assert _listing(tmp_path) == []




def test_loaded_arrays_take_the_dtype_of_X(tmp_path, run64):
    a = {k: v.astype(np.float32) if k == "X" else v for k, v in _valid_arrays(run64).items()}
    traj, scene, _ = load_trajectory_npz(_write(tmp_path / "x32.npz", **a))
    assert traj.t.dtype == traj.U.dtype == np.float32 and scene.dtype == jnp.float32


@pytest.mark.parametrize("t0, stored_U0, expect", [
    (0.0, True, "U0"), (0.0, False, "U_free[0]"), (0.125, False, "zeros")])
def test_the_scene_s_U0(tmp_path, run64, t0, stored_U0, expect):
    # U0: the stored one; else U_free[0] only when the first frame is t = 0; else 0
    a = _valid_arrays(run64)
    a["U0"] = np.full(12, 0.25)
    a["U_free"] = a["U_free"] + 1.0  # U_free[0] != U0 != 0
    if t0 > 0:
        a = a | {k: a[k][1:] for k in ("t", "X", "U", "U_free", "Gamma")}
        assert a["t"][0] == t0
    if not stored_U0:
        a.pop("U0")
    _, scene, _ = load_trajectory_npz(_write(tmp_path / "u0.npz", **a))
    want = {"U0": a.get("U0"), "U_free[0]": a["U_free"][0], "zeros": np.zeros(12)}[expect]
    np.testing.assert_array_equal(np.asarray(scene.U0), want)
