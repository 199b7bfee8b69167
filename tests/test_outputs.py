"""Output paths: the path given is the path written, bad paths are one
line before any work, every file is written atomically through magman_drake.atomic."""

import base64
import errno
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

import magman_drake.atomic as atomic
from magman_drake.cli import main

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def in_repo(monkeypatch):
    monkeypatch.chdir(ROOT)


@pytest.fixture
def no_planning(monkeypatch):
    import magman_drake.planning.planner as planner

    def fail(*a, **k):  # pragma: no cover - reaching it is the failure
        raise AssertionError("the planner ran before the output paths were checked")

    monkeypatch.setattr(planner, "plan", fail)


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("magman: error: "), err
    return err[0]


def test_plan_writes_exactly_out_and_an_html_page_of_the_scene(tmp_path, in_repo, capsys):
    out, html = tmp_path / "x.npz", tmp_path / "page.html"
    assert main(["plan", "scenarios/simple.yaml", "--out", str(out), "--html", str(html)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["page.html", "x.npz"]  # no x.npz.npz, no temp files
    with np.load(out) as data:
        assert data["x"].shape[1] == 1 and "report" in data.files
    text = html.read_text()
    assert text.lstrip().startswith("<!DOCTYPE html>")
    blobs = b"".join(base64.b64decode(b) for b in re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)",
                                                             text))
    # the scene: plate, all 64 coils, the ball and its planned path
    from magman_drake.visualization import ball_path

    assert b"/magman/plate" in blobs and b"/magman/reference/0" in blobs and ball_path(0).encode() in blobs
    assert len(set(re.findall(rb"/magman/coils/\d+", blobs))) == 64
    assert f"wrote {html}" in capsys.readouterr().err


@pytest.mark.parametrize("argv, expect", [
    (["plan", "scenarios/simple.yaml", "--out", "{tmp}/notes.txt"], "{tmp}/notes.txt: --out: must end in .npz"),
    (["plan", "scenarios/simple.yaml", "--out", "{tmp}/adir"], "{tmp}/adir: --out: is a directory"),
    (["plan", "scenarios/simple.yaml", "--out", "{tmp}/p.npz", "--plots", "{tmp}/afile.png"],
     "{tmp}/afile.png: --plots: exists and is not a directory"),
    (["plan", "scenarios/simple.yaml", "--out", "{tmp}/afile.png/p.npz"], "is not a directory"),
    (["sim", "scenarios/simple.yaml", "--metrics", "{tmp}/adir"], "{tmp}/adir: --metrics: is a directory"),
    (["sim", "scenarios/simple.yaml", "--plots", "{tmp}/afile.png"], "{tmp}/afile.png: --plots: exists and is not"),
    (["sim", "scenarios/simple.yaml", "--log", "{tmp}/log.json"], "{tmp}/log.json: --log: must end in .npz"),
    (["sim", "scenarios/simple.yaml", "--log", "{tmp}/same.npz", "--metrics", "{tmp}/m.json"], None),
    (["run", "scenarios/simple.yaml", "--system", "systems/emulated.yaml", "--report", "{tmp}/adir"],
     "{tmp}/adir: --report: is a directory"),
    (["play", "scenarios/xylophone_mary.yaml", "--wav", "{tmp}/song.mp3"], "{tmp}/song.mp3: --wav: must end in .wav"),
])
def test_bad_output_path_is_one_line_before_any_work(tmp_path, in_repo, no_planning, capsys, argv, expect):
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile.png").write_bytes(b"png")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if expect is None:  # a good set of paths gets past the check (to the planner, which must not run here)
        with pytest.raises(AssertionError, match="planner ran"):
            main(argv)
        return
    assert main(argv) == 2
    assert expect.replace("{tmp}", str(tmp_path)) in _one_error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile.png"]  # nothing written


def test_bad_output_message_text(tmp_path, in_repo, no_planning, capsys):
    assert main(["plan", "scenarios/simple.yaml", "--out", str(tmp_path / "notes.txt")]) == 2
    assert _one_error(capsys) == f"magman: error: {tmp_path}/notes.txt: --out: must end in .npz"
    (tmp_path / "d").mkdir()
    assert main(["plan", "scenarios/simple.yaml", "--out", str(tmp_path / "d")]) == 2
    assert _one_error(capsys) == f"magman: error: {tmp_path}/d: --out: is a directory; give a file name ending in .npz"
    assert main(["sim", "scenarios/simple.yaml", "--log", str(tmp_path / "a.npz"),
                 "--plots", str(tmp_path / "d"), "--metrics", str(tmp_path / "d")]) == 2
    assert _one_error(capsys) == (f"magman: error: {tmp_path}/d: --metrics: is a directory; "
                                  "give a file name ending in .json")


