"""``memory=jg.Lubrication(epsilon)``: the suspension with singular lubrication (eq.
``suspension`` of the paper; Lefebvre-Lepot & Maury).

Across every gap q_j (between neighbours, and between an end particle and a wall) acts the
lubrication force ε q̇_j/q_j. Integrated once in time, with U(0) = U_free(0),

    m_i (U_i − U_free,i) = G_{i+1} − G_i,    G_j = ε ln(q_j / q_j(0)),

where the gaps are numbered j = 0 (left wall), 1 … n−1 (between i = j−1 and j), n (right
wall); a gap without a wall has G ≡ 0. G, not the gap, is the state: gaps reach 1e-70 and
below, far below what positions resolve, and q = q(0)·exp(G/ε) > 0 for every finite G, so no
particle crosses a neighbour or a wall whatever dt and ε.

One step (implicit Euler in G on top of the adhesion model's exact free flight
Z = S + h U_free + ∫∫f):

    q(0)·exp(G/ε) + h A G = q^n + D (h U_free + ∫∫f),   S^{n+1} = Z − h M⁻¹ Dᵀ G,

with D the gap operator (q = D S + walls) and A = D M⁻¹ Dᵀ tridiagonal. It is the optimality
condition of the strictly convex Φ(G) = Σ ε q(0) e^{G/ε} − G·q(Z) + (h/2) Gᵀ A G, whose
Hessian diag(q/ε) + hA is tridiagonal: O(n) per Newton iteration. As ε → 0 it becomes
G ≤ 0, q ≥ 0, qG = 0 for S^{n+1} = P(Z): the adhesion step (asymptotic preserving).

Newton starts from the prediction 4G^n − 6G^{n−1} + 4G^{n−2} − G^{n−3} (cubic
extrapolation; the three earlier G are carried) and, where that is found far from the root
(an iteration moves some G by more than GROWTH·ε: a contact made or released at small ε; or
no convergence in RESTART iterations), starts again from that limit (``_newton``). The limit
costs one projection, skipped when Z is strictly in order (G from its multipliers on closed
gaps and ε ln(q_P/q(0)) on open ones), so it is computed only on those steps. Newton solves,
row by row, the exponential form of the equation (rows whose right-hand side
b = q(Z) − hAG is ≤ εhA_jj: closing gaps, where it is linear in G) or its logarithmic form
G_j = ε ln(b_j/q_j(0)) (b_j > εhA_jj, where the exponential form would overshoot by a factor
b/q; only where ln(b/q) ≤ GROWTH, which its capped step reaches; a gap far above a target
below εhA_jj is sent down to it in log form, where the exponential form would lower it one
e-fold an iteration); all share the root, and the iteration matrix is still diag(w) + hA,
symmetric and tridiagonal. It stops on an update below √eps/100 relative (a capped one does
not count as small), on a residual at that tolerance, when the last two updates put the
remaining error there, or after ``MAX_NEWTON`` iterations.

What a step costs is set by XLA:CPU's code generation as much as by the algorithm: an
elementwise loop fused with a concatenation, a padding or a variadic reduction runs as scalar
code, and the float64 log is a libm call per value. So the gaps q = q(0)e^{G/ε} are carried
from each Newton's last evaluation (no exponential of the state per step), the gap vectors
are padded once to whole Thomas rows, the maxima are one row-wise max of a stack, and
ln(b/q) is a series where every row that may take the log form is within NEAR of its
target (logs in 0–10 % of the benchmark's iterations). ``docs/implementation.md`` has the
measurements.

Derivatives (both modes, w.r.t. ε, the data and the force) come from the implicit function
theorem through ``lax.custom_root``: the tangent solves the tridiagonal linearisation
(extracted from the linearised residual with three probes), never a pass through Newton.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _memory as mem
from ._checks import is_concrete, leaf_values, scalar_dtype, scalar_leaf, spacing_slack
from ._forces import _pytree
from ._projection import isotonic_with_pools

__all__ = ["Lubrication", "MAX_NEWTON"]

MAX_NEWTON = 64  # Newton iterations per step at most (measured: 1–3 typical, ~20 at contacts)
RESTART = 3  # Newton iterations from the prediction before it starts again from the limit
PREDICTED, FAR, LIMIT = 0, 1, 2  # the phases of a step's Newton: from the prediction, or the limit
GROWTH = 30.0  # a gap grows at most by e^GROWTH in one Newton iteration (overshoot guard)
NEAR = 1.0 / 16  # |b/q − 1| up to which ln(b/q) comes from a series, not from two logs
ROWS = 4  # rows per iteration of the Thomas loops (measured on XLA:CPU; 8 is far slower)


@dataclasses.dataclass(frozen=True, eq=False)
class Lubrication(mem.MemoryModel):
    """The ε-lubrication memory model: ``memory=jg.Lubrication(epsilon)``.

    ``epsilon`` (> 0, finite) is a pytree leaf: differentiate or vmap over it. Γ is reported
    at the right edge of each particle: ``Gamma[:, i] = G_{i+1} = ε ln(q/q(0))`` of the gap
    to its right (the right wall's gap for the last particle, 0 without one), so
    Σ_{j≤i} m_j (U_j − U_free,j) = Gamma[:, i] − G_left, and ``wall_reaction`` is
    (G_left, G_right), the G of the gaps to the walls (0 without a wall): the adhesion
    model's wall convention, which it tends to as ε → 0 (Maury's γ for one particle). As
    ε → 0 the run converges to ``memory="adhesion"``. A scene with a zero gap
    (density ρ* somewhere, or a particle touching a wall) is refused: the force is infinite.

    >>> import jgranular as jg
    >>> scene = jg.two_blocks(20, density=0.99)
    >>> traj = jg.simulate(scene, jg.SwitchingForce(0.5, 1.0), 1.0, 0.1,
    ...                    memory=jg.Lubrication(1e-3))
    >>> traj.X.shape
    (11, 20)
    """

    epsilon: jax.Array
    name = "lubrication"

    def __post_init__(self):
        eps = scalar_leaf(self.epsilon, "epsilon", allow_inf=False)
        if is_concrete(eps) and not bool(np.all(np.asarray(eps) > 0)):
            raise ValueError(f"epsilon must be > 0, got {np.asarray(eps)}")
        object.__setattr__(self, "epsilon", eps)

    def __repr__(self):
        return f"Lubrication(epsilon={self.epsilon})"

    def check(self, dtype, validate):
        scalar_dtype(self.epsilon, "memory.epsilon", dtype)
        leaf_values([("memory.epsilon", self.epsilon)], validate, finite=("memory.epsilon",))

    def check_scene(self, scene, validate):
        if validate == "none" or not is_concrete(scene.m, scene.X0, scene.rho_max):
            return
        X0 = np.asarray(scene.X0)
        m = np.asarray(scene.m)
        r = None if scene.rho_max is None else np.asarray(scene.rho_max)
        slack, tol = spacing_slack(X0, m, r)
        if slack.size and slack.min() <= tol:
            i = int(np.argmin(slack))
            raise ValueError(
                f"memory=Lubrication needs a positive initial gap everywhere: particles {i} and "
                f"{i + 1} are {float(slack[i]):.3g} apart beyond the compressed spacing (density "
                f"rho_max), where the lubrication force eps*dq/dt/q is infinite; start the scene "
                f"below rho_max (e.g. two_blocks(..., density=0.99))")
        with jax.ensure_compile_time_eval():  # concrete scene, maybe inside a jit trace
            sys_ = mem.system(scene)
        S0 = X0 - np.asarray(sys_.Xt)
        for side, gap in (("left", S0[0] - float(sys_.lo)), ("right", float(sys_.hi) - S0[-1])):
            if gap <= tol:
                raise ValueError(
                    f"memory=Lubrication needs a positive initial gap to the {side} wall, got "
                    f"{gap:.3g}: the lubrication force eps*dq/dt/q is infinite there")

    def init(self, sys, force, S0, U0, outputs):
        # the gap vectors (G, q, ln q(0) and G's history) are padded with inactive gaps to a
        # multiple of ROWS: the Thomas loops then take them as rows without a copy (on
        # XLA:CPU a padding copy fused with the Newton update ran as a scalar loop)
        q0 = _padded(gaps(sys, S0), jnp.inf)
        G = jnp.zeros_like(q0)
        active = jnp.isfinite(q0)
        # ln q(0), carried (a log of n + 1 values costs about a Newton iteration's solve);
        # +inf marks a side without a wall
        log_q0 = jnp.where(active, jnp.log(jnp.where(active, q0, 1.0)), jnp.inf)
        # and the gaps q = q(0)·e^{G/ε} themselves (1 on a side without a wall): each step's
        # Newton ends on them, and the next step's free flight starts from them
        q = jnp.where(active, q0, 1.0)
        keep_U, keep_G = mem.wants(outputs)
        return ((S0, G, U0, log_q0, q, (G, G, G)),
                (S0, U0 if keep_U else None, G[:S0.shape[-1] + 1] if keep_G else None))

    def step(self, sys, state, t0, h, force, quadrature, outputs):
        keep_U, keep_G = mem.wants(outputs)
        state, _ = self.advance(sys, state, t0, h, force, quadrature)
        S, G, U_free = state[:3]
        return state, (S, U_free if keep_U else None, G[:S.shape[-1] + 1] if keep_G else None)

    def advance(self, sys, state, t0, h, force, quadrature):
        """One step: (the new state, the number of Newton iterations it took)."""
        S, G, U_free, log_q0_inf, q, past = state  # the gap vectors padded (``_padded``)
        n = S.shape[-1]
        eps = jnp.asarray(self.epsilon, S.dtype)
        dU, dZ = force.step(t0, h, S + sys.Xt, U_free, quadrature)
        v = h * U_free + dZ
        Z = S + v
        active = jnp.isfinite(log_q0_inf)
        log_q0 = jnp.where(active, log_q0_inf, 0.0)
        # the free flight of the gaps, from the carried (exact, unresolvable) gaps
        qZ = jnp.where(active, q + _padded(diff_op(v), 0.0), 0.0)
        minv = 1.0 / jnp.broadcast_to(sys.m, S.shape)
        minv_p = _padded(minv, 0.0, G.shape[-1] - 1)  # padding gaps couple to nothing
        # the prediction: G extrapolated cubically from the last four steps (G is smooth in
        # time away from contacts; on the benchmark's two blocks at ε = 1e-3, 1.62 Newton
        # iterations a step, where the quadratic took 1.83 and the linear 2G^n − G^{n−1} 2.32)
        G1, G2, G3 = past
        G_pred = 4 * (G + G2) - 6 * G1 - G3
        # a padding step of the driver (h = 0) leaves the state as it is: S and U_free by
        # themselves (v = 0), G and its history by selection (its equation is solved at
        # h = 1, unused)
        moving = h > 0
        hs = jnp.where(moving, h, 1.0)

        def limit():
            G0 = _adhesion_start(sys, Z, log_q0[:n + 1], active[:n + 1], eps, hs)
            return lax.stop_gradient(_padded(G0, 0.0))

        G_new, q_new, iterations = solve_gaps(log_q0, qZ, minv_p, active, eps, hs, G_pred,
                                              limit)
        G_new, q_new, past = jax.tree_util.tree_map(
            lambda new, old: jnp.where(moving, new, old), (G_new, q_new, (G, G1, G2)),
            (G, q, past))
        S_new = Z - h * minv * diff_adj(G_new[:n + 1])
        return (S_new, G_new, U_free + dU, log_q0_inf, q_new, past), iterations * moving

    def observe(self, sys, force, frames, outputs):
        S, U_free, G = frames
        # positions cannot resolve gaps below round-off; the carried G keeps them positive.
        # Report positions in order (a round-off correction): running max, inside the walls
        S = jnp.clip(lax.cummax(S, axis=S.ndim - 1), sys.lo, sys.hi)
        U = Gamma = walls = None
        if G is not None:
            m = jnp.broadcast_to(sys.m, S.shape[-1:])
            U = U_free - diff_adj(G) / m[None]
            Gamma = G[..., 1:]
            walls = jnp.stack([G[..., 0], G[..., -1]], axis=-1)
        return {"S": S, "U": U, "U_free": U_free, "Gamma": Gamma, "walls": walls}


_pytree(Lubrication, ("epsilon",))


# ------------------------------------------------------------------ gap algebra

def _padded(x, fill, size=None):
    """x [k] padded with ``fill`` to ``size`` (default: k rounded up to a multiple of ROWS)."""
    k = x.shape[-1]
    size = k + (-k % ROWS) if size is None else size
    return x if size == k else jnp.concatenate([x, jnp.full((size - k,), fill, x.dtype)])


def gaps(sys, S):
    """q [n+1]: gap to the left wall, gaps between neighbours, gap to the right wall
    (± inf without a wall)."""
    return jnp.concatenate([S[:1] - sys.lo, jnp.diff(S), sys.hi - S[-1:]])


def diff_op(v):
    """D v [n+1]: the change of the gaps under a displacement v [n]."""
    return jnp.concatenate([v[:1], jnp.diff(v), -v[-1:]])


def diff_adj(G):
    """Dᵀ G [n]: (Dᵀ G)_i = G_i − G_{i+1}, so that m (U − U_free) = −Dᵀ G."""
    return G[..., :-1] - G[..., 1:]


def _hA(G, minv, active, h):
    Ga = jnp.where(active, G, 0.0)
    return jnp.where(active, h * diff_op(minv * diff_adj(Ga)), 0.0)


def _hA_bands(minv, active, h):
    """(lower, diagonal, upper) of h A restricted to the active gaps (identity elsewhere)."""
    zero = jnp.zeros((1,), minv.dtype)
    diag = h * (jnp.concatenate([minv, zero]) + jnp.concatenate([zero, minv]))
    off = -h * minv * (active[:-1] & active[1:])
    return (jnp.concatenate([zero, off]), jnp.where(active, diag, 1.0),
            jnp.concatenate([off, zero]))


def _residual(G, log_q0, qZ, minv, active, eps, h):
    """The step's equation q(0) e^{G/ε} + hAG − q(Z) = 0 on active gaps, G = 0 elsewhere."""
    q = jnp.exp(log_q0 + G / eps)
    return jnp.where(active, q + _hA(G, minv, active, h) - qZ, G)


