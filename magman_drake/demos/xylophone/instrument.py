"""The instrument: bars beyond one plate edge, restitution, impact speeds and planning settings
(the ``xylophone:`` section), and the loading of a xylophone scenario.

The section is loaded through :mod:`magman_drake.typed_config` into :class:`XylophoneSection`
(field types, the ranges registered below, then the cross-field rules against the platform);
every problem is one ``XylophoneError`` line ``FILE: xylophone.FIELD: message``.  This module
has no ``from __future__ import annotations``: yaml_load_typed reads the field types.
"""

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from magman_drake import typed_config
from magman_drake.demos.xylophone.braking import brake_time
from magman_drake.demos.xylophone.errors import XylophoneError
from magman_drake.demos.xylophone.song import Song, parse_pitch, parse_song, pitch_as_text, pitch_frequency, \
    pitch_name
from magman_drake.model.bars import DEFAULT_STIFFNESS_N_PER_M, SIDES, Bar, side_of
from magman_drake.model.platform import Platform
from magman_drake.scenario import ScenarioError, load_scenario
from magman_drake.typed_config import Check, register

SECTIONS = {"xylophone", "song"}
FACE_TOLERANCE_M = 1e-4  # a bar face this close to the plate bound + r_ball is on it
TRANSPOSE_SEARCH = 36  # semitones either way that a suggested transposition of a MIDI track may shift it


@dataclass
class TimeEstimate:
    """Empirical segment times [s] of the planner on the default platform
    (bars beyond y_max, rest 40 mm inside):
    the approach's planned part rest -> brake point ``approach_s + approach_per_mps_s * max(0, v - 0.15)``
    (v the impact speed [m/s]; the braking part's time is exact, :func:`brake_time`);
    a move (return to rest, or start to rest) ``return_s + per_metre_s * lateral distance [m]``."""

    approach_s: float = 0.25
    approach_per_mps_s: float = 1.0
    return_s: float = 0.45
    per_metre_s: float = 4.7

    def approach(self, speed: float) -> float:
        return self.approach_s + self.approach_per_mps_s * max(0.0, speed - 0.15)

    def move(self, lateral_m: float) -> float:
        return self.return_s + self.per_metre_s * abs(lateral_m)


@dataclass
class BarSpec:
    """One ``bars:`` entry as written: ``{pitch, at}`` (the centre along the edge [m], the
    section's ``bar_width_m`` x ``bar_depth_m``) or ``{pitch, min, max}`` (a rectangle [m])."""

    pitch: str = ""
    at: float | None = None
    min: np.ndarray | None = None
    max: np.ndarray | None = None


@dataclass
class XylophoneSection:
    """The ``xylophone:`` section as written (lengths [m], speeds [m/s], times [s], forces [N]).

    edge: the plate bound the bars stand beyond; bars: at least one; restitution: of a
    ball-bar impact; speed_range_mps: [slowest, fastest] impact speed (loudness 0 and 1);
    rest_depth_m: the rest point's distance from the strike point, inside the plate;
    lane_margin_m: gap between two balls' lanes beyond 2 r_ball; lead_in_s: song time 0 is
    this far into the run (None: enough for the first note); tail_s: simulated after the plan;
    stiffness_n_per_m: the bar contact spring [N/m]; brake_depth_m, brake_force_n: the
    approach brakes over its last brake_depth_m with at most brake_force_n; time_estimate:
    the planner's segment times.
    """

    edge: str = "y_max"
    bar_width_m: float = 0.022
    bar_depth_m: float = 0.03
    bars: list[BarSpec] = field(default_factory=list)
    restitution: float = 0.6
    speed_range_mps: list[float] = field(default_factory=lambda: [0.06, 0.18])
    rest_depth_m: float = 0.04
    lane_margin_m: float = 0.002
    lead_in_s: float | None = None
    tail_s: float = 0.5
    stiffness_n_per_m: float = DEFAULT_STIFFNESS_N_PER_M
    brake_depth_m: float = 0.03
    brake_force_n: float = 0.007
    time_estimate: TimeEstimate = field(default_factory=TimeEstimate)


@dataclass
class _XylophoneKey:
    """The scenario key this module reads, so that errors name ``xylophone.FIELD``."""

    xylophone: XylophoneSection = field(default_factory=XylophoneSection)


