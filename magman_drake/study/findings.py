"""The tracking study: the thesis's tracking findings (ch. 6) on the realistic plant, with fixes.

Each study scenario is planned once per plan setting (cached as .npz in
``<out>/plans``), then tracked in the simulated closed loop on the nominal
plant (``systems/simulation.yaml``, one run: it is deterministic) and on the
realistic plant (``systems/realistic.yaml``) over N seeds (the seed of the
coil-gain errors, ``plant.seed``, and of the camera noise and dropped frames,
``sensor.seed``).  Every fix is a switch (:data:`FIXES`):

* ``headroom``: plan with ``plan.activation_limit = 0.7`` so the tracker keeps
  30 % of the coils' force authority (minimum time then plans with that margin).
  ``headroom_0.5`` is the same with half the authority kept (limit 0.5), for the
  minimum-time scenarios only (their T adapts; the thesis's fixed horizons are mostly
  infeasible at 0.5).
  If the planner does not honour the limit (the plan's v exceeds it), the plan
  is redone with the equivalent force-bound scaling (the planner's force
  constant c scaled by 0.7: u = 0.7 G v, v <= 1 is u = G v', v' <= 0.7), and
  the plan info says ``force_scale``.
* ``identified``: ``identify.identify`` on a baseline realistic run (seed 0 of
  :data:`IDENT_SCENARIO`); the planner and the controller (allocator, MPC) use
  the identified force gain (c scaled by kappa; the plant's force bias is
  re-expressed so that the true physics is unchanged), the planner models the
  identified drag (``plan.model_drag_n_s_per_m``), and the identified rolling
  resistance (which the planner does not model) is added to the feedforward
  u*.  If the planner ignores the drag (its knots satisfy the drag-free
  dynamics better), the drag is added to the feedforward too.
* ``kalman``: the Kalman estimator with the force-disturbance state instead of
  the filtered derivative (eq. 5.7).
* ``mpc``: the short-horizon MPC over coil activations instead of the LQR.

Metrics per run: ``metrics.tracking_metrics`` plus :func:`goal_overshoot`.
A run *succeeds* when no ball collides (with a ball or an obstacle), the final
error is below 2 mm and the error never exceeds 5 mm (half a ball radius).
Planning failures are rows with ``plan_error`` set, never skipped.
"""

from __future__ import annotations

from magman_drake.errors import MagmanError
import dataclasses
import functools
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from magman_drake.atomic import save_figure, write_text

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS_DIR = ROOT / "scenarios"
SYSTEMS_DIR = ROOT / "systems"

HEADROOM_LIMIT = 0.7           # the default headroom fix (Fix.headroom_limit)
SUCCESS_FINAL_M = 2e-3
SUCCESS_MAX_M = 5e-3
TARGET_RMS_M = 2e-3
APPROACH_M = 5e-3          # the approach direction is taken from the last plan knot this far from the goal
IDENT_SCENARIO = "thesis_simple_current"
PLANNER_SOURCES = ("planning", "model/platform.py", "trajectory.py")  # relative to the package


class StudyError(MagmanError):
    """A study that cannot run (bad arguments, unknown scenario or fix); one line."""


@dataclass(frozen=True)
class Fix:
    """One combination of switches (see the module docstring)."""

    name: str
    headroom: bool = False
    headroom_limit: float = HEADROOM_LIMIT   # plan.activation_limit of the headroom fixes
    min_time_only: bool = False   # only for ``horizon: min`` scenarios (T adapts to the limit)
    identified: bool = False
    estimator: str = "filtered_derivative"
    tracker: str = "lqr"


FIXES = {f.name: f for f in (
    Fix("baseline"),
    Fix("headroom", headroom=True),
    Fix("headroom_0.5", headroom=True, headroom_limit=0.5, min_time_only=True),
    Fix("identified", identified=True),
    Fix("kalman", estimator="kalman"),
    Fix("mpc", tracker="mpc"),
    Fix("headroom+kalman", headroom=True, estimator="kalman"),
    Fix("headroom+mpc", headroom=True, tracker="mpc"),
    Fix("headroom+identified", headroom=True, identified=True),
    Fix("all", headroom=True, identified=True, estimator="kalman", tracker="mpc"),
)}

FULL_SCENARIOS = (
    "thesis_simple_current", "thesis_simple_force",
    "thesis_min_time", "study_min_time_force",
    "thesis_complex", "study_complex_force",
    "thesis_eta_straight_0", "thesis_eta_straight_0005", "thesis_eta_straight_01",
    "thesis_eta_s_0", "thesis_eta_s_0005", "thesis_eta_s_01",
    "thesis_eight_balls",
)
QUICK_SCENARIOS = ("thesis_simple_current", "thesis_simple_force", "thesis_min_time")
FULL_FIXES = tuple(FIXES)
QUICK_FIXES = ("baseline", "headroom", "identified", "kalman", "mpc", "all")
# the eight-ball swap: the fixes that reuse the baseline plan, and headroom (each plan ~20 s)
FIXES_BY_SCENARIO = {"thesis_eight_balls": ("baseline", "kalman", "mpc", "headroom", "headroom+mpc")}


# ---------------------------------------------------------------------------
# Metrics beyond metrics.tracking_metrics.

def goal_overshoot(positions, plan_positions, approach_m: float = APPROACH_M) -> float:
    """Largest overshoot [m] of any ball past its goal along its final approach direction.

    For ball k the approach direction d_k is the unit vector from the last plan
    knot farther than ``approach_m`` from the goal to the goal (the start-goal
    direction for a straight move).  The overshoot is
    max(0, max_t (p_k(t) - g_k) . d_k), the largest distance the ball got past
    the goal in the direction it arrived from; 0 for a ball whose plan never
    leaves ``approach_m`` of its goal.

    Args:
        positions: (S, M, 2) measured or true positions [m].
        plan_positions: (N, M, 2) planned positions [m]; the goal is the last knot.
    """
    p = np.asarray(positions, float)
    q = np.asarray(plan_positions, float)
    worst = 0.0
    for k in range(q.shape[1]):
        goal = q[-1, k]
        far = np.flatnonzero(np.linalg.norm(q[:, k] - goal, axis=-1) > approach_m)
        if far.size == 0:
            continue
        d = goal - q[far[-1], k]
        d /= np.linalg.norm(d)
        worst = max(worst, float(np.max((p[:, k] - goal) @ d)))
    return max(worst, 0.0)