def _adhesion_start(sys, Z, log_q0, active, eps, h):
    """G of the ε → 0 limit: the adhesion step P(Z) (walls by clipping), with G from its
    multipliers on closed gaps and ε ln(q_P/q(0)) on open ones. Where Z is strictly in
    order inside the walls, P(Z) = Z exactly, and the projection is skipped (the same G)."""
    def ordered():
        qP = jnp.where(active, gaps(sys, Z), 1.0)
        return jnp.where(active, eps * (jnp.log(qP) - log_q0), 0.0)

    return lax.cond(jnp.all(~active | (gaps(sys, Z) > 0)), ordered,
                    lambda: _projected_start(sys, Z, log_q0, active, eps, h))


def _projected_start(sys, Z, log_q0, active, eps, h):
    P = jnp.clip(isotonic_with_pools(Z, sys.m)[0], sys.lo, sys.hi)  # mem.project's S
    qP = jnp.where(active, gaps(sys, P), 1.0)
    m = jnp.broadcast_to(sys.m, Z.shape)
    C = _cumsum(m * (P - Z)) / h
    # G_{k+1} − G_k = m_k (P_k − Z_k)/h; G = 0 at the first open gap right of a left wall
    free = (qP > 0) | ~active
    k = jnp.argmax(free.at[0].set(False))
    G0 = jnp.where(active[0], -C[k], 0.0)
    G_adh = jnp.minimum(G0 + C, 0.0)
    lq = jnp.log(jnp.where(qP > 0, qP, 1.0)) - log_q0
    return jnp.where(active, jnp.where(qP > 0, eps * lq, G_adh), 0.0)


