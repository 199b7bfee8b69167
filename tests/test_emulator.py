"""Emulated MagMan: physics against an independent ODE solver, the serial link over a pty, a closed loop."""

import os
import signal
import time
from dataclasses import replace

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink
from scipy.integrate import solve_ivp

from magman_drake.hardware.coil_protocol import open_coil_driver
from magman_drake.config import load_system_config
from magman_drake.hardware.emulator import Emulator, EmulatorProcess, EmulatorProcessError, step_balls
from magman_drake.hardware.block import make_hardware_system
from magman_drake.model.platform import Platform
from magman_drake.hardware.vision import make_tracker

CFG = "systems/emulated.yaml"


@pytest.fixture(scope="module")
def cfg():
    return load_system_config(CFG)


@pytest.fixture(scope="module")
def plat(cfg):
    return Platform(cfg.platform)


def ode(plat, currents, r0, T, t_eval=None):
    def f(t, y):
        r = y[:2].reshape(1, 2)
        a = plat.forces(r, currents)[0] / plat.m_eff
        return [y[2], y[3], a[0], a[1]]

    return solve_ivp(f, (0, T), [*r0, 0.0, 0.0], rtol=1e-10, atol=1e-12, t_eval=t_eval, method="DOP853")


def test_step_balls_matches_ode(plat):
    currents = np.zeros(plat.num_coils)
    currents[2 * 8 + 2] = 0.3  # coil at (50, 50) mm
    r = np.array([[0.066, 0.052]])
    v = np.zeros((1, 2))
    h = 1.0 / 2000.0
    T = 0.15
    r1, v1 = step_balls(plat, r, v, currents, h)
    a0 = plat.forces(r, currents) / plat.m_eff
    assert np.allclose(r1, r + 0.5 * a0 * h * h) and np.allclose(v1, a0 * h)
    for _ in range(int(round(T / h)) - 1):
        r1, v1 = step_balls(plat, r1, v1, currents, h)
    sol = ode(plat, currents, r[0], T)
    assert np.max(np.abs(r1[0] - sol.y[:2, -1])) < 2e-5  # 20 um after 150 ms
    assert np.hypot(*(r1[0] - [0.05, 0.05])) < np.hypot(*(r[0] - [0.05, 0.05]))  # pulled toward the coil


def test_walls_and_contacts(plat):
    r = np.array([[0.1998, 0.1], [0.05, 0.05], [0.069, 0.05]])
    v = np.array([[0.5, 0.0], [0.1, 0.0], [-0.1, 0.0]])
    r, v = step_balls(plat, r, v, np.zeros(plat.num_coils), 1e-3, restitution=0.5)
    assert r[0, 0] == pytest.approx(0.2) and v[0, 0] == pytest.approx(-0.25)
    assert np.hypot(*(r[2] - r[1])) == pytest.approx(0.02)
    # equal masses, head-on: the normal velocities are exchanged and scaled by the restitution
    assert v[1, 0] == pytest.approx(-0.05) and v[2, 0] == pytest.approx(0.05)
    assert v[1, 0] + v[2, 0] == pytest.approx(0.0)  # momentum


def test_serial_link_clipping_and_off(cfg, plat):
    emu = Emulator(cfg, plat, [[0.1, 0.1]]).start()
    try:
        hw = replace(cfg.hardware, serial_port=emu.port_name)
        drv = open_coil_driver(hw, plat)
        c = np.zeros(plat.num_coils)
        c[:8] = [0.1, 0.2, 0.3, 0.4, 5.0, -5.0, 0.05, 0.0]
        drv.send(c)
        deadline = time.monotonic() + 2.0
        while emu.packets < 17 and time.monotonic() < deadline:
            time.sleep(0.005)
        got = emu.state()[2]
        assert np.allclose(got, np.clip(c, -0.44, 0.44), atol=1e-4 / 2 + 1e-12)
        assert emu.max_abs_current <= 0.44 + 1e-9 and emu.crc_errors == 0
        drv.close()
        deadline = time.monotonic() + 2.0
        while emu.off_commands < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert emu.off_commands == 2 and np.all(emu.state()[2] == 0.0)  # off at open and at close
    finally:
        emu.stop()


