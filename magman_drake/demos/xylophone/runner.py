"""``magman play``: plan a song and play it, simulated or in real time, then its outputs.

On ``simulation`` systems the strikes come from the simulated ball-bar contact (XylophoneBars).
On ``emulated`` and ``hardware`` systems the same plan runs in real time (``magman run``'s
settings; the session closes, coils off, on every exit path): the emulator's balls bounce off the
bars with the instrument's restitution, and the strikes are detected from what the real platform
has, the logged camera positions (:mod:`.detection`).  :func:`run_loop` is the one place that
builds and runs the closed loop.
"""

import contextlib
import json
import os
import sys
from dataclasses import dataclass, field

import numpy as np

from magman_drake.analysis import plots
from magman_drake.atomic import write_text
from magman_drake.config import apply_platform_overrides, load_system_config, resolve_system_path
from magman_drake.controller import make_controller
from magman_drake.demos.xylophone.audio import render_strikes_wav
from magman_drake.demos.xylophone.detection import (DETECT_FIT_SAMPLES, DETECT_TOLERANCE_M, detect_strikes,
                                                   strikes_from_log)
from magman_drake.demos.xylophone.errors import XylophoneError
from magman_drake.demos.xylophone.instrument import SECTIONS, load_song_scenario
from magman_drake.demos.xylophone.plots import plot_timing
from magman_drake.demos.xylophone.report import add_truth, format_table, song_report
from magman_drake.demos.xylophone.strikes import plan_song
from magman_drake.diagram import assemble_closed_loop, run_closed_loop
from magman_drake.interrupts import GUARD
from magman_drake.model.bars import Strike, XylophoneBars, draw_bars, light_strikes
from magman_drake.model.contacts import Contacts
from magman_drake.model.platform import Platform
from magman_drake.realtime import collect_before_opening, open_realtime_loop, run_realtime
from magman_drake.scenario import load_scenario
from magman_drake.station import make_station
from magman_drake.trajectory import jsonable
from magman_drake.visualization import draw_scene, make_meshcat

REALTIME_KINDS = ("emulated", "hardware")
DEFAULT_SYSTEM = "systems/simulation.yaml"


@dataclass
class DetectedStrikes:
    """Strikes of a real-time run (the counterpart of XylophoneBars.strikes): ``strikes`` detected
    from the log (:func:`strikes_from_log`); ``truth``: the emulator's own bounces (emulated only),
    in the loop's time [s]."""

    strikes: list
    truth: list = field(default_factory=list)


@dataclass
class LoopRun:
    """What :func:`run_loop` produced: the closed loop, its log, the simulated contact (XylophoneBars,
    simulation only) and how a real-time run ended (realtime.RealtimeEnd, real time only)."""

    loop: object
    log: dict | None
    bars: object = None
    end: object = None


def run_loop(config, system_path: str, platform, plan, inst, num_balls: int, duration_s: float, meshcat, say,
             after_run: contextlib.ExitStack) -> LoopRun:
    """Build the closed loop tracking ``plan`` on the system ``config`` and run it for ``duration_s`` [s]:
    simulated with the bars' contact forces, or in real time (the emulated balls bounce off the bars).
    Signals are deferred on ``after_run`` as soon as a real-time run has ended (its report must be
    written).  Every call of the xylophone into diagram and realtime is here."""
    if config.kind == "simulation":
        bars = XylophoneBars(platform, inst.bars, num_balls, inst.restitution,
                             stiffness_n_per_m=inst.stiffness_n_per_m, meshcat=meshcat)
        contacts = bars.contacts(walls=bool(config.plant.walls))
        controller = make_controller(config, platform, plan.trajectory)
        station = make_station(config, platform, plan.trajectory.x[0], contacts=contacts, config_path=system_path)
        loop = assemble_closed_loop(config, platform, plan.trajectory, station, controller, meshcat=meshcat,
                                    monitors=[bars])
        say(f"simulating {duration_s:.2f} s")
        return LoopRun(loop, run_closed_loop(loop, duration_s), bars=bars)
    say(f"opening {system_path} ({config.kind})")
    collect_before_opening()
    contacts = Contacts(walls=bool(config.plant.walls), bars=inst.bars,
                        bar_restitution=1.0 if inst.restitution is None else float(inst.restitution))
    loop = open_realtime_loop(config, platform, plan.trajectory, meshcat=meshcat, contacts=contacts,
                              config_path=system_path)
    say(f"playing {duration_s:.2f} s in real time on {system_path}")
    end = run_realtime(loop, duration_s, say=say)  # coils off (and said) on every ending
    after_run.enter_context(GUARD.deferred())
    return LoopRun(loop, end.log, end=end)


