"""MagmanHardware LeafSystem, camera thread, session safety and the real-time report."""

import os
import time
import tty
from dataclasses import replace

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource

from magman_drake.hardware.camera import SyntheticCamera
from magman_drake.hardware.coil_protocol import (BROADCAST_ADDRESS, CMD_OFF, PACKET_SIZE, CoilDriver, HardwareError,
                                        MagmanCodec, ModuleMap)
from magman_drake.config import SystemConfig
from magman_drake.hardware.block import (HardwareSession, MagmanHardware, Measurement, RealtimeMonitor,
                                   make_hardware_system)
from magman_drake.hardware_config import CameraConfig, HardwareConfig
from magman_drake.model.platform import Platform
from magman_drake.hardware.vision import calibrate

K = 64


from fakes import FakePort  # noqa: E402


class FakeCamera:
    """Stands in for CameraThread: the newest measurement, aged ``age`` seconds."""

    def __init__(self, positions):
        self.positions = np.asarray(positions, dtype=float)
        self.age = 0.0
        self.lost = False
        self.error = None
        self.processing_s = [0.001]
        self.stopped = False

    def latest(self):
        t = time.monotonic() - self.age
        m = self.positions.shape[0]
        found = np.full(m, not self.lost)
        return Measurement(self.positions.copy(), found, self.lost, t, t, 1)

    def stop(self):
        self.stopped = True


def is_off(data):
    return len(data) == PACKET_SIZE and data[1] == BROADCAST_ADDRESS and data[2] == CMD_OFF


def build(currents_system=None, positions=((0.05, 0.06), (0.1, 0.12)), max_age=0.05):
    port = FakePort()
    codec = MagmanCodec(ModuleMap(8, 8))
    driver = CoilDriver(port, codec, 0.44, watchdog_timeout_s=0)
    cam = FakeCamera(positions)
    session = HardwareSession(driver, cam, RealtimeMonitor(0.01))
    hw = MagmanHardware(session, K, np.zeros((len(positions), 2)), 0.01, 5e-4, max_age)
    b = DiagramBuilder()
    b.AddSystem(hw)
    src = b.AddSystem(currents_system or ConstantVectorSource(np.linspace(-1.0, 1.0, K)))
    b.Connect(src.get_output_port(0), hw.coil_currents_input())
    diagram = b.Build()
    sim = Simulator(diagram)
    return sim, hw, session, port, cam, codec


def test_ports_and_closed_form_io():
    sim, hw, session, port, cam, codec = build()
    assert hw.coil_currents_input().get_name() == "coil_currents" and hw.coil_currents_input().size() == K
    assert hw.ball_positions_output().get_name() == "ball_positions" and hw.ball_positions_output().size() == 4
    ctx = hw.GetMyContextFromRoot(sim.get_context())
    assert np.allclose(hw.ball_positions_output().Eval(ctx), 0.0)  # the initial state until the first update
    sim.AdvanceTo(0.045)
    assert np.allclose(hw.ball_positions_output().Eval(ctx), [0.05, 0.06, 0.1, 0.12])
    cmds = [w for w in port.writes if not is_off(w)]
    assert len(cmds) == 5  # published at 0.5, 10.5, 20.5, 30.5, 40.5 ms
    wire = codec.decode(cmds[-1])
    assert np.allclose(wire, np.clip(np.linspace(-1, 1, K), -0.44, 0.44), atol=codec.lsb / 2)
    assert session.monitor.report()["ticks"] == 5
    session.close()
    assert is_off(port.writes[-1]) and cam.stopped
    session.close()  # idempotent


def test_stale_camera_switches_coils_off():
    sim, hw, session, port, cam, _ = build()
    sim.AdvanceTo(0.02)
    cam.age = 0.2
    with pytest.raises(HardwareError, match="ms old"):
        sim.AdvanceTo(0.05)
    assert is_off(port.writes[-1]) and "old" in session.fault
    n = len(port.writes)
    with pytest.raises(HardwareError):
        session.driver.send(np.zeros(K))
    assert is_off(port.writes[-1]) and len(port.writes) == n + 1
    session.close()


