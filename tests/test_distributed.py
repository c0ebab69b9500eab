"""jg.ensemble over a two-process jax.distributed runtime (gloo CPU collectives, loopback)
equals the single-process run."""

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from _distributed_case import B, N, case

import jgranular as jg

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TIMEOUT_S = 240  # two jax imports and compiles on a loaded 2-core box take ~20 s


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_two_processes(tmp_path, nproc=2, retry=True):
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(HERE), str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    outs = [tmp_path / f"out{i}.npz" for i in range(nproc)]
    logs = [open(tmp_path / f"log{i}.txt", "w+") for i in range(nproc)]
    procs = []
    try:
        for i in range(nproc):
            procs.append(subprocess.Popen(
                [sys.executable, str(HERE / "_distributed_worker.py"), str(port), str(i),
                 str(nproc), str(outs[i])], env=env, stdout=logs[i], stderr=subprocess.STDOUT,
                start_new_session=True))
        for p in procs:
            p.wait(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pass
    finally:
        for p in procs:  # kill what is left (each worker is its own process group)
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        texts = []
        for log in logs:
            log.seek(0)
            texts.append(log.read())
            log.close()
    if any(p.returncode for p in procs) and retry and any(
            "address already in use" in t.lower() for t in texts):
        return _run_two_processes(tmp_path, nproc, retry=False)  # the free port was taken
    for i, p in enumerate(procs):
        assert p.returncode == 0, f"process {i} exited {p.returncode}:\n{texts[i][-3000:]}"
    return [dict(np.load(o)) for o in outs]


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    fn, forces, scenes = case()
    X1, U1 = jg.ensemble(fn, forces, scenes)  # the single-process run (plain vmap)
    assert X1.shape == (B, 3, N)
    results = _run_two_processes(tmp_path)
    for r in results:
        assert int(r["process_count"]) == 2 and int(r["devices"]) == 2
        assert int(r["local_devices"]) == 1  # so each process held half of the mesh
        assert bool(r["addressable"])  # the full result is a local array in every process
        # members are independent and run the same kernels: equal to round-off (measured: 0)
        np.testing.assert_allclose(r["X"], np.asarray(X1), rtol=0, atol=1e-13)
        np.testing.assert_allclose(r["v"], np.asarray(U1), rtol=0, atol=1e-13)
        # global jax.Array inputs: taken as they are
        np.testing.assert_allclose(r["X4"], np.asarray(X1)[:4], rtol=0, atol=1e-13)
        assert "multiple of the mesh size" in str(r["ragged"]), str(r["ragged"])
    # the members differ from each other, so a mix-up of slices could not pass
    assert np.min(np.abs(np.diff(np.asarray(X1)[:, -1], axis=0)).max(axis=-1)) > 1e-3


@pytest.mark.slow  # default-suite time (measured 6-14 s each)
def test_single_process_mesh_is_not_multi_process():
    # one process: batch_mesh() spans only local devices and takes the shard_map path
    mesh = jg.batch_mesh()
    assert all(d.process_index == jax.process_index() for d in mesh.devices.flat)
    fn, forces, scenes = case()
    a = jg.ensemble(fn, forces, scenes, mesh=mesh)
    b = jg.ensemble(fn, forces, scenes)
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))


@pytest.mark.parametrize("bad", ["gpu-please", 3])
def test_bad_mesh_names_the_argument(bad):
    fn, forces, scenes = case()
    with pytest.raises(ValueError, match="mesh"):
        jg.ensemble(fn, forces, scenes, mesh=bad)
