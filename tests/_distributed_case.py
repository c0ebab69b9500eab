"""The ensemble that test_distributed.py runs in one process and in two (not a test module)."""

import jax
import jax.numpy as jnp

import jgranular as jg

B = 5  # odd: the two-process run pads the batch to 6 and cuts it back
N = 40


def _fn(force, scene):
    traj = jg.simulate(scene, force, 3.0, 0.05, save_at=[1.0, 3.0])
    return traj.X, traj.U


def case():
    """(fn, forces, scenes): B SwitchingForces and B two-block scenes with different gaps,
    as host (numpy) arrays, equal in every process."""
    forces = jg.SwitchingForce(jnp.linspace(0.4, 0.6, B), jnp.linspace(0.9, 1.1, B),
                               jnp.zeros(B))
    base = jg.two_blocks(N)
    side = jnp.sign(base.X0)
    scenes = jax.vmap(lambda s: jg.Scene(base.m, base.X0 + s * side, base.U0))(
        jnp.linspace(0.0, 0.1, B))
    to_host = lambda tree: jax.tree_util.tree_map(jax.device_get, tree)  # noqa: E731
    return _fn, to_host(forces), to_host(scenes)
