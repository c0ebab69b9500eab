"""Fitting (α, t*) to noisy positions: the issue's target case, every method.

Two equal blocks, N = 200, dt = 0.01, positions of all particles at 30 times in [0.1, 3],
σ = 1e-3; start (α, t*) = (0.3, 0.7), truth (0.5, 1.0). For each method: estimates, errors,
|estimate − truth| / stderr, iterations, wall time with the compilation separated from the
run (the first call compiles and runs; identical later calls only run: best of 3). Then the
cost of one loss + gradient (reverse mode) and one loss + Jacobian (forward mode) relative to
one forward simulation, multi-start sequential vs vmap, the basin of attraction of single
starts on a grid, and the model error of an off-grid t*.

    python benchmarks/bench_fit.py [--quick]

writes benchmarks/results/fit.json (fit_quick.json with --quick). The machine is shared:
the load average is recorded with the numbers.

    python benchmarks/bench_fit.py --general [--quick]

the general fit (``jg.fit_model``) instead, into fit_general.json: a harmonic trap's (k, c)
from 6 density histograms (100 bins) of a run with 10x the particles and dt/10, fitted at
dt = 0.01 (errors, wall time with and without compilation); a FunctionForce with 10
parameters (Legendre coefficients) from positions: the cost of one loss + Jacobian
(``jax.jacfwd``, 10 tangents) against one forward simulation, the wall time of the whole
fit, first call (compile + run) and a repeated call, the first calls of fit_model's
Levenberg–Marquardt and of ``jaxopt.LevenbergMarquardt`` interleaved (a new model function
each time: each compiles afresh) with the number of programs compiled, and the first call
split into tracing, lowering and compiling, against compiling one residuals + Jacobian
program alone; and the lubrication ε (``jg.Lubrication``) from three particles falling
onto a floor (the case of ``tests/test_fit_model.py``).
"""

import argparse
import logging
import os
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import describe, machine_info, wall_times, write_results  # noqa: E402

import jgranular as jg  # noqa: E402

TRUTH = {"alpha": 0.5, "t_star": 1.0}
START = (0.3, 0.7)
SIGMA = 1e-3


def _first_and_best(fn, repeats):
    """(output, seconds of the first call (compile + run), best of ``repeats`` later calls).

    Best, not median: the machine is shared, and other jobs only ever add time."""
    (first,), out = wall_times(fn, 1)
    return out, first, min(wall_times(fn, repeats)[0])


def _summary(res, truth):
    row = {"n_iter": res.n_iter, "converged": res.converged, "loss": float(res.loss)}
    for name, true in truth.items():
        est, se = float(getattr(res.force, name)), float(getattr(res.stderr, name))
        row[name] = {"estimate": est, "stderr": se, "error_pct": 100 * (est - true) / true,
                     "z": abs(est - true) / se}
    return row


def bench_methods(scene, t_obs, X_obs, methods, repeats):
    rows = {}
    for method in methods:
        def run(method=method):
            return jg.fit(scene, jg.SwitchingForce(*START), t_obs, X_obs, method=method)

        res, first, best = _first_and_best(run, repeats)
        rows[method] = {**_summary(res, TRUTH), "compile_s": first - best, "run_s": best,
                        "first_call_s": first}
    return rows


def bench_costs(scene, t_obs, X_obs, repeats):
    """Seconds of one simulation, loss + gradient (reverse), loss + Jacobian (forward)."""
    t_final = float(t_obs[-1])

    def positions(p):
        force = jg.SwitchingForce(p[0], p[1])
        return jg.simulate(scene, force, t_final, 0.01, save_at=t_obs, outputs=("X",)).X[1:]

    def loss(p):
        return jnp.mean(jnp.square(positions(p) - X_obs))

    def residuals(p):
        r = (positions(p) - X_obs).ravel()
        return r, r

    p = jnp.array(START)
    fns = {
        "simulation": jax.jit(positions),
        "loss+gradient (reverse)": jax.jit(jax.value_and_grad(loss)),
        "loss+Jacobian (forward)": jax.jit(jax.jacfwd(residuals, has_aux=True)),
    }
    secs = {k: _first_and_best(lambda f=f: f(p), repeats)[2] for k, f in fns.items()}
    return {k: {"s": v, "relative": v / secs["simulation"]} for k, v in secs.items()}