def test_device_timeout_switches_coils_off(cfg, plat):
    ecfg = replace(cfg.hardware.emulator, device_timeout_s=0.05, frame_rate_hz=0.0)
    c2 = replace(cfg, hardware=replace(cfg.hardware, emulator=ecfg, watchdog_timeout_s=0.0))
    emu = Emulator(c2, plat, [[0.1, 0.1]]).start()
    try:
        drv = open_coil_driver(replace(c2.hardware, serial_port=emu.port_name), plat)
        drv.send(np.full(plat.num_coils, 0.2))
        t_sent = time.monotonic()
        while emu.state()[2].max() == 0.0 and time.monotonic() - t_sent < 2.0:
            time.sleep(0.002)
        assert emu.state()[2].max() == pytest.approx(0.2)
        t_on = time.monotonic()
        while emu.state()[2].max() > 0.0 and time.monotonic() - t_on < 2.0:
            time.sleep(0.002)
        assert emu.state()[2].max() == 0.0 and time.monotonic() - t_sent >= 0.05  # not before the timeout
        drv.close()
    finally:
        emu.stop()


def test_emulated_closed_loop_constant_currents(cfg, plat):
    """Constant current pulling one ball toward a coil, through the full hardware path.

    Checks (1) the emulated trajectory against an independent ODE solution of
    platform.forces from the moment the currents arrived, (2) the camera
    measurements against the emulated truth of their frames, (3) coils off at the end.
    """
    r0 = np.array([[0.068, 0.054]])
    coil = 2 * 8 + 2  # (50, 50) mm
    # generous frame age: this test checks physics and vision, not the timing of a busy test machine
    cfg = replace(cfg, hardware=replace(cfg.hardware, camera=replace(cfg.hardware.camera, max_frame_age_s=0.5),
                                        watchdog_timeout_s=1.0))
    system, session = make_hardware_system(cfg, plat, 1, r0, CFG)
    emu = session.emulator
    assert isinstance(emu, EmulatorProcess)  # the default: hardware.emulator.separate_process
    meas = []
    with session:
        I = np.zeros(plat.num_coils)
        I[coil] = 0.25
        b = DiagramBuilder()
        b.AddSystem(system)
        src = b.AddSystem(ConstantVectorSource(I))
        b.Connect(src.get_output_port(), system.coil_currents_input())
        log = b.AddSystem(VectorLogSink(2))
        b.Connect(system.ball_positions_output(), log.get_input_port())
        sim = Simulator(b.Build())
        sim.set_target_realtime_rate(1.0)
        sim.Initialize()
        for k in range(1, 26):
            sim.AdvanceTo(0.01 * k)
            meas.append(session.camera.latest())
        report = session.report()
    assert np.all(emu.state()[2] == 0.0)  # coils off after the session
    assert emu.max_abs_current == pytest.approx(0.25, abs=1e-4)
    # (1) physics: truth at each frame vs the ODE from the first set packet on
    t0 = emu.t_first_set
    hist = [(t, r) for t, r in emu.history if t > t0 + 0.002]
    moved = np.hypot(*(hist[-1][1][0] - r0[0]))
    assert moved > 2e-3  # the ball really moved (mm)

    def phys_error(onset):
        T = hist[-1][0] - onset
        sol = ode(plat, I, r0[0], T + 1e-6, t_eval=[t - onset for t, _ in hist])
        return max(np.max(np.abs(r[0] - sol.y[:2, i])) for i, (_, r) in enumerate(hist))

    # The emulator integrates in wall-clock time; a VM freeze while the packet is in flight
    # moves the physics step at which the currents take effect away from the recorded
    # arrival (seen: up to ~40 ms on this machine).  The trajectory must match the ODE for
    # an onset in that window, to within the fixed-step integration error.
    onsets = t0 - np.arange(-0.002, 0.05, 0.0005)
    errs_phys = [phys_error(o) for o in onsets]
    assert min(errs_phys) < 1.5e-4
    # (2) vision: each measurement vs the truth of its frame
    truth = dict((round(t, 6), r) for t, r in emu.history)
    errs = [np.max(np.abs(m.positions - truth[round(m.t_capture, 6)])) for m in meas
            if round(m.t_capture, 6) in truth]
    assert len(errs) > 10 and max(errs) < 3e-4  # 0.3 mm
    # (3) the logged output moved toward the coil
    y = log.FindLog(sim.get_context()).data()
    assert np.hypot(*(y[:, -1] - [0.05, 0.05])) < np.hypot(*(r0[0] - [0.05, 0.05])) - 1e-3
    assert report["ticks"] >= 20 and report["detection_failures"] == 0