def _cumsum(x):
    """[0, x_0, x_0 + x_1, …] [n + 1]: one scalar scan (XLA:CPU's cumsum of n = 2000 costs
    as much as ten of these)."""
    def add(acc, xi):
        acc = acc + xi
        return acc, acc

    zero = jnp.zeros((), x.dtype)
    return jnp.concatenate([zero[None], lax.scan(add, zero, x)[1]])


def thomas(dl, du):
    """solve(d, b): x [N] with (dl, d, du) x = b, for the fixed off-diagonals dl, du (dl[0]
    and du[-1] unused): Thomas' algorithm, no pivoting, in two scalar scans of ``ROWS`` rows
    an iteration; what depends on dl and du alone is laid out once, for every solve.

    The Newton matrices here, diag(w) + hA with w ≥ 0 and A = D M⁻¹ Dᵀ, are symmetric
    positive definite (semi-definite only when every gap is closed between two walls), and
    elimination without pivoting is backward stable for them. On XLA:CPU this costs about
    half of LAPACK's gtsv behind ``lax.linalg.tridiagonal_solve`` at N = 2000 (the loop's
    scalar work is the floor; more than 4 rows an iteration compile to far slower code). The
    elimination carries the pivot's inverse, 1/p_i = 1/(d_i − dl_i du_{i−1}/p_{i−1}), with the
    products dl_i du_{i−1} formed ahead: one multiplication fewer on the serial chain."""
    n, k = du.shape[0], ROWS

    def rows(x, fill):  # a reshape alone when n is a multiple of ROWS (the Newton's vectors)
        return _padded(x, fill).reshape(-1, k)

    zero = jnp.zeros((), du.dtype)
    a, c = rows(dl, 0.0), rows(du, 0.0)
    e2 = rows(dl * jnp.concatenate([zero[None], du[:-1]]), 0.0)

    def forward(carry, row):
        inv_prev, y_prev = carry
        e, a, dd, r = row
        invs, ys = [], []
        for i in range(k):
            inv_prev = 1.0 / (dd[i] - e[i] * inv_prev)
            y_prev = (r[i] - a[i] * y_prev) * inv_prev
            invs.append(inv_prev)
            ys.append(y_prev)
        return (inv_prev, y_prev), (jnp.stack(invs), jnp.stack(ys))

    def backward(x_next, row):
        c, y = row
        xs = [None] * k
        for i in reversed(range(k)):
            x_next = y[i] - c[i] * x_next
            xs[i] = x_next
        return x_next, jnp.stack(xs)

    def solve(d, b):
        _, (inv, y) = lax.scan(forward, (zero, zero), (e2, a, rows(d, 1.0), rows(b, 0.0)))
        return lax.scan(backward, zero, (c * inv, y), reverse=True)[1].reshape(-1)[:n]

    return solve