def bench_multistart(scene, t_obs, X_obs, n_starts, repeats):
    out = {}
    for label, batch in (("sequential (start_batch=1)", 1), ("vmap (start_batch=None)", None)):
        def run(batch=batch):
            return jg.fit(scene, jg.SwitchingForce(*START), t_obs, X_obs,
                          method="levenberg-marquardt", n_starts=n_starts, start_batch=batch)

        res, first, best = _first_and_best(run, repeats)
        out[label] = {"n_starts": n_starts, "compile_s": first - best, "run_s": best,
                      "alpha": float(res.force.alpha), "t_star": float(res.force.t_star)}
    return out


def bench_basin(scene, t_obs, X_obs, methods, alphas=(0.1, 0.2, 0.3, 0.7, 1.0, 2.0),
                t_stars=(0.3, 0.5, 0.7, 1.5, 2.5)):
    """Fraction of single starts on a grid that reach the estimate (|Δα| < 1%, |Δt*| < 1%).

    Starts with t* ≥ 1.5 put the release 2t* after the last observation (t = 3): the loss is
    flat in t* there and every method stops where it started."""
    out = {}
    for method in methods:
        ok = []
        for a in alphas:
            for s in t_stars:
                res = jg.fit(scene, jg.SwitchingForce(a, s), t_obs, X_obs, method=method)
                ok.append(bool(abs(float(res.force.alpha) - TRUTH["alpha"]) < 0.005
                               and abs(float(res.force.t_star) - TRUTH["t_star"]) < 0.01))
        ok = np.array(ok).reshape(len(alphas), len(t_stars))
        out[method] = {"success": int(ok.sum()), "starts": ok.size,
                       "success_with_2t*<3": int(ok[:, np.array(t_stars) < 1.5].sum()),
                       "starts_with_2t*<3": int(ok[:, np.array(t_stars) < 1.5].size)}
    return out


def bench_model_error(scene, t_obs, noise, t_star):
    """Fit the same noise added to the exact solution and to the simulation (both at the
    truth α = 0.5, t* = ``t_star``): the difference of the estimates is the bias that the
    scheme's model error (the step straddling 2t*) puts into the fit, in standard errors."""
    force = jg.SwitchingForce(TRUTH["alpha"], t_star)
    exact = np.asarray(jg.exact.two_blocks(scene, force, t_obs).X)
    sim = np.asarray(jg.simulate(scene, force, float(t_obs[-1]), 0.01, save_at=t_obs,
                                 outputs=("X",)).X[1:])
    fits = {k: jg.fit(scene, jg.SwitchingForce(*START), t_obs, X + noise,
                      method="levenberg-marquardt") for k, X in (("exact", exact), ("sim", sim))}
    bias = {}
    for name in TRUTH:
        a, b = (float(getattr(fits[k].force, name)) for k in ("exact", "sim"))
        se = float(getattr(fits["sim"].stderr, name))
        bias[name] = {"bias": a - b, "over_stderr": (a - b) / se}
    return {"true_t_star": t_star, "max_position_error": float(np.max(np.abs(sim - exact))),
            "bias": bias}


