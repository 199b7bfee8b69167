"""Tracking metrics of a run against its plan, from a log (see diagram.run_closed_loop).

All distances in metres, times in seconds.
"""

import numpy as np

SETTLING_BAND_M = 1e-3
SATURATION_REL_TOL = 0.05
SATURATION_ABS_TOL_N = 5e-4


def _pairwise_min(p: np.ndarray) -> float:
    """Smallest centre distance between two balls over all samples; p is (S, M, 2)."""
    m = p.shape[1]
    if m < 2:
        return float("inf")
    i, j = np.triu_indices(m, 1)
    return float(np.min(np.linalg.norm(p[:, i] - p[:, j], axis=-1)))


def saturated_fraction(log: dict, platform) -> float:
    """Share of (sample, ball) pairs whose desired force the currents did not achieve.

    The currents decided at t_k are logged at t_k+1 (held over [t_k, t_k+1]); the
    model force they give at the measured position of t_k is compared with the
    desired force of t_k.  A sample is saturated when the shortfall exceeds 5 % of
    the desired force plus 0.5 mN.
    """
    fd = np.asarray(log["forces_desired"])[:-1]
    if fd.shape[0] == 0:
        return 0.0
    cur = np.asarray(log["currents"])[1:]
    pos = np.asarray(log["measured"])[:-1]
    achieved = np.einsum("smak,sk->sma", platform.G(pos.reshape(-1, 2)).reshape(*pos.shape[:2], 2, -1),
                         platform.current_to_activation(cur))
    short = np.linalg.norm(achieved - fd, axis=-1)
    tol = SATURATION_REL_TOL * np.linalg.norm(fd, axis=-1) + SATURATION_ABS_TOL_N
    return float(np.mean(short > tol))


def contact_summary(contacts) -> dict:
    """The ball-ball contacts a physics recorded (BallContact.as_dict entries, or None where no
    physics was watched: hardware), summed up (JSON-able, SI units):

    ball_contacts: their number (None: unknown); ball_contact_pairs: the pairs [i, j] that
    touched; ball_contact_peak_impulse_n_s, ball_contact_total_impulse_n_s: the largest and
    the summed impulse [N s]; ball_contact_list: the contacts themselves.
    """
    if contacts is None:
        return {"ball_contacts": None, "ball_contact_pairs": [], "ball_contact_peak_impulse_n_s": 0.0,
                "ball_contact_total_impulse_n_s": 0.0, "ball_contact_list": []}
    contacts = [dict(c) for c in contacts]
    impulses = [float(c["impulse_n_s"]) for c in contacts]
    return {"ball_contacts": len(contacts),
            "ball_contact_pairs": sorted({tuple(int(b) for b in c["balls"]) for c in contacts}),
            "ball_contact_peak_impulse_n_s": max(impulses, default=0.0),
            "ball_contact_total_impulse_n_s": float(sum(impulses)),
            "ball_contact_list": contacts}


def tracking_metrics(log: dict, trajectory, platform, obstacles=(), contacts=None) -> dict:
    """Tracking metrics of one run from its log, SI units.

    rms_error_m, max_error_m: |r - r*| over every sample and ball;
    final_error_m: largest distance of a ball from its final planned position at the end;
    final_speed_mps: largest ball speed at the end;
    settling_time_s: time after the plan ends until every ball stays within 1 mm
        of its goal for the rest of the log (0 if already settled; inf if never);
    min_separation_m: smallest centre distance between balls (inf for one ball);
    min_clearance_m: smallest distance from a ball's surface to an obstacle (inf if none);
    saturated_fraction: see saturated_fraction();
    the :func:`contact_summary` of ``contacts``, the ball-ball contacts the physics recorded
    (a contact of 80 us at 0.5 m/s falls between two 10 ms log samples; None: none watched);
    collision: whether balls touched each other (in the log or in the physics' record) or an
        obstacle: a fault of the plan or of the tracking.
    left_plate: see left_plate() (empty if every ball stayed on the plate).
    """
    t = np.asarray(log["t"])
    x, xr = np.asarray(log["x"]), np.asarray(log["x_ref"])
    p = x[:, :, [0, 2]]
    err = np.linalg.norm(p - xr[:, :, [0, 2]], axis=-1)
    goal = trajectory.x[-1][:, [0, 2]]
    dist_goal = np.linalg.norm(p - goal[None], axis=-1).max(axis=1)
    outside = np.flatnonzero(dist_goal > SETTLING_BAND_M)
    t_end = trajectory.t[-1]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == len(t) - 1:
        settling = float("inf")
    else:
        settling = max(0.0, float(t[outside[-1] + 1] - t_end))
    rb = platform.ball_radius
    clearance = float("inf")
    for obs in obstacles:
        clearance = min(clearance, float(np.min(obs.distance(p))) - rb)
    sep = _pairwise_min(p)
    out = {
        "rms_error_m": float(np.sqrt(np.mean(err ** 2))),
        "max_error_m": float(np.max(err)),
        "final_error_m": float(np.max(np.linalg.norm(p[-1] - goal, axis=-1))),
        "final_speed_mps": float(np.max(np.linalg.norm(x[-1][:, [1, 3]], axis=-1))),
        "settling_time_s": settling,
        "min_separation_m": sep,
        "min_clearance_m": clearance,
        "saturated_fraction": saturated_fraction(log, platform) if "measured" in log else float("nan"),
    }
    out.update(contact_summary(contacts))
    out["collision"] = bool(sep < 2 * rb or clearance < 0 or out["ball_contacts"])
    out["left_plate"] = left_plate(t, p, platform)
    return out


