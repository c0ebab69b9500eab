"""tools/perf_table.py: the README's performance table is what the stored benchmark results
give, and the generator's formatting and verdicts (on small synthetic results)."""

from __future__ import annotations

import copy
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("perf_table", ROOT / "tools" / "perf_table.py")
pt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pt)


def cells(line):
    """The cells of one markdown table line."""
    return [c.strip() for c in line.strip().strip("|").split(" | ")]


def table_row(results, builder):
    """The rendered cells of the row made by ``builder``."""
    entry = next(e for e in pt.ROWS if e[0] is builder)
    return cells(pt.render_row(results, entry))


def simulation(left=1.1, exact=0.9, cvxopt=416.0):
    q = {k: {"ratio_jgranular_over_numpy": r, "jgranular_per_step_s": 2.6e-5 * r,
             "numpy_per_step_s": 2.6e-5, "numpy_scipy_run": {"median_s": 0.078}}
         for k, r in (("left", left), ("exact", exact))}
    return {"machine": {"load_avg_1min_at_start": 1.25,
                        "code": {"commit": "0123456789abcdef", "dirty": False}},
            "config": {"n": 2000, "steps": 3000}, "quadratures": q,
            "cvxopt": {"ratio_cvxopt_over_jgranular_exact": cvxopt, "steps_timed": [0, 1, 2],
                       "extrapolated": True, "per_step": {"median_s": 1.09e-2},
                       "extrapolated_total_s": 32.7}}


# --- the README ---------------------------------------------------------------------------

def test_readme_table_is_what_the_stored_results_give():
    text = (ROOT / "README.md").read_text()
    assert pt.extract(text) == pt.render(pt.load_results()), (
        "README's performance table differs from benchmarks/results/*.json: run "
        "`python tools/perf_table.py --write`")


def test_every_row_is_measured_from_the_stored_results():
    # a key renamed by a benchmark script shows up here, not as a silent "not measured"
    lines = pt.render_rows(pt.load_results())
    missing = [cells(ln)[0] for ln in lines[2:] if cells(ln)[1] == "not measured"]
    assert not missing, missing


def test_check_fails_on_a_drifted_number_and_write_repairs_it(tmp_path, capsys):
    readme = tmp_path / "README.md"
    text = (ROOT / "README.md").read_text()
    block = pt.extract(text)
    assert "28.7 / 26.2 µs" in block or "| two blocks" in block
    drifted = text.replace(block, block.replace("| two blocks", "| two  blocks", 1))
    assert drifted != text
    readme.write_text(drifted)
    assert pt.main(["--check"], readme=readme) == 1
    assert pt.main(["--write"], readme=readme) == 0
    assert readme.read_text() == text  # only the block changed back
    assert pt.main(["--check"], readme=readme) == 0
    capsys.readouterr()


