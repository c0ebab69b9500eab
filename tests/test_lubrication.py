"""memory=jg.Lubrication(ε): against a stiff ODE solver, its ε → 0 limit (the adhesion model),
invariants, and implicit derivatives against finite differences."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jgranular as jg
from jgranular import _memory as mem

ALPHA, T_STAR, Q0 = 0.2, 1.0, 0.05  # contact at t1 = sqrt(2 q0/α) ≈ 0.71 < t*; gap ≥ 1e-10 at
# ε/m = 1e-2, where Radau copes (with α = 1, q0 = 0.125 the gap reaches 1e-44 and it fails)


def wall_run(eps, m, dt, t_final, q0=Q0):
    """One particle at a left wall (gap q0, at rest) under −α until t*, +α after: the gap
    q(t) at the grid times, through the model's step with System(lo, hi) built directly."""
    model = jg.Lubrication(eps)
    force = jg.SwitchingForce(ALPHA, T_STAR, x_switch=-10.0)  # −α at x ≥ −10 until t*
    m = jnp.asarray([m])
    sys_ = mem.System(m, jnp.zeros(1), None, jnp.asarray(-q0), jnp.asarray(jnp.inf))
    K = int(round(t_final / dt))

    @jax.jit
    def run(eps_model):
        state, _ = eps_model.init(sys_, force, jnp.zeros(1), jnp.zeros(1), ("X",))

        def step(state, t0):
            state, frame = eps_model.step(sys_, state, t0, dt, force, "exact", ("X",))
            return state, (frame[0][0] + q0, state[1][0])

        return lax_scan(step, state, jnp.arange(K) * dt)

    q, G = run(model)
    t = np.arange(1, K + 1) * dt
    return t, np.asarray(q), np.asarray(G)


def lax_scan(step, state, xs):
    return jax.lax.scan(step, state, xs)[1]


def ode_gap(eps_over_m, t_eval, q0=Q0):
    """m q̈ = m f − ε q̇/q, integrated once (m q̇ = m u_free − ε ln(q/q0)) and solved by Radau
    for y = ln q: ẏ = e^{−y} (u_free(t) − (ε/m)(y − ln q0)), split at the force's switch."""
    y0 = math.log(q0)

    def u_free(t):
        return -ALPHA * t if t <= T_STAR else ALPHA * (t - 2 * T_STAR)

    def rhs(t, y):
        return [math.exp(-y[0]) * (u_free(t) - eps_over_m * (y[0] - y0))]

    out = np.empty_like(t_eval)
    y = [y0]
    for a, b in ((0.0, T_STAR), (T_STAR, t_eval[-1])):
        sel = (t_eval > a) & (t_eval <= b)
        sol = solve_ivp(rhs, (a, b), y, method="Radau", rtol=1e-10, atol=1e-12,
                        t_eval=np.append(t_eval[sel], b) if t_eval[sel][-1] < b else t_eval[sel])
        assert sol.status == 0, sol.message
        out[sel] = np.exp(sol.y[0][: sel.sum()])
        y = [sol.y[0][-1]]
    return out


def maury_gap(t, q0=Q0):
    """ε → 0 (Maury's gluey particle, the adhesion model): contact at sqrt(2q0/α), release at
    2t*, free flight after."""
    q = np.where(t < math.sqrt(2 * q0 / ALPHA), q0 - ALPHA * t**2 / 2, 0.0)
    return np.where(t > 2 * T_STAR, ALPHA * (t - 2 * T_STAR) ** 2 / 2, q)


def test_wall_against_stiff_ode():
    t, q, _ = wall_run(1e-2, 1.0, 1e-3, 3.0)
    ref = ode_gap(1e-2, t)
    err = np.max(np.abs(q - ref))
    assert err < 5e-4, err
    # the model is not the adhesion model at this ε: the ODE and the limit are far apart
    assert np.max(np.abs(ref - maury_gap(t))) > 10 * err


