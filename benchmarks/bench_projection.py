"""The projection: jgranular's PAV (forward, VJP, vmap) against every alternative, same run.

Forward at N in {1e3, 1e4, 1e5}: jgranular (jit), scipy.optimize.isotonic_regression (C++),
sklearn, jaxopt's isotonic_l2_pav (unweighted; its grad builds a dense N×N Jacobian, so it is
capped), a plain numpy stack PAV, and a naive single lax.while_loop PAV. jgranular's VJP
(grad of a scalar loss) against its forward. Vmapped at B in {64, 1024}, N = 1000: jgranular
under vmap vs a Python loop over scipy vs vmap of the naive while loop (timed
on all rows: batching its data-dependent loop masks the whole batch every iteration), vs
the lockstep batched kernel (``pav_batched(method="lockstep")``, the default off CPU). The
optional host backend (``pav_scipy``, scipy through ``pure_callback``) is timed beside the
native kernel. The per-call forward and VJP are timed again in a child process with
``jax_cpu_enable_async_dispatch=False`` (XLA:CPU runs programs it deems expensive on worker
threads, openxla/xla#15740; the flag must be set before the backend starts). All ratios are
to scipy, measured in this run. float64 (this script enables x64).

    python benchmarks/bench_projection.py [--quick]    # or: jgranular bench projection
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)  # a benchmark script is user code: float64 on purpose
_SYNC_CHILD = "JGRANULAR_BENCH_SYNC_CHILD"
if os.environ.get(_SYNC_CHILD):  # before the CPU backend starts
    jax.config.update("jax_cpu_enable_async_dispatch", False)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import describe, machine_info, write_results  # noqa: E402
from jax import lax  # noqa: E402
from scipy.optimize import isotonic_regression as scipy_iso  # noqa: E402

import jgranular as jg  # noqa: E402
from jgranular import _pav  # noqa: E402
from jgranular._projection import compressed_map, isotonic_with_pools, isotonic_with_starts  # noqa: E402

REPS_IN = 20  # calls per program in the in-program timings


def timeit(fn, *args, repeat=7, min_time=0.05):
    """Median seconds per call (each sample loops until min_time has passed)."""
    out = fn(*args)
    jax.block_until_ready(out)
    samples = []
    for _ in range(repeat):
        k, start = 0, time.perf_counter()
        while True:
            jax.block_until_ready(fn(*args))
            k += 1
            if time.perf_counter() - start >= min_time:
                break
        samples.append((time.perf_counter() - start) / k)
    return statistics.median(samples)


def timeit_interleaved(fns, rounds=9, min_time=0.03):
    """Median seconds per call of each thunk in ``fns`` ({name: fn()}), sampled in rounds
    that visit every thunk in turn (rotating the order), so that the shared machine's load
    drifts over all of them alike and their ratios are paired."""
    names = list(fns)
    for f in fns.values():
        jax.block_until_ready(f())
    samples = {k: [] for k in names}
    for r in range(rounds):
        for k in names[r % len(names):] + names[:r % len(names)]:
            f, c, start = fns[k], 0, time.perf_counter()
            while True:
                jax.block_until_ready(f())
                c += 1
                if time.perf_counter() - start >= min_time:
                    break
            samples[k].append((time.perf_counter() - start) / c)
    return {k: statistics.median(v) for k, v in samples.items()}


def numpy_pav(y, w):
    """A plain stack PAV in numpy/Python (reference implementation)."""
    means, weights, counts = [], [], []
    for yi, wi in zip(y, w):
        m, ww, c = yi, wi, 1
        while means and means[-1] >= m:
            pm, pw, pc = means.pop(), weights.pop(), counts.pop()
            ww_new = ww + pw
            m = pm + (m - pm) * (ww / ww_new)
            ww, c = ww_new, c + pc
        means.append(m)
        weights.append(ww)
        counts.append(c)
    return np.repeat(means, counts)


def naive_single_loop_pav(y, w):
    """The PAV one writes first: one lax.while_loop whose every iteration either merges the top
    two blocks of a stack (means compared with a division) or pushes the next element; the
    solution rebuilt with jnp.repeat. Under vmap every iteration rewrites whole [B, n] stacks
    (6 000–27 000 ns per element in the feasibility studies that preceded this project)."""
    n = y.shape[0]

    def violated(k, S, W):
        a, b = jnp.maximum(k - 2, 0), jnp.maximum(k - 1, 0)
        return (k >= 2) & (S[a] / W[a] >= S[b] / W[b])

    def body(c):
        i, k, S, W, C = c
        a, b = jnp.maximum(k - 2, 0), jnp.maximum(k - 1, 0)
        m = violated(k, S, W)
        j = jnp.minimum(i, n - 1)
        slot = jnp.where(m, a, k)
        S = S.at[slot].set(jnp.where(m, S[a] + S[b], w[j] * y[j]))
        W = W.at[slot].set(jnp.where(m, W[a] + W[b], w[j]))
        C = C.at[slot].set(jnp.where(m, C[a] + C[b], 1))
        return i + jnp.where(m, 0, 1), k + jnp.where(m, -1, 1), S, W, C

    z = jnp.zeros(n, y.dtype)
    _, k, S, W, C = lax.while_loop(lambda c: (c[0] < n) | violated(*c[1:4]), body,
                                   (0, 0, z, z, jnp.zeros(n, jnp.int32)))
    C = jnp.where(jnp.arange(n) < k, C, 0)
    return jnp.repeat(S / jnp.where(C > 0, W, 1.0), C, total_repeat_length=n)


def naive_while_pav(y, w):
    """A more careful lax.while_loop PAV: sums on a stack, one element per outer iteration,
    merges in a nested while_loop, cross-multiplied test."""
    n = y.shape[0]

    def cond(c):
        return c[0] < n

    def body(c):
        i, top, swy, sw, cnt = c
        a, b, k = w[i] * y[i], w[i], 1

        def viol(s):
            a, b, k, top, swy, sw, cnt = s
            return (top > 0) & (swy[top - 1] * b >= a * sw[top - 1])

        def merge(s):
            a, b, k, top, swy, sw, cnt = s
            return a + swy[top - 1], b + sw[top - 1], k + cnt[top - 1], top - 1, swy, sw, cnt

        a, b, k, top, swy, sw, cnt = lax.while_loop(viol, merge, (a, b, k, top, swy, sw, cnt))
        return i + 1, top + 1, swy.at[top].set(a), sw.at[top].set(b), cnt.at[top].set(k)

    z = jnp.zeros_like(y)
    _, top, swy, sw, cnt = lax.while_loop(
        cond, body, (0, 0, z, z, jnp.zeros(n, jnp.int32)))
    ids = jnp.repeat(jnp.arange(n), cnt, total_repeat_length=n)
    return (swy / jnp.where(sw > 0, sw, 1))[ids]


def data(n, rng):
    y = np.cumsum(rng.normal(size=n)) * 0.05 + rng.normal(size=n)
    return y, rng.uniform(0.5, 2.0, n)


def per_call_fwd_vjp(sizes):
    """Seconds per call of scipy, jgranular's forward and its VJP at each N (interleaved)."""
    rng = np.random.default_rng(0)
    fwd = jax.jit(jg.isotonic_regression)
    vjp = jax.jit(jax.grad(lambda y, w: jnp.vdot(jg.isotonic_regression(y, w), y)))
    out = {}
    for n in sizes:
        y, w = data(n, rng)
        yj, wj = jnp.asarray(y), jnp.asarray(w)
        t = timeit_interleaved({"scipy": lambda: scipy_iso(y, weights=w).x,
                                "fwd": lambda: fwd(yj, wj), "vjp": lambda: vjp(yj, wj)})
        out[n] = (t["scipy"], t["fwd"], t["vjp"])
    return out


