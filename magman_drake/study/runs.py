"""The study's runs: plans per fix, identification, simulations on the nominal and realistic plants."""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from pathlib import Path

import numpy as np

from magman_drake.analysis.identify import identify
from magman_drake.analysis.metrics import tracking_metrics
from magman_drake.config import load_system_config, without_replanning
from magman_drake.control.tracker import MpcProblem
from magman_drake.diagram import build_closed_loop, run_closed_loop
from magman_drake.model.platform import Platform
from magman_drake.scenario import load_scenario
from magman_drake.study import parallel
from magman_drake.study.fixes import (
    FIXES,
    FIXES_BY_SCENARIO,
    IDENT_SCENARIO,
    SCENARIOS_DIR,
    SYSTEMS_DIR,
    Fix,
    StudyError,
    along_track_lead,
    drag_honoured,
    goal_overshoot,
    run_succeeded,
    with_feedforward,
)
from magman_drake.study.plan_cache import cached_plan
from magman_drake.study.report import StudyResult, format_row, summarise


def scenario_named(name_or_path):
    p = Path(name_or_path)
    if not p.suffix:
        p = SCENARIOS_DIR / f"{name_or_path}.yaml"
    if not p.exists():
        raise StudyError(f"{name_or_path}: no such scenario (looked for {p})")
    return load_scenario(p)


def _load_configs(nominal, realistic):
    """The nominal and realistic system configs with replanning off: the study measures the
    thesis's open loop (one plan, tracked whatever happens), whatever the files' ``replan:`` says."""
    return (without_replanning(load_system_config(str(nominal or SYSTEMS_DIR / "simulation.yaml"))),
            without_replanning(load_system_config(str(realistic or SYSTEMS_DIR / "realistic.yaml"))))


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
    duration = max(scenario.duration or 0.0, traj.duration + 0.5)
    loop = build_closed_loop(config, platform, traj)
    log = run_closed_loop(loop, duration)
    m = tracking_metrics(log, traj, platform, scenario.obstacles, contacts=loop.ball_contacts())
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
        prob.solve_all(xhat[k], xr, ur)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return {"wall_s": wall, "cpu_s": cpu}


def identify_platform(scenario, nominal_params, realistic_cfg, period_s, cache_dir, progress=None) -> dict:
    """Identify (kappa, b, mu_r) from the baseline plan of ``scenario`` on the realistic plant, seed 0."""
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
    settings = {}
    gain = 1.0
    drag = rolling = 0.0
    if fix.identified:
        gain = ident["force_gain"]
        drag = max(ident["viscous_drag_n_s_per_m"], 0.0)
        rolling = max(ident["rolling_resistance"], 0.0)
        settings.update(force_gain=gain, model_drag_n_s_per_m=drag)
    info = {"headroom_method": None, "drag_in": None}
    if fix.as_written:
        settings["headroom"] = False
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
    return scenario_named(path)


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
    return (fix.headroom, fix.headroom_limit if fix.headroom else None, fix.identified, fix.as_written)


def _plan_task(scen_path, fix_name, params, period_s, cache_dir, ident, progress=None):
    """Worker task: the plan of one (scenario, plan signature); (Trajectory or None, gain, info)."""
    scen = _scenario_for_task(scen_path)
    return _plan_for_fix(scen, FIXES[fix_name], params, period_s, cache_dir, ident, progress)