@dataclass
class Instrument:
    """The bars (sorted along the edge), restitution, impact-speed range [m/s] and planning settings
    (lengths [m], times [s], forces [N]): the :class:`XylophoneSection` fields of the same names,
    ``estimate`` its ``time_estimate``."""

    bars: list[Bar]
    edge: str
    restitution: float
    speed_range_mps: tuple
    rest_depth_m: float
    lane_margin_m: float
    lead_in_s: float | None
    tail_s: float
    stiffness_n_per_m: float
    brake_depth_m: float
    brake_force_n: float
    estimate: TimeEstimate

    @property
    def normal(self) -> np.ndarray:
        """(2,) unit vector from the plate into the bars."""
        return self.bars[0].normal()

    @property
    def tangent_axis(self) -> int:
        """The coordinate (0: x, 1: y) along the bars' edge."""
        return 1 if self.edge.startswith("x") else 0

    def bar_index(self, pitch: int) -> int | None:
        for j, b in enumerate(self.bars):
            if b.pitch == pitch:
                return j
        return None

    def speed(self, loudness: float) -> float:
        """Impact speed [m/s] of a note of ``loudness`` in [0, 1]."""
        lo, hi = self.speed_range_mps
        return lo + float(loudness) * (hi - lo)

    def approach_time(self, speed: float, m_eff: float, force_n: float | None = None) -> float:
        """Estimated rest -> strike time [s] at impact speed ``speed`` [m/s], braking with
        ``force_n`` [N] (default ``brake_force_n``; see :func:`brake_force`) on mass ``m_eff`` [kg]."""
        f = self.brake_force_n if force_n is None else force_n
        return self.estimate.approach(speed) + brake_time(speed, self.brake_depth_m, f, m_eff)


def parse_xylophone(raw, platform: Platform, path: str = "<scenario>") -> Instrument:
    """The ``xylophone:`` section, checked against ``platform``, as an Instrument.  Raises XylophoneError."""
    x = typed_config.load_typed(_XylophoneKey, {"xylophone": _spelled(raw)}, path, XylophoneError,
                                {"platform": platform}).xylophone
    bars = _bars(x, platform, "xylophone", typed_config.failer(XylophoneError, path))
    settings = {f.name: getattr(x, f.name) for f in dataclasses.fields(Instrument)
                if f.name not in ("bars", "speed_range_mps", "estimate")}
    return Instrument(bars=bars, speed_range_mps=tuple(x.speed_range_mps), estimate=x.time_estimate, **settings)


def _spelled(raw):
    """The section with each ``bars:`` entry's integer pitch (a MIDI number) as its digits
    (``pitch`` is a string field)."""
    if not isinstance(raw, dict) or not isinstance(raw.get("bars"), list):
        return raw
    return {**raw, "bars": [{**b, "pitch": pitch_as_text(b["pitch"])} if isinstance(b, dict) and "pitch" in b
                            else b for b in raw["bars"]]}


def _bar_cross(b: BarSpec, where: str, fail, context) -> None:
    """A readable pitch, and either ``at`` or both ``min`` and ``max`` (max > min)."""
    try:
        parse_pitch(b.pitch)
    except ValueError as e:
        raise fail(f"{where}.pitch", str(e)) from None
    if b.at is not None:
        if b.min is not None or b.max is not None:
            raise fail(where, "give either at or min/max, not both")
    elif b.min is None or b.max is None:
        raise fail(where, "give at (position along the edge) or both min and max")
    elif np.any(b.max <= b.min):
        raise fail(where, f"max {b.max.tolist()} must exceed min {b.min.tolist()}")


def _xylophone_cross(x: XylophoneSection, where: str, fail, context) -> None:
    """The speed range in order, every bar beyond the edge and none overlapping (:func:`_bars`),
    the rest point on the plate and the braking between it and the strike."""
    platform = context["platform"]
    lo_s, hi_s = x.speed_range_mps
    if hi_s < lo_s:
        raise fail(f"{where}.speed_range_mps", f"the fastest {hi_s:g} m/s is below the slowest {lo_s:g} m/s")
    _bars(x, platform, where, fail)
    axis_n = 0 if x.edge.startswith("x") else 1
    span = platform.plate_max[axis_n] - platform.plate_min[axis_n]
    if x.rest_depth_m >= span:
        raise fail(f"{where}.rest_depth_m", f"{x.rest_depth_m} m is deeper than the plate ({span:.3f} m)")
    if x.brake_depth_m >= x.rest_depth_m:
        raise fail(f"{where}.brake_depth_m", f"{x.brake_depth_m} m must be less than rest_depth_m "
                                             f"({x.rest_depth_m} m): the ball brakes between its rest point "
                                             f"and the strike")


