"""Allocator benchmark: QP solve time per control step (thesis 1.2.3, eq. 1.17).

Cases (platform defaults, lambda = 1e-6, neighbourhood radius 60 mm):

* random configurations (fresh positions and forces every solve, no warm
  start): 1 ball, 8 balls spread over the plate (uniform, >= 30 mm apart),
  desired forces 0.02-0.05 N in random directions;
* 8 balls along smooth paths at the 10 ms period, warm-started from the
  previous step's activations (what :class:`QpAllocator` does);
* (not with ``quick``) the same random 8-ball set through the alternative
  solvers: SciPy BVLS, Drake OSQP, Drake Clarabel.

Times are wall-clock per :meth:`Allocator.solve` call (all groups' QPs plus
building G and the neighbourhoods), in ms, and as % of the control period.
"""

from __future__ import annotations

import time

import numpy as np

from magman_drake.control.allocator import Allocator
from magman_drake.model.platform import Platform

PERIOD_S = 0.01


def _spread(platform, M, rng, min_sep=0.03, inset=0.012):
    lo, hi = platform.plate_min + inset, platform.plate_max - inset
    while True:
        r = rng.uniform(lo, hi, size=(M, 2))
        d = np.linalg.norm(r[:, None] - r[None], axis=-1) + np.eye(M)
        if M == 1 or d.min() > min_sep:
            return r


def _forces(M, rng):
    a = rng.uniform(0.0, 2.0 * np.pi, M)
    m = rng.uniform(0.02, 0.05, M)
    return np.column_stack([m * np.cos(a), m * np.sin(a)])


def random_cases(platform, M, n, seed=0):
    rng = np.random.default_rng(seed)
    return [(_spread(platform, M, rng), _forces(M, rng)) for _ in range(n)]


def path_cases(platform, M, n, seed=1):
    """n consecutive 10 ms steps: balls on 20 mm circles, forces turning at 1 rad/s-ish."""
    rng = np.random.default_rng(seed)
    centre = _spread(platform, M, rng, min_sep=0.045, inset=0.035)
    phase = rng.uniform(0, 2 * np.pi, M)
    F0 = _forces(M, rng)
    out = []
    for s in range(n):
        t = s * PERIOD_S
        a = phase + 2.0 * t
        r = centre + 0.02 * np.column_stack([np.cos(a), np.sin(a)])
        c, sn = np.cos(1.5 * t), np.sin(1.5 * t)
        F = F0 @ np.array([[c, sn], [-sn, c]])
        out.append((r, F))
    return out


def _time(alloc, cases, warm=False, repeat=1):
    ts, groups, iters = [], [], []
    for _ in range(repeat):
        v = None
        for r, F in cases:
            t0 = time.perf_counter()
            res = alloc.solve(r, F, warm_start=v)
            ts.append(time.perf_counter() - t0)
            if warm:
                v = res.v
            groups.append(len(res.groups))
            iters.extend(res.iterations)
    return np.array(ts) * 1e3, float(np.mean(groups)), float(np.mean(iters))


def _rows_for(case, ts, groups=None, iters=None):
    med, p95 = float(np.median(ts)), float(np.percentile(ts, 95))
    rows = [
        {"case": case, "metric": "median", "value": med, "unit": "ms"},
        {"case": case, "metric": "p95", "value": p95, "unit": "ms"},
        {"case": case, "metric": "median / period", "value": 100.0 * med / (PERIOD_S * 1e3), "unit": "%"},
        {"case": case, "metric": "p95 / period", "value": 100.0 * p95 / (PERIOD_S * 1e3), "unit": "%"},
        {"case": case, "metric": "solves", "value": int(ts.size), "unit": ""},
    ]
    if groups is not None:
        rows.append({"case": case, "metric": "QPs per solve", "value": groups, "unit": ""})
    if iters is not None and iters > 0:
        rows.append({"case": case, "metric": "iterations per QP", "value": iters, "unit": ""})
    return rows


def rows(quick: bool = False) -> list[dict]:
    platform = Platform()
    alloc = Allocator(platform)
    n = 60 if quick else 600
    out = []
    one = random_cases(platform, 1, n, seed=0)
    eight = random_cases(platform, 8, n, seed=0)
    _time(alloc, one[:10])  # warm caches / imports
    for case, cases, warm in (("1 ball, random", one, False),
                              ("8 balls, random", eight, False),
                              ("8 balls, path, warm start", path_cases(platform, 8, n), True)):
        ts, g, it = _time(alloc, cases, warm)
        out += _rows_for(case, ts, g, it)
    if not quick:
        sub = eight[:150]
        for solver in ("bvls", "osqp", "clarabel"):
            other = Allocator(platform, solver=solver)
            _time(other, sub[:5])
            ts, _, _ = _time(other, sub)
            out += _rows_for(f"8 balls, random, {solver}", ts)[:3]
    return out