def test_wall_converges_to_maury_limit():
    t, q, G = wall_run(1e-6, 1.0, 1e-3, 3.0)
    err = np.max(np.abs(q - maury_gap(t)))
    assert err < 1e-3, err
    # the carried G = ε ln(q/q0) keeps the stuck gap positive far below round-off of X
    stuck = (t > 0.8) & (t < 1.9)
    assert np.all(np.isfinite(G)) and np.max(G[stuck] / 1e-6) < -700  # q < 1e-300·q0


def test_floor_through_scene_walls():
    """The same particle on a wall of jg.Scene: the gap of Maury's limit, and the wall's G
    tends to Maury's γ = m u_free while stuck (U, Γ only to O(h))."""
    scene = jg.Scene([1.0], [0.0], [0.0], walls=(-0.5 - Q0, None))
    force = jg.SwitchingForce(ALPHA, T_STAR, x_switch=-10.0)
    traj = jg.simulate(scene, force, 3.0, 1e-3, memory=jg.Lubrication(1e-6))
    t = np.asarray(traj.t)
    q = np.asarray(traj.X)[:, 0] - 0.5 - (-0.5 - Q0)  # X − w/2 − wall
    assert np.max(np.abs(q - maury_gap(t))) < 1e-3
    stuck = (t > 0.8) & (t < 1.9)
    gamma = np.asarray(traj.U_free)[stuck, 0]
    np.testing.assert_allclose(np.asarray(traj.wall_reaction)[stuck, 0], gamma, atol=1e-3)
    assert np.max(np.abs(np.asarray(traj.U)[stuck])) < 1e-3
    t_w, q_w, _ = wall_run(1e-6, 1.0, 1e-3, 3.0)  # System built by hand: the same run,
    # up to Newton's tolerance (h is a constant there: other round-off, other stops), which
    # the positions sum over the steps (h δG/m each; 3.9e-12 apart here). The scene's
    # positions are reported inside the walls: a stuck particle's may lie past the wall by
    # that drift (5.3e-10 here)
    np.testing.assert_allclose(q[1:], np.maximum(q_w, 0.0), atol=2e-11)
    with pytest.raises(ValueError, match="wall"):
        jg.simulate(jg.Scene([1.0], [0.0], [0.0], walls=(-0.5, None)), force, 1.0, 0.1,
                    memory=jg.Lubrication(1e-3))


@pytest.mark.parametrize("eps", [1.0, 1e-3, 1e-6, 1e-9, 1e-12])
@pytest.mark.slow
def test_two_walls_box_no_crossing(eps):
    """Three particles pushed into the right wall of a box: never past it, never crossing."""
    m = jnp.full(3, 0.1)
    Xt = mem.system(jg.Scene(m, [0.0, 0.2, 0.4], jnp.zeros(3))).Xt
    S0 = jnp.asarray([0.0, 0.2, 0.4]) - Xt
    sys_ = mem.System(m, Xt, None, S0[0] - 0.05, S0[-1] + 0.05)
    force = jg.SwitchingForce(5.0, jnp.inf, x_switch=-10.0)  # −5 towards the left wall
    model = jg.Lubrication(eps)
    state, _ = model.init(sys_, force, S0, jnp.asarray([1.0, 0.0, -3.0]), ("X",))

    def step(state, t0):
        state, _ = model.step(sys_, state, t0, 0.05, force, "exact", ("X",))
        return state, state[1]

    state, G = jax.lax.scan(step, state, jnp.arange(80) * 0.05)
    G = np.asarray(G)
    assert np.all(np.isfinite(G)) and np.all(np.isfinite(np.asarray(state[0])))
    q0 = np.asarray(jnp.concatenate([S0[:1] - sys_.lo, jnp.diff(S0), sys_.hi - S0[-1:]]))
    log_q = np.log(q0) + G / eps  # the gaps, in the form that cannot underflow
    assert np.all(np.isfinite(log_q))
    if eps <= 1e-6:  # the pile rests on the left wall: gaps far below round-off
        assert np.all(log_q[-1, :3] < -50)