def _bars(x: XylophoneSection, platform: Platform, where: str, fail) -> list[Bar]:
    """The section's bars, each beyond ``x.edge`` with its face at the plate bound + r_ball, sorted
    along the edge; each pitch once, no two overlapping."""
    axis_t = 1 if x.edge.startswith("x") else 0
    bars = [_bar(x, b, platform, f"{where}.bars[{j}]", fail) for j, b in enumerate(x.bars)]
    seen = {}
    for j, b in enumerate(bars):
        if b.pitch in seen:
            raise fail(f"{where}.bars[{j}]", f"pitch {b.name} already used by bars[{seen[b.pitch]}]")
        seen[b.pitch] = j
    bars = sorted(bars, key=lambda b: b.center[axis_t])
    for a, b in zip(bars, bars[1:]):
        if a.max[axis_t] > b.min[axis_t]:
            raise fail(f"{where}.bars", f"{a.name} and {b.name} overlap")
    return bars


def _bar(x: XylophoneSection, b: BarSpec, platform: Platform, bw: str, fail) -> Bar:
    """One bar's rectangle [m]; its face must be at the plate bound + r_ball (so the ball's strike
    point is on the bound) and its centre along the edge within the plate."""
    rb = platform.ball_radius
    axis_n = 0 if x.edge.startswith("x") else 1
    axis_t = 1 - axis_n
    upper = x.edge.endswith("max")
    bound = platform.plate_max[axis_n] if upper else platform.plate_min[axis_n]
    if b.at is not None:
        lo, hi = np.zeros(2), np.zeros(2)
        lo[axis_t], hi[axis_t] = b.at - x.bar_width_m / 2, b.at + x.bar_width_m / 2
        if upper:
            lo[axis_n], hi[axis_n] = bound + rb, bound + rb + x.bar_depth_m
        else:
            lo[axis_n], hi[axis_n] = bound - rb - x.bar_depth_m, bound - rb
    else:
        lo, hi = np.array(b.min, float), np.array(b.max, float)
    side = side_of(lo, hi, platform)
    if side is None:
        raise fail(bw, f"{lo.tolist()}-{hi.tolist()} overlaps the plate; bars must stand beyond a plate bound "
                       f"with their face at the bound + r_ball (bars on the plate are not supported)")
    if side != x.edge:
        raise fail(bw, f"lies beyond {side}, but the xylophone's edge is {x.edge}")
    face = lo[axis_n] if upper else hi[axis_n]
    want = bound + rb if upper else bound - rb
    if abs(face - want) > FACE_TOLERANCE_M:
        raise fail(bw, f"face at {face:.4f} m; it must be at the plate bound + r_ball = {want:.4f} m "
                       f"so that the ball's strike point is on the bound")
    t = 0.5 * (lo[axis_t] + hi[axis_t])
    if not platform.plate_min[axis_t] <= t <= platform.plate_max[axis_t]:
        raise fail(bw, f"its centre {t:.4f} m along the edge is beyond the plate "
                       f"[{platform.plate_min[axis_t]}, {platform.plate_max[axis_t]}] m")
    pitch = parse_pitch(b.pitch)
    return Bar(pitch_name(pitch), pitch, pitch_frequency(pitch), lo, hi, side)


def note_bars(inst: Instrument, song: Song, fail) -> list[int]:
    """The bar index of every note of ``song``; a note that no bar has is ``fail(FIELD, message)``,
    which for a MIDI file names the note's track, lists the file's tracks with their pitch ranges,
    says which fit the bars and how ``song.midi_track`` picks one."""
    bars_of = []
    for i, n in enumerate(song.notes):
        j = inst.bar_index(n.pitch)
        if j is None:
            raise fail(*_no_bar(inst, song, i))
        bars_of.append(j)
    return bars_of