def sample_ages(session, t, lead: float):
    """(S,) age [s] at each log sample time t [s] of the frame behind that sample, from
    ``session.frame_ages`` ((loop time [s], frame age [s]) per measurement update of the
    hardware block); None if the session keeps none.

    The hardware block measures ``lead`` [s] = ``session.measure_lead_s`` before each tick,
    so the sample logged at t holds the measurement made at t - lead: its frame is that
    update's age plus ``lead`` old."""
    ages = getattr(session, "frame_ages", None)
    if not ages:
        return None
    a = np.asarray(ages, float).reshape(-1, 2)
    return lead + np.interp(np.asarray(t, float) - lead, a[:, 0], a[:, 1])


def truth_strikes(emulator, command_offset_s: float, clock_offset_s: float = float("nan")) -> list[Strike]:
    """The emulator's recorded bounces on the loop's clock: loop time = time.monotonic -
    ``clock_offset_s`` (HardwareSession.loop_clock_offset_s) when given, else from its first set
    packet, taken as acting at loop time ``command_offset_s`` [s] (the hardware block's first
    command; that packet is decoded 1-2 ms later); ``[]`` without an emulator."""
    if emulator is None:
        return []
    try:
        events, t0 = emulator.bar_strikes, emulator.t_first_set
    except Exception:
        return []
    if clock_offset_s == clock_offset_s:
        shift = -float(clock_offset_s)
    elif t0 is None:
        return []
    else:
        shift = command_offset_s - t0
    return [Strike(float(t + shift), int(k), int(j), float(v), np.full(2, np.nan)) for t, k, j, v in events]


def camera_strikes(session, inst, platform):
    """Strikes detected in every camera frame the session's vision measured, at the frames'
    capture times on the loop's clock (HardwareSession.camera_history), or None if it kept none."""
    frames = session.camera_history() if hasattr(session, "camera_history") else None
    if frames is None:
        return None
    return detect_strikes(frames[0], frames[1], inst.bars, platform.ball_radius)


def play(scenario_path: str, system_path: str = DEFAULT_SYSTEM, *, html: str | None = None,
         meshcat=None, progress=None, use_planner: bool = True):
    """Plan a song and play it: simulated (kind ``simulation``; strikes from the simulated contact,
    XylophoneBars) or in real time (kind ``emulated`` / ``hardware``; strikes detected from the
    logged camera positions, :func:`strikes_from_log`).

    Returns (report dict, SongPlan, strikes holder (``.strikes``: XylophoneBars or DetectedStrikes),
    log, loop).  Real-time runs add ``report["realtime"]`` (the session's report: overruns,
    latency, ...) and ``report["detection"]``; emulated runs also the emulator's true onsets.
    """
    say = progress or (lambda s: None)
    scenario, config, system_path, platform, inst, plan = _plan(scenario_path, system_path, say, use_planner)
    meshcat = _draw(meshcat, html, platform, inst, plan)
    duration = plan.trajectory.duration + inst.tail_s
    after_run = contextlib.ExitStack()
    try:
        run = run_loop(config, system_path, platform, plan, inst, scenario.num_balls, duration, meshcat, say,
                       after_run)
        if run.end is None:
            bars, report = run.bars, song_report(plan, run.bars.strikes, inst)
        else:
            bars, report = _realtime_report(run, config, platform, plan, inst, meshcat)
        report["planning"] = plan.report
        report["simulated_s"] = duration
        report["system_kind"] = config.kind
        log = run.log
        report["wall_time_s"] = float(log["wall_time_s"]) if log is not None and "wall_time_s" in log else float("nan")
        if run.loop.visualizer is not None:
            run.loop.visualizer.finish(html)
        return report, plan, bars, log, run.loop
    finally:
        after_run.close()


