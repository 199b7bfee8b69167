"""Vision benchmark (thesis 2.2.1): detection time and accuracy for 1 to 8 balls on synthetic frames.

``rows(quick)`` returns ``[{"case", "metric", "value", "unit"}]``: for each
number of balls, all steel ("same colour") or all different colours, the
median time per 1280 x 1024 frame of the tracking path used by the hardware
loop (search windows around the predicted positions, vision.BallTracker),
of a full-frame search (vision.BallDetector.detect without predictions), and
the median / 95th percentile position error [mm] in plate coordinates through
the calibration found on the same synthetic camera.  OpenCV runs on one
thread.  Frames show balls moving at about 0.2 m/s at 100 frames/s.

The emulated platform's own cost per 10 ms camera frame (:func:`emulator_rows`): the
rendering of a 1280 x 1024 frame, and the physics of one frame period with a ball in
free flight and with a ball striking a xylophone bar (a ~3 ms stiff contact), median
wall time and derivative evaluations.  The child makes a frame every 10 ms only while
physics plus rendering stay under that.
"""


import time

import cv2
import numpy as np

from magman_drake.config import load_system_config
from magman_drake.hardware.camera import COLORS, SyntheticCamera
from magman_drake.hardware.emulator_physics import EmulatorPhysics
from magman_drake.hardware.vision import BallDetector, BallTracker, calibrate
from magman_drake.model.contacts import Contacts
from magman_drake.model.platform import Platform


def _sequence(rng, m, n_frames, fps=100.0, speed=0.2):
    """Ball positions (n_frames, m, 2) [m]: straight runs bouncing off the plate, kept apart."""
    lo, hi = np.array([-0.015, -0.015]), np.array([0.19, 0.19])
    r = []
    while len(r) < m:
        p = rng.uniform(lo, hi)
        if all(np.hypot(*(p - q)) > 0.035 for q in r):
            r.append(p)
    r = np.array(r)
    ang = rng.uniform(0, 2 * np.pi, m)
    v = speed * np.column_stack([np.cos(ang), np.sin(ang)])
    out = []
    h = 1.0 / fps
    for _ in range(n_frames):
        out.append(r.copy())
        nr = r + v * h
        for i in range(m):
            for a in range(2):
                if not lo[a] <= nr[i, a] <= hi[a]:
                    v[i, a] = -v[i, a]
            close = [j for j in range(m) if j != i and np.hypot(*(nr[i] - nr[j])) < 0.024]
            if close:
                v[i] = -v[i]
        r = r + v * h
    return np.array(out)


def rows(quick: bool = True) -> list:
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        counts = [1, 4, 8] if quick else list(range(1, 9))
        n_frames = 15 if quick else 60
        cam = SyntheticCamera(seed=11)
        cal = calibrate(cam.render(np.zeros((0, 2))))
        radius = 0.010 * cal.px_per_m([0.0875, 0.0875])
        rng = np.random.default_rng(0)
        out = []
        for colored in (False, True):
            for m in counts:
                colors = list(COLORS[1:1 + m]) if colored else ["steel"]
                seq = _sequence(rng, m, n_frames)
                frames = [cam.render(seq[k], colors) for k in range(n_frames)]
                det = BallDetector(radius)
                det.estimate_plate(frames[0])
                tracker = BallTracker(det, cal.plate_to_pixel(seq[0]), colors, gate_px=60.0)
                t_track, c_track, t_full, errs = [], [], [], []
                for k, f in enumerate(frames):
                    t0, c0 = time.perf_counter(), time.thread_time()
                    res = tracker.update(f, k / 100.0)
                    t_track.append(time.perf_counter() - t0)
                    c_track.append(time.thread_time() - c0)
                    errs.append(np.hypot(*(cal.pixel_to_plate(res.positions) - seq[k]).T))
                    c0 = time.thread_time()
                    det.detect(f)
                    t_full.append(time.thread_time() - c0)
                errs = np.concatenate(errs) * 1e3
                case = f"{m} balls, {'different colours' if colored else 'same colour'}"
                out += [
                    {"case": case, "metric": "detection CPU time, tracking (median)",
                     "value": float(np.median(c_track) * 1e3), "unit": "ms"},
                    {"case": case, "metric": "detection wall time, tracking (median)",
                     "value": float(np.median(t_track) * 1e3), "unit": "ms"},
                    {"case": case, "metric": "detection CPU time, full frame (median)",
                     "value": float(np.median(t_full) * 1e3), "unit": "ms"},
                    {"case": case, "metric": "position error (median)", "value": float(np.median(errs)),
                     "unit": "mm"},
                    {"case": case, "metric": "position error (95th percentile)",
                     "value": float(np.percentile(errs, 95)), "unit": "mm"},
                ]
        return out + emulator_rows(quick)
    finally:
        cv2.setNumThreads(threads)


def emulator_rows(quick: bool = True) -> list:
    """The emulator's rendering and physics cost per camera frame (module docstring)."""
    cam = SyntheticCamera(seed=11)
    n = 20 if quick else 100
    render = []
    for k in range(n):
        t0 = time.perf_counter()
        cam.render([[0.05 + 1e-4 * k, 0.08]])
        render.append(time.perf_counter() - t0)
    config = load_system_config("systems/emulated.yaml")
    platform = Platform(config.platform)
    bar = ((0.04, 0.2 + platform.ball_radius), (0.06, 0.2 + platform.ball_radius + 0.006))
    free, strike, evals_free, evals_strike = [], [], [], []
    for _ in range(3 if quick else 10):  # a ball at 0.14 m/s strikes the bar within the 10th frame
        phys = EmulatorPhysics(config, platform, [[0.05, 0.1865]], contacts=Contacts(walls=True, bars=[bar]))
        phys.set_velocities([[0.0, 0.14]])
        integrator = phys.simulator.get_integrator()
        for k in range(1, 13):
            e0, t0 = integrator.get_num_derivative_evaluations(), time.perf_counter()
            phys.advance_to(0.01 * k)
            dt, de = time.perf_counter() - t0, integrator.get_num_derivative_evaluations() - e0
            hit = bool(phys.strikes) and phys.strikes[-1][0] > 0.01 * (k - 1)
            (strike if hit else free).append(dt)
            (evals_strike if hit else evals_free).append(de)
    case = "emulator, 1 ball, per 10 ms frame"
    return [
        {"case": case, "metric": "rendering 1280 x 1024 (median)", "value": float(np.median(render) * 1e3), "unit": "ms"},
        {"case": case, "metric": "physics, free flight (median)", "value": float(np.median(free) * 1e3), "unit": "ms"},
        {"case": case, "metric": "physics, bar strike (median)", "value": float(np.median(strike) * 1e3), "unit": "ms"},
        {"case": case, "metric": "derivative evaluations, free flight (median)", "value": float(np.median(evals_free)),
         "unit": ""},
        {"case": case, "metric": "derivative evaluations, bar strike (median)",
         "value": float(np.median(evals_strike)), "unit": ""},
    ]


if __name__ == "__main__":
    import sys

    for row in rows(quick="--full" not in sys.argv):
        print(f"{row['case']:32s} {row['metric']:40s} {row['value']:8.3f} {row['unit']}")
