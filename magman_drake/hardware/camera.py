"""Synthetic camera: renders colour frames of the plate with balls at given positions.

Used by the tests, the emulator and the vision benchmark in place of the
Basler acA1300-200uc (1280 x 1024, BGR uint8 frames as OpenCV delivers them).

Geometry: the plane of the ball centres (height = ball radius above the plate)
maps to pixels by a homography ``H`` (plate metres -> pixels), built from a
scale [px/m], a rotation, a small perspective term and the plate centre at the
image centre, with the image y axis pointing along plate -y.  Fiducials are
four ArUco markers (DICT_4X4_50, ids 0-3) drawn in the same plane at
:data:`DEFAULT_MARKERS` (outside the plate, so they never touch a ball); the
calibration (vision.calibrate) finds them.  Optional radial lens distortion
``x_d = c + (x_u - c) (1 + k1 |x_u - c|^2 / f^2)`` with ``c`` the image centre
and ``f`` the image width.

Rendering: Lambertian shading plus a Blinn-Phong specular highlight on each
sphere (steel: grey, darker at the rim; coloured: saturated palette colour),
anti-aliased edges, Gaussian blur (``blur_sigma_px``) and Gaussian pixel noise
(``noise_std``).
"""


from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Marker:
    """A square ArUco marker (DICT_4X4_50) lying in the ball-centre plane: id, centre [m], side [m]."""

    id: int
    x: float
    y: float
    side: float

    def corners(self) -> np.ndarray:
        """(4, 2) plate corners [m] in ArUco order (top-left, top-right, bottom-right, bottom-left, y up)."""
        h = self.side / 2.0
        return np.array([[self.x - h, self.y + h], [self.x + h, self.y + h],
                         [self.x + h, self.y - h], [self.x - h, self.y - h]])


DEFAULT_MARKERS = (
    Marker(0, -0.045, -0.040, 0.016),
    Marker(1, 0.220, -0.040, 0.016),
    Marker(2, 0.220, 0.215, 0.016),
    Marker(3, -0.045, 0.215, 0.016),
)

ARUCO_DICT = cv2.aruco.DICT_4X4_50

# Ball colours: OpenCV hue (0-180) of each coloured ball; "steel" is unsaturated.
HUES = {"red": 0, "orange": 13, "yellow": 28, "green": 60, "cyan": 90, "blue": 115,
        "purple": 138, "magenta": 160}
COLORS = ("steel",) + tuple(HUES)