def _blocks(n=20, density=0.99):  # one shape: the compiled run is shared by the tests
    return jg.two_blocks(n, density=density)


def test_two_blocks_tiny_eps_is_adhesion():
    scene, force = _blocks(), jg.SwitchingForce(0.5, 1.0)
    ref = jg.simulate(scene, force, 3.0, 1e-2)
    traj = jg.simulate(scene, force, 3.0, 1e-2, memory=jg.Lubrication(1e-9))
    err = np.max(np.abs(np.asarray(traj.X) - np.asarray(ref.X)))
    assert err < 1e-3, err



@pytest.mark.parametrize("eps", [1.0, 1e-4, 1e-12])
def test_no_nan_no_crossing_and_momentum(eps):
    scene = _blocks().replace(U0=jnp.where(_blocks().X0 < 0, 1.0, -0.5))
    traj = jg.simulate(scene, jg.ZeroForce(), 2.0, 1e-2, memory=jg.Lubrication(eps))
    X, U, G = (np.asarray(a) for a in (traj.X, traj.U, traj.Gamma))
    assert np.all(np.isfinite(X)) and np.all(np.isfinite(U)) and np.all(np.isfinite(G))
    m = np.asarray(scene.m)
    p0 = np.sum(m * np.asarray(scene.U0))
    assert np.max(np.abs(U @ m - p0)) < 1e-12
    centre = X @ m - np.sum(m * np.asarray(scene.X0)) - np.asarray(traj.t) * p0
    assert np.max(np.abs(centre)) < 1e-12
    # X in order with the widths (to round-off); G finite means every gap q0·e^{G/ε} > 0
    w = m  # rho_max = 1
    assert np.min(np.diff(X, axis=1) - 0.5 * (w[1:] + w[:-1])) > -1e-14
    # Γ_i = Σ_{j≤i} m_j (U_j − U_free,j) (no walls)
    np.testing.assert_allclose(G, np.cumsum(m * (U - np.asarray(traj.U_free)), axis=1),
                               atol=1e-13)


def _step_residuals(scene, traj, eps, dt):
    """|residual| of each step's equation q(0)e^{G/ε} + hAG = q^n + D(h U_free), relative
    to the size of its terms, rebuilt in numpy from the frames (zero force, no walls, ρ* = 1,
    one frame a step)."""
    m, X0 = np.asarray(scene.m), np.asarray(scene.X0)
    q0 = np.diff(X0) - 0.5 * (m[1:] + m[:-1])
    G = np.pad(np.asarray(traj.Gamma)[:, :-1], ((0, 0), (1, 1)))  # G_0 = G_n = 0: no walls
    U_free = np.asarray(traj.U_free)
    impulse = (G[:, :-1] - G[:, 1:]) / m  # M⁻¹DᵀG per particle
    hAG = dt * np.diff(impulse, axis=1)
    terms = dt * (np.abs(G[:, :-2]) + 2 * np.abs(G[:, 1:-1]) + np.abs(G[:, 2:])) \
        / np.minimum(m[1:], m[:-1])
    with np.errstate(under="ignore"):
        q = q0 * np.exp(G[:, 1:-1] / eps)
    qZ = q[:-1] + dt * np.diff(U_free[:-1], axis=1)
    return np.abs(q[1:] + hAG[1:] - qZ) / (q[1:] + terms[1:] + np.abs(qZ))


@pytest.mark.parametrize("eps", [1.0, 1e-4, 1e-12])
def test_every_step_solves_its_equation(eps):
    """The returned G is the step's root, whichever start Newton took (the prediction, or
    the limit after a collision at small ε): with at most one Newton iteration a step the
    residual is 4e-3 … 1 here; converged, ~1e-11 (tolerance √eps/100 relative)."""
    scene = _blocks().replace(U0=jnp.where(_blocks().X0 < 0, 1.0, -0.5))
    traj = jg.simulate(scene, jg.ZeroForce(), 2.0, 1e-2, memory=jg.Lubrication(eps))
    assert np.max(_step_residuals(scene, traj, eps, 1e-2)) < 1e-9