def test_homing_starts_from_the_measured_positions():
    """`magman run --home`: balls found away from the start get a move to it prepended."""
    import dataclasses

    from magman_drake.config import load_system_config
    from magman_drake.diagram import build_closed_loop
    from magman_drake.model.platform import Platform
    from magman_drake.trajectory import concatenate, minimum_jerk

    cfg = load_system_config("systems/emulated.yaml")
    hw = cfg.hardware
    # also the in-process emulator path (hardware.emulator.separate_process: false)
    cfg = dataclasses.replace(cfg, hardware=dataclasses.replace(
        hw, emulator=dataclasses.replace(hw.emulator, initial_offset_m=[0.03, -0.02], separate_process=False)))
    pf = Platform(cfg.platform)
    plan = minimum_jerk(pf, [[0.05, 0, 0.1, 0]], [[0.1, 0, 0.1, 0]], 0.5)
    seen = {}

    def homing(measured):
        seen["measured"] = measured.copy()
        rest = np.array([[measured[0, 0], 0.0, measured[0, 1], 0.0]])
        return concatenate(minimum_jerk(pf, rest, plan.x[0], 0.6), plan)

    loop = build_closed_loop(cfg, pf, plan, homing=homing)
    assert isinstance(loop.hardware_session.emulator, Emulator)
    try:
        np.testing.assert_allclose(seen["measured"][0], [0.08, 0.08], atol=1e-3)  # found 36 mm away
        traj = loop.trajectory
        np.testing.assert_allclose(traj.x[0, 0, [0, 2]], seen["measured"][0])
        np.testing.assert_allclose(traj.x[-1], plan.x[-1])
        assert traj.duration == pytest.approx(1.1)
    finally:
        loop.hardware_session.close()


def test_emulated_closed_loop_reaches_the_goal_of_simple():
    """The whole hardware diagram (serial pty, rendered frames, detection) in real time."""
    import dataclasses

    from magman_drake.config import load_system_config
    from magman_drake.diagram import build_closed_loop, run_closed_loop
    from magman_drake.analysis.metrics import tracking_metrics
    from magman_drake.scenario import load_scenario
    from magman_drake.trajectory import minimum_jerk

    cfg = load_system_config("systems/emulated.yaml")
    hw = cfg.hardware
    # generous frame age and watchdog: this checks tracking, not how busy the test machine is
    cfg = dataclasses.replace(cfg, hardware=dataclasses.replace(
        hw, watchdog_timeout_s=1.0, camera=dataclasses.replace(hw.camera, max_frame_age_s=0.5)))
    sc = load_scenario("scenarios/simple.yaml")
    pf = Platform(cfg.platform)
    traj = minimum_jerk(pf, sc.start_states(), sc.goal_states(), 1.0)
    assert cfg.hardware.emulator.separate_process
    loop = build_closed_loop(cfg, pf, traj)
    session = loop.hardware_session
    assert isinstance(session.emulator, EmulatorProcess)
    try:
        log = run_closed_loop(loop, 3.5, realtime_rate=1.0)  # 2.5 s to settle: a VM freeze may come late
        true_final = session.emulator.state()[0]  # the emulated ball itself (in the child), not the camera's view
    finally:
        session.close()
    assert not session.emulator.process.is_alive()
    m = tracking_metrics(log, traj, pf)
    assert m["final_error_m"] < 2e-3  # as the camera sees it
    np.testing.assert_allclose(true_final[0], sc.balls[0].goal, atol=2e-3)
    assert session.report()["ticks"] >= 340


