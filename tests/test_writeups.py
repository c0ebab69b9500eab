"""tools/writeups.py: the tables of the benchmark write-ups are what the stored results give."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("writeups", ROOT / "tools" / "writeups.py")
wu = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(wu)


def test_writeup_tables_are_what_the_stored_results_give():
    assert wu.main(["--check"]) == 0, "run `python tools/writeups.py --write`"


def test_check_fails_on_a_drifted_number_and_write_repairs_it(tmp_path):
    results = ROOT / "benchmarks" / "results"
    for name in ("projection.md", "simulation.md"):
        shutil.copy(results / name, tmp_path / name)
    # a rerun that changed one ratio: the write-up's table no longer matches
    data = tmp_path / "data"
    shutil.copytree(results, data, ignore=shutil.ignore_patterns("*.md", "*.png"))
    scale = json.loads((data / "simulation_scale.json").read_text())
    scale["rows"][0]["ratio_f64_over_numpy"] += 0.5
    (data / "simulation_scale.json").write_text(json.dumps(scale))
    assert wu.main(["--check"], folder=tmp_path, results_dir=data) == 1
    assert wu.main(["--write"], folder=tmp_path, results_dir=data) == 0
    assert wu.main(["--check"], folder=tmp_path, results_dir=data) == 0
    assert f"**{scale['rows'][0]['ratio_f64_over_numpy']:.2f}×**" in (
        tmp_path / "simulation.md").read_text()
    # a write-up without its markers is refused, not silently skipped
    text = (tmp_path / "projection.md").read_text().replace("writeups:vmap:end", "x")
    (tmp_path / "projection.md").write_text(text)
    assert wu.main(["--check"], folder=tmp_path, results_dir=data) == 2
