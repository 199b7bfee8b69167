"""realtime.run_realtime: every ending gives a report with fault and coils_off_confirmed, the
coils' state is said after close, scheduling is asked for once, overruns are flagged."""

import os
import types

import numpy as np
import pytest

import magman_drake.diagram as D
import magman_drake.realtime as R
from magman_drake.hardware.coil_protocol import CoilDriver, HardwareError, MagmanCodec, ModuleMap
from magman_drake.interrupts import Interrupted

from fakes import FakePort  # noqa: E402


class Session:
    """The surface run_realtime uses: a real CoilDriver on a FakePort, report(), close()."""

    def __init__(self, ticks=101, overruns=0, unplug_at_close=False):
        self.port = FakePort()
        self.driver = CoilDriver(self.port, MagmanCodec(ModuleMap(8, 8)), 0.44, watchdog_timeout_s=0,
                                 port_name="/dev/fake")
        self.ticks, self.overruns, self.unplug = ticks, overruns, unplug_at_close
        self.fault = None
        self.closes = 0

    def close(self):
        self.closes += 1
        if self.unplug:
            self.port.unplugged = True
        return self.driver.close()

    def report(self):
        return {"ticks": self.ticks, "overruns": self.overruns, "loop_period_max_s": 0.031,
                "fault": self.fault or self.driver.fault or ""}


def _loop(session):
    return types.SimpleNamespace(hardware_session=session, last_log=None)


def _is_off(data):
    return data[:3] == bytes([0xA5, 0xFF, 0x00])


@pytest.fixture
def no_rt(monkeypatch):
    monkeypatch.setenv("MAGMAN_REALTIME_SCHED", "0")


@pytest.mark.parametrize("raised, fault, status", [
    (None, "", 0),
    (Interrupted(15), "signal SIGTERM", 143),
    (Interrupted(1), "signal SIGHUP", 129),
    (KeyboardInterrupt(), "signal SIGINT", 130),
    (HardwareError("camera: newest frame is 300 ms old"), "camera: newest frame is 300 ms old", R.EXIT_FAULT),
    (ZeroDivisionError("bug"), "ZeroDivisionError: bug", R.EXIT_ERROR),
])
def test_every_ending_reports_fault_and_confirmed_off(monkeypatch, no_rt, raised, fault, status):
    session = Session()
    session.driver.send(np.full(64, 0.1))
    said = []

    def run(loop, duration, realtime_rate=0.0):
        assert realtime_rate == 1.0
        loop.last_log = {"t": np.arange(3) * 0.01}
        if raised is not None:
            raise raised
        return loop.last_log

    monkeypatch.setattr(R, "run_closed_loop", run)
    end = R.run_realtime(_loop(session), 1.0, say=said.append)
    assert end.exit_status == status and end.fault == fault and end.report["fault"] == fault
    assert end.report["coils_off_confirmed"] is True and end.coils_off_confirmed is True
    assert end.report["exit_status"] == status and end.log["t"].shape == (3,)
    assert session.closes == 1 and _is_off(session.port.writes[-1])
    assert said[-1].startswith("coils off: off packet written to /dev/fake")
    if raised is not None:
        assert said[-2] == f"run ended: {fault}"  # the cause, then the coils' state once known
    assert end.unexpected == (status == R.EXIT_ERROR)


def test_off_packet_that_cannot_be_written_is_said_loudly(monkeypatch, no_rt):
    session = Session(unplug_at_close=True)
    session.driver.send(np.full(64, 0.1))
    said = []
    monkeypatch.setattr(R, "run_closed_loop", lambda loop, d, realtime_rate=0.0: (_ for _ in ()).throw(Interrupted(15)))
    end = R.run_realtime(_loop(session), 1.0, say=said.append)
    assert end.coils_off_confirmed is False and end.report["coils_off_confirmed"] is False
    assert end.exit_status == 143
    assert "COILS MAY STILL BE ON" in said[-1] and "1 failed off attempt(s)" in said[-1]
    assert "Input/output error" in said[-1]
    assert not any(s.startswith("coils off") for s in said)


def test_realtime_scheduling_refused_is_said_once(monkeypatch):
    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    desc, restore = R.request_realtime_scheduling()
    assert desc.startswith("unavailable: SCHED_FIFO refused (Operation not permitted")
    restore()
    session = Session()
    said = []
    monkeypatch.setattr(R, "run_closed_loop", lambda loop, d, realtime_rate=0.0: {"t": np.zeros(2)})
    end = R.run_realtime(_loop(session), 1.0, say=said.append)
    assert [s for s in said if "real-time scheduling" in s] == [f"real-time scheduling {desc}"]
    assert end.report["realtime_scheduling"] == desc


def test_realtime_scheduling_granted_is_restored(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, pol, param: calls.append((pol, param.sched_priority)))
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_OTHER)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(0))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    aff = []
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cpus: aff.append(set(cpus)))
    desc, restore = R.request_realtime_scheduling(50)
    assert desc == "SCHED_FIFO priority 50, control thread on CPU 1"
    restore()
    assert calls == [(os.SCHED_FIFO, 50), (os.SCHED_OTHER, 0)] and aff == [{1}, {0, 1}]


