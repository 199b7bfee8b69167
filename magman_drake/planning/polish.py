"""Windowed repair of a nearly feasible fine-grid trajectory (large multi-ball problems).

The planner solves big problems on a coarse grid first (forces held 30-60 ms)
and refines that solution exactly onto the 10 ms grid (:func:`~magman_drake.
planner.refine_solution`).  The refined trajectory satisfies the dynamics, the
boundary states, the plate and, up to the knot margin, the keep-out
constraints; what it misses is the force model ``u = G(x) v`` at the new
knots between the coarse ones, where a coil that was saturated on the coarse
grid cannot give the held force at the intermediate positions.

Re-solving the whole fine problem costs seconds per SCP iteration for eight
balls (about 32k variables).  The defects are local, so instead:

1. the activations are re-allocated per knot (the minimum-current allocation, bounded
   least squares where that fails) where the repeated coarse activations do not give the
   held force (skipped when they already are that allocation);
2. the knots that still violate a constraint family are grouped into windows
   (``pad`` knots either side, overlapping windows merged); a merged window longer than
   ``max_knots`` intervals is cut into chunks solved one after the other, each cut at the
   knot whose neighbourhood violates least (its state is kept: the end of one chunk and the
   start of the next);
3. each window is a fixed-horizon NLP of its own, every ball a variable, the
   states at the window's ends fixed to the current trajectory, solved by the
   SCP from the current trajectory; its solution is spliced in.  A window that
   fails is widened (x2) and retried, up to the whole horizon.

The result satisfies every family on every knot (it is checked on the whole
trajectory with :func:`~magman_drake.planning.nlp.evaluate`); its cost is that of the
coarse optimum, locally changed, so it can be a little above the full fine
optimum.  The SCP on a window is the same code as on the whole problem.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from magman_drake.planning.knot_allocation import min_current_allocation
from magman_drake.planning.nlp import (DEFAULT_TOLERANCES, Guess, NlpProblem, NlpSolution, StopReason, cost_si,
                                       evaluate, feasible, initial_activations)

log = logging.getLogger(__name__)

WINDOW_PAD_KNOTS = 12      # knots either side of a violating knot
WINDOW_MAX_WIDENINGS = 4
FORCE_TOL_FRACTION = 0.1   # re-allocate/repair where the defect exceeds this share of the tolerance
# The planner's windows longer than this many knot intervals are cut into chunks (window_polish's
# max_knots): on 16 balls permuted on 8 x 8 the merged window of knots 15-200 took 78 s for 5 SCP
# iterations; cut into 11 chunks of 6-23 intervals each converged in 0.1-3 s (17 s in all).
WINDOW_MAX_KNOTS = 24


def knot_violations(problem: NlpProblem, x, u, v) -> np.ndarray:
    """Per knot n (N,), the worst violation ratio (violation / tolerance) of the
    force model (knots 0..N-2), separation and clearance (interior knots); > 1 violates."""
    p = problem.platform
    N = problem.num_knots
    r = x[:, :, [0, 2]]
    out = np.zeros(N)
    G = p.G(r[:-1].reshape(-1, 2), problem.coils).reshape(N - 1, problem.M, 2, problem.K)
    fm = np.max(np.abs(u - np.einsum("nmak,nk->nma", G, v)), axis=(1, 2))
    out[:-1] = fm / DEFAULT_TOLERANCES["force_model"]
    for i, j in problem.pairs:
        d = np.linalg.norm(r[:, i] - r[:, j], axis=-1)
        out = np.maximum(out, (problem.separation_m - d) / DEFAULT_TOLERANCES["separation"])
    cc, rads = problem.all_circles()
    for c, rad in enumerate(rads):
        d = np.linalg.norm(r - cc[:, None, c], axis=-1) - rad
        out = np.maximum(out, np.max(problem.clearance_m - d, axis=1) / DEFAULT_TOLERANCES["clearance"])
    return out


def reallocate(problem: NlpProblem, x, u, v, threshold: float = FORCE_TOL_FRACTION) -> np.ndarray:
    """v with the knots whose force-model defect exceeds ``threshold`` x tolerance
    re-allocated when that lowers their defect: the per-knot minimum-current activations
    that give the held forces (:func:`~magman_drake.planning.knot_allocation.min_current_allocation`;
    its elastic QP where the coils cannot), or, if that fails, bounded least squares
    (:func:`~magman_drake.planning.nlp.initial_activations` without regularisation).
    Returns (N-1, K')."""

    p = problem.platform
    N = problem.num_knots
    r = x[:-1][:, :, [0, 2]]
    G = p.G(r.reshape(-1, 2), problem.coils).reshape(N - 1, problem.M, 2, problem.K)
    v = np.where(problem.knot_mask, np.clip(v, 0.0, problem.v_max), 0.0)
    defect = np.max(np.abs(u - np.einsum("nmak,nk->nma", G, v)), axis=(1, 2))
    bad = np.flatnonzero(defect > threshold * DEFAULT_TOLERANCES["force_model"])
    if bad.size == 0:
        return v
    rows = bad if bad.size > 1 else np.repeat(bad, 2)  # a problem has 3 knots at least
    sub = dataclasses.replace(problem, num_knots=rows.size + 1, moving_circles=None,
                              ball_coils=None if problem.ball_coils is None else problem.ball_coils[rows])
    xs = np.concatenate([x[rows], x[-1:]])
    a = min_current_allocation(sub, xs, u[rows])
    vb = a.v[:bad.size] if a.success else initial_activations(sub, xs, u[rows], regularisation=0.0)[:bad.size]
    new = np.max(np.abs(u[bad] - np.einsum("nmak,nk->nma", G[bad], vb)), axis=(1, 2))
    better = new < defect[bad]
    v[bad[better]] = vb[better]
    return v


def _windows(bad: np.ndarray, pad: int, N: int) -> list[tuple[int, int]]:
    """Merged knot windows [a, b] covering each bad knot with ``pad`` knots either side."""
    out = []
    for n in np.flatnonzero(bad):
        a, b = max(0, n - pad), min(N - 1, n + pad + 1)
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def _chunks(windows: list[tuple[int, int]], ratio: np.ndarray, max_knots: int | None) -> list[tuple[int, int]]:
    """``windows`` with each one longer than ``max_knots`` intervals cut into consecutive chunks
    [a, c], [c, ...]: each cut c is, among the knots a + max_knots // 2 .. a + max_knots, the one
    whose worst violation ratio over c-1..c+1 is least (the latest of equals); None: no cuts."""
    if max_knots is None:
        return list(windows)
    if max_knots < 2:
        raise ValueError(f"max_knots must be at least 2, got {max_knots}")
    out = []
    for a, b in windows:
        while b - a > max_knots:
            cands = np.arange(a + max_knots // 2, a + max_knots + 1)
            score = np.array([ratio[c - 1:c + 2].max() for c in cands])
            c = int(cands[np.flatnonzero(score == score.min())[-1]])
            out.append((a, c))
            a = c
        out.append((a, b))
    return out


def window_polish(problem: NlpProblem, guess: Guess, solve_window, pad: int = WINDOW_PAD_KNOTS,
                  allocated: bool = False, max_knots: int | None = None) -> NlpSolution:
    """Repair ``guess`` (dynamically exact on the problem's grid, e.g. a refined coarse
    solution) window by window (module docstring).

    Args:
        problem: the fine fixed-horizon problem (its coil sets are used for the windows).
        guess: x (N, M, 4), u (N-1, M, 2), v (N-1, K') [SI], T.
        solve_window: callable (NlpProblem, Guess) -> NlpSolution (the SCP).
        pad: initial knots either side of a violating knot.
        allocated: ``guess.v`` is already every knot's minimum-current allocation
            (:func:`~magman_drake.planning.knot_allocation.min_current_allocation` of
            ``guess``'s states and forces): step 1 would compute the same again and is skipped.
        max_knots: merged windows longer than this many knot intervals are cut into chunks
            (:func:`_chunks`; None: never).
    Returns:
        NlpSolution on the whole grid; ``success`` only if every family holds on every
        knot; ``status`` says how many windows were solved and, on failure, which did not;
        ``windows``: the (first, last) knots of each window solved and spliced in.
    """
    t0 = time.perf_counter()
    N = problem.num_knots
    T = guess.T if guess.T is not None else problem.horizon
    h = T / (N - 1)
    x, u = np.array(guess.x, float), np.array(guess.u, float)
    v = guess.v if guess.v is not None else np.zeros((N - 1, problem.K))
    v = np.array(v, float) if allocated else reallocate(problem, x, u, v)
    iterations, solved, failed, stops = 0, [], [], []
    ratio = knot_violations(problem, x, u, v)
    merged = _windows(ratio > 1.0, pad, N)
    windows = _chunks(merged, ratio, max_knots)
    log.info(f"  window repair: {int(np.sum(ratio > 1.0))} knot(s) violate a constraint, "
             f"{len(merged)} window(s) of +-{pad} knots"
             + (f", cut into {len(windows)} of at most {max_knots} intervals" if len(windows) > len(merged) else ""))
    for a, b in windows:
        lo, hi, width = a, b, pad
        for attempt in range(WINDOW_MAX_WIDENINGS + 1):
            if not np.any(knot_violations(problem, x, u, v)[lo:hi + 1] > 1.0):
                break  # fixed by a neighbouring window
            moving = None if problem.moving_circles is None else problem.moving_circles[lo:hi + 1]
            sub = dataclasses.replace(problem, x_start=x[lo].copy(), x_goal=x[hi].copy(),
                                      num_knots=hi - lo + 1, horizon=(hi - lo) * h, ball_coils=None,
                                      moving_circles=moving).with_coil_sets(x[lo:hi + 1])
            sol = solve_window(sub, Guess(x=x[lo:hi + 1].copy(), u=u[lo:hi].copy(), v=v[lo:hi].copy(),
                                          T=(hi - lo) * h))
            iterations += sol.iterations
            log.info(f"  window knots {lo}-{hi}: {sol.status}, {sol.iterations} it, {sol.wall_time_s:.2f} s")
            stops.append((StopReason(sol.stop), bool(sol.success)))
            if sol.success:
                x[lo:hi + 1], u[lo:hi], v[lo:hi] = sol.x, sol.u, sol.v
                solved.append((lo, hi))
                break
            width *= 2
            if lo == 0 and hi == N - 1:
                failed.append((a, b))
                break
            lo, hi = max(0, a - width), min(N - 1, b + width)
        else:
            failed.append((a, b))
    viol = evaluate(problem, x, u, v, T)
    ok = feasible(viol) and not failed
    status = (f"converged (window repair: {len(solved)} window(s))" if ok else
              f"window repair failed at knots {', '.join(f'{a}-{b}' for a, b in failed) or 'after splicing'}")
    # why it stopped, as its windows did: converged only if every window spliced in converged
    spliced = [st for st, good in stops if good]
    stop = (StopReason.TIME_LIMIT if any(st == StopReason.TIME_LIMIT for st, _ in stops)
            else StopReason.INFEASIBLE if not ok
            else StopReason.CONVERGED if all(st == StopReason.CONVERGED for st in spliced) else StopReason.FEASIBLE)
    out = NlpSolution(x=x, u=u, v=v, T=T, solver="scp/windows", status=status, success=ok, stop=stop,
                      iterations=iterations, wall_time_s=time.perf_counter() - t0,
                      cost=cost_si(problem, x, u, v, T), violations=viol, ball_coils=problem.ball_coils,
                      windows=solved)
    return out
