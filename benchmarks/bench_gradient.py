"""Gradient cost and memory: reverse mode through the whole simulation.

1. Memory: for K = 1e3 … 1e5 steps (two equal blocks, N = 200, adhesion, exact quadrature,
   float64), the temporaries XLA plans for ``jax.grad`` of a trajectory loss
   (``memory_analysis`` of the compiled program: deterministic, no run needed), with
   ``checkpoint=None`` (every step stored) and ``checkpoint=True`` (nested scans,
   jax.checkpoint over sqrt(K)-step chunks), and the growth of the checkpointed figure from
   1e4 to 1e5 steps (sqrt(K) scaling gives 3.16×; the target is ≤ 4×).
2. Time at N = 200: the plain forward, the checkpointed forward and both gradients, timed
   interleaved (one call of each per round, so load changes hit all of them alike); every
   gradient is reported against the *plain* forward, what a user would otherwise run.
3. Time at N = 2000, 3000 steps, quadratures "exact" and "left": gradient / forward, again
   interleaved.

    python benchmarks/bench_gradient.py [--quick]    # or: jgranular bench gradient

``--quick`` keeps all of section 1 (compile-only, so the memory growth can be checked
cheaply) and times small sizes.
"""

from __future__ import annotations

import argparse
import statistics

import jax

jax.config.update("jax_enable_x64", True)  # a benchmark script is user code: float64 on purpose
import jax.numpy as jnp  # noqa: E402
from _common import describe, machine_info, write_results  # noqa: E402

import jgranular as jg  # noqa: E402

SQRT_TARGET = 4.0  # memory growth 1e4 -> 1e5 steps with checkpoint=True


def _interleaved(fns, args, repeats):
    """Compile (one call each), then ``repeats`` rounds of one timed call of every fn.
    {name: {"median_s", "min_s", "max_s", "runs_s"}}."""
    import time

    for fn in fns.values():
        jax.block_until_ready(fn(*args))
    runs = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            runs[name].append(time.perf_counter() - t0)
    return {name: {"median_s": statistics.median(r), "min_s": min(r), "max_s": max(r),
                   "runs_s": r} for name, r in runs.items()}


def _problem(scene, T, dt, save, quadrature="exact"):
    """(forward(ckpt), loss(ckpt)) for the trajectory loss sum of X^2 at the save times."""
    def forward(f, ckpt):
        return jg.simulate(scene, f, T, dt, save_at=save, outputs=("X",), checkpoint=ckpt,
                           quadrature=quadrature).X

    def loss(f, ckpt):
        return jnp.sum(forward(f, ckpt) ** 2)

    return forward, loss


