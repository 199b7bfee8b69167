"""Scaling benchmark: the planner on the scale set of the generated scenario family.

``rows(quick, progress=None, casadi=None)`` plans the tasks of
:data:`~magman_drake.planning.scenario_family.SCALE_SET` (quick:
:data:`~magman_drake.planning.scenario_family.QUICK_SCALE_SET`): random start-goal
permutations, both costs, obstacles, 8 x 8 / 12 x 12 / 16 x 16 and dense 8 x 8 (14 and 16 balls),
none tuned by hand, each with ``plan.time_limit_s`` 150 s, each in its own process (killed
:data:`CASE_TIMEOUT_EXTRA_S` after its limit: a case that hangs or crashes becomes a failed row),
and returns rows ``{"case", "metric", "value", "unit"}`` per case
``<M>b_<rows>x<cols>_<free|obs>_<cost>_s<seed>``:

* ``wall_time`` (the plan call, measured in the child), ``iterations``, ``cost``,
  ``status`` (1 = the planner returned a plan), ``horizon``, ``knots``,
  ``activation_vars``, the time in each phase (``rrt_time``, ``coarse_time``,
  ``fine_time``, ``windows``) and ``error`` for a failure;
* ``time_limit`` (1: the plan is the best verified one at the limit), ``predicted_decrease`` and
  ``allocation_gap`` (the report's optimality), ``converged`` (1 when both are below
  :data:`CONVERGED_RTOL`);
* ``verified`` (1/0): an independent check of the returned trajectory, recomputed
  here from ``t, x, u, v`` and the coil indices alone (:func:`verify`):
  :func:`magman_drake.planning.nlp.evaluate` on a problem built from the scenario (dynamics,
  force model with ``platform.G``, activation bounds, plate, knot separation and
  clearance, boundary states, each within ``nlp.DEFAULT_TOLERANCES``), the exact
  continuous-time minima of :func:`magman_drake.planning.geometry.continuous_min_distances`
  (separation, clearance to the circle cover, plate margin, knot defect), and the
  clearance to the true obstacle shapes (rectangles, not their cover) sampled on
  every arc; ``verify_worst`` names the worst check;
* with the CasADi reference (``casadi=True``; default off in quick mode, on for
  M <= 4 in full mode; ``MAGMAN_BENCH_SCALING_CASADI=1`` / ``0`` overrides):
  ``casadi_wall_time``, ``casadi_iterations``, ``casadi_cost``, ``casadi_status``,
  ``time_ratio``, run on the planner's initial guess and coil sets as in
  :mod:`magman_drake.bench.planner`, also in a child process, limit
  :data:`CASADI_TIMEOUT_S` (10 min);
* per group (platform, obstacles, cost) with at least two successful sizes:
  ``growth_exponent``, the slope of log(wall time) against log(balls).

Quick mode: three small tasks (~30 s). Full mode: the 18 tasks, up to 150 s each (about 25 min on
2 cores, more with the CasADi references).  Progress lines go to ``progress`` (default stderr);
``MAGMAN_BENCH_SCALING_ECHO=1`` also echoes the planner's own.  Run it niced:
``nice -n 10 magman bench --only scaling``.
"""

from __future__ import annotations

import logging
import math
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from magman_drake.bench.planner import initial_guess
from magman_drake.model.platform import Platform
from magman_drake.planning import geometry
from magman_drake.planning.casadi_reference import solve_casadi
from magman_drake.planning.nlp import DEFAULT_TOLERANCES, NlpProblem, cost_si, evaluate
from magman_drake.planning.planner import PlanningError, plan
from magman_drake.planning.scenario_family import QUICK_SCALE_SET, SCALE_SET, ScaleCase
from magman_drake.scenario import parse_scenario

CASE_TIMEOUT_EXTRA_S = 60.0  # a plan's child is killed this long after its plan.time_limit_s
CASADI_TIMEOUT_S = 600.0     # one CasADi reference solve
CASADI_MAX_BALLS_FULL = 4    # full mode: reference only up to this many balls
VERIFY_TOL_M = 1e-6          # continuous-time separation / clearance / plate tolerance
ARC_SAMPLES = 8              # samples per arc for the true-obstacle check

