"""CLI and files: bad arguments exit 2 with one line on stderr and no traceback; files are
written atomically; trajectory .npz files are read without pickle and validated."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import free_flight_run

import jgranular as jg
from jgranular import _cli, _commands
from jgranular._io import atomic_write, load_trajectory_npz, save_trajectory_npz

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


# ---------------------------------------------------------------- atomic_write


def test_cli_module_still_exports_atomic_write():
    assert _cli.atomic_write is atomic_write


@pytest.fixture(scope="module")
def run64():
    return free_flight_run()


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
