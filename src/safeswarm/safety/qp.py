"""An exact, batched solver for the safety filter's small QP, in numpy or JAX alike.

    minimise ‖u − u_nom‖²  over u ∈ R³
    subject to  a_iᵀu ≥ b_i  (barrier rows, i < m)   and   lo ≤ u ≤ hi  (hard box)

In three dimensions the optimum is the projection of u_nom onto the affine set of at most three
linearly independent active rows. With a fixed, small number of rows every such set can be
enumerated: each gives a closed-form candidate, and the optimum is the primal-feasible candidate
of least cost (it is a candidate, and every feasible point costs at least as much). No iterations,
no tolerances to tune, float32 error at rounding level.

Where no candidate is feasible the barrier rows are softened: the fallback minimises
‖u − u_brake‖² + ρ Σ max(0, b_i − a_iᵀu)² over the box (u_brake = 0 by default: hover), by
semismooth Newton, and reports the largest slack. That is the "slack with a large penalty" of
the CBF-QP literature, used only where it is needed, so a feasible problem is solved exactly.

Everything is written against an array namespace `xp` (numpy or jax.numpy), so the ground station
and the PyBullet backend run the very same arithmetic as training. Internally the batch axis is
last and vectors are split into components: on a CPU, whole-batch elementwise operations are
several times faster than many tiny per-problem ones.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations
from typing import Any, NamedTuple

import numpy as np

SINGULAR = 1e-6  # determinant below which an active set is treated as dependent
BOX_TOL = 1e-6  # m/s: box bounds are met to rounding (the box rows are axis rows)


class QPSolution(NamedTuple):  # a pytree under JAX, a plain tuple under numpy
    u: Any  # (..., 3) the filtered command
    infeasible: Any  # (...,) the hard problem had no solution; u is the softened fallback
    slack: Any  # (...,) largest violation of a barrier row by u (0 when feasible)


_BOX_A = np.concatenate([np.eye(3), -np.eye(3)]).astype(np.float32)  # rows u_k ≥ lo_k, −u_k ≥ −hi_k


@lru_cache(maxsize=None)
def active_sets(m: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every candidate active set over m barrier rows and the 6 box rows, in blocks: each block
    pairs every k-subset of barrier rows (G1, k) with every j-subset of box rows (G2, j), k + j ≤ 3.

    Box rows 0..2 are the lower bounds on x, y, z and 3..5 the upper ones; subsets holding both
    bounds of one axis are left out (parallel, never jointly active). Blocks let the candidates
    be computed by broadcasting a few barrier subsets against a few box subsets, instead of
    gathering rows for each of hundreds of sets.
    """
    def table(sets, k):
        return np.array(sets, np.int32).reshape(len(sets), k)

    box = [table([c for c in combinations(range(6), j) if len({i % 3 for i in c}) == j], j) for j in range(4)]
    return [(table(list(combinations(range(m), k)), k), box[j]) for k in range(4) for j in range(4 - k)]


def _barrier(xp, tree):
    # Under XLA, fusing the first candidate pass into the second recomputes it many times over.
    if xp is np:
        return tree
    import jax

    return jax.lax.optimization_barrier(tree)


def _when(xp, pred, fn, otherwise):
    # The fallback costs as much as the exact solve; most batches never need it.
    if xp is np:
        return fn() if pred else otherwise
    import jax

    return jax.lax.cond(pred, fn, lambda: otherwise)


def _dot(a, u):
    return a[0] * u[0] + a[1] * u[1] + a[2] * u[2]


