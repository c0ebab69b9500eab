"""The driver: one generic jit-compiled ``lax.scan`` over the time grid for every memory model.

The driver owns the time grid, the saved frames, the chunked rematerialisation and the
progress reports; what a step does is the memory model's (``_memory.py``). The grid is data:
its arrays are padded to a bucketed capacity (padding steps have h = 0 and save nothing, and
whole padding chunks are skipped by a ``lax.cond``), so changing ``dt``, ``t_final`` or
``save_at`` at a fixed scene shape reuses the compiled program.
"""

from __future__ import annotations

import math
import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks as checks
from . import _memory as mem
from ._forces import QUADRATURES
from ._models import MEMORIES, as_memory
from ._scene import Scene
from ._trajectory import Trajectory

__all__ = ["Trajectory", "simulate", "time_grid", "MEMORIES", "OUTPUTS", "VALIDATIONS"]

OUTPUTS = ("X", "U", "U_free", "Gamma")
VALIDATIONS = checks.VALIDATIONS
# one call's host-side plan: more steps than this would need GBs before the scan even starts
MAX_STEPS = 10**8
# saved values per field ([T, n]); beyond this, XLA buffers need 64-bit indexing and tens of GB
MAX_SAVED = 2**31 - 1
# steps per chunk without checkpointing (the padding of the last chunk is at most this − 1)
CHUNK = 8
# a compiled capacity is reused for grids up to this many times smaller (see _layout)
REUSE = 8


def time_grid(t_final, dt, save_at):
    """Host-side step plan: every save time is landed on exactly.

    The interval between consecutive save times s_k < s_{k+1} is cut into
    c = ceil((s_{k+1} − s_k)/dt) equal steps (up to the rounding of the s_k: an interval of
    dt·(1 + 1e-11) at s_k/dt = 1e5 is one step), so no step is longer than ``dt`` beyond that
    rounding and a save time on the grid k·dt keeps steps of ``dt``. Default
    (``save_at=None``): save after every step of the grid 0, dt, 2dt, …, with a shorter last
    step onto ``t_final``.

    Returns numpy float64 (save_times [T], step_start [K], step_size [K], slot [K]) where
    slot[j] is the frame that step j ends on, or T when it ends on no save time.
    """
    if save_at is None:
        k = int(math.ceil(t_final / dt - 1e-12 - 4 * np.finfo(np.float64).eps * t_final / dt))
        save = np.minimum(np.arange(k + 1) * dt, t_final)
        save[-1] = t_final
    else:
        save = np.concatenate([[0.0], save_at]) if save_at[0] > 0 else np.asarray(save_at)
    # interval i = [a_i, b_i] in c_i steps; step j of it starts at a_i + (b_i − a_i)·j / c_i.
    # b − a carries the rounding of a and b (up to 2 ulp(b), 1e-11 of dt at b/dt = 1e5): an
    # interval that is dt up to that rounding takes one step, not two
    a, b = save[:-1], save[1:]
    slack = 1e-12 + 4 * np.finfo(np.float64).eps * np.maximum(np.abs(a), np.abs(b)) / dt
    c = np.maximum(1, np.ceil((b - a) / dt - slack).astype(np.int64))
    interval = np.repeat(np.arange(len(a)), c)
    j = np.arange(interval.size) - np.repeat(np.cumsum(c) - c, c)
    span, cc = (b - a)[interval], c[interval]
    starts = a[interval] + span * j / cc
    last = j + 1 == cc
    ends = np.where(last, b[interval], a[interval] + span * (j + 1) / cc)
    slots = np.where(last, interval + 1, len(save))
    return save, starts, ends - starts, slots


