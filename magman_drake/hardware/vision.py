"""Ball detection, identity tracking and pixel -> plate calibration (thesis ch. 2).

Detection (:class:`BallDetector`), for BGR uint8 frames:

1. coarse: in a strided (``downscale``) view of the search window the
   per-pixel colour distance to the plate colour ``max_c |I_c - plate_c|`` is
   thresholded, closed (fills specular holes), and the peaks of its distance
   transform that are about a ball radius deep are the candidate centres
   (touching balls give one peak each);
2. fine, at full resolution: along 48 rays from each candidate the profile of
   the colour distance is searched from outside inwards for the first crossing
   of half the ball's contrast, interpolated to sub-pixel; a RANSAC circle fit
   (3-point samples, radius within 15 % of the expected one, 1 px inlier band)
   rejects rays that hit a highlight, a neighbour or an occluder; the circle
   is then re-fitted (Kasa least squares, then Gauss-Newton on the geometric
   distance) to the inliers (the rays are cast again about the RANSAC centre
   first when it is more than 2 px from the guess);
3. colour: the mean colour of the square of half-side R / 2 about the centre
   is "steel" when unsaturated, else the palette hue nearest to it.

Tracking (:class:`BallTracker`) keeps identities: each ball has a colour, a
position and a velocity [px/s]; a frame is searched only in windows around
the predicted positions (a full-frame search when a ball was missed), and
detections are assigned to balls by ``scipy.optimize.linear_sum_assignment``
on the distance to the prediction, with colour mismatches and distances over
the gate forbidden; in the full-frame search after a miss a ball's gate widens by
twice the distance it travels (at its tracked speed) since it was last found, so a
ball that bounced during a gap between frames is found again.  A ball missing for
more than ``max_missed`` frames is lost.

Calibration (:func:`calibrate`): the ArUco markers of ``camera.DEFAULT_MARKERS``
(or the given ones) are found with sub-pixel corners and
``cv2.findHomography`` maps pixels to plate metres (in the plane the markers
lie in: mount them at ball-centre height, or the ball positions carry a
parallax error of about ``R / camera height`` times their distance from the
optical axis).
"""


import json
import os
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from magman_drake.atomic import write_text
from magman_drake.hardware.camera import (ARUCO_DICT, COLORS, DEFAULT_MARKERS, HUES, apply_homography, distort_points,
                                          undistort_points)
from magman_drake.hardware.coil_protocol import HardwareError


class CalibrationError(HardwareError):
    """A calibration image or file that cannot be used (one line; a HardwareError, so a ValueError)."""


@dataclass
class Detection:
    """One ball in a frame: centre [px] (x, y), radius [px], colour name, inlier fraction."""

    center: np.ndarray
    radius: float
    color: str
    score: float


# ---------------------------------------------------------------------------
# circle fitting
# ---------------------------------------------------------------------------
def fit_circle(pts, iterations: int = 1):
    """Least-squares circle through (N, 2) points: Kasa fit then Gauss-Newton. Returns (cx, cy, r)."""
    c0 = pts[0]
    q = pts - c0  # shifted for conditioning
    A = np.empty((q.shape[0], 3))
    A[:, :2] = q
    A[:, 2] = 1.0
    b = (q * q).sum(1)
    sol = np.linalg.solve(A.T @ A + 1e-12 * np.eye(3), A.T @ b)
    cx, cy = 0.5 * sol[0], 0.5 * sol[1]
    r = float(np.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0)))
    for _ in range(iterations):
        dx, dy = q[:, 0] - cx, q[:, 1] - cy
        d = np.sqrt(dx * dx + dy * dy) + 1e-12
        A[:, 0] = -dx / d
        A[:, 1] = -dy / d
        A[:, 2] = -1.0
        step = np.linalg.solve(A.T @ A + 1e-12 * np.eye(3), A.T @ (r - d))
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
    return cx + c0[0], cy + c0[1], float(r)