def along_track_lead(x, x_ref, min_speed_mps: float = 0.01) -> float:
    """Largest distance [m] a ball got ahead of its reference along the reference's direction of motion.

    max(0, max_t (p(t) - p*(t)) . v*(t) / |v*(t)|) over the samples where the reference
    moves faster than ``min_speed_mps``: "overshooting the trajectory" while it moves
    (a lagging ball gives 0).  x, x_ref: (S, M, 4) logged true and reference states.
    """
    x, xr = np.asarray(x, float), np.asarray(x_ref, float)
    v = xr[:, :, [1, 3]]
    speed = np.linalg.norm(v, axis=-1)
    moving = speed > min_speed_mps
    if not moving.any():
        return 0.0
    lead = np.sum((x[:, :, [0, 2]] - xr[:, :, [0, 2]]) * v, axis=-1)[moving] / speed[moving]
    return max(float(lead.max()), 0.0)


def run_succeeded(metrics: dict) -> bool:
    """No collision, final error < 2 mm and maximal error < 5 mm."""
    return bool(not metrics["collision"] and metrics["final_error_m"] < SUCCESS_FINAL_M
                and metrics["max_error_m"] < SUCCESS_MAX_M)


# ---------------------------------------------------------------------------
# Planning with a cache.

@functools.lru_cache(maxsize=1)
def _planner_digest() -> str:
    """Digest of the planner's sources, taken once per process (the code that actually runs)."""
    h = hashlib.sha1()
    package = Path(__file__).resolve().parents[1]
    for name in PLANNER_SOURCES:
        p = package / name
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            h.update(f.read_bytes())
    return h.hexdigest()


def plan_key(scenario, settings: dict, platform_params, period_s: float) -> str:
    """Cache key: scenario name + a digest of the scenario file and its base files, the plan
    settings, the platform parameters, the period and the planner's source files."""
    try:
        text = "".join(Path(f).read_text(encoding="utf-8") for f in (scenario.path, *scenario.bases))
    except OSError:
        text = repr(scenario)
    blob = json.dumps({"scenario": text, "settings": settings, "period_s": period_s,
                       "platform": dataclasses.asdict(platform_params), "planner": _planner_digest(),
                       "plan": repr(scenario.plan)}, sort_keys=True, default=str)
    return f"{scenario.name}__{hashlib.sha1(blob.encode()).hexdigest()[:12]}"


def cached_plan(scenario, settings: dict, base_params, period_s: float, cache_dir, progress=None):
    """Plan ``scenario`` with ``settings`` (activation_limit, force_scale, force_gain, model_drag) or
    load the cached result.

    Returns (Trajectory or None, info dict); info has ``error`` (one line) when planning failed
    (failures are cached too), ``plan_wall_time_s``, ``cached`` and ``key``.
    """
    from magman_drake.planning.planner import PlanningError, plan
    from magman_drake.model.platform import Platform
    from magman_drake.trajectory import Trajectory

    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    params = dataclasses.replace(base_params, force_c=base_params.force_c * settings.get("force_scale", 1.0)
                                 * settings.get("force_gain", 1.0))
    key = plan_key(scenario, settings, params, period_s)
    npz, fail = cache_dir / f"{key}.npz", cache_dir / f"{key}.json"
    if npz.exists():
        traj = Trajectory.load(str(npz))
        return traj, {"key": key, "cached": True, "error": None,
                      "plan_wall_time_s": traj.report.get("total_wall_time_s")}
    if fail.exists():
        info = json.loads(fail.read_text())
        info["cached"] = True
        return None, info
    cfg = dataclasses.replace(scenario.plan, activation_limit=settings.get("activation_limit", 1.0),
                              model_drag_n_s_per_m=settings.get("model_drag_n_s_per_m", 0.0))
    scen = dataclasses.replace(scenario, plan=cfg)
    if progress:
        progress(f"planning {scenario.name} {settings or ''}")
    t0 = time.perf_counter()
    try:
        traj = plan(scen, Platform(params), period_s=period_s).trajectory
    except PlanningError as e:
        info = {"key": key, "cached": False, "error": str(e), "plan_wall_time_s": time.perf_counter() - t0}
        write_text(fail, json.dumps(info))
        return None, info
    traj.report["total_wall_time_s"] = time.perf_counter() - t0
    traj.save(str(npz))
    return traj, {"key": key, "cached": False, "error": None, "plan_wall_time_s": time.perf_counter() - t0}


def drag_honoured(traj, m_eff: float, drag: float) -> bool:
    """Whether the plan's knots follow m_eff xdd = u - b xd better than the drag-free model.

    Compares the exact one-step velocity update of both models under the held force.
    """
    if drag <= 0:
        return True
    h = np.diff(traj.t)[:, None, None]
    v0, v1, u = traj.x[:-1][:, :, [1, 3]], traj.x[1:][:, :, [1, 3]], traj.u
    free = v0 + h * u / m_eff
    a = np.exp(-drag * h / m_eff)
    damped = a * v0 + (1 - a) * u / drag
    return float(np.abs(v1 - damped).sum()) < float(np.abs(v1 - free).sum())