def _no_bar(inst: Instrument, song: Song, i: int) -> tuple[str, str]:
    """(field, message) for note ``i`` of ``song``, which no bar of ``inst`` has."""
    n = song.notes[i]
    have = {b.pitch for b in inst.bars}
    what = f"note {i} ({n.name} at {n.onset_s:.3f} s)"
    tail = f"cannot be played: no bar has this pitch (bars: {', '.join(b.name for b in inst.bars)})"
    track = next((t for t in song.tracks if t.index == n.track), None)
    if track is None:
        return "song.notes" if song.source == "notes" else "song", f"{what} {tail}"

    def fit(t):
        on = sum(p in have for p in t.pitches)
        return "all on bars" if on == len(t.pitches) else "none on a bar" if on == 0 else f"{on} on bars"

    rows = ", ".join(f"{t.label} {t.range_text} ({len(t.pitches)} notes, {fit(t)})" for t in song.tracks)
    fits = [t.index for t in song.tracks if all(p in have for p in t.pitches)]
    how = ("song.midi_track: N plays track N alone (tracks are numbered from 0 in file order; without it "
           "every track plays)")
    if fits:
        advice = f"midi_track: {' or '.join(map(str, fits))} {'fits' if len(fits) == 1 else 'fit'} the bars"
    else:
        shifts = sorted((abs(d), d, t.index) for t in song.tracks
                        for d in range(-TRANSPOSE_SEARCH, TRANSPOSE_SEARCH + 1)
                        if d and all(p + d in have for p in t.pitches))
        advice = (f"no track fits the bars as it is; midi_track: {shifts[0][2]} with transpose: "
                  f"{song.transpose + shifts[0][1]} would (song.transpose: semitones added to every pitch, now "
                  f"{song.transpose})" if shifts else
                  f"no track fits the bars, not even transposed by up to {TRANSPOSE_SEARCH} semitones")
    field = "song.midi_track" if song.midi_track is not None else "song.midi"
    return field, f"{what} of track {track.label} {tail}; tracks of {song.source}: {rows}; {how}: {advice}"


_POSITIVE = Check(lo=0.0, open_lo=True, bounds_style=True)
_NONNEG = Check(lo=0.0)
register(BarSpec, {"pitch": Check(required=True), "min": Check(length=2, shape="[x, y] in metres"),
                   "max": Check(length=2, shape="[x, y] in metres")}, _bar_cross)
register(TimeEstimate, {f.name: _NONNEG for f in dataclasses.fields(TimeEstimate)})
register(XylophoneSection, {
    "edge": Check(choices=SIDES),
    "bar_width_m": _POSITIVE,
    "bar_depth_m": _POSITIVE,
    "bars": Check(required=True, min_length=1, shape="a non-empty list of {pitch, at} or {pitch, min, max}"),
    "restitution": Check(lo=0.0, hi=1.0, open_lo=True, why="a coefficient of restitution"),
    "speed_range_mps": Check(lo=0.0, open_lo=True, bounds_style=True, length=2,
                             shape="[slowest, fastest] in m/s"),
    "rest_depth_m": _POSITIVE,
    "stiffness_n_per_m": _POSITIVE,
    "lane_margin_m": _NONNEG,
    "lead_in_s": _NONNEG,
    "tail_s": _NONNEG,
    "brake_depth_m": _NONNEG,
    "brake_force_n": _NONNEG,
}, _xylophone_cross)


def load_song_scenario(path: str, platform: Platform | None = None):
    """Read a xylophone scenario: (Scenario, Instrument, Song), every note on a bar (:func:`note_bars`).
    Raises ScenarioError / XylophoneError."""
    scenario = load_scenario(path, extra_keys=SECTIONS)
    for key in SECTIONS:
        if key not in scenario.extra:
            raise ScenarioError(f"{path}: {key}: missing (a xylophone scenario needs xylophone: and song:)")
    if platform is None:
        platform = Platform(scenario.platform_params())
    inst = parse_xylophone(scenario.extra["xylophone"], platform, path)
    song = parse_song(scenario.extra["song"], path)
    note_bars(inst, song, typed_config.failer(XylophoneError, path))
    return scenario, inst, song
