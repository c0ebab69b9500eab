"""The stepper: free flight, then isotonic projection, in one jit-compiled ``lax.scan``."""

from __future__ import annotations

import dataclasses
import math
import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _observables as obs
from ._forces import QUADRATURES, SwitchingForce
from ._projection import compressed_map, isotonic_with_pools
from ._scene import (
    Scene,
    _is_weak,
    check_scene_structure,
    checkify_scene_values,
    validate_scene_values,
)

__all__ = ["Trajectory", "simulate", "MEMORIES", "OUTPUTS", "VALIDATIONS"]

MEMORIES = ("adhesion", "lagrangian")
OUTPUTS = ("X", "U", "U_free", "Gamma")
VALIDATIONS = ("eager", "checkify", "none")
# one call's host-side plan: more steps than this would need GBs before the scan even starts
MAX_STEPS = 10**8
# saved values per field ([T, n]); beyond this, XLA buffers need 64-bit indexing and tens of GB
MAX_SAVED = 2**31 - 1


@partial(jax.tree_util.register_dataclass, data_fields=["t", "X", "U", "U_free", "Gamma"],
         meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Saved frames of a simulation (a pytree).

    Attributes:
      t: save times [T] (t[0] = 0).
      X: positions [T, n].
      U: velocities [T, n] (right limits: the velocity just after t).
      U_free: free velocities U0 + ∫ f ds [T, n].
      Gamma: adhesion potential at the right cell edges [T, n]; 0 off congested pools.

    Fields not asked for through ``simulate(..., outputs=...)`` are None.
    """

    t: jax.Array
    X: jax.Array | None
    U: jax.Array | None
    U_free: jax.Array | None
    Gamma: jax.Array | None

    def at(self, t):
        """The frame index saved at time ``t`` (must be a save time, to 1e-9 relative)."""
        times = np.asarray(self.t)
        k = int(np.argmin(np.abs(times - t)))
        if abs(times[k] - t) > 1e-9 * max(1.0, abs(t)):
            raise ValueError(f"t = {t} is not a save time; saved: {times}")
        return k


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


def _check_number(value, name):
    if isinstance(value, jax.core.Tracer):
        raise TypeError(f"{name} must be a concrete number (it fixes the time grid), got a tracer")
    if isinstance(value, (bool, str, bytes)) or np.dtype(getattr(value, "dtype", float)) == bool:
        raise TypeError(f"{name} must be a real number, got {value!r}")
    if np.ndim(value) != 0:
        raise TypeError(f"{name} must be a scalar, got shape {np.shape(value)}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number, got {value!r}") from None
    return v


def _force_leaves(force):
    """(name, leaf) pairs of a force pytree, named as the user wrote them."""
    if isinstance(force, SwitchingForce):
        return [(f"force.{k}", getattr(force, k)) for k in ("alpha", "t_star", "x_switch")]
    base = "force.params" if hasattr(force, "params") else "force"
    tree = force.params if hasattr(force, "params") else force
    return [(base + jax.tree_util.keystr(path), leaf)
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _check_force(force, dtype, validate):
    """Shapes and dtypes of a SwitchingForce (static), then NaN (and α = ±inf) in any leaf."""
    leaves = _force_leaves(force)
    if isinstance(force, SwitchingForce):
        for name, v in leaves:
            if np.ndim(v) != 0:
                raise ValueError(f"{name} must be a scalar, got shape {np.shape(v)}")
            vdt = jnp.result_type(v)
            if not (jnp.issubdtype(vdt, jnp.floating) or jnp.issubdtype(vdt, jnp.integer)):
                raise TypeError(f"{name} must be a real number, got dtype {vdt}")
            if (jnp.issubdtype(vdt, jnp.floating) and not _is_weak(v)
                    and vdt != dtype):
                raise TypeError(
                    f"{name} has dtype {np.dtype(vdt).name} but the scene is "
                    f"{np.dtype(dtype).name}; cast one of them (or pass a Python float, "
                    "which follows the scene)"
                )
    if validate == "none":
        return
    for name, v in leaves:
        if not hasattr(v, "dtype") and not isinstance(v, (int, float)):
            continue
        if isinstance(v, jax.core.Tracer):
            if validate == "checkify" and jnp.issubdtype(v.dtype, jnp.floating):
                from jax.experimental import checkify

                alpha = name == "force.alpha"
                ok = jnp.all(jnp.isfinite(v)) if alpha else ~jnp.any(jnp.isnan(v))
                kind = "finite" if alpha else "not NaN"
                checkify.check(ok, f"{name} must be {kind}, got {{}}", v)
            continue
        a = np.asarray(v)
        if a.dtype.kind != "f":
            continue
        if np.isnan(a).any() or (name == "force.alpha" and not np.isfinite(a).all()):
            kind = "finite" if name == "force.alpha" else "not NaN"
            raise ValueError(f"{name} must be {kind}, got {a if a.ndim else float(a)}")


def _check_args(scene, force, t_final, dt, save_at, memory, quadrature, outputs,
                validate="eager"):
    if validate not in VALIDATIONS:
        raise ValueError(f"validate must be one of {VALIDATIONS}, got {validate!r}")
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a jgranular.Scene, got {type(scene).__name__}")
    if not callable(getattr(force, "step", None)):
        raise TypeError(
            f"force must be a jgranular force (SwitchingForce, FunctionForce, ZeroForce), "
            f"got {type(force).__name__}"
        )
    t_final = _check_number(t_final, "t_final")
    dt = _check_number(dt, "dt")
    if not (math.isfinite(t_final) and t_final >= 0):
        raise ValueError(f"t_final must be finite and >= 0, got {t_final}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    if memory not in MEMORIES:
        raise ValueError(f"memory must be one of {MEMORIES}, got {memory!r}")
    if quadrature not in QUADRATURES:
        raise ValueError(f"quadrature must be one of {QUADRATURES}, got {quadrature!r}")
    if isinstance(outputs, str):
        outputs = (outputs,)
    outputs = tuple(outputs)
    unknown = [o for o in outputs if o not in OUTPUTS]
    if unknown or not outputs:
        raise ValueError(f"outputs must be a non-empty subset of {OUTPUTS}, got {outputs!r}")
    if save_at is not None:
        if isinstance(save_at, jax.core.Tracer):
            raise TypeError("save_at must be concrete (it fixes the time grid), got a tracer")
        if isinstance(save_at, (str, bytes)):
            raise TypeError(f"save_at must be a sequence of times, got {save_at!r}")
        try:
            arr = np.atleast_1d(np.asarray(save_at, dtype=np.float64))
        except (TypeError, ValueError):
            raise TypeError(f"save_at must be a sequence of real times, got {save_at!r}") from None
        if arr.ndim != 1 or arr.size == 0:
            raise ValueError(f"save_at must be a non-empty 1-D sequence of times, got {save_at!r}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"save_at must be finite, got {arr}")
        if np.any(np.diff(arr) <= 0):
            raise ValueError(f"save_at must be strictly increasing, got {arr}")
        if arr[0] < 0 or arr[-1] > t_final * (1 + 1e-12):
            raise ValueError(f"save_at must lie in [0, t_final = {t_final}], got {arr}")
        save_at = np.minimum(arr, t_final)
    steps = t_final / dt + (0 if save_at is None else save_at.size)
    if steps > MAX_STEPS:
        raise ValueError(
            f"t_final / dt = {t_final:g} / {dt:g} asks for {steps:.3g} steps, more than "
            f"{MAX_STEPS:.0e} in one call; use a larger dt"
        )
    check_scene_structure(scene)
    frames = (math.ceil(t_final / dt) + 1) if save_at is None else save_at.size + 1
    if frames * scene.n > MAX_SAVED:
        raise ValueError(
            f"saving {frames} frames of {scene.n} particles is {frames * scene.n:.3g} values per "
            f"field, more than {MAX_SAVED:.3g}; pass save_at= with fewer times"
        )
    _check_force(force, scene.dtype, validate)
    leaves = jax.tree_util.tree_leaves(scene)
    if validate != "none":
        if all(not isinstance(x, jax.core.Tracer) for x in leaves):
            validate_scene_values(scene.m, scene.X0, scene.U0, scene.rho_max)
        elif validate == "checkify":
            checkify_scene_values(scene.m, scene.X0, scene.U0, scene.rho_max)
    return t_final, dt, save_at, outputs


def simulate(scene, force, t_final, dt, *, save_at=None, memory="adhesion", quadrature="exact",
             outputs=OUTPUTS, checkpoint=None, progress=False, validate="eager"):
    """Simulate the granular flow with memory effects.

    One step from t_n to t_{n+1} = t_n + h: free flight with f frozen at X_n, then the
    mass-weighted projection onto K̃ (ρ ≤ ρ*):

    - ``memory="adhesion"`` (default; the paper's printed four-phase solution):
      ``X^{n+1} = P(X^n + ∫ U_free ds)``, U = tangent-cone projection of U_free, Γ ≤ 0.
    - ``memory="lagrangian"`` (the paper's definition ``X_t = P(X0 + ∫_0^t U_free ds)``):
      the free path is projected as a whole; U = pool mean of U_free, and Γ may be > 0.

    ``U_free^{n+1} = U_free^n + ∫ f(s, X_n) ds`` in both. See ``jgranular._forces`` for the
    quadratures: ``"exact"`` is exact in time for piecewise-constant forces (it makes the
    equal two-block scene exact to round-off and gives the true ∂X/∂t*), ``"left"`` is the
    paper's first-order rule (its ∂X/∂t* is identically 0), ``"midpoint"`` is second order.

    Save times are landed on exactly: each interval between two save times is cut into equal
    steps no longer than ``dt``.

    Initial data: ``U_free`` starts at ``scene.U0`` as given (the paper's Ū_free(0) = ū);
    ``U`` at t = 0 is its projection onto the tangent cone at X0 (non-decreasing on each
    congested zone), and ``Gamma`` at t = 0 is the initial adhesion potential
    Γ_0 = Σ m (U(0) − U0) of the paper's remark on initial data. An inadmissible U0
    (compressing a congested zone) is therefore remembered: the zone stays stuck until the
    force has undone it. To forget it instead, start from the projected velocity:
    ``scene.replace(U0=simulate(scene, force, 0.0, 1.0).U[0])``.

    The whole run is one jit-compiled ``lax.scan`` (compiled once per shape and option set).
    Differentiable with ``jax.grad``/``jax.vjp`` and ``jax.jvp``/``jax.jacfwd`` w.r.t.
    ``scene.X0``, ``scene.U0`` and the force's leaves; ``jax.vmap`` over scenes or forces works.

    Args:
      scene: the initial state (:class:`Scene`).
      force: a force pytree (:class:`SwitchingForce`, :class:`FunctionForce`, :class:`ZeroForce`).
      t_final: final time (≥ 0).
      dt: largest time step (> 0).
      save_at: increasing save times in [0, t_final]; t = 0 is always saved. None: every step.
      memory: "adhesion" or "lagrangian".
      quadrature: "exact", "left" or "midpoint".
      outputs: the fields to compute; others come back None (a run for X only skips the U and
        Γ work).
      checkpoint: memory of reverse-mode gradients. None: store every step (fastest, memory
        O(K·n) for K steps). True: nested scans with ``jax.checkpoint`` over chunks of
        ~sqrt(K) steps (memory O(sqrt(K)·n), one extra forward pass). An int: that chunk size.
        Forward results are identical either way.
      progress: print the step count to stderr about 20 times during the run (off by default;
        ~20 host callbacks, about 10 ms in all: measured −0.5 % on a 1 s run of 30 000 steps).
      validate: value checks on the scene and the force (finite, m > 0, ρ* > 0, X0 sorted and
        admissible, no NaN in force leaves). ``"eager"`` (default): on concrete inputs, with a
        ValueError naming the field and the value; traced inputs (inside ``jit``/``vmap``/
        ``grad``) pass unchecked. ``"checkify"``: the same, plus, for traced inputs,
        ``jax.experimental.checkify`` checks; the caller must then functionalize the call,
        ``err, traj = checkify.checkify(jax.jit(run))(scene); err.throw()``; under a plain
        ``vmap`` (no ``jit`` around it) they raise at once. ``"none"``: skip the value checks
        (argument, dtype and shape checks always run, traced or not: they guard the trace).

    Returns:
      :class:`Trajectory` with t [T] and X, U, U_free, Gamma [T, n].

    >>> import jgranular as jg
    >>> scene = jg.two_blocks(200)
    >>> traj = jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), 3.0, 0.01, save_at=[1.0, 3.0])
    >>> traj.X.shape
    (3, 200)
    """
    t_final, dt, save_at, outputs = _check_args(scene, force, t_final, dt, save_at, memory,
                                                quadrature, outputs, validate)
    save, t0, h, slot = time_grid(t_final, dt, save_at)
    dtype = scene.dtype
    # Step sizes as differences of the grid rounded to the working dtype, so that t0 + h is
    # exactly the next step's t0 (Sterbenz). Casting h separately broke that in float32, and
    # the switching force's kinks at a grid-aligned t* were then counted twice (or not at all):
    # ∂X/∂t* came out 0.5× or 1.5× the true value.
    t0_d = jnp.asarray(t0, dtype)
    h_d = jnp.asarray(np.append(t0[1:], save[-1]), dtype) - t0_d if len(t0) else t0_d
    plan = (jnp.asarray(save, dtype), t0_d, h_d, jnp.asarray(slot, jnp.int32))
    K = len(t0)
    if checkpoint is None or checkpoint is False:
        chunk, remat = 1, False
    elif checkpoint is True:
        chunk, remat = max(1, math.isqrt(max(K, 1))), True
    elif isinstance(checkpoint, (int, np.integer)) and checkpoint >= 1:
        chunk, remat = int(checkpoint), True
    else:
        raise ValueError(f"checkpoint must be None, True or a positive int, got {checkpoint!r}")
    return _simulate(scene, force, plan, memory=memory, quadrature=quadrature, outputs=outputs,
                     chunk=min(chunk, max(K, 1)), remat=remat, progress=bool(progress))


@partial(jax.jit, static_argnames=("memory", "quadrature", "outputs", "chunk", "remat",
                                   "progress"))
def _simulate(scene, force, plan, *, memory, quadrature, outputs, chunk=1, remat=False,
              progress=False):
    save, t0s, hs, slots = plan
    m, X0, U0, rho_max = scene.m, scene.X0, scene.U0, scene.rho_max
    T, K = save.shape[0], t0s.shape[0]
    Xt = compressed_map(m, rho_max)
    S0 = X0 - Xt
    # lagrangian memory with a force blind to positions: the free path needs no projection,
    # so accumulate it and project only the saved frames
    direct = memory == "lagrangian" and not force.position_dependent
    keep_U = any(k in outputs for k in ("U", "U_free", "Gamma"))
    keep_pools = any(k in outputs for k in ("U", "Gamma")) and not direct

    def step(state, xs):
        S, S_free, U_free = state  # S_free (the free path) only for memory="lagrangian"
        t0, h = xs
        dU, dZ = force.step(t0, h, S + Xt, U_free, quadrature)
        if memory == "adhesion":
            Z = S + h * U_free + dZ
        else:
            S_free = S_free + h * U_free + dZ
            Z = S_free
        starts = None
        if direct:
            S = S_free
        else:
            S, ids = isotonic_with_pools(Z, m)
            starts = obs.starts_from_ids(ids) if keep_pools else None
        U_free = U_free + dU
        return (S, S_free, U_free), (S, U_free if keep_U else None, starts)

    def run_chunk(state, xs):
        return lax.scan(step, state, xs)

    if remat:
        run_chunk = jax.checkpoint(run_chunk)

    # every step saved (T = K + 1): frames come straight out of the scan; otherwise they are
    # written into [T, n] buffers, the rows of steps that end on no save time (slot T) dropped
    every_step = T == K + 1

    def outer(carry, xs):
        state, frames = carry
        index, t0c, hc, slotc = xs
        state, new = run_chunk(state, (t0c, hc))
        if not every_step:
            frames = jax.tree_util.tree_map(lambda f, v: f.at[slotc].set(v, mode="drop"),
                                            frames, new)
        if progress:
            # a cond on the (never batched) chunk index: ~20 host callbacks per run, also
            # under vmap, and no change to the step structure
            every = max(1, (K // chunk) // 20)
            lax.cond((index + 1) % every == 0,
                     lambda: jax.debug.callback(_report_progress, index, t0c[-1] + hc[-1], K,
                                                chunk),
                     lambda: None)
        return (state, frames), (new if every_step else None)

    starts0 = obs.contact_starts(S0, m, rho_max)
    first = (S0, U0 if keep_U else None, starts0 if keep_pools else None)
    if every_step:
        frames = None
    else:
        frames = jax.tree_util.tree_map(
            lambda f: jnp.zeros((T,) + f.shape, f.dtype).at[0].set(f), first)
    carry = ((S0, S0 if memory == "lagrangian" else None, U0), frames)
    pieces = [jax.tree_util.tree_map(lambda f: f[None], first)]
    full = (K // chunk) * chunk
    if full:
        xs = tuple(a[:full].reshape(K // chunk, chunk) for a in (t0s, hs, slots))
        carry, ys = lax.scan(outer, carry, (jnp.arange(K // chunk),) + xs)
        pieces.append(jax.tree_util.tree_map(lambda y: y.reshape((full,) + y.shape[2:]), ys))
    if full < K:
        carry, ys = outer(carry, (jnp.asarray(K // chunk), t0s[full:], hs[full:], slots[full:]))
        pieces.append(ys)
    if every_step:
        carry = (carry[0], jax.tree_util.tree_map(lambda *p: jnp.concatenate(p), *pieces))
    S_t, U_free_t, starts_t = carry[1]
    if direct:
        S_t, ids = jax.vmap(lambda z: isotonic_with_pools(z, m))(S_t)
        S_t = S_t.at[0].set(S0)
        starts_t = obs.starts_from_ids(ids).at[0].set(starts0)
    return _trajectory(save, S_t + Xt[None], U_free_t, starts_t, m, memory, outputs)


def _report_progress(index, t, K, chunk):
    done = min((int(index) + 1) * chunk, K)
    print(f"jgranular.simulate: step {done}/{K}, t = {float(t):.6g}", file=sys.stderr, flush=True)


def _trajectory(save, X_t, U_free_t, starts_t, m, memory, outputs):
    """Velocities and adhesion potential of the saved frames, from U_free and the pools."""
    U_t = G_t = None
    if "U" in outputs or "Gamma" in outputs:
        # t = 0: right-limit velocity = tangent-cone projection in both memory models
        U_first = obs.pool_velocity(U_free_t[0], m, starts_t[0], "adhesion")
        U_rest = jax.vmap(lambda u, s: obs.pool_velocity(u, m, s, memory))(
            U_free_t[1:], starts_t[1:])
        U_t = jnp.concatenate([U_first[None], U_rest], axis=0)
        if "Gamma" in outputs:
            G_t = jax.vmap(lambda u, uf, s: obs.adhesion_potential(u, uf, m, s))(
                U_t, U_free_t, starts_t)
    return Trajectory(
        t=save,
        X=X_t if "X" in outputs else None,
        U=U_t if "U" in outputs else None,
        U_free=U_free_t if "U_free" in outputs else None,
        Gamma=G_t,
    )
