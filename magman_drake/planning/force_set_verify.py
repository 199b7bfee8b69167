"""The independent check of a force-set plan (DEPMan, AcouMan): what any plan must satisfy,
recomputed from the trajectory alone, not the planner's own claim.

* the dynamics: each step against the closed-form zero-order hold of the object's dynamics
  (first order r' = gain F: r_n+1 = r_n + gain h F; second order r'' = -d r' + gain F:
  the exponential formulas), written out here rather than taken from the planner's
  ``ObjectDynamics.discrete`` (a matrix exponential);
* every stored force within the platform's disc |u| <= ``max_lateral_force_n``;
* every stored force equal to the platform's model force of the stored inputs at the stored
  positions (``platform.input_force``, AcouMan with the stored pressure points), within
  :data:`FORCE_MODEL_RTOL` (the issue's 1e-3);
* separation, clearance and workspace in continuous time: first order, exactly along the
  straight segments the held forces make (:func:`~magman_drake.planning.geometry.polyline_min_distances`);
  second order, along the arcs with the drag's error bound
  (:func:`~magman_drake.planning.geometry.continuous_min_distances`);
* the start equal to the task's, the final positions within :data:`GOAL_TOLERANCE_RADII` object
  radii of the goals: a fifth of the object (DEPMan 5 um, AcouMan 0.8 mm), half or less of the
  tracking error the issue accepts (10 um, 2 mm), far above what the allocation's tolerance
  leaves (well under 1 um and 0.1 mm).

Tolerances are fractions of the object's radius, so they mean the same at every scale.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from magman_drake.planning import geometry
from magman_drake.planning.force_set_task import ForceSetTask, force_text, length_text
from magman_drake.trajectory import Trajectory

GOAL_TOLERANCE_RADII = 0.2        # final position error allowed [object radii]
DYNAMICS_TOL_RADII = 1e-6         # a step's position residual allowed [object radii]
GEOMETRY_TOL_RADII = 1e-4         # separation / clearance / workspace shortfall allowed [object radii]
FORCE_MODEL_RTOL = 1e-3           # |u - model force of the inputs| / max(|model force|, 1 % of the disc)
FORCE_LIMIT_RTOL = 1e-6           # |u| above the disc radius allowed, relative


@dataclass
class ForceSetCheck:
    """What :func:`verify_force_set_plan` found (SI units; minima over the whole motion).

    ok: every check passed; failure: the first that did not, as one sentence (None if ok).
    dynamics_residual_m: the largest position residual of a step [m] (velocity_residual_mps
    [m/s] for second order); max_force_n, force_limit_n [N]; force_model_relative_error;
    min_separation_m / required_separation_m, min_clearance_m / required_clearance_m (from a
    circle's boundary; inf without circles or pairs); min_workspace_margin_m (>= 0 inside);
    start_error_m; final_position_error_m (M,); final_speed_mps (second order, else 0);
    goal_tolerance_m.
    """

    ok: bool
    failure: str | None
    dynamics_residual_m: float
    velocity_residual_mps: float
    max_force_n: float
    force_limit_n: float
    force_model_relative_error: float
    min_separation_m: float
    required_separation_m: float
    min_clearance_m: float
    required_clearance_m: float
    min_workspace_margin_m: float
    start_error_m: float
    final_position_error_m: list
    final_speed_mps: float
    goal_tolerance_m: float

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in asdict(self).items()}


def _steps(dyn, t, x, u):
    """(position residuals (N-1, M) [m], velocity residuals (N-1, M) [m/s]) of the stored steps
    against the closed-form zero-order hold."""
    h = np.diff(t)[:, None, None]                    # (N-1, 1, 1)
    if dyn.order == 1:
        pred = x[:-1] + dyn.gain * h * u
        return np.linalg.norm(x[1:] - pred, axis=-1), np.zeros(u.shape[:2])
    d, g = dyn.drag_per_s, dyn.gain
    p, v = x[:, :, [0, 2]], x[:, :, [1, 3]]
    if d > 0:
        e = np.exp(-d * h)
        p1 = p[:-1] + v[:-1] * (1.0 - e) / d + g * u * (h / d - (1.0 - e) / d ** 2)
        v1 = e * v[:-1] + g * u * (1.0 - e) / d
    else:
        p1 = p[:-1] + v[:-1] * h + 0.5 * g * u * h * h
        v1 = v[:-1] + g * u * h
    return np.linalg.norm(p[1:] - p1, axis=-1), np.linalg.norm(v[1:] - v1, axis=-1)


def _minima(task: ForceSetTask, traj: Trajectory) -> dict:
    """Continuous-time minima (module docstring) and where they are, in
    :mod:`~magman_drake.planning.geometry`'s conventions."""
    p = task.platform
    dyn = task.dynamics
    circles = task.circle_list()
    lo, hi = np.asarray(p.workspace_min, float), np.asarray(p.workspace_max, float)
    if dyn.order == 1:
        rep = geometry.polyline_min_distances(traj.positions(), circles, plate_min=lo, plate_max=hi)
        return {"sep": rep["min_separation_m"], "sep_at": rep["min_separation_at"],
                "clr": rep["min_clearance_m"], "clr_at": rep["min_clearance_at"],
                "box": rep["min_plate_margin_m"], "box_at": rep["min_plate_margin_at"], "fraction": True}
    rep = geometry.continuous_min_distances(traj, circles, p.object_radius_m, m_eff=1.0 / dyn.gain,
                                            plate_min=lo, plate_max=hi, drag=dyn.drag_per_s / dyn.gain)
    return {"sep": rep["min_separation_m"], "sep_at": rep["min_separation_at"],
            "clr": rep["min_clearance_m"], "clr_at": rep["min_clearance_at"],
            "box": rep["min_plate_margin_m"], "box_at": rep["min_plate_margin_at"], "fraction": False}


def _time_of(traj, at, fraction: bool) -> float:
    """The time [s] of a minimum's location (step, ..., fraction or time)."""
    if at is None:
        return float("nan")
    if not fraction:
        return float(at[-1])
    n = int(at[0])
    return float(traj.t[n] + at[-1] * (traj.t[n + 1] - traj.t[n]))


def verify_force_set_plan(task: ForceSetTask, traj: Trajectory) -> ForceSetCheck:
    """Independent check of the plan ``traj`` for ``task`` (module docstring); never raises for a
    plan that fails a check (``ok`` False, ``failure`` says which), ValueError for a trajectory of
    another shape than the task's."""
    p, dyn = task.platform, task.dynamics
    M, w = task.num_objects, dyn.state_width
    if traj.x.shape[1:] != (M, w):
        raise ValueError(f"the plan has states {traj.x.shape[1:]}, the task (M, w) = {(M, w)}")
    if traj.inputs is None or traj.actuators is None:
        raise ValueError("the plan has no actuator inputs (inputs, actuators)")
    R = p.object_radius_m
    L = lambda v: length_text(p, v)  # noqa: E731
    failures = []
    dyn_res, vel_res = _steps(dyn, traj.t, traj.x, traj.u)
    dres, vres = float(dyn_res.max(initial=0.0)), float(vel_res.max(initial=0.0))
    if dres > DYNAMICS_TOL_RADII * R:
        n, k = np.unravel_index(int(np.argmax(dyn_res)), dyn_res.shape)
        failures.append(f"step {n} of object {k} is {L(dres)} off its dynamics under the stored force")
    vel_scale = DYNAMICS_TOL_RADII * R / max(float(np.diff(traj.t).min()), 1e-12)
    if not failures and vres > vel_scale:
        n, k = np.unravel_index(int(np.argmax(vel_res)), vel_res.shape)
        failures.append(f"step {n} of object {k} ends {vres:.3g} m/s off its dynamics' velocity")
    fmag = np.linalg.norm(traj.u, axis=-1)
    fmax, limit = float(fmag.max(initial=0.0)), float(p.max_lateral_force_n)
    if fmax > limit * (1.0 + FORCE_LIMIT_RTOL):
        n, k = np.unravel_index(int(np.argmax(fmag)), fmag.shape)
        failures.append(f"the force on object {k} at knot {n} is {force_text(fmax)}, beyond {p.name}'s disc "
                        f"{force_text(limit)}")
    # the model's force of the stored inputs at the stored positions
    floor = 0.01 * limit
    rel = 0.0
    worst = None
    r = traj.positions()
    if traj.inputs.shape != (traj.u.shape[0], p.actuator_positions.shape[0]):
        failures.append(f"the plan stores {traj.inputs.shape} inputs, {p.name} has "
                        f"{p.actuator_positions.shape[0]} actuators per knot")
    else:
        for n in range(traj.u.shape[0]):
            detail = {k: v[n] for k, v in traj.input_detail.items()}
            f = p.input_force(r[n], traj.inputs[n], detail or None)
            e = np.linalg.norm(traj.u[n] - f, axis=-1) / np.maximum(np.linalg.norm(f, axis=-1), floor)
            if e.max() > rel:
                rel, worst = float(e.max()), (n, int(np.argmax(e)))
        if rel > FORCE_MODEL_RTOL:
            failures.append(f"the stored force on object {worst[1]} at knot {worst[0]} is {rel:.2g} (relative) "
                            f"from {p.name}'s force of the stored inputs there")
    mins = _minima(task, traj)
    gtol = GEOMETRY_TOL_RADII * R
    if M > 1 and mins["sep"] < task.separation_m - gtol:
        _, i, j, _ = mins["sep_at"]
        failures.append(f"objects {i} and {j} come {L(mins['sep'])} apart at t = "
                        f"{_time_of(traj, mins['sep_at'], mins['fraction']):.3f} s, need {L(task.separation_m)}")
    if len(task.circles) and mins["clr"] < task.clearance_m - gtol:
        _, k, c, _ = mins["clr_at"]
        failures.append(f"object {k} comes {L(mins['clr'])} from the boundary of circle {c} at t = "
                        f"{_time_of(traj, mins['clr_at'], mins['fraction']):.3f} s, need {L(task.clearance_m)}")
    if mins["box"] < -gtol:
        k = mins["box_at"][1]
        failures.append(f"object {k} leaves the workspace by {L(-mins['box'])} at t = "
                        f"{_time_of(traj, mins['box_at'], mins['fraction']):.3f} s")
    start_err = float(np.max(np.abs(traj.x[0] - task.x_start)))
    if start_err > DYNAMICS_TOL_RADII * R:
        failures.append(f"the plan starts {L(start_err)} from the task's start")
    final = np.linalg.norm(r[-1] - task.goal_positions, axis=-1)
    goal_tol = GOAL_TOLERANCE_RADII * R
    if final.max() > goal_tol:
        k = int(np.argmax(final))
        failures.append(f"object {k} ends {L(final[k])} from its goal, more than {L(goal_tol)}")
    speed = float(np.linalg.norm(traj.x[-1][:, [1, 3]], axis=-1).max()) if dyn.order == 2 else 0.0
    return ForceSetCheck(ok=not failures, failure=failures[0] if failures else None, dynamics_residual_m=dres,
                         velocity_residual_mps=vres, max_force_n=fmax, force_limit_n=limit,
                         force_model_relative_error=rel, min_separation_m=float(mins["sep"]),
                         required_separation_m=task.separation_m, min_clearance_m=float(mins["clr"]),
                         required_clearance_m=task.clearance_m, min_workspace_margin_m=float(mins["box"]),
                         start_error_m=start_err, final_position_error_m=[float(v) for v in final],
                         final_speed_mps=speed, goal_tolerance_m=goal_tol)
