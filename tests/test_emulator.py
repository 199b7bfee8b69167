"""Emulated MagMan: its physics is the simulated station's (same steps, same numbers) and agrees with an
independent ODE solver; the serial link over a pty; a closed loop."""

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
from magman_drake.hardware.emulator import Emulator, EmulatorPhysics, EmulatorProcess, EmulatorProcessError
from magman_drake.hardware.block import make_hardware_system
from magman_drake.model.contacts import Contacts
from magman_drake.model.plant import configure_simulator
from magman_drake.model.platform import ROLLING_MASS_FACTOR, Platform
from magman_drake.station import make_station
from magman_drake.hardware.vision import make_tracker

CFG = "systems/emulated.yaml"
BAR_RECT = ((0.039, 0.21), (0.061, 0.24))  # one bar beyond y_max = 0.2, face at 0.2 + r_ball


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


def _station_positions(config, plat, r0, currents, times, contacts=None):
    """Ball positions (len(times), M, 2) of the simulated station under constant ``currents``,
    the simulator advanced to each of ``times``."""
    sim_cfg = replace(config, kind="simulation")
    x0 = np.zeros((len(r0), 4))
    x0[:, [0, 2]] = r0
    station = make_station(sim_cfg, plat, x0, contacts=contacts)
    sim = Simulator(station.diagram)
    configure_simulator(sim, sim_cfg)
    station.diagram.get_input_port(0).FixValue(sim.get_mutable_context(), currents)
    sim.Initialize()
    out = []
    for t in times:
        sim.AdvanceTo(t)
        x = station.diagram.GetOutputPort("ball_states").Eval(sim.get_context())
        out.append(x.reshape(-1, 4)[:, [0, 2]])
    return np.array(out)


def _emulator_positions(config, plat, r0, currents, times, contacts=None):
    phys = EmulatorPhysics(config, plat, r0, contacts)
    phys.set_currents(currents)
    out = []
    for t in times:
        phys.advance_to(t)
        out.append(phys.positions())
    return np.array(out), phys


def _coil_currents(plat, amps=0.3):
    currents = np.zeros(plat.num_coils)
    currents[2 * 8 + 2] = amps  # coil at (50, 50) mm
    return currents


def test_emulator_physics_is_the_simulated_stations(cfg, plat):
    """Same start, same constant currents, stepped to the same times: the same positions."""
    r0 = np.array([[0.066, 0.052], [0.14, 0.12]])
    currents = _coil_currents(plat)
    currents[5 * 8 + 6] = 0.2
    times = 0.01 * np.arange(1, 51)  # 0.5 s in camera-frame steps
    for config in (cfg, load_system_config("systems/emulated_realistic.yaml")):
        sim = _station_positions(config, plat, r0, currents, times)
        emu, _ = _emulator_positions(config, plat, r0, currents, times)
        assert np.max(np.abs(sim[-1] - r0)) > 5e-3  # the balls really moved (mm)
        np.testing.assert_allclose(emu, sim, rtol=0, atol=1e-6)


def test_emulator_physics_with_bars_is_the_simulated_stations(cfg, plat):
    bars = Contacts(walls=True, bars=[BAR_RECT], bar_restitution=0.6)
    r0 = np.array([[0.05, 0.185]])
    times = 0.01 * np.arange(1, 51)
    phys = EmulatorPhysics(cfg, plat, r0, bars)
    phys.set_velocities([[0.0, 0.1]])
    out = []
    for t in times:
        phys.advance_to(t)
        out.append(phys.positions())
    # the simulated station: the same start velocity through its plant context
    sim_cfg = replace(cfg, kind="simulation")
    station = make_station(sim_cfg, plat, [[0.05, 0.0, 0.185, 0.1]], contacts=bars)
    sim = Simulator(station.diagram)
    configure_simulator(sim, sim_cfg)
    station.diagram.get_input_port(0).FixValue(sim.get_mutable_context(), np.zeros(plat.num_coils))
    sim.Initialize()
    ref = []
    for t in times:
        sim.AdvanceTo(t)
        ref.append(station.diagram.GetOutputPort("ball_states").Eval(sim.get_context())[[0, 2]])
    np.testing.assert_allclose(np.array(out)[:, 0], np.array(ref), rtol=0, atol=1e-6)
    # one strike, when the ball surface meets the face (15 mm at 0.1 m/s), bounced with e
    assert len(phys.strikes) == 1
    t, k, j, speed = phys.strikes[0]
    assert (k, j) == (0, 0) and t == pytest.approx(0.15, abs=1e-4) and speed == pytest.approx(0.1, rel=1e-6)
    assert phys.velocities()[0, 1] == pytest.approx(-0.6 * 0.1, rel=5e-3)