def with_feedforward(traj, mass_kg: float, drag: float, rolling: float):
    """A copy of ``traj`` whose u* also overcomes drag b xd* and rolling resistance mu_r m g xd*/|xd*|
    (smoothed as in plant.resistive_forces) at the knot velocity."""
    from magman_drake.model.plant import GRAVITY_MPS2, ROLLING_SMOOTHING_MPS
    from magman_drake.trajectory import Trajectory

    if drag == 0 and rolling == 0:
        return traj
    vel = 0.5 * (traj.x[:-1] + traj.x[1:])[:, :, [1, 3]]
    speed = np.linalg.norm(vel, axis=-1, keepdims=True)
    unit = np.divide(vel, speed, out=np.zeros_like(vel), where=speed > 0)
    ff = drag * vel + rolling * mass_kg * GRAVITY_MPS2 * np.tanh(speed / ROLLING_SMOOTHING_MPS) * unit
    return Trajectory(t=traj.t, x=traj.x, u=traj.u + ff, v=traj.v, currents=traj.currents, coils=traj.coils,
                      report=dict(traj.report))


# ---------------------------------------------------------------------------
# The runner.

@dataclass
class StudyResult:
    runs: list            # one dict per simulated run
    summary: list         # one dict per (scenario, fix, plant): the table rows
    plans: dict           # (scenario, fix) -> plan info
    identified: dict | None
    duration_s: float
    seeds: int
    logs: dict            # (scenario, fix, plant) -> {"t", "x", "x_ref"} of the first seed


def _load_scenario(name_or_path):
    from magman_drake.scenario import load_scenario

    p = Path(name_or_path)
    if not p.suffix:
        p = SCENARIOS_DIR / f"{name_or_path}.yaml"
    if not p.exists():
        raise StudyError(f"{name_or_path}: no such scenario (looked for {p})")
    return load_scenario(p)


def _load_configs(nominal, realistic):
    from magman_drake.config import load_system_config

    return (load_system_config(str(nominal or SYSTEMS_DIR / "simulation.yaml")),
            load_system_config(str(realistic or SYSTEMS_DIR / "realistic.yaml")))


def _run_config(base, fix: Fix, seed: int, force_gain: float):
    """The system config of one run: the fix's estimator/tracker, the seeds, the plant's true bias kept."""
    plant = dataclasses.replace(base.plant, seed=seed,
                                force_model_bias=(1.0 + base.plant.force_model_bias) / force_gain - 1.0)
    sensor = dataclasses.replace(base.sensor, seed=seed)
    return dataclasses.replace(base, plant=plant, sensor=sensor,
                               estimator=dataclasses.replace(base.estimator, kind=fix.estimator),
                               tracker=dataclasses.replace(base.tracker, kind=fix.tracker))


def simulate(traj, config, platform, scenario):
    """One closed-loop run; returns (metrics dict, log, MPC solve times [s] or [])."""
    from magman_drake.diagram import build_closed_loop, run_closed_loop
    from magman_drake.analysis.metrics import tracking_metrics

    duration = max(scenario.duration or 0.0, traj.duration + 0.5)
    loop = build_closed_loop(config, platform, traj)
    log = run_closed_loop(loop, duration)
    m = tracking_metrics(log, traj, platform, scenario.obstacles)
    m["overshoot_m"] = goal_overshoot(log["x"][:, :, [0, 2]], traj.positions())
    m["lead_m"] = along_track_lead(log["x"], log["x_ref"])
    m["success"] = run_succeeded(m)
    m["wall_time_s"] = float(log["wall_time_s"])
    return m, log, list(getattr(loop.systems["tracker"], "solve_times_s", []))


def mpc_replay_times(traj, log, platform, config) -> dict:
    """Re-solve the MPC of every logged period (from the logged estimates) and time each solve.

    The closed loop's ``MpcTracker.solve_times_s`` is wall time, which on a loaded
    machine includes waiting for a core; this replay also measures process CPU
    time per period (all balls).  Returns {"wall_s": [...], "cpu_s": [...]}.
    """
    from magman_drake.control.tracker import MpcProblem

    ts = config.control_period_s
    prob = MpcProblem(platform, ts, config.tracker, config.tracker.mpc_horizon_steps,
                      neighbourhood_radius_m=config.allocator.neighbourhood_radius_m,
                      regularization=config.allocator.regularization)
    wall, cpu = [], []
    xhat = np.asarray(log["x_hat"])
    for k, t in enumerate(np.asarray(log["t"])):
        refs = [traj.reference_at(t + j * ts) for j in range(prob.H + 1)]
        xr = np.array([r[0] for r in refs])
        ur = np.array([r[1] for r in refs[:prob.H]])
        w0, c0 = time.perf_counter(), time.process_time()
        for b in range(xhat.shape[1]):
            prob.solve(b, xhat[k, b], xr[:, b], ur[:, b])
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return {"wall_s": wall, "cpu_s": cpu}


def identify_platform(scenario, nominal_params, realistic_cfg, period_s, cache_dir, progress=None) -> dict:
    """Identify (kappa, b, mu_r) from the baseline plan of ``scenario`` on the realistic plant, seed 0."""
    from magman_drake.analysis.identify import identify
    from magman_drake.model.platform import Platform

    traj, info = cached_plan(scenario, {}, nominal_params, period_s, cache_dir, progress)
    if traj is None:
        raise StudyError(f"identification run: {info['error']}")
    platform = Platform(nominal_params)
    _, log, _ = simulate(traj, _run_config(realistic_cfg, FIXES["baseline"], 0, 1.0), platform, scenario)
    res = identify(log, platform)
    out = dataclasses.asdict(res)
    out["scenario"] = scenario.name
    if progress:
        progress(f"identified from {scenario.name}: force gain {res.force_gain:.4f}, drag "
                 f"{res.viscous_drag_n_s_per_m:.4g} N s/m, rolling resistance {res.rolling_resistance:.4g}")
    return out