def _table(methods, costs, multistart, basin, model):
    lines = [f"{'method':21s} {'alpha':>9s} {'err%':>7s} {'|z|':>5s} {'t_star':>9s} {'err%':>7s} "
             f"{'|z|':>5s} {'iters':>5s} {'conv':>5s} {'compile s':>9s} {'run s':>7s}"]
    for m, r in methods.items():
        a, t = r["alpha"], r["t_star"]
        lines.append(
            f"{m:21s} {a['estimate']:9.6f} {a['error_pct']:7.3f} {a['z']:5.2f} "
            f"{t['estimate']:9.6f} {t['error_pct']:7.3f} {t['z']:5.2f} {r['n_iter']:5d} "
            f"{str(r['converged']):>5s} {r['compile_s']:9.2f} {r['run_s']:7.3f}")
    lines.append("")
    for k, v in costs.items():
        lines.append(f"{k:26s} {1e3 * v['s']:8.2f} ms  ({v['relative']:.2f}x a simulation)")
    lines.append("")
    for k, v in multistart.items():
        lines.append(f"LM, {v['n_starts']} starts, {k:27s} compile {v['compile_s']:6.2f} s, "
                     f"run {v['run_s']:6.3f} s")
    lines.append("")
    for k, v in basin.items():
        lines.append(f"{k:21s} reaches the estimate from {v['success']}/{v['starts']} grid "
                     f"starts ({v['success_with_2t*<3']}/{v['starts_with_2t*<3']} with 2t* < 3)")
    lines.append("")
    for v in model:
        a, t = v["bias"]["alpha"], v["bias"]["t_star"]
        lines.append(
            f"model error, true t* = {v['true_t_star']}: max |X_sim - X_exact| = "
            f"{v['max_position_error']:.1e}; fit bias alpha {a['bias']:+.1e} "
            f"({a['over_stderr']:+.3f} se), t* {t['bias']:+.1e} ({t['over_stderr']:+.3f} se)")
    return "\n".join(lines)


def _trap(t, x, p):
    return -p["k"] * (x - p["c"])


def _legendre(t, x, a):
    p0, p1 = jnp.ones_like(x), x
    f = a[0] * p0 + a[1] * p1
    for k in range(1, a.shape[0] - 1):
        p0, p1 = p1, ((2 * k + 1) * x * p1 - k * p0) / (k + 1)
        f = f + a[k + 1] * p1
    return f


def bench_trap_density(n, repeats):
    truth = {"k": 1.5, "c": 0.3}
    T = np.linspace(0.15, 0.9, 6)
    edges = np.linspace(-1.5, 1.5, 101)
    fine = jg.from_density(lambda x: 0.4 + 0 * x, (-1.0, 1.0), 10 * n)
    m = np.asarray(fine.m).reshape(n, 10)
    scene = jg.Scene(m.sum(1), (np.asarray(fine.X0).reshape(n, 10) * m).sum(1) / m.sum(1),
                     np.zeros(n))
    X = np.asarray(jg.simulate(fine, jg.FunctionForce(_trap, truth), T[-1], 1e-3, save_at=T,
                               outputs="X").X[1:])
    rho = np.stack([np.histogram(x, edges, weights=np.asarray(fine.m))[0] / np.diff(edges)
                    for x in X])
    obs = jg.Density(edges, rho, sigma=SIGMA)

    def model(p):
        return scene, jg.FunctionForce(_trap, p)

    def run():
        return jg.fit_model(model, {"k": 1.0, "c": 0.0}, T, obs, dt=0.01,
                            positive={"k": True, "c": False}, method="levenberg-marquardt")

    res, first, best = _first_and_best(run, repeats)
    k, c = float(res.params["k"]), float(res.params["c"])
    return {"n_model": n, "n_data": 10 * n, "dt_fit": 0.01, "dt_data": 1e-3, "bins": 100,
            "empty_bins_per_frame": (rho == 0).sum(axis=1).tolist(), "k": k, "c": c,
            "k_error_pct": 100 * (k - 1.5) / 1.5, "c_error": c - 0.3,
            "stderr": {kk: float(v) for kk, v in res.stderr.items()}, "n_iter": res.n_iter,
            "converged": res.converged, "first_call_s": first, "run_s": best}


class _CompileCount(logging.Handler):
    """Counts XLA compilations (``jax_log_compiles`` records) while active."""

    def __init__(self):
        super().__init__()
        self.names = []

    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Finished XLA compilation of "):
            self.names.append(msg.split(" of ", 1)[1].split(" in ")[0])

    def __enter__(self):
        jax.config.update("jax_log_compiles", True)
        self._level = logging.getLogger("jax").level
        logging.getLogger("jax").addHandler(self)
        logging.getLogger("jax").setLevel(logging.WARNING)
        return self

    def __exit__(self, *exc):
        logging.getLogger("jax").removeHandler(self)
        logging.getLogger("jax").setLevel(self._level)
        jax.config.update("jax_log_compiles", False)