def shm_exists(name):
    return os.path.exists("/dev/shm/" + name.lstrip("/"))


def test_emulator_process_frames_match_the_true_positions_and_stop_cleans_up(cfg, plat):
    """Frames from the child's shared memory: detection vs the child's truth of each frame; clean stop."""
    r0 = np.array([[0.068, 0.054]])
    emu = EmulatorProcess(cfg, plat, r0)
    name, pid = emu.ring.name, emu.pid
    try:
        assert shm_exists(name) and emu.process.is_alive() and pid != os.getpid()
        drv = open_coil_driver(replace(cfg.hardware, serial_port=emu.port_name, watchdog_timeout_s=0.0), plat)
        cal = emu.calibration()
        tracker = make_tracker(cal, r0, cfg.hardware.vision, plat.ball_radius, plat.plate_min, plat.plate_max)
        I = np.zeros(plat.num_coils)
        I[2 * 8 + 2] = 0.25  # coil at (50, 50) mm: the ball rolls toward it
        seen = []
        for _ in range(30):
            drv.send(I)
            frame, t = emu.frame_source.read()
            assert frame is not None and frame.shape == (cfg.hardware.camera.height, cfg.hardware.camera.width, 3)
            res = tracker.update(frame, t)
            assert res.found.all()
            seen.append((t, cal.pixel_to_plate(res.positions)))
        assert all(t1 > t0 for (t0, _), (t1, _) in zip(seen, seen[1:]))  # newer frames only
        drv.close()
        truth = {round(t, 6): r for t, r in emu.history}
        errs = [np.max(np.abs(p - truth[round(t, 6)])) for t, p in seen if round(t, 6) in truth]
        assert len(errs) >= 25 and max(errs) < 5e-4  # 0.5 mm
        assert np.hypot(*(truth[round(seen[-1][0], 6)][0] - r0[0])) > 1e-3  # the ball really moved
        assert emu.max_abs_current == pytest.approx(0.25, abs=1e-4) and emu.crc_errors == 0
    finally:
        emu.stop()
    assert not emu.process.is_alive() and emu.process.exitcode == 0
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # exited and reaped
    assert not shm_exists(name)
    # the final state came back with the stop: the coils-off packet of drv.close() was applied
    assert np.all(emu.state()[2] == 0.0) and emu.off_commands >= 2
    emu.stop()  # idempotent


def test_emulator_process_crash_and_interrupt_leave_nothing_behind(cfg, plat):
    emu = EmulatorProcess(cfg, plat, [[0.1, 0.1]])
    name = emu.ring.name
    os.kill(emu.pid, signal.SIGKILL)
    emu.process.join(5.0)
    with pytest.raises(EmulatorProcessError, match="exited"):
        for _ in range(10):  # frames already in the ring may still be read
            emu.frame_source.read()
    emu.stop()
    assert not shm_exists(name)
    # Ctrl+C inside a session: the session's exit stops the child and unlinks the ring
    c2 = replace(cfg, hardware=replace(cfg.hardware, camera=replace(cfg.hardware.camera, max_frame_age_s=0.5)))
    system, session = make_hardware_system(c2, plat, 1, [[0.1, 0.1]], CFG)
    emu = session.emulator
    with pytest.raises(KeyboardInterrupt):
        with session:
            raise KeyboardInterrupt
    assert not emu.process.is_alive() and not shm_exists(emu.ring.name)


# ---------------------------------------------------------------------------
# xylophone bars in the emulator

BAR = ([[0.039, 0.21]], [[0.061, 0.24]])  # one bar beyond y_max = 0.2, face at 0.2 + r_ball


