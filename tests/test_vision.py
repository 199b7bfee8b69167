"""Ball detection, identity tracking and calibration on synthetic frames with known truth."""

import cv2
import numpy as np
import pytest

from magman_drake.hardware.camera import COLORS, SyntheticCamera
from magman_drake.hardware_config import VisionConfig
from magman_drake.hardware.vision import (BallDetector, BallTracker, Calibration, CalibrationError, calibrate,
                                 calibrate_command, fit_circle, make_tracker, ransac_circle)

PX_PER_M = 3400.0


@pytest.fixture(scope="module")
def cam():
    return SyntheticCamera(seed=3)


def random_positions(rng, m, sep=0.024):
    out = []
    while len(out) < m:
        p = rng.uniform([-0.02, -0.02], [0.195, 0.195])
        if all(np.hypot(*(p - q)) > sep for q in out):
            out.append(p)
    return np.array(out)


def match(truth_px, dets):
    """Detection nearest to each truth centre: (errors (M,), detections)."""
    out, errs = [], []
    for t in truth_px:
        d = min(dets, key=lambda d: np.hypot(*(d.center - t)))
        out.append(d)
        errs.append(np.hypot(*(d.center - t)))
    return np.array(errs), out


def test_fit_circle_exact_and_ransac_outliers():
    rng = np.random.default_rng(0)
    a = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    pts = np.column_stack([100.3 + 34 * np.cos(a), 50.7 + 34 * np.sin(a)])
    assert np.allclose(fit_circle(pts), (100.3, 50.7, 34.0), atol=1e-9)
    # only a 120 degree arc: still exact
    assert np.allclose(fit_circle(pts[:20]), (100.3, 50.7, 34.0), atol=1e-7)
    noisy = pts + rng.normal(0, 0.1, pts.shape)
    bad = rng.choice(60, 24, replace=False)  # 40 % outliers
    noisy[bad] += rng.uniform(-15, 15, (24, 2))
    cx, cy, r, inl = ransac_circle(noisy, 34.0, rng, iterations=60)
    assert np.hypot(cx - 100.3, cy - 50.7) < 0.1 and abs(r - 34.0) < 0.1
    off_circle = np.abs(np.hypot(noisy[:, 0] - 100.3, noisy[:, 1] - 50.7) - 34.0) > 3.0
    assert off_circle.sum() > 10 and not inl[off_circle].any()


@pytest.mark.parametrize("colored", [False, True])
def test_detector_accuracy_8_balls(cam, colored):
    rng = np.random.default_rng(1 + colored)
    det = BallDetector(34.0)
    errs = []
    for _ in range(3):
        r = random_positions(rng, 8)
        colors = list(COLORS[:8]) if colored else ["steel"] * 8
        frame = cam.render(r, colors)
        dets = det.detect(frame)
        assert len(dets) == 8
        e, matched = match(cam.project(r), dets)
        errs += e.tolist()
        assert [d.color for d in matched] == colors
        assert all(abs(d.radius - 34.0) < 1.0 for d in matched)
    errs = np.array(errs)
    # sub-pixel: median under 0.15 px (0.045 mm), worst under 0.3 px
    assert np.median(errs) < 0.15 and errs.max() < 0.3


def test_touching_balls_and_partial_occlusion(cam):
    r = np.array([[0.05, 0.05], [0.07, 0.05], [0.12, 0.12]])  # first two touch
    frame = cam.render(r)
    truth = cam.project(r)
    # occlude a third of the third ball with a plate-coloured band and a bright glare spot
    x, y = truth[2].astype(int)
    frame[y - 40:y + 40, x + 12:x + 45] = cam.background[y - 40:y + 40, x + 12:x + 45]
    cv2.circle(frame, (x - 10, y + 15), 6, (255, 255, 255), -1)
    det = BallDetector(34.0, min_score=0.4)
    dets = det.detect(frame)
    e, _ = match(truth, dets)
    assert len(dets) == 3
    assert e[0] < 0.3 and e[1] < 0.3
    assert e[2] < 1.0  # 0.3 mm with a third of the rim hidden


def test_no_false_detections_on_empty_plate(cam):
    assert BallDetector(34.0).detect(cam.render(np.zeros((0, 2)))) == []


def crossing_sequence(cam, colors, n=60, speed=0.25, fps=100.0):
    """Two pairs of balls: one pair passing side by side (opposite directions), one on crossing paths."""
    t = np.arange(n) / fps
    a = np.column_stack([0.02 + speed * t, np.full(n, 0.080)])
    b = np.column_stack([0.17 - speed * t, np.full(n, 0.080 + 0.0215)])  # 1.5 mm gap when passing
    c = np.column_stack([0.02 + speed * t, np.full(n, 0.160)])
    d = np.column_stack([np.full(n, 0.11), 0.24 - speed * t - 0.03])  # crosses c's path 2 cm behind it
    r = np.stack([a, b, c, d], axis=1)  # (n, 4, 2)
    return t, r, [cam.render(r[k], colors) for k in range(n)]


@pytest.mark.parametrize("colors", [["steel"] * 4, ["red", "red", "green", "blue"]])
def test_tracker_keeps_identities_through_crossings(cam, colors):
    t, r, frames = crossing_sequence(cam, colors)
    tracker = BallTracker(BallDetector(34.0), cam.project(r[0]), colors, gate_px=60, max_missed=3)
    worst = 0.0
    for k, f in enumerate(frames):
        res = tracker.update(f, t[k])
        assert res.found.all() and not res.lost
        worst = max(worst, np.max(np.hypot(*(res.positions - cam.project(r[k])).T)))
    assert worst < 0.3  # px: every ball kept its identity all the way


