"""Replanning benchmark: time from a trigger to a verified new plan, for 1, 4 and 8 balls.

For each case the scenario is planned once; then at several times along that plan one
ball is displaced (a push: 6 mm sideways, 40 mm/s) and the replanner plans from the
pushed state to the goals (:func:`~magman_drake.planning.replan.plan_and_verify`: the
planner, then the independent check).  The wall time of each request, from the trigger
to the verified plan, is reported as median and 95th percentile with the share of
requests that gave a verified plan, and the median SCP iterations of the verified ones;
each case twice, planned cold (the scenario's ``plan.init``) and warm-started from the
rest of the plan (:func:`~magman_drake.planning.replan.warm_start`).  Targets: 1 ball
under 50 ms and 8 balls under 500 ms at p95.

Cases: ``simple`` (1 ball, no obstacle), ``four_balls_current`` (4 balls, current cost, a
central obstacle), ``thesis_eight_balls`` (8 balls, the thesis's swap).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from magman_drake.config import ReplanConfig
from magman_drake.model.platform import Platform
from magman_drake.planning import planner
from magman_drake.planning.replan import Replanner
from magman_drake.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
CASES = (("1 ball", "simple.yaml"), ("4 balls", "four_balls_current.yaml"), ("8 balls", "thesis_eight_balls.yaml"))
PERIOD_S = 0.01
PUSH_M, PUSH_MPS = 0.006, 0.04


def _requests(trajectory, n: int, rng):
    """n (time [s], pushed states (M, 4), pushed ball) spread over the first 70 % of the plan."""
    out = []
    for t in np.linspace(0.1, 0.7, n) * trajectory.duration:
        t = round(t / PERIOD_S) * PERIOD_S
        state = trajectory.reference_at(t)[0].copy()
        b = int(rng.integers(trajectory.num_balls))
        angle = rng.uniform(0, 2 * np.pi)
        state[b, 0] += PUSH_M * np.cos(angle)
        state[b, 2] += PUSH_M * np.sin(angle)
        state[b, 1] += PUSH_MPS * np.cos(angle)
        state[b, 3] += PUSH_MPS * np.sin(angle)
        out.append((t, state, b))
    return out


def case_rows(label: str, file: str, repeats: int) -> list[dict]:
    """The rows of one case: cold and warm-started replans of the same requests."""
    scen = load_scenario(SCENARIOS / file)
    platform = Platform(scen.platform_params())
    first = planner.plan(scen, platform, period_s=PERIOD_S).trajectory
    out = []
    for mode in ("cold", "warm"):
        rp = Replanner(scen, platform, PERIOD_S, ReplanConfig(enabled=True), blocking=True, warm=mode == "warm")
        times, iters, ok = [], [], 0
        for t, state, b in _requests(first, repeats, np.random.default_rng(7)):
            rec = rp.request(t, state, first, f"ball {b} pushed")
            t0 = time.perf_counter()
            new = rp.poll(rec.start_s)
            times.append(time.perf_counter() - t0 if np.isnan(rec.wall_time_s) else rec.wall_time_s)
            if new is not None:
                ok += 1
                iters.append(new.report.get("iterations", np.nan))
        rp.close()
        ms = np.array(times) * 1e3
        case = f"replan/{label} {mode} ({scen.name})"
        out += [{"case": case, "metric": "trigger_to_verified_p50", "value": float(np.median(ms)), "unit": "ms"},
                {"case": case, "metric": "trigger_to_verified_p95", "value": float(np.percentile(ms, 95)),
                 "unit": "ms"},
                {"case": case, "metric": "verified", "value": ok / len(times), "unit": "share"},
                {"case": case, "metric": "scp_iterations_p50", "value": float(np.median(iters)) if iters else np.nan,
                 "unit": ""},
                {"case": case, "metric": "requests", "value": len(times), "unit": ""}]
    return out


def rows(quick: bool = False) -> list[dict]:
    """Rows per case; ``quick``: 3 requests and the 1- and 4-ball cases only."""
    out = []
    for label, file in CASES[:2] if quick else CASES:
        out += case_rows(label, file, 3 if quick else 8)
    return out