def _plan_for_fix(scenario, fix: Fix, nominal_params, period_s, cache_dir, ident, progress):
    """(trajectory to track or None, controller force gain, plan info)."""
    from magman_drake.model.platform import Platform

    settings = {}
    gain = 1.0
    drag = rolling = 0.0
    if fix.identified:
        gain = ident["force_gain"]
        drag = max(ident["viscous_drag_n_s_per_m"], 0.0)
        rolling = max(ident["rolling_resistance"], 0.0)
        settings.update(force_gain=gain, model_drag_n_s_per_m=drag)
    info = {"headroom_method": None, "drag_in": None}
    if fix.headroom:
        limit = fix.headroom_limit
        traj, pinfo = cached_plan(scenario, {**settings, "activation_limit": limit}, nominal_params,
                                  period_s, cache_dir, progress)
        info["headroom_method"] = "activation_limit"
        if traj is not None and traj.v is not None and float(np.max(traj.v)) > limit + 1e-4:
            traj, pinfo = cached_plan(scenario, {**settings, "force_scale": limit}, nominal_params,
                                      period_s, cache_dir, progress)
            info["headroom_method"] = "force_scale"
    else:
        traj, pinfo = cached_plan(scenario, settings, nominal_params, period_s, cache_dir, progress)
    info.update(pinfo)
    if traj is None:
        return None, gain, info
    info["horizon_s"] = traj.duration
    info["v_max"] = None if traj.v is None else float(np.max(traj.v))
    if fix.identified:
        platform = Platform(nominal_params)
        honoured = drag_honoured(traj, platform.m_eff, drag)
        info["drag_in"] = "planner" if honoured else "feedforward"
        traj = with_feedforward(traj, platform.ball_mass, 0.0 if honoured else drag, rolling)
    return traj, gain, info


def _stamp(path) -> tuple:
    try:
        st = os.stat(path)
        return (st.st_mtime_ns, st.st_size)
    except (OSError, TypeError):
        return (None, None)


@functools.lru_cache(maxsize=64)
def _task_scenario(path, stamp):
    return _load_scenario(path)


@functools.lru_cache(maxsize=8)
def _task_configs(nominal, realistic, stamps):
    return _load_configs(nominal, realistic)


def _scenario_for_task(path):
    """The scenario of a worker task, loaded once per process and file version (the configs and
    scenarios are only read: every change is a dataclasses.replace copy)."""
    return _task_scenario(path, _stamp(path))


def _configs_for_task(nominal, realistic):
    return _task_configs(nominal, realistic, (_stamp(nominal), _stamp(realistic)))


def _plan_signature(fix: Fix) -> tuple:
    """What a fix's plan depends on: fixes with the same signature share one plan (the estimator
    and the tracker do not change the plan)."""
    return (fix.headroom, fix.headroom_limit if fix.headroom else None, fix.identified)


def _plan_task(scen_path, fix_name, params, period_s, cache_dir, ident, progress=None):
    """Worker task: the plan of one (scenario, plan signature); (Trajectory or None, gain, info)."""
    scen = _scenario_for_task(scen_path)
    return _plan_for_fix(scen, FIXES[fix_name], params, period_s, cache_dir, ident, progress)


def _ident_task(scen_path, params, config_paths, traj):
    """Worker task: identify (kappa, b, mu_r) from the realistic run, seed 0, of ``traj`` (see
    :func:`identify_platform`)."""
    from magman_drake.analysis.identify import identify
    from magman_drake.model.platform import Platform

    scen = _scenario_for_task(scen_path)
    _, realistic_cfg = _configs_for_task(*config_paths)
    platform = Platform(params)
    _, log, _ = simulate(traj, _run_config(realistic_cfg, FIXES["baseline"], 0, 1.0), platform, scen)
    out = dataclasses.asdict(identify(log, platform))
    out["scenario"] = scen.name
    return out


def _sim_task(scen_path, config_paths, plant, fix_name, seed, gain, params, traj, keep_log, replay):
    """Worker task: one closed-loop run; {"rec": metrics record, "log": first-seed log or None} or
    {"crashed": {seed, error}}.  Everything Drake is built here from the scenario path, the config
    paths, the platform parameters and the plan arrays."""
    from magman_drake.model.platform import Platform

    scen = _scenario_for_task(scen_path)
    nominal_cfg, realistic_cfg = _configs_for_task(*config_paths)
    base = nominal_cfg if plant == "nominal" else realistic_cfg
    ctrl_platform = Platform(dataclasses.replace(params, force_c=params.force_c * gain))
    cfg = _run_config(base, FIXES[fix_name], seed, gain)
    try:
        m, log, solve = simulate(traj, cfg, ctrl_platform, scen)
    except Exception as e:  # noqa: BLE001 - one failed run is a row, not the end of the study
        return {"crashed": {"seed": seed, "error": f"{type(e).__name__}: {str(e).splitlines()[0]}"}}
    rec = {"scenario": scen.name, "fix": fix_name, "plant": plant, "seed": seed, **m}
    if solve:
        rec["solve_times_s"] = solve
    if replay:
        rec["solve_cpu_s"] = mpc_replay_times(traj, log, ctrl_platform, cfg)["cpu_s"]
    out = {"rec": rec, "log": None}
    if keep_log:
        out["log"] = {"t": log["t"], "x": log["x"], "x_ref": log["x_ref"]}
    return out


