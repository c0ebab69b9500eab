"""Compile once per shape: a sweep over dt at a fixed scene reuses the compiled program.

The time grid is data (padded to a bucketed capacity, ``jgranular/_simulate.py``), so a new
``dt`` at the same scene shape and options costs a run, not a compilation, while the grid
fits a capacity compiled before (up to ``REUSE`` times smaller). Two equal blocks, N = 2000,
adhesion, exact quadrature, float64, save_at = [1, 2, 3]: the first call (compilation + run)
against five more dt values, and the number of compiled programs.

    python benchmarks/bench_recompile.py [--quick]    # or: jgranular bench recompile
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)  # a benchmark script is user code: float64 on purpose
from _common import machine_info, write_results  # noqa: E402

import jgranular as jg  # noqa: E402
from jgranular import _simulate  # noqa: E402

TARGET = 2.0  # five more dt values cost at most this many first calls


def main(quick=False):
    n = 200 if quick else 2000
    scene, force = jg.two_blocks(n), jg.SwitchingForce(0.5, 1.0)
    first_dt, more = 1e-3, [2e-3, 5e-4, 1.5e-3, 7e-4, 3e-3]

    def run(dt):
        t0 = time.perf_counter()
        jg.simulate(scene, force, 3.0, dt, save_at=[1.0, 2.0, 3.0]).X.block_until_ready()
        return time.perf_counter() - t0

    first = run(first_dt)
    sweep = {dt: run(dt) for dt in more}
    total = sum(sweep.values())
    data = {
        "machine": machine_info(),
        "n": n, "first_dt": first_dt, "first_call_s": first,
        "more_dt_s": {f"{dt:g}": s for dt, s in sweep.items()}, "more_total_s": total,
        "ratio_to_first": total / first, "target": TARGET,
        "compiled_programs": int(_simulate._run._cache_size()),
    }
    print(f"two blocks N = {n}: first call (dt = {first_dt:g}) {first:.2f} s; five more dt "
          f"{total:.2f} s = {total / first:.2f}x the first (target <= {TARGET}x); "
          f"{data['compiled_programs']} compiled programs")
    for dt, s in sweep.items():
        print(f"  dt = {dt:g}: {s:.3f} s")
    print("wrote", write_results("recompile", quick, data))


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    main(p.parse_args().quick)
