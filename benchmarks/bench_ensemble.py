"""Ensemble throughput: one device (plain vmap) vs the batch sharded over two CPU devices.

Runs itself in a subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` so that
both variants see the same two-device process; B members (SwitchingForce parameters drawn
around the paper's), two equal blocks, N = 200, dt = 0.01, T = 3, float64.

    python benchmarks/bench_ensemble.py [--quick]    # or: jgranular bench ensemble
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys


def _worker(B, n, repeat):
    import statistics

    import jax

    jax.config.update("jax_enable_x64", True)  # user code: float64 on purpose
    import jax.numpy as jnp
    from _common import wall_times

    import jgranular as jg

    scene = jg.two_blocks(n)
    key = jax.random.PRNGKey(0)
    ka, kt = jax.random.split(key)
    forces = jg.SwitchingForce(0.5 + 0.05 * jax.random.normal(ka, (B,)),
                               1.0 + 0.05 * jax.random.normal(kt, (B,)), jnp.zeros(B))

    def fn(f):
        return jg.simulate(scene, f, 3.0, 0.01, save_at=[1.0, 2.0, 3.0], outputs=("X",)).X

    out = {}
    for label, mesh in (("vmap, 1 device", None), ("shard_map, 2 devices", "auto")):
        jax.block_until_ready(jg.ensemble(fn, forces, mesh=mesh))  # compile
        times, _ = wall_times(lambda mesh=mesh: jg.ensemble(fn, forces, mesh=mesh), repeat)
        out[label] = statistics.median(times)
    print(json.dumps(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--worker", nargs=3, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return _worker(*args.worker)
    sizes = [16] if args.quick else [16, 64, 256]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    rows = []
    from _common import describe, machine_info, write_results  # (the workers set XLA_FLAGS)

    info = machine_info()
    print(f"{describe(info)}; two equal blocks, N = 200, 300 steps, float64")
    print(f"{'B':>5s} {'vmap 1 dev s':>13s} {'shard 2 dev s':>14s} {'speed-up':>9s} "
          f"{'members/s (2 dev)':>18s}")
    for B in sizes:
        res = subprocess.run([sys.executable, __file__, "--worker", str(B), "200", "3"],
                             env=env, capture_output=True, text=True, check=True)
        t = json.loads(res.stdout.strip().splitlines()[-1])
        one, two = t["vmap, 1 device"], t["shard_map, 2 devices"]
        rows.append({"B": B, "vmap_1_device_s": one, "shard_map_2_devices_s": two,
                     "speedup": one / two})
        print(f"{B:5d} {one:13.3f} {two:14.3f} {one / two:9.2f} {B / two:18.1f}")
    path = write_results("ensemble", args.quick, {"machine": info, "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