def test_contact_made_for_small_eps():
    """The blocks collide: for small ε the contact gap is far below what X resolves."""
    scene = _blocks().replace(U0=jnp.where(_blocks().X0 < 0, 1.0, -1.0))
    eps = 1e-6
    traj = jg.simulate(scene, jg.ZeroForce(), 1.0, 1e-2, memory=jg.Lubrication(eps))
    i = scene.n // 2 - 1
    X0 = np.asarray(scene.X0)
    q0 = X0[i + 1] - X0[i] - np.asarray(scene.m)[i]
    log_gap = np.log(q0) + np.asarray(traj.Gamma)[-1, i] / eps
    assert log_gap < -1000  # gap < 1e-434: positive only through G


def _final(eps, X0, U0, alpha):
    scene = jg.Scene(_blocks(20, 0.9).m, X0, U0)
    traj = jg.simulate(scene, jg.SwitchingForce(alpha, 1.0), 2.5, 0.05,
                       memory=jg.Lubrication(eps), save_at=[2.5], validate="none")
    return jnp.concatenate([traj.X[-1], traj.U[-1], traj.Gamma[-1]])


@pytest.mark.slow  # ~90 s of compilation on the shared 2 cores
@pytest.mark.parametrize("eps0", [1e-1, 1e-3])
def test_derivatives_against_finite_differences(eps0):
    base = _blocks(20, 0.9)
    args = (jnp.asarray(eps0), base.X0, base.U0, jnp.asarray(0.5))
    rng = np.random.default_rng(0)
    tangents = (jnp.asarray(eps0), jnp.asarray(rng.normal(size=20)) * 1e-2,
                jnp.asarray(rng.normal(size=20)), jnp.asarray(1.0))
    for k in range(4):
        v = [jnp.zeros_like(a) for a in args]
        v[k] = tangents[k]
        _, jv = jax.jvp(_final, args, tuple(v))
        step = 1e-6
        plus = _final(*[a + step * t for a, t in zip(args, v, strict=True)])
        minus = _final(*[a - step * t for a, t in zip(args, v, strict=True)])
        fd = (plus - minus) / (2 * step)
        scale = np.max(np.abs(np.asarray(fd)))
        assert scale > 1e-6, k  # the derivative is not trivially zero
        np.testing.assert_allclose(np.asarray(jv), np.asarray(fd), atol=1e-6 * scale,
                                   err_msg=f"argument {k}")
    # reverse mode (the transposed tridiagonal solve) agrees with forward mode
    out, vjp = jax.vjp(_final, *args)
    w = jnp.asarray(rng.normal(size=out.shape))
    cot = vjp(w)
    _, jv = jax.jvp(_final, args, tangents)
    lhs = sum(float(jnp.vdot(c, t)) for c, t in zip(cot, tangents, strict=True))
    np.testing.assert_allclose(lhs, float(jnp.vdot(w, jv)), rtol=1e-10)


@pytest.mark.slow
def test_vmap_over_epsilon():
    scene, force = _blocks(), jg.SwitchingForce(0.5, 1.0)

    def final(eps):
        return jg.simulate(scene, force, 2.5, 0.05, memory=jg.Lubrication(eps),
                           save_at=[2.5]).X[-1]

    eps = jnp.asarray([1e-1, 1e-4, 1e-8])
    batched = jax.vmap(final)(eps)
    for k in range(3):
        np.testing.assert_allclose(np.asarray(batched[k]), np.asarray(final(eps[k])),
                                   rtol=0, atol=1e-13)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan])
def test_bad_epsilon(bad):
    with pytest.raises(ValueError, match="epsilon"):
        jg.Lubrication(bad)