def sync_dispatch_timings(sizes):
    """``per_call_fwd_vjp`` in a child process with synchronous CPU dispatch."""
    env = dict(os.environ, **{_SYNC_CHILD: "1"})
    res = subprocess.run([sys.executable, __file__, "--sizes", ",".join(map(str, sizes))],
                         env=env, capture_output=True, text=True, check=True)
    return {int(k): v for k, v in json.loads(res.stdout.strip().splitlines()[-1]).items()}


def paired_ratios(fns, ref, rounds=15, min_time=0.01):
    """Like ``timeit_interleaved``, plus each thunk's median over rounds of its time divided
    by ``ref``'s time in the same round (the ratio the shared machine's load drifts least)."""
    names = list(fns)
    for f in fns.values():
        jax.block_until_ready(f())
    samples = {k: [] for k in names}
    for r in range(rounds):
        for k in names[r % len(names):] + names[:r % len(names)]:
            f, c, start = fns[k], 0, time.perf_counter()
            while True:
                jax.block_until_ready(f())
                c += 1
                if time.perf_counter() - start >= min_time:
                    break
            samples[k].append((time.perf_counter() - start) / c)
    med = {k: statistics.median(v) for k, v in samples.items()}
    ratio = {k: statistics.median(a / b for a, b in zip(samples[k], samples[ref]))
             for k in names}
    return med, ratio