def test_emulator_physics_matches_ode(cfg, plat):
    """The emulated ball under constant current against an independent ODE solver (no effects)."""
    currents = _coil_currents(plat)
    r0 = np.array([[0.066, 0.052]])
    times = 0.005 * np.arange(1, 31)
    emu, _ = _emulator_positions(cfg, plat, r0, currents, times)
    sol = ode(plat, currents, r0[0], times[-1] + 1e-9, t_eval=times)
    assert np.max(np.abs(emu[:, 0] - sol.y[:2].T)) < 2e-6  # 2 um over 150 ms
    assert np.hypot(*(emu[-1, 0] - [0.05, 0.05])) < np.hypot(*(r0[0] - [0.05, 0.05]))  # pulled toward the coil


def test_realistic_emulation_shows_drag(cfg, plat):
    """emulated_realistic.yaml: drag and rolling resistance slow a coasting ball, as in realistic.yaml."""
    real = load_system_config("systems/emulated_realistic.yaml")
    zero = np.zeros(plat.num_coils)
    v0, T = 0.1, 0.5
    end = {}
    for name, config in (("nominal", cfg), ("realistic", real)):
        phys = EmulatorPhysics(config, plat, [[0.05, 0.1]])
        phys.set_currents(zero)
        phys.set_velocities([[v0, 0.0]])
        phys.advance_to(T)
        end[name] = (phys.positions()[0, 0], phys.velocities()[0, 0])
    assert end["nominal"][1] == pytest.approx(v0, rel=1e-9)  # nothing slows the nominal ball
    fx = real.plant
    m = plat.ball_mass * (1 + fx.mass_error)
    m_eff = ROLLING_MASS_FACTOR * m
    # dv/dt = -(b v + mu_r m g) / m_eff: v(T) in closed form
    b, fr = fx.viscous_drag_n_s_per_m, fx.rolling_resistance * m * 9.81
    v_exp = (v0 + fr / b) * np.exp(-b * T / m_eff) - fr / b
    assert end["realistic"][1] == pytest.approx(v_exp, rel=1e-3)
    assert end["realistic"][1] < 0.85 * v0 and end["realistic"][0] < end["nominal"][0] - 5e-3