def test_zero_initial_gap_refused():
    with pytest.raises(ValueError, match="positive initial gap"):
        jg.simulate(jg.two_blocks(20), jg.SwitchingForce(0.5, 1.0), 1.0, 0.1,
                    memory=jg.Lubrication(1e-3))


@pytest.mark.slow
def test_float32_runs():
    scene = jg.two_blocks(20, density=0.99, dtype=jnp.float32)
    for eps in (1e-9,):
        traj = jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), 3.0, 1e-2,
                           memory=jg.Lubrication(eps))
        assert traj.X.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(traj.X)))
    ref = jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), 3.0, 1e-2)
    assert float(jnp.max(jnp.abs(traj.X - ref.X))) < 1e-3


def test_scene_built_and_checked_inside_jit():
    # a constant scene built inside a traced function (a fit's model) is still a constant:
    # it is validated (ValueError, not a TracerArrayConversionError)
    def run(eps, x0=0.25):
        scene = jg.Scene([0.1], [x0], [0.0], walls=(0.0, None))
        return jg.simulate(scene, jg.gravity(0.1), 1.0, 0.1, memory=jg.Lubrication(eps)).X[-1, 0]

    x = jax.jit(run)(0.01)
    assert 0.05 < float(x) < 0.25  # fell toward the floor, stopped short of it
    with pytest.raises(ValueError, match="positive initial gap to the left wall"):
        jax.jit(lambda e: run(e, x0=0.05))(0.01)


def _heavy_column():
    """100 particles of mass 100 (ρ* = 1e4) falling 100 g onto a floor: dt = 1e-3, so
    εhA_jj = 2e-14 at ε = 1e-9, below the leftover residual of a closed gap's equation."""
    col = jg.column(100, density=0.5, height=1.0, floor=0.0)
    return col.replace(m=col.m * 1e4, rho_max=1e4), jg.gravity(100.0)


def test_newton_does_not_crawl_on_closed_gaps():
    """Regression: a gap closed on the floor (q ~ e^{-1e11}) whose equation's right-hand side
    b is a leftover residual above εhA_jj was solved in log form, which asked for e^{1e11}:
    the step, capped at GROWTH·ε, crawled and dragged its neighbour: 78 of the 100 steps of
    this run stopped at MAX_NEWTON = 64 (main's code, measured). Now every step converges in
    at most one iteration (agreement with the adhesion model at tiny ε is tested on the two
    blocks, test_two_blocks_tiny_eps_is_adhesion)."""
    from jgranular import _lubrication

    scene, force = _heavy_column()
    k = _lubrication.newton_iterations(scene, force, 0.1, 1e-3, 1e-9)
    assert k.max() <= 4, np.bincount(k)


def test_newton_converges_at_tiny_eps(eps=1e-12):
    """Regression: on the two blocks at density 0.99 (N = 20, dt = 1e-2) at ε = 1e-12, Newton
    ran 31 iterations a step on average and 136 of the 400 steps stopped at MAX_NEWTON without
    meeting its criterion (closed gaps whose leftover residual was taken in log form). Now
    every step converges, in about one iteration on average."""
    from jgranular import _lubrication

    k = _lubrication.newton_iterations(_blocks(), jg.SwitchingForce(0.5, 1.0), 4.0, 1e-2, eps)
    assert k.max() < 16 and k.mean() < 2, np.bincount(k)