def run_study(scenarios, fixes, seeds: int, out_dir, *, plants=("nominal", "realistic"), nominal_config=None,
              realistic_config=None, progress=None, keep_logs: bool = True,
              fixes_by_scenario: dict | None = None, workers: int | None = 1, cluster=None,
              progress_bar: bool = False) -> StudyResult:
    """Plan (cached in ``out_dir/plans``) and track every scenario with every fix.

    Args:
        scenarios: scenario names (``scenarios/<name>.yaml``) or paths.
        fixes: names from :data:`FIXES`.
        seeds: realistic-plant seeds 0..seeds-1 (the nominal plant runs once).
        out_dir: output directory (the plan cache goes to ``out_dir/plans``).
        plants: any of ``nominal``, ``realistic``.
        nominal_config, realistic_config: system YAML paths (default systems/simulation.yaml,
            systems/realistic.yaml).
        progress: callable taking one-line strings, or None.
        fixes_by_scenario: scenario name -> the fixes it is restricted to (default
            :data:`FIXES_BY_SCENARIO`; ``{}`` runs every fix everywhere).
        workers: 1 runs everything in this process, in order; N > 1 a local process pool of N
            (``None``: ``os.cpu_count()``).
        cluster: a Dask scheduler address (or a ``distributed.Client``): the runs go there.
        progress_bar: a one-line counter of completed runs on stderr.

    The runs are independent tasks: one plan per (scenario, plan signature), one identification
    run when a fix needs it, then one simulation per (scenario, fix, plant, seed), each with its
    own seed.  Results are collected by key and assembled in the serial order, so the tables do
    not depend on the engine or on the order in which the runs finish.
    """
    from magman_drake.study import parallel

    if seeds < 1:
        raise StudyError(f"--seeds must be >= 1, got {seeds}")
    unknown = [f for f in fixes if f not in FIXES]
    if unknown:
        raise StudyError(f"unknown fix {', '.join(unknown)}; choose from {', '.join(FIXES)}")
    bad = [p for p in plants if p not in ("nominal", "realistic")]
    if bad:
        raise StudyError(f"unknown plant {', '.join(bad)}; choose nominal or realistic")
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    cache = (out_dir / "plans").resolve()
    config_paths = (None if nominal_config is None else str(Path(nominal_config).resolve()),
                    None if realistic_config is None else str(Path(realistic_config).resolve()))
    nominal_cfg, realistic_cfg = _load_configs(*config_paths)
    period = realistic_cfg.control_period_s
    scens = [_load_scenario(s) for s in scenarios]
    paths = [str(Path(s.path).resolve()) for s in scens]
    restrict = FIXES_BY_SCENARIO if fixes_by_scenario is None else fixes_by_scenario
    todo = [[f for f in fixes if f in restrict.get(scen.name, fixes)
             and (scen.plan.horizon is None or not FIXES[f].min_time_only)] for scen in scens]
    seed_lists = {p: [0] if p == "nominal" else list(range(seeds)) for p in plants}
    params = [scen.platform_params(realistic_cfg.platform) for scen in scens]

    # plan jobs, deduplicated: (scenario path, signature) -> the (scenario index, fix) that use it
    users: dict[tuple, list] = {}
    for i, fnames in enumerate(todo):
        for f in fnames:
            users.setdefault((paths[i], _plan_signature(FIXES[f])), []).append((i, f))
    need_ident = any(FIXES[f].identified for f in fixes)
    ident_key = None
    if need_ident:
        j = next((k for k, s in enumerate(scens) if s.name == IDENT_SCENARIO), None)
        src = scens[j] if j is not None else _load_scenario(IDENT_SCENARIO)
        src_path, src_params = str(Path(src.path).resolve()), src.platform_params(realistic_cfg.platform)
        ident_key = (src_path, _plan_signature(FIXES["baseline"]))
        users.setdefault(ident_key, [])
    n_sims = sum(len(seed_lists[p]) for fnames in todo for _ in fnames for p in plants)
    bar = parallel.Progress(len(users) + n_sims + int(need_ident), "study", enabled=progress_bar)

    try:
        engine = parallel.make_engine(workers, cluster)
    except parallel.EngineError as e:
        raise StudyError(str(e)) from None
    serial = isinstance(engine, parallel.SerialEngine)
    say = progress if serial else None   # worker processes cannot print through the caller's callable
    pending: dict = {}
    plan_out: dict = {}       # (i, fix) -> (traj, gain, info)
    sim_out: dict = {}        # (i, fix, plant, seed) -> task result
    rows: dict = {}           # (i, fix, plant) -> summary row
    left = {(i, f, p): len(seed_lists[p]) for i, fnames in enumerate(todo) for f in fnames for p in plants}
    ident = None

    def submit_plan(key):
        i, f = (users[key][0] if users[key] else (None, "baseline"))
        path, prm = (paths[i], params[i]) if i is not None else (src_path, src_params)
        fut = engine.submit(_plan_task, path, f, prm, period, str(cache), ident if FIXES[f].identified else None,
                            say)
        pending[fut] = ("plan", key)

    def finish_row(i, f, p):
        recs = [sim_out[(i, f, p, s)]["rec"] for s in seed_lists[p] if "rec" in sim_out.get((i, f, p, s), {})]
        crashed = [sim_out[(i, f, p, s)]["crashed"] for s in seed_lists[p]
                   if "crashed" in sim_out.get((i, f, p, s), {})]
        row = summarise(scens[i].name, f, p, recs, plan_out[(i, f)][2], crashed)
        rows[(i, f, p)] = row
        if progress:
            progress(format_row(row))

    def plan_done(key, result):
        traj, gain, info = result
        if key == ident_key:
            if traj is None:
                raise StudyError(f"identification run: {info['error']}")
            fut = engine.submit(_ident_task, src_path, src_params, config_paths, traj)
            pending[fut] = ("ident", None)
        for i, f in users[key]:
            plan_out[(i, f)] = (traj, gain, dict(info))
            for p in plants:
                if traj is None:
                    bar.drop(len(seed_lists[p]))
                    finish_row(i, f, p)
                    continue
                for s in seed_lists[p]:
                    fut = engine.submit(_sim_task, paths[i], config_paths, p, f, s, gain, params[i], traj,
                                        keep_logs and s == seed_lists[p][0],
                                        f == "mpc" and p == "realistic" and s == 0)
                    pending[fut] = ("sim", (i, f, p, s))

    try:
        # identification first: every identified plan needs its figures
        order = sorted(users, key=lambda k: (k != ident_key, k[1][2]))
        for key in order:
            if not key[1][2]:
                submit_plan(key)
            if key == ident_key and serial:  # as before: a failed identification plan stops the study first
                (fut,) = [f for f, (_, k) in pending.items() if k == key]
                if fut.exception() is None and fut.result()[0] is None:
                    raise StudyError(f"identification run: {fut.result()[2]['error']}")
        while pending:
            for fut in engine.wait_any(list(pending)):
                kind, key = pending.pop(fut)
                result = fut.result()
                bar.step()
                if kind == "plan":
                    plan_done(key, result)
                elif kind == "ident":
                    ident = result
                    if progress:
                        progress(f"identified from {ident['scenario']}: force gain {ident['force_gain']:.4f}, "
                                 f"drag {ident['viscous_drag_n_s_per_m']:.4g} N s/m, rolling resistance "
                                 f"{ident['rolling_resistance']:.4g}")
                    for k in order:
                        if k[1][2]:
                            submit_plan(k)
                else:
                    sim_out[key] = result
                    i, f, p, _ = key
                    left[(i, f, p)] -= 1
                    if left[(i, f, p)] == 0:
                        finish_row(i, f, p)
    finally:
        engine.close()
        bar.close()

    # assemble in the serial order: scenario, fix, plant, seed
    runs, summary, plans, logs = [], [], {}, {}
    for i, fnames in enumerate(todo):
        name = scens[i].name
        for f in fnames:
            plans[(name, f)] = plan_out[(i, f)][2]
            for p in plants:
                for s in seed_lists[p]:
                    r = sim_out.get((i, f, p, s))
                    if r and "rec" in r:
                        runs.append(r["rec"])
                        if r["log"] is not None:
                            logs[(name, f, p)] = r["log"]
                summary.append(rows[(i, f, p)])
    return StudyResult(runs=runs, summary=summary, plans=plans, identified=ident,
                       duration_s=time.perf_counter() - t_start, seeds=seeds, logs=logs)


