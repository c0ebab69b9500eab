"""Ensembles: ``vmap`` over a leading batch axis, optionally sharded over devices.

On one device an ensemble is just ``jax.vmap``. With several devices (GPUs, or CPU devices made
with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``) :func:`ensemble` splits the batch
axis over a 1-D ``jax.sharding.Mesh`` with ``jax.shard_map``: each device runs the vmapped
simulation on its slice, no communication. The batch is padded to a multiple of the device
count (by repeating the last member) and the padding is cut off again.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

__all__ = ["ensemble", "batch_mesh"]


def batch_mesh(devices=None, axis_name="batch"):
    """A 1-D mesh over ``devices`` (default: all local devices) for :func:`ensemble`.

    Args:
      devices: the devices, default ``jax.devices()``.
      axis_name: the name of the mesh's one axis.

    Returns:
      A ``jax.sharding.Mesh`` of shape ``(len(devices),)``.

    Example:
      >>> import jgranular as jg
      >>> jg.batch_mesh().axis_names
      ('batch',)
    """
    devices = jax.devices() if devices is None else list(devices)
    return jax.sharding.Mesh(np.asarray(devices), (axis_name,))


def ensemble(fn, *batched, mesh=None):
    """Run ``fn`` on every member of an ensemble: ``vmap`` over the leading axis of each leaf.

    Args:
      fn: a function of unbatched arguments, e.g.
        ``lambda scene: jg.simulate(scene, force, 3.0, 0.01, save_at=[3.0]).X``. The compiled
        ensemble is cached per function object (the 64 most recent): pass the same ``fn``
        again to reuse it; a new lambda each call compiles anew, and arrays it closes over
        stay alive while it is cached.
      *batched: pytrees whose leaves all have the batch size B as their leading axis (build
        them with ``jax.vmap`` of a builder, or ``jax.tree.map(jnp.stack, ...)``).
      mesh: None (plain vmap on the default device), ``"auto"`` (all local devices), or a 1-D
        ``jax.sharding.Mesh`` whose single axis carries the batch.

    Returns:
      ``fn``'s outputs with a leading axis B, equal to ``jax.vmap(fn)(*batched)``.

    >>> import jax, jax.numpy as jnp, jgranular as jg
    >>> scenes = jax.vmap(lambda g: jg.Scene(jnp.full(2, 0.5), jnp.array([-g, g]),
    ...                                       jnp.array([1.0, -1.0])))(jnp.array([0.6, 0.8]))
    >>> X = jg.ensemble(lambda s: jg.simulate(s, jg.ZeroForce(), 1.0, 0.1).X[-1], scenes)
    >>> X.shape
    (2, 2)
    """
    leaves = jax.tree_util.tree_leaves(batched)
    if not leaves:
        raise ValueError("ensemble needs at least one batched argument")
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"every leaf of the batched arguments needs the same leading axis; "
                         f"got sizes {sorted(map(str, sizes))}")
    (B,) = sizes
    if mesh is None:
        return _compiled(fn, None)(*batched)
    if mesh == "auto":
        mesh = batch_mesh()
    if not isinstance(mesh, jax.sharding.Mesh) or len(mesh.axis_names) != 1:
        raise ValueError(f"mesh must be None, 'auto' or a 1-D jax.sharding.Mesh, got {mesh!r}")
    pad = (-B) % mesh.devices.size
    if pad:
        batched = jax.tree_util.tree_map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), batched)
    out = _compiled(fn, mesh)(*batched)
    return jax.tree_util.tree_map(lambda x: x[:B], out) if pad else out


@functools.lru_cache(maxsize=64)
def _compiled(fn, mesh):
    """One jitted (and, with a mesh, shard_mapped) vmap of ``fn`` per (fn, mesh): calling
    :func:`ensemble` again with the same function does not recompile."""
    mapped = jax.vmap(fn)
    if mesh is None:
        return jax.jit(mapped)
    (axis,) = mesh.axis_names
    # check_vma=False: the members never communicate, and loop carries start from constants
    return jax.jit(jax.shard_map(mapped, mesh=mesh, in_specs=P(axis), out_specs=P(axis),
                                 check_vma=False))