def ransac_circle(pts, r_expected: float, rng, iterations: int = 24, band: float = 1.0,
                  radius_tol: float = 0.25):
    """RANSAC circle fit of (N, 2) edge points; returns (cx, cy, r, inlier mask) or None."""
    n = pts.shape[0]
    if n < 6:
        return None
    idx = rng.integers(0, n, size=(iterations, 3))
    p1, p2, p3 = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    # circumcentre of each triplet
    ax, ay = p1[:, 0], p1[:, 1]
    bx, by = p2[:, 0], p2[:, 1]
    cx, cy = p3[:, 0], p3[:, 1]
    d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    ok = np.abs(d) > 1e-9
    d = np.where(ok, d, 1.0)
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
    uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    rr = np.hypot(ax - ux, ay - uy)
    ok &= np.abs(rr - r_expected) < radius_tol * r_expected
    if not ok.any():
        return None
    res = np.abs(np.hypot(pts[None, :, 0] - ux[:, None], pts[None, :, 1] - uy[:, None]) - rr[:, None])
    counts = np.where(ok, (res < band).sum(1), -1)
    best = int(np.argmax(counts))
    inl = res[best] < band
    if inl.sum() < 6:
        return None
    cx, cy, r = fit_circle(pts[inl], iterations=0)
    return cx, cy, r, inl


# ---------------------------------------------------------------------------
# detector
# ---------------------------------------------------------------------------
def classify_color(bgr_mean) -> str:
    """Palette name of a mean ball colour (B, G, R in 0-255): steel if unsaturated."""
    px = np.clip(np.asarray(bgr_mean, dtype=float), 0, 255).astype(np.uint8).reshape(1, 1, 3)
    h, s, v = cv2.cvtColor(px, cv2.COLOR_BGR2HSV)[0, 0].astype(float)
    if s < 80:
        return "steel"
    names = list(HUES)
    hues = np.array([HUES[n] for n in names], dtype=float)
    dh = np.abs(hues - h)
    dh = np.minimum(dh, 180.0 - dh)
    return names[int(np.argmin(dh))]