def _plan(scenario_path: str, system_path: str, say, use_planner: bool):
    """Load the scenario and the system config, plan the song: (scenario, config, system path,
    platform, instrument, SongPlan)."""
    scenario = load_scenario(scenario_path, extra_keys=SECTIONS)
    system_path = resolve_system_path(system_path)
    config = load_system_config(system_path)
    if config.kind != "simulation" and config.kind not in REALTIME_KINDS:
        raise XylophoneError(f"{system_path}: kind is {config.kind!r}; `magman play` needs kind simulation, "
                             f"emulated or hardware")
    platform = Platform(apply_platform_overrides(config.platform, scenario.platform_overrides))
    _, inst, song = load_song_scenario(scenario_path, platform)
    try:  # plan_song says "planning ..." once the notes are given to the balls (a song that cannot be played first)
        plan = plan_song(scenario, inst, song, platform, config.control_period_s, progress=say,
                         use_planner=use_planner)
    except XylophoneError as e:
        raise XylophoneError(located(str(e), scenario, song)) from None
    return scenario, config, system_path, platform, inst, plan


def located(message: str, scenario, song) -> str:
    """A song-planning error as ``FILE: FIELD: message``: the file of the scenario's chain that holds
    the song (or the xylophone), the field the message is about (a note: ``song.notes`` or
    ``song.midi``; lanes and bars: ``xylophone.bars``; else ``song``).  A message that already
    names an existing file is kept."""
    head = message.split(": ", 1)[0]
    if head == scenario.path or os.path.isfile(head):
        return message
    if message.startswith("note "):
        name = "song.notes" if song.source == "notes" else "song.midi"
    elif "lane" in message or "bars" in message.split(":", 1)[0]:
        name = "xylophone.bars"
    else:
        name = "song"
    return f"{scenario.file_of(name)}: {name}: {message}"


def _draw(meshcat, html, platform, inst, plan):
    """The plate, the plan and the bars in Meshcat (one is made for ``html``); returns the Meshcat or None."""
    if html and meshcat is None:
        meshcat = make_meshcat()
    if meshcat is not None:
        draw_scene(meshcat, platform, [], plan.trajectory)
        draw_bars(meshcat, inst.bars)
    return meshcat