# The scale set of the scenario family (both costs, obstacles, 8 x 8 to 16 x 16, dense 8 x 8).
QUICK_CASES = QUICK_SCALE_SET
FULL_CASES = SCALE_SET
CONVERGED_RTOL = 0.01        # a plan counts as converged: predicted decrease and allocation gap below this


# ---------------------------------------------------------------------------
# Independent verification.

def verify(scenario, t, x, u, v, coil_indices, platform=None) -> dict:
    """Check a returned trajectory against the scenario from scratch.

    Args:
        scenario: the task (:class:`~magman_drake.scenario.Scenario`).
        t (N,), x (N, M, 4), u (N-1, M, 2): the plan's knots, states and held forces (SI).
        v (N-1, K'): activations of the coils ``coil_indices`` (K',) (platform indices).
    Returns:
        dict: ``ok`` (bool), ``worst`` (name of the worst check relative to its tolerance,
        or None), ``checks`` {name: (value, tolerance)} where a check holds if value <= tol
        (value is a violation: >= 0 when violated, negative slack otherwise), ``cost``
        (SI, recomputed).
    """
    platform = platform or Platform(scenario.platform_params())
    cfg = scenario.plan
    t, x, u, v = (np.asarray(a, dtype=float) for a in (t, x, u, v))
    N, M = x.shape[0], x.shape[1]
    T = float(t[-1] - t[0])
    rb, reps = platform.ball_radius, cfg.safety_margin
    sep_req, clr_req = 2 * rb + reps, rb + reps
    circles = geometry.obstacle_circles(scenario.obstacles)
    carr = np.array([[c.center[0], c.center[1], c.radius] for c in circles]).reshape(-1, 3)
    coils = np.asarray(coil_indices, dtype=int)
    checks: dict[str, tuple[float, float]] = {}
    checks["uniform_grid"] = (float(np.max(np.abs(t - np.linspace(t[0], t[-1], N)))), 1e-9)
    checks["shapes"] = (0.0 if (u.shape == (N - 1, M, 2) and v.shape == (N - 1, coils.size)
                                and M == scenario.num_balls) else 1.0, 0.0)
    if checks["shapes"][0] > 0:
        return {"ok": False, "worst": "shapes", "checks": checks, "cost": math.nan}
    problem = NlpProblem(platform, scenario.start_states(), scenario.goal_states(), N, T, cost=cfg.cost,
                         eta=cfg.force_derivative_weight, circles=carr, separation_m=sep_req,
                         clearance_m=clr_req, coils=coils, v_max=cfg.activation_limit,
                         drag=cfg.model_drag_n_s_per_m)
    viol = evaluate(problem, x, u, v, T)
    for fam, val in viol.items():
        checks[f"knot_{fam}"] = (float(val), DEFAULT_TOLERANCES[fam])
    traj = type("T", (), {"t": t, "x": x, "u": u})
    cont = geometry.continuous_min_distances(traj, circles, rb, m_eff=platform.m_eff,
                                             plate_min=platform.plate_min, plate_max=platform.plate_max,
                                             drag=cfg.model_drag_n_s_per_m)
    if M > 1:
        checks["continuous_separation"] = (sep_req - cont["min_separation_m"], VERIFY_TOL_M)
    if circles:
        checks["continuous_clearance"] = (clr_req - cont["min_clearance_m"], VERIFY_TOL_M)
    checks["continuous_plate"] = (-cont["min_plate_margin_m"], VERIFY_TOL_M)
    checks["knot_defect"] = (cont["max_knot_defect_m"], 1e-6)
    if scenario.obstacles:
        # the true shapes (a rectangle, not the circles covering it), sampled on every arc
        s = np.linspace(0.0, 1.0, ARC_SAMPLES + 1)[:, None, None, None]
        h = np.diff(t)[None, :, None, None]
        p, pd = x[:-1][None, :, :, [0, 2]], x[:-1][None, :, :, [1, 3]]
        if cfg.model_drag_n_s_per_m > 0:  # exact arc of m xdd = u - b xd
            a = cfg.model_drag_n_s_per_m / platform.m_eff
            tau = s * h
            g = (1.0 - np.exp(-a * tau)) / a
            pts = p + g * pd + u[None] / cfg.model_drag_n_s_per_m * (tau - g)
        else:
            pts = p + pd * (s * h) + u[None] / (2 * platform.m_eff) * (s * h) ** 2
        pts = pts.reshape(-1, 2)
        worst = -math.inf
        for obs in scenario.obstacles:
            worst = max(worst, float(np.max(clr_req - obs.distance(pts))))
        checks["sampled_true_clearance"] = (worst, VERIFY_TOL_M)
    ratio = {k: (val / tol if tol > 0 else (math.inf if val > 0 else 0.0)) for k, (val, tol) in checks.items()}
    bad = {k: r for k, r in ratio.items() if checks[k][0] > checks[k][1]}
    worst = max(bad, key=bad.get) if bad else None
    return {"ok": not bad, "worst": worst, "checks": checks, "cost": cost_si(problem, x, u, v, T)}