def color_bgr(name: str) -> np.ndarray:
    """Albedo (3,) in [0, 1] (B, G, R) of a named ball colour."""
    if name == "steel":
        return np.array([0.55, 0.55, 0.56])
    if name not in HUES:
        raise ValueError(f"unknown ball colour {name!r}; known: {', '.join(COLORS)}")
    hsv = np.uint8([[[HUES[name], 235, 255]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(float) / 255.0


def plate_to_image_homography(width: int, height: int, px_per_m: float, center_m=(0.0875, 0.0875),
                              rotation_deg: float = 0.0, perspective=(0.0, 0.0)) -> np.ndarray:
    """3 x 3 homography plate [m] -> pixels: plate centre to image centre, y flipped, rotated."""
    th = np.deg2rad(rotation_deg)
    c, s = np.cos(th), np.sin(th)
    T0 = np.array([[1, 0, -center_m[0]], [0, 1, -center_m[1]], [0, 0, 1.0]])
    S = np.array([[px_per_m * c, -px_per_m * s, 0], [-px_per_m * s, -px_per_m * c, 0], [0, 0, 1.0]])
    P = np.array([[1, 0, 0], [0, 1, 0], [perspective[0], perspective[1], 1.0]])
    T1 = np.array([[1, 0, (width - 1) / 2.0], [0, 1, (height - 1) / 2.0], [0, 0, 1.0]])
    return T1 @ P @ S @ T0


def apply_homography(H, pts) -> np.ndarray:
    """Map (N, 2) points by a 3 x 3 homography."""
    p = np.atleast_2d(np.asarray(pts, dtype=float))
    q = p @ H[:, :2].T + H[:, 2]
    return q[:, :2] / q[:, 2:3]


def distort_points(px, k1: float, center, f: float) -> np.ndarray:
    """Radial distortion of undistorted pixels (N, 2) (see module docstring)."""
    px = np.atleast_2d(np.asarray(px, dtype=float))
    d = px - center
    return center + d * (1.0 + k1 * (d * d).sum(1, keepdims=True) / f ** 2)


def undistort_points(px, k1: float, center, f: float, iterations: int = 8) -> np.ndarray:
    """Inverse of :func:`distort_points` by fixed-point iteration."""
    px = np.atleast_2d(np.asarray(px, dtype=float))
    if k1 == 0.0:
        return px.copy()
    dd = px - center
    u = dd.copy()
    for _ in range(iterations):
        u = dd / (1.0 + k1 * (u * u).sum(1, keepdims=True) / f ** 2)
    return center + u


class SyntheticCamera:
    """Renders BGR uint8 frames (height, width, 3) of the plate with balls.

    Args:
        px_per_m: image scale [px/m] (3400: a 10 mm ball is 34 px in radius).
        center_m: plate point [m] at the image centre.
        rotation_deg, perspective: extra homography terms (perspective in 1/px).
        noise_std: pixel noise standard deviation [grey levels].
        blur_sigma_px: Gaussian blur of the balls [px] (0: none).
        distortion_k1: radial distortion (0: none).
        light_dir: direction towards the light (x right, y down, z to camera).
    """

    def __init__(self, width: int = 1280, height: int = 1024, px_per_m: float = 3400.0,
                 center_m=(0.0875, 0.0875), rotation_deg: float = 0.0, perspective=(0.0, 0.0),
                 ball_radius_m: float = 0.010, noise_std: float = 2.0, blur_sigma_px: float = 0.8,
                 distortion_k1: float = 0.0, markers=DEFAULT_MARKERS, seed: int = 0,
                 plate_bgr=(196, 202, 206), light_dir=(-0.4, -0.5, 1.0), coil_pitch_m: float = 0.025,
                 coil_grid: int = 8):
        self.width, self.height = int(width), int(height)
        self.H = plate_to_image_homography(width, height, px_per_m, center_m, rotation_deg, perspective)
        self.ball_radius_m = float(ball_radius_m)
        self.noise_std = float(noise_std)
        self.blur_sigma = float(blur_sigma_px)
        self.k1 = float(distortion_k1)
        self.dist_center = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
        self.dist_f = float(width)
        self.markers = tuple(markers)
        self.rng = np.random.default_rng(seed)
        L = np.asarray(light_dir, dtype=float)
        self.light = L / np.linalg.norm(L)
        hv = self.light + np.array([0.0, 0.0, 1.0])
        self.half = hv / np.linalg.norm(hv)
        self.background = self._background(np.asarray(plate_bgr, dtype=float), coil_pitch_m, coil_grid)
        self._noise = None
        if self.noise_std > 0:
            bank = np.empty((2 * self.height, self.width, 3), np.int16)
            cv2.setRNGSeed(int(seed))
            cv2.randn(bank, (0.0, 0.0, 0.0), (self.noise_std,) * 3)
            # the bank as its positive and negative parts (uint8): two saturating uint8 operations
            # give clip(img + noise, 0, 255) exactly, 2-3x faster than one int16 addition
            self._noise = (np.clip(bank, 0, 255).astype(np.uint8), np.clip(-bank, 0, 255).astype(np.uint8))
        self._maps = None
        if self.k1 != 0.0:
            self._maps = self._distortion_maps()

    # ---- geometry -----------------------------------------------------------
    def project(self, r) -> np.ndarray:
        """Pixel centres (M, 2) of balls at plate positions ``r`` (M, 2) [m] (distortion included)."""
        px = apply_homography(self.H, r)
        if self.k1 != 0.0:
            px = distort_points(px, self.k1, self.dist_center, self.dist_f)
        return px

    def radius_px(self, r) -> np.ndarray:
        """Apparent ball radius [px] at plate positions ``r`` (M, 2): R times the local scale."""
        r = np.atleast_2d(np.asarray(r, dtype=float))
        e = 1e-4
        p0 = apply_homography(self.H, r)
        px = apply_homography(self.H, r + [e, 0.0])
        py = apply_homography(self.H, r + [0.0, e])
        J = np.stack([(px - p0) / e, (py - p0) / e], axis=-1)  # (M, 2, 2)
        return self.ball_radius_m * np.sqrt(np.abs(np.linalg.det(J)))

    # ---- background ---------------------------------------------------------
    def _background(self, plate, pitch, grid):
        h, w = self.height, self.width
        yy, xx = np.ogrid[0:h, 0:w]
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        vignette = 1.0 - 0.06 * (((xx - cx) / cx) ** 2 + ((yy - cy) / cy) ** 2) / 2.0
        img = (plate[None, None, :] * vignette[:, :, None]).astype(np.float32)
        # faint rings where the coils sit under the plate (clutter for the detector)
        ring = np.zeros((h, w), np.float32)
        scale = float(self.radius_px([[0.0875, 0.0875]])[0]) / self.ball_radius_m
        for i in range(grid):
            for j in range(grid):
                c = apply_homography(self.H, [[i * pitch, j * pitch]])[0]
                cv2.circle(ring, (int(round(c[0] * 16)), int(round(c[1] * 16))),
                           int(round(0.009 * scale * 16)), 1.0, 2, cv2.LINE_AA, shift=4)
        img -= 10.0 * ring[:, :, None]
        img = np.clip(img, 0, 255).astype(np.uint8)
        dic = cv2.aruco.getPredefinedDictionary(ARUCO_DICT)
        for m in self.markers:
            side_px = max(int(round(m.side * scale)), 24)
            bitmap = cv2.aruco.generateImageMarker(dic, m.id, side_px)
            # white quiet zone of half a side around the marker
            qz = Marker(m.id, m.x, m.y, m.side * 1.5).corners()
            poly = apply_homography(self.H, qz)
            cv2.fillConvexPoly(img, np.rint(poly * 16).astype(np.int32), (245, 245, 245), cv2.LINE_AA, shift=4)
            src = np.array([[0, 0], [side_px, 0], [side_px, side_px], [0, side_px]], np.float32)
            dst = apply_homography(self.H, m.corners())
            bx0, by0 = np.floor(dst.min(0)).astype(int) - 2
            bx1, by1 = np.ceil(dst.max(0)).astype(int) + 3
            bx0, by0, bx1, by1 = max(bx0, 0), max(by0, 0), min(bx1, w), min(by1, h)
            if bx0 >= bx1 or by0 >= by1:
                continue
            Hm = cv2.getPerspectiveTransform(src - 0.5, (dst - [bx0, by0]).astype(np.float32))
            size = (bx1 - bx0, by1 - by0)
            # the bounding box lies inside the quiet zone, whose colour is the warp's border value
            warped = cv2.warpPerspective(cv2.cvtColor(bitmap, cv2.COLOR_GRAY2BGR), Hm, size,
                                         flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                         borderValue=(245, 245, 245))
            img[by0:by1, bx0:bx1] = warped
        return img

    def _distortion_maps(self):
        # For each output (distorted) pixel the undistorted source pixel.
        h, w = self.height, self.width
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        pts = np.column_stack([xx.ravel(), yy.ravel()])
        src = undistort_points(pts, self.k1, self.dist_center, self.dist_f)
        return (src[:, 0].reshape(h, w).astype(np.float32), src[:, 1].reshape(h, w).astype(np.float32))

    # ---- rendering ----------------------------------------------------------
    def _ball_patch(self, img, center, radius, albedo, steel):
        """Draw one shaded ball into ``img`` (in place) at sub-pixel ``center`` [px]."""
        pad = int(np.ceil(3 * self.blur_sigma)) + 2
        x0 = int(np.floor(center[0] - radius)) - pad
        y0 = int(np.floor(center[1] - radius)) - pad
        x1 = int(np.ceil(center[0] + radius)) + pad + 1
        y1 = int(np.ceil(center[1] + radius)) + pad + 1
        X0, Y0, X1, Y1 = max(x0, 0), max(y0, 0), min(x1, self.width), min(y1, self.height)
        if X0 >= X1 or Y0 >= Y1:
            return
        yy, xx = np.mgrid[Y0:Y1, X0:X1].astype(np.float32)
        dx, dy = (xx - center[0]) / radius, (yy - center[1]) / radius
        rho2 = dx * dx + dy * dy
        dist = np.sqrt(rho2) * radius
        alpha = np.clip(radius - dist + 0.5, 0.0, 1.0)
        nz = np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0))
        ndotl = np.clip(dx * self.light[0] + dy * self.light[1] + nz * self.light[2], 0.0, 1.0)
        ndoth = np.clip(dx * self.half[0] + dy * self.half[1] + nz * self.half[2], 0.0, 1.0)
        if steel:
            shade = (0.25 + 0.75 * ndotl) * (0.45 + 0.55 * nz)
            spec = 1.2 * ndoth ** 60
        else:
            shade = 0.25 + 0.75 * ndotl
            spec = 0.6 * ndoth ** 80
        col = 255.0 * (albedo.astype(np.float32)[None, None, :] * shade[:, :, None] + spec[:, :, None])
        patch = img[Y0:Y1, X0:X1].astype(np.float32)
        out = patch * (1 - alpha[:, :, None]) + np.clip(col, 0, 255) * alpha[:, :, None]
        if self.blur_sigma > 0:
            out = cv2.GaussianBlur(out, (0, 0), self.blur_sigma)
            # keep the untouched border of the patch (the blur needs the margin only)
        img[Y0:Y1, X0:X1] = np.clip(out, 0, 255).astype(np.uint8)

    def render(self, positions, colors=None) -> np.ndarray:
        """A BGR uint8 frame with balls at ``positions`` (M, 2) [m]; ``colors``: names, default steel."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        m = positions.shape[0]
        colors = ["steel"] * m if colors is None else [colors[k % len(colors)] for k in range(m)]
        img = self.background.copy()
        if m:
            centers = apply_homography(self.H, positions)
            radii = self.radius_px(positions)
            for k in range(m):
                self._ball_patch(img, centers[k], radii[k], color_bgr(colors[k]), colors[k] == "steel")
        if self._maps is not None:
            img = cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
        if self._noise is not None:
            off = int(self.rng.integers(0, self.height))
            cv2.add(img, self._noise[0][off:off + self.height], dst=img)
            cv2.subtract(img, self._noise[1][off:off + self.height], dst=img)
        return img