def _project(xp, rows, size: int, u):
    """Projection of u onto the affine set of `size` (0..3) unit rows; broadcasting throughout.

    rows: (a, b) pairs, a as 3 components. Returns the point, whether the set was independent,
    and the multipliers λ of the move (point − u = Σ λ_i a_i). Written as a correction from u,
    so that applied a second time to its own result it refines away the rounding that an
    ill-conditioned set amplifies.
    """
    if size == 0:
        return list(u), True, []
    res = [b - _dot(a, u) for a, b in rows]
    (a1, _), r1 = rows[0], res[0]
    if size == 1:  # u + r a
        return [u[k] + r1 * a1[k] for k in range(3)], True, [r1]
    (a2, _), r2 = rows[1], res[1]
    if size == 2:  # u + λ1 a1 + λ2 a2 with the Gram system [[1, c], [c, 1]] λ = r
        c = _dot(a1, a2)
        det = 1.0 - c * c
        ok = det > SINGULAR
        det = xp.where(ok, det, 1.0)
        l1, l2 = (r1 - c * r2) / det, (r2 - c * r1) / det
        return [u[k] + l1 * a1[k] + l2 * a2[k] for k in range(3)], ok, [l1, l2]
    # Three: move d = A⁻¹ r = (r1 a2×a3 + r2 a3×a1 + r3 a1×a2) / det, and λ = A⁻ᵀ d.
    (a3, _), r3 = rows[2], res[2]
    cross = lambda p, q: [p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]]
    x23, x31, x12 = cross(a2, a3), cross(a3, a1), cross(a1, a2)
    det = _dot(a1, x23)
    ok = xp.abs(det) > SINGULAR
    det = xp.where(ok, det, 1.0)
    d = [(r1 * x23[k] + r2 * x31[k] + r3 * x12[k]) / det for k in range(3)]
    lam = [_dot(x, d) / det for x in (x23, x31, x12)]
    return [u[k] + d[k] for k in range(3)], ok, lam


def _soft(xp, a, rb, live, lo, hi, target, weight: float, iters: int):
    """min ‖u − target‖² + ρ Σ max(0, b − a·u)² over the box, by projected Newton.

    The cost is strongly convex and piecewise quadratic. Each iteration fixes the coordinates
    held at a bound by the gradient, takes Newton's step in the others and keeps the best point
    of the projected arc over a few step lengths, 0 included: every iteration is a descent, so
    it cannot cycle between pieces, and it is exact once it has the right pieces.
    """
    w_live = xp.where(live, xp.asarray(weight, rb.dtype), xp.asarray(0.0, rb.dtype))

    def cost(u):
        viol = xp.maximum(rb - _dot(a, u), 0.0)
        return sum((u[k] - target[k]) ** 2 for k in range(3)) + xp.sum(w_live * viol * viol, axis=0)

    steps = tuple(0.5 ** i for i in range(0, 16, 2)) + (0.0,)  # 1 down to 6e-5, and 0
    u = [xp.clip(target[k], lo[k], hi[k]) for k in range(3)]
    for _ in range(iters):
        viol = rb - _dot(a, u)
        w = xp.where(viol > 0, w_live, 0.0)
        g = [u[p] - target[p] - xp.sum(w * viol * a[p], axis=0) for p in range(3)]
        # Coordinates near a bound that the gradient pushes on are held out of Newton's step
        # (Bertsekas' ε-active set) and moved by a diagonally scaled gradient step instead,
        # which the projection stops at the bound.
        eps = [0.01 * (hi[p] - lo[p]) for p in range(3)]
        held = [((u[p] <= lo[p] + eps[p]) & (g[p] > 0)) | ((u[p] >= hi[p] - eps[p]) & (g[p] < 0)) for p in range(3)]
        h = {}
        for p in range(3):
            for q in range(p, 3):
                full = (1.0 if p == q else 0.0) + xp.sum(w * a[p] * a[q], axis=0)
                h[p, q] = full if p == q else xp.where(held[p] | held[q], 0.0, full)
        inv = _inverse3(h)
        gf = [xp.where(held[p], 0.0, g[p]) for p in range(3)]
        d = [xp.where(held[p], -g[p] / h[p, p], -sum(inv[(min(p, q), max(p, q))] * gf[q] for q in range(3)))
             for p in range(3)]
        tries = [[xp.clip(u[k] + t * d[k], lo[k], hi[k]) for k in range(3)] for t in steps]
        costs = xp.stack([cost(v) for v in tries])
        best = xp.argmin(costs, axis=0)
        u = [sum(xp.where(best == i, v[k], 0.0) for i, v in enumerate(tries)) for k in range(3)]
    return u


