"""Planner benchmark: wall time, iterations, cost and status per thesis scenario and solver.

``rows(quick)`` returns a list of ``{"case", "metric", "value", "unit"}``
dicts.  Quick mode runs a few scenarios once (well under a minute on two
cores); the full mode runs every bundled ``scenarios/thesis_*.yaml`` with
the SCP default (median of 3) and the simple tasks also with IPOPT.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from .planner import PlanningError, plan
from .scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"

QUICK = [("thesis_simple_force", "scp"), ("thesis_simple_current", "scp"),
         ("thesis_env1_rrt", "scp"), ("thesis_min_time", "scp")]


def _cases(quick: bool):
    if quick:
        return QUICK
    cases = [(p.stem, "scp") for p in sorted(SCENARIOS.glob("thesis_*.yaml"))]
    cases += [("thesis_simple_force", "ipopt"), ("thesis_simple_current", "ipopt")]
    return cases


def run_case(name: str, solver: str):
    """One planning run: (wall time [s], report dict or None, error message or None)."""
    scen = load_scenario(SCENARIOS / f"{name}.yaml")
    scen.plan.solver = solver
    t0 = time.perf_counter()
    try:
        res = plan(scen)
        return time.perf_counter() - t0, res.report, None
    except PlanningError as e:
        return time.perf_counter() - t0, e.report, str(e)


def rows(quick: bool) -> list[dict]:
    out = []
    repeats = 1 if quick else 3
    for name, solver in _cases(quick):
        case = f"{name}/{solver}"
        times, rep, err = [], None, None
        for _ in range(repeats):
            wall, rep, err = run_case(name, solver)
            times.append(wall)
        rep = rep or {}
        out.append({"case": case, "metric": "wall_time", "value": statistics.median(times), "unit": "s"})
        out.append({"case": case, "metric": "iterations", "value": rep.get("iterations"), "unit": "1"})
        out.append({"case": case, "metric": "cost", "value": rep.get("cost"), "unit": "SI"})
        out.append({"case": case, "metric": "num_coils", "value": rep.get("num_coils"), "unit": "1"})
        out.append({"case": case, "metric": "status", "value": 0 if err else 1, "unit": "1 = success"})
        if rep.get("horizon_s") is not None:
            out.append({"case": case, "metric": "horizon", "value": rep.get("horizon_s"), "unit": "s"})
    return out


if __name__ == "__main__":  # pragma: no cover
    import sys
    for r in rows("--full" not in sys.argv):
        print(f"{r['case']:40s} {r['metric']:12s} {r['value']!s:>14} {r['unit']}")
