"""The keep-out constraints of the path planner (eq. 3.7, 3.8, 3.14), checked exactly.

With r = ball radius and r_eps = safety margin a joint configuration of M balls is valid when

* every ball centre is within the plate bounds,
* every centre is at least circle radius + r + r_eps from every circle's centre,
* every pair of centres is at least 2 r + r_eps apart (or, where the platform says how far
  apart its objects must stay, ``separation_m`` + r_eps: AcouMan's pressure points).

Between two joint configurations every ball moves on a straight line with a common parameter,
so all distances along a motion are minimised in closed form.  Constraints are met to within
``Clearance.tol`` = 1 nm (so that starts placed exactly at the margin are accepted).

:meth:`Clearance.motion_ok` works on (M, 2) arrays; :meth:`Clearance.motion_ok_flat` and
:meth:`Clearance.configuration_ok_flat` take the flat coordinate lists an OMPL callback reads
and check small problems in plain Python (the NumPy calls cost more than the arithmetic there;
the two agree exactly, see the tests), larger ones through the array methods.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from magman_drake.model.obstacles import Circle
from magman_drake.planning.geometry import circle_arrays, polyline_min_distances

# Plain Python below this many distance checks per motion (ball-circle plus ball-pair terms).
_FLAT_MAX_TERMS = 60


@dataclass
class Clearance:
    """The keep-out constraints of the path planner (eq. 3.7, 3.8, 3.14).

    centers (C, 2) [m], radii (C,) [m] of the obstacle circles; ball_radius
    and safety_margin [m]; plate_min, plate_max (2,) [m]; labels names the
    circles in messages (default ``circle k``); separation_m [m] the centre distance two
    balls need before the safety margin (None: 2 ball_radius, touching).
    """

    centers: np.ndarray
    radii: np.ndarray
    ball_radius: float
    safety_margin: float
    plate_min: np.ndarray
    plate_max: np.ndarray
    labels: list[str] = field(default_factory=list)
    tol: float = 1e-9
    separation_m: float | None = None

    def __post_init__(self):
        self.centers = np.asarray(self.centers, dtype=float).reshape(-1, 2)
        self.radii = np.asarray(self.radii, dtype=float).reshape(-1)
        self.plate_min = np.asarray(self.plate_min, dtype=float)
        self.plate_max = np.asarray(self.plate_max, dtype=float)
        if not self.labels:
            self.labels = [f"circle {k}" for k in range(len(self.radii))]
        # required centre distances, minus the tolerance, squared
        self.obstacle_required = self.radii + self.ball_radius + self.safety_margin  # (C,)
        touching = 2.0 * self.ball_radius if self.separation_m is None else float(self.separation_m)
        self.pair_required = touching + self.safety_margin
        self._obs_req2 = np.maximum(self.obstacle_required - self.tol, 0.0) ** 2
        self._pair_req2 = max(self.pair_required - self.tol, 0.0) ** 2
        self._lo = self.plate_min - self.tol
        self._hi = self.plate_max + self.tol
        self._pairs = None
        self._box = (float(self._lo[0]), float(self._lo[1]), float(self._hi[0]), float(self._hi[1]))
        self._circle_list = [(float(c[0]), float(c[1]), float(r2)) for c, r2 in zip(self.centers, self._obs_req2)]

    def _pair_index(self, m):
        if self._pairs is None or self._pairs[0] != m:
            i, j = np.triu_indices(m, 1)
            self._pairs = (m, i, j)
        return self._pairs[1], self._pairs[2]

    def configuration_ok(self, q: np.ndarray) -> bool:
        """Whether the joint configuration q (M, 2) [m] is valid."""
        if np.any(q < self._lo) or np.any(q > self._hi):
            return False
        if self.radii.size:
            rel = q[:, None, :] - self.centers[None]
            if np.any(np.einsum("mck,mck->mc", rel, rel) < self._obs_req2):
                return False
        i, j = self._pair_index(q.shape[0])
        if i.size:
            d = q[i] - q[j]
            if np.any(np.einsum("pk,pk->p", d, d) < self._pair_req2):
                return False
        return True

    def motion_ok(self, qa: np.ndarray, qb: np.ndarray) -> bool:
        """Whether the straight joint motion qa -> qb ((M, 2) each) is valid, exactly."""
        if (np.any(qa < self._lo) or np.any(qa > self._hi)
                or np.any(qb < self._lo) or np.any(qb > self._hi)):
            return False  # the plate is convex: the ends suffice
        d = qb - qa
        if self.radii.size:
            rel = qa[:, None, :] - self.centers[None]  # (M, C, 2)
            dd = np.einsum("mk,mk->m", d, d)[:, None]
            rd = np.einsum("mck,mk->mc", rel, d)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(dd > 0, np.clip(-rd / dd, 0.0, 1.0), 0.0)
            w = rel + s[..., None] * d[:, None, :]
            if np.any(np.einsum("mck,mck->mc", w, w) < self._obs_req2):
                return False
        i, j = self._pair_index(qa.shape[0])
        if i.size:
            r = qa[i] - qa[j]
            e = d[i] - d[j]
            ee = np.einsum("pk,pk->p", e, e)
            re = np.einsum("pk,pk->p", r, e)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(ee > 0, np.clip(-re / ee, 0.0, 1.0), 0.0)
            w = r + s[:, None] * e
            if np.any(np.einsum("pk,pk->p", w, w) < self._pair_req2):
                return False
        return True

    def _flat(self, m: int) -> bool:
        return m * len(self._circle_list) + m * (m - 1) // 2 <= _FLAT_MAX_TERMS

    def _off_plate_flat(self, a) -> bool:
        x0, y0, x1, y1 = self._box
        return any(not (x0 <= a[i] <= x1 and y0 <= a[i + 1] <= y1) for i in range(0, len(a), 2))

    def configuration_ok_flat(self, a) -> bool:
        """:meth:`configuration_ok` of the flat coordinates a = [x0, y0, x1, y1, ...] [m]."""
        m = len(a) // 2
        if not self._flat(m):
            return self.configuration_ok(np.asarray(a, dtype=float).reshape(m, 2))
        if self._off_plate_flat(a):
            return False
        for i in range(0, 2 * m, 2):
            x, y = a[i], a[i + 1]
            for cx, cy, req2 in self._circle_list:
                if (x - cx) ** 2 + (y - cy) ** 2 < req2:
                    return False
            for j in range(i + 2, 2 * m, 2):
                if (x - a[j]) ** 2 + (y - a[j + 1]) ** 2 < self._pair_req2:
                    return False
        return True

    def motion_ok_flat(self, a, b) -> bool:
        """:meth:`motion_ok` of the flat coordinates a -> b ([x0, y0, x1, y1, ...] each) [m]."""
        m = len(a) // 2
        if not self._flat(m):
            return self.motion_ok(np.asarray(a, dtype=float).reshape(m, 2), np.asarray(b, dtype=float).reshape(m, 2))
        if self._off_plate_flat(a) or self._off_plate_flat(b):
            return False  # the plate is convex: the ends suffice
        d = [b[i] - a[i] for i in range(2 * m)]
        for i in range(0, 2 * m, 2):
            if self._circle_list and not self._segment_clear(a[i], a[i + 1], d[i], d[i + 1]):
                return False
            for j in range(i + 2, 2 * m, 2):
                if not _segment_far(a[i] - a[j], a[i + 1] - a[j + 1], d[i] - d[j], d[i + 1] - d[j + 1],
                                    self._pair_req2):
                    return False
        return True

    def _segment_clear(self, x, y, dx, dy) -> bool:
        for cx, cy, req2 in self._circle_list:
            if not _segment_far(x - cx, y - cy, dx, dy, req2):
                return False
        return True

    def points_ok(self, q: np.ndarray) -> bool:
        """Whether every configuration in q (K, M, 2) [m] is valid (vectorised)."""
        q = np.asarray(q, dtype=float)
        if np.any(q < self._lo) or np.any(q > self._hi):
            return False
        if self.radii.size:
            rel = q[:, :, None, :] - self.centers[None, None]
            if np.any(np.einsum("kmcd,kmcd->kmc", rel, rel) < self._obs_req2):
                return False
        i, j = self._pair_index(q.shape[1])
        if i.size:
            d = q[:, i] - q[:, j]
            if np.any(np.einsum("kpd,kpd->kp", d, d) < self._pair_req2):
                return False
        return True

    def path_report(self, path: np.ndarray) -> dict:
        """Exact minima along the polyline ``path`` (P, M, 2) and whether it is valid.

        Adds ``valid`` (bool) and the slack of each constraint [m] (>= -tol if valid).
        """
        rep = polyline_min_distances(path, self.circles(), plate_min=self.plate_min,
                                     plate_max=self.plate_max)
        rep["separation_slack_m"] = rep["min_separation_m"] - self.pair_required
        # every circle needs r_ball + r_eps beyond its own radius
        rep["clearance_slack_m"] = rep["min_clearance_m"] - self.ball_radius - self.safety_margin
        rep["valid"] = bool(rep["separation_slack_m"] >= -self.tol and rep["clearance_slack_m"] >= -self.tol
                            and rep["min_plate_margin_m"] >= -self.tol)
        return rep

    def circles(self):
        return [Circle(c.copy(), float(r)) for c, r in zip(self.centers, self.radii)]

    def describe_violation(self, q: np.ndarray, what: str) -> str | None:
        """One line naming the first violated constraint of configuration q (M, 2), or None.

        ``what`` is ``start`` or ``goal``.
        """
        mm = lambda v: "[" + ", ".join(f"{1e3 * c:.1f}" for c in v) + "] mm"  # noqa: E731
        for k, p in enumerate(q):
            if np.any(p < self._lo) or np.any(p > self._hi):
                return (f"{what} of ball {k} at {mm(p)} is off the plate "
                        f"{mm(self.plate_min)}..{mm(self.plate_max)}")
        for k, p in enumerate(q):
            for c in range(self.radii.size):
                dist = float(np.linalg.norm(p - self.centers[c]))
                if dist < self.obstacle_required[c] - self.tol:
                    where = "inside" if dist < self.radii[c] else "too close to"
                    return (f"{what} of ball {k} at {mm(p)} is {where} {self.labels[c]}: centre distance "
                            f"{1e3 * dist:.1f} mm to its centre, need >= {1e3 * self.obstacle_required[c]:.1f} mm "
                            f"(circle radius {1e3 * self.radii[c]:.1f} + ball radius {1e3 * self.ball_radius:.1f}"
                            f" + safety margin {1e3 * self.safety_margin:.1f} mm)")
        m = q.shape[0]
        for a in range(m):
            for b in range(a + 1, m):
                dist = float(np.linalg.norm(q[a] - q[b]))
                if dist < self.pair_required - self.tol:
                    need = (f"2 x ball radius {1e3 * self.ball_radius:.1f}" if self.separation_m is None
                            else f"separation {1e3 * self.separation_m:.1f}")
                    return (f"{what} positions of balls {a} and {b} are {1e3 * dist:.1f} mm apart, need >= "
                            f"{1e3 * self.pair_required:.1f} mm ({need} + safety margin "
                            f"{1e3 * self.safety_margin:.1f} mm)")
        return None


def make_clearance(platform, circles, safety_margin: float, ball_radius: float | None = None,
                   circle_labels: Sequence[str] | None = None) -> Clearance:
    """The :class:`Clearance` for a platform (plate bounds, ball radius) and obstacle circles."""
    centers, radii = circle_arrays(list(circles))
    rb = float(platform.ball_radius if ball_radius is None else ball_radius)
    labels = list(circle_labels) if circle_labels is not None else []
    if labels and len(labels) != radii.size:
        raise ValueError(f"circle_labels has {len(labels)} entries for {radii.size} circles")
    return Clearance(centers, radii, rb, float(safety_margin), platform.plate_min, platform.plate_max, labels)


def _segment_far(rx: float, ry: float, ex: float, ey: float, req2: float) -> bool:
    """Whether min over s in [0, 1] of |r + s e|^2 is >= req2 (closed form)."""
    ee = ex * ex + ey * ey
    s = min(1.0, max(0.0, -(rx * ex + ry * ey) / ee)) if ee > 0 else 0.0
    wx, wy = rx + s * ex, ry + s * ey
    return wx * wx + wy * wy >= req2
