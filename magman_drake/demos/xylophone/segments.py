"""Single-ball segments on a ball's lane: planner.plan on a generated one-ball scenario whose plate
is the lane (or a minimum-jerk fallback), over horizons on the control period grid."""

import dataclasses
import math

import numpy as np

from magman_drake.demos.xylophone.braking import brake_segment
from magman_drake.demos.xylophone.errors import XylophoneError
from magman_drake.model.platform import Platform
from magman_drake.planning import headroom, planner
from magman_drake.scenario import parse_scenario
from magman_drake.trajectory import Trajectory, minimum_jerk

RETRY_STEP_S = 0.05  # horizons tried from the shortest up in steps of this [s]
SATURATED_UTILISATION = 0.9  # an approach is passed over for a longer one when it asks for more than this
SATURATED_SHARE = 0.5        # share of the coils' force (in its direction) on more than this share of its knots


def lane_platform(platform: Platform, inst, lane) -> Platform:
    """``platform`` with its plate cut to the lane's tangent interval [lane.lo, lane.hi] [m]."""
    ax = inst.tangent_axis
    lo, hi = platform.plate_min.copy(), platform.plate_max.copy()
    lo[ax], hi[ax] = lane.lo, lane.hi
    return Platform(dataclasses.replace(platform.params, plate_min_m=lo.tolist(), plate_max_m=hi.tolist()))


def plan_segment(lane_p: Platform, x0, x1, horizon: float, period: float, name: str, overrides: dict,
                 use_planner: bool = True):
    """One single-ball segment from state x0 to x1 (4,) [m, m/s] over ``horizon`` [s] (a multiple of
    ``period`` [s]) on the lane platform ``lane_p``; ``overrides``: the scenario's platform overrides.

    Returns (x (N, 4), u (N-1, 2) [N], method).  Raises ValueError (PlanningError is one) if there is
    no such segment.
    """
    raw = {"name": name,
           "platform": {**overrides, "plate_min_m": lane_p.plate_min.tolist(),
                        "plate_max_m": lane_p.plate_max.tolist()},
           "balls": [{"start": [float(x0[0]), float(x0[2])], "goal": [float(x1[0]), float(x1[2])],
                      "start_velocity": [float(x0[1]), float(x0[3])],
                      "goal_velocity": [float(x1[1]), float(x1[3])]}],
           "plan": {"horizon": float(horizon), "init": "straight", "cost": "force", "solver": "scp",
                    "headroom": False}}  # the note's time is the segment's horizon
    if use_planner:
        sc = parse_scenario(raw, name, limits=False)  # segments may be shorter than a file's horizon
        res = planner.plan(sc, lane_p, period_s=period)
        traj = res.trajectory
        if traj.x.shape[0] != int(round(horizon / period)) + 1:
            raise ValueError(f"{name}: planner returned {traj.x.shape[0]} knots for {horizon} s")
        return traj.x[:, 0], traj.u[:, 0], "planner"
    traj = minimum_jerk(lane_p, x0[None], x1[None], horizon, period)
    bad = force_infeasible(lane_p, traj)
    if bad is not None:
        raise ValueError(f"{name}: minimum-jerk segment needs {bad}")
    return traj.x[:, 0], traj.u[:, 0], "minimum_jerk"


def force_infeasible(platform: Platform, traj: Trajectory) -> str | None:
    """None if every held force u[n] [N] is in {G(x[n]) v : 0 <= v <= 1}, else a description."""
    from scipy.optimize import lsq_linear

    p = traj.x[:-1, 0][:, [0, 2]]
    for n in range(p.shape[0]):
        G = platform.G(p[n])
        r = lsq_linear(G, traj.u[n, 0], bounds=(0.0, 1.0))
        err = float(np.linalg.norm(G @ r.x - traj.u[n, 0]))
        if err > 1e-4 + 1e-3 * float(np.linalg.norm(traj.u[n, 0])):
            return (f"a force of {np.linalg.norm(traj.u[n, 0]) * 1e3:.1f} mN at t = {traj.t[n]:.2f} s that the coils "
                    f"cannot produce at ({p[n, 0] * 1e3:.0f}, {p[n, 1] * 1e3:.0f}) mm")
    return None


def _tight(platform: Platform, x, u, period: float) -> bool:
    """Whether the segment (x (N, 4), u (N-1, 2)) asks for more than :data:`SATURATED_UTILISATION`
    of the force the coils give in its direction (:func:`~magman_drake.planning.headroom.force_utilisation`)
    on more than :data:`SATURATED_SHARE` of its knots."""
    traj = Trajectory(t=np.arange(x.shape[0]) * period, x=x[:, None], u=u[:, None])
    ut = np.nan_to_num(headroom.force_utilisation(platform, traj)[:, 0], nan=0.0)
    return bool(np.mean(ut > SATURATED_UTILISATION) > SATURATED_SHARE)