# ---------------------------------------------------------------------------
# atomic writes under injected errors


def _traj():
    from magman_drake.trajectory import Trajectory

    t = np.linspace(0, 1, 5)
    return Trajectory(t=t, x=np.zeros((5, 1, 4)) + 0.05, u=np.zeros((4, 1, 2)), report={"status": "ok"})


def test_failed_npz_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "plan.npz"
    _traj().save(str(path))
    old = path.read_bytes()
    real_savez = np.savez

    def savez_disk_full(file, **arrays):  # half a file, then the disk is full
        real_savez(file, **arrays)
        with open(file, "r+b") as fh:
            fh.truncate(100)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", savez_disk_full)
    with pytest.raises(OSError, match="No space"):
        _traj().save(str(path))
    assert path.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.npz"]  # the temporary file is gone
    with pytest.raises(OSError):
        _traj().save(str(tmp_path / "new.npz"))
    assert not (tmp_path / "new.npz").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["plan.npz"]


@pytest.mark.parametrize("fail_at", ["fsync", "replace"])
def test_failed_json_and_text_writes_leave_old_content_or_nothing(tmp_path, monkeypatch, fail_at):
    report = tmp_path / "report.json"
    atomic.write_json(report, {"fault": ""})
    old = report.read_text()

    def boom(*a, **k):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(atomic.os, fail_at, boom)
    with pytest.raises(OSError):
        atomic.write_json(report, {"fault": "signal SIGTERM", "pad": "x" * 100000})
    with pytest.raises(OSError):
        atomic.write_text(tmp_path / "new.md", "text")
    monkeypatch.undo()
    assert report.read_text() == old and json.loads(old) == {"fault": ""}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_failed_plot_and_wav_writes_leave_nothing(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.figure

    from magman_drake.analysis.plots import save_plot
    from magman_drake.demos.xylophone import write_wav

    real = matplotlib.figure.Figure.savefig

    def savefig_then_fail(self, fname, **kw):
        real(self, fname, **kw)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig_then_fail)
    import matplotlib.pyplot as plt

    with pytest.raises(OSError):
        save_plot(plt.figure(), str(tmp_path / "p.png"))
    monkeypatch.undo()
    import wave

    def writeframes_fail(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    (tmp_path / "song.wav").write_bytes(b"old")
    monkeypatch.setattr(wave.Wave_write, "writeframes", writeframes_fail)
    with pytest.raises(OSError):
        write_wav(str(tmp_path / "song.wav"), np.zeros(100))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["song.wav"]
    assert (tmp_path / "song.wav").read_bytes() == b"old"


def test_every_file_of_a_sim_goes_through_the_atomic_helper(tmp_path, in_repo, monkeypatch):
    replaced = []
    real = os.replace

    def spy(src, dst):
        replaced.append(os.path.abspath(dst))
        return real(src, dst)

    monkeypatch.setattr(atomic.os, "replace", spy)
    plots = tmp_path / "plots"
    rc = main(["sim", "scenarios/simple.yaml", "--reference", "straight", "--log", str(tmp_path / "log.npz"),
               "--metrics", str(tmp_path / "m.json"), "--plots", str(plots), "--html", str(tmp_path / "r.html")])
    assert rc == 0
    written = sorted(str(p) for p in tmp_path.rglob("*") if p.is_file())
    assert len(written) >= 6 and sorted(set(replaced)) == written  # every file written, each by the helper
    assert atomic.os.stat(tmp_path / "m.json").st_mode & 0o777 == 0o666 & ~atomic._UMASK  # as open() would


def test_check_output_accepts_new_paths_and_refuses_unwritable(tmp_path):
    atomic.check_output(str(tmp_path / "new" / "deeper" / "x.npz"), "--out", suffixes=(".npz",))
    atomic.check_output(str(tmp_path / "newdir"), "--plots", directory=True)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores the mode
            pytest.skip("running as a user who can write anywhere")
        with pytest.raises(atomic.OutputError, match="is not writable"):
            atomic.check_output(str(ro / "x.npz"), "--out", suffixes=(".npz",))
    finally:
        ro.chmod(0o700)


def test_an_output_never_overwrites_an_input(tmp_path, in_repo, no_planning, capsys):
    plan = tmp_path / "plan.npz"
    _traj().save(str(plan))
    old = plan.read_bytes()
    assert main(["sim", "scenarios/simple.yaml", "--trajectory", str(plan), "--log", str(plan)]) == 2
    assert _one_error(capsys) == f"magman: error: {plan}: --log: is also the trajectory input; refusing to overwrite it"
    assert plan.read_bytes() == old