def _top(dtype):
    """ln of the largest gap an iteration may reach: e^600 in float64; e^44 below (q/ε
    stays finite in float32 for ε down to 1e-19)."""
    info = np.finfo(dtype)
    return 600.0 if info.bits >= 64 else 0.5 * float(np.log(info.max))


def _log1p_near(x):
    """ln(1 + x) for |x| ≤ 2·NEAR, to round-off, by multiplications (no log): 2 atanh(z),
    z = x/(2 + x), to z^13 (the first omitted term, 2z^15/15, is below 1e-17 relative
    there). For x = b/q − 1 it is also more accurate than the difference ln b − ln q."""
    z = x / (2 + x)
    z2 = z * z
    return 2 * z * (1 + z2 * (1 / 3 + z2 * (1 / 5 + z2 * (1 / 7 + z2 * (
        1 / 9 + z2 * (1 / 11 + z2 / 13))))))


def _maxima(*xs):
    """The maxima of equally shaped arrays, as one row-wise reduction of their stack. On
    XLA:CPU a lone max is a tree of three kernels, and a variadic reduce, into which XLA fuses
    the elementwise work that feeds it, runs as a scalar loop (a profile of the Newton
    iteration at n = 2004: ~10 µs a call that way, ~4 µs for the stack and its max)."""
    return tuple(jnp.max(jnp.stack(xs), axis=1))