# ---------------------------------------------------------------------------
# Child processes.

def _plan_child(raw: dict, echo: bool, progress_path: str | None = None) -> dict:
    """Plan the scenario mapping ``raw``: the result dict (runs in the child process).
    The planner's progress lines are kept, echoed to stderr if ``echo``, and appended to
    ``progress_path`` as they come (so that the parent can tell where a killed case was)."""
    lines: list[str] = []
    t0 = time.perf_counter()
    log = open(progress_path, "a", encoding="utf-8") if progress_path else None

    def progress(msg):
        line = f"{time.perf_counter() - t0:7.2f} s  {msg}"
        lines.append(line)
        if log is not None:
            log.write(line + "\n")
            log.flush()
        if echo:
            print(f"      | {msg}", file=sys.stderr, flush=True)

    class _Lines(logging.Handler):
        def emit(self, record):
            progress(record.getMessage())

    planning_log = logging.getLogger("magman_drake.planning")
    handler = _Lines()
    planning_log.addHandler(handler)
    planning_log.setLevel(logging.INFO)
    try:
        scen = parse_scenario(raw, path=f"<{raw['name']}>")
        t0 = time.perf_counter()
        try:
            res = plan(scen)
            wall = time.perf_counter() - t0
            tr = res.trajectory
            out = {"ok": True, "wall": wall, "report": tr.report, "t": tr.t, "x": tr.x, "u": tr.u, "v": tr.v,
                   "coil_indices": res.report.trajectory.coil_indices, "knot_coils": res.knot_coils}
        except PlanningError as e:
            out = {"ok": False, "wall": time.perf_counter() - t0, "report": e.report, "error": str(e)}
    except Exception as e:  # noqa: BLE001 - the parent reports it as a failed row
        out = {"ok": False, "wall": math.nan, "report": {}, "error": f"{type(e).__name__}: {e}"}
    finally:
        planning_log.removeHandler(handler)
    out["progress"] = lines
    return out


def _casadi_child(raw: dict, coil_indices, knot_coils) -> dict:
    """The CasADi reference on the planner's initial guess and coil sets (runs in the child)."""
    try:
        scen = parse_scenario(raw, path=f"<{raw['name']}>")
        platform = Platform(scen.platform_params())
        x, N, T = initial_guess(scen, platform)
        opts = {}
        if knot_coils is not None and np.shape(knot_coils)[0] == N - 1:
            opts["knot_coils"] = knot_coils
        t0 = time.perf_counter()
        ref = solve_casadi(scen, platform, N, T, np.asarray(coil_indices, dtype=int), x, None, None, opts)
        ref["total_s"] = time.perf_counter() - t0
        return {"ok": True, **{k: ref[k] for k in ("total_s", "iterations", "cost", "success", "status")}}
    except Exception as e:  # noqa: BLE001
        return {"ok": False, "error": f"{type(e).__name__}: {e}"}


