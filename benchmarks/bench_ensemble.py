"""Ensemble throughput: one device (plain vmap), the batch sharded over two CPU devices of one
process, and over two processes (``jax.distributed``, gloo collectives, one CPU device each).

B members (SwitchingForce parameters drawn around the paper's), two equal blocks, N = 200,
dt = 0.01, T = 3, float64.

- one process: it runs itself in a subprocess with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=2``; vmap on one device and shard_map over
  two are timed interleaved (one call of each per round).
- two processes: two subprocesses join a runtime on 127.0.0.1 (a free port); every process
  calls ``jg.ensemble(fn, forces, mesh="auto")`` with the full batch and gets the full result
  back. Process 0 also times the plain vmap of the full batch, interleaved, while process 1
  waits at a barrier: the ratio is against that.

    python benchmarks/bench_ensemble.py [--quick]    # or: jgranular bench ensemble
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _setup(n):
    import jax

    jax.config.update("jax_enable_x64", True)  # user code: float64 on purpose
    import jgranular as jg

    scene = jg.two_blocks(n)

    def fn(f):
        return jg.simulate(scene, f, 3.0, 0.01, save_at=[1.0, 2.0, 3.0], outputs=("X",)).X

    return fn


def _forces(B):
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jgranular as jg

    ka, kt = jax.random.split(jax.random.PRNGKey(0))
    f = jg.SwitchingForce(0.5 + 0.05 * jax.random.normal(ka, (B,)),
                          1.0 + 0.05 * jax.random.normal(kt, (B,)), jnp.zeros(B))
    return jax.tree_util.tree_map(np.asarray, f)  # host arrays, equal in every process


def _summary(runs):
    import statistics

    return {"median_s": statistics.median(runs), "min_s": min(runs), "max_s": max(runs),
            "runs_s": runs}


def _worker_local(sizes, n, repeat):
    import jax

    fn = _setup(n)
    import jgranular as jg

    out = {}
    for B in sizes:
        forces = _forces(B)
        variants = {"vmap_1_device": None, "shard_map_2_devices": "auto"}
        for mesh in variants.values():
            jax.block_until_ready(jg.ensemble(fn, forces, mesh=mesh))  # compile
        runs = {k: [] for k in variants}
        for _ in range(repeat):
            for k, mesh in variants.items():
                t0 = time.perf_counter()
                jax.block_until_ready(jg.ensemble(fn, forces, mesh=mesh))
                runs[k].append(time.perf_counter() - t0)
        out[B] = {k: _summary(r) for k, r in runs.items()}
    print(json.dumps(out))


def _worker_distributed(port, pid, sizes, n, repeat):
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                               process_id=pid, initialization_timeout=120)
    from jax.experimental import multihost_utils

    fn = _setup(n)
    import jgranular as jg

    out = {}
    for B in sizes:
        forces = _forces(B)
        jax.block_until_ready(jg.ensemble(fn, forces, mesh="auto"))  # compile
        if pid == 0:
            jax.block_until_ready(jg.ensemble(fn, forces))
        runs = {"vmap_1_process": [], "two_processes": []}
        for r in range(repeat):
            multihost_utils.sync_global_devices(f"b{B}r{r}")
            t0 = time.perf_counter()
            jax.block_until_ready(jg.ensemble(fn, forces, mesh="auto"))
            runs["two_processes"].append(time.perf_counter() - t0)
            if pid == 0:  # process 1 waits at the next barrier meanwhile
                t0 = time.perf_counter()
                jax.block_until_ready(jg.ensemble(fn, forces))
                runs["vmap_1_process"].append(time.perf_counter() - t0)
        out[B] = {k: _summary(r) for k, r in runs.items() if r}
    multihost_utils.sync_global_devices("done")
    if pid == 0:
        print(json.dumps(out))
    jax.distributed.shutdown()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_distributed(sizes, n, repeat, timeout=1200):
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    args = ",".join(map(str, sizes))
    procs = [subprocess.Popen([sys.executable, __file__, "--distributed-worker", str(port),
                               str(pid), args, str(n), str(repeat)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                              start_new_session=True) for pid in (0, 1)]
    try:
        out0 = procs[0].communicate(timeout=timeout)[0]
        procs[1].wait(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    if procs[0].returncode != 0:
        raise RuntimeError(f"distributed worker failed ({procs[0].returncode})")
    return json.loads(out0.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--distributed-worker", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        sizes, n, repeat = args.worker
        return _worker_local([int(b) for b in sizes.split(",")], int(n), int(repeat))
    if args.distributed_worker:
        port, pid, sizes, n, repeat = args.distributed_worker
        return _worker_distributed(int(port), int(pid), [int(b) for b in sizes.split(",")],
                                   int(n), int(repeat))
    sizes = [16] if args.quick else [16, 64, 256]
    repeat = 3 if args.quick else 5
    sys.path.insert(0, HERE)
    from _common import describe, machine_info, write_results

    info = machine_info()
    print(f"{describe(info)}; two equal blocks, N = 200, 300 steps, float64, medians of "
          f"{repeat} interleaved rounds")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    arg = ",".join(map(str, sizes))
    res = subprocess.run([sys.executable, __file__, "--worker", arg, "200", str(repeat)],
                         env=env, capture_output=True, text=True, check=True)
    local = json.loads(res.stdout.strip().splitlines()[-1])
    dist = _run_distributed(sizes, 200, repeat)
    print(f"{'B':>5s} {'vmap 1 dev s':>13s} {'shard 2 dev s':>14s} {'speed-up':>9s} | "
          f"{'vmap 1 proc s':>14s} {'2 procs s':>10s} {'speed-up':>9s}")
    rows = []
    for B in sizes:
        lo, di = local[str(B)], dist[str(B)]
        one, two = lo["vmap_1_device"]["median_s"], lo["shard_map_2_devices"]["median_s"]
        p1, p2 = di["vmap_1_process"]["median_s"], di["two_processes"]["median_s"]
        rows.append({"B": B, "one_process": lo, "two_processes": di,
                     "speedup_shard_map_2_devices": one / two,
                     "speedup_2_processes": p1 / p2})
        print(f"{B:5d} {one:13.3f} {two:14.3f} {one / two:9.2f} | {p1:14.3f} {p2:10.3f} "
              f"{p1 / p2:9.2f}")
    path = write_results("ensemble", args.quick, {"machine": info, "n": 200, "steps": 300,
                                                  "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
