"""Real signals to the real `magman run` against the emulated platform.

Each test starts the command as a user would, waits until the real-time loop runs, sends
a signal (to the process like `kill PID`, or to its process group like a closing terminal
or Ctrl+C), and checks: the exit status, the report's ``fault`` and ``coils_off_confirmed``,
the last packet the emulated coils received (the emulator's ``record_file``), the stderr
messages, and that the emulator child, the resource tracker and the shared memory they
mapped are gone.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent


def _command():
    exe = Path(sys.executable).parent / "magman"
    return [str(exe)] if exe.exists() else ([shutil.which("magman")] if shutil.which("magman")
                                            else [sys.executable, "-m", "magman_drake.cli"])


def _system(tmp_path) -> Path:
    """systems/emulated.yaml with the emulator recording its last packet, and a frame-age
    limit that a loaded test machine does not trip (the signal is what is under test)."""
    cfg = yaml.safe_load((ROOT / "systems" / "emulated.yaml").read_text())
    cfg["hardware"]["emulator"]["record_file"] = str(tmp_path / "last_packet.json")
    cfg["hardware"]["camera"]["max_frame_age_s"] = 2.0
    cfg["hardware"]["vision"]["max_missed_frames"] = 100
    path = tmp_path / "emulated.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        out += [int(x) for x in task.read_text().split()]
    return out


def _shm_mapped(pids) -> set[str]:
    """/dev/shm files (shared memory, named semaphores) mapped by these processes and still linked."""
    names = set()
    for pid in pids:
        try:
            lines = Path(f"/proc/{pid}/maps").read_text().splitlines()
        except OSError:
            continue
        for line in lines:
            if "/dev/shm/" in line and not line.endswith("(deleted)"):
                names.add(line[line.index("/dev/shm/"):].strip())
    return names


def _alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting for init to reap it)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def _start(tmp_path, args=None, started="running ", settle_s=1.5):
    report = tmp_path / "report.json"
    err = open(tmp_path / "stderr.txt", "w+")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    args = args or ["run", "scenarios/simple.yaml", "--duration", "20"]
    cmd = _command() + args + ["--system", str(_system(tmp_path)), "--report", str(report)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err,
                            start_new_session=True)  # its own process group, as a shell job
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        text = (tmp_path / "stderr.txt").read_text()
        if "\n" + started in "\n" + text:
            break
        if proc.poll() is not None:
            pytest.fail(f"magman run ended before the loop started:\n{text}")
        time.sleep(0.1)
    else:
        proc.kill()
        pytest.fail("magman did not start its loop within 240 s")
    time.sleep(settle_s)  # well inside the loop: set packets are flowing
    assert proc.poll() is None, (tmp_path / "stderr.txt").read_text()
    kids = _children(proc.pid)
    shm = _shm_mapped([proc.pid] + kids)
    return proc, report, kids, shm


def _finish(proc, tmp_path, kids, shm):
    try:
        rc = proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("magman run did not end within 60 s of the signal")
    stderr = (tmp_path / "stderr.txt").read_text()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and (any(_alive(k) for k in kids) or any(os.path.exists(f) for f in shm)):
        time.sleep(0.1)
    assert not [k for k in kids if _alive(k)], f"children left running: {kids}"
    assert not [f for f in shm if os.path.exists(f)], f"shared memory left: {shm}"
    return rc, stderr


@pytest.mark.parametrize("sig, group", [(signal.SIGTERM, False), (signal.SIGTERM, True),
                                        (signal.SIGHUP, True), (signal.SIGINT, True)],
                         ids=["SIGTERM-pid", "SIGTERM-group", "SIGHUP-group", "SIGINT-group"])
def test_signal_switches_coils_off_writes_report_and_leaves_nothing(tmp_path, sig, group):
    proc, report_path, kids, shm = _start(tmp_path)
    assert len(kids) >= 1 and any("psm_" in f for f in shm)  # the emulator child and its frame ring
    t_signal = time.monotonic()  # system-wide clock, as the emulator's packet times
    if group:
        os.killpg(proc.pid, sig)  # a closing terminal / Ctrl+C / a service manager's stop reach everyone
    else:
        os.kill(proc.pid, sig)
    rc, stderr = _finish(proc, tmp_path, kids, shm)
    name = signal.Signals(sig).name
    assert rc == 128 + sig, stderr
    assert "Traceback" not in stderr
    report = json.loads(report_path.read_text())
    assert report["fault"] == f"signal {name}"
    assert report["coils_off_confirmed"] is True
    assert report["exit_status"] == 128 + sig
    assert report["off_packets_failed"] == 0 and report["ticks"] > 50  # it ran, then was stopped
    assert report["logged_s"] < report["duration_s"] - 5
    assert not os.path.exists(f"/dev/shm/{report['emulator_shm']}") and not _alive(report["emulator_pid"])
    # the coils were told "off" last, after set packets; stderr says so only after it happened
    rec = json.loads((tmp_path / "last_packet.json").read_text())
    assert rec["pid"] == report["emulator_pid"]
    t_off = rec["last_packet"].pop("t_s")
    assert rec["last_packet"] == {"address": 255, "command": 0, "kind": "off", "currents_a": [0.0] * 4}
    assert 0.0 < t_off - t_signal < 2.0  # the coils were told off within 2 s of the signal (a loaded machine)
    assert rec["currents_max_abs_a"] == 0.0 and rec["max_abs_current_a"] > 0.0
    assert rec["packets"] > 16 * 50
    assert stderr.index(f"run ended: signal {name}") < stderr.index("coils off: off packet written")
    assert stderr.rstrip().endswith(f"magman: interrupted by {name}")


def test_killed_emulator_reports_failed_off_attempts(tmp_path):
    proc, report_path, kids, shm = _start(tmp_path)
    report_pid = None
    text = (tmp_path / "stderr.txt").read_text()
    report_pid = int(text.split("(emulator pid ")[1].split(")")[0])
    assert report_pid in kids
    os.kill(report_pid, signal.SIGKILL)  # the platform vanishes mid-run (unplugged, crashed)
    rc, stderr = _finish(proc, tmp_path, kids, shm)
    assert rc == 3, stderr
    assert "Traceback" not in stderr
    report = json.loads(report_path.read_text())
    assert report["coils_off_confirmed"] is False
    assert report["off_packets_failed"] >= 2  # the trip at the write error and the one at close
    assert report["fault"] and report["exit_status"] == 3
    assert report["emulator_exit_code"] == -signal.SIGKILL
    assert any("write failed" in w for w in report["write_errors"]) or "emulator" in report["fault"]
    assert "COILS MAY STILL BE ON" in stderr and "failed off attempt" in stderr
    assert stderr.index("run ended: ") < stderr.index("COILS MAY STILL BE ON")
    assert "coils off: off packet written" not in stderr


def test_sigterm_ends_a_real_time_play_the_same_way(tmp_path):
    proc, report_path, kids, shm = _start(tmp_path, ["play", "scenarios/xylophone_mary.yaml",
                                                     "--wav", str(tmp_path / "song.wav")],
                                          started="playing ", settle_s=2.0)
    os.kill(proc.pid, signal.SIGTERM)
    rc, stderr = _finish(proc, tmp_path, kids, shm)
    assert rc == 143 and "Traceback" not in stderr
    report = json.loads(report_path.read_text())
    assert report["fault"] == "signal SIGTERM" and report["realtime"]["fault"] == "signal SIGTERM"
    assert report["coils_off_confirmed"] is True and report["exit_status"] == 143
    assert report["realtime"]["ticks"] > 50 and len(report["notes"]) == 7
    rec = json.loads((tmp_path / "last_packet.json").read_text())
    assert rec["last_packet"]["kind"] == "off" and rec["packets"] > 16 * 50
    assert (tmp_path / "song.wav").stat().st_size > 44  # the outputs were still written
    assert stderr.index("run ended: signal SIGTERM") < stderr.index("coils off: off packet written")
    assert stderr.rstrip().endswith("magman: interrupted by SIGTERM")


def test_a_run_that_ends_normally_reports_no_fault_and_the_coils_off(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    report = tmp_path / "report.json"
    r = subprocess.run(_command() + ["run", "scenarios/simple.yaml", "--system", str(_system(tmp_path)),
                                     "--report", str(report)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stderr
    rep = json.loads(report.read_text())
    assert rep["fault"] == "" and rep["coils_off_confirmed"] is True and rep["exit_status"] == 0
    assert rep["ticks"] >= 140 and "overruns" in rep and rep["loop_period_max_s"] >= 0.01
    assert rep["realtime_scheduling"]  # what the OS granted, or why not
    rec = json.loads((tmp_path / "last_packet.json").read_text())
    assert rec["last_packet"]["kind"] == "off" and rec["currents_max_abs_a"] == 0.0
    assert "coils off: off packet written" in r.stderr and "run ended" not in r.stderr


def test_more_signals_during_the_clean_up_do_not_cut_it_short(tmp_path):
    proc, report_path, kids, shm = _start(tmp_path)
    os.kill(proc.pid, signal.SIGTERM)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):  # an impatient user or service manager
        time.sleep(0.02)
        try:
            os.kill(proc.pid, sig)
        except ProcessLookupError:
            break
    rc, stderr = _finish(proc, tmp_path, kids, shm)
    assert rc == 143 and "Traceback" not in stderr
    report = json.loads(report_path.read_text())
    assert report["fault"] == "signal SIGTERM" and report["coils_off_confirmed"] is True
    rec = json.loads((tmp_path / "last_packet.json").read_text())
    assert rec["last_packet"]["kind"] == "off"
    assert "received again" in stderr or "finishing the clean-up" in stderr