class BallDetector:
    """Finds balls of a known apparent radius [px] in BGR frames.

    Args:
        radius_px: expected ball radius [px].
        downscale: stride of the coarse search.
        plate_bgr: plate colour (B, G, R); estimated from the first frame if None.
        threshold: colour distance [grey levels] separating ball from plate.
        roi: optional (x0, y0, x1, y1) [px] of the full-frame search (e.g. the plate).
    """

    def __init__(self, radius_px: float, downscale: int = 4, plate_bgr=None, threshold: float = 35.0,
                 roi=None, rays: int = 48, seed: int = 0, min_score: float = 0.5,
                 radius_tol: float = 0.15):
        if radius_px <= 3:
            raise ValueError("radius_px must be > 3 px")
        self.R = float(radius_px)
        self.s = max(int(downscale), 1)
        self.plate = None if plate_bgr is None else np.asarray(plate_bgr, dtype=float)
        self._plate_scalar = None if plate_bgr is None else tuple(float(v) for v in self.plate) + (0.0,)
        self.threshold = float(threshold)
        self.roi = roi
        self.rng = np.random.default_rng(seed)
        self.min_score = float(min_score)
        self.radius_tol = float(radius_tol)
        ang = np.linspace(0.0, 2 * np.pi, rays, endpoint=False)
        self._dirs = np.column_stack([np.cos(ang), np.sin(ang)])
        self._radii = np.arange(0.45 * self.R, 1.45 * self.R, 1.0)
        self._dr = float(self._radii[1] - self._radii[0])
        self._ox = (self._dirs[:, None, 0] * self._radii[None, :]).astype(np.float32)
        self._oy = (self._dirs[:, None, 1] * self._radii[None, :]).astype(np.float32)
        self._n_in = max(len(self._radii) // 4, 2)
        self._ray_idx = np.arange(rays)
        k = max(int(round(self.R / self.s * 0.5)) | 1, 3)
        self._close_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))

    # -- plate colour ----------------------------------------------------------
    def estimate_plate(self, frame):
        """Set the plate colour to the per-channel median of a strided view of ``frame``."""
        sub = frame[::8, ::8].reshape(-1, 3)
        self.plate = np.median(sub, axis=0)
        self._plate_scalar = tuple(float(v) for v in self.plate) + (0.0,)
        return self.plate

    def _distance(self, img):
        d = cv2.absdiff(np.ascontiguousarray(img), self._plate_scalar)
        b, g, r = cv2.split(d)
        return cv2.max(cv2.max(b, g), r)

    # -- coarse ----------------------------------------------------------------
    def coarse(self, frame, window=None):
        """Candidate centres (N, 2) [px, full resolution] in ``window`` = (x0, y0, x1, y1)."""
        h, w = frame.shape[:2]
        x0, y0, x1, y1 = window if window is not None else (self.roi or (0, 0, w, h))
        x0, y0 = max(int(x0), 0), max(int(y0), 0)
        x1, y1 = min(int(x1), w), min(int(y1), h)
        if x1 - x0 < 2 * self.s or y1 - y0 < 2 * self.s:
            return np.zeros((0, 2))
        s = self.s
        o = s // 2
        sub = frame[y0 + o:y1:s, x0 + o:x1:s]
        mask = (self._distance(sub) > self.threshold).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._close_kernel)
        mask = cv2.copyMakeBorder(mask, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
        dt = cv2.distanceTransform(mask, cv2.DIST_L2, 3)[1:-1, 1:-1]
        rs = self.R / s
        peaks = (dt >= cv2.dilate(dt, np.ones((3, 3), np.uint8))) & (dt > 0.55 * rs) & (dt < 1.6 * rs)
        ys, xs = np.nonzero(peaks)
        if xs.size == 0:
            return np.zeros((0, 2))
        order = np.argsort(-dt[ys, xs])
        keep = []
        min_sep2 = (1.2 * rs) ** 2
        for i in order:
            p = (xs[i], ys[i])
            if all((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 > min_sep2 for q in keep):
                keep.append(p)
            if len(keep) > 64:
                break
        pts = np.array(keep, dtype=float)
        return np.column_stack([x0 + o + pts[:, 0] * s, y0 + o + pts[:, 1] * s])

    # -- fine ------------------------------------------------------------------
    def _edges(self, dist, c):
        """Sub-pixel edge points (N, 2) along the rays from ``c`` [patch px] in the distance map."""
        prof = cv2.remap(dist, self._ox + np.float32(c[0]), self._oy + np.float32(c[1]), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)  # (rays, samples)
        fg = float(np.add.reduce(prof[:, :self._n_in], axis=None)) / (prof.shape[0] * self._n_in)
        bg = float(np.add.reduce(prof[:, -3:], axis=None)) / (prof.shape[0] * 3)
        if fg - bg < self.threshold:
            return None
        thr = 0.5 * (fg + bg)
        rev = (prof >= thr)[:, ::-1]
        first = np.argmax(rev, axis=1)  # from the outside, the first sample above the threshold
        ns = prof.shape[1]
        has = rev[self._ray_idx, first] & (first > 0)
        rays = np.nonzero(has)[0]
        if rays.size < 6:
            return None
        k = ns - 1 - first[rays]
        v0 = prof[rays, k]
        v1 = prof[rays, k + 1]
        t = np.clip((v0 - thr) / np.maximum(v0 - v1, 1e-6), 0.0, 1.0)
        rad = self._radii[k] + t * self._dr
        return np.asarray(c, dtype=float)[None, :] + self._dirs[rays] * rad[:, None]

    def refine(self, frame, guess):
        """Sub-pixel Detection near ``guess`` (2,) [px], or None when no ball-sized circle is there.

        Edge points along rays from the guess, RANSAC circle; if that centre is
        more than 2 px from the guess the rays are cast again from it; the
        points within 1.5 px of the circle are fitted by least squares.
        """
        h, w = frame.shape[:2]
        R = self.R
        half = int(np.ceil(2.0 * R)) + 2
        gx, gy = int(round(guess[0])), int(round(guess[1]))
        X0, Y0 = max(gx - half, 0), max(gy - half, 0)
        X1, Y1 = min(gx + half + 1, w), min(gy + half + 1, h)
        if X1 - X0 < 8 or Y1 - Y0 < 8:
            return None
        patch = frame[Y0:Y1, X0:X1]
        dist = self._distance(patch).astype(np.float32)
        c = np.array([guess[0] - X0, guess[1] - Y0], dtype=float)
        pts = self._edges(dist, c)
        if pts is None:
            return None
        fit = ransac_circle(pts, R, self.rng, radius_tol=self.radius_tol)
        if fit is None:
            return None
        cx, cy, r, _ = fit
        if np.hypot(cx - c[0], cy - c[1]) > 2.0:  # rays not radial enough: sample again about the fit
            pts = self._edges(dist, (cx, cy))
            if pts is None:
                return None
        res = np.abs(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - r)
        inl = res < 1.5
        n_rays = len(self._dirs)
        if inl.sum() < self.min_score * n_rays:
            return None
        cx, cy, r = fit_circle(pts[inl])
        if not abs(r - R) <= self.radius_tol * R:
            return None
        color = self._color(patch, cx, cy, r)
        return Detection(np.array([cx + X0, cy + Y0]), float(r), color, float(inl.sum() / n_rays))

    def _color(self, patch, cx, cy, r) -> str:
        h = max(int(0.5 * r), 1)
        x, y = int(round(cx)), int(round(cy))
        sq = patch[max(y - h, 0):y + h + 1, max(x - h, 0):x + h + 1]
        if sq.size == 0:
            return "steel"
        return classify_color(cv2.mean(sq)[:3])

    # -- all -------------------------------------------------------------------
    def detect(self, frame, predictions=None, search_px: float = None):
        """Detections in ``frame``: near ``predictions`` (N, 2) [px] if given, else in the whole ROI."""
        if self.plate is None:
            self.estimate_plate(frame)
        dets = []

        def add(g):
            if any(np.hypot(*(g - d.center)) < 1.2 * self.R for d in dets):
                return True
            d = self.refine(frame, g)
            if d is not None and not any(np.hypot(*(d.center - e.center)) < 1.2 * self.R for e in dets):
                dets.append(d)
                return True
            return False

        if predictions is None or len(predictions) == 0:
            for g in self.coarse(frame):
                add(g)
            return dets
        sp = 1.6 * self.R + (search_px if search_px is not None else self.R)
        for p in np.asarray(predictions, dtype=float):
            if add(p):  # the prediction itself is within reach of the rays
                continue
            for g in self.coarse(frame, (p[0] - sp, p[1] - sp, p[0] + sp + 1, p[1] + sp + 1)):
                add(g)
        return dets


# ---------------------------------------------------------------------------
# tracker
# ---------------------------------------------------------------------------
@dataclass
class TrackResult:
    """Positions (M, 2) [px] of every ball (predicted where missed), which were found, lost flag."""

    positions: np.ndarray
    found: np.ndarray
    lost: bool
    detections: int = 0


class BallTracker:
    """Keeps each ball's identity across frames (see module docstring).

    Args:
        detector: the BallDetector.
        initial_px: (M, 2) initial ball positions [px].
        colors: colour name per ball (cycled).
        gate_px: largest prediction-to-detection distance [px].
        max_missed: consecutive misses before a ball is lost.
        full_search_every: also search the whole frame every n frames (0: only after a miss).
    """

    def __init__(self, detector: BallDetector, initial_px, colors=("steel",), gate_px: float = 60.0,
                 max_missed: int = 5, full_search_every: int = 0):
        self.det = detector
        self.pos = np.array(initial_px, dtype=float).reshape(-1, 2)
        m = self.pos.shape[0]
        for c in colors:
            if c not in COLORS:
                raise ValueError(f"unknown ball colour {c!r}; known: {', '.join(COLORS)}")
        self.colors = [colors[k % len(colors)] for k in range(m)]
        self.vel = np.zeros_like(self.pos)
        self.missed = np.zeros(m, dtype=int)
        self.gate = float(gate_px)
        self.max_missed = int(max_missed)
        self.full_every = int(full_search_every)
        self.frames = 0
        self.t_last = None
        self.t_seen = np.zeros(m)  # when each ball was last found [s]

    @property
    def num_balls(self) -> int:
        return self.pos.shape[0]

    def assign(self, predictions, dets, gates=None):
        """Optimal assignment ball -> detection index (-1 when none within the gate; ``gates``
        (M,) [px] per ball, default the tracker's gate)."""
        m, n = len(predictions), len(dets)
        out = -np.ones(m, dtype=int)
        if n == 0:
            return out
        gates = np.full(m, self.gate) if gates is None else np.asarray(gates, float)
        big = 1e9
        C = np.full((m, n), big)
        for j, d in enumerate(dets):
            dist = np.hypot(*(predictions - d.center[None, :]).T)
            ok = (dist <= gates) & np.array([d.color == c for c in self.colors])
            C[ok, j] = dist[ok]
        rows, cols = linear_sum_assignment(C)
        for i, j in zip(rows, cols):
            if C[i, j] < big:
                out[i] = j
        return out

    def update(self, frame, t: float = None) -> TrackResult:
        """Track the balls in ``frame`` taken at time ``t`` [s] (default: one unit per frame)."""
        t = float(self.frames) if t is None else float(t)
        dt = 0.0 if self.t_last is None else max(t - self.t_last, 0.0)
        pred = self.pos + self.vel * dt
        self.frames += 1
        speed_px = np.abs(self.vel).max() * dt if dt > 0 else 0.0
        full = self.full_every > 0 and self.frames % self.full_every == 0
        dets = [] if full else self.det.detect(frame, pred, search_px=min(self.gate, self.det.R + speed_px))
        idx = self.assign(pred, dets) if dets else -np.ones(self.num_balls, dtype=int)
        if full or np.any(idx < 0):
            # a ball that was not where it was predicted may have turned (a bounce) during the gap
            # since the last frame: over the whole frame, the gate widens by twice its travel
            since = t - self.t_seen if self.t_last is not None else np.zeros(self.num_balls)
            gates = self.gate + 2.0 * np.hypot(*self.vel.T) * since
            dets = self.det.detect(frame)
            idx = self.assign(pred, dets, gates)
        found = idx >= 0
        new = pred.copy()
        for i in np.nonzero(found)[0]:
            new[i] = dets[idx[i]].center
        if dt > 0:
            v_meas = (new - self.pos) / dt
            a = 0.6
            self.vel = np.where(found[:, None], a * v_meas + (1 - a) * self.vel, self.vel)
        self.pos = new
        self.missed = np.where(found, 0, self.missed + 1)
        self.t_seen = np.where(found, t, self.t_seen)
        self.t_last = t
        return TrackResult(new.copy(), found, bool(np.any(self.missed > self.max_missed)), len(dets))


# ---------------------------------------------------------------------------
# calibration
# ---------------------------------------------------------------------------
@dataclass
class Calibration:
    """Pixel -> plate [m] homography (3 x 3, row-major) of one camera set-up.

    ``k1``/``dist_center``/``dist_f`` describe an optional radial distortion
    (camera.distort_points) removed before the homography.  ``rms_error_m`` is
    the residual of the fit at the marker corners.
    """

    H: list = field(default_factory=lambda: np.eye(3).ravel().tolist())
    image_width: int = 1280
    image_height: int = 1024
    rms_error_m: float = 0.0
    num_points: int = 0
    k1: float = 0.0
    dist_center: list = field(default_factory=lambda: [639.5, 511.5])
    dist_f: float = 1280.0
    source: str = ""

    @property
    def H_px_to_m(self) -> np.ndarray:
        return np.asarray(self.H, dtype=float).reshape(3, 3)

    def pixel_to_plate(self, px) -> np.ndarray:
        """(N, 2) pixels -> (N, 2) plate positions [m]."""
        px = np.atleast_2d(np.asarray(px, dtype=float))
        if self.k1 != 0.0:
            px = undistort_points(px, self.k1, np.asarray(self.dist_center), self.dist_f)
        return apply_homography(self.H_px_to_m, px)

    def plate_to_pixel(self, r) -> np.ndarray:
        """(N, 2) plate positions [m] -> (N, 2) pixels (undistorted model plus distortion)."""
        px = apply_homography(np.linalg.inv(self.H_px_to_m), r)
        if self.k1 != 0.0:
            px = distort_points(px, self.k1, np.asarray(self.dist_center), self.dist_f)
        return px

    def px_per_m(self, r) -> float:
        """Local image scale [px/m] at plate position ``r`` (2,)."""
        r = np.asarray(r, dtype=float).reshape(1, 2)
        e = 1e-4
        p0 = self.plate_to_pixel(r)
        J = np.column_stack([(self.plate_to_pixel(r + [e, 0]) - p0)[0] / e,
                             (self.plate_to_pixel(r + [0, e]) - p0)[0] / e])
        return float(np.sqrt(abs(np.linalg.det(J))))

    def save(self, path: str):
        """Write as JSON (``.json``) or YAML (anything else)."""
        data = {k: getattr(self, k) for k in self.__dataclass_fields__}
        data["H"] = [float(v) for v in np.asarray(self.H, dtype=float).ravel()]
        data["dist_center"] = [float(v) for v in self.dist_center]

        if str(path).endswith(".json"):
            write_text(path, json.dumps(data, indent=2))
        else:
            import yaml

            write_text(path, "# pixel -> plate [m] homography, written by magman calibrate\n"
                       + yaml.safe_dump(data, sort_keys=False))

    @classmethod
    def load(cls, path: str, field_name: str = "calibration file") -> "Calibration":
        """Read a file written by :meth:`save`; CalibrationError (one line) if unusable."""
        try:
            with open(path, encoding="utf-8") as fh:
                text = fh.read()
        except OSError as e:
            raise CalibrationError(f"{field_name}: cannot read {path} ({e.strerror or e})") from None
        try:
            if path.endswith(".json"):
                data = json.loads(text)
            else:
                import yaml

                data = yaml.safe_load(text)
            cal = cls(**data)
            H = np.asarray(cal.H, dtype=float).reshape(3, 3)
            if not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-30:
                raise ValueError("singular homography")
        except (ValueError, TypeError, AttributeError) as e:
            raise CalibrationError(f"{field_name}: {path} is not a calibration ({e})") from None
        except Exception as e:  # yaml errors
            raise CalibrationError(f"{field_name}: {path} is not a calibration ({type(e).__name__})") from None
        return cal


def find_markers(image, markers=DEFAULT_MARKERS):
    """Sub-pixel ArUco corners: (pixels (N, 2), plate points (N, 2) [m], ids found)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 4
    params.cornerRefinementMinAccuracy = 0.005
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(ARUCO_DICT), params)
    corners, ids, _ = det.detectMarkers(gray)
    known = {m.id: m for m in markers}
    px, pl, found = [], [], []
    if ids is not None:
        for c, i in zip(corners, ids.ravel()):
            if int(i) in known and int(i) not in found:
                px.append(c.reshape(4, 2))
                pl.append(known[int(i)].corners())
                found.append(int(i))
    if not px:
        return np.zeros((0, 2)), np.zeros((0, 2)), []
    return np.concatenate(px).astype(float), np.concatenate(pl), found


def calibrate(image, markers=DEFAULT_MARKERS, k1: float = 0.0, source: str = "") -> Calibration:
    """Calibration from one image showing at least 2 of the ``markers`` (8 corner points).

    ``k1``: known radial distortion to remove first (0 for none).
    Raises CalibrationError when too few markers are visible.
    """
    if image is None or image.ndim not in (2, 3):
        raise CalibrationError("calibration image: not an image")
    h, w = image.shape[:2]
    px, pl, found = find_markers(image, markers)
    if len(found) < 2:
        raise CalibrationError(f"calibration image {source or ''}: found {len(found)} of the "
                               f"{len(markers)} ArUco markers (need >= 2)".replace("  ", " "))
    cal = Calibration(image_width=w, image_height=h, k1=float(k1),
                      dist_center=[(w - 1) / 2.0, (h - 1) / 2.0], dist_f=float(w), source=source)
    und = undistort_points(px, k1, np.asarray(cal.dist_center), cal.dist_f) if k1 else px
    H, inl = cv2.findHomography(und, pl, cv2.RANSAC, 1e-3)
    if H is None:
        raise CalibrationError("calibration image: marker corners give no homography")
    inl = inl.ravel().astype(bool)
    H, _ = cv2.findHomography(und[inl], pl[inl], 0)
    cal.H = (H / H[2, 2]).ravel().tolist()
    err = apply_homography(H, und[inl]) - pl[inl]
    cal.rms_error_m = float(np.sqrt((err ** 2).sum(1).mean()))
    cal.num_points = int(inl.sum())
    return cal


def calibrate_command(image_path: str, out_path: str) -> str:
    """``magman calibrate IMAGE``: calibrate from an image file, write ``out_path``; one-line summary."""
    img = cv2.imread(image_path, cv2.IMREAD_COLOR) if os.path.isfile(image_path) else None
    if img is None:
        raise CalibrationError(f"{image_path}: cannot read image")
    cal = calibrate(img, source=os.path.basename(image_path))
    cal.save(out_path)
    return (f"calibration from {image_path}: {cal.num_points} marker corners, rms {cal.rms_error_m * 1e3:.3f} mm, "
            f"{cal.px_per_m([0.0875, 0.0875]) / 1e3:.3f} px/mm -> {out_path}")


def make_tracker(calibration: Calibration, initial_positions_m, vision_cfg, ball_radius_m: float,
                 plate_min_m=None, plate_max_m=None) -> BallTracker:
    """A BallTracker for the balls at ``initial_positions_m`` (M, 2) [m], from a VisionConfig."""
    r0 = np.atleast_2d(np.asarray(initial_positions_m, dtype=float))
    centre = r0.mean(axis=0)
    scale = calibration.px_per_m(centre)
    roi = None
    if plate_min_m is not None and plate_max_m is not None:
        lo = np.asarray(plate_min_m) - 2 * ball_radius_m
        hi = np.asarray(plate_max_m) + 2 * ball_radius_m
        corners = calibration.plate_to_pixel([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        x0, y0 = np.floor(corners.min(0)).astype(int)
        x1, y1 = np.ceil(corners.max(0)).astype(int)
        roi = (x0, y0, x1, y1)
    det = BallDetector(ball_radius_m * scale, downscale=vision_cfg.downscale, roi=roi)
    colors = vision_cfg.colors()
    return BallTracker(det, calibration.plate_to_pixel(r0), colors, gate_px=vision_cfg.gate_m * scale,
                       max_missed=vision_cfg.max_missed_frames, full_search_every=vision_cfg.full_search_every)