def summarise(scenario: str, fix: str, plant: str, recs: list, info: dict, crashed: list | None = None) -> dict:
    """One table row (SI units; None where there were no runs).  ``crashed``: runs whose
    simulation raised ({seed, error}); they count as failures in ``success_rate``."""
    crashed = list(crashed or [])
    row = {"scenario": scenario, "fix": fix, "plant": plant, "runs": len(recs) + len(crashed),
           "plan_error": info.get("error"), "horizon_s": info.get("horizon_s"),
           "headroom_method": info.get("headroom_method"), "drag_in": info.get("drag_in"),
           "crashed": crashed}
    if not recs:
        row.update(rms_mean_m=None, rms_max_m=None, max_error_m=None, final_error_m=None, overshoot_m=None, lead_m=None,
                   saturated_fraction=None, collisions=None, success_rate=0.0)
        return row
    rms = np.array([r["rms_error_m"] for r in recs])
    row.update(
        rms_mean_m=float(rms.mean()), rms_std_m=float(rms.std()), rms_max_m=float(rms.max()),
        max_error_m=float(max(r["max_error_m"] for r in recs)),
        final_error_m=float(np.median([r["final_error_m"] for r in recs])),
        overshoot_m=float(np.mean([r["overshoot_m"] for r in recs])),
        lead_m=float(np.mean([r["lead_m"] for r in recs])),
        saturated_fraction=float(np.mean([r["saturated_fraction"] for r in recs])),
        collisions=int(sum(r["collision"] for r in recs)),
        success_rate=float(np.sum([r["success"] for r in recs]) / (len(recs) + len(crashed))),
        sim_wall_time_s=float(np.sum([r["wall_time_s"] for r in recs])))
    times = [t for r in recs for t in r.get("solve_times_s", [])]
    if times:
        t = np.array(times)
        row.update(mpc_solve_median_s=float(np.median(t)), mpc_solve_p95_s=float(np.percentile(t, 95)),
                   mpc_solve_max_s=float(t.max()), mpc_over_period=float(np.mean(t > 0.01)))
    cpu = [t for r in recs for t in r.get("solve_cpu_s", [])]
    if cpu:
        c = np.array(cpu)
        row.update(mpc_cpu_median_s=float(np.median(c)), mpc_cpu_p95_s=float(np.percentile(c, 95)),
                   mpc_cpu_max_s=float(c.max()), mpc_cpu_over_period=float(np.mean(c > 0.01)))
    return row


# ---------------------------------------------------------------------------
# Output.

def _mm(v, digits=2):
    return "-" if v is None else f"{v * 1e3:.{digits}f}"


def format_row(row: dict) -> str:
    """One progress line."""
    if row["plan_error"]:
        return f"{row['scenario']:24s} {row['fix']:20s} {row['plant']:9s} PLAN FAILED: {row['plan_error']}"
    return (f"{row['scenario']:24s} {row['fix']:20s} {row['plant']:9s} T {row['horizon_s']:.2f} s  "
            f"rms {_mm(row['rms_mean_m'])} mm  max {_mm(row['max_error_m'])} mm  "
            f"overshoot {_mm(row['overshoot_m'])} mm  success {row['success_rate'] * 100:.0f} %"
            + (f"  ({len(row['crashed'])} run(s) crashed: {row['crashed'][0]['error']})" if row.get("crashed") else ""))


HEAD = ("scenario", "fix", "plant", "T [s]", "RMS [mm] mean (worst)", "max [mm]", "overshoot [mm]", "lead [mm]",
        "final [mm]", "saturated [%]", "collisions", "success", "MPC solve wall med/p95/max [ms]",
        "MPC solve CPU med/p95/max [ms] (replay, seed 0)")