def _inverse3(h):
    """Inverse of symmetric positive definite 3x3 matrices given by their upper entries."""
    a, b, c, d, e, f = h[0, 0], h[0, 1], h[0, 2], h[1, 1], h[1, 2], h[2, 2]
    i00, i01, i02 = d * f - e * e, c * e - b * f, b * e - c * d
    i11, i12, i22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * i00 + b * i01 + c * i02
    return {k: v / det for k, v in {(0, 0): i00, (0, 1): i01, (0, 2): i02, (1, 1): i11, (1, 2): i12, (2, 2): i22}.items()}


def _exact(xp, u0, ax, ay, az, b_t, live_t, lo_t, hi_t, tol: float, dual_tol: float, most: int = 3):
    """The enumeration solve in the batch-last layout: (u as 3 components (n,), infeasible (n,),
    settled (n,): a KKT point was found, so u is the optimum).

    `most` < 3 enumerates only the active sets with at most that many barrier rows: a KKT point
    among them is still the optimum (the problem is convex), and where none is found the
    problem is not settled (it may be feasible all the same).
    """
    m, n = b_t.shape
    box_b = xp.concatenate([lo_t, -hi_t])  # (6, n)
    parts, oks = [], []
    for bar_idx, box_idx in active_sets(m):
        if bar_idx.shape[1] > most:
            continue
        g1, g2 = len(bar_idx), len(box_idx)
        rows = [((ax[bar_idx[:, j]][:, None], ay[bar_idx[:, j]][:, None], az[bar_idx[:, j]][:, None]),
                 b_t[bar_idx[:, j]][:, None]) for j in range(bar_idx.shape[1])]
        rows += [(tuple(xp.asarray(_BOX_A[box_idx[:, j], k])[None, :, None] for k in range(3)),
                  box_b[box_idx[:, j]][None]) for j in range(box_idx.shape[1])]
        k = len(rows)
        c, ok, lam = _project(xp, rows, k, [u0[j][None, None] for j in range(3)])
        # A second pass refines each candidate on its own set: what is left is float32 rounding,
        # not rounding amplified by an ill-conditioned set, so feasibility is judged at 1e-6.
        if k > 1:
            c, _, fix = _project(xp, rows, k, _barrier(xp, c))
            lam = [l + f for l, f in zip(lam, fix)]
        # Dual feasibility too: selecting by cost alone cannot tell apart, in float32, two
        # feasible points whose costs differ by less than rounding, and those can lie 1e-4 apart.
        for l in lam:
            ok = ok & (l >= -dual_tol)
        shape = (g1, g2, n)
        parts.append([xp.reshape(xp.broadcast_to(x, shape), (g1 * g2, n)) for x in c])
        oks.append(xp.reshape(xp.broadcast_to(xp.asarray(ok), shape), (g1 * g2, n)))
    cand = [xp.concatenate([p[j] for p in parts]) for j in range(3)]
    ok = xp.concatenate(oks)
    count = ok.shape[0]
    # Feasibility of every candidate against every barrier row (a loop keeps XLA's fusions small).
    worst = None
    for r in range(m):
        v = xp.where(live_t[r], ax[r] * cand[0] + ay[r] * cand[1] + az[r] * cand[2] - b_t[r], 0.0)
        worst = v if worst is None else xp.minimum(worst, v)
    in_box = xp.ones_like(ok)
    for k in range(3):
        in_box = in_box & (cand[k] >= lo_t[k] - BOX_TOL) & (cand[k] <= hi_t[k] + BOX_TOL)
    primal = in_box & (worst >= -tol)
    infeasible = ~xp.any(primal, axis=0)
    # KKT points first; if rounding left none (a degenerate vertex), the cheapest feasible point.
    kkt = primal & ok
    feasible = xp.where(xp.any(kkt, axis=0), kkt, primal)
    cost = (cand[0] - u0[0]) ** 2 + (cand[1] - u0[1]) ** 2 + (cand[2] - u0[2]) ** 2
    cost = xp.where(feasible, cost, xp.inf)
    # argmin by hand: XLA's fused variadic argmin reduce was ~20x slower than min + compare.
    order = xp.asarray(np.arange(count, dtype=np.int32))[:, None]
    best = xp.min(xp.where(cost == xp.min(cost, axis=0), order, count), axis=0)
    chosen = order == xp.minimum(best, count - 1)
    return [xp.sum(xp.where(chosen, cand[k], 0.0), axis=0) for k in range(3)], infeasible, xp.any(kkt, axis=0)


