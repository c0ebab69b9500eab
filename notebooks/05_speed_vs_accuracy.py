# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 05 · Speed versus accuracy: choosing dt, N, quadrature and dtype
#
# Every knob of `jg.simulate` trades time for accuracy somewhere. On the two equal blocks,
# where `jg.exact.two_blocks` gives the answer to compare with, we time runs over
#
# * the time step **dt** (here as the number of steps K to t = 3),
# * the **quadrature** of the force, `"exact"` or the paper's `"left"`,
# * the **dtype**, float64 or float32,
# * the **memory model**, `"adhesion"` or `"lagrangian"`,
# * the number of particles **N**,
#
# and plot error against wall time. The points nobody can beat — faster *and* more accurate
# than every other — form the Pareto front: pick your accuracy, read off the cheapest setting.
#
# **Where the numbers come from.** If the benchmark suite has written
# `benchmarks/results/speed_accuracy.json` (measured on a quiet machine; schema below), this
# notebook plots that file. Otherwise it measures a small sweep itself, here and now — on a
# shared 2-core CPU, so expect timing noise of tens of percent. Set
# `JGRANULAR_SPEED_SOURCE=measure` to measure even when the file exists.

# %%
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jgranular as jg

# Float64 must be available to compare float64 with float32; each scene below picks its dtype
# explicitly (the library follows the dtype of its input and never sets this flag).
jax.config.update("jax_enable_x64", True)

SCALE = os.environ.get("JGRANULAR_NOTEBOOK_SCALE", "default")  # "small": CI-sized runs
if SCALE not in ("default", "small"):
    raise ValueError(f"JGRANULAR_NOTEBOOK_SCALE must be 'default' or 'small', got {SCALE!r}")
SMALL = SCALE == "small"
SOURCE = os.environ.get("JGRANULAR_SPEED_SOURCE", "auto")  # auto | measure | file
if SOURCE not in ("auto", "measure", "file"):
    raise ValueError(f"JGRANULAR_SPEED_SOURCE must be auto, measure or file, got {SOURCE!r}")
STEPS = (10, 160) if SMALL else (10, 40, 160, 640, 2560)  # K steps to t = 3 (none divisible by 3)
N_BASE = 200 if SMALL else 400
N_SWEEP = (100, 800) if SMALL else (100, 1600, 6400)
REPEATS = 3 if SMALL else 5
RESULTS = Path("..") / "benchmarks" / "results" / "speed_accuracy.json"
print(f"scale = {SCALE}, source = {SOURCE}; K = {STEPS}, N = {N_BASE} and {N_SWEEP}")

# %% [markdown]
# ## The records
#
# One record per run; the benchmark file is assumed to hold the same:
#
# ```json
# {"schema": "jgranular/speed_accuracy/1",          // optional
#  "machine": "2-core CPU, ...",                     // optional, shown in the title
#  "records": [                                      // or the file is this list itself
#    {"scene": "two_blocks",        // optional, default "two_blocks"
#     "n": 400, "dt": 0.01875,      // particles, largest step (the run takes ceil(3/dt) steps)
#     "quadrature": "exact",        // "exact" | "left" | "midpoint"
#     "dtype": "float64",           // "float64" | "float32"
#     "memory": "adhesion",         // "adhesion" | "lagrangian"
#     "wall_s": 0.0077,             // warm run (compiled), seconds: best of several
#     "error": 9.8e-06,             // max |X − X_exact| at t = 3
#     "compile_s": 2.3,             // optional: first call
#     "save_at": [3.0]}             // optional: save times (landing on 2t* matters, below)
#  ]}
# ```
#
# Anything else in a record is ignored; a record missing a required key stops the notebook
# with a message naming it.

# %%
REQUIRED = ("n", "dt", "quadrature", "dtype", "memory", "wall_s", "error")


def load_records(path):
    raw = json.loads(Path(path).read_text())
    records = raw if isinstance(raw, list) else raw.get("records", raw.get("rows"))
    if not isinstance(records, list) or not records:
        raise ValueError(f"{path}: expected a list of records (or {{'records': [...]}})")
    for k, r in enumerate(records):
        # benchmarks/bench_speed_accuracy.py writes {"rows": [...]} with "err_X" and names the
        # equal two-block scene "equal_blocks"
        if "error" not in r and "err_X" in r:
            r["error"] = r["err_X"]
        if r.get("scene") == "equal_blocks":
            r["scene"] = "two_blocks"
        missing = [key for key in REQUIRED if key not in r]
        if missing:
            raise ValueError(f"{path}: record {k} lacks {missing}: {r}")
        r.setdefault("scene", "two_blocks")
        r.setdefault("save_at", [3.0])
    machine = raw.get("machine", "") if isinstance(raw, dict) else ""
    return [r for r in records if r["scene"] == "two_blocks"], machine


ALPHA, T_STAR, T_FINAL = 0.5, 1.0, 3.0
force = jg.SwitchingForce(ALPHA, T_STAR)


