"""The study's plans, cached on disk by scenario file, plan settings, platform and planner sources."""


from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path

from magman_drake.atomic import write_text
from magman_drake.model.platform import Platform
from magman_drake.planning.planner import PlanningError, plan
from magman_drake.trajectory import Trajectory

PLANNER_SOURCES = ("planning", "model/platform.py", "trajectory.py")  # relative to the package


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
    """Plan ``scenario`` with ``settings`` (activation_limit, force_scale, force_gain, model_drag, headroom) or
    load the cached result.

    Returns (Trajectory or None, info dict); info has ``error`` (one line) when planning failed
    (failures are cached too), ``plan_wall_time_s``, ``cached`` and ``key``.
    """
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
                              model_drag_n_s_per_m=settings.get("model_drag_n_s_per_m", 0.0),
                              headroom=settings.get("headroom", scenario.plan.headroom))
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