def _horizons(t_min: float, t_max: float, period: float, name: str, prefer: float | None) -> list[int]:
    """Horizons [knots] to try: ``prefer`` [s] (clipped) first if given, then from t_min [s] (rounded
    up to the grid) in RETRY_STEP_S steps, and t_max [s]."""
    n_min = max(2, int(math.ceil(t_min / period - 1e-9)))
    n_max = int(math.floor(t_max / period + 1e-9))
    if n_max < n_min:
        raise XylophoneError(f"{name}: needs about {t_min:.2f} s, has {t_max:.2f} s")
    step = max(1, int(round(RETRY_STEP_S / period)))
    tried = list(range(n_min, n_max + 1, step))
    if tried[-1] != n_max:
        tried.append(n_max)
    if prefer is not None:
        n_pref = min(n_max, max(n_min, int(math.floor(prefer / period + 1e-9))))
        tried = [n_pref] + [n for n in tried if n != n_pref]
    return tried


def plan_with_retries(lane_p, x0, x1, t_min: float, t_max: float, period: float, name: str, overrides,
                      use_planner: bool, progress, prefer: float | None = None, headroom: bool = False):
    """:func:`plan_segment` x0 -> x1 over the first horizon in [t_min, t_max] [s] that works (``prefer``
    [s] first if given; a planner that breaks falls back to minimum jerk); returns (x, u, method,
    steps) or raises XylophoneError with the last reason.  ``headroom``: a segment that saturates the
    coils for most of its knots (:func:`_tight`) is passed over for the next longer horizon that
    does not; if every one does, the first that works."""
    tried = _horizons(t_min, t_max, period, name, prefer)
    last, first = None, None
    for n in tried:
        try:
            x, u, method = plan_segment(lane_p, x0, x1, n * period, period, name, overrides, use_planner)
            if not headroom or not _tight(lane_p, x, u, period):
                return x, u, method, n
            first = first or (x, u, method, n)
            continue
        except ValueError as e:  # PlanningError is a ValueError
            last = str(e)
        except Exception as e:  # noqa: BLE001 - a broken planner: fall back to minimum jerk once
            if not use_planner:
                raise
            last = f"planner error {type(e).__name__}: {e}"
            if progress:
                progress(f"  {name}: {last}; falling back to minimum-jerk segments")
            try:
                x, u, method = plan_segment(lane_p, x0, x1, n * period, period, name, overrides, False)
                return x, u, method, n
            except ValueError as e2:
                last = str(e2)
    if first is not None:
        return first
    n_min, n_max = min(tried), max(tried)
    raise XylophoneError(f"{name}: no feasible motion in {n_min * period:.2f}-{n_max * period:.2f} s "
                         f"({last.split(': ', 1)[-1] if last else 'unknown'})")


def plan_approach(lane_p, x_strike, normal, depth_m: float, force_n: float, m_eff: float, x_rest,
                  t_min: float, t_max: float, period: float, name: str, overrides, use_planner: bool, progress):
    """rest -> strike in t_min..t_max [s]: a planned segment to the brake point ``depth_m`` [m] before
    the strike, then :func:`brake_segment` with the braking force ``force_n`` [N] on mass ``m_eff``
    [kg] (depth 0: planned to the strike), on the shortest horizon that leaves the tracker force
    (``headroom`` of :func:`plan_with_retries`: a run-up that asks for all the coils have cannot make up
    a lag, and its strike is late).  Returns (x, u, method, steps) like :func:`plan_with_retries`."""
    if depth_m <= 0:
        return plan_with_retries(lane_p, x_rest, x_strike, t_min, t_max, period, name, overrides,
                                 use_planner, progress, headroom=True)
    xb, ub = brake_segment(x_strike, normal, depth_m, force_n, m_eff, period)
    nb = ub.shape[0]
    bad = force_infeasible(lane_p, Trajectory(t=np.arange(nb + 1) * period, x=xb[:, None], u=ub[:, None]))
    if bad is not None:
        raise XylophoneError(f"{name}: the braking part needs {bad} (lower xylophone.brake_force_n)")
    x, u, method, n = plan_with_retries(lane_p, x_rest, xb[0], t_min - nb * period, t_max - nb * period,
                                        period, name, overrides, use_planner, progress, headroom=True)
    return np.concatenate([x, xb[1:]]), np.concatenate([u, ub]), method, n + nb