def _ident_task(scen_path, params, config_paths, traj):
    """Worker task: identify (kappa, b, mu_r) from the realistic run, seed 0, of ``traj`` (see
    :func:`identify_platform`)."""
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
            systems/realistic.yaml), used with replanning off (the thesis's open loop).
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
    if seeds < 1:
        raise StudyError(f"--seeds must be >= 1, got {seeds}")
    unknown = [f for f in fixes if f not in FIXES]
    if unknown:
        raise StudyError(f"unknown fix {', '.join(unknown)}; choose from {', '.join(FIXES)}")
    bad = [p for p in plants if p not in ("nominal", "realistic")]
    if bad:
        raise StudyError(f"unknown plant {', '.join(bad)}; choose nominal or realistic")
    t_start = time.perf_counter()
    work = _StudyWork(scenarios, fixes, seeds, Path(out_dir), plants, (nominal_config, realistic_config),
                      fixes_by_scenario)
    bar = parallel.Progress(work.num_tasks, "study", enabled=progress_bar)
    try:
        engine = parallel.make_engine(workers, cluster)
    except parallel.EngineError as e:
        raise StudyError(str(e)) from None
    try:
        _StudyRun(work, engine, bar, progress, keep_logs, parallel).run()
    finally:
        engine.close()
        bar.close()
    return work.assemble(seeds, time.perf_counter() - t_start)


class _StudyWork:
    """What a study runs: scenarios, the fixes each gets, seeds per plant, the deduplicated plan
    jobs (``users``: (scenario path, plan signature) -> the (scenario index, fix) that use
    it), the identification job; and, as the runs finish, their results."""

    def __init__(self, scenarios, fixes, seeds, out_dir: Path, plants, config_paths, fixes_by_scenario):
        self.plants = plants
        self.cache = (out_dir / "plans").resolve()
        self.config_paths = tuple(None if c is None else str(Path(c).resolve()) for c in config_paths)
        _, realistic_cfg = _load_configs(*self.config_paths)
        self.period = realistic_cfg.control_period_s
        self.scens = [scenario_named(s) for s in scenarios]
        self.paths = [str(Path(s.path).resolve()) for s in self.scens]
        restrict = FIXES_BY_SCENARIO if fixes_by_scenario is None else fixes_by_scenario
        self.todo = [[f for f in fixes if f in restrict.get(scen.name, fixes)
                      and (scen.plan.horizon is None or not FIXES[f].min_time_only)] for scen in self.scens]
        self.seed_lists = {p: [0] if p == "nominal" else list(range(seeds)) for p in plants}
        self.params = [scen.platform_params(realistic_cfg.platform) for scen in self.scens]
        self.users: dict[tuple, list] = {}
        for i, fnames in enumerate(self.todo):
            for f in fnames:
                self.users.setdefault((self.paths[i], _plan_signature(FIXES[f])), []).append((i, f))
        self.need_ident = any(FIXES[f].identified for f in fixes)
        self.ident_key = None
        if self.need_ident:
            j = next((k for k, s in enumerate(self.scens) if s.name == IDENT_SCENARIO), None)
            src = self.scens[j] if j is not None else scenario_named(IDENT_SCENARIO)
            self.src_path, self.src_params = str(Path(src.path).resolve()), src.platform_params(realistic_cfg.platform)
            self.ident_key = (self.src_path, _plan_signature(FIXES["baseline"]))
            self.users.setdefault(self.ident_key, [])
        n_sims = sum(len(self.seed_lists[p]) for fnames in self.todo for _ in fnames for p in plants)
        self.num_tasks = len(self.users) + n_sims + int(self.need_ident)
        self.plan_out: dict = {}   # (i, fix) -> (traj, gain, info)
        self.sim_out: dict = {}    # (i, fix, plant, seed) -> task result
        self.rows: dict = {}       # (i, fix, plant) -> summary row
        self.left = {(i, f, p): len(self.seed_lists[p]) for i, fnames in enumerate(self.todo) for f in fnames
                     for p in plants}
        self.ident = None

    def assemble(self, seeds: int, duration_s: float) -> StudyResult:
        """The results in the serial order: scenario, fix, plant, seed."""
        runs, summary, plans, logs = [], [], {}, {}
        for i, fnames in enumerate(self.todo):
            name = self.scens[i].name
            for f in fnames:
                plans[(name, f)] = self.plan_out[(i, f)][2]
                for p in self.plants:
                    for s in self.seed_lists[p]:
                        r = self.sim_out.get((i, f, p, s))
                        if r and "rec" in r:
                            runs.append(r["rec"])
                            if r["log"] is not None:
                                logs[(name, f, p)] = r["log"]
                    summary.append(self.rows[(i, f, p)])
        return StudyResult(runs=runs, summary=summary, plans=plans, identified=self.ident,
                           duration_s=duration_s, seeds=seeds, logs=logs)


class _StudyRun:
    """Submits a study's tasks to an engine and takes their results as they finish."""

    def __init__(self, work: _StudyWork, engine, bar, progress, keep_logs: bool, parallel):
        self.w, self.engine, self.bar, self.progress, self.keep_logs = work, engine, bar, progress, keep_logs
        self.serial = isinstance(engine, parallel.SerialEngine)
        self.say = progress if self.serial else None  # worker processes cannot print through the caller's callable
        self.pending: dict = {}

    def submit_plan(self, key):
        w = self.w
        i, f = (w.users[key][0] if w.users[key] else (None, "baseline"))
        path, prm = (w.paths[i], w.params[i]) if i is not None else (w.src_path, w.src_params)
        fut = self.engine.submit(_plan_task, path, f, prm, w.period, str(w.cache),
                                 w.ident if FIXES[f].identified else None, self.say)
        self.pending[fut] = ("plan", key)

    def finish_row(self, i, f, p):
        w = self.w
        got = [w.sim_out.get((i, f, p, s), {}) for s in w.seed_lists[p]]
        recs = [r["rec"] for r in got if "rec" in r]
        crashed = [r["crashed"] for r in got if "crashed" in r]
        row = summarise(w.scens[i].name, f, p, recs, w.plan_out[(i, f)][2], crashed)
        w.rows[(i, f, p)] = row
        if self.progress:
            self.progress(format_row(row))

    def plan_done(self, key, result):
        w = self.w
        traj, gain, info = result
        if key == w.ident_key:
            if traj is None:
                raise StudyError(f"identification run: {info['error']}")
            fut = self.engine.submit(_ident_task, w.src_path, w.src_params, w.config_paths, traj)
            self.pending[fut] = ("ident", None)
        for i, f in w.users[key]:
            w.plan_out[(i, f)] = (traj, gain, dict(info))
            for p in w.plants:
                if traj is None:
                    self.bar.drop(len(w.seed_lists[p]))
                    self.finish_row(i, f, p)
                    continue
                for s in w.seed_lists[p]:
                    fut = self.engine.submit(_sim_task, w.paths[i], w.config_paths, p, f, s, gain, w.params[i], traj,
                                             self.keep_logs and s == w.seed_lists[p][0],
                                             f == "mpc" and p == "realistic" and s == 0)
                    self.pending[fut] = ("sim", (i, f, p, s))

    def ident_done(self, result, order):
        self.w.ident = ident = result
        if self.progress:
            self.progress(f"identified from {ident['scenario']}: force gain {ident['force_gain']:.4f}, "
                          f"drag {ident['viscous_drag_n_s_per_m']:.4g} N s/m, rolling resistance "
                          f"{ident['rolling_resistance']:.4g}")
        for k in order:
            if k[1][2]:
                self.submit_plan(k)

    def sim_done(self, key, result):
        w = self.w
        w.sim_out[key] = result
        i, f, p, _ = key
        w.left[(i, f, p)] -= 1
        if w.left[(i, f, p)] == 0:
            self.finish_row(i, f, p)

    def run(self):
        w = self.w
        # identification first: every identified plan needs its figures
        order = sorted(w.users, key=lambda k: (k != w.ident_key, k[1][2]))
        for key in order:
            if not key[1][2]:
                self.submit_plan(key)
            if key == w.ident_key and self.serial:  # a failed identification plan stops the study first
                (fut,) = [f for f, (_, k) in self.pending.items() if k == key]
                if fut.exception() is None and fut.result()[0] is None:
                    raise StudyError(f"identification run: {fut.result()[2]['error']}")
        while self.pending:
            for fut in self.engine.wait_any(list(self.pending)):
                kind, key = self.pending.pop(fut)
                result = fut.result()
                self.bar.step()
                if kind == "plan":
                    self.plan_done(key, result)
                elif kind == "ident":
                    self.ident_done(result, order)
                else:
                    self.sim_done(key, result)