def kernel_work(y, chunk=_pav._CHUNK):
    """(fraction of the chunks the kernel sees, its iterations / n) on ``y``, by the
    criteria of ``_pav._serial_chunked`` (numpy): below ``_UNITS_MIN`` every
    element is an iteration, a descending chunk is one, and from ``_SKIP_MIN`` the clean
    chunks are none."""
    n = y.size
    if n < _pav._UNITS_MIN:
        return 1.0, 1.0
    r = -(-n // chunk)
    Y = np.pad(y, (0, r * chunk - n), mode="edge").reshape(r, chunk)
    inc = np.all(Y[:, 1:] > Y[:, :-1], axis=1)
    desc = np.all(Y[:, 1:] <= Y[:, :-1], axis=1)
    desc[-1] &= n % chunk == 0
    kept = np.ones(r, bool)
    if n >= _pav._SKIP_MIN:
        left = np.r_[-np.inf, np.maximum.accumulate(Y.max(1))[:-1]]
        right = np.r_[np.minimum.accumulate(Y.min(1)[::-1])[::-1][1:], np.inf]
        kept = ~(inc & (left < Y[:, 0]) & (Y[:, -1] < right))
    iterations = np.sum(kept & desc) + chunk * np.sum(kept & ~desc)
    return float(np.mean(kept)), float(min(iterations, n) / n)


def next_step_data(scene, force, dt, k):
    """The Z - X̃ that the stepper projects at step k + 1 (after k steps of ``jg.simulate``,
    exact quadrature): S + h·U_free + dZ."""
    t = k * dt
    traj = jg.simulate(scene, force, t, dt, save_at=[t], outputs=("X", "U_free"))
    X, Uf = traj.X[-1], traj.U_free[-1]
    Xt = compressed_map(scene.m, scene.rho_max)
    _, dZ = force.step(jnp.asarray(t), jnp.asarray(dt), X, Uf, "exact")
    return np.asarray(X - Xt + dt * Uf + dZ), np.asarray(scene.m)


def step_data_cases(quick):
    n = 10_000 if quick else 100_000
    het = jg.heterogeneous(n, dtype=jnp.float64)
    fh = jg.SwitchingForce(0.5, jnp.inf, x_switch=0.5)
    tb = jg.two_blocks(200 if quick else 2000, dtype=jnp.float64)
    ft = jg.SwitchingForce(0.5, 1.0)
    trap = jg.from_density(lambda x: 0.3 + 0 * x, (-1.0, 1.0), n, dtype=jnp.float64)
    ftr = jg.FunctionForce(lambda t, x, p: -p * x, 1.0)
    cases = [(f"heterogeneous N={n}, step {k + 1} of dt 1e-2", het, fh, 1e-2, k)
             for k in (4, 24, 49)]
    cases += [(f"two blocks N={tb.n}, t = {t}", tb, ft, 1e-3, int(round(t / 1e-3)))
              for t in (0.8, 1.5, 2.5)]
    # a dilute scene that congests progressively: everything reaches x = 0 near t = π/2
    cases += [(f"harmonic trap N={n}, ρ0 = 0.3, t = {t}", trap, ftr, 1e-2, int(round(t / 1e-2)))
              for t in (0.5, 1.0, 1.4, 2.0)]
    return cases


def step_data_rows(quick):
    """The projection on the data the stepper really projects, against scipy (same data)."""
    fwd = jax.jit(lambda y, w: isotonic_with_pools(y, w))
    plain = jax.jit(lambda y, w: _pav._serial_single(y, w, None, False, skip=False))

    # inside a program, as the stepper calls it (pool-start flags, REPS_IN calls in a
    # fori_loop, each depending on the last result): no per-call dispatch and no fresh
    # output buffers, whose page faults a standalone call at N = 1e5 pays. The dependency
    # adds 0·S[0], which leaves the data exactly as they are (a shift would round the exact
    # ties of a congested block apart)
    @jax.jit
    def in_program(y, w):
        def one(i, r):
            return isotonic_with_starts(y + 0.0 * r[0][0], w)
        return lax.fori_loop(0, REPS_IN, one, isotonic_with_starts(y, w))

    # its vectorised part alone, the same way: the chunks' statistics and the two loops that
    # classify them (``_pav._classify``), which every call pays whatever the kernel then does
    @jax.jit
    def classify_in_program(y, w):
        def one(i, r):
            return _pav._classify(*_pav._chunks(y + 0.0 * r[2][0], w), True)
        return lax.fori_loop(0, REPS_IN, one, _pav._classify(*_pav._chunks(y, w), True))

    rows = []
    print("\nthe stepper's own data (Z − X̃ before a step's projection), float64 unless "
          "said; ratio = median over rounds of time / scipy's time in the round")
    print(f"{'case':44s} {'pools':>7s} {'kept':>6s} {'iter/n':>6s} {'scipy µs':>9s} "
          f"{'jg':>6s} {'in prog':>7s} {'classif':>7s} {'plain':>6s} {'jg f32':>7s}")
    for name, scene, force, dt, k in step_data_cases(quick):
        Z, m = next_step_data(scene, force, dt, k)
        ref = scipy_iso(Z, weights=m)
        Zj, mj = jnp.asarray(Z), jnp.asarray(m)
        Z32, m32 = Zj.astype(jnp.float32), mj.astype(jnp.float32)
        S, ids = fwd(Zj, mj)
        err = float(np.max(np.abs(np.asarray(S) - ref.x)))
        same_pools = bool(np.array_equal(np.flatnonzero(np.diff(np.asarray(ids))) + 1,
                                         ref.blocks[1:-1]))
        assert err <= 1e-12 * max(1.0, np.max(np.abs(Z))), err
        err32 = float(np.max(np.abs(np.asarray(fwd(Z32, m32)[0], np.float64) - ref.x)))
        med, ratio = paired_ratios({
            "scipy": lambda: scipy_iso(Z, weights=m).x, "jg": lambda: fwd(Zj, mj),
            "jg_in_program": lambda: in_program(Zj, mj),
            "classify_in_program": lambda: classify_in_program(Zj, mj),
            "plain": lambda: plain(Zj, mj), "jg_f32": lambda: fwd(Z32, m32)}, "scipy")
        for k in ("jg_in_program", "classify_in_program"):
            med[k] /= REPS_IN + 1
            ratio[k] /= REPS_IN + 1
        kept, iters = kernel_work(Z)
        row = {"kind": "step_data", "case": name, "n": int(Z.size),
               "pools": int(ref.blocks.size - 1), "kept_chunk_fraction": kept,
               "kernel_iterations_per_element": iters,
               "seconds": med, "ratio_to_scipy": ratio, "calls_in_program": REPS_IN + 1,
               "max_abs_err_vs_scipy": err,
               "same_pools_as_scipy": same_pools, "max_abs_err_f32_vs_scipy_f64": err32}
        rows.append(row)
        print(f"{name:44s} {row['pools']:7d} {kept:6.3f} {iters:6.3f} "
              f"{med['scipy'] * 1e6:9.1f} {ratio['jg']:6.2f} {ratio['jg_in_program']:7.2f} "
              f"{ratio['classify_in_program']:7.2f} "
              f"{ratio['plain']:6.2f} {ratio['jg_f32']:7.2f}")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sizes", help=argparse.SUPPRESS)  # the synchronous-dispatch child
    ap.add_argument("--only", choices=("step",),
                    help="step: only the stepper's own data (projection_step.json)")
    args = ap.parse_args(argv)
    if args.only == "step":
        info = machine_info()
        print(describe(info) + ", float64")
        rows = step_data_rows(args.quick)
        info["load_avg_1min_at_end"] = os.getloadavg()[0]
        path = write_results("projection_step", args.quick, {"machine": info, "rows": rows})
        print(f"wrote {path}")
        return
    if os.environ.get(_SYNC_CHILD):
        print(json.dumps(per_call_fwd_vjp([int(n) for n in args.sizes.split(",")])))
        return
    sizes = [1000, 10000] if args.quick else [1000, 10000, 100000]
    batches = [64] if args.quick else [64, 1024]
    rng = np.random.default_rng(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # jaxopt: "no longer maintained"
        from jaxopt.isotonic import isotonic_l2_pav
    try:
        from sklearn.isotonic import isotonic_regression as sk_iso
    except ImportError:  # optional: the row is left out
        sk_iso = None

    jg_fwd = jax.jit(jg.isotonic_regression)
    jg_vjp = jax.jit(jax.grad(lambda y, w: jnp.vdot(jg.isotonic_regression(y, w), y)))
    host = jax.jit(lambda y, w: _pav.pav_scipy(y, w)[0])

    def repeated(f):
        def run(y, w):
            return lax.fori_loop(0, REPS_IN, lambda i, r: f(y + 1e-12 * r[0], w), f(y, w))
        return jax.jit(run)

    fwd_in = repeated(jg.isotonic_regression)
    vjp_in = repeated(jax.grad(lambda y, w: jnp.vdot(jg.isotonic_regression(y, w), y)))
    naive = jax.jit(naive_while_pav)
    naive1 = jax.jit(naive_single_loop_pav)
    jx_fwd = jax.jit(isotonic_l2_pav)
    jx_grad = jax.jit(jax.grad(lambda y: jnp.vdot(isotonic_l2_pav(y), y)))
    info = machine_info()
    print(describe(info) + ", float64")
    rows = []
    print("\nforward (and VJP), µs per call; ratio = time / scipy")
    print(f"{'N':>7s} {'method':32s} {'µs':>10s} {'ns/elem':>8s} {'ratio':>7s}")
    for n in sizes:
        y, w = data(n, rng)
        yj, wj = jnp.asarray(y), jnp.asarray(w)
        ref = scipy_iso(y, weights=w).x
        for f in (jg_fwd, naive, naive1):
            assert np.allclose(np.asarray(f(yj, wj)), ref, atol=1e-10)
        # the fast methods in interleaved rounds; "in-program": the same forward and VJP
        # R times inside one program (a fori_loop, each call on data that depends on the last
        # result), no per-call dispatch, which is how a simulation or a fit runs them
        fast = timeit_interleaved({
            "scipy isotonic_regression (C++)": lambda: scipy_iso(y, weights=w).x,
            "jgranular forward (jit)": lambda: jg_fwd(yj, wj),
            "jgranular VJP (grad, jit)": lambda: jg_vjp(yj, wj),
            "jgranular forward, in-program": lambda: fwd_in(yj, wj),
            "jgranular VJP, in-program": lambda: vjp_in(yj, wj),
            "host backend pav_scipy (pure_callback)": lambda: host(yj, wj),
            **({} if sk_iso is None else {
                "sklearn isotonic_regression": lambda: sk_iso(y, sample_weight=w)}),
            "naive lax.while_loop PAV (jit)": lambda: naive(yj, wj),
            "naive single-loop PAV (jit)": lambda: naive1(yj, wj)})
        for k in ("jgranular forward, in-program", "jgranular VJP, in-program"):
            fast[k] /= REPS_IN + 1  # the first call and REPS_IN in the loop
        t_sc = fast["scipy isotonic_regression (C++)"]
        cands = list(fast.items())
        # jaxopt's PAV runs in Python without numba (its numba path fails on current JAX):
        # seconds per call from N = 1e4, so it is timed once and capped
        if n <= 10000:
            cands.append(("jaxopt isotonic_l2_pav (unweighted)",
                          timeit(jx_fwd, yj, repeat=1, min_time=0)))
        if n <= 1000:
            cands.append(("jaxopt grad (dense N×N)", timeit(jx_grad, yj, repeat=1, min_time=0)))
        if n <= 10000:
            cands.append(("numpy stack PAV (Python loop)", timeit(lambda: numpy_pav(y, w),
                                                                   repeat=3)))
        for name, t in cands:
            rows.append({"kind": "forward", "n": n, "method": name, "seconds": t,
                         "ratio_to_scipy": t / t_sc})
            print(f"{n:7d} {name:32s} {t * 1e6:10.1f} {t / n * 1e9:8.1f} {t / t_sc:7.2f}")
        per_call = fast["jgranular VJP (grad, jit)"] / fast["jgranular forward (jit)"]
        in_prog = fast["jgranular VJP, in-program"] / fast["jgranular forward, in-program"]
        print(f"{'':7s} VJP / forward = {per_call:.2f} per call, {in_prog:.2f} in-program")

    print("\nforward and VJP per call with synchronous CPU dispatch (child process)")
    for n, (t_sc, t_f, t_v) in sync_dispatch_timings(sizes).items():
        # ratios to the child's own scipy timing (interleaved with these two)
        for name, t in (("jgranular forward, sync dispatch", t_f),
                        ("jgranular VJP, sync dispatch", t_v)):
            rows.append({"kind": "forward", "n": n, "method": name, "seconds": t,
                         "ratio_to_scipy": t / t_sc})
            print(f"{n:7d} {name:32s} {t * 1e6:10.1f} {t / n * 1e9:8.1f} {t / t_sc:7.2f}")
        print(f"{'':7s} VJP / forward = {t_v / t_f:.2f} (sync dispatch)")

    print("\nvmapped, N = 1000, ms per batch; ratio = time / loop over scipy")
    n = 1000
    jg_vmap = jax.jit(jax.vmap(jg.isotonic_regression))
    naive_vmap = jax.jit(jax.vmap(naive_while_pav))
    naive1_vmap = jax.jit(jax.vmap(naive_single_loop_pav))
    lock = jax.jit(lambda Y, W: _pav.pav_batched(Y, W, method="lockstep")[0])
    for B in batches:
        Y = np.stack([data(n, rng)[0] for _ in range(B)])
        W = rng.uniform(0.5, 2.0, (B, n))
        Yj, Wj = jnp.asarray(Y), jnp.asarray(W)
        assert np.allclose(np.asarray(jg_vmap(Yj, Wj)[-1]), scipy_iso(Y[-1], weights=W[-1]).x)
        t = timeit_interleaved({
            "loop": lambda: [scipy_iso(Y[i], weights=W[i]).x for i in range(B)],
            "jg": lambda: jg_vmap(Yj, Wj), "lock": lambda: lock(Yj, Wj)}, rounds=7)
        t_loop, t_jg, t_lock = t["loop"], t["jg"], t["lock"]
        # seconds per call at B = 1024: one sample of one call
        few = dict(repeat=3 if B <= 64 else 1, min_time=0.05 if B <= 64 else 0)
        t_naive = timeit(naive_vmap, Yj, Wj, **few)
        t_naive1 = timeit(naive1_vmap, Yj, Wj, **few)
        for name, t in (("loop over scipy", t_loop), ("jgranular vmap", t_jg),
                        ("jgranular pav_batched lockstep", t_lock),
                        ("naive vmap(nested while_loop)", t_naive),
                        ("naive vmap(single while_loop)", t_naive1)):
            rows.append({"kind": "vmap", "B": B, "n": n, "method": name, "seconds": t,
                         "ratio_to_scipy_loop": t / t_loop})
            print(f"B={B:5d} {name:50s} {t * 1e3:9.2f} ms {t / t_loop:7.2f}")
        print(f"        naive vmap / jgranular vmap = {t_naive / t_jg:.0f}× (nested loop), "
              f"{t_naive1 / t_jg:.0f}× (single loop)")
    rows += step_data_rows(args.quick)
    info["load_avg_1min_at_end"] = os.getloadavg()[0]
    path = write_results("projection", args.quick, {"machine": info, "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
