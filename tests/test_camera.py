"""Synthetic camera: geometry of the homography, rendered ball centres and radii, distortion."""

import cv2
import numpy as np
import pytest

from magman_drake.hardware.camera import (COLORS, DEFAULT_MARKERS, SyntheticCamera, apply_homography, color_bgr,
                                 distort_points, undistort_points)


@pytest.fixture(scope="module")
def cam():
    return SyntheticCamera(noise_std=0.0, blur_sigma_px=0.0)


def test_homography_scale_and_centre(cam):
    # plate centre at the image centre, 3400 px/m, image y along plate -y
    c = cam.project([[0.0875, 0.0875]])[0]
    assert np.allclose(c, [639.5, 511.5])
    p = cam.project([[0.0875 + 0.01, 0.0875], [0.0875, 0.0875 + 0.01]])
    assert np.allclose(p[0] - c, [34.0, 0.0]) and np.allclose(p[1] - c, [0.0, -34.0])
    assert np.allclose(cam.radius_px([[0.0, 0.0]]), 34.0)


def test_plate_and_markers_inside_the_frame(cam):
    corners = np.concatenate([m.corners() for m in DEFAULT_MARKERS] + [[[-0.035, -0.035], [0.21, 0.21]]])
    px = cam.project(corners)
    assert np.all(px > 0) and np.all(px[:, 0] < 1279) and np.all(px[:, 1] < 1023)


def test_rendered_ball_centre_and_radius(cam):
    r = np.array([[0.0512, 0.1033]])
    frame = cam.render(r, ["blue"])
    assert frame.shape == (1024, 1280, 3) and frame.dtype == np.uint8
    diff = np.abs(frame.astype(int) - cam.background.astype(int)).max(axis=2)
    mask = cv2.threshold(diff.astype(np.uint8), 20, 255, cv2.THRESH_BINARY)[1]
    m = cv2.moments(mask, binaryImage=True)
    centre = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
    truth = cam.project(r)[0]
    assert np.hypot(*(centre - truth)) < 0.3
    area = m["m00"]
    assert abs(np.sqrt(area / np.pi) - 34.0) < 1.0
    # a blue ball is blue in the middle
    b, g, rr = frame[int(truth[1]), int(truth[0])].astype(int)
    assert b > g and b > rr


def test_ball_at_sub_pixel_offsets_moves_the_image(cam):
    f1 = cam.render([[0.05, 0.05]])
    f2 = cam.render([[0.05 + 0.25 / 3400, 0.05]])  # a quarter pixel to the right
    d = f2.astype(int) - f1.astype(int)
    assert np.abs(d).max() > 0


def test_distortion_round_trip():
    rng = np.random.default_rng(0)
    p = rng.uniform([0, 0], [1280, 1024], (50, 2))
    c = np.array([639.5, 511.5])
    q = distort_points(p, -0.08, c, 1280.0)
    assert np.max(np.abs(q - p)) > 1.0
    assert np.allclose(undistort_points(q, -0.08, c, 1280.0, iterations=30), p, atol=1e-6)


def test_noise_level():
    cam = SyntheticCamera(noise_std=3.0, blur_sigma_px=0.0)
    f = cam.render(np.zeros((0, 2))).astype(float) - cam.background.astype(float)
    assert abs(f[100:300, 600:800].std() - 3.0) < 0.3


def test_colors():
    assert len(COLORS) == 9
    for c in COLORS:
        assert color_bgr(c).shape == (3,)
    with pytest.raises(ValueError, match="unknown ball colour"):
        color_bgr("chartreuse")
    H = np.array([[2.0, 0.1, 3], [0.2, 1.5, -1], [1e-4, 2e-4, 1]])
    p = np.array([[10.0, 20.0]])
    q = apply_homography(H, p)
    assert np.allclose(q, [[(20 + 2 + 3) / (1 + 1e-3 + 4e-3), (2 + 30 - 1) / (1 + 1e-3 + 4e-3)]])


def test_noise_is_the_saturated_sum_of_the_frame_and_its_noise_bank():
    """render adds the seeded int16 noise bank with saturation at 0 and 255 (two uint8 steps)."""
    import cv2

    cam = SyntheticCamera(seed=4, noise_std=40.0)  # large noise: saturation at both ends happens
    clean = SyntheticCamera(seed=4, noise_std=0.0).render(np.zeros((0, 2)))
    bank = np.empty((2 * cam.height, cam.width, 3), np.int16)
    cv2.setRNGSeed(4)
    cv2.randn(bank, (0.0, 0.0, 0.0), (40.0,) * 3)
    off = int(np.random.default_rng(4).integers(0, cam.height))
    expected = np.clip(clean.astype(int) + bank[off:off + cam.height], 0, 255)
    frame = cam.render(np.zeros((0, 2)))
    assert np.array_equal(frame, expected) and (frame == 255).any() and (frame == 0).any()