_CHILDREN = {"plan": _plan_child, "casadi": _casadi_child}


def run_in_child(kind: str, args, timeout_s: float) -> dict:
    """Run ``_CHILDREN[kind](*args)`` in a fresh Python process (``python -m
    magman_drake.bench.scaling --child kind``, arguments and result pickled over its
    stdin / stdout, its stderr passed through); a failure dict (``timeout`` True) if it
    does not answer within ``timeout_s`` (the child is killed)."""
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    pkg_root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "magman_drake.bench.scaling", "--child", kind],
                              input=pickle.dumps(tuple(args)), stdout=subprocess.PIPE, env=env,
                              timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        return {"ok": False, "timeout": True, "wall": time.perf_counter() - t0, "report": {}, "progress": [],
                "error": f"no answer within {timeout_s:.0f} s (killed)"}
    elapsed = time.perf_counter() - t0
    try:
        out = pickle.loads(proc.stdout)
    except Exception:  # noqa: BLE001 - a crashed child: no (or a partial) pickle
        return {"ok": False, "timeout": False, "wall": elapsed, "report": {}, "progress": [],
                "error": f"child process died (exit code {proc.returncode})"}
    out.setdefault("timeout", False)
    out["process_s"] = elapsed
    return out


def _child_main(kind: str) -> int:  # pragma: no cover - runs in the child process
    args = pickle.loads(sys.stdin.buffer.read())
    # Anything the solvers print (C or Python) goes to stderr; stdout carries only the pickle.
    result_fd = os.dup(1)
    sys.stdout.flush()
    os.dup2(2, 1)
    out = _CHILDREN[kind](*args)
    sys.stdout.flush()
    with os.fdopen(result_fd, "wb") as fh:
        fh.write(pickle.dumps(out))
    return 0


# ---------------------------------------------------------------------------
# Rows.

def _phase_times(report: dict) -> dict:
    out = {"rrt_time": (report.get("rrt") or {}).get("solve_time_s"), "coarse_time": 0.0, "fine_time": 0.0,
           "windows": 0, "margin_rounds": 0}
    for ph in report.get("phases") or []:
        if ph.get("phase") == "coarse":
            out["coarse_time"] += ph.get("wall_time_s", 0.0)
        else:
            out["fine_time"] += ph.get("wall_time_s", 0.0)
            out["margin_rounds"] = max(out["margin_rounds"], int(ph.get("round", 0)))
            if ph.get("windows"):
                out["windows"] += len(ph["windows"])
    return out


def growth_exponent(balls, times) -> float:
    """Least-squares slope of log(time) against log(balls)."""
    b = np.log(np.asarray(balls, dtype=float))
    t = np.log(np.asarray(times, dtype=float))
    if len(set(b.tolist())) < 2:
        return math.nan
    return float(np.polyfit(b, t, 1)[0])


def _casadi_wanted(quick: bool, casadi: bool | None, balls: int) -> bool:
    env = os.environ.get("MAGMAN_BENCH_SCALING_CASADI")
    if casadi is None and env is not None:
        casadi = env.strip() not in ("", "0", "false", "no")
    if casadi is None:
        casadi = not quick
    return bool(casadi) and (quick or balls <= CASADI_MAX_BALLS_FULL)


def run_case(case: ScaleCase, *, echo: bool = False) -> dict:
    """Generate, plan (child process, killed CASE_TIMEOUT_EXTRA_S after the case's time limit)
    and verify one case: a result dict (see :func:`case_rows`)."""
    import tempfile
    raw = case.scenario_dict()
    raw.setdefault("plan", {})["headroom"] = False  # the task as generated, the same NLP as CasADi's
    timeout_s = case.time_limit_s + CASE_TIMEOUT_EXTRA_S
    scen = parse_scenario(raw, path=f"<{raw['name']}>")
    with tempfile.TemporaryDirectory(prefix="magman_scaling_") as tmp:
        log = os.path.join(tmp, "progress.txt")
        res = run_in_child("plan", (raw, echo, log), timeout_s)
        if res.get("timeout") and os.path.exists(log):
            with open(log, encoding="utf-8") as fh:
                res["progress"] = fh.read().splitlines()
            if res["progress"]:
                res["error"] += f"; last progress: {res['progress'][-1].strip()}"
    res["raw"] = raw
    res["scenario"] = scen
    if res.get("ok"):
        res["verify"] = verify(scen, res["t"], res["x"], res["u"], res["v"], res["coil_indices"])
    return res


