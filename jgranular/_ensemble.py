"""Ensembles: ``vmap`` over a leading batch axis, optionally sharded over devices and processes.

On one device an ensemble is just ``jax.vmap``. With several devices (GPUs, or CPU devices made
with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``) :func:`ensemble` splits the batch
axis over a 1-D ``jax.sharding.Mesh`` with ``jax.shard_map``: each device runs the vmapped
simulation on its slice, no communication. The batch is padded to a multiple of the device
count (by repeating the last member) and the padding is cut off again.

Several processes (``jax.distributed.initialize``, one or more hosts): JAX's multi-controller
runtime is the distributed engine, nothing here schedules. Every process runs the same program
and makes the same :func:`ensemble` call with the *full* batch; a mesh over ``jax.devices()``
(all devices of all processes, e.g. ``mesh="auto"``) makes each process build and compute only
its devices' slice of the batch, and one all-gather (gloo on CPU, NCCL on GPU) hands every
process the full result, as a local array. See docs/distributed.md.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = ["ensemble", "batch_mesh"]


def batch_mesh(devices=None, axis_name="batch"):
    """A 1-D mesh over ``devices`` for :func:`ensemble`.

    Args:
      devices: the devices, default ``jax.devices()``: every device of every process, so in a
        multi-process runtime (``jax.distributed.initialize``) the mesh spans all of them.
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
      mesh: None (plain vmap on the default device), ``"auto"`` (``batch_mesh()``: all
        devices, of all processes), or a 1-D ``jax.sharding.Mesh`` whose single axis carries
        the batch.

    Multi-process mode (a ``mesh`` holding devices of other processes, after
    ``jax.distributed.initialize``): every process must make the same call, with the same
    ``fn`` and the full batch (host arrays with equal values on every process; global
    ``jax.Array`` leaves, sharded any way, are taken as they are, with B a multiple of the
    mesh size). Each process computes the members on its own devices; every process gets
    the full result back, on its first local device.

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
        return _compiled(fn, None, False)(*batched)
    if isinstance(mesh, str) and mesh == "auto":
        mesh = batch_mesh()
    if not isinstance(mesh, jax.sharding.Mesh) or len(mesh.axis_names) != 1:
        raise ValueError(f"mesh must be None, 'auto' or a 1-D jax.sharding.Mesh, got {mesh!r}")
    here = jax.process_index()
    if all(d.process_index == here for d in mesh.devices.flat):
        return _single_process(fn, batched, mesh, B)
    return _multi_process(fn, batched, mesh, B)


def _single_process(fn, batched, mesh, B):
    pad = (-B) % mesh.devices.size
    if pad:
        batched = jax.tree_util.tree_map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), batched)
    out = _compiled(fn, mesh, False)(*batched)
    return jax.tree_util.tree_map(lambda x: x[:B], out) if pad else out


def _is_global(x):
    return isinstance(x, jax.Array) and not x.is_fully_addressable


def _multi_process(fn, batched, mesh, B):
    """The batch over a mesh that spans processes: global arrays in, the gathered result out."""
    size = mesh.devices.size
    pad = (-B) % size
    leaves, tree = jax.tree_util.tree_flatten(batched)
    if pad and any(map(_is_global, leaves)):
        raise ValueError(f"global jax.Array inputs need a batch size that is a multiple of the "
                         f"mesh size {size}; got B = {B} (pass host arrays to have it padded)")
    sharding = NamedSharding(mesh, P(mesh.axis_names[0]))

    def to_global(x):
        if _is_global(x):
            return x
        x = np.asarray(x)  # the full batch, equal on every process
        if pad:
            x = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)])
        # each process materialises only the slices of its own devices
        return jax.make_array_from_callback(x.shape, sharding, lambda idx, x=x: x[idx])

    args = jax.tree_util.tree_unflatten(tree, [to_global(x) for x in leaves])
    out = _compiled(fn, mesh, True)(*args)
    # replicated on every device: this process's first copy is the full result
    return jax.tree_util.tree_map(lambda x: x.addressable_data(0)[:B], out)


@functools.lru_cache(maxsize=64)
def _compiled(fn, mesh, gather):
    """One jitted (and, with a mesh, shard_mapped) vmap of ``fn`` per (fn, mesh, gather):
    calling :func:`ensemble` again with the same function does not recompile. ``gather``:
    the outputs come back replicated on every device of the mesh (an all-gather)."""
    mapped = jax.vmap(fn)
    if mesh is None:
        return jax.jit(mapped)
    (axis,) = mesh.axis_names
    # check_vma=False: the members never communicate, and loop carries start from constants
    sharded = jax.shard_map(mapped, mesh=mesh, in_specs=P(axis), out_specs=P(axis),
                            check_vma=False)
    if gather:
        return jax.jit(sharded, out_shardings=NamedSharding(mesh, P()))
    return jax.jit(sharded)