def markdown_table(summary: list) -> str:
    """The study table (markdown)."""
    lines = ["| " + " | ".join(HEAD) + " |", "|" + "---|" * len(HEAD)]
    for r in summary:
        if r["plan_error"]:
            cells = [r["scenario"], r["fix"], r["plant"], "-", f"**plan failed**: {r['plan_error']}"] + \
                ["-"] * 6 + ["0/0", "-", "-"]
        else:
            solve = cpu = "-"
            if "mpc_solve_median_s" in r:
                solve = (f"{r['mpc_solve_median_s'] * 1e3:.2f}/{r['mpc_solve_p95_s'] * 1e3:.2f}/"
                         f"{r['mpc_solve_max_s'] * 1e3:.1f}")
            if "mpc_cpu_median_s" in r:
                cpu = (f"{r['mpc_cpu_median_s'] * 1e3:.2f}/{r['mpc_cpu_p95_s'] * 1e3:.2f}/"
                       f"{r['mpc_cpu_max_s'] * 1e3:.1f}")
            cells = [r["scenario"], r["fix"], r["plant"], f"{r['horizon_s']:.2f}",
                     f"{_mm(r['rms_mean_m'])} ({_mm(r['rms_max_m'])})", _mm(r["max_error_m"]),
                     _mm(r["overshoot_m"]), _mm(r["lead_m"]), _mm(r["final_error_m"]),
                     f"{r['saturated_fraction'] * 100:.0f}", str(r["collisions"]),
                     f"{round(r['success_rate'] * r['runs'])}/{r['runs']}", solve, cpu]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _get(summary, scenario, fix, plant="realistic"):
    return next((r for r in summary if r["scenario"] == scenario and r["fix"] == fix and r["plant"] == plant),
                None)


def findings(result: StudyResult) -> list[str]:
    """The thesis questions answered from the table (one markdown bullet each)."""
    s = result.summary
    out = []

    def rms(r):
        return "plan failed" if r is None or r["plan_error"] else f"{_mm(r['rms_mean_m'])} mm RMS"

    for mt in ("thesis_min_time", "study_min_time_force"):
        b = _get(s, mt, "baseline")
        if b is None:
            continue
        if b["plan_error"]:
            out.append(f"Minimum time ({mt}): the planner failed: {b['plan_error']}")
            continue
        n = _get(s, mt, "baseline", "nominal")
        good = [r for r in s if r["scenario"] == mt and r["plant"] == "realistic" and not r["plan_error"]
                and r["rms_max_m"] is not None and r["rms_max_m"] < TARGET_RMS_M]
        out.append(f"Minimum time ({mt}, T = {b['horizon_s']:.2f} s): realistic plant {rms(b)} "
                   f"(success {b['success_rate'] * 100:.0f} %), nominal {rms(n)}: "
                   + ("tracked" if b["rms_max_m"] < TARGET_RMS_M else "not tracked (thesis 6.3 reproduced)")
                   + "; fixes under the 2 mm target on every seed: "
                   + (", ".join(f"{r['fix']} ({_mm(r['rms_mean_m'])} mm, T = {r['horizon_s']:.2f} s)"
                                for r in good) or "none"))
    for cur, frc in (("thesis_simple_current", "thesis_simple_force"), ("thesis_complex", "study_complex_force")):
        a, b = _get(s, cur, "baseline"), _get(s, frc, "baseline")
        if a is None or b is None:
            continue
        if a["plan_error"] or b["plan_error"]:
            out.append(f"Force vs current cost ({cur} / {frc}): planning failed: "
                       f"{a['plan_error'] or ''} {b['plan_error'] or ''}".strip())
            continue
        an, bn = _get(s, cur, "baseline", "nominal"), _get(s, frc, "baseline", "nominal")
        more = b["overshoot_m"] > a["overshoot_m"] + 1e-4 or b["lead_m"] > a["lead_m"] + 1e-4
        out.append(f"Force vs current cost ({frc} vs {cur}), realistic baseline: goal overshoot "
                   f"{_mm(b['overshoot_m'])} vs {_mm(a['overshoot_m'])} mm, lead on the reference "
                   f"{_mm(b['lead_m'])} vs {_mm(a['lead_m'])} mm, RMS {_mm(b['rms_mean_m'])} vs "
                   f"{_mm(a['rms_mean_m'])} mm, saturated {b['saturated_fraction'] * 100:.0f} vs "
                   f"{a['saturated_fraction'] * 100:.0f} %"
                   + (f" (nominal: overshoot {_mm(bn['overshoot_m'])} vs {_mm(an['overshoot_m'])} mm, lead "
                      f"{_mm(bn['lead_m'])} vs {_mm(an['lead_m'])} mm)" if an and bn and not an["plan_error"]
                      and not bn["plan_error"] else "")
                   + ": the force cost " + ("overshoots more (thesis 6.1/6.2 reproduced)" if more
                                            else "does not overshoot more (thesis 6.1/6.2 not reproduced)"))
    for fam in ("thesis_eta_straight", "thesis_eta_s"):
        rows = [(sfx, _get(s, f"{fam}_{sfx}", "baseline"), _get(s, f"{fam}_{sfx}", "baseline", "nominal"))
                for sfx in ("0", "0005", "01")]
        if all(r[1] is None for r in rows):
            continue
        eta = {"0": "0", "0005": "0.005", "01": "0.1"}
        out.append(f"eta ({fam}_*), baseline realistic / nominal: " + "; ".join(
            f"eta {eta[sfx]}: {rms(r)} / {rms(n)}" for sfx, r, n in rows))
    e = [r for r in s if r["scenario"] == "thesis_eight_balls" and r["plant"] == "realistic"]
    if e:
        out.append("Eight-ball swap, realistic plant, collisions per fix: " + ", ".join(
            f"{r['fix']}: " + ("plan failed" if r["plan_error"] else f"{r['collisions']}/{r['runs']}") for r in e))
    return out