def _realtime_report(run: LoopRun, config, platform, plan, inst, meshcat):
    """(DetectedStrikes, report) of a real-time run: strikes detected from the logged camera
    positions, the session's report, and on the emulator its true strikes beside them."""
    end = run.end
    if end.unexpected:
        raise end.error
    session = run.loop.hardware_session
    rt = dict(end.report)
    # a sample at t holds the measurement of t - lead (see sample_ages); the monitor's
    # latency runs from that frame's capture to the command at t + offset
    offset = min(5e-4, config.control_period_s / 4)
    lead = float(getattr(session, "measure_lead_s", 0.0))
    lat = rt.get("latency_mean_s", float("nan"))
    delay = max(0.0, float(lat) - offset) if lat == lat else lead
    source = "camera frames"
    try:
        detected, ages = camera_strikes(session, inst, platform), None
        if detected is None:  # no frame history: the log's samples, with their frames' ages
            source = "measured"
            ages = sample_ages(session, run.log["t"], lead)
            kw = {"sample_delay_s": ages} if ages is not None else {"delay_s": delay}
            detected = strikes_from_log(run.log, inst, platform, **kw)
    except Exception:
        if not end.fault:
            raise
        detected, ages = [], None  # a run cut short: what it played is not worth a traceback
    try:
        clock = session.loop_clock_offset_s() if hasattr(session, "loop_clock_offset_s") else float("nan")
        truth = truth_strikes(getattr(session, "emulator", None), offset, clock)
    except Exception:
        if not end.fault:
            raise
        truth = []
    bars = DetectedStrikes(detected, truth)
    report = song_report(plan, bars.strikes, inst)
    report["realtime"] = rt
    report["fault"] = end.fault
    report["coils_off_confirmed"] = end.coils_off_confirmed
    report["exit_status"] = end.exit_status
    report["detection"] = {"source": source, "camera_delay_s": 0.0 if source == "camera frames" else
                           delay if ages is None else "per sample",
                           "tolerance_m": DETECT_TOLERANCE_M, "fit_samples": DETECT_FIT_SAMPLES}
    if config.kind == "emulated":
        add_truth(report, plan, bars.truth)
    if meshcat is not None:
        light_strikes(meshcat, bars.strikes)
    return bars, report


def play_command(args) -> int:
    """``magman play SCENARIO [--html FILE] [--wav FILE] [--report FILE.json] [--system ...] [--plots DIR]``.

    Returns 0 if every note was played, 1 otherwise (a real-time run ended by a fault or a signal:
    its exit status).  User errors raise XylophoneError (or ScenarioError / ConfigError), one line.
    """
    def say(msg):
        print(msg, file=sys.stderr, flush=True)


    system = getattr(args, "system", None) or DEFAULT_SYSTEM
    report, plan, bars, log, loop = play(args.scenario, system, html=getattr(args, "html", None), progress=say)
    with GUARD.deferred():  # after a real-time run: a signal must not cut the outputs short
        status = _play_outputs(args, report, bars, log, loop, say)
    if report.get("exit_status"):
        say(f"magman: {'interrupted by ' if report['exit_status'] >= 128 else 'error: run ended by a fault: '}"
            f"{report['fault'].removeprefix('signal ') if report['exit_status'] >= 128 else report['fault']}")
        return int(report["exit_status"])
    return status


def _play_outputs(args, report, bars, log, loop, say) -> int:
    """The table on stderr and the requested outputs (WAV, HTML, report JSON, plots); 0 if every note
    was played, else 1."""
    say(format_table(report))
    rt = report.get("realtime")
    if rt:
        ms = {k: 1e3 * float(rt.get(k, float("nan"))) for k in ("loop_period_max_s", "latency_mean_s", "latency_max_s")}
        say(f"real time: {rt.get('overruns')} overrun(s) in {rt.get('ticks')} ticks, period max "
            f"{ms['loop_period_max_s']:.1f} ms, latency mean {ms['latency_mean_s']:.1f} ms / max "
            f"{ms['latency_max_s']:.1f} ms" + (f", fault: {rt['fault']}" if rt.get("fault") else ""))
    if getattr(args, "wav", None):
        _, inst, _ = load_song_scenario(args.scenario, loop.platform)
        render_strikes_wav(args.wav, bars.strikes, inst, report["simulated_s"])
        say(f"wrote {args.wav}")
    if getattr(args, "html", None):
        say(f"wrote HTML replay {args.html}")
    if getattr(args, "report", None):
        write_text(args.report, json.dumps(jsonable(report), indent=2))
        say(f"wrote {args.report}")
    if getattr(args, "plots", None) and log is not None and len(log.get("t", ())) > 1:
        os.makedirs(args.plots, exist_ok=True)
        files = plots.plot_tracking(log, args.plots) + [plot_timing(report, args.plots)]
        say(f"wrote {len(files)} plots to {args.plots}/")
    return 0 if report["summary"]["played"] == report["summary"]["notes"] else 1