def _newton(log_q0, qZ, minv, active, eps, h, G_pred, limit):
    """Newton on the step's equation, row by row in exponential or logarithmic form, from
    the prediction G_pred, or from the ε → 0 limit ``limit()`` where the prediction is far;
    (G, (the gaps q(0)·e^{G/ε} of its last evaluation, the number of iterations as a float:
    custom_root gives its aux a tangent)).

    The prediction is far when an iteration from it moves some G by more than GROWTH·ε (a
    gap released from deep contact, which the capped steps would crawl to at e^GROWTH an
    iteration, or a contact made at small ε, where Newton lowers G slowly), or when RESTART
    iterations have not converged. The limit is right about contacts at small ε; it is
    computed (a projection when the free flight is out of order) only then.

    It stops when
    - the last update is below tol, relative to each G_j (down to round-off of max|G|); an
      update cut by the GROWTH cap counts at the size it asked for, unless the cap is itself
      below that round-off (ε below the resolution of G);
    - or the residual is below tol, relative to its terms (relative accuracy of every gap
      that is resolved, of hAG, the impulse, where the gap is below round-off);
    - or the last two updates put the remaining error below tol: θ/(1 − θ)·|d_k| with
      θ = |d_k|/|d_{k−1}| < 1, a bound for linear convergence (Newton's is quadratic);
    - or after MAX_NEWTON iterations."""
    dl, dA, du = _hA_bands(minv, active, h)
    solve = thomas(dl, du)
    tol = 0.01 * float(np.sqrt(np.finfo(qZ.dtype).eps))
    floor_ulps = 64 * float(np.finfo(qZ.dtype).eps)
    top = _top(qZ.dtype)
    inv_eps = 1.0 / eps
    lo = eps * dA  # εhA_jj: below it a row is linear in G (the exponential form)

    def evaluate(G):
        # the terms of the residual q − b at G, and by how much each row's residual exceeds
        # tol relative to its terms (≤ 0 everywhere: the residual is at tol; that is the
        # relative accuracy of every gap that is resolved, of hAG, the impulse, where the
        # gap is below round-off)
        lq = log_q0 + G * inv_eps
        q = jnp.exp(lq)
        hAG = _hA(G, minv, active, h)
        b = qZ - hAG
        scale = q + jnp.abs(hAG) + jnp.abs(qZ)
        excess = jnp.where(jnp.isfinite(scale), jnp.abs(q - b) - tol * scale, jnp.inf)
        # whether the next update needs logs: a row that may take the log form (b or q above
        # εhA_jj) with its target b not within NEAR of q
        near = (q > 0) & (q < jnp.inf) & (jnp.abs(b - q) <= NEAR * q)
        far = active & ((b > lo) | (q > lo)) & ~near
        return (lq, q, b), jnp.where(active, excess, -jnp.inf), far.astype(q.dtype)

    def ln_ratio(tgt, lq, q, logs):
        # ln(tgt/q): from logs where some row that may take the log form needs them, else
        # (every such row within NEAR of its target, the common case) from a series
        def series():
            x = (tgt - q) / jnp.where(q > 0, q, 1.0)
            near = (q > 0) & (jnp.abs(x) <= 2 * NEAR)  # False where q = inf (x = nan)
            return _log1p_near(jnp.where(near, x, 0.0))

        return lax.cond(logs > 0, lambda: jnp.log(jnp.where(tgt > 0, tgt, 1.0)) - lq, series)

    def update(G, lq, q, b, logs):
        # log form where the gap's exponential term matters at b (b/ε > h A_jj); below it
        # the row is linear in G and b is a cancellation: its log would amplify round-off.
        # Only where its capped step reaches the target (ln b − ln q ≤ GROWTH): on a closed
        # gap (q ~ e^{-1e10}) a leftover b > εhA_jj would ask for e^{huge}, and the capped
        # step would crawl GROWTH·ε an iteration, dragging its neighbours (the linear row
        # takes b as the residual it is). A gap far above a target below εhA_jj (q > εhA_jj
        # ≥ b) is sent down to max(b, εhA_jj/2) in log form: the exponential form would lower
        # it by one e-fold an iteration; below εhA_jj the row is linear and Newton quadratic
        # (the half keeps this jump's fixed point out of the rows it applies to).
        tgt = jnp.maximum(b, 0.5 * lo)
        ln_t = ln_ratio(tgt, lq, q, logs)
        log_row = ((b > lo) & (ln_t <= GROWTH)) | ((b <= lo) & (q > lo))
        w = jnp.where(log_row, tgt, q) * inv_eps
        r = jnp.where(log_row, tgt * ln_t, b - q)
        r = jnp.where(active, r, -G)
        w = jnp.where(active, w, 0.0)
        return solve(dA + w, r)

    def iterate(carry):
        G, lq, q, b, logs, _, gmax, err, _, k, phase = carry
        raw = update(G, lq, q, b, logs)
        # a coupled step can overshoot a gap's opening: at most a factor e^GROWTH per iteration
        d = jnp.minimum(raw, GROWTH * eps)
        # and never past q = e^TOP (an iteration that has not converged stays finite)
        d = jnp.minimum(d, eps * (top - log_q0) - G)
        # relative to each G_j, down to the round-off of the largest (closed gaps' G are
        # fixed by cancellations in b = q(Z) − hAG, to round-off of |G|); a capped update
        # counts at the size it asked for (it has not converged), unless the cap itself is
        # below that round-off (ε below the resolution of G: the excess is noise)
        floor = floor_ulps * gmax
        ask = jnp.where(GROWTH * eps > floor, raw, d)
        size = jnp.abs(ask) / (tol * (eps + jnp.abs(G)) + floor)
        G = G + d
        terms, excess, far = evaluate(G)
        misfit, gmax, err_new, move, logs = _maxima(excess, jnp.abs(G), size, jnp.abs(raw),
                                                    far)
        carry = (G, *terms, logs, misfit, gmax, err_new, err, k + 1, phase)
        # from the prediction, an iteration that moves a G by more than GROWTH·ε (a gap
        # released from deep contact, which the capped steps would crawl to, or a new
        # contact, where Newton lowers G slowly), or RESTART iterations without converging:
        # the prediction was far from the root (phase FAR: start again from the limit)
        stuck = (k + 1 >= RESTART) & cond(carry)
        far = (phase == PREDICTED) & ((move > GROWTH * eps) | stuck)
        return carry[:-1] + (jnp.where(far, FAR, phase),)

    def cond(carry):
        *_, misfit, _, err, err_prev, k, _ = carry
        theta = err / err_prev  # 0 after the first update (err_prev = inf): no estimate
        rest = jnp.where((theta > 0) & (theta < 1), err * theta / (1 - theta), jnp.inf)
        return (err > 1) & ~(rest <= 1) & ~(misfit <= 0) & (k < MAX_NEWTON)

    inf = jnp.asarray(jnp.inf, qZ.dtype)

    def begin(G, k, phase):
        terms, excess, far = evaluate(G)
        misfit, gmax, logs = _maxima(excess, jnp.abs(G), far)
        return (G, *terms, logs, misfit, gmax, inf, inf, k, jnp.asarray(phase, jnp.int32))

    # Newton from the prediction until it converges or is found far; from the limit (which
    # is right about contacts at small ε) in that case
    carry = lax.while_loop(lambda c: cond(c) & (c[-1] != FAR), iterate,
                           begin(G_pred, 0, PREDICTED))
    carry = lax.cond(carry[-1] == FAR, lambda c: begin(limit(), c[-2], LIMIT), lambda c: c, carry)
    carry = lax.while_loop(cond, iterate, carry)
    # G, the gaps at G (its last evaluation), and the count (a float: custom_root's aux gets
    # a tangent)
    return carry[0], (carry[2], carry[-2].astype(qZ.dtype))


