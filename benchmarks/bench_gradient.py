"""Gradient cost and memory: reverse mode through the whole simulation.

For K = 1e3 … 1e5 steps (two equal blocks, N = 200, adhesion, exact quadrature, float64) it
reports the memory XLA plans for ``jax.grad`` of a trajectory loss (``memory_analysis`` of the
compiled program: temporaries, deterministic) with ``checkpoint=None`` (every step stored) and
``checkpoint=True`` (nested scans, jax.checkpoint over sqrt(K)-step chunks), and the wall time
of the gradient relative to one forward simulation, each measured in the same run.

    python benchmarks/bench_gradient.py [--quick]    # or: jgranular bench gradient
"""

from __future__ import annotations

import argparse
import statistics

import jax

jax.config.update("jax_enable_x64", True)  # a benchmark script is user code: float64 on purpose
import jax.numpy as jnp  # noqa: E402
from _common import describe, machine_info, wall_times, write_results  # noqa: E402

import jgranular as jg  # noqa: E402


def _median_time(fn, *args, repeat=5):
    jax.block_until_ready(fn(*args))  # compile
    times, _ = wall_times(lambda: fn(*args), repeat)
    return statistics.median(times), min(times), max(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--n", type=int, default=200)
    args = ap.parse_args(argv)
    steps = [1_000, 3_000, 10_000] if args.quick else [1_000, 3_000, 10_000, 30_000, 100_000]
    timed = {1_000, 3_000} if args.quick else {1_000, 10_000}
    scene = jg.two_blocks(args.n)
    force = jg.SwitchingForce(0.5, 1.0)
    T = 3.0
    save = [1.0, 2.5, 3.0]
    rows = []
    info = machine_info()
    print(f"{describe(info)}, float64, N = {args.n}")
    print(f"{'steps':>7s} {'ckpt':>5s} {'grad temp MiB':>14s} {'fwd ms':>9s} {'grad ms':>9s} "
          f"{'grad/fwd':>9s}")
    for K in steps:
        dt = T / K
        for ckpt in (None, True):
            def forward(f, ckpt=ckpt, dt=dt):
                return jg.simulate(scene, f, T, dt, save_at=save, outputs=("X",),
                                   checkpoint=ckpt).X

            def loss(f, forward=forward):
                return jnp.sum(forward(f) ** 2)

            grad = jax.jit(jax.grad(loss))
            mem = grad.lower(force).compile().memory_analysis()
            temp = getattr(mem, "temp_size_in_bytes", float("nan")) / 2**20
            row = {"steps": K, "checkpoint": bool(ckpt), "n": args.n, "grad_temp_MiB": temp}
            if K in timed:
                fwd = _median_time(jax.jit(forward), force)
                grd = _median_time(grad, force)
                row |= {"forward_s": fwd[0], "grad_s": grd[0], "grad_over_forward": grd[0] / fwd[0],
                        "forward_spread_s": fwd[1:], "grad_spread_s": grd[1:]}
            rows.append(row)
            fw = f"{row['forward_s'] * 1e3:9.1f}" if "forward_s" in row else f"{'-':>9s}"
            gr = f"{row['grad_s'] * 1e3:9.1f}" if "grad_s" in row else f"{'-':>9s}"
            ratio = f"{row['grad_over_forward']:9.2f}" if "grad_s" in row else f"{'-':>9s}"
            print(f"{K:7d} {str(bool(ckpt)):>5s} {temp:14.2f} {fw} {gr} {ratio}")
    out = write_results("gradient", args.quick, {"machine": info, "rows": rows})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