def left_plate(t, p, platform) -> list[dict]:
    """The balls whose centre left the plate (a real ball falls off there): per ball, the first
    sample off it, ``{"ball": k, "time_s": t, "position_m": [x, y]}``, in the order they left.

    t (S,) [s], p (S, M, 2) [m] logged positions."""
    t, p = np.asarray(t), np.asarray(p)
    off = ~platform.on_plate(p.reshape(-1, 2)).reshape(p.shape[:2])  # (S, M)
    out = []
    for k in np.flatnonzero(off.any(axis=0)):
        n = int(np.argmax(off[:, k]))
        out.append({"ball": int(k), "time_s": float(t[n]), "position_m": [float(v) for v in p[n, k]]})
    return sorted(out, key=lambda e: e["time_s"])


def force_set_tracking_metrics(log: dict, trajectory, platform, obstacles=()) -> dict:
    """Tracking metrics of a run on a platform planned in its force set (DEPMan, AcouMan) from its
    log (force_set_loop.run_force_set_loop), SI units, through the platform's interface:

    rms_error_m, max_error_m: |r - r*| over every sample and object (true positions);
    final_error_m: largest distance of an object from its planned final position at the end;
    min_separation_m, min_clearance_m: as :func:`tracking_metrics` (the platform's object radius);
    collision: two objects touching (centres closer than 2 r) or one touching an obstacle;
    below_separation: two objects closer than the platform's min_separation_m (AcouMan: their
        pressure points could come closer than 35 mm);
    left_workspace: the objects whose centre left the workspace (as :func:`left_plate`);
    allocation_time_median_s, allocation_time_p95_s: the allocator's wall time per tick;
    allocation_failures: ticks whose inputs missed the requested force (the allocator's tolerance);
    force_error_rel_max: the largest |F_true - F_requested| / max_lateral_force_n over the ticks
    the allocator reached (the model at the estimate against the truth).
    """
    dyn = platform.dynamics
    t = np.asarray(log["t"])
    p = dyn.positions(np.asarray(log["x"]))
    pr = dyn.positions(np.asarray(log["x_ref"]))
    err = np.linalg.norm(p - pr, axis=-1)
    goal = trajectory.positions()[-1]
    rb = platform.object_radius_m
    clearance = float("inf")
    for obs in obstacles:
        clearance = min(clearance, float(np.min(obs.distance(p))) - rb)
    sep = _pairwise_min(p)
    lo, hi = platform.workspace_min, platform.workspace_max
    off = np.any((p < lo) | (p > hi), axis=-1)
    left = [{"object": int(k), "time_s": float(t[int(np.argmax(off[:, k]))]),
             "position_m": [float(v) for v in p[int(np.argmax(off[:, k])), k]]}
            for k in np.flatnonzero(off.any(axis=0))]
    ts = np.asarray(log.get("allocation_time_s", np.zeros(0)), dtype=float)[1:]
    ok = np.asarray(log.get("allocation_success", np.ones(len(t), bool)), dtype=bool)
    fd, f = np.asarray(log["forces_desired"]), np.asarray(log["forces"])
    # the force asked for at t_k acts over [t_k, t_k+1] and is logged as acting at t_k+1
    gap = np.linalg.norm(f[1:] - fd[:-1], axis=-1).max(axis=1) / platform.max_lateral_force_n if len(t) > 1 else np.zeros(0)
    reached = ok[1:] if ok.shape[0] == len(t) else np.ones(max(len(t) - 1, 0), bool)
    return {
        "rms_error_m": float(np.sqrt(np.mean(err ** 2))),
        "max_error_m": float(np.max(err)),
        "final_error_m": float(np.max(np.linalg.norm(p[-1] - goal, axis=-1))),
        "min_separation_m": sep,
        "min_clearance_m": clearance,
        "collision": bool(sep < 2 * rb or clearance < 0),
        "below_separation": bool(sep < platform.min_separation_m - 1e-12),
        "left_workspace": left,
        "allocation_time_median_s": float(np.median(ts)) if ts.size else float("nan"),
        "allocation_time_p95_s": float(np.percentile(ts, 95)) if ts.size else float("nan"),
        "allocation_failures": int(np.sum(~reached)),
        "force_error_rel_max": float(np.max(gap[reached])) if np.any(reached) else float("nan"),
        "platform": platform.name,
    }