def write_plots(result: StudyResult, out_dir) -> list[str]:
    """x(t) of the first ball, first seed, per scenario (every fix vs its reference); RMS bars per fix."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    files = []
    scenarios = list(dict.fromkeys(r["scenario"] for r in result.summary))
    fixes = list(dict.fromkeys(r["fix"] for r in result.summary))
    for scen in scenarios:
        keys = [k for k in result.logs if k[0] == scen]
        if not keys:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
        for ax, plant in zip(axes, ("nominal", "realistic")):
            refs_drawn = set()
            for j, fix in enumerate(fixes):
                lg = result.logs.get((scen, fix, plant))
                if lg is None:
                    continue
                c = f"C{j % 10}"
                ref = lg["x_ref"][:, 0, 0]
                sig = (fix.startswith("headroom") or fix == "all", "identified" in fix or fix == "all")
                if sig not in refs_drawn:
                    ax.plot(lg["t"], ref * 1e3, "--", color=c, lw=1, alpha=0.7)
                    refs_drawn.add(sig)
                ax.plot(lg["t"], lg["x"][:, 0, 0] * 1e3, color=c, lw=1.3, label=fix)
            ax.set_title(f"{scen}: {plant} plant (seed 0); dashed: reference")
            ax.set_xlabel("t [s]")
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("x of ball 0 [mm]")
        axes[1].legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        path = out_dir / f"x_{scen}.png"
        save_figure(fig, path, dpi=110)
        plt.close(fig)
        files.append(str(path))
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(scenarios) * len(fixes) / 4), 4.5))
    width = 0.8 / max(len(fixes), 1)
    for j, fix in enumerate(fixes):
        vals, errs = [], []
        for scen in scenarios:
            r = _get(result.summary, scen, fix)
            ok = r is not None and not r["plan_error"] and r["rms_mean_m"] is not None
            vals.append(r["rms_mean_m"] * 1e3 if ok else np.nan)
            errs.append(r["rms_std_m"] * 1e3 if ok else 0.0)
        ax.bar(np.arange(len(scenarios)) + j * width, vals, width, yerr=errs, label=fix, color=f"C{j % 10}")
    ax.axhline(TARGET_RMS_M * 1e3, color="k", ls=":", lw=1, label="2 mm target")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(scenarios)) + 0.4 - width / 2)
    ax.set_xticklabels(scenarios, rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("RMS error [mm], realistic plant (mean over seeds)")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    path = out_dir / "rms_by_fix.png"
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    files.append(str(path))
    return files


def write_outputs(result: StudyResult, out_dir, json_path=None, plots: bool = True) -> str:
    """study.md, study.json (runs without solve-time lists, summary, plans, identification), plots.
    Returns the markdown text."""
    from magman_drake.trajectory import jsonable

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md = ["# Tracking study", "",
          f"{result.seeds} realistic-plant seed(s); nominal plant once; {len(result.runs)} runs in "
          f"{result.duration_s:.1f} s.  Success: no collision, final error < 2 mm, max error < 5 mm.  "
          f"Overshoot: past the goal along the final approach direction; lead: ahead of the moving "
          f"reference along its velocity.  Saturated: share of samples whose desired force the "
          f"currents did not achieve.  MPC solve times: wall time per period (all balls) in the closed "
          f"loop, and process CPU time of a replay of seed 0 (OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}; multi-threaded BLAS on these small "
          f"matrices costs ~10x on a loaded 2-core machine).", ""]
    if result.identified:
        i = result.identified
        md += [f"Identified from {i['scenario']} (realistic, seed 0): force gain {i['force_gain']:.4f}, drag "
               f"{i['viscous_drag_n_s_per_m']:.4g} N s/m, rolling resistance {i['rolling_resistance']:.4g}.", ""]
    md += ["## Findings", ""] + [f"- {f}" for f in findings(result)] + ["", "## Table", "",
                                                                         markdown_table(result.summary), ""]
    text = "\n".join(md)
    write_text(out_dir / "study.md", text)
    runs = [{k: v for k, v in r.items() if k not in ("solve_times_s", "solve_cpu_s")} for r in result.runs]
    doc = {"duration_s": result.duration_s, "seeds": result.seeds, "identified": result.identified,
           "plans": [{"scenario": k[0], "fix": k[1], **v} for k, v in result.plans.items()],
           "summary": result.summary, "runs": runs}
    write_text(out_dir / "study.json", json.dumps(jsonable(doc), indent=1))
    if json_path:
        write_text(json_path, json.dumps(jsonable(result.summary), indent=1))
    if plots:
        write_plots(result, out_dir)
    return text


def study_command(args) -> int:
    """``magman study [--out DIR] [--seeds N] [--quick] [--json FILE] [--workers N] [--cluster ADDRESS]
    [--scenarios NAME ...] [--fixes NAME ...]``."""
    quick = bool(getattr(args, "quick", False))
    seeds = getattr(args, "seeds", None)
    seeds = (2 if quick else 5) if seeds is None else int(seeds)
    if quick:
        seeds = min(seeds, 2)
    out = Path(getattr(args, "out", None) or "out/study")
    scenarios = getattr(args, "scenarios", None) or (QUICK_SCENARIOS if quick else FULL_SCENARIOS)
    fixes = getattr(args, "fixes", None) or (QUICK_FIXES if quick else FULL_FIXES)

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    result = run_study(scenarios, fixes, seeds, out, progress=say, workers=getattr(args, "workers", None),
                       cluster=getattr(args, "cluster", None), progress_bar=True)
    text = write_outputs(result, out, getattr(args, "json", None))
    print(text)
    say(f"study: {len(result.runs)} runs in {result.duration_s:.1f} s; wrote {out}/study.md, study.json, plots")
    return 0