def _check_args(scene, force, t_final, dt, save_at, memory, quadrature, outputs, validate):
    checks.choice(validate, "validate", VALIDATIONS)
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a jgranular.Scene, got {type(scene).__name__}")
    if not callable(getattr(force, "step", None)):
        raise TypeError(
            f"force must be a jgranular force (SwitchingForce, FunctionForce, ZeroForce), "
            f"got {type(force).__name__}"
        )
    t_final = checks.real_number(t_final, "t_final")
    dt = checks.real_number(dt, "dt")
    if not (math.isfinite(t_final) and t_final >= 0):
        raise ValueError(f"t_final must be finite and >= 0, got {t_final}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    model = as_memory(memory)
    checks.choice(quadrature, "quadrature", QUADRATURES)
    outputs = (outputs,) if isinstance(outputs, str) else tuple(outputs)
    if not outputs or any(o not in OUTPUTS for o in outputs):
        raise ValueError(f"outputs must be a non-empty subset of {OUTPUTS}, got {outputs!r}")
    save_at = checks.save_times(save_at, t_final)
    steps = t_final / dt + (0 if save_at is None else save_at.size)
    if steps > MAX_STEPS:
        raise ValueError(
            f"t_final / dt = {t_final:g} / {dt:g} asks for {steps:.3g} steps, more than "
            f"{MAX_STEPS:.0e} in one call; use a larger dt"
        )
    checks.scene_structure(scene)
    frames = (math.ceil(t_final / dt) + 1) if save_at is None else save_at.size + 1
    if frames * scene.n > MAX_SAVED:
        raise ValueError(
            f"saving {frames} frames of {scene.n} particles is {frames * scene.n:.3g} values per "
            f"field, more than {MAX_SAVED:.3g}; pass save_at= with fewer times"
        )
    getattr(force, "check", lambda dtype, validate: None)(scene.dtype, validate)
    model.check(scene.dtype, validate)
    if validate != "none":
        arrays = (scene.m, scene.X0, scene.U0, scene.rho_max)
        if checks.is_concrete(*arrays, scene.walls):
            checks.scene_values(*arrays, walls=scene.walls)
        elif validate == "checkify":
            checks.scene_values(*arrays, walls=scene.walls, traced=True)
    model.check_scene(scene, validate)
    return model, t_final, dt, save_at, outputs


def simulate(scene, force, t_final, dt, *, save_at=None, memory="adhesion", quadrature="exact",
             outputs=OUTPUTS, checkpoint=None, progress=False, validate="eager"):
    """Simulate the granular flow from ``scene`` under ``force`` up to ``t_final``.

    Each step from t_n to t_n + h integrates the free flight with f frozen at X_n (the
    ``quadrature``), then lets the memory model bring the state back to ρ ≤ ρ*:

    - ``"adhesion"`` (default): X^{n+1} = P(X^n + ∫ U_free ds); U is the tangent-cone
      projection of U_free and Γ ≤ 0 (the paper's printed four-phase solution).
    - ``"lagrangian"``: X_t = P(X0 + ∫_0^t U_free ds), the paper's definition; U is the pool
      mean of U_free and Γ may be > 0.
    - ``"none"``: no memory (eq. ``stickyblocks``): X^{n+1} = P(X^n + h U^n + ∫∫f), U reset
      to the tangent-cone projection of U^n + ∫f at every step; Γ ≡ 0.

    Walls (``Scene(..., walls=(left, right))``) bound the positions in every model: P is then
    the projection onto the admissible set inside the walls (the clipped isotonic
    regression), a pool on a wall can only leave it, and ``Trajectory.wall_reaction`` holds
    Γ at the walls (their accumulated reactions).

    ``U_free^{n+1} = U_free^n + ∫ f(s, X_n) ds`` in every model; ``docs/model.md`` derives
    the scheme and lists the exact solutions it reproduces. Save times are landed on exactly:
    each interval between two save times is cut into equal steps no longer than ``dt``.

    Initial data: ``U_free`` starts at ``scene.U0``; ``U`` at t = 0 is its projection onto
    the tangent cone at X0, and ``Gamma`` at t = 0 is Γ_0 = Σ m (U(0) − U0), so an
    inadmissible U0 (compressing a congested zone) is remembered. To forget it, start from
    the projected velocity: ``scene.replace(U0=simulate(scene, force, 0.0, 1.0).U[0])``.

    The run is one jit-compiled ``lax.scan``; its time grid is data, so a new ``dt``,
    ``t_final`` or ``save_at`` at the same scene shape and options reuses the compiled
    program. Differentiable with ``jax.grad``/``jax.vjp`` and ``jax.jvp``/``jax.jacfwd``
    w.r.t. the scene's ``X0``, ``U0`` and the leaves of the force and the memory model;
    ``jax.vmap`` over scenes, forces or models works.

    Args:
      scene: the initial state (:class:`Scene`).
      force: a force pytree (:class:`SwitchingForce`, :class:`FunctionForce`,
        :class:`ZeroForce`, or any :class:`jgranular.Force`).
      t_final: final time (≥ 0).
      dt: largest time step (> 0).
      save_at: increasing save times in [0, t_final]; t = 0 is always saved. None: every step.
      memory: a registered name (``"adhesion"``, ``"lagrangian"``, ``"none"``) or a
        memory-model instance.
      quadrature: ``"exact"``, ``"left"`` or ``"midpoint"`` (``jgranular._forces``).
      outputs: the fields to compute; the others come back None (a run for X only skips the
        U and Γ work).
      checkpoint: memory of reverse-mode gradients. None: store every step. True: chunks of
        about sqrt(K) steps under ``jax.checkpoint`` (memory O(sqrt(K)·n), one extra forward
        pass). An int: that chunk size. Forward results are identical either way.
      progress: print the step count to stderr about 20 times during the run.
      validate: value checks on the scene and the parameters. ``"eager"`` (default): on
        concrete inputs, a ValueError naming the field and the value; traced inputs pass
        unchecked. ``"checkify"``: the same, plus ``jax.experimental.checkify`` checks for
        traced inputs (functionalize the call: ``err, out = checkify.checkify(jax.jit(run))
        (...); err.throw()``). ``"none"``: skip the value checks (argument, dtype and shape
        checks always run).

    Returns:
      :class:`Trajectory` with t [T] and X, U, U_free, Gamma [T, n] (and wall_reaction
      [T, 2] for a scene with walls).

    Raises:
      ValueError, TypeError: a bad argument, named, before anything is compiled.

    >>> import jgranular as jg
    >>> scene = jg.two_blocks(200)
    >>> traj = jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), 3.0, 0.01, save_at=[1.0, 3.0])
    >>> traj.X.shape
    (3, 200)
    """
    model, t_final, dt, save_at, outputs = _check_args(
        scene, force, t_final, dt, save_at, memory, quadrature, outputs, validate)
    save, t0, h, slot = time_grid(t_final, dt, save_at)
    every_step = save_at is None
    K, T = len(t0), len(save)
    chunk, n_chunks, T_cap, remat = _layout(
        K, T, every_step, checkpoint,
        key=(jax.tree_util.tree_structure((scene, force, model)), type(model), scene.n,
             str(scene.dtype),
             quadrature, outputs, bool(progress), every_step, checkpoint is True))
    plan = _plan(save, t0, h, slot, scene.dtype, chunk, n_chunks, T_cap)
    # the model's class is static too: JAX compares the treedefs of two field-less dataclass
    # pytrees (Adhesion(), NoMemory()) as equal, and a compiled program must not be shared
    traj = _run(scene, force, model, plan, quadrature=quadrature, outputs=outputs,
                chunk=chunk, remat=remat, progress=bool(progress), every_step=every_step,
                kind=type(model))
    return jax.tree_util.tree_map(lambda a: a[:T], traj)


_CAPACITY = {}  # capacities (steps, frames) compiled per call structure, for reuse


def _bucket(k):
    return 1 << max(0, math.ceil(math.log2(max(k, 1))))


def _layout(K, T, every_step, checkpoint, key):
    """(chunk, chunks, frame capacity, remat) of the padded grid for K steps and T frames.

    Step and frame counts are rounded up to powers of two, and a capacity compiled before for
    the same call structure is reused while it is at most ``REUSE`` times the need (every-step
    runs, whose saved frames grow with the capacity, only reuse their own bucket). Padding
    costs one skipped ``lax.cond`` per chunk forward, but a gradient without checkpointing
    stores residuals for the whole capacity.
    """
    if checkpoint is None or checkpoint is False:
        fixed, remat = None, False
    elif checkpoint is True:
        fixed, remat = None, True
    elif isinstance(checkpoint, (int, np.integer)) and not isinstance(checkpoint, bool) \
            and checkpoint >= 1:
        fixed, remat = int(checkpoint), True
        key = key + (fixed,)
    else:
        raise ValueError(f"checkpoint must be None, True or a positive int, got {checkpoint!r}")
    steps = _bucket(K if fixed is None else -(-K // fixed) * fixed)
    frames = _bucket(T)
    reuse = 1 if every_step else REUSE
    seen = _CAPACITY.setdefault(key, [])
    fits = [(s, f) for s, f in seen
            if steps <= s <= reuse * steps and frames <= f <= REUSE * frames]
    if fits:
        steps, frames = min(fits)
    else:
        seen.append((steps, frames))
    if fixed is not None:
        chunk = fixed
    elif remat:
        chunk = 1 << (max(0, math.ceil(math.log2(steps))) + 1) // 2  # ≈ sqrt(steps)
    else:
        chunk = min(CHUNK, steps)
    n_chunks = -(-steps // chunk)
    if every_step:  # one frame per step, straight out of the scan
        frames = n_chunks * chunk + 1
    return chunk, n_chunks, frames, remat


def _plan(save, t0, h, slot, dtype, chunk, n_chunks, T_cap):
    """The padded grid as arrays: (save [T_cap], t0 [C·chunk], h, slot, active chunks)."""
    K, T = len(t0), len(save)
    cap = chunk * n_chunks
    # host arithmetic in the working dtype (IEEE, as on the device), one transfer per array:
    # step sizes as differences of the grid rounded to that dtype, so that t0 + h is exactly
    # the next step's t0 (a kink of the force at a grid time is counted once)
    dt = np.dtype(dtype)
    ends = np.append(t0[1:], save[-1]) if K else np.zeros(0)
    t0_d = t0.astype(dt)
    h_d = ends.astype(dt) - t0_d
    pad = cap - K
    t0_p = np.concatenate([t0_d, np.full((pad,), save[-1], dt)])
    h_p = np.concatenate([h_d, np.zeros((pad,), dt)])
    # steps that end on no save time point at rows past the frames (not stored)
    slots = np.where(slot >= T, T_cap + np.arange(K), slot) if K else np.zeros(0, np.int64)
    slots = np.concatenate([slots, T_cap + np.arange(K, cap)]).astype(np.int32)
    save_p = np.concatenate([save, np.full(T_cap - T, save[-1])]).astype(dt)
    return tuple(jnp.asarray(a) for a in (save_p, t0_p, h_p, slots,
                                          np.int32(-(-K // chunk)), np.int32(K)))


@partial(jax.jit, static_argnames=("quadrature", "outputs", "chunk", "remat", "progress",
                                   "every_step", "kind"))
def _run(scene, force, model, plan, *, quadrature, outputs, chunk, remat, progress,
         every_step, kind):
    save, t0s, hs, slots, n_active, K = plan
    sys_ = mem.system(scene)
    S0 = scene.X0 - sys_.Xt
    state0, frame0 = model.init(sys_, force, S0, scene.U0, outputs)

    def step(state, xs):
        t0, h = xs
        return model.step(sys_, state, t0, h, force, quadrature, outputs)

    # where the frames go: every step's out of the scan (every_step); without remat, each
    # step writes its own frame into the frames it carries, only when it ends on a save time
    # (stacking every step's frame would cost a pass over the state per step); with remat
    # the frames stay outside the checkpointed chunk (else every chunk boundary would store
    # them for the backward pass) and are written after each chunk (_store)
    carried = not every_step and not remat

    def run_chunk(state, xs):
        if not carried:
            return lax.scan(step, state, xs)
        state, frames = state

        def step_store(carry, xs):
            state, frames = carry
            state, frame = step(state, xs[:2])
            slot = xs[2]
            frames = lax.cond(slot < save.shape[0], partial(_put, frame, slot),
                              lambda f: f, frames)
            return (state, frames), None

        return lax.scan(step_store, (state, frames), xs)

    if remat:
        run_chunk = jax.checkpoint(run_chunk)

    def skip_chunk(state, xs):
        shapes = jax.eval_shape(run_chunk, state, xs)[1]
        return state, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    def outer(carry, xs):
        state, frames = carry
        index, t0c, hc, slotc = xs
        if carried:
            (state, frames), _ = lax.cond(index < n_active, run_chunk, skip_chunk,
                                          (state, frames), (t0c, hc, slotc))
        else:
            state, new = lax.cond(index < n_active, run_chunk, skip_chunk, state, (t0c, hc))
            if not every_step:
                frames = _store(frames, new, slotc)
        if progress:
            every = jnp.maximum(1, (n_active + 19) // 20)
            lax.cond((((index + 1) % every == 0) & (index < n_active)) | (index == n_active - 1),
                     lambda: jax.debug.callback(_report_progress, index, t0c[-1] + hc[-1], K,
                                                chunk),
                     lambda: None)
        return (state, frames), (new if every_step else None)

    n_chunks = t0s.shape[0] // chunk
    xs = (jnp.arange(n_chunks),) + tuple(a.reshape(n_chunks, chunk) for a in (t0s, hs, slots))
    if every_step:
        (_, _), ys = lax.scan(outer, (state0, None), xs)
        frames = jax.tree_util.tree_map(
            lambda f0, y: jnp.concatenate([f0[None], y.reshape((-1,) + y.shape[2:])]),
            frame0, ys)
    else:
        frames = jax.tree_util.tree_map(
            lambda f: jnp.zeros((save.shape[0],) + f.shape, f.dtype).at[0].set(f), frame0)
        (_, frames), _ = lax.scan(outer, (state0, frames), xs)
    fields = model.observe(sys_, force, frames, outputs)
    return Trajectory(
        t=save,
        X=fields["S"] + sys_.Xt[None] if "X" in outputs else None,
        U=fields["U"] if "U" in outputs else None,
        U_free=fields["U_free"] if "U_free" in outputs else None,
        Gamma=fields["Gamma"] if "Gamma" in outputs else None,
        wall_reaction=fields.get("walls") if "Gamma" in outputs and scene.has_walls else None,
    )


def _put(frame, slot, frames):
    """``frames`` with row ``slot`` set to ``frame`` (in place)."""
    return jax.tree_util.tree_map(
        lambda f, v: lax.dynamic_update_index_in_dim(f, v, slot, 0), frames, frame)


def _store(frames, new, slots):
    """Write row j of the chunk's frames ``new`` [chunk, ...] to frame ``slots[j]``, for the
    rows that end on a save time (``slots[j]`` < T_cap; the others are skipped).

    A conditional in-place row update per step: a scatter of the whole chunk, even with its
    rows dropped, visits every element (at N = 1e5 it cost as much as the rest of the step).
    """
    cap = jax.tree_util.tree_leaves(frames)[0].shape[0]

    def row(j, frames):
        slot = slots[j]

        frame = jax.tree_util.tree_map(lambda v: v[j], new)
        return lax.cond(slot < cap, partial(_put, frame, slot), lambda f: f, frames)

    return lax.fori_loop(0, slots.shape[0], row, frames)


def _report_progress(index, t, K, chunk):
    done = min((int(index) + 1) * chunk, int(K))
    print(f"jgranular.simulate: step {done}/{int(K)}, t = {float(t):.6g}", file=sys.stderr,
          flush=True)
