"""Platform benchmark: DEPMan's and AcouMan's allocation time per call against their control
periods (40 ms and 20 ms), and DEPMan's per-knot force-model cost for a planner.

Cases:

* DEPMan, cold: one particle at random positions in [0.2, 1.3] mm, random lateral forces in the
  planner's disc (0.9 nN), random starting phases;
* DEPMan, path: one and three particles (400 um apart) moving at ~0.5 mm/s with turning forces,
  every tick warm-started from the last phases (what a per-tick allocator does);
* DEPMan, per knot: :meth:`DepMan.force_jacobians` of one particle (the field's third
  derivatives), the cost a transcription pays per knot and particle;
* AcouMan, path: one and two balls (48 mm apart) with forces in the 13.7 uN disc, model A's
  pressure points and their phases, warm-started.

Times are wall-clock per call in ms (median, p95) and the median as % of the period; "reached"
is the share of calls whose every object got its force (DEP) or pressure (ACU) within the
allocator's tolerance, "max rel. error" the worst relative force / pressure error of a call.
Two balls near the array's edges asking for 0.7 of the disc each (1963 Pa at both points) are
at the edge of what the 64 transducers can do together: some ticks miss by up to 0.4 %.

Scenario rows (:func:`scenario_rows`, the bundled ``scenarios/depman_*.yaml`` and
``acouman_*.yaml`` with their platform's system config, as ``magman sim`` runs them): the plan's
wall time and knots, the closed loop's allocation time per tick (median, p95, as % of the period,
ticks that missed the force) and its tracking error (RMS, final) in the platform's display unit.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from magman_drake.analysis.metrics import allocation_timing, tracking_metrics
from magman_drake.config import load_force_set_system_config
from magman_drake.force_set_loop import ForceSetLoopConfig, build_force_set_loop, run_force_set_loop
from magman_drake.model.platform_variants import default_system, force_set_platform
from magman_drake.planning.force_set import plan_force_set
from magman_drake.planning.force_set_task import ForceSetTask
from magman_drake.scenario import load_scenario

from magman_drake.model.acou_allocation import PressureAllocator, PushAllocator
from magman_drake.model.acouman import AcouMan, AcouPush
from magman_drake.model.dep_allocation import DepAllocator
from magman_drake.model.depman import DepMan


def _rows(case, period_s, ts_s, reached, worst):
    ts = np.asarray(ts_s) * 1e3
    med, p95 = float(np.median(ts)), float(np.percentile(ts, 95))
    return [
        {"case": case, "metric": "median", "value": med, "unit": "ms"},
        {"case": case, "metric": "p95", "value": p95, "unit": "ms"},
        {"case": case, "metric": "median / period", "value": 100.0 * med / (period_s * 1e3), "unit": "%"},
        {"case": case, "metric": "reached", "value": 100.0 * float(np.mean(reached)), "unit": "%"},
        {"case": case, "metric": "max rel. error", "value": float(np.max(worst)), "unit": ""},
        {"case": case, "metric": "calls", "value": int(ts.size), "unit": ""},
    ]


def _turning(F0, t, rate):
    c, s = np.cos(rate * t), np.sin(rate * t)
    return F0 @ np.array([[c, s], [-s, c]])


def dep_cold(model, n, seed=0):
    al = DepAllocator(model, seed=seed)
    rng = np.random.default_rng(seed)
    ts, ok, err = [], [], []
    for _ in range(n):
        r = rng.uniform(200e-6, 1300e-6, (1, 2))
        a = rng.uniform(0, 2 * np.pi)
        F = model.max_lateral_force_n * np.sqrt(rng.uniform(0, 1)) * np.array([[np.cos(a), np.sin(a)]])
        t0 = time.perf_counter()
        res = al.solve(r, F)
        ts.append(time.perf_counter() - t0)
        ok.append(res.success)
        err.append(float(res.relative_error.max()))
    return ts, ok, err


def dep_path(model, M, n, seed=1):
    al = DepAllocator(model, seed=seed)
    period = model.params.control_period_s
    base = np.array([[400e-6, 500e-6], [800e-6, 500e-6], [600e-6, 900e-6]])[:M]
    F0 = 0.6 * model.max_lateral_force_n * np.array([[1.0, 0.0], [0.0, -1.0], [-0.7, 0.7]])[:M]
    ts, ok, err, phi = [], [], [], None
    for s in range(n):
        t = s * period
        a = 2.0 * t  # 100 um circles at 0.2 mm/s
        r = base + 100e-6 * np.array([np.cos(a), np.sin(a)])
        t0 = time.perf_counter()
        res = al.solve(r, _turning(F0, t, 1.0), warm_start=phi)
        ts.append(time.perf_counter() - t0)
        phi = res.phases
        ok.append(res.success)
        err.append(float(res.relative_error.max()))
    return ts[1:], ok[1:], err[1:]  # the first call is cold


def dep_knot(model, n, seed=2):
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0, 2 * np.pi, model.num_inputs)
    ts = []
    for _ in range(n):
        r = rng.uniform(200e-6, 1300e-6, (1, 2))
        t0 = time.perf_counter()
        model.force_jacobians(r, phi)
        ts.append(time.perf_counter() - t0)
    return ts


def acou_path(array, M, n, seed=3):
    push = AcouPush(array, M)
    al = PushAllocator(push, PressureAllocator(array, seed=seed))
    period = array.params.control_period_s
    base = np.array([[0.012, 0.030], [0.060, 0.040]])[:M]
    F0 = 0.7 * push.max_lateral_force_n * np.array([[0.0, 1.0], [-1.0, 0.0]])[:M]
    ts, ok, err, phi = [], [], [], None
    for s in range(n):
        t = s * period
        r = base + 0.002 * np.array([np.cos(t), np.sin(t)])
        t0 = time.perf_counter()
        res = al.solve(r, _turning(F0, t, 2.0), warm_start=phi)
        ts.append(time.perf_counter() - t0)
        phi = res.phases
        ok.append(res.success)
        err.append(float(res.pressure.relative_error.max()))
    return ts[1:], ok[1:], err[1:]


ROOT = Path(__file__).resolve().parents[2]
PLATFORM_SCENARIOS = ("depman_one_particle", "depman_three_particles", "acouman_one_ball", "acouman_two_balls")
QUICK_PLATFORM_SCENARIOS = ("depman_one_particle", "acouman_one_ball")


def scenario_run(name: str) -> dict:
    """Plan and track the bundled scenario ``name`` on its platform's bundled system config:
    {plan_s, knots, metrics (tracking_metrics + allocation_timing), period_s, platform}."""
    scenario = load_scenario(ROOT / "scenarios" / f"{name}.yaml")
    config = load_force_set_system_config(ROOT / "systems" / default_system(scenario.platform_variant))
    platform = force_set_platform(scenario.platform_variant)
    t0 = time.perf_counter()
    traj = plan_force_set(ForceSetTask.from_scenario(scenario, platform))
    plan_s = time.perf_counter() - t0
    loop = build_force_set_loop(platform, traj, ForceSetLoopConfig.from_system(config), obstacles=scenario.obstacles)
    log = run_force_set_loop(loop, max(scenario.duration or 0.0, traj.duration + 0.5))
    metrics = {**tracking_metrics(log, traj, platform, scenario.obstacles), **allocation_timing(log, loop.period_s)}
    return {"plan_s": plan_s, "knots": len(traj.t), "metrics": metrics, "period_s": loop.period_s, "platform": platform}


def scenario_rows(quick: bool = False) -> list[dict]:
    out = []
    for name in QUICK_PLATFORM_SCENARIOS if quick else PLATFORM_SCENARIOS:
        r = scenario_run(name)
        m, scale, unit = r["metrics"], *r["platform"].display_unit
        case = f"{name} (plan + sim)"
        out += [
            {"case": case, "metric": "plan wall time", "value": r["plan_s"], "unit": "s"},
            {"case": case, "metric": "knots", "value": r["knots"], "unit": ""},
            {"case": case, "metric": "allocation median", "value": 1e3 * m["allocation_time_median_s"], "unit": "ms"},
            {"case": case, "metric": "allocation p95", "value": 1e3 * m["allocation_time_p95_s"], "unit": "ms"},
            {"case": case, "metric": "allocation median / period",
             "value": 100.0 * m["allocation_time_median_s"] / r["period_s"], "unit": "%"},
            {"case": case, "metric": "ticks short of the force", "value": m["allocation_failures"], "unit": ""},
            {"case": case, "metric": "RMS tracking error", "value": m["rms_error_m"] / scale, "unit": unit},
            {"case": case, "metric": "final error", "value": m["final_error_m"] / scale, "unit": unit},
        ]
    return out


def rows(quick: bool = False) -> list[dict]:
    n = 15 if quick else 100
    dep = DepMan()
    acou = AcouMan()
    period, aperiod = dep.params.control_period_s, acou.params.control_period_s
    out = []
    out += _rows("DEPMan, 1 particle, random, cold", period, *dep_cold(dep, n))
    out += _rows("DEPMan, 1 particle, path, warm", period, *dep_path(dep, 1, n + 1))
    out += _rows("DEPMan, 3 particles, path, warm", period, *dep_path(dep, 3, n + 1))
    out += _rows("DEPMan, force_jacobians per knot", period, dep_knot(dep, max(5, n // 5)), [True], [0.0])[:3]
    out += _rows("AcouMan, 1 ball, path, warm", aperiod, *acou_path(acou, 1, n + 1))
    out += _rows("AcouMan, 2 balls, path, warm", aperiod, *acou_path(acou, 2, n + 1))
    return out + scenario_rows(quick)