def _tridiagonal_of(g, N, dtype):
    """The bands of a tridiagonal linear map g on R^N, from three probes."""
    j = jnp.arange(N)
    Y = jnp.stack([g((j % 3 == k).astype(dtype)) for k in range(3)])
    d = Y[j % 3, j]
    du = jnp.where(j < N - 1, Y[(j + 1) % 3, j], 0.0)
    dl = jnp.where(j > 0, Y[(j - 1) % 3, j], 0.0)
    return dl, d, du


def solve_gaps(log_q0, qZ, minv, active, eps, h, G_pred, limit):
    """(G^{n+1} of one step, its gaps q(0)·e^{G/ε}, the Newton iterations it took); G is
    differentiable by the implicit function theorem (the starts G_pred and ``limit()`` carry
    no derivative), the gaps through G."""
    args = (log_q0, qZ, minv, active, eps, h)

    def f(G):
        return _residual(G, *args)

    def solve(_, G0):
        return _newton(*jax.tree_util.tree_map(lax.stop_gradient, args), G0, limit)

    def tangent_solve(g, y):
        dl, d, du = _tridiagonal_of(g, y.shape[0], y.dtype)
        return lax.linalg.tridiagonal_solve(dl, d, du, y[:, None])[:, 0]

    G, (q, iterations) = lax.custom_root(f, lax.stop_gradient(G_pred), solve, tangent_solve,
                                         has_aux=True)
    return G, _gaps_at(G, log_q0, 1.0 / eps, lax.stop_gradient(q)), iterations


