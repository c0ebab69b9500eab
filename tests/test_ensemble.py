"""Ensembles: vmap equals a loop; sharding over two CPU devices equals the unsharded run."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jgranular as jg


def _forces(B):
    return jg.SwitchingForce(jnp.linspace(0.4, 0.6, B), jnp.linspace(0.9, 1.1, B), jnp.zeros(B))


def test_ensemble_equals_loop():
    scene = jg.two_blocks(60)
    forces = _forces(3)

    def fn(f):
        return jg.simulate(scene, f, 3.0, 0.05, save_at=[1.0, 3.0]).X

    batched = jg.ensemble(fn, forces)
    for i in range(3):
        f = jax.tree_util.tree_map(lambda x, i=i: x[i], forces)
        np.testing.assert_allclose(batched[i], fn(f), rtol=0, atol=1e-14)


def test_ensemble_rejects_ragged_batch():
    forces = jg.SwitchingForce(jnp.ones(3), jnp.ones(2), jnp.zeros(3))
    with pytest.raises(ValueError, match="same leading axis"):
        jg.ensemble(lambda f: f.alpha, forces)


def test_ensemble_rejects_bad_mesh():
    with pytest.raises(ValueError, match="mesh"):
        jg.ensemble(lambda f: f.alpha, _forces(2), mesh="gpu-please")


@pytest.mark.slow
def test_sharded_over_two_cpu_devices_equals_unsharded():
    code = textwrap.dedent(
        """
        import jax
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp, numpy as np, jgranular as jg
        assert len(jax.devices()) == 2, jax.devices()
        scene = jg.two_blocks(60)
        B = 5  # not a multiple of the device count: exercises the padding
        forces = jg.SwitchingForce(jnp.linspace(0.4, 0.6, B), jnp.linspace(0.9, 1.1, B),
                                   jnp.zeros(B))
        fn = lambda f: jg.simulate(scene, f, 3.0, 0.05, save_at=[1.0, 3.0]).X
        a = jg.ensemble(fn, forces)
        b = jg.ensemble(fn, forces, mesh="auto")
        assert b.shape == a.shape == (B, 3, 60), b.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        print("OK")
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK" in out.stdout


@pytest.fixture
def lockstep_on_cpu(monkeypatch):
    """Make the vmapped kernel take the lockstep path that runs off CPU (``lax.platform_dependent``
    picks the serial-rows kernel on CPU); counts the lockstep kernel's traces."""
    from jgranular import _pav

    traced = []

    def lockstep(y, w, start, *args, **kwargs):  # the signature of _pav._batched_auto
        traced.append(y.shape)
        return _pav._lockstep_rows(y, w, start, *args, **kwargs)

    def fresh():
        _pav._batched_fn.cache_clear()
        jax.clear_caches()

    fresh()
    monkeypatch.setattr(_pav, "_batched_auto", lockstep)
    yield traced
    monkeypatch.undo()
    fresh()


@pytest.mark.parametrize("memory", ["adhesion", "lagrangian"])
@pytest.mark.slow
def test_vmapped_simulate_on_the_lockstep_kernel(lockstep_on_cpu, memory):
    scene = jg.heterogeneous(120)
    forces = _forces(3)

    def fn(f):
        return jg.simulate(scene, f, 0.8, 0.01, save_at=[0.4, 0.8], memory=memory).X

    batched = jg.ensemble(fn, forces)
    assert lockstep_on_cpu, "the lockstep kernel was not traced"
    assert (3, 120) in lockstep_on_cpu  # the [B, n] rows of the projection
    for i in range(3):  # one member at a time: the single-system serial kernel
        f = jax.tree_util.tree_map(lambda x, i=i: x[i], forces)
        np.testing.assert_allclose(batched[i], fn(f), rtol=0, atol=1e-13)
    # the members are apart, so equal results are not equal by accident
    assert float(jnp.max(jnp.abs(batched[0, -1] - batched[-1, -1]))) > 1e-3