def test_a_readme_without_markers_is_an_error(tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text("# no table\n")
    assert pt.main(["--check"], readme=readme) == 2
    assert pt.main(["--write"], readme=readme) == 2
    assert readme.read_text() == "# no table\n"
    assert "perf-table:begin" in capsys.readouterr().err


def test_replace_needs_one_pair_of_markers():
    with pytest.raises(ValueError, match="perf-table:begin"):
        pt.replace("no markers here\n", "x\n")
    twice = f"{pt.BEGIN}\n{pt.END}\n{pt.BEGIN}\n{pt.END}\n"
    with pytest.raises(ValueError, match="found 2 and 2"):
        pt.extract(twice)
    text = f"before\n{pt.BEGIN}\nold\n{pt.END}\nafter\n"
    assert pt.replace(text, "new\n") == "before\nnew\nafter\n"


# --- verdicts -----------------------------------------------------------------------------

def test_a_ratio_above_its_target_is_a_miss():
    row = table_row({"simulation": simulation(left=1.6, exact=0.9)}, pt.row_two_blocks)
    assert row[3] == "1.60 / 0.90×"
    assert row[4] == "≤ 1.5× ✗ / ✓"
    row = table_row({"simulation": simulation(left=1.5, exact=0.9)}, pt.row_two_blocks)
    assert row[4] == "≤ 1.5× ✓"  # at the target is within it


def test_a_speed_up_below_its_target_is_a_miss_by_how_much():
    row = table_row({"simulation": simulation(cvxopt=416.0)}, pt.row_cvxopt)
    assert row[3] == "416× faster" and row[4] == "≥ 500× ✗ (by 1.20×)"
    # the numpy + scipy loop's own ratio, from the same run
    assert "(the numpy + scipy loop: 419× faster than CVXOPT)" in row[2]
    row = table_row({"simulation": simulation(cvxopt=612.0)}, pt.row_cvxopt)
    assert row[4] == "≥ 500× ✓"


def scale_rows(het, tb, trap):
    def row(scene, n, steps, r):
        return {"scene": scene, "n": n, "steps": steps, "ratio_f64_over_numpy": r,
                "ratio_f32_over_f64": 1.0, "median_s": {"numpy": 1.0, "f64": r, "f32": r}}
    return {"simulation_scale": {"machine": {}, "rows": [
        row("heterogeneous", 100_000, 50, het), row("two_blocks", 2000, 3000, tb),
        row("harmonic_trap", 100_000, 200, trap)]}}


def test_the_untargeted_scene_is_measured_not_judged():
    row = table_row(scale_rows(0.4, 0.7, 3.0), pt.row_at_scale)
    assert row[0].startswith("at scale, same steps: heterogeneous N = 1e5, 50 steps / two "
                             "blocks N = 2000, 3000 steps / harmonic trap")
    assert row[3] == "0.40 / 0.70 / 3.00×"
    assert row[4] == "≤ 0.5× ✓ / ✗ / (measured)"


def test_lubrication_cost_against_five_times_adhesion():
    def res(ratios):
        rows = [{"model": "adhesion", "us_per_step": 1000.0, "ratio": 1.0}]
        rows += [{"model": f"lubrication {e}", "us_per_step": 1000.0 * r, "ratio": r}
                 for e, r in zip(("1", "1e-06"), ratios)]
        return {"memory_models": {"machine": {}, "cost": {"n": 2000, "steps": 400,
                                                          "rows": rows}}}

    row = table_row(res([3.0, 4.9]), pt.row_lubrication)
    assert row[0].endswith("ε = 1 / 1e-06")
    assert row[1] == "3.00 / 4.90 ms per step" and row[2] == "adhesion 1.00 ms per step"
    assert row[4] == "≤ 5× (aim 3×) ✓"
    assert table_row(res([3.0, 5.1]), pt.row_lubrication)[4] == "≤ 5× (aim 3×) ✓ / ✗"


def test_the_newer_step_data_run_is_used():
    def run(utc, ratio):
        return {"machine": {"code": {"commit": "f" * 40, "run_utc": utc}},
                "rows": [{"kind": "step_data", "case": "heterogeneous N=100000, step 5 of dt "
                          "1e-2", "n": 100_000, "seconds": {"jg": 1e-2, "scipy": 1e-2},
                          "ratio_to_scipy": {"jg": ratio, "plain": 3.0}}]}

    res = {"projection": run("2026-12-17T06:00:00+00:00", 1.3),
           "projection_step": run("2026-12-17T07:00:00+00:00", 0.8)}
    row = table_row(res, pt.row_projection_step)
    assert row[3].startswith("0.80×") and row[4] == "≤ 1× ✓"
    assert row[5].startswith("`projection_step.json`")
    res["projection"]["machine"]["code"]["run_utc"] = "2026-12-17T08:00:00+00:00"
    row = table_row(res, pt.row_projection_step)
    assert row[4] == "≤ 1× ✗" and row[5].startswith("`projection.json`")


def test_fit_rows():
    fit = {"methods": {m: {"n_iter": 5, "run_s": 0.1, "first_call_s": 3.0}
                       for m in ("levenberg-marquardt", "gauss-newton")},
           "env": {"loadavg_start": [0.61, 0.9, 0.88]}}
    row = table_row({"fit": fit}, pt.row_fit)
    assert row[4] == "≤ 50 it., < 30 s ✓"
    assert row[5] == "`fit.json`, no commit recorded, load 0.6"  # the older env record
    slow = copy.deepcopy(fit)
    slow["methods"]["gauss-newton"]["first_call_s"] = 31.0
    assert table_row({"fit": slow}, pt.row_fit)[4] == "≤ 50 it., < 30 s ✓ / ✗"


# --- missing data, sources, formatting ------------------------------------------------------

def test_missing_files_give_not_measured_rows():
    lines = pt.render_rows({})
    assert len(lines) == 2 + len(pt.ROWS)
    for line in lines[2:]:
        c = cells(line)
        assert len(c) == 6 and c[1] == "not measured" and "missing" in c[5], c
    assert pt.render({}).startswith(pt.BEGIN + "\nNo stored results.")


def test_a_missing_key_spoils_only_its_row():
    sim = simulation()
    del sim["cvxopt"]
    assert table_row({"simulation": sim}, pt.row_cvxopt)[1] == "not measured"
    assert table_row({"simulation": sim}, pt.row_two_blocks)[1] == "28.6 / 23.4 µs per step"


def test_source_cites_file_commit_and_load():
    sim = simulation()
    assert pt.source({"simulation": sim}, "simulation") == (
        "`simulation.json`, 0123456789, load 1.2")  # 1.25 rounds half to even
    sim["machine"]["code"]["dirty"] = True
    sim["machine"]["x64"] = False
    assert pt.source({"simulation": sim}, "simulation") == (
        "`simulation.json`, 0123456789+dirty, load 1.2, x64 off")
    assert pt.source({"ensemble": {"machine": {}}}, "ensemble") == (
        "`ensemble.json`, no commit recorded, load not recorded")
    assert pt.source({}, "gradient") == "`gradient.json` missing"


@pytest.mark.parametrize("seconds, text", [
    ((2.87e-5, 2.62e-5), "28.7 / 26.2 µs"),
    ((7.62e-4, 2.0e-3, 1.35e-2), "762 µs / 2.00 ms / 13.5 ms"),
    ((3.886, 4.716), "3.89 / 4.72 s"),
    ((126.6,), "127 s"),
])
def test_times(seconds, text):
    assert pt.times(*seconds) == text


def test_numbers():
    assert [pt.num(x) for x in (0.941, 0.7, 4.08, 41.6, 416.2, 0.004)] == [
        "0.94", "0.70", "4.08", "41.6", "416", "4.0e-03"]
    assert [pt.count(n) for n in (1000, 2000, 100_000, 200)] == ["1e3", "2000", "1e5", "200"]
    assert pt.target(1.5) == "1.5" and pt.target(500.0) == "500" and pt.target(1e-3) == "0.001"
    assert pt.cell("a | b") == "a \\| b"


def fit_general(**sections):
    ten = {"n": 60, "n_params": 10, "n_iter": 5, "run_s": 0.15, "first_call_s": 5.3,
           "costs": {"simulation": {"s": 3.6e-3, "relative": 1.0},
                     "loss+Jacobian (jacfwd, 10 tangents)": {"s": 1.6e-2, "relative": 4.47}}}
    d = {"machine": {"load_avg_1min_at_start": 4.0}, "ten_parameters": ten}
    for k, v in sections.items():
        (ten if k == "first_calls_interleaved" else d)[k] = v
    return {"fit_general": d}


def test_optional_fit_rows_are_left_out_when_their_section_is_absent():
    lines = pt.render_rows(fit_general())
    assert len(lines) == 2 + len(pt.ROWS) - 2
    assert not any("interleaved rounds" in ln or "lubrication ε" in ln for ln in lines)
    ten = [cells(ln) for ln in lines if "10-parameter" in ln][0]
    assert ten[4] == "fit < 30 s: 150 ms after compile, 5.30 s with it ✓"


def test_optional_fit_rows_when_present():
    calls = {"levenberg-marquardt": {"first_call_s": [6.0, 5.0, 7.0], "programs": ["p"]},
             "jaxopt.LevenbergMarquardt": {"first_call_s": [10.0, 10.0, 14.0],
                                           "ratio_to_levenberg-marquardt": [2.0, 1.25, 1.6]}}
    lub = {"n": 3, "eps_over_m": 0.1, "g": 0.1, "floor_gap": [0.197, 0.00713],
           "times": [0.25] * 12, "error_pct": -6.0, "z": -1.26, "noise_free_error_pct": -0.81,
           "n_iter": 6, "first_call_s": 10.7, "run_s": 0.066}
    res = fit_general(first_calls_interleaved=calls, lubrication_eps=lub)
    row = table_row(res, pt.row_fit_first_calls)
    assert row[1] == "6.00 / 5.00 / 7.00 s, 1 program"
    assert row[3] == "median 0.62× (0.50–0.80×)"  # ours / jaxopt's: 1 / the stored ratios
    row = table_row(res, pt.row_fit_lubrication)
    assert "floor gap 0.2 → 0.007), 12 frames" in row[0]
    assert row[1].startswith("ε −6.00 % (−1.26 stderr; −0.81 % on noise-free data)")
    assert row[4] == "ε 5 % ✗"  # |−6 %| is over 5 %
    lub["error_pct"] = -1.07
    assert table_row(res, pt.row_fit_lubrication)[4] == "ε 5 % ✓"


def test_every_stored_result_names_the_script_that_writes_it():
    """The staleness note compares each result's run with its own script (and the library):
    every stored JSON has one, and it exists (a benchmark renamed or added without its entry
    would fall back to comparing every script)."""
    import subprocess

    tracked = subprocess.run(["git", "ls-files", "benchmarks/results/*.json"], cwd=ROOT,
                             capture_output=True, text=True).stdout.split()
    names = {Path(p).stem for p in tracked}
    assert names and names <= set(pt.SCRIPTS), names - set(pt.SCRIPTS)
    for script in set(pt.SCRIPTS.values()):
        assert (ROOT / "benchmarks" / script).is_file(), script