def test_lost_ball_and_camera_error_switch_coils_off():
    for trigger in ("lost", "error"):
        sim, hw, session, port, cam, _ = build()
        sim.AdvanceTo(0.015)
        if trigger == "lost":
            cam.lost = True
        else:
            cam.error = "camera thread: OSError: device gone"
        with pytest.raises(HardwareError, match="lost" if trigger == "lost" else "device gone"):
            sim.AdvanceTo(0.05)
        assert is_off(port.writes[-1])
        session.close()


class Exploding(LeafSystem):
    """A controller that raises at t >= 25 ms."""

    def __init__(self):
        super().__init__()
        self.DeclareVectorOutputPort("y", K, self._calc)

    def _calc(self, context, out):
        if context.get_time() >= 0.025:
            raise RuntimeError("controller bug")
        out.SetFromVector(np.full(K, 0.2))


def test_exception_inside_the_loop_switches_coils_off():
    sim, hw, session, port, cam, codec = build(Exploding())
    with pytest.raises(HardwareError, match="controller bug"):
        sim.AdvanceTo(0.1)
    assert np.allclose(codec.decode(port.writes[-2]), 0.2, atol=1e-4)
    assert is_off(port.writes[-1])
    session.close()


def test_serial_unplugged_during_the_run():
    sim, hw, session, port, cam, _ = build()
    sim.AdvanceTo(0.015)
    port.unplugged = True
    with pytest.raises(HardwareError, match="write failed"):
        sim.AdvanceTo(0.05)
    assert session.driver.fault
    session.close()


def test_context_manager_on_keyboard_interrupt():
    sim, hw, session, port, cam, _ = build()
    with pytest.raises(KeyboardInterrupt):
        with session:
            sim.AdvanceTo(0.02)
            raise KeyboardInterrupt
    assert is_off(port.writes[-1]) and cam.stopped


def test_realtime_monitor_report():
    mon = RealtimeMonitor(0.01, overrun_margin_s=0.001)
    t = np.cumsum([0.0, 0.010, 0.010, 0.0125, 0.0075, 0.010])
    for k, tk in enumerate(t):
        mon.tick(latency_s=0.002 * (k + 1), t_wall=tk)
    mon.detection_failures = 3
    r = mon.report()
    dt = np.diff(t)
    assert r["loop_period_mean_s"] == pytest.approx(dt.mean())
    assert r["loop_period_jitter_s"] == pytest.approx(dt.std())
    assert r["overruns"] == 1 and r["ticks"] == 6
    assert r["latency_mean_s"] == pytest.approx(0.007)
    assert r["detection_failures"] == 3
    for key in ("loop_period_mean_s", "loop_period_jitter_s", "overruns", "latency_mean_s", "detection_failures"):
        assert key in r


def test_factory_errors_are_one_line(tmp_path):
    plat = Platform()
    cfg = SystemConfig(kind="hardware")
    cfg = replace(cfg, hardware=replace(cfg.hardware, calibration_file=str(tmp_path / "cal.yaml"),
                                        serial_port="/dev/ttyNOPE_magman"))
    with pytest.raises(HardwareError, match="hardware.calibration_file: cannot read") as e:
        make_hardware_system(cfg, plat, 1, [[0.05, 0.05]], "systems/hardware.yaml")
    assert "\n" not in str(e.value)
    calibrate(SyntheticCamera().render(np.zeros((0, 2)))).save(str(tmp_path / "cal.yaml"))
    with pytest.raises(HardwareError) as e:
        make_hardware_system(cfg, plat, 1, [[0.05, 0.05]], "systems/hardware.yaml")
    assert str(e.value) == ("systems/hardware.yaml: hardware.serial_port: cannot open /dev/ttyNOPE_magman "
                            "(No such file or directory)")
    with pytest.raises(ValueError):
        make_hardware_system(replace(cfg, kind="simulation"), plat, 1, [[0.05, 0.05]])


