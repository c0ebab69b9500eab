"""CLI and files: bad arguments exit 2 with one line on stderr and no traceback; files are
written atomically; trajectory .npz files are read without pickle and validated."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

import jgranular as jg
from jgranular import _cli, _commands
from jgranular._io import TrajectoryFile, atomic_write, load_trajectory_npz, save_trajectory_npz

# ---------------------------------------------------------------- exit codes and stderr


def _main(capsys, argv):
    code = _cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def _assert_one_line(err, *words):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, (w, err)


@pytest.mark.parametrize(
    "argv, words",
    [
        ([], ["jgranular", "command"]),
        (["no-such-command"], ["invalid choice", "no-such-command"]),
        (["simulate"], ["--out"]),
        (["simulate", "--out", "x.npz", "--dt", "abc"], ["--dt", "abc"]),
        (["simulate", "--out", "x.npz", "--n", "1.5"], ["--n", "1.5"]),
        (["simulate", "--out", "x.npz", "--save-at", "1,x"], ["--save-at", "1,x"]),
        (["simulate", "--out", "x.npz", "--memory", "sticky"], ["--memory", "sticky"]),
        (["simulate", "--out", "x.npz", "--quadrature", "simpson"], ["--quadrature"]),
        (["simulate", "--out", "x.npz", "--scene", "three-blocks"], ["--scene"]),
        (["simulate", "--out", "x.npz", "--bogus"], ["unrecognized arguments", "--bogus"]),
        (["reproduce", "--n", "many"], ["--n", "many"]),
        (["fit"], ["observed"]),
        (["fit", "obs.npz", "--init", "a,b"], ["--init"]),
    ],
)
def test_bad_arguments_exit_2_with_one_line(capsys, argv, words):
    code, out, err = _main(capsys, argv)
    assert code == 2
    _assert_one_line(err, *words)


def test_bench_with_unknown_name_exits_2(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no benchmarks/ here; the source checkout may have one
    code, _, err = _main(capsys, ["bench", "no-such-benchmark"])
    assert code == 2
    _assert_one_line(err, "jgranular bench")


def _fake_reproduce(monkeypatch, exc):
    def simulate_to_file(args):
        raise exc

    monkeypatch.setattr(_commands, "simulate_to_file", simulate_to_file)


@pytest.mark.parametrize(
    "exc, words",
    [
        (ValueError("dt must be finite and > 0, got -1.0\nsecond line"),
         ["jgranular simulate: error: dt must be finite and > 0, got -1.0 second line"]),
        (TypeError("Scene arrays have mixed dtypes"), ["jgranular simulate: error:", "mixed"]),
        (FileNotFoundError(2, "No such file or directory", "in.npz"), ["in.npz"]),
        (PermissionError(13, "Permission denied", "/out.npz"), ["Permission denied"]),
        (_cli.UsageError("jgranular simulate: --n must be at least 2"), ["--n must be"]),
    ],
)
def test_input_errors_from_commands_exit_2_with_one_line(capsys, monkeypatch, exc, words):
    # the library validates before tracing, so its ValueError/TypeError are input errors
    _fake_reproduce(monkeypatch, exc)
    code, _, err = _main(capsys, ["simulate", "--out", "x.npz"])
    assert code == 2
    _assert_one_line(err, *words)


def test_bugs_keep_their_traceback(capsys, monkeypatch):
    _fake_reproduce(monkeypatch, RuntimeError("a bug"))
    with pytest.raises(RuntimeError, match="a bug"):
        _cli.main(["simulate", "--out", "x.npz"])


def test_traceback_on_request(capsys, monkeypatch):
    _fake_reproduce(monkeypatch, ValueError("bad"))
    monkeypatch.setenv("JGRANULAR_TRACEBACK", "1")
    with pytest.raises(ValueError, match="bad"):
        _cli.main(["simulate", "--out", "x.npz"])


def test_ctrl_c_exits_130(capsys, monkeypatch):
    _fake_reproduce(monkeypatch, KeyboardInterrupt())
    code, _, err = _main(capsys, ["simulate", "--out", "x.npz"])
    assert code == 130
    _assert_one_line(err, "interrupted")


def test_real_process_exits_2_without_traceback(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [os.path.dirname(os.path.dirname(jg.__file__)), os.environ.get("PYTHONPATH", "")]))
    env.pop("JGRANULAR_TRACEBACK", None)
    r = subprocess.run([sys.executable, "-m", "jgranular", "simulate", "--dt", "abc", "--out",
                        str(tmp_path / "x.npz")], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 2
    _assert_one_line(r.stderr, "--dt")
    assert not (tmp_path / "x.npz").exists()


def test_fit_reports_a_malformed_file_in_one_line(capsys, tmp_path):
    bad = tmp_path / "obs.npz"
    bad.write_bytes(b"not a zip")
    code, _, err = _main(capsys, ["fit", str(bad)])
    assert code == 2
    _assert_one_line(err, "obs.npz")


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


def test_cli_module_still_exports_atomic_write():
    assert _cli.atomic_write is atomic_write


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


@pytest.fixture(scope="module")
def run64():
    """Two blocks in free flight (before contact), as simulate gives them: no compilation."""
    s = jg.two_blocks(12)
    t = np.linspace(0.0, 0.5, 5)
    sigma = np.where(np.asarray(s.X0) < 0, 1.0, -1.0)
    X = np.asarray(s.X0) + sigma * 0.25 * t[:, None] ** 2
    U = sigma * 0.5 * t[:, None]
    return s, jg.Trajectory(t=jnp.asarray(t), X=jnp.asarray(X), U=jnp.asarray(U),
                            U_free=jnp.asarray(U), Gamma=jnp.zeros_like(jnp.asarray(X)))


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


# ---------------------------------------------------------------- the CLI's own files


def test_file_from_jgranular_simulate_loads(tmp_path, capsys):
    # `jgranular simulate --out` (jgranular._reproduce) writes its own npz; it must satisfy
    # the loader's checks
    out = tmp_path / "run.npz"
    code, _, err = _main(capsys, ["simulate", "--n", "20", "--dt", "0.25", "--t-final", "1.0",
                                  "--save-at", "0.5,1", "--x64", "--out", str(out)])
    assert code == 0, err
    traj, scene, meta = load_trajectory_npz(out)
    assert traj.X.shape == (3, 20) and scene.n == 20 and meta == {}
    np.testing.assert_array_equal(np.asarray(scene.U0), traj.U_free[0])  # U0 = U_free[0]


def test_fit_reads_files_through_the_one_reader(tmp_path, capsys, monkeypatch, run64):
    # `jgranular fit` reads OBSERVED.npz with _io.load_trajectory_npz: integer arrays are
    # refused (the old reader of inverse.py took them) ...
    s, traj = run64
    p = tmp_path / "obs.npz"
    save_trajectory_npz(p, traj, s)
    with np.load(p) as z:
        arrays = dict(z)
    np.savez(tmp_path / "int.npz", **(arrays | {"m": np.ones(s.n, np.int64)}))
    code, _, err = _main(capsys, ["fit", str(tmp_path / "int.npz")])
    assert code == 2
    _assert_one_line(err, "int.npz", "'m' must be a real floating-point array")
    # ... and U0 is U_free[0] only when t[0] = 0 (the old reader took it at any t[0] > 0)
    late = {k: v for k, v in arrays.items() if k != "U0"}
    late = late | {k: late[k][1:] for k in ("t", "X", "U", "U_free", "Gamma") if k in late}
    np.savez(tmp_path / "late.npz", **late)
    seen = {}

    def fake_fit(scene, force, t_obs, X_obs, **kwargs):
        seen.update(scene=scene, t=t_obs, X=X_obs, particles=kwargs["particles"])
        raise ValueError("stop here")

    monkeypatch.setattr(jg, "fit", fake_fit)
    code, _, err = _main(capsys, ["fit", str(tmp_path / "late.npz"), "--particles", "0,3"])
    assert code == 2 and "stop here" in err
    assert float(late["t"][0]) > 0 and np.any(late["U_free"][0] != 0)
    np.testing.assert_array_equal(np.asarray(seen["scene"].U0), np.zeros(s.n))
    np.testing.assert_array_equal(seen["t"], late["t"])
    np.testing.assert_array_equal(seen["X"], late["X"][:, [0, 3]])
    assert seen["particles"] == [0, 3]


def test_bad_simulate_values_exit_2(capsys, tmp_path):
    for argv, words in [(["--dt", "-1"], ["dt must be finite and > 0"]),
                        (["--dt", "nan"], ["dt"]),
                        (["--n", "1"], ["n must be at least 2"]),
                        (["--alpha", "inf"], ["alpha must be finite"]),
                        (["--save-at", "5", "--t-final", "1"], ["save_at must lie in"])]:
        out = tmp_path / "x.npz"
        code, _, err = _main(capsys, ["simulate", *argv, "--out", str(out)])
        assert code == 2, (argv, err)
        _assert_one_line(err, *words)
        assert not out.exists()


def test_fit_with_an_unknown_method_exits_2(capsys, tmp_path, run64):
    s, traj = run64
    p = tmp_path / "obs.npz"
    save_trajectory_npz(p, traj, s)
    code, _, err = _main(capsys, ["fit", str(p), "--method", "no-such-method"])
    assert code == 2
    _assert_one_line(err, "method", "no-such-method")
