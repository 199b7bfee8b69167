"""Tracking benchmark: per thesis scenario and fix, on the realistic plant.

``rows(quick)`` returns ``{"case": "<scenario>/<fix>", "metric", "value", "unit"}`` rows:
``rms_mm`` (mean over seeds of the RMS position error), ``rms_worst_seed_mm``, ``max_mm`` (largest
error over every seed), ``success_rate`` (share of seeds with no collision,
final error < 2 mm and maximal error < 5 mm, study.run_succeeded),
``collisions`` (seeds with a collision), ``horizon`` (planned T) and, for the
MPC fixes, ``mpc_solve_p95`` (ms, every period of every seed).  A scenario
whose plan fails gets one row ``plan_failed`` with the planner's message.

Plans are cached (study.cached_plan) in ``$MAGMAN_STUDY_CACHE`` or the system
temporary directory, keyed by the scenario file, plan settings and planner
sources, so a repeated run only simulates.

The runs are parallel (study.run_study): a local process pool of ``$MAGMAN_WORKERS`` (default
os.cpu_count(); 1 is serial) or the Dask scheduler at ``$MAGMAN_CLUSTER``; ``magman bench --workers
N --cluster ADDRESS`` sets them.  The rows do not depend on either.

Targets: thesis_min_time tracked with under 2 mm RMS on the
realistic plant, and the eight-ball swap without collision on every seed.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from magman_drake import study

QUICK_SCENARIOS = ("thesis_simple_current", "thesis_min_time")
QUICK_FIXES = ("baseline", "headroom", "headroom_0.5", "all")
QUICK_SEEDS = 2
FULL_SCENARIOS = ("thesis_simple_current", "thesis_simple_force", "thesis_min_time", "thesis_complex",
                  "thesis_eta_straight_0", "thesis_eta_straight_01", "thesis_eta_s_0", "thesis_eta_s_01",
                  "thesis_eight_balls")
FULL_FIXES = ("baseline", "headroom", "headroom_0.5", "identified", "kalman", "mpc", "headroom+mpc", "all")
FULL_SEEDS = 5


def cache_dir() -> Path:
    return Path(os.environ.get("MAGMAN_STUDY_CACHE") or Path(tempfile.gettempdir()) / "magman_study_cache")


def engine_options() -> dict:
    """``workers`` and ``cluster`` of study.run_study from ``$MAGMAN_WORKERS`` / ``$MAGMAN_CLUSTER``."""
    w = os.environ.get("MAGMAN_WORKERS", "").strip()
    try:
        workers = int(w) if w else None
    except ValueError:
        raise study.StudyError(f"MAGMAN_WORKERS must be an integer >= 1, got {w!r}") from None
    return {"workers": workers, "cluster": os.environ.get("MAGMAN_CLUSTER", "").strip() or None}


def rows(quick: bool = False) -> list[dict]:
    scenarios = QUICK_SCENARIOS if quick else FULL_SCENARIOS
    fixes = QUICK_FIXES if quick else FULL_FIXES
    res = study.run_study(scenarios, fixes, QUICK_SEEDS if quick else FULL_SEEDS, cache_dir(),
                          plants=("realistic",), keep_logs=False, progress_bar=True, **engine_options())
    out = []
    for r in res.summary:
        case = f"{r['scenario']}/{r['fix']}"
        if r["plan_error"]:
            out.append({"case": case, "metric": "plan_failed", "value": r["plan_error"], "unit": ""})
            continue
        out += [
            {"case": case, "metric": "rms_mm", "value": r["rms_mean_m"] * 1e3, "unit": "mm"},
            {"case": case, "metric": "rms_worst_seed_mm", "value": r["rms_max_m"] * 1e3, "unit": "mm"},
            {"case": case, "metric": "max_mm", "value": r["max_error_m"] * 1e3, "unit": "mm"},
            {"case": case, "metric": "success_rate", "value": r["success_rate"], "unit": f"fraction of {r['runs']} seeds"},
            {"case": case, "metric": "collisions", "value": r["collisions"], "unit": "seeds"},
            {"case": case, "metric": "horizon", "value": r["horizon_s"], "unit": "s"},
        ]
        if "mpc_solve_p95_s" in r:
            out.append({"case": case, "metric": "mpc_solve_p95", "value": r["mpc_solve_p95_s"] * 1e3, "unit": "ms"})
    return out