def measure(n, steps, quadrature, dtype, memory, save_at=(T_FINAL,)):
    """Time a warm run (best of REPEATS) and its error at t = 3 against jg.exact."""
    scene = jg.two_blocks(n, dtype=dtype)
    dt = T_FINAL / steps

    def run():
        traj = jg.simulate(scene, force, T_FINAL, dt, save_at=list(save_at), outputs="X",
                           quadrature=quadrature, memory=memory)
        return traj.X.block_until_ready()

    start = time.perf_counter()
    run()
    compile_s = time.perf_counter() - start
    walls = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        X = run()
        walls.append(time.perf_counter() - start)
    exact = jg.exact.two_blocks(scene, force, [T_FINAL], memory=memory).X[-1]
    error = float(np.max(np.abs(np.asarray(X[-1], np.float64) - exact)))
    return {"scene": "two_blocks", "n": n, "dt": dt, "steps": steps, "quadrature": quadrature,
            "dtype": jnp.dtype(dtype).name, "memory": memory, "wall_s": min(walls),
            "error": error, "compile_s": compile_s, "save_at": list(save_at)}


use_file = SOURCE == "file" or (SOURCE == "auto" and RESULTS.exists())
if use_file:
    records, machine = load_records(RESULTS)
    source_note = f"from {RESULTS.name}" + (f" ({machine})" if machine else "")
    print(f"{len(records)} two-block records loaded from {RESULTS}")
else:
    source_note = f"measured in this notebook ({os.cpu_count()} CPU cores, shared)"
    records = []
    start = time.perf_counter()
    plan = [(N_BASE, k, q, jnp.float64, "adhesion") for k in STEPS for q in ("exact", "left")]
    plan += [(N_BASE, k, "exact", jnp.float32, "adhesion") for k in STEPS]
    plan += [(N_BASE, k, "exact", jnp.float64, "lagrangian") for k in STEPS]
    plan += [(n, 160, "exact", jnp.float64, "adhesion") for n in N_SWEEP]  # N at K = 160
    for args in plan:
        records.append(measure(*args))
    # the same adhesion runs, but with 2t* among the save times, so a step ends on it
    records += [measure(N_BASE, k, "exact", jnp.float64, "adhesion", save_at=(2 * T_STAR, T_FINAL))
                for k in STEPS]
    print(f"{len(records)} runs measured in {time.perf_counter() - start:.0f} s "
          f"(mostly compilation: {sum(r['compile_s'] for r in records):.0f} s)")

print(f"{'n':>5s} {'steps':>6s} {'quad':>6s} {'dtype':>8s} {'memory':>10s} {'2t* on grid':>11s} "
      f"{'wall [ms]':>9s} {'error':>9s}")
for r in records:
    on_grid = any(abs(s - 2 * T_STAR) < 1e-12 for s in r["save_at"])
    steps = r.get("steps", int(np.ceil(T_FINAL / r["dt"] - 1e-9)))
    print(f"{r['n']:5d} {steps:6d} {r['quadrature']:>6s} {r['dtype']:>8s} {r['memory']:>10s} "
          f"{'yes' if on_grid else 'no':>11s} {1e3 * r['wall_s']:9.2f} {r['error']:9.2e}")

# %% [markdown]
# ## The Pareto plot
#
# Each line is one setting swept over dt (larger markers: smaller dt). Errors below 1e-15 are
# drawn at 1e-15 (round-off, float64's floor). The grey staircase is the Pareto front: for
# every error level, the fastest run that reaches it.

# %%
FLOOR = 1e-15


def family(r):
    on_grid = any(abs(s - 2 * T_STAR) < 1e-12 for s in r["save_at"])
    name = f"{r['quadrature']}, {r['memory']}, {r['dtype']}"
    return name + (", 2t* on grid" if on_grid else "")


def pareto(points):
    """Indices of the non-dominated (wall, error) points, sorted by wall time."""
    order = np.argsort([p[0] for p in points])
    front, best = [], np.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


styles = {"exact, adhesion, float64": ("C0", "o"), "left, adhesion, float64": ("C3", "s"),
          "exact, adhesion, float32": ("C2", "D"), "exact, lagrangian, float64": ("C1", "^"),
          "exact, adhesion, float64, 2t* on grid": ("C4", "v")}
n_plot = N_BASE if any(r["n"] == N_BASE for r in records) else max(
    {r["n"] for r in records}, key=lambda n: sum(r["n"] == n for r in records))
base = [r for r in records if r["n"] == n_plot]
fig, ax = plt.subplots(figsize=(10, 6), constrained_layout=True)
for k, name in enumerate(dict.fromkeys(family(r) for r in base)):
    rs = sorted((r for r in base if family(r) == name), key=lambda r: -r["dt"])
    color, marker = styles.get(name, (f"C{5 + k % 5}", "o"))
    walls = [r["wall_s"] for r in rs]
    errs = [max(r["error"], FLOOR) for r in rs]
    ax.plot(walls, errs, "-", color=color, lw=1, alpha=0.6)
    ax.scatter(walls, errs, s=[20 + 12 * j for j in range(len(rs))], color=color, marker=marker,
               label=name, zorder=3)