def _jaxopt_lm():
    """jaxopt's own Levenberg–Marquardt as a method object: the fit's LM before it was
    rewritten (same algorithm, three simulations per iteration in the program)."""
    return partial(jg._fit._import_jaxopt().LevenbergMarquardt, materialize_jac=True,
                   solver="cholesky")


def _first_calls(make_model, params0, t, obs, methods, rounds, **kw):
    """First (compile + run) and repeated calls of fit_model for each method, interleaved
    ``rounds`` times; each round builds a new model function, so each first call compiles
    afresh (the cache is per function object). Returns {label: row} and the per-round
    ratios of the first calls to the first method's."""
    rows = {label: {"first_call_s": [], "repeat_s": [], "programs": None}
            for label in methods}
    for _ in range(rounds):
        for label, method in methods.items():
            model = make_model()
            with _CompileCount() as cc:
                t0 = time.perf_counter()
                res = jg.fit_model(model, params0, t, obs, method=method, **kw)
                t1 = time.perf_counter()
            jg.fit_model(model, params0, t, obs, method=method, **kw)
            t2 = time.perf_counter()
            rows[label]["first_call_s"].append(t1 - t0)
            rows[label]["repeat_s"].append(t2 - t1)
            rows[label]["programs"] = cc.names
            rows[label]["n_iter"], rows[label]["converged"] = res.n_iter, res.converged
            rows[label]["estimate"] = np.asarray(jax.tree.leaves(res.params)[0]).tolist()
    first = list(methods)[0]
    for row in rows.values():
        row["ratio_to_" + first] = [a / b for a, b in zip(row["first_call_s"],
                                                          rows[first]["first_call_s"])]
        row["median_ratio_to_" + first] = float(np.median(row["ratio_to_" + first]))
    return rows


def _compile_breakdown(make_model, params0, t, obs, jac_fun):
    """Seconds of tracing, lowering and compiling the fit's program (fit_model's default
    LM), and of compiling one residuals + Jacobian program alone (``jac_fun``, the floor)."""
    from jgranular import _fit

    model = make_model()
    prob = _fit._prepare(model, params0, t, obs, 0.01, "adhesion", "exact", None)
    th = jnp.asarray(prob.theta0[None], prob.dtype)
    out = {}
    t0 = time.perf_counter()
    traced = _fit._fit_starts.trace(th, prob.model, prob.observations, prob.memory,
                                    spec=prob.spec, method="levenberg-marquardt", maxiter=50,
                                    xtol=1e-8, start_batch=1)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    out["fit_program"] = {"trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2,
                          "stablehlo_chars": len(lowered.as_text())}
    t0 = time.perf_counter()
    lowered = jax.jit(jac_fun).trace(th[0]).lower()
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    out["residuals_and_jacobian_alone"] = {"trace_lower_s": t1 - t0, "compile_s": t2 - t1,
                                           "stablehlo_chars": len(lowered.as_text())}
    return out