def test_hardware_kind_with_video_file_and_pty(tmp_path):
    """The real code path end to end: a recorded video as camera, a pty as the serial port."""
    cam = SyntheticCamera(seed=9)
    video = str(tmp_path / "run.avi")
    r = np.array([[0.06, 0.07], [0.14, 0.03]])
    wr = cv2.VideoWriter(video, cv2.VideoWriter_fourcc(*"MJPG"), 100.0, (1280, 1024))
    if not wr.isOpened():
        pytest.skip("no MJPG video writer in this OpenCV build")
    for k in range(80):
        wr.write(cam.render(r + [0.0005 * k, 0.0]))
    wr.release()
    calfile = str(tmp_path / "cal.json")
    calibrate(cam.render(np.zeros((0, 2)))).save(calfile)
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        hwc = HardwareConfig(serial_port=os.ttyname(slave), calibration_file=calfile, watchdog_timeout_s=0,
                             camera=CameraConfig(backend="opencv", source=video, fps=100.0, max_frame_age_s=1.0))
        cfg = SystemConfig(kind="hardware", hardware=hwc)
        plat = Platform()
        system, session = make_hardware_system(cfg, plat, 2, r, "systems/hardware.yaml")
        with session:
            meas = []
            for _ in range(20):
                time.sleep(0.01)
                meas.append(session.camera.latest())
        assert session.camera.error in (None, "camera: end of video file")
        # each measurement matches the truth of its frame (frame seq - 1, shifted by 0.5 mm per frame)
        for m in meas:
            assert m.found.all()
            assert np.max(np.abs(m.positions - (r + [0.0005 * (m.seq - 1), 0.0]))) < 3e-4  # 0.3 mm via MJPG
        data = os.read(master, 65536)
        assert is_off(data[:PACKET_SIZE]) and is_off(data[-PACKET_SIZE:])
    finally:
        os.close(master)
        os.close(slave)


def test_currents_of_a_tick_are_computed_from_the_measurement_made_just_before_it():
    # A controller that updates at n T (as the estimator, tracker and allocator do) must
    # see the measurement stored at n T - lead, not the one of the previous period.
    class CountingCamera(FakeCamera):
        calls = 0

        def latest(self):
            self.calls += 1
            self.positions = self.positions.copy()
            self.positions[0, 0] = 0.05 + 1e-3 * self.calls  # ball 0's x encodes the update
            return super().latest()

    class Controller(LeafSystem):
        def __init__(self):
            super().__init__()
            self.seen = []
            self.pos = self.DeclareVectorInputPort("ball_positions", 4)
            self.DeclarePeriodicDiscreteUpdateEvent(0.01, 0.0, self.update)
            self.DeclareVectorOutputPort("coil_currents", K, lambda c, o: o.SetFromVector(np.zeros(K)))

        def update(self, context, state):
            self.seen.append((context.get_time(), self.pos.Eval(context)[0]))

    cam = CountingCamera(((0.05, 0.06), (0.1, 0.12)))
    driver = CoilDriver(FakePort(), MagmanCodec(ModuleMap(8, 8)), 0.44, watchdog_timeout_s=0)
    session = HardwareSession(driver, cam, RealtimeMonitor(0.01))
    hw = MagmanHardware(session, K, cam.positions, 0.01, 5e-4, 0.05, measure_lead_s=1e-3)
    b = DiagramBuilder()
    b.AddSystem(hw)
    ctl = b.AddSystem(Controller())
    b.Connect(hw.ball_positions_output(), ctl.pos)
    b.Connect(ctl.get_output_port(0), hw.coil_currents_input())
    sim = Simulator(b.Build())
    with session:
        sim.AdvanceTo(0.045)
    for t, x in ctl.seen[1:]:  # tick n: the n-th measurement (made at n T - 1 ms)
        assert x == pytest.approx(0.05 + 1e-3 * round(t / 0.01))
    assert [round(t, 4) for t, _ in session.frame_ages[:2]] == [0.009, 0.019]
    with pytest.raises(ValueError, match="measure_lead_s"):
        MagmanHardware(session, K, cam.positions, 0.01, 5e-4, 0.05, measure_lead_s=0.0097)


