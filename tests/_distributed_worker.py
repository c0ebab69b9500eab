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
        # inputs given as global arrays (each process holds its slice only), B = 4
        mesh = jg.batch_mesh()
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))

        def global_array(x):
            return jax.make_array_from_callback((4,) + x.shape[1:], sharding,
                                                lambda idx: x[:4][idx])

        g_forces, g_scenes = jax.tree_util.tree_map(global_array, (forces, scenes))
        X4, _ = jg.ensemble(fn, g_forces, g_scenes, mesh=mesh)
        try:  # 5 members on 2 devices cannot be padded without gathering them
            jg.ensemble(fn, jax.tree_util.tree_map(
                lambda x: jax.make_array_from_callback((6,) + x.shape[1:], sharding,
                                                       lambda idx: np.concatenate(
                                                           [x, x[-1:]])[idx])[:5], forces),
                scenes, mesh=mesh)
            ragged = "no error"
        except ValueError as e:
            ragged = str(e)
        np.savez(out, X=np.asarray(X), v=np.asarray(v), X4=np.asarray(X4),
                 process_count=jax.process_count(), devices=len(jax.devices()),
                 local_devices=len(jax.local_devices()), addressable=X.is_fully_addressable,
                 ragged=ragged)
    finally:
        jax.distributed.shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