def _core(xp, u0, a_t, b_t, live_t, lo_t, hi_t, target, yield_t, tol, dual_tol, slack_weight, newton_iters):
    """The whole filter in the batch-last layout: u (3, n), infeasible (n,), slack (n,)."""
    ax, ay, az = a_t[0], a_t[1], a_t[2]  # (m, n) each
    hard, infeasible, _ = _exact(xp, u0, ax, ay, az, b_t, live_t, lo_t, hi_t, tol, dual_tol)

    def fallback():
        soft = _soft(xp, (ax, ay, az), b_t, live_t, lo_t, hi_t, target, slack_weight, newton_iters)
        if yield_t is None:
            return soft
        keep = live_t & ~yield_t
        drop = lambda x: xp.where(keep, x, 0.0)  # a yielded row becomes 0·u ≥ −1, like a dead one
        firm, still, _ = _exact(xp, xp.stack(soft), drop(ax), drop(ay), drop(az), xp.where(keep, b_t, -1.0), keep,
                             lo_t, hi_t, tol, dual_tol)
        return [xp.where(still, s_, f_) for s_, f_ in zip(soft, firm)]

    soft = _when(xp, xp.any(infeasible), fallback, hard)
    u = xp.stack([xp.where(infeasible, s_, h_) for s_, h_ in zip(soft, hard)])
    slack = xp.maximum(xp.max(xp.where(live_t, b_t - (ax * u[0] + ay * u[1] + az * u[2]), 0.0), axis=0), 0.0)
    return u, infeasible, slack


def _layout(xp, u_nom, a, b, valid, lo, hi, brake, yielding):
    """Unit rows, dead rows neutralised, everything batch-last: the arguments of `_core`."""
    lead, m = u_nom.shape[:-1], a.shape[-2]
    n = int(np.prod(lead)) if lead else 1
    norm2 = xp.sum(a * a, axis=-1)
    live = valid & (norm2 > 1e-18)
    scale = xp.sqrt(xp.where(live, norm2, 1.0))  # guarded: a dead row must not poison gradients
    # A dead row becomes 0·u ≥ −1: always satisfied, never active.
    a_unit = xp.where(live[..., None], a / scale[..., None], 0.0)
    b_unit = xp.where(live, b / scale, -1.0)
    flat = lambda x, tail: xp.reshape(x, (n,) + tail)
    u0 = flat(u_nom, (3,)).T
    target = xp.zeros_like(u0) if brake is None else flat(brake, (3,)).T
    yield_t = None if yielding is None else flat(yielding, (m,)).T
    return (u0, xp.transpose(flat(a_unit, (m, 3)), (2, 1, 0)), flat(b_unit, (m,)).T, flat(live, (m,)).T,
            flat(lo, (3,)).T, flat(hi, (3,)).T, target, yield_t)


def _result(xp, u, infeasible, slack, u_nom) -> QPSolution:
    lead = u_nom.shape[:-1]
    return QPSolution(u=xp.reshape(u.T, lead + (3,)).astype(u_nom.dtype), infeasible=xp.reshape(infeasible, lead),
                      slack=xp.reshape(slack, lead).astype(u_nom.dtype))


def solve(xp, u_nom, a, b, valid, lo, hi, brake=None, yielding=None, tol: float = 1e-6,
          dual_tol: float = 1e-5, slack_weight: float = 1e4, newton_iters: int = 16) -> QPSolution:
    """Filter u_nom (..., 3) through barrier rows a (..., m, 3), b (..., m) where valid (..., m),
    and the box lo ≤ u ≤ hi (..., 3), with lo ≤ hi. Differentiable under JAX.

    Where that has no solution: the softened problem toward `brake` (..., 3; default 0, hover),
    and then, if `yielding` (..., m) marks rows that may be given up first, the exact projection
    of that answer onto the other rows, so that only the yielding rows are violated when that
    is possible.
    """
    args = _layout(xp, u_nom, a, b, valid, lo, hi, brake, yielding)
    return _result(xp, *_core(xp, *args, tol, dual_tol, slack_weight, newton_iters), u_nom)


