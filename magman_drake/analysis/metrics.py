"""Tracking metrics of a run against its plan, from a log (diagram.run_closed_loop, MagMan's, or
force_set_loop.run_force_set_loop, DEPMan's and AcouMan's: the same keys).

The logged states are [x, xd, y, yd] per ball (MagMan, AcouMan) or [x, y] (first-order
dynamics, DEPMan); the metrics read positions (and speeds) from either layout, and the
platform's ``object_radius_m``, ``workspace_min`` and ``workspace_max``, which every platform
has.  All distances in metres, times in seconds.
"""

import numpy as np

SETTLING_BAND_RADII = 0.1  # the settling band, in object radii (1 mm for MagMan's 10 mm ball)
SATURATION_REL_TOL = 0.05
SATURATION_ABS_TOL_N = 5e-4
SATURATION_ABS_TOL_DISC = 0.01  # force-set platforms: of the force disc's radius (max_lateral_force_n)


def state_positions(x) -> np.ndarray:
    """(..., 2) [m]: the positions of logged states (..., 4) [x, xd, y, yd] or (..., 2) [x, y]."""
    x = np.asarray(x)
    return x if x.shape[-1] == 2 else x[..., [0, 2]]


def final_speeds(t, x) -> np.ndarray:
    """(M,) [m/s]: each ball's speed at the log's end: the velocity states where the states have
    them, else the positions' difference over the last two samples (0 with one sample)."""
    x = np.asarray(x)
    if x.shape[-1] == 4:
        return np.linalg.norm(x[-1][:, [1, 3]], axis=-1)
    if x.shape[0] < 2:
        return np.zeros(x.shape[1])
    return np.linalg.norm(x[-1] - x[-2], axis=-1) / float(t[-1] - t[-2])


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

    A force-set platform's log says what its allocator's model gives (``forces_allocated``,
    logged like the currents): that is compared with the desired force, the shortfall allowed
    5 % plus 1 % of the force disc's radius (``max_lateral_force_n``).
    """
    fd = np.asarray(log["forces_desired"])[:-1]
    if fd.shape[0] == 0:
        return 0.0
    if "forces_allocated" in log:
        short = np.linalg.norm(np.asarray(log["forces_allocated"])[1:] - fd, axis=-1)
        tol = SATURATION_REL_TOL * np.linalg.norm(fd, axis=-1) + SATURATION_ABS_TOL_DISC * platform.max_lateral_force_n
        return float(np.mean(short > tol))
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
    final_speed_mps: largest ball speed at the end (:func:`final_speeds`);
    settling_time_s: time after the plan ends until every ball stays within
        :data:`SETTLING_BAND_RADII` radii (1 mm on MagMan, 2.5 um on DEPMan, 0.4 mm on AcouMan)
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
    p = state_positions(x)
    err = np.linalg.norm(p - state_positions(xr), axis=-1)
    goal = trajectory.positions()[-1]
    rb = platform.object_radius_m
    dist_goal = np.linalg.norm(p - goal[None], axis=-1).max(axis=1)
    outside = np.flatnonzero(dist_goal > SETTLING_BAND_RADII * rb)
    t_end = trajectory.t[-1]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == len(t) - 1:
        settling = float("inf")
    else:
        settling = max(0.0, float(t[outside[-1] + 1] - t_end))
    clearance = float("inf")
    for obs in obstacles:
        clearance = min(clearance, float(np.min(obs.distance(p))) - rb)
    sep = _pairwise_min(p)
    out = {
        "rms_error_m": float(np.sqrt(np.mean(err ** 2))),
        "max_error_m": float(np.max(err)),
        "final_error_m": float(np.max(np.linalg.norm(p[-1] - goal, axis=-1))),
        "final_speed_mps": float(np.max(final_speeds(t, x))),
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
    """The balls whose centre left the plate (a real ball falls off there; on a force-set platform
    the workspace its force disc was measured over): per ball, the first sample off it,
    ``{"ball": k, "time_s": t, "position_m": [x, y]}``, in the order they left.

    t (S,) [s], p (S, M, 2) [m] logged positions."""
    t, p = np.asarray(t), np.asarray(p)
    lo, hi = platform.workspace_min - 1e-12, platform.workspace_max + 1e-12
    off = ~np.all((p >= lo) & (p <= hi), axis=-1)  # (S, M): Platform.on_plate's test, on any platform
    out = []
    for k in np.flatnonzero(off.any(axis=0)):
        n = int(np.argmax(off[:, k]))
        out.append({"ball": int(k), "time_s": float(t[n]), "position_m": [float(v) for v in p[n, k]]})
    return sorted(out, key=lambda e: e["time_s"])


def allocation_timing(log: dict, period_s: float) -> dict:
    """How the allocation of a force-set platform's run kept up, from its log
    (force_set_loop.run_force_set_loop; the construction's cold allocation, sample 0, left out):
    allocation_time_median_s, allocation_time_p95_s, allocation_time_max_s [s] per tick,
    allocation_time_over_period: the share of ticks slower than the control period ``period_s``,
    allocation_failures: ticks whose force was not reached, allocation_failure_fraction."""
    a = np.asarray(log["allocation_time_s"], dtype=float)[1:]
    ok = np.asarray(log["allocation_success"], dtype=bool)[1:]
    if a.size == 0:
        return {"allocation_time_median_s": float("nan"), "allocation_time_p95_s": float("nan"),
                "allocation_time_max_s": float("nan"), "allocation_time_over_period": 0.0,
                "allocation_failures": 0, "allocation_failure_fraction": 0.0}
    return {"allocation_time_median_s": float(np.median(a)), "allocation_time_p95_s": float(np.percentile(a, 95)),
            "allocation_time_max_s": float(a.max()), "allocation_time_over_period": float(np.mean(a > period_s)),
            "allocation_failures": int(np.sum(~ok)), "allocation_failure_fraction": float(np.mean(~ok))}
