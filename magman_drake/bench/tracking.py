"""Tracking benchmark: per thesis scenario and fix, on the realistic plant.

``rows(quick)`` returns ``{"case": "<scenario>/<fix>", "metric", "value", "unit"}`` rows:
``rms_mm`` (mean over seeds of the RMS position error), ``rms_worst_seed_mm``, ``max_mm`` (largest
error over every seed), ``success_rate`` (share of seeds with no collision,
final error < 2 mm and maximal error < 5 mm, study.run_succeeded),
``collisions`` (seeds with a collision), ``horizon`` (planned T) and, for the
MPC fixes, ``mpc_solve_p95`` (ms, every period of every seed).  A scenario
whose plan fails gets one row ``plan_failed`` with the planner's message.

``MPC_PERIOD_CASE`` (``thesis_eight_balls/mpc_period``, in quick runs too) times the MPC of
one control period for all eight balls (:func:`mpc_period_rows`): one closed-loop run of the
eight-ball plan with the MPC on the realistic plant (seed 0), then :func:`mpc_replay_side_by_side`
re-solving every logged period (1 pass quick, 3 full) with the MPC's solver and, interleaved
period by period, with it unbounded and with the previous one (:func:`mpc_replay_side_by_side`).
Rows ``mpc_period_{wall,cpu}_{median,p95,p99,max}`` (ms, the replay with the MPC's solver: wall
and process CPU time per period), ``mpc_period_cpu_unbounded_{...}`` (ms, without
``tracker.mpc_max_rounds``), ``mpc_period_cpu_pivoting_{...}`` (ms, the previous solver),
``mpc_period_loop_{median,p95,p99,max}`` (ms, the closed loop's own wall time per period, which
includes the reference lookup) and ``mpc_lqr_fallback_share`` (% of the replay's ball-periods
that got the LQR law, out of rounds).  Target: p99 under 5 ms of the 10 ms period.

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
from magman_drake.config import load_system_config, without_replanning
from magman_drake.control.tracker import MpcProblem
from magman_drake.model.platform import Platform
from magman_drake.study.fixes import SYSTEMS_DIR

# the first row: these runs measure the thesis's open loop
OPEN_LOOP_ROW = {"case": "tracking (all cases)", "metric": "replanning", "value": "off",
                 "unit": "the thesis's open loop"}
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


MPC_PERIOD_CASE = "thesis_eight_balls/mpc_period"


def _percentile_rows(prefix: str, times_s) -> list[dict]:
    import numpy as np

    q = np.percentile(np.asarray(times_s) * 1e3, [50, 95, 99, 100])
    return [{"case": MPC_PERIOD_CASE, "metric": f"{prefix}_{name}", "value": float(v), "unit": "ms"}
            for name, v in zip(("median", "p95", "p99", "max"), q)]


REPLAY_METHODS = {"racing": ("racing", None), "unbounded": ("racing", 0), "pivoting": ("pivoting", 0)}


def mpc_replay_side_by_side(traj, log, platform, config, passes: int = 1,
                            methods=("racing", "unbounded", "pivoting")) -> dict:
    """``study.mpc_replay_times`` for several MPC solvers in one run: every logged period
    re-solved by each in turn (the order alternating from period to period), each with its own
    warm starts.  The solvers (REPLAY_METHODS): ``racing``, the MPC as configured (racing
    restarts, ``tracker.mpc_max_rounds``); ``unbounded``, the same without the round bound;
    ``pivoting``, the block pivoting alone, unbounded (the previous solver).  Returns
    {method: {"wall_s": [...], "cpu_s": [...], "fallbacks": ball-periods that got the LQR law,
    "ball_periods": ball-periods solved}}."""
    import dataclasses
    import time

    import numpy as np


    ts, H = config.control_period_s, config.tracker.mpc_horizon_steps
    probs = {}
    for m in methods:
        qp_method, rounds = REPLAY_METHODS[m]
        tracker = config.tracker if rounds is None else dataclasses.replace(config.tracker, mpc_max_rounds=rounds)
        probs[m] = MpcProblem(platform, ts, tracker, H, neighbourhood_radius_m=config.allocator.neighbourhood_radius_m,
                              regularization=config.allocator.regularization)
        probs[m].qp_method = qp_method
    out = {m: {"wall_s": [], "cpu_s": []} for m in methods}
    xhat = np.asarray(log["x_hat"])
    for p in range(passes):
        for prob in probs.values():
            prob._warm.clear()
        for k, t in enumerate(np.asarray(log["t"])):
            refs = [traj.reference_at(t + j * ts) for j in range(H + 1)]
            xr, ur = np.array([r[0] for r in refs]), np.array([r[1] for r in refs[:H]])
            for m in (methods if (k + p) % 2 == 0 else methods[::-1]):
                w0, c0 = time.perf_counter(), time.process_time()
                probs[m].solve_all(xhat[k], xr, ur)
                out[m]["wall_s"].append(time.perf_counter() - w0)
                out[m]["cpu_s"].append(time.process_time() - c0)
    for m in methods:
        out[m].update(fallbacks=probs[m].fallbacks, ball_periods=passes * len(log["t"]) * (xhat[0].size // 4))
    return out


def mpc_period_rows(passes: int) -> list[dict]:
    """Per-period MPC solve times for the eight balls of thesis_eight_balls (see the module doc)."""
    import dataclasses


    scen = study.scenario_named("thesis_eight_balls")
    cfg = without_replanning(load_system_config(str(SYSTEMS_DIR / "realistic.yaml")))
    cfg = dataclasses.replace(cfg, tracker=dataclasses.replace(cfg.tracker, kind="mpc"))
    params = scen.platform_params(cfg.platform)
    traj, info = study.cached_plan(scen, {}, params, cfg.control_period_s, cache_dir())
    if traj is None:
        return [{"case": MPC_PERIOD_CASE, "metric": "plan_failed", "value": info["error"], "unit": ""}]
    platform = Platform(params)
    _, log, loop_s = study.simulate(traj, cfg, platform, scen)
    rep = mpc_replay_side_by_side(traj, log, platform, cfg, passes)
    racing = rep["racing"]
    return (_percentile_rows("mpc_period_wall", racing["wall_s"])
            + _percentile_rows("mpc_period_cpu", racing["cpu_s"])
            + _percentile_rows("mpc_period_cpu_unbounded", rep["unbounded"]["cpu_s"])
            + _percentile_rows("mpc_period_cpu_pivoting", rep["pivoting"]["cpu_s"])
            + _percentile_rows("mpc_period_loop", loop_s)
            + [{"case": MPC_PERIOD_CASE, "metric": "mpc_lqr_fallback_share",
                "value": 100.0 * racing["fallbacks"] / max(racing["ball_periods"], 1),
                "unit": f"% of ball-periods (QP unsolved in {cfg.tracker.mpc_max_rounds} rounds)"}])


def rows(quick: bool = False) -> list[dict]:
    """The rows of the module docstring, first one saying that replanning is off (the thesis's
    open loop: study.run_study and :func:`mpc_period_rows` switch it off)."""
    out = [OPEN_LOOP_ROW] + mpc_period_rows(1 if quick else 3)
    scenarios = QUICK_SCENARIOS if quick else FULL_SCENARIOS
    fixes = QUICK_FIXES if quick else FULL_FIXES
    res = study.run_study(scenarios, fixes, QUICK_SEEDS if quick else FULL_SEEDS, cache_dir(),
                          plants=("realistic",), keep_logs=False, progress_bar=True, **engine_options())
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