def test_emulator_physics_work_per_frame(cfg, plat):
    """Derivative evaluations per 10 ms camera-frame advance (the physics' cost in units that do
    not depend on the machine; its wall time is in ``magman bench --only vision``): a ball pulled
    across the plate needs a few; a bar strike (a 3 ms stiff contact) about a hundred."""
    from magman_drake.model.contacts import Contacts

    phys = EmulatorPhysics(load_system_config("systems/emulated_realistic.yaml"), plat, [[0.066, 0.052]])
    phys.set_currents(_coil_currents(plat, 0.2))
    integrator = phys.simulator.get_integrator()
    evals = []
    for k in range(1, 301):
        before = integrator.get_num_derivative_evaluations()
        phys.advance_to(0.01 * k)
        evals.append(integrator.get_num_derivative_evaluations() - before)
    assert np.median(evals) <= 6
    bar = ((0.04, 0.2 + plat.ball_radius), (0.06, 0.21 + plat.ball_radius))
    phys = EmulatorPhysics(cfg, plat, [[0.05, 0.1865]], contacts=Contacts(walls=True, bars=[bar]))
    phys.set_velocities([[0.0, 0.14]])
    phys.advance_to(0.09)
    integrator = phys.simulator.get_integrator()
    before = integrator.get_num_derivative_evaluations()
    phys.advance_to(0.1)
    assert len(phys.strikes) == 1 and 0.09 < phys.strikes[0][0] <= 0.1
    assert 30 <= integrator.get_num_derivative_evaluations() - before <= 200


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
        t_sent = time.monotonic()  # before the send: the device may receive it before send() returns
        drv.send(np.full(plat.num_coils, 0.2))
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

    from magman_drake.realtime import open_realtime_loop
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

    loop = open_realtime_loop(cfg, pf, plan, homing=homing)
    assert isinstance(loop.hardware_session.emulator, Emulator)
    try:
        np.testing.assert_allclose(seen["measured"][0], [0.08, 0.08], atol=1e-3)  # found 36 mm away
        traj = loop.trajectory
        np.testing.assert_allclose(traj.x[0, 0, [0, 2]], seen["measured"][0])
        np.testing.assert_allclose(traj.x[-1], plan.x[-1])
        assert traj.duration == pytest.approx(1.1)
        assert loop.controller.systems["trajectory_source"] is loop.systems["trajectory_source"]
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
# xylophone bars and walls in the emulator

def test_oblique_bounce_keeps_the_tangential_velocity_and_the_wall_beside_the_bar_acts(cfg, plat):
    # a ball hits the bar's face at 30 deg: v_n' = -e v_n (spring-damper tuned to e), v_t unchanged
    bars = Contacts(walls=True, bars=[BAR_RECT], bar_restitution=0.5)
    phys = EmulatorPhysics(cfg, plat, [[0.045, 0.19]], bars)
    phys.set_velocities([[0.05, 0.0866]])
    phys.advance_to(0.2)
    v = phys.velocities()[0]
    assert v[0] == pytest.approx(0.05, rel=1e-9)
    assert v[1] == pytest.approx(-0.5 * 0.0866, rel=5e-3)
    assert len(phys.strikes) == 1
    # beside the bar (x = 0.1 m) the plate bound is a wall: back on the plate, slower (wall restitution)
    phys = EmulatorPhysics(cfg, plat, [[0.1, 0.19]], bars)
    phys.set_velocities([[0.0, 0.1]])
    phys.advance_to(0.3)
    assert phys.positions()[0, 1] < 0.2 and -0.1 < phys.velocities()[0, 1] < -0.03
    assert phys.strikes == []


def test_start_emulator_gives_the_emulator_its_contacts(cfg, plat):
    from magman_drake.hardware.emulator import start_emulator

    c2 = replace(cfg, hardware=replace(cfg.hardware, emulator=replace(cfg.hardware.emulator, frame_rate_hz=0.0)))
    contacts = Contacts(walls=True, bars=[BAR_RECT], bar_restitution=0.6)
    emu = start_emulator(c2, plat, [[0.05, 0.19]], separate_process=False, contacts=contacts)
    try:
        assert emu.physics.contacts is contacts
        with emu.lock:
            emu.physics.set_velocities([[0.0, 0.1]])
            t0 = emu.t_sim
        deadline = time.monotonic() + 2.0
        while not emu.bar_strikes and time.monotonic() < deadline:  # 10 mm at 0.1 m/s: ~0.1 s
            time.sleep(0.01)
        time.sleep(0.05)  # the bounce (3 ms of contact) is over
        r, v, _ = emu.state()
        t, k, j, speed = emu.bar_strikes[0]
        assert (k, j) == (0, 0) and speed == pytest.approx(0.1, rel=1e-3)
        assert t - t0 == pytest.approx(0.1, abs=2e-3)  # the contact time, on the monotonic clock
        assert v[0, 1] == pytest.approx(-0.06, rel=1e-2)
    finally:
        emu.stop()
    # by default the config's contacts: walls (emulated.yaml plant.walls), no bars
    emu = Emulator(c2, plat, [[0.05, 0.19]])
    try:
        assert emu.physics.contacts == Contacts(walls=True)
    finally:
        emu.stop()
