"""A scenario's disturbances on the emulated platform: the emulator's physics applies them, their
times counted from the first set-currents packet (the start of the run as the loop sends it)."""

import time
from dataclasses import replace

import numpy as np
import pytest

from magman_drake.config import load_system_config
from magman_drake.hardware.block import make_hardware_system
from magman_drake.hardware.emulator import EmulatorPhysics
from magman_drake.model.disturbances import Hold, Push
from magman_drake.model.platform import Platform

CFG = "systems/emulated.yaml"


@pytest.fixture(scope="module")
def cfg():
    return load_system_config(CFG)


@pytest.fixture(scope="module")
def plat(cfg):
    return Platform(cfg.platform)


def test_physics_applies_pushes_and_holds_from_the_start_of_the_run(cfg, plat):
    p = (0.004, -0.002)
    phys = EmulatorPhysics(cfg, plat, [[0.1, 0.1], [0.05, 0.05]],
                           disturbances=(Push(0.2, 0, p), Hold(0.1, 1, 0.3)))
    v1 = np.array([0.02, 0.0])
    phys.set_velocities([[0.0, 0.0], v1])
    phys.advance_to(phys.t + 5.0)  # before the run: longer than every disturbance time, none acts
    np.testing.assert_allclose(phys.velocities(), [[0.0, 0.0], v1], atol=1e-12)
    phys.start_run()
    assert phys.t == 0.0
    phys.advance_to(0.15)  # ball 1 held since 0.1 s: at rest where it was grabbed
    np.testing.assert_allclose(phys.velocities(), [[0.0, 0.0], [0.0, 0.0]], atol=1e-12)
    grabbed = phys.positions()[1].copy()
    assert grabbed[0] == pytest.approx(0.05 + 5.1 * v1[0], rel=1e-6)
    phys.advance_to(0.3)
    np.testing.assert_allclose(phys.velocities()[0], np.array(p) / plat.m_eff, rtol=1e-9)
    np.testing.assert_allclose(phys.positions()[1], grabbed, atol=1e-12)
    phys.start_run()  # once only
    assert phys.t == pytest.approx(0.3)


def test_physics_without_disturbances_keeps_its_clock(cfg, plat):
    phys = EmulatorPhysics(cfg, plat, [[0.1, 0.1]])
    phys.advance_to(0.5)
    phys.start_run()
    assert phys.t == pytest.approx(0.5)


def _fit_velocity(samples, t0, t1):
    """Least-squares velocity (2,) [m/s] and the line's value at t0 of the samples with t in [t0, t1]."""
    t = np.array([s[0] for s in samples if t0 <= s[0] <= t1])
    r = np.array([s[1] for s in samples if t0 <= s[0] <= t1])
    assert len(t) >= 5, f"only {len(t)} frames in [{t0:.3f}, {t1:.3f}] s"
    A = np.stack([t - t0, np.ones_like(t)], axis=1)
    coef, *_ = np.linalg.lstsq(A, r, rcond=None)
    return coef[0], coef[1]


def test_a_push_on_the_emulated_platform_changes_the_measured_velocity_by_impulse_over_mass(cfg, plat):
    """Through the emulator's child process and the camera: the ball at rest, pushed 0.3 s after the
    first set packet, moves at impulse / m_eff as the vision measures it (frames stamped with their
    capture times, so a loaded machine delays frames but does not bend the fit)."""
    impulse = np.array([0.004, 0.0015])  # [N s]
    t_push = 0.3
    cfg = replace(cfg, hardware=replace(cfg.hardware, watchdog_timeout_s=0.0,
                                        camera=replace(cfg.hardware.camera, max_frame_age_s=1.0)))
    r0 = np.array([[0.07, 0.09]])
    _, session = make_hardware_system(cfg, plat, 1, r0, CFG, disturbances=(Push(t_push, 0, tuple(impulse)),))
    seen = {}
    with session:
        session.driver.send(np.zeros(plat.num_coils))  # the run starts: the push is due 0.3 s later
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            m = session.camera.latest()
            if m is not None:
                seen[m.t_capture] = m.positions[0].copy()
            time.sleep(0.003)
        t_first = session.emulator.t_first_set
    assert t_first is not None
    samples = sorted(seen.items())
    t_on = t_first + t_push
    v_before, _ = _fit_velocity(samples, t_on - 0.25, t_on - 0.01)
    v_after, r_after = _fit_velocity(samples, t_on + 0.01, t_on + 0.35)
    expected = impulse / plat.m_eff
    np.testing.assert_allclose(v_before, [0.0, 0.0], atol=2e-3)
    np.testing.assert_allclose(v_after - v_before, expected, rtol=0.05, atol=2e-3)
    # the push came at its time: the line after it, extrapolated back, starts from where the ball was
    onset = t_on + 0.01 - float(np.dot(r_after - r0[0], expected) / np.dot(expected, expected))
    assert onset == pytest.approx(t_on, abs=5e-3)