pts = [(r["wall_s"], max(r["error"], FLOOR)) for r in base]
front = [pts[i] for i in pareto(pts)]
fx = [p[0] for p in front] + [max(p[0] for p in pts) * 1.5]
fy = [p[1] for p in front] + [front[-1][1]]
ax.step(fx, fy, where="post", color="0.3", lw=3, alpha=0.25, label="Pareto front", zorder=1)
ax.set(xscale="log", yscale="log", xlabel="wall time of one run, warm [s]",
       ylabel="max |X − X_exact| at t = 3",
       title=f"Two blocks, N = {n_plot}: error vs wall time ({source_note})")
ax.legend(fontsize=8, loc="upper right")
ax.grid(alpha=0.3, which="both")
plt.show()

# %% [markdown]
# ## N costs time and buys no accuracy *here*
#
# The equal blocks move rigidly, so their particle positions are exact whatever N; the error
# is set by dt and the quadrature alone, while the cost of a step grows with N (the projection
# is O(N)) once N is large enough to outweigh the fixed cost of a step (a few µs). N is the
# knob for *spatial* resolution, which this scene does not need: in notebook 02 the positions
# converge like N⁻², and γ and the congested-zone edge like N⁻¹.

# %%
# the dt at which the most particle numbers were run (exact, adhesion, float64)
candidates = [r for r in records if family(r) == "exact, adhesion, float64"]
dts = {r["dt"] for r in candidates}
dt_n = max(dts, key=lambda d: len({r["n"] for r in candidates if r["dt"] == d})) if dts else None
by_n = sorted((r for r in candidates if r["dt"] == dt_n), key=lambda r: r["n"])
if len(by_n) >= 2:
    ns = np.array([r["n"] for r in by_n], float)
    walls = np.array([r["wall_s"] for r in by_n])
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), constrained_layout=True)
    axes[0].loglog(ns, walls, "o-", lw=2)
    slope = np.polyfit(np.log(ns), np.log(walls), 1)[0]
    axes[0].set(xlabel="N", ylabel="wall time [s]",
                title=f"cost vs N at dt = {by_n[0]['dt']:.3g} (fitted slope {slope:.2f})")
    errs = np.array([max(r["error"], FLOOR) for r in by_n])
    axes[1].semilogx(ns, errs, "o-", lw=2, color="C1")
    axes[1].set(yscale="log", xlabel="N", ylabel="max |X − X_exact|",
                ylim=(errs.min() / 1e3, errs.max() * 1e3), title="error vs N: flat (rigid blocks)")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
    plt.show()
else:
    print("no N sweep among the records")

# %% [markdown]
# ## How to choose
#
# **Quadrature: `"exact"`, always, for piecewise-constant forces.** It costs the same per step
# as `"left"` and is orders of magnitude more accurate: it integrates the force exactly over
# the step, splitting the step at t*, so the only time-stepping error left is where a contact
# or a release falls inside a step. `"left"` is first order (error ∝ dt) — it is in the
# package to reproduce the paper, and its derivative in t* is 0 (notebook 03). For smooth
# forces (`jg.FunctionForce`), `"exact"` means the second-order midpoint rule.
#
# **dt: as large as the events allow.** With `"exact"`, `memory="lagrangian"` is exact to
# round-off on this scene for every dt. `memory="adhesion"` has one error source: the blocks
# separate at 2t*, and when 2t* falls inside a step, the scheme lets them go at the end of
# it; the error shrinks like dt². Put the event on the grid — `save_at` is landed on exactly,
# so `save_at=[2 * t_star, ...]` does it — and the error is round-off at the coarsest dt.
# In general: put known switching times into `save_at`, then choose dt for the contacts you
# cannot predict.
#
# **dtype: float32 when 1e-5 is enough.** float32 stalls at about 1e-5 on positions of order
# 1 (round-off accumulated over the steps). It halves memory, but on a CPU it is seldom
# much faster: the projection is a scalar loop, and float32 adds an accurate re-summation of each
# pool's mean (measured 1.09–1.40× the float64 time at the sizes of this sweep, median per
# scene, moving between runs, and 0.89–1.08× at scale: `benchmarks/results/speed_accuracy.md`,
# `simulation.md`).
# float64 needs `jax.config.update("jax_enable_x64", True)` in your program — the library
# follows the dtype of the scene you give it.
#
# **memory: not an accuracy knob.** The two models are different physics (notebook 01);
# choose by what you model. Their cost per step is about the same.
#
# **N: for spatial resolution only** — the cost per step grows linearly, and on scenes with
# structure smaller than a block (notebook 02) the error falls like N⁻² for positions and
# N⁻¹ for γ and free-boundary positions.
#
# Compilation is a fixed cost per shape (N, number of steps, dtype, options): a few seconds
# here, paid once, and it dominates short runs. Reuse shapes when sweeping parameters, and
# use `jax.vmap` over forces or scenes (notebooks 03, 04) rather than a Python loop of new
# shapes.
