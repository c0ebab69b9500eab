"""The commands end to end: ``jgranular reproduce`` at small size and ``jgranular bench NAME
--quick`` (both marked slow: each compiles several simulations, 30-40 s on 2 loaded cores)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

import jgranular as jg
from jgranular import _cli

ROOT = Path(jg.__file__).resolve().parents[1]


@pytest.mark.slow
def test_reproduce_at_small_size(tmp_path, capsys):
    out = tmp_path / "figures"
    code = _cli.main(["reproduce", "--out", str(out), "--n", "20", "--n-hetero", "10",
                      "--dt", "0.05"])
    printed = capsys.readouterr().out
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "errors.json", "four_models.png", "heterogeneous.png", "two_blocks_adhesion.png",
        "two_blocks_lagrangian.png"]
    report = json.loads((out / "errors.json").read_text())
    assert report["n"] == 20 and report["dt"] == 0.05
    # dt = 0.05 puts t* and 2t* on the grid: the two blocks are exact to round-off in X
    for memory in ("adhesion", "lagrangian"):
        rows = report["cases"][f"two_blocks_{memory}"]["errors"]
        assert [r["t"] for r in rows] == [0.0, 0.64, 1.0, 1.5, 2.0, 3.0]
        assert max(r["X"] for r in rows) < 1e-12, rows
        assert rows[1]["U"] is None  # t = 0.64 is the contact instant: U is not compared
        assert rows[-1]["U"] < 1e-12
    assert "float64 (x64 enabled by this command)" in printed
    assert "two blocks, adhesion" in printed and "heterogeneous" in printed


@pytest.mark.slow
def test_bench_quick_runs_from_the_checkout(tmp_path):
    if not (ROOT / "benchmarks" / "bench_ensemble.py").is_file():
        pytest.fail(f"no benchmarks/ beside the package ({ROOT}): run from a source checkout")
    result = ROOT / "benchmarks" / "results" / "ensemble_quick.json"
    start = time.time()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT),
                                                      os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-m", "jgranular", "bench", "ensemble", "--quick"],
                       cwd=tmp_path, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert result.is_file() and result.stat().st_mtime >= start - 1
    assert json.loads(result.read_text())["rows"]