@pytest.mark.parametrize("n", [1, 2, 5, 2001])
def test_thomas_solves_the_newton_matrices(n):
    """The Thomas solve against scipy's banded LU on matrices of the Newton's kind,
    diag(w) + hA (symmetric, diagonally dominant; w spanning 1e-12 … 1e12, as open and
    closed gaps do), at lengths that leave 0–3 rows of padding in its groups of 4."""
    from scipy.linalg import solve_banded

    from jgranular import _lubrication

    rng = np.random.default_rng(n)
    minv = rng.uniform(0.5, 2.0, n + 1)
    off = -minv[1:n]  # hA with h = 1: the gaps' coupling through one particle's 1/m
    diag = minv[:n] + minv[1:] + 10.0 ** rng.uniform(-12, 12, n)
    b = rng.normal(size=n)
    dl = np.concatenate([[0.0], off])
    du = np.concatenate([off, [0.0]])
    x = _lubrication.thomas(jnp.asarray(dl), jnp.asarray(du))(jnp.asarray(diag), jnp.asarray(b))
    # scipy lays the super-diagonal out as [0, off] and the sub-diagonal as [off, 0]: dl, du
    ref = solve_banded((1, 1), np.stack([dl, diag, du]), b)
    A = np.diag(diag) + np.diag(off, 1) + np.diag(off, -1)
    scale = np.max(np.abs(A) @ np.abs(ref) + np.abs(b))
    assert np.max(np.abs(A @ np.asarray(x) - b)) <= 1e-13 * scale  # backward stable
    np.testing.assert_allclose(np.asarray(x), ref, rtol=1e-10, atol=1e-14 * np.max(np.abs(ref)))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_log1p_series_to_round_off(dtype):
    """The series that stands in for ln b − ln q near convergence, against numpy's log1p on
    all of |x| ≤ 2·NEAR, down to tiny x (where a difference of logs would lose everything)."""
    from jgranular import _lubrication

    r = 2 * _lubrication.NEAR
    x = np.concatenate([np.linspace(-r, r, 20001), np.geomspace(1e-300, r, 2000),
                        -np.geomspace(1e-300, r, 2000)]).astype(dtype)
    got = np.asarray(_lubrication._log1p_near(jnp.asarray(x)))
    ref = np.log1p(x.astype(np.float64))
    # relative to 2 ulp; absolute to twice the smallest normal number (XLA:CPU flushes
    # subnormals: z = x/(2 + x) is 0 for x below that)
    info = np.finfo(dtype)
    assert np.all(np.abs(got - ref) <= 2 * info.eps * np.abs(ref) + 2 * info.tiny)


@pytest.mark.parametrize("eps", [1.0, 1e-3, 1e-9])
def test_carried_gaps_are_exp_of_G(eps):
    """The state carries the gaps q = q(0)e^{G/ε} from each step's last Newton evaluation
    (the next free flight starts from them): at every step they are the exponential of the
    carried G, and the padding gaps stay inert (G = 0, q = 1)."""
    scene = _blocks()
    force = jg.SwitchingForce(0.5, 1.0)
    model = jg.Lubrication(eps)
    sys_ = mem.system(scene)
    S0 = scene.X0 - sys_.Xt

    @jax.jit
    def run():
        state, _ = model.init(sys_, force, S0, scene.U0, ("X",))

        def one(state, t0):
            state, _ = model.advance(sys_, state, t0, jnp.asarray(1e-2), force, "exact")
            return state, (state[1], state[3], state[4])

        return jax.lax.scan(one, state, jnp.arange(300) * 1e-2)[1]

    G, log_q0, q = (np.asarray(a) for a in run())
    n_gaps = scene.n + 1
    assert G.shape[1] % 4 == 0 and G.shape[1] >= n_gaps  # whole Thomas rows
    active = np.isfinite(log_q0)
    assert not active[:, n_gaps:].any()
    np.testing.assert_array_equal(G[:, n_gaps:], 0.0)
    np.testing.assert_array_equal(q[~active], 1.0)
    ref = np.exp(np.where(active, log_q0, 0.0) + G / eps)
    assert np.all(q[active] >= 0)
    if eps < 1:  # the gaps close in these runs: the check covers tiny gaps too
        assert np.any(ref[active] < 1e-6 * np.exp(np.where(active, log_q0, 0.0))[active])
    np.testing.assert_allclose(q[active], ref[active], rtol=1e-12, atol=0)