def test_positions_at_interpolates_between_frames_and_carries_the_newest_forward_a_little():
    from magman_drake.hardware.block import MAX_EXTRAPOLATION_S, positions_at

    def meas(t, p):
        return Measurement(np.array(p, float), np.ones(len(p), bool), False, t, t, 0)

    ms = [meas(1.00, [[0.0, 0.0]]), meas(1.01, [[0.010, 0.0]]), meas(1.02, [[0.030, 0.002]])]
    p, t = positions_at(ms, 1.015)
    np.testing.assert_allclose(p, [[0.020, 0.001]])
    assert t == 1.015
    p, t = positions_at(ms, 1.01)
    np.testing.assert_allclose(p, [[0.010, 0.0]])
    p, t = positions_at(ms, 0.99)  # before the first frame: the first, at its own time
    np.testing.assert_allclose(p, [[0.0, 0.0]])
    assert t == 1.00
    p, t = positions_at(ms, 1.025)  # after the newest: along the last two frames' line
    np.testing.assert_allclose(p, [[0.040, 0.003]])
    assert t == 1.025
    p, t = positions_at(ms, 1.5)  # a stalled camera: carried at most MAX_EXTRAPOLATION_S
    assert t == pytest.approx(1.02 + MAX_EXTRAPOLATION_S)
    np.testing.assert_allclose(p, [[0.030 + 2.0 * MAX_EXTRAPOLATION_S, 0.002 + 0.2 * MAX_EXTRAPOLATION_S]])
    p, t = positions_at(ms[:1], 1.5)
    np.testing.assert_allclose(p, [[0.0, 0.0]])
    assert t == 1.00


def test_kalman_delay_compensation_takes_the_measurement_that_many_periods_back():
    from magman_drake.config import EstimatorConfig
    from magman_drake.hardware.block import sample_age_for

    cfg = SystemConfig(kind="emulated", estimator=EstimatorConfig(kind="kalman", kalman_delay_steps=2))
    assert sample_age_for(cfg, 1e-3) == pytest.approx(0.019)  # stored 1 ms before the tick: 2 T - lead
    assert sample_age_for(replace(cfg, estimator=EstimatorConfig(kind="kalman")), 1e-3) == 0.0
    assert sample_age_for(replace(cfg, estimator=EstimatorConfig(kalman_delay_steps=2)), 1e-3) == 0.0
    _, _, session, *_ = build()
    with pytest.raises(ValueError, match="sample_age_s"):
        MagmanHardware(session, K, np.zeros((2, 2)), 0.01, 5e-4, 0.05, sample_age_s=0.06)
    session.close()


def test_a_compensated_latency_older_than_the_frame_age_limit_is_a_config_error(tmp_path):
    from magman_drake.config import ConfigError, load_system_config

    path = tmp_path / "s.yaml"
    path.write_text("kind: emulated\nestimator: {kind: kalman, kalman_delay_steps: 5}\n"
                    "hardware: {camera: {max_frame_age_s: 0.05}}\n")
    with pytest.raises(ConfigError, match=r"s.yaml: estimator.kalman_delay_steps: 5 periods \(50 ms\) must be "
                                          r"younger than hardware.camera.max_frame_age_s \(50 ms\)"):
        load_system_config(str(path))
    path.write_text("kind: simulation\nestimator: {kind: kalman, kalman_delay_steps: 5}\n"
                    "hardware: {camera: {max_frame_age_s: 0.05}}\n")
    assert load_system_config(str(path)).estimator.kalman_delay_steps == 5  # no camera in a simulation