@jax.custom_jvp
def _gaps_at(G, log_q0, inv_eps, q):
    """q = exp(log_q0 + G·inv_eps), given q: Newton's last evaluation computed it (an
    exponential less per step: on XLA:CPU, fused into the free flight's concatenation, it ran
    as a scalar loop, 10–15 ns a value), differentiable as the exponential it is."""
    return q


@_gaps_at.defjvp
def _gaps_at_jvp(primals, tangents):
    G, _, inv_eps, q = primals
    dG, d_log_q0, d_inv_eps, _ = tangents
    return q, q * (d_log_q0 + dG * inv_eps + G * d_inv_eps)


def newton_iterations(scene, force, t_final, dt, epsilon, quadrature="exact"):
    """The Newton iterations of every step of a run (a diagnostic for the benchmark and the
    tests; the same step as ``jg.simulate(..., memory=Lubrication(epsilon))``)."""
    model = Lubrication(epsilon)
    sys_ = mem.system(scene)
    S0 = scene.X0 - sys_.Xt
    K = int(round(t_final / dt))

    @jax.jit
    def run(model, S0, U0):
        state, _ = model.init(sys_, force, S0, U0, ("X",))

        def one(state, t0):
            return model.advance(sys_, state, t0, jnp.asarray(dt, S0.dtype), force, quadrature)

        return lax.scan(one, state, jnp.arange(K, dtype=S0.dtype) * dt)[1]

    return np.asarray(run(model, S0, scene.U0)).astype(int)