def case_rows(case: str, res: dict) -> list[dict]:
    rep = res.get("report") or {}
    ok = bool(res.get("ok"))
    raw = res["raw"]
    out = [{"case": case, "metric": "wall_time", "value": float(res.get("wall", math.nan)), "unit": "s"},
           {"case": case, "metric": "iterations", "value": rep.get("iterations"), "unit": "1"},
           {"case": case, "metric": "cost", "value": rep.get("cost"), "unit": "N^2" if raw["plan"]["cost"] == "force"
            else "1"},
           {"case": case, "metric": "status", "value": 1 if ok else 0, "unit": "1 = success"},
           {"case": case, "metric": "horizon", "value": raw["plan"]["horizon"], "unit": "s"}]
    if rep.get("knots") is not None:
        out.append({"case": case, "metric": "knots", "value": rep["knots"], "unit": "1"})
    if rep.get("num_activation_variables") is not None:
        out.append({"case": case, "metric": "activation_vars", "value": rep["num_activation_variables"], "unit": "1"})
    ph = _phase_times(rep)
    for key in ("rrt_time", "coarse_time", "fine_time"):
        if ph[key] is not None:
            out.append({"case": case, "metric": key, "value": float(ph[key]), "unit": "s"})
    out.append({"case": case, "metric": "windows", "value": ph["windows"], "unit": "1"})
    if rep.get("rrt"):
        out.append({"case": case, "metric": "initial_path", "value": rep["rrt"].get("planner"), "unit": ""})
    opt = rep.get("optimality") or {}
    if ok:
        out.append({"case": case, "metric": "time_limit", "value": 1 if rep.get("time_limit_reached") else 0,
                    "unit": "1 = stopped at plan.time_limit_s (best verified plan)"})
        for key in ("predicted_decrease", "allocation_gap"):
            if opt.get(key) is not None:
                out.append({"case": case, "metric": key, "value": float(opt[key]), "unit": "relative"})
        # converged: the SCP's last model predicts less than 1 % decrease (a plan without that
        # measure, e.g. spliced windows, does not count) and, for the current cost, the
        # activations are within 1 % of the trajectory's per-knot minimum
        conv = (opt.get("predicted_decrease") is not None and abs(opt["predicted_decrease"]) < CONVERGED_RTOL
                and abs(opt.get("allocation_gap", 0.0)) < CONVERGED_RTOL)
        out.append({"case": case, "metric": "converged", "value": 1 if conv else 0,
                    "unit": f"1 = predicted decrease and allocation gap < {CONVERGED_RTOL:g}"})
    if ok:
        ver = res["verify"]
        out.append({"case": case, "metric": "verified", "value": 1 if ver["ok"] else 0, "unit": "1 = all checks"})
        if ver["worst"] is not None:
            val, tol = ver["checks"][ver["worst"]]
            out.append({"case": case, "metric": "verify_worst", "value": f"{ver['worst']} {val:.3g} > {tol:.0e}",
                        "unit": ""})
    else:
        out.append({"case": case, "metric": "verified", "value": 0, "unit": "1 = all checks"})
        out.append({"case": case, "metric": "error", "value": str(res.get("error", ""))[:160], "unit": ""})
    return out