def _bars():
    from magman_drake.hardware.emulator import bar_rectangles

    return bar_rectangles((np.array(BAR[0]), np.array(BAR[1])))


def test_ball_bounces_off_a_bar_face_with_its_restitution(plat):
    bars = _bars()
    zero = np.zeros(plat.num_coils)
    r, v, h = np.array([[0.05, 0.19995]]), np.array([[0.02, 0.1]]), 1e-3
    events = []
    r1, v1 = step_balls(plat, r, v, zero, h, restitution=0.3, bars=bars, bar_restitution=0.6, events=events)
    a = plat.forces(r, zero)[0] / plat.m_eff
    assert np.allclose(a, 0.0)
    pen = 0.19995 + 0.1 * h - 0.2  # 50 um past the strike plane (face - r_ball)
    assert v1[0] == pytest.approx([0.02, -0.6 * 0.1])  # normal velocity times -e, tangential kept
    assert r1[0] == pytest.approx([0.05 + 0.02 * h, 0.2 - 0.6 * pen], abs=1e-12)  # mirrored, not clipped
    assert len(events) == 1 and events[0][:2] == (0, 0)
    assert events[0][2] == pytest.approx(0.1) and events[0][3] == pytest.approx(pen / 0.1)
    # beside the bar the plate bound is still a wall with the emulator's restitution
    r2, v2 = step_balls(plat, np.array([[0.1, 0.19995]]), v, zero, h, restitution=0.3, bars=bars,
                        bar_restitution=0.6)
    assert r2[0, 1] == pytest.approx(0.2) and v2[0] == pytest.approx([0.02, -0.03])
    # no bars: unchanged behaviour
    r3, v3 = step_balls(plat, r, v, zero, h, restitution=0.3)
    assert r3[0, 1] == pytest.approx(0.2) and v3[0, 1] == pytest.approx(-0.03)


def test_oblique_bounce_many_steps_keeps_the_tangential_velocity(plat):
    # a ball hits the bar's face at 30 deg; after the bounce v_n' = -e v_n, v_t unchanged, and the
    # ball never penetrates the face by more than one step of travel
    bars = _bars()
    zero = np.zeros(plat.num_coils)
    r, v = np.array([[0.045, 0.19]]), np.array([[0.05, 0.0866]])
    worst = 0.0
    for _ in range(400):
        r, v = step_balls(plat, r, v, zero, 5e-4, bars=bars, bar_restitution=0.5)
        worst = max(worst, r[0, 1] - 0.2)
    assert v[0] == pytest.approx([0.05, -0.5 * 0.0866])
    assert worst <= 1e-12


def test_start_emulator_gives_the_emulator_its_bars(cfg, plat):
    from magman_drake.hardware.emulator import start_emulator

    c2 = replace(cfg, hardware=replace(cfg.hardware, emulator=replace(cfg.hardware.emulator, frame_rate_hz=0.0)))
    emu = start_emulator(c2, plat, [[0.05, 0.19]], separate_process=False,
                         bars=[(np.array(BAR[0][0]), np.array(BAR[1][0]))], bar_restitution=0.6)
    try:
        assert emu.bar_restitution == 0.6 and emu.bars[0] == pytest.approx(np.array(BAR[0]))
        with emu.lock:
            emu.v[:] = [[0.0, 0.1]]
            t0 = emu.t_sim
        deadline = time.monotonic() + 2.0
        while not emu.bar_strikes and time.monotonic() < deadline:  # 10 mm at 0.1 m/s: ~0.1 s
            time.sleep(0.01)
        r, v, _ = emu.state()
        t, k, j, speed = emu.bar_strikes[0]
        assert (k, j) == (0, 0) and speed == pytest.approx(0.1)
        assert t - t0 == pytest.approx(0.1, abs=1e-6)  # the interpolated contact time
        assert v[0, 1] == pytest.approx(-0.06)
    finally:
        emu.stop()
    # outside the block: no bars
    emu = Emulator(c2, plat, [[0.05, 0.19]])
    try:
        assert emu.bars is None
    finally:
        emu.stop()