def _temp_mib(compiled):
    mem = compiled.memory_analysis()
    return getattr(mem, "temp_size_in_bytes", float("nan")) / 2**20


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small timed sizes (smoke run)")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=None)
    args = ap.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 7)
    steps = [1_000, 3_000, 10_000, 30_000, 100_000]
    timed = [1_000] if args.quick else [1_000, 10_000]
    force = jg.SwitchingForce(0.5, 1.0)
    info = machine_info()
    print(f"{describe(info)}, float64")

    # ---- 1: memory ---------------------------------------------------------------------------
    scene = jg.two_blocks(args.n)
    T, save = 3.0, [1.0, 2.5, 3.0]
    memory = []
    print(f"\n1. gradient temporaries (XLA memory_analysis), N = {args.n}")
    print(f"{'steps':>7s} {'ckpt None MiB':>14s} {'ckpt True MiB':>14s}")
    for K in steps:
        _, loss = _problem(scene, T, T / K, save)
        row = {"steps": K, "n": args.n}
        for ckpt, key in ((None, "none"), (True, "true")):
            grad = jax.jit(jax.grad(lambda f, ckpt=ckpt, loss=loss: loss(f, ckpt)))
            row[f"grad_temp_MiB_checkpoint_{key}"] = _temp_mib(grad.lower(force).compile())
        memory.append(row)
        print(f"{K:7d} {row['grad_temp_MiB_checkpoint_none']:14.2f} "
              f"{row['grad_temp_MiB_checkpoint_true']:14.2f}")
    by_k = {r["steps"]: r["grad_temp_MiB_checkpoint_true"] for r in memory}
    growth = by_k[100_000] / by_k[10_000]
    verdict = "MET" if growth <= SQRT_TARGET else "MISSED"
    print(f"checkpoint=True growth 1e4 -> 1e5 steps: {growth:.2f}x (sqrt(K): 3.16x, target "
          f"<= {SQRT_TARGET}x) {verdict}")

    # ---- 2: time, N = 200 --------------------------------------------------------------------
    timing = []
    print(f"\n2. time, N = {args.n}, interleaved x{repeats}, every ratio against the plain "
          f"forward (checkpoint=None)")
    print(f"{'steps':>7s} {'fwd ms':>8s} {'fwd ckpt':>9s} {'grad ms':>8s} {'grad ckpt':>10s} "
          f"{'grad/fwd':>9s} {'ckpt grad/fwd':>14s}")
    for K in timed:
        forward, loss = _problem(scene, T, T / K, save)
        fns = {"forward": jax.jit(lambda f: forward(f, None)),
               "forward_checkpoint": jax.jit(lambda f: forward(f, True)),
               "grad": jax.jit(jax.grad(lambda f: loss(f, None))),
               "grad_checkpoint": jax.jit(jax.grad(lambda f: loss(f, True)))}
        t = _interleaved(fns, (force,), repeats)
        fwd = t["forward"]["median_s"]
        row = {"steps": K, "n": args.n, "times": t,
               "grad_over_forward": t["grad"]["median_s"] / fwd,
               "grad_checkpoint_over_forward": t["grad_checkpoint"]["median_s"] / fwd,
               "forward_checkpoint_over_forward": t["forward_checkpoint"]["median_s"] / fwd}
        timing.append(row)
        ms = {k: v["median_s"] * 1e3 for k, v in t.items()}
        print(f"{K:7d} {ms['forward']:8.1f} {ms['forward_checkpoint']:9.1f} {ms['grad']:8.1f} "
              f"{ms['grad_checkpoint']:10.1f} {row['grad_over_forward']:9.2f} "
              f"{row['grad_checkpoint_over_forward']:14.2f}")

    # ---- 3: N = 2000, exact and left ---------------------------------------------------------
    n_big, dt_big = (2000, 1e-2) if args.quick else (2000, 1e-3)
    big = jg.two_blocks(n_big)
    quadratures = {}
    print(f"\n3. N = {n_big}, {round(T / dt_big)} steps, checkpoint=None, interleaved x{repeats}")
    for q in ("exact", "left"):
        forward, loss = _problem(big, T, dt_big, [1.5, 2.5, 3.0], quadrature=q)
        fns = {"forward": jax.jit(lambda f: forward(f, None)),
               "grad": jax.jit(jax.grad(lambda f: loss(f, None)))}
        t = _interleaved(fns, (force,), repeats)
        ratio = t["grad"]["median_s"] / t["forward"]["median_s"]
        quadratures[q] = {"n": n_big, "steps": round(T / dt_big), "times": t,
                          "grad_over_forward": ratio}
        print(f"  {q:5s}: forward {t['forward']['median_s'] * 1e3:7.1f} ms "
              f"[{t['forward']['min_s'] * 1e3:.1f}–{t['forward']['max_s'] * 1e3:.1f}], grad "
              f"{t['grad']['median_s'] * 1e3:7.1f} ms [{t['grad']['min_s'] * 1e3:.1f}–"
              f"{t['grad']['max_s'] * 1e3:.1f}], grad/forward {ratio:.2f}")

    out = write_results("gradient", args.quick, {
        "machine": info, "repeats": repeats,
        "loss": "sum of X^2 at the save times, w.r.t. the SwitchingForce leaves",
        "memory": memory, "memory_growth_checkpoint_1e4_to_1e5": growth,
        "memory_growth_target": SQRT_TARGET, "timing_n200": timing,
        "quadratures_n2000": quadratures})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