def solve_sparse(xp, u_nom, a, b, valid, lo, hi, brake=None, yielding=None, skip=None, capacity: float = 0.09,
                 tol: float = 1e-6, dual_tol: float = 1e-5, slack_weight: float = 1e4,
                 newton_iters: int = 16) -> QPSolution:
    """`solve`, same answers, for batches where most nominal commands, once clipped to the box,
    satisfy every barrier row: that clipped command is then the optimum (it is the optimum over the
    box alone, and it lies in the smaller feasible set), so only the others are solved, gathered in
    chunks of `capacity` × batch. Those are solved in two passes: first over the active sets with
    at most one barrier row (under half the candidates; most problems end there), then in full
    for the few left. Forward only (JAX cannot differentiate its loops); the environment's path.

    skip (...,): problems whose answer nobody uses (drones that no longer fly): not solved, their
    answer is the clipped command, and they are not flagged infeasible.
    """
    args = _layout(xp, u_nom, a, b, valid, lo, hi, brake, yielding)
    u0, a_t, b_t, live_t, lo_t, hi_t, target, yield_t = args
    n = u0.shape[-1]
    # A drone near the floor, a wall or its speed limit leaves the box often while no barrier
    # binds (a landing drone on most steps): those need no solve.
    u_box = xp.clip(u0, lo_t, hi_t)
    need = ~xp.all(xp.where(live_t, _dot(a_t, u_box) - b_t, 0.0) >= 0.0, axis=0)
    if skip is not None:
        need = need & ~xp.reshape(skip, (n,))
    rest = (tol, dual_tol, slack_weight, newton_iters)

    def first(sub):  # -> (u, infeasible, slack), and which of them are settled
        u, _, settled = _exact(xp, sub(u0), *sub(a_t), sub(b_t), sub(live_t), sub(lo_t), sub(hi_t), tol, dual_tol,
                               most=1)
        zero = xp.zeros_like(u[0])
        return (xp.stack(u), zero > 0, zero), settled

    def second(sub):
        return _core(xp, *[None if x is None else sub(x) for x in args], *rest), None

    carry = (u_box, xp.zeros((n,), bool), xp.zeros((n,), dtype=u0.dtype))
    carry, left = _gathered(xp, need, capacity, first, carry)
    carry, _ = _gathered(xp, left, capacity, second, carry)
    return _result(xp, *carry, u_nom)


def _gathered(xp, need, capacity: float, solve_cols, carry):
    """Solve the problems marked in `need` (n,), gathered into chunks, and write their answers
    into `carry` = (u (3, n), infeasible (n,), slack (n,)). solve_cols(sub) solves the problems
    that `sub` gathers from a batch-last array and returns (answers, settled or None); only
    settled answers are written. Returns the carry and the problems still unsettled."""
    n = need.shape[-1]
    if xp is np:
        cols = np.flatnonzero(need)
        left = np.zeros(n, bool)
        if cols.size:
            answers, settled = solve_cols(lambda x: x[..., cols])
            done = cols if settled is None else cols[settled]
            keep = slice(None) if settled is None else settled
            for dst, val in zip(carry, answers):
                dst[..., done] = val[..., keep]
            left[cols] = False if settled is None else ~settled
        return carry, left
    import jax

    k = max(1, min(n, int(np.ceil(capacity * n))))
    order = xp.argsort(~need, stable=True)  # the problems to solve first
    count = xp.sum(need)
    padded = xp.concatenate([order, xp.full((k,), n, order.dtype)])  # index n: nothing to write

    def chunk(i, state):
        carry, left = state
        cols = jax.lax.dynamic_slice_in_dim(padded, i * k, k)
        # The last chunk's tail holds problems that need no solve: written back, a skipped one
        # would take the solved answer instead of its own.
        cols = xp.where(i * k + xp.arange(k) < count, cols, n)
        src = xp.minimum(cols, n - 1)
        answers, settled = solve_cols(lambda x: x[..., src])
        if settled is not None:
            left = left.at[cols].set(~settled, mode="drop")
            cols = xp.where(settled, cols, n)
        carry = tuple(dst.at[..., cols].set(val, mode="drop") for dst, val in zip(carry, answers))
        return carry, left

    return jax.lax.fori_loop(0, (count + k - 1) // k, chunk, (carry, xp.zeros((n,), bool)))