def test_overruns_above_the_threshold_warn(monkeypatch, no_rt):
    monkeypatch.setattr(R, "run_closed_loop", lambda loop, d, realtime_rate=0.0: {"t": np.zeros(2)})
    said = []
    end = R.run_realtime(_loop(Session(ticks=101, overruns=5)), 1.0, say=said.append)
    assert "overrun_warning" not in end.report and end.report["overrun_fraction"] == pytest.approx(0.05)
    end = R.run_realtime(_loop(Session(ticks=101, overruns=6)), 1.0, say=said.append)
    assert end.report["overrun_warning"] == "6 of 100 control periods overran (> 5 %); worst period 31.0 ms"
    assert sum("overran" in s for s in said) == 1


def test_first_tick_waits_for_a_fresh_frame():
    import time

    from magman_drake.hardware.block import HardwareSession, Measurement, RealtimeMonitor

    class Camera:
        error = None

        def __init__(self):
            self.calls = 0

        def latest(self):
            self.calls += 1
            age = 0.3 if self.calls < 5 else 0.001  # old frames while the emulator warms up, then fresh
            return Measurement(np.zeros((1, 2)), np.ones(1, bool), False, time.monotonic() - age, 0.0, self.calls)

        def stop(self):
            pass

    drv = CoilDriver(FakePort(), MagmanCodec(ModuleMap(8, 8)), 0.44, watchdog_timeout_s=0)
    session = HardwareSession(drv, Camera(), RealtimeMonitor(0.01))
    session.max_frame_age_s = 0.25
    age = session.wait_fresh_frame(2.0)
    assert age < 0.125 and session.camera.calls == 5
    session.camera.calls = -10**9  # never fresh: gives up at the timeout with the old age
    t0 = time.monotonic()
    assert session.wait_fresh_frame(0.05) == pytest.approx(0.3, abs=0.05) and time.monotonic() - t0 < 0.5
    assert session.close() is True


def test_run_in_chunks_asks_between_chunks_and_stops_where_told():
    from magman_drake.config import load_system_config
    from magman_drake.model.platform import Platform
    from magman_drake.trajectory import minimum_jerk

    config = load_system_config("systems/simulation.yaml")
    platform = Platform(config.platform)
    traj = minimum_jerk(platform, [[0.05, 0, 0.1, 0]], [[0.1, 0, 0.1, 0]], 0.5)
    loop = D.build_closed_loop(config, platform, traj)
    asked = []

    def between(context):
        asked.append(context.get_time())
        return "Stop pressed" if context.get_time() >= 0.2 - 1e-9 else None

    log, reason = R.run_in_chunks(loop, 1.0, between, chunk_s=0.05, realtime_rate=0.0)
    assert reason == "Stop pressed" and loop.last_log is log
    np.testing.assert_allclose(asked, [0.05, 0.1, 0.15, 0.2])
    assert log["t"][-1] == pytest.approx(0.2) and log["x"][-1, 0, 0] > 0.05  # the ball moved on its plan
    log, reason = R.run_in_chunks(D.build_closed_loop(config, platform, traj), 0.12, lambda c: None, chunk_s=0.05,
                                  realtime_rate=0.0)
    assert reason == "" and log["t"][-1] == pytest.approx(0.12)


def test_a_stop_between_chunks_ends_the_run_as_every_run_ends(monkeypatch, no_rt):
    session = Session()
    session.driver.send(np.full(64, 0.1))
    said = []

    def chunks(loop, duration, between, chunk_s):
        assert between("context") is None and chunk_s == 0.05
        loop.last_log = {"t": np.arange(5) * 0.01}
        return loop.last_log, "page closed"

    monkeypatch.setattr(R, "run_in_chunks", chunks)
    end = R.run_realtime(_loop(session), 10.0, say=said.append, between_chunks=lambda c: None)
    assert end.stopped_by == "page closed" and end.report["stopped_by"] == "page closed"
    assert end.fault == "" and end.exit_status == 0 and end.error is None and end.log["t"].shape == (5,)
    assert end.coils_off_confirmed is True and _is_off(session.port.writes[-1]) and session.closes == 1
    assert said[-2:] == ["run ended: page closed", "coils off: off packet written to /dev/fake"]


def test_thread_priorities_order_and_the_camera_thread_is_not_pinned(monkeypatch):
    from magman_drake.hardware import scheduling as S

    assert S.EMULATOR_PRIORITY > S.CONTROL_PRIORITY > S.CAMERA_PRIORITY  # the device, the loop, the vision
    calls, aff = [], []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, pol, param: calls.append((pol, param.sched_priority)))
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_OTHER)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(0))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cpus: aff.append(set(cpus)))
    desc, _ = S.request_realtime_scheduling(S.CAMERA_PRIORITY, cpu=None, role="camera thread")
    assert desc == f"SCHED_FIFO priority {S.CAMERA_PRIORITY}" and aff == []
    desc, _ = S.request_realtime_scheduling(S.EMULATOR_PRIORITY, cpu="first", role="emulator")
    assert desc == f"SCHED_FIFO priority {S.EMULATOR_PRIORITY}, emulator on CPU 0" and aff == [{0}]
    monkeypatch.setenv("MAGMAN_REALTIME_SCHED", "0")
    assert S.request_realtime_scheduling()[0] == "off (MAGMAN_REALTIME_SCHED=0)"
    assert [c[1] for c in calls] == [S.CAMERA_PRIORITY, S.EMULATOR_PRIORITY]
