"""One process of the two-process ensemble in test_distributed.py (not a test module).

    python tests/_distributed_worker.py PORT PROCESS_ID NUM_PROCESSES OUT.npz

Joins a ``jax.distributed`` runtime on 127.0.0.1:PORT with gloo CPU collectives, runs
``jg.ensemble`` over a mesh spanning all processes with the full batch, and writes the
result (and what it saw of the runtime) to OUT.npz.
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")


def main(port, pid, nproc, out):
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=nproc,
                               process_id=pid, initialization_timeout=120)
    try:
        import numpy as np
        from _distributed_case import case

        import jgranular as jg

        fn, forces, scenes = case()
        X, v = jg.ensemble(fn, forces, scenes, mesh="auto")
        np.savez(out, X=np.asarray(X), v=np.asarray(v), process_count=jax.process_count(),
                 devices=len(jax.devices()), local_devices=len(jax.local_devices()),
                 addressable=X.is_fully_addressable)
    finally:
        jax.distributed.shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
