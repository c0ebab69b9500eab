"""``jgranular simulate`` with --memory none, --walls, --scene column and --scene FILE.npz:
the runs match the library, the files carry the walls, and bad input exits 2 with one named
line."""

from __future__ import annotations

import numpy as np
import pytest

import jgranular as jg
from jgranular import _cli
from jgranular._io import load_scene_npz, load_trajectory_npz


def _main(capsys, argv):
    code = _cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_column_scene_matches_the_exact_pile(capsys, tmp_path):
    out = tmp_path / "col.npz"
    code, _, err = _main(capsys, ["simulate", "--scene", "column", "--n", "8", "--dt", "0.1",
                                  "--t-final", "2", "--memory", "none", "--x64",
                                  "--out", str(out)])
    assert code == 0, err
    traj, scene, _ = load_trajectory_npz(out)
    assert float(scene.walls[0]) == 0.0 and scene.walls[1] is None
    exact = jg.exact.column(jg.column(8), 1.0, traj.t, memory="none")
    np.testing.assert_allclose(traj.X, exact.X, atol=1e-12)
    assert traj.wall_reaction.shape == (traj.t.size, 2)


def test_scene_file_with_walls(capsys, tmp_path):
    path = tmp_path / "mine.npz"
    np.savez(path, m=np.array([1.0]), X0=np.array([0.6]), U0=np.array([0.0]),
             walls=np.array([0.0, np.inf]))
    s = load_scene_npz(path)
    assert float(s.walls[0]) == 0.0 and s.walls[1] is None
    out = tmp_path / "run.npz"
    code, _, err = _main(capsys, ["simulate", "--scene", str(path), "--dt", "0.05",
                                  "--t-final", "4", "--x-switch", "0", "--x64",
                                  "--out", str(out)])
    assert code == 0, err
    traj, scene, _ = load_trajectory_npz(out)
    exact = jg.exact.wall_particle(scene, jg.SwitchingForce(0.5, 1.0, x_switch=0.0), traj.t)
    np.testing.assert_allclose(traj.X, exact.X, atol=1e-12)
    np.testing.assert_allclose(traj.wall_reaction, exact.wall_reaction, atol=1e-12)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--walls", "0"], ["--walls", "LEFT,RIGHT"]),
        (["--walls", "a,b"], ["--walls", "'a,b'"]),
        (["--scene", "three-blocks"], ["--scene", "three-blocks"]),
        (["--memory", "sticky"], ["--memory", "sticky"]),
        (["--walls", "0.5,none"], ["--walls", "inside the walls", "left wall 0.5"]),
        (["--walls", "2,-2"], ["--walls", "ordered"]),
    ],
)
def test_bad_walls_and_scenes_exit_2(capsys, tmp_path, argv, words):
    code, _, err = _main(capsys, ["simulate", "--n", "4", "--out", str(tmp_path / "x.npz"),
                                  *argv])
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, (w, err)


@pytest.mark.parametrize(
    "arrays, words",
    [
        (dict(m=[1.0], X0=[0.6]), ["missing keys ['U0']"]),
        (dict(m=[1.0], X0=[0.6], U0=[0.0], speed=[1.0]), ["unknown keys ['speed']"]),
        (dict(m=[1.0], X0=[0.6], U0=[0.0], walls=[np.nan, 1.0]), ["'walls' must be finite"]),
        (dict(m=[1.0], X0=[0.6], U0=[0.0], walls=[0.0]), ["'walls' must have shape [2]"]),
        (dict(m=[1.0], X0=[0.6], U0=[0.0], walls=[0.3, np.inf]), ["inside the walls"]),
        (dict(m=[1.0, 1.0], X0=[0.6, 0.7], U0=[0.0, 0.0]), ["maximal density"]),
        (dict(m=np.array([1], np.int64), X0=[0.6], U0=[0.0]), ["'m' must be a real"]),
    ],
)
def test_bad_scene_files_are_named(capsys, tmp_path, arrays, words):
    path = tmp_path / "bad.npz"
    np.savez(path, **{k: np.asarray(v) if not isinstance(v, np.ndarray) else v
                      for k, v in arrays.items()})
    with pytest.raises(ValueError) as info:
        load_scene_npz(path)
    assert str(path) in str(info.value)
    for w in words:
        assert w in str(info.value), (w, str(info.value))
    code, _, err = _main(capsys, ["simulate", "--scene", str(path), "--out",
                                  str(tmp_path / "x.npz")])
    assert code == 2 and words[0] in err
