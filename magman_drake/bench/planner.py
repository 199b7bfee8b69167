"""Planner benchmark: per thesis scenario, the Drake planner (SCP default, and IPOPT and
SNOPT, which start from the SCP's solution) and the CasADi reference on the same initial
guess, same machine, same run.

``rows(quick)`` returns a list of ``{"case", "metric", "value", "unit"}`` dicts: for each
case ``<scenario>/<solver>`` the wall time (median of 3, or 1 run if quick), iterations,
cost (SI), status (1 = success), number of coils and, when
:mod:`magman_drake.planning.casadi_reference` imports (CasADi installed), ``casadi_wall_time``,
``casadi_iterations``, ``casadi_cost``, ``casadi_status`` and ``time_ratio`` (Drake /
CasADi wall time).  CasADi gets the planner's initial guess (the same RRT* path, made
reproducible by ``plan.rrt_iterations``, sampled at the same knots), the coils the planner
used with its per-knot coil sets (the same NLP) and the same horizon.  Minimum time is
compared phase 1 against phase 1 from the same start: the planner's phase 1 from its
initial path alone (``phase1_*`` rows; the multi-start's best T is ``horizon``) against
CasADi's phase 1 (N' knots, T free, the union of the coils) from that path.
The minimum-time cases also get the time-optimal traversal of the plan's own path
(:func:`path_bound_rows`, :mod:`~magman_drake.planning.path_time_bound`).
Every run is verified independently of the solver (:func:`verify`: dynamics, force
model, bounds and, in continuous time, separation and clearance, recomputed from the
returned trajectory), row ``verified``.  The tasks are planned as written
(``plan.headroom: off``): the thesis's problems, the same NLP as CasADi's.
Quick mode: the simple tasks, environment 3 and minimum time, once each (~1-2 min).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from magman_drake.model.platform import Platform
from magman_drake.planning import geometry
from magman_drake.planning.casadi_reference import solve_casadi
from magman_drake.planning.initial_path import initial_path, seed_states
from magman_drake.planning.path_time_bound import plan_path_bound
from magman_drake.planning.planner import PlanningError, plan
from magman_drake.planning.report import PlanReport
from magman_drake.planning.verify import verify_plan
from magman_drake.scenario import load_scenario
from magman_drake.trajectory import knot_count

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"

QUICK = [("thesis_simple_force", "scp"), ("thesis_simple_current", "scp"),
         ("thesis_env3_rrt", "scp"), ("thesis_min_time", "scp"), ("thesis_simple_current", "ipopt")]

NLP_SOLVERS = ("ipopt", "snopt")   # one run each (they start from the SCP's solution)
# The scenarios IPOPT and SNOPT run on in the full bench: one and several balls, both costs,
# obstacles, eta, minimum time (all of them would take about 40 min more).
NLP_CASES = ("thesis_simple_force", "thesis_simple_current", "thesis_complex", "thesis_env3_rrt",
             "thesis_eta_s_0005", "thesis_min_time", "four_balls_current", "thesis_eight_balls")
NLP_TIME_LIMIT_S = 300.0


# Cases whose CasADi reference takes minutes here (eight balls: about 2 min): run once, not 3 times.
CASADI_ONCE = {"thesis_eight_balls"}


def _cases(quick: bool):
    if quick:
        return QUICK
    names = [p.stem for p in sorted(SCENARIOS.glob("thesis_*.yaml"))] + ["four_balls_current"]
    cases = [(n, "scp") for n in names]
    cases += [(n, s) for s in NLP_SOLVERS for n in NLP_CASES]
    return cases


def load_as_written(name: str):
    """The bundled scenario ``name`` with ``plan.headroom`` off (the thesis's task as written)."""
    scen = load_scenario(SCENARIOS / f"{name}.yaml")
    scen.plan.headroom = False
    return scen


def verify(scen, res) -> dict:
    """The independent check of a plan (:func:`~magman_drake.planning.verify.verify_plan`)."""
    return verify_plan(scen, res)


def run_case(name: str, solver: str, with_plan: bool = False):
    """One planning run: (wall time [s], report dict or None, error message or None), and with
    ``with_plan`` also the :class:`~magman_drake.planning.planner.PlanResult` (None if it failed)."""
    scen = load_as_written(name)
    scen.plan.solver = solver
    if solver != "scp":
        scen.plan.solver_options = {}
        scen.plan.time_limit_s = min(scen.plan.time_limit_s, NLP_TIME_LIMIT_S)
    t0 = time.perf_counter()
    try:
        res = plan(scen)
        report = res.trajectory.report
        out = (time.perf_counter() - t0, report, None)
        check = verify(scen, res)
        report["verified"] = check["ok"]
        if not check["ok"]:
            out = (out[0], report, f"independent check failed: {check['worst']}")
    except PlanningError as e:
        out = (time.perf_counter() - t0, e.report, str(e))
        res = None
    return out + (res,) if with_plan else out


def path_bound_rows(case: str, name: str, res) -> list[dict]:
    """A minimum-time plan against the shortest time along its own path
    (:func:`~magman_drake.planning.path_time_bound.plan_path_bound`): ``path_time_bound`` [s]
    with the plan's coil sets, activation limit and drag, ``path_time_bound_all_coils`` [s] with
    every coil, and ``horizon_over_path_bound`` = plan T / the first.  Near 1 the planner found
    the best timing of its path (its path itself is not judged).  The ratio can be slightly
    below 1: the plan holds each force over a 10 ms step and meets the force model at the
    knots only, while the bound asks for it everywhere in continuous time; and above by up to
    10 ms / T, the plan's horizon being a whole number of control periods."""
    platform = Platform(load_as_written(name).platform_params())
    sets, every = plan_path_bound(platform, res), plan_path_bound(platform, res, all_coils=True)
    if not sets.success:
        return [{"case": case, "metric": "path_time_bound_error", "value": sets.status, "unit": ""}]
    return [{"case": case, "metric": "path_time_bound", "value": sets.T_s, "unit": "s (plan's coil sets)"},
            {"case": case, "metric": "path_time_bound_all_coils", "value": every.T_s, "unit": "s (all coils)"},
            {"case": case, "metric": "horizon_over_path_bound", "value": res.trajectory.duration / sets.T_s,
             "unit": "plan T / path_time_bound (target <= 1.01)"}]


def initial_guess(scen, platform, period_s: float = 0.01):
    """The planner's initial guess: (x (N, M, 4), N, T); T None for minimum time (N = N')."""
    cfg = scen.plan
    starts4, goals4 = scen.start_states(), scen.goal_states()
    path, clearance = None, None
    if cfg.init == "rrt_star":
        res, _ = initial_path(scen.name, platform, geometry.obstacle_circles(scen.obstacles),
                              starts4[:, [0, 2]], goals4[:, [0, 2]], cfg, PlanReport())
        path, clearance = res.path, res.clearance
    if cfg.horizon is None:
        N = cfg.phase1_knots
        return seed_states(path, starts4, goals4, platform, N, 1.0, clearance), N, None
    T = cfg.horizon
    N = knot_count(T, period_s)
    return seed_states(path, starts4, goals4, platform, N, T, clearance), N, T


def run_casadi(name: str, coil_indices, knot_coils=None):
    """CasADi reference on the planner's guess: dict (wall_time_s includes building).
    ``knot_coils``: the planner's per-knot coil sets, so that both solve the same NLP.
    Minimum time: phase 1 from the planner's initial path (:func:`initial_guess`)."""
    scen = load_as_written(name)
    platform = Platform(scen.platform_params())
    x, N, T = initial_guess(scen, platform)
    opts = {"T_guess": 1.0} if T is None else {}
    if knot_coils is not None and T is not None and np.shape(knot_coils)[0] == N - 1:
        opts["knot_coils"] = knot_coils
    t0 = time.perf_counter()
    out = solve_casadi(scen, platform, N, T, np.asarray(coil_indices, dtype=int), x, None, None, opts)
    out["total_s"] = time.perf_counter() - t0
    return out


def casadi_available() -> bool:
    try:
        from magman_drake.planning import casadi_reference  # noqa: F401
        import casadi  # noqa: F401
        return True
    except ImportError:
        return False


def rows(quick: bool, progress=None) -> list[dict]:
    out = []
    repeats = 1 if quick else 3
    have_ref = casadi_available()
    if not have_ref:
        print("planner bench: CasADi reference unavailable (casadi or magman_drake.planning.casadi_reference "
                 "not importable): no reference column")
    for name, solver in _cases(quick):
        case = f"{name}/{solver}"
        times, rep, err = [], None, None
        for _ in range(repeats if solver == "scp" else 1):
            wall, rep, err, res = run_case(name, solver, with_plan=True)
            times.append(wall)
        rep = rep or {}
        wall = statistics.median(times)
        out.append({"case": case, "metric": "wall_time", "value": wall, "unit": "s"})
        out.append({"case": case, "metric": "iterations", "value": rep.get("iterations"), "unit": "1"})
        out.append({"case": case, "metric": "cost", "value": rep.get("cost"), "unit": "SI"})
        out.append({"case": case, "metric": "num_coils", "value": rep.get("num_coils"), "unit": "1"})
        out.append({"case": case, "metric": "status", "value": 0 if err else 1, "unit": "1 = success"})
        if err:
            out.append({"case": case, "metric": "error", "value": err[:160], "unit": ""})
        out.append({"case": case, "metric": "verified", "value": 1 if rep.get("verified") else 0,
                    "unit": "1 = independent check passed"})
        opt = rep.get("optimality") or {}
        if opt.get("allocation_gap") is not None:
            out.append({"case": case, "metric": "allocation_gap", "value": opt["allocation_gap"],
                        "unit": "plan / per-knot minimum current - 1"})
        if rep.get("horizon_s") is not None:
            out.append({"case": case, "metric": "horizon", "value": rep.get("horizon_s"), "unit": "s"})
        if res is not None and not err and rep.get("cost_kind") == "time" and res.trajectory.num_balls == 1:
            out.extend(path_bound_rows(case, name, res))
        sets = None if res is None else res.knot_coils
        starts = rep.get("min_time_starts") or []
        if starts:   # phase 1 from the initial path alone: what CasADi's phase 1 is compared with
            first = starts[0]
            out.append({"case": case, "metric": "phase1_horizon", "value": first["T_s"], "unit": "s (initial path)"})
            out.append({"case": case, "metric": "phase1_wall_time", "value": first["wall_time_s"],
                        "unit": "s (initial path)"})
        if have_ref and solver == "scp":
            coils = rep.get("coil_indices") or list(range(64))
            try:
                ct = []
                for _ in range(1 if name in CASADI_ONCE else repeats):
                    ref = run_casadi(name, coils, sets)
                    ct.append(ref["total_s"])
                cwall = statistics.median(ct)
                out.append({"case": case, "metric": "casadi_wall_time", "value": cwall,
                            "unit": "s" + (" (1 run)" if name in CASADI_ONCE and repeats > 1 else "")})
                out.append({"case": case, "metric": "casadi_iterations", "value": ref["iterations"], "unit": "1"})
                out.append({"case": case, "metric": "casadi_cost", "value": ref["cost"], "unit": "SI"})
                out.append({"case": case, "metric": "casadi_status", "value": 1 if ref["success"] else 0,
                            "unit": f"1 = success ({ref['status']})"})
                if ref.get("T") is not None and rep.get("horizon_s") is not None and name.endswith("min_time"):
                    out.append({"case": case, "metric": "casadi_horizon", "value": ref["T"], "unit": "s"})
                if starts:
                    p1 = starts[0]["wall_time_s"]
                    out.append({"case": case, "metric": "phase1_time_ratio", "value": p1 / cwall,
                                "unit": "Drake / CasADi, phase 1 from the same path"})
                    if starts[0]["T_s"] is not None and ref.get("T"):
                        out.append({"case": case, "metric": "phase1_horizon_ratio",
                                    "value": starts[0]["T_s"] / ref["T"], "unit": "Drake / CasADi"})
                else:
                    out.append({"case": case, "metric": "time_ratio", "value": wall / cwall,
                                "unit": "Drake / CasADi"})
                    if rep.get("cost") and ref.get("cost"):
                        out.append({"case": case, "metric": "cost_ratio", "value": rep["cost"] / ref["cost"],
                                    "unit": "Drake / CasADi"})
            except Exception as e:  # noqa: BLE001 - the reference must not stop the bench
                out.append({"case": case, "metric": "casadi_error", "value": str(e).splitlines()[0], "unit": ""})
        if progress:
            progress(f"  {case}: {wall:.2f} s, {'ok' if not err else 'FAILED'}")
    return out


if __name__ == "__main__":  # pragma: no cover
    import sys
    for r in rows("--full" not in sys.argv):
        print(f"{r['case']:40s} {r['metric']:18s} {r['value']!s:>14} {r['unit']}")
