"""What every benchmark script records with its numbers: the machine they were measured on.

Imported by the ``bench_*.py`` scripts as ``from _common import ...``: their folder is on
``sys.path`` when they run as scripts, and ``jgranular bench`` puts it there.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from jgranular._cli import atomic_write

RESULTS = Path(__file__).resolve().parent / "results"


def code_version():
    """The code a result describes: git commit, whether the tree had uncommitted changes
    (``dirty``), the commit's date, and the UTC time of the run. ``commit`` is None outside
    a git checkout."""
    import datetime
    import subprocess

    root = Path(__file__).resolve().parents[1]

    def git(*args):
        try:
            r = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                               timeout=30)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    # the results themselves do not make the code dirty
    status = git("status", "--porcelain", "--untracked-files=no", "--", "jgranular",
                 "benchmarks", ":(exclude)benchmarks/results")
    return {"commit": git("rev-parse", "HEAD"),
            "commit_date": git("log", "-1", "--format=%cI"),
            "dirty": None if status is None else bool(status),
            "run_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def machine_info(**extra_versions):
    """CPU model, core count, platform, library versions, x64 flag, 1-min load at the start,
    and the code version (:func:`code_version`: git commit, dirty flag, dates).

    ``platform.processor()`` is empty on some Linux boxes; the model name then comes from
    /proc/cpuinfo. ``extra_versions``: {name: module} of further libraries to record.
    """
    cpu = platform.processor()
    if not cpu:
        try:
            with open("/proc/cpuinfo") as fh:
                names = (ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
                cpu = next(names, "")
        except OSError:
            cpu = ""
    info = {"processor": platform.processor(), "cpu_model": cpu or platform.machine(),
            "machine": platform.machine(), "os_cpu_count": os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version(),
            "jax": jax.__version__, "jax_backend": jax.default_backend(),
            "numpy": np.__version__, "x64": bool(jax.config.jax_enable_x64)}
    for name, module in extra_versions.items():
        info[name] = getattr(module, "__version__", None)
    try:
        info["load_avg_1min_at_start"] = os.getloadavg()[0]
    except OSError:
        pass
    info["code"] = code_version()
    return info


def describe(info):
    """One line for the top of a benchmark's output."""
    load = info.get("load_avg_1min_at_start", "?")
    code = info.get("code") or {}
    commit = (code.get("commit") or "?")[:10] + ("+dirty" if code.get("dirty") else "")
    return (f"machine: {info['cpu_model']} | {info['os_cpu_count']} cores | jax {info['jax']} "
            f"({info['jax_backend']}) | numpy {info['numpy']} | load {load} | commit {commit}")


def wall_times(fn, repeats):
    """Call ``fn()`` ``repeats`` times, each waited for; (list of wall times in s, last result).

    No warm-up: the first time includes compilation when ``fn`` is new (callers that want it
    separated time one call first)."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return times, out


def write_results(name, quick, data):
    """Write ``data`` as ``results/NAME.json`` (``NAME_quick.json`` for a smoke run,
    git-ignored), atomically; return the path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}{'_quick' if quick else ''}.json"
    atomic_write(path, lambda fh: fh.write((json.dumps(data, indent=1) + "\n").encode()))
    return path