def bench_ten_parameters(n, repeats, rounds):
    truth = 0.05 * np.array([1.0, -2.0, 0.5, 1.0, -0.5, 0.3, -0.2, 0.2, 0.1, -0.1])
    scene = jg.from_density(lambda x: 0.2 + 0 * x, (-1.0, 1.0), n)
    t = np.linspace(0.2, 2.0, 10)

    def make_model():
        def model(a):
            return scene, jg.FunctionForce(_legendre, a)
        return model

    model = make_model()
    X = np.asarray(jg.simulate(*model(jnp.asarray(truth)), 2.0, 1e-3, save_at=t,
                               outputs="X").X[1:])
    X = X + SIGMA * np.random.default_rng(3).standard_normal(X.shape)
    obs = jg.Positions(X, sigma=SIGMA)

    def positions(a):
        return jg.simulate(*model(a), 2.0, 0.01, save_at=t, outputs="X").X[1:]

    def residuals(a):
        r = (positions(a) - X).ravel() / SIGMA
        return r, r

    a0 = jnp.zeros(10)
    fns = {"simulation": jax.jit(positions),
           "loss+Jacobian (jacfwd, 10 tangents)": jax.jit(jax.jacfwd(residuals, has_aux=True))}
    secs = {k: _first_and_best(lambda f=f: f(a0), repeats)[2] for k, f in fns.items()}
    costs = {k: {"s": v, "relative": v / secs["simulation"]} for k, v in secs.items()}

    def run():
        return jg.fit_model(model, jnp.zeros(10), t, obs, method="levenberg-marquardt")

    res, first, best = _first_and_best(run, max(1, repeats // 3))
    z = np.abs(np.asarray(res.params) - truth) / np.asarray(res.stderr)
    methods = {"levenberg-marquardt": "levenberg-marquardt",
               "jaxopt.LevenbergMarquardt": _jaxopt_lm()}
    first_calls = _first_calls(make_model, jnp.zeros(10), t, obs, methods, rounds)
    breakdown = _compile_breakdown(make_model, jnp.zeros(10), t, obs,
                                   jax.jacfwd(lambda a: residuals(a)[0]))
    return {"n": n, "n_params": 10, "costs": costs, "max_z": float(z.max()),
            "n_iter": res.n_iter, "converged": res.converged, "first_call_s": first,
            "run_s": best, "first_calls_interleaved": first_calls,
            "compile_breakdown": breakdown}


def bench_lubrication_eps(repeats):
    """ε of jg.Lubrication from three particles falling onto a floor: the case of
    tests/test_fit_model.py::test_lubrication_eps_from_gaps_to_a_wall (data at dt 1e-3,
    σ = 1e-3, fit at dt 0.01), plus the fit to the noise-free data (the model error)."""
    eps, m, g = 0.01, 0.1, 0.1
    X0 = 0.5 * m + 0.2 + np.arange(3) * (m + 0.1)
    scene = jg.Scene(np.full(3, m), X0, np.zeros(3), walls=(0.0, None))
    t = np.linspace(0.25, 2.5, 12)

    def model(p):
        return scene, jg.gravity(g), jg.Lubrication(p["eps"])

    fine = np.asarray(jg.simulate(scene, jg.gravity(g), 2.5, 1e-3, save_at=t,
                                  memory=jg.Lubrication(eps), outputs="X").X[1:])
    X = fine + SIGMA * np.random.default_rng(0).standard_normal(fine.shape)
    kw = dict(dt=0.01, positive={"eps": True}, method="levenberg-marquardt")

    def run(data=X):
        return jg.fit_model(model, {"eps": 0.5 * eps}, t, jg.Positions(data, sigma=SIGMA),
                            **kw)

    res, first, best = _first_and_best(run, repeats)
    clean = run(fine)
    est, se = float(res.params["eps"]), float(res.stderr["eps"])
    return {"n": 3, "eps_true": eps, "eps_over_m": eps / m, "g": g, "times": t.tolist(),
            "floor_gap": [float(fine[0, 0] - 0.5 * m), float(fine[-1, 0] - 0.5 * m)],
            "estimate": est, "stderr": se, "error_pct": 100 * (est - eps) / eps,
            "z": (est - eps) / se,
            "noise_free_error_pct": 100 * (float(clean.params["eps"]) - eps) / eps,
            "n_iter": res.n_iter, "converged": res.converged, "first_call_s": first,
            "run_s": best}


def main_general(quick):
    info = machine_info()
    trap = bench_trap_density(100 if quick else 200, 2 if quick else 3)
    ten = bench_ten_parameters(30 if quick else 60, 3 if quick else 10, 1 if quick else 5)
    lub = bench_lubrication_eps(2 if quick else 3)
    print(f"fit_model, {describe(info)}")
    print(f"trap from densities (N = {trap['n_model']}, data N = {trap['n_data']} at dt 1e-3, "
          f"fit dt 0.01): k {trap['k']:.5f} ({trap['k_error_pct']:+.3f} %), c {trap['c']:.5f} "
          f"({trap['c_error']:+.1e}), {trap['n_iter']} iterations, first call "
          f"{trap['first_call_s']:.1f} s, repeated {trap['run_s']:.2f} s")
    for k, v in ten["costs"].items():
        print(f"10-parameter FunctionForce, N = {ten['n']}: {k:38s} {1e3 * v['s']:8.2f} ms "
              f"({v['relative']:.2f}x a simulation)")
    print(f"10-parameter fit: {ten['n_iter']} iterations, converged {ten['converged']}, max "
          f"|z| {ten['max_z']:.2f}, first call {ten['first_call_s']:.1f} s (target < 30 s), "
          f"repeated {ten['run_s']:.2f} s")
    for label, row in ten["first_calls_interleaved"].items():
        ratios = row["ratio_to_levenberg-marquardt"]
        print(f"  first calls, {label:26s} " + " ".join(f"{x:5.2f}" for x in
              row["first_call_s"]) + f" s (x{min(ratios):.2f}..{max(ratios):.2f}, median "
              f"x{np.median(ratios):.2f} of ours), "
              f"repeated {min(row['repeat_s']):.3f} s, {len(row['programs'])} programs "
              f"compiled, {row['n_iter']} iterations")
    b = ten["compile_breakdown"]
    print(f"  fit program: trace {b['fit_program']['trace_s']:.2f} s, lower "
          f"{b['fit_program']['lower_s']:.2f} s, compile {b['fit_program']['compile_s']:.2f} s "
          f"({b['fit_program']['stablehlo_chars']} chars of StableHLO); residuals+Jacobian "
          f"alone: compile {b['residuals_and_jacobian_alone']['compile_s']:.2f} s "
          f"({b['residuals_and_jacobian_alone']['stablehlo_chars']} chars)")
    print(f"lubrication eps (3 particles onto a floor, eps/m = {lub['eps_over_m']:g}, floor gap "
          f"{lub['floor_gap'][0]:.2f} -> {lub['floor_gap'][1]:.1e}): eps {lub['estimate']:.6f} "
          f"({lub['error_pct']:+.2f} %, {lub['z']:+.2f} stderr; noise-free "
          f"{lub['noise_free_error_pct']:+.2f} %), {lub['n_iter']} iterations, first call "
          f"{lub['first_call_s']:.1f} s, repeated {lub['run_s']:.2f} s")
    result = {"trap_density": trap, "ten_parameters": ten, "lubrication_eps": lub,
              "machine": info | {"load_avg_1min_at_end": os.getloadavg()[0]}}
    print(f"wrote {write_results('fit_general', quick, result)}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 50, LM and GN only")
    parser.add_argument("--general", action="store_true",
                        help="the general fit (fit_model) cases instead, into fit_general.json")
    args = parser.parse_args(argv)
    if args.general:
        return main_general(args.quick)
    n = 50 if args.quick else 200
    methods = (("levenberg-marquardt", "gauss-newton") if args.quick else jg.inverse.METHODS)

    info = machine_info()
    scene = jg.two_blocks(n)
    t_obs = np.linspace(0.1, 3.0, 30)
    X = np.asarray(jg.simulate(scene, jg.SwitchingForce(*TRUTH.values()), 3.0, 0.01,
                               save_at=t_obs, outputs=("X",)).X[1:])
    noise = SIGMA * np.random.default_rng(0).standard_normal(X.shape)
    X_obs = X + noise

    repeats = 2 if args.quick else 3
    rows = bench_methods(scene, t_obs, X_obs, methods, repeats)
    costs = bench_costs(scene, t_obs, X_obs, repeats=5 if args.quick else 30)
    multistart = bench_multistart(scene, t_obs, X_obs, n_starts=4, repeats=1)
    basin = {} if args.quick else bench_basin(scene, t_obs, X_obs, methods[:3])
    model = [bench_model_error(scene, t_obs, noise, t_star) for t_star in (1.0, 1.0037)]

    print(f"fit: two equal blocks, N = {n}, dt = 0.01, 30 times in [0.1, 3], sigma = {SIGMA}, "
          f"start {START}, truth {tuple(TRUTH.values())}")
    print(_table(rows, costs, multistart, basin, model))
    result = {
        "case": {"n": n, "dt": 0.01, "t_obs": t_obs.tolist(), "sigma": SIGMA, "start": START,
                 "truth": TRUTH, "noise_seed": 0},
        "methods": rows, "costs": costs, "multistart": multistart, "basin": basin,
        "model_error": model,
        "machine": info | {"load_avg_1min_at_end": os.getloadavg()[0]},
    }
    out = write_results("fit", args.quick, result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