def rows(quick: bool, progress=None, casadi: bool | None = None, cases=None) -> list[dict]:
    """The scaling table (see the module docstring); ``cases`` overrides the case list
    (:class:`~magman_drake.planning.scenario_family.ScaleCase` s)."""
    say = progress or (lambda m: print(m, file=sys.stderr, flush=True))
    cases = list(cases if cases is not None else (QUICK_CASES if quick else FULL_CASES))
    echo = os.environ.get("MAGMAN_BENCH_SCALING_ECHO", "") not in ("", "0")
    out: list[dict] = []
    done: list[tuple[tuple, dict]] = []
    for k, spec in enumerate(cases):
        case, balls = spec.name, spec.balls
        say(f"scaling [{k + 1}/{len(cases)}] {case} ...")
        try:
            res = run_case(spec, echo=echo)
        except Exception as e:  # noqa: BLE001 - e.g. a family that does not fit: one failed row
            out += [{"case": case, "metric": "status", "value": 0, "unit": "1 = success"},
                    {"case": case, "metric": "error", "value": f"{type(e).__name__}: {e}"[:160], "unit": ""}]
            say(f"  {case}: not generated ({e})")
            continue
        out += case_rows(case, res)
        rep = res.get("report") or {}
        ph = _phase_times(rep)
        ver = res.get("verify") or {}
        say(f"  {case}: {'ok' if res.get('ok') else 'FAILED'} in {res.get('wall', math.nan):.1f} s, "
            f"{rep.get('iterations')} it, cost {rep.get('cost')}, verified {bool(ver.get('ok'))}"
            + (f" (worst {ver.get('worst')})" if ver.get("worst") else "")
            + f"; rrt {ph['rrt_time'] or 0:.1f} s, coarse {ph['coarse_time']:.1f} s, fine {ph['fine_time']:.1f} s, "
              f"{ph['windows']} windows" + ("" if res.get("ok") else f": {res.get('error')}"))
        done.append((spec, res))
        if res.get("ok") and _casadi_wanted(quick, casadi, balls):
            say(f"  {case}: CasADi reference ...")
            ref = run_in_child("casadi", (res["raw"], res["coil_indices"], res["knot_coils"]), CASADI_TIMEOUT_S)
            if ref.get("ok"):
                out += [{"case": case, "metric": "casadi_wall_time", "value": ref["total_s"], "unit": "s"},
                        {"case": case, "metric": "casadi_iterations", "value": ref["iterations"], "unit": "1"},
                        {"case": case, "metric": "casadi_cost", "value": ref["cost"], "unit": "SI"},
                        {"case": case, "metric": "casadi_status", "value": 1 if ref["success"] else 0,
                         "unit": f"1 = success ({ref['status']})"},
                        {"case": case, "metric": "time_ratio", "value": res["wall"] / ref["total_s"],
                         "unit": "planner / CasADi"},
                        {"case": case, "metric": "cost_ratio",
                         "value": (rep.get("cost") / ref["cost"]) if ref["cost"] else math.nan,
                         "unit": "planner / CasADi"}]
                say(f"  {case}: CasADi {ref['total_s']:.1f} s, cost {ref['cost']:.6g}, {ref['status']}")
            else:
                out.append({"case": case, "metric": "casadi_error", "value": str(ref.get("error"))[:160], "unit": ""})
                say(f"  {case}: CasADi failed: {ref.get('error')}")
    groups: dict[tuple, list] = {}
    for spec, res in done:
        if res.get("ok"):
            groups.setdefault((spec.coils, spec.obstacles, spec.cost), []).append((spec.balls, res["wall"]))
    for (coils, obstacles, cost), pts in sorted(groups.items()):
        if len({b for b, _ in pts}) >= 2:
            e = growth_exponent([b for b, _ in pts], [w for _, w in pts])
            out.append({"case": f"fit_{coils}x{coils}_{'obs' if obstacles else 'free'}_{cost}",
                        "metric": "growth_exponent", "value": e, "unit": f"d log t / d log M over {len(pts)} plans"})
    return out


if __name__ == "__main__":  # pragma: no cover - python -m magman_drake.bench.scaling [--full] [--casadi]
    args = sys.argv[1:]
    if args[:1] == ["--child"]:
        sys.exit(_child_main(args[1]))
    table = rows("--full" not in args, casadi=True if "--casadi" in args else None)
    for r in table:
        print(f"{r['case']:24s} {r['metric']:18s} {r['value']!s:>14} {r['unit']}")