def test_tracker_declares_lost_ball(cam):
    r = np.array([[0.05, 0.05], [0.12, 0.1]])
    tracker = BallTracker(BallDetector(34.0), cam.project(r), ["steel"], max_missed=2)
    assert not tracker.update(cam.render(r), 0.0).lost
    results = [tracker.update(cam.render(r[:1]), 0.01 * (k + 1)) for k in range(3)]
    assert [res.found.tolist() for res in results] == [[True, False]] * 3
    assert [res.lost for res in results] == [False, False, True]


def test_calibration_recovers_homography(tmp_path):
    cam = SyntheticCamera(rotation_deg=4.0, perspective=(3e-5, -2e-5), center_m=(0.09, 0.085), seed=4)
    frame = cam.render(np.zeros((0, 2)))
    cal = calibrate(frame)
    assert cal.num_points == 16 and cal.rms_error_m < 1e-4
    g = np.stack(np.meshgrid(np.linspace(-0.025, 0.2, 10), np.linspace(-0.025, 0.2, 10)), -1).reshape(-1, 2)
    err = np.hypot(*(cal.pixel_to_plate(cam.project(g)) - g).T)
    assert err.max() < 1e-4  # 0.1 mm over the whole plate (about 0.3 px)
    assert np.allclose(cal.plate_to_pixel(g), cam.project(g), atol=0.2)
    for name in ("cal.yaml", "cal.json"):
        cal.save(str(tmp_path / name))
        back = Calibration.load(str(tmp_path / name))
        assert np.allclose(back.H_px_to_m, cal.H_px_to_m) and back.num_points == 16


def test_calibration_with_known_distortion():
    cam = SyntheticCamera(distortion_k1=-0.05, noise_std=1.0, seed=5)
    frame = cam.render(np.zeros((0, 2)))
    g = np.array([[0.0, 0.0], [0.2, 0.2], [0.0, 0.2], [0.1, 0.05]])
    naive = calibrate(frame)
    cal = calibrate(frame, k1=-0.05)
    err = np.hypot(*(cal.pixel_to_plate(cam.project(g)) - g).T)
    err_naive = np.hypot(*(naive.pixel_to_plate(cam.project(g)) - g).T)
    assert err.max() < 1e-4 < err_naive.max()


def test_calibrate_command_and_errors(tmp_path):
    cam = SyntheticCamera(seed=6)
    img = str(tmp_path / "plate.png")
    cv2.imwrite(img, cam.render([[0.05, 0.05]]))
    out = str(tmp_path / "systems" / "calibration.yaml")
    summary = calibrate_command(img, out)
    assert "16 marker corners" in summary and out in summary and "\n" not in summary
    assert "3.400 px/mm" in summary
    with pytest.raises(CalibrationError, match="cannot read image"):
        calibrate_command(str(tmp_path / "nope.png"), out)
    blank = str(tmp_path / "blank.png")
    cv2.imwrite(blank, np.full((1024, 1280, 3), 200, np.uint8))
    with pytest.raises(CalibrationError, match="found 0 of the 4"):
        calibrate_command(blank, out)
    with pytest.raises(CalibrationError, match="cannot read"):
        Calibration.load(str(tmp_path / "missing.yaml"))
    (tmp_path / "junk.yaml").write_text("H: [1, 2]\n")
    with pytest.raises(CalibrationError, match="not a calibration"):
        Calibration.load(str(tmp_path / "junk.yaml"))


def test_make_tracker_measures_metres():
    cam = SyntheticCamera(rotation_deg=-3.0, seed=7)
    cal = calibrate(cam.render(np.zeros((0, 2))))
    r = np.array([[0.03, 0.04], [0.15, 0.11]])
    tr = make_tracker(cal, r + 0.003, VisionConfig(ball_colors="steel, red"), 0.01, [-0.025] * 2, [0.2] * 2)
    assert tr.colors == ["steel", "red"]
    res = tr.update(cam.render(r, ["steel", "red"]), 0.0)
    assert res.found.all()
    assert np.max(np.abs(cal.pixel_to_plate(res.positions) - r)) < 1e-4  # 0.1 mm


def test_tracker_finds_a_ball_that_bounced_during_a_gap_between_frames(cam):
    """80 ms without frames (a stalled camera) while the ball bounces back: the prediction runs on
    past the bar, 27 mm from the ball; the widened gate of the full-frame search finds it."""
    v, y_bar = 0.14, 0.150  # [m/s], where it turns [m]
    tracker = BallTracker(BallDetector(34.0), cam.project([[0.06, 0.10]]), ["steel"], gate_px=0.02 * PX_PER_M,
                          max_missed=3)

    def y_at(t):
        y = 0.10 + v * t
        return y if y <= y_bar else 2 * y_bar - y

    t_frames = list(np.arange(0.0, 0.34, 0.01)) + [0.44, 0.45, 0.46]  # the gap: 0.33 -> 0.44 s
    for t in t_frames:
        r = np.array([[0.06, y_at(t)]])
        res = tracker.update(cam.render(r), t)
        assert res.found.all() and not res.lost
        assert np.hypot(*(res.positions[0] - cam.project(r)[0])) < 0.5  # px
    plain = BallTracker(BallDetector(34.0), cam.project([[0.06, 0.10]]), ["steel"], gate_px=0.02 * PX_PER_M)
    pred = 0.10 + v * 0.44 - y_at(0.44)  # how far the straight-line prediction ends from the ball [m]
    assert pred > 0.02 and plain.assign(cam.project([[0.06, 0.10 + v * 0.44]]),
                                        BallDetector(34.0).detect(cam.render([[0.06, y_at(0.44)]])))[0] == -1
