"""Steel balls play a song on a xylophone (thesis 7.1, future work): song and instrument,
note-to-ball assignment, timed-strike trajectory planning, strike matching, WAV and report.

Scenario sections (besides the usual ``balls:``, whose starts are the balls' initial
positions and whose goals are where they end; SI units)::

    xylophone:
      edge: y_max                 # bars stand beyond this plate bound (x_min, x_max, y_min, y_max)
      bar_width_m: 0.022          # along the edge
      bar_depth_m: 0.03           # away from the plate
      bars:                       # `at`: the bar centre along the edge, or an explicit rectangle
        - {pitch: C5, at: -0.0075}
        - {pitch: D5, min: [0.0095, 0.21], max: [0.0315, 0.24]}
      restitution: 0.6            # ball-bar coefficient of restitution
      speed_range_mps: [0.06, 0.18]   # impact speed at loudness 0 and 1
      rest_depth_m: 0.04          # rest point: this far from the strike point, inside the plate
      lane_margin_m: 0.002        # extra gap between the balls' lanes beyond 2 r_ball
      lead_in_s: 1.0              # song time 0 is this far into the run (default: enough for note 1)
      tail_s: 0.5                 # simulated after the plan ends
      stiffness_n_per_m: 5.0e4    # contact spring
      brake_depth_m: 0.03         # the approach brakes over its last this much (0: planned to the strike)
      brake_force_n: 0.007        # with this constant force at most (0: coasts)
      time_estimate: {approach_s: 0.25, approach_per_mps_s: 1.0, return_s: 0.45, per_metre_s: 4.7}
    song:
      name: "..."
      notes:                      # [pitch, onset s, loudness 0-1] or {pitch, onset_s, loudness}
        - [C5, 0.0, 0.7]
      # or, instead of notes: midi: file.mid (relative to the scenario), midi_track, midi_channel,
      # transpose (semitones), tempo_scale (>1 slower), default loudness from the MIDI velocity

Bars lie just outside the plate: a bar face is at the plate bound + r_ball, so the
ball centre's strike point is on the bound, and the plate bounds of the planner keep
balls off every bar except at their strikes.  Each ball gets its own lane (a
contiguous group of bars and the strip of plate in front of them, separated from the
next lane by 2 r_ball + lane_margin), so balls cannot collide; notes go to the ball
whose lane holds their bar, and the split of the bars into lanes is chosen to
maximise the smallest time slack of any note.  Each ball then moves
rest -> strike -> rest -> ... as a chain of single-ball, fixed-horizon plans
(planner.plan on a generated scenario whose plate is the lane): an approach
segment ends at the strike point with the impact velocity (normal to the bar,
speed from the loudness), the bounce reverses it with restitution e, and the
return segment starts there with the reflected velocity and ends at rest in front
of the next bar.  All segments are on the control period grid.

The approach is planned in two parts: the planner takes the ball from rest to the
brake point ``brake_depth_m`` before the strike point, and the last part brakes
with the constant force ``brake_force_n`` along -normal (closed form,
:func:`brake_segment`).  The bars stand beyond the plate edge, past the last coil
row: there no coil can push a ball towards the bar, so a ball that coasts to its
strike (zero planned force) cannot be sped up by the tracker, and every velocity
deficit at the last coil row (the planner's held force fades as the ball crosses
the row) and every backward pull of another ball's coils makes it late and slow.
With a planned braking force the tracker can brake less or more, both ways.

On ``emulated`` and ``hardware`` systems :func:`play` runs the same plan in real time
(``magman run``'s settings; the session closes, coils off, on every exit path).  The
emulator is given the bars (``build_closed_loop(emulator_bars=...)``: balls bounce off them with the
instrument's restitution); the strikes are detected from what the real platform has, the
logged camera positions (:func:`detect_strikes`: a bounce at the strike plane, onset at
the intersection of line fits to the approach and the rebound, minus the camera delay).
"""

from __future__ import annotations

from magman_drake.errors import MagmanError
import dataclasses
import itertools
import contextlib
import json
import math
import os
import struct
import sys
import wave
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from magman_drake.model.bars import DEFAULT_STIFFNESS_N_PER_M, SIDES, Bar, Strike, bar_gaps, side_of
from magman_drake.model.platform import Platform
from magman_drake.trajectory import Trajectory, jsonable, minimum_jerk

SECTIONS = {"xylophone", "song"}
NOTE_NAMES = ("C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B")
_NAME_TO_SEMITONE = {"C": 0, "D": 2, "E": 4, "F": 5, "G": 7, "A": 9, "B": 11}
MATCH_WINDOW_S = 0.1          # a strike counts for a note within this of its planned onset
ONSET_TOLERANCE_S = 0.010     # the target (one control period)
SAMPLE_RATE_HZ = 44100
BRAKE_SHARE = 0.6             # the braking force uses at most this share of what the coils can brake
SETTLE_S = 0.1                # a move to rest gets all the time before the approach but this hold


class XylophoneError(MagmanError):
    """A song that cannot be played or a bad xylophone/song section (one line)."""


class MidiError(XylophoneError):
    """A MIDI file that cannot be read (one line naming the file)."""


# ---------------------------------------------------------------------------
# Pitches

def pitch_number(value, where: str = "pitch") -> int:
    """MIDI note number from ``"C5"``, ``"F#4"``, ``"Bb3"`` or an integer 0-127 (C4 = 60)."""
    if isinstance(value, bool):
        raise XylophoneError(f"{where}: expected a note name like C5 or a MIDI number, got {value!r}")
    if isinstance(value, int):
        n = value
    elif isinstance(value, str) and len(value) >= 2 and value[0].upper() in _NAME_TO_SEMITONE:
        s = value.strip()
        semitone = _NAME_TO_SEMITONE[s[0].upper()]
        rest = s[1:]
        while rest and rest[0] in "#b":
            semitone += 1 if rest[0] == "#" else -1
            rest = rest[1:]
        try:
            octave = int(rest)
        except ValueError:
            raise XylophoneError(f"{where}: cannot read note name {value!r} (e.g. C5, F#4, Bb3)") from None
        n = 12 * (octave + 1) + semitone
    else:
        raise XylophoneError(f"{where}: expected a note name like C5 or a MIDI number, got {value!r}")
    if not 0 <= n <= 127:
        raise XylophoneError(f"{where}: {value!r} is outside the MIDI range 0-127")
    return n


def pitch_name(n: int) -> str:
    """``60 -> "C4"``."""
    return f"{NOTE_NAMES[n % 12]}{n // 12 - 1}"


def pitch_frequency(n: int) -> float:
    """Equal-tempered frequency [Hz], A4 (69) = 440 Hz."""
    return 440.0 * 2.0 ** ((n - 69) / 12.0)


# ---------------------------------------------------------------------------
# Song and instrument

@dataclass
class Note:
    """pitch (MIDI number), onset_s [s] in song time, loudness in [0, 1]."""

    pitch: int
    onset_s: float
    loudness: float

    @property
    def name(self) -> str:
        return pitch_name(self.pitch)


@dataclass
class Song:
    name: str
    notes: list[Note]
    source: str = ""


@dataclass
class TimeEstimate:
    """Empirical segment times [s] of the planner on the default platform
    (bars beyond y_max, rest 40 mm inside):
    the approach's planned part rest -> brake point ``approach_s + approach_per_mps_s * max(0, v - 0.15)``
    (the braking part's time is exact, :meth:`Instrument.brake_time`);
    a move (return to rest, or start to rest) ``return_s + per_metre_s * lateral distance``."""

    approach_s: float = 0.25
    approach_per_mps_s: float = 1.0
    return_s: float = 0.45
    per_metre_s: float = 4.7

    def approach(self, speed: float) -> float:
        return self.approach_s + self.approach_per_mps_s * max(0.0, speed - 0.15)

    def move(self, lateral_m: float) -> float:
        return self.return_s + self.per_metre_s * abs(lateral_m)


@dataclass
class Instrument:
    """The bars (sorted along the edge), restitution, impact-speed range and planning settings."""

    bars: list[Bar]
    edge: str
    restitution: float = 0.6
    speed_range_mps: tuple = (0.06, 0.18)
    rest_depth_m: float = 0.04
    lane_margin_m: float = 0.002
    lead_in_s: float | None = None
    tail_s: float = 0.5
    stiffness_n_per_m: float = DEFAULT_STIFFNESS_N_PER_M
    brake_depth_m: float = 0.03
    brake_force_n: float = 0.007
    estimate: TimeEstimate = field(default_factory=TimeEstimate)

    @property
    def normal(self) -> np.ndarray:
        return self.bars[0].normal()

    @property
    def tangent_axis(self) -> int:
        return 1 if self.edge.startswith("x") else 0

    def bar_index(self, pitch: int) -> int | None:
        for j, b in enumerate(self.bars):
            if b.pitch == pitch:
                return j
        return None

    def speed(self, loudness: float) -> float:
        lo, hi = self.speed_range_mps
        return lo + float(loudness) * (hi - lo)

    def approach_time(self, speed: float, m_eff: float, force_n: float | None = None) -> float:
        """Estimated rest -> strike time [s] at impact speed ``speed`` [m/s], braking with
        ``force_n`` [N] (default ``brake_force_n``; see :func:`brake_force`) on mass ``m_eff``."""
        f = self.brake_force_n if force_n is None else force_n
        return self.estimate.approach(speed) + brake_time(speed, self.brake_depth_m, f, m_eff)


SONG_MAX_NOTES = 1000
SONG_MAX_S = 600.0  # the last onset [s]: a song is simulated (or played) to its end


def _num(where, v, positive=False, nonneg=False, unit=False):
    if isinstance(v, int) and not isinstance(v, bool):
        try:
            v = float(v)
        except OverflowError:
            v = math.inf
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise XylophoneError(f"{where}: expected a number, got {v!r}")
    if positive and v <= 0:
        raise XylophoneError(f"{where}: must be > 0, got {v!r}")
    if nonneg and v < 0:
        raise XylophoneError(f"{where}: must be >= 0, got {v!r}")
    if unit and not 0 <= v <= 1:
        raise XylophoneError(f"{where}: must be in [0, 1], got {v!r}")
    return float(v)


def _vec2(where, v):
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise XylophoneError(f"{where}: expected [x, y] in metres, got {v!r}")
    return np.array([_num(f"{where}[{i}]", x) for i, x in enumerate(v)])


def _keys(where, raw, allowed, required=()):
    if not isinstance(raw, dict):
        raise XylophoneError(f"{where}: expected a mapping, got {type(raw).__name__}")
    for k in raw:
        if k not in allowed:
            raise XylophoneError(f"{where}.{k}: unknown key (allowed: {', '.join(sorted(allowed))})")
    for k in required:
        if k not in raw:
            raise XylophoneError(f"{where}.{k}: missing")
    return raw


def parse_xylophone(raw, platform: Platform, path: str = "<scenario>") -> Instrument:
    """Validate the ``xylophone:`` section against the platform.  Raises XylophoneError."""
    w = f"{path}: xylophone"
    raw = _keys(w, raw, {"edge", "bar_width_m", "bar_depth_m", "bars", "restitution", "speed_range_mps",
                         "rest_depth_m", "lane_margin_m", "lead_in_s", "tail_s", "stiffness_n_per_m",
                         "brake_depth_m", "brake_force_n", "time_estimate"}, ("bars",))
    edge = raw.get("edge", "y_max")
    if edge not in SIDES:
        raise XylophoneError(f"{w}.edge: must be one of {', '.join(SIDES)}, got {edge!r}")
    width = _num(f"{w}.bar_width_m", raw.get("bar_width_m", 0.022), positive=True)
    depth = _num(f"{w}.bar_depth_m", raw.get("bar_depth_m", 0.03), positive=True)
    rb = platform.ball_radius
    axis_n = 0 if edge.startswith("x") else 1
    axis_t = 1 - axis_n
    upper = edge.endswith("max")
    bound = platform.plate_max[axis_n] if upper else platform.plate_min[axis_n]
    bars_raw = raw["bars"]
    if not isinstance(bars_raw, list) or not bars_raw:
        raise XylophoneError(f"{w}.bars: expected a non-empty list of {{pitch, at}} or {{pitch, min, max}}")
    bars = []
    for j, b in enumerate(bars_raw):
        bw = f"{w}.bars[{j}]"
        b = _keys(bw, b, {"pitch", "at", "min", "max"}, ("pitch",))
        pitch = pitch_number(b["pitch"], f"{bw}.pitch")
        if "at" in b:
            if "min" in b or "max" in b:
                raise XylophoneError(f"{bw}: give either at or min/max, not both")
            at = _num(f"{bw}.at", b["at"])
            lo, hi = np.zeros(2), np.zeros(2)
            lo[axis_t], hi[axis_t] = at - width / 2, at + width / 2
            if upper:
                lo[axis_n], hi[axis_n] = bound + rb, bound + rb + depth
            else:
                lo[axis_n], hi[axis_n] = bound - rb - depth, bound - rb
        else:
            if "min" not in b or "max" not in b:
                raise XylophoneError(f"{bw}: give at (position along the edge) or both min and max")
            lo, hi = _vec2(f"{bw}.min", b["min"]), _vec2(f"{bw}.max", b["max"])
            if np.any(hi <= lo):
                raise XylophoneError(f"{bw}: max {hi.tolist()} must exceed min {lo.tolist()}")
        side = side_of(lo, hi, platform)
        if side is None:
            raise XylophoneError(f"{bw}: {lo.tolist()}-{hi.tolist()} overlaps the plate; bars must stand beyond "
                                 f"a plate bound with their face at the bound + r_ball (bars on the plate are "
                                 f"not supported)")
        if side != edge:
            raise XylophoneError(f"{bw}: lies beyond {side}, but the xylophone's edge is {edge}")
        face = lo[axis_n] if upper else hi[axis_n]
        want = bound + rb if upper else bound - rb
        if abs(face - want) > 1e-4:
            raise XylophoneError(f"{bw}: face at {face:.4f} m; it must be at the plate bound + r_ball = {want:.4f} m "
                                 f"so that the ball's strike point is on the bound")
        t = 0.5 * (lo[axis_t] + hi[axis_t])
        if not platform.plate_min[axis_t] <= t <= platform.plate_max[axis_t]:
            raise XylophoneError(f"{bw}: its centre {t:.4f} m along the edge is beyond the plate "
                                 f"[{platform.plate_min[axis_t]}, {platform.plate_max[axis_t]}] m")
        bars.append(Bar(pitch_name(pitch), pitch, pitch_frequency(pitch), lo, hi, side))
    seen = {}
    for j, b in enumerate(bars):
        if b.pitch in seen:
            raise XylophoneError(f"{w}.bars[{j}]: pitch {b.name} already used by bars[{seen[b.pitch]}]")
        seen[b.pitch] = j
    bars.sort(key=lambda b: b.center[axis_t])
    for a, b in zip(bars, bars[1:]):
        if a.max[axis_t] > b.min[axis_t]:
            raise XylophoneError(f"{w}.bars: {a.name} and {b.name} overlap")
    inst = Instrument(bars=bars, edge=edge)
    inst.restitution = _num(f"{w}.restitution", raw.get("restitution", inst.restitution), positive=True)
    if inst.restitution > 1:
        raise XylophoneError(f"{w}.restitution: must be in (0, 1], got {inst.restitution}")
    if "speed_range_mps" in raw:
        sr = raw["speed_range_mps"]
        if not isinstance(sr, (list, tuple)) or len(sr) != 2:
            raise XylophoneError(f"{w}.speed_range_mps: expected [slowest, fastest] in m/s, got {sr!r}")
        lo_s = _num(f"{w}.speed_range_mps[0]", sr[0], positive=True)
        hi_s = _num(f"{w}.speed_range_mps[1]", sr[1], positive=True)
        if hi_s < lo_s:
            raise XylophoneError(f"{w}.speed_range_mps: {hi_s} < {lo_s}")
        inst.speed_range_mps = (lo_s, hi_s)
    for key in ("rest_depth_m", "stiffness_n_per_m"):
        if key in raw:
            setattr(inst, key, _num(f"{w}.{key}", raw[key], positive=True))
    for key in ("lane_margin_m", "tail_s", "brake_depth_m", "brake_force_n"):
        if key in raw:
            setattr(inst, key, _num(f"{w}.{key}", raw[key], nonneg=True))
    if raw.get("lead_in_s") is not None:
        inst.lead_in_s = _num(f"{w}.lead_in_s", raw["lead_in_s"], nonneg=True)
    if "time_estimate" in raw:
        te = _keys(f"{w}.time_estimate", raw["time_estimate"], {f.name for f in dataclasses.fields(TimeEstimate)})
        inst.estimate = TimeEstimate(**{k: _num(f"{w}.time_estimate.{k}", v, nonneg=True) for k, v in te.items()})
    span = platform.plate_max[axis_n] - platform.plate_min[axis_n]
    if inst.rest_depth_m >= span:
        raise XylophoneError(f"{w}.rest_depth_m: {inst.rest_depth_m} m is deeper than the plate ({span:.3f} m)")
    if inst.brake_depth_m >= inst.rest_depth_m:
        raise XylophoneError(f"{w}.brake_depth_m: {inst.brake_depth_m} m must be less than rest_depth_m "
                             f"({inst.rest_depth_m} m): the ball brakes between its rest point and the strike")
    return inst


def parse_song(raw, path: str = "<scenario>") -> Song:
    """Validate the ``song:`` section (notes, or a MIDI file relative to ``path``)."""
    w = f"{path}: song"
    raw = _keys(w, raw, {"name", "notes", "midi", "midi_track", "midi_channel", "transpose", "tempo_scale",
                         "loudness"})
    name = raw.get("name", Path(path).stem)
    if not isinstance(name, str):
        raise XylophoneError(f"{w}.name: expected a string")
    if ("notes" in raw) == ("midi" in raw):
        raise XylophoneError(f"{w}: give exactly one of notes or midi")
    transpose = raw.get("transpose", 0)
    if isinstance(transpose, bool) or not isinstance(transpose, int):
        raise XylophoneError(f"{w}.transpose: expected an integer number of semitones, got {transpose!r}")
    if not -127 <= transpose <= 127:
        raise XylophoneError(f"{w}.transpose: must be in -127..127 semitones, got {transpose}")
    scale = _num(f"{w}.tempo_scale", raw.get("tempo_scale", 1.0), positive=True)
    if scale > 100:
        raise XylophoneError(f"{w}.tempo_scale: must be <= 100, got {scale!r}")
    notes = []
    if "notes" in raw:
        if not isinstance(raw["notes"], list) or not raw["notes"]:
            raise XylophoneError(f"{w}.notes: expected a non-empty list of [pitch, onset_s, loudness]")
        for i, n in enumerate(raw["notes"]):
            nw = f"{w}.notes[{i}]"
            if isinstance(n, (list, tuple)):
                if len(n) not in (2, 3):
                    raise XylophoneError(f"{nw}: expected [pitch, onset_s, loudness], got {n!r}")
                p, t, loud = n[0], n[1], (n[2] if len(n) == 3 else 0.7)
            elif isinstance(n, dict):
                _keys(nw, n, {"pitch", "onset_s", "loudness"}, ("pitch", "onset_s"))
                p, t, loud = n["pitch"], n["onset_s"], n.get("loudness", 0.7)
            else:
                raise XylophoneError(f"{nw}: expected [pitch, onset_s, loudness], got {n!r}")
            notes.append(Note(pitch_number(p, f"{nw}.pitch") + transpose, _num(f"{nw}.onset_s", t, nonneg=True) * scale,
                              _num(f"{nw}.loudness", loud, unit=True)))
        source = "notes"
    else:
        midi = raw["midi"]
        if not isinstance(midi, str):
            raise XylophoneError(f"{w}.midi: expected a file name")
        mpath = Path(path).parent / midi if not os.path.isabs(midi) else Path(midi)
        track = raw.get("midi_track")
        channel = raw.get("midi_channel")
        for key, v in (("midi_track", track), ("midi_channel", channel)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise XylophoneError(f"{w}.{key}: expected an integer >= 0, got {v!r}")
        for n in read_midi(str(mpath), track=track, channel=channel):
            notes.append(Note(n.pitch + transpose, n.onset_s * scale, n.loudness))
        if not notes:
            raise XylophoneError(f"{w}.midi: {mpath} has no notes"
                                 + (" on that track/channel" if track is not None or channel is not None else ""))
        source = str(mpath)
    if "loudness" in raw:
        loud = _num(f"{w}.loudness", raw["loudness"], unit=True)
        for n in notes:
            n.loudness = loud
    for i, n in enumerate(notes):
        if not 0 <= n.pitch <= 127:
            raise XylophoneError(f"{w}: note {i}: transposed pitch {n.pitch} is outside 0-127")
        if n.onset_s > SONG_MAX_S:
            raise XylophoneError(f"{w}: note {i}: onset {n.onset_s:g} s (after tempo_scale) is past "
                                 f"{SONG_MAX_S:g} s, the longest song played")
    if len(notes) > SONG_MAX_NOTES:
        raise XylophoneError(f"{w}: {len(notes)} notes, at most {SONG_MAX_NOTES}")
    notes.sort(key=lambda n: (n.onset_s, n.pitch))
    return Song(name=name, notes=notes, source=source)


def load_song_scenario(path: str, platform: Platform | None = None):
    """Read a xylophone scenario: (Scenario, Instrument, Song).  Raises ScenarioError / XylophoneError."""
    from magman_drake.scenario import ScenarioError, load_scenario

    scenario = load_scenario(path, extra_keys=SECTIONS)
    for key in SECTIONS:
        if key not in scenario.extra:
            raise ScenarioError(f"{path}: {key}: missing (a xylophone scenario needs xylophone: and song:)")
    if platform is None:
        platform = Platform(scenario.platform_params())
    inst = parse_xylophone(scenario.extra["xylophone"], platform, path)
    song = parse_song(scenario.extra["song"], path)
    return scenario, inst, song


# ---------------------------------------------------------------------------
# Standard MIDI files (the few events needed: note on/off, tempo; everything else skipped)

def _vlq(data: bytes, i: int, path: str) -> tuple[int, int]:
    value = 0
    for _ in range(4):
        if i >= len(data):
            raise MidiError(f"{path}: truncated variable-length number at byte {i}")
        b = data[i]
        i += 1
        value = (value << 7) | (b & 0x7F)
        if not b & 0x80:
            return value, i
    raise MidiError(f"{path}: variable-length number longer than 4 bytes at byte {i}")


def _encode_vlq(value: int) -> bytes:
    out = [value & 0x7F]
    value >>= 7
    while value:
        out.append(0x80 | (value & 0x7F))
        value >>= 7
    return bytes(reversed(out))


@dataclass
class MidiNote:
    pitch: int
    onset_s: float
    loudness: float
    channel: int
    track: int


def read_midi(path: str, track: int | None = None, channel: int | None = None) -> list[MidiNote]:
    """Note onsets of a standard MIDI file (format 0 or 1), times through the tempo map.

    Returns notes sorted by onset; loudness = velocity / 127.  Raises MidiError.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise MidiError(f"{path}: {e.strerror or e}") from None
    if data[:4] != b"MThd" or len(data) < 14:
        raise MidiError(f"{path}: not a standard MIDI file (no MThd header)")
    hlen = struct.unpack(">I", data[4:8])[0]
    fmt, ntrks, division = struct.unpack(">HHH", data[8:14])
    if fmt not in (0, 1):
        raise MidiError(f"{path}: MIDI format {fmt} not supported (only 0 and 1)")
    smpte = bool(division & 0x8000)
    if smpte:
        fps = 256 - (division >> 8)
        seconds_per_tick = 1.0 / (fps * (division & 0xFF))
    elif division == 0:
        raise MidiError(f"{path}: zero ticks per quarter note")
    i = 8 + hlen
    tempos = []  # (tick, microseconds per quarter)
    ons = []  # (tick, channel, pitch, velocity, track)
    k = 0
    while i + 8 <= len(data) and k < ntrks:
        cid, clen = data[i:i + 4], struct.unpack(">I", data[i + 4:i + 8])[0]
        i += 8
        end = i + clen
        if end > len(data):
            raise MidiError(f"{path}: chunk at byte {i - 8} runs past the end of the file")
        if cid != b"MTrk":
            i = end
            continue
        tick = 0
        status = None
        while i < end:
            delta, i = _vlq(data, i, path)
            tick += delta
            if i >= end:
                raise MidiError(f"{path}: track {k} ends inside an event")
            b = data[i]
            if b == 0xFF:
                if i + 2 > end:
                    raise MidiError(f"{path}: truncated meta event at byte {i}")
                mtype = data[i + 1]
                mlen, j = _vlq(data, i + 2, path)
                payload = data[j:j + mlen]
                i = j + mlen
                if mtype == 0x51 and mlen == 3:
                    tempos.append((tick, int.from_bytes(payload, "big")))
                elif mtype == 0x2F:
                    break
                continue
            if b in (0xF0, 0xF7):
                slen, j = _vlq(data, i + 1, path)
                i = j + slen
                continue
            if b & 0x80:
                status = b
                i += 1
            elif status is None:
                raise MidiError(f"{path}: data byte without a status at byte {i}")
            kind = status & 0xF0
            n = 1 if kind in (0xC0, 0xD0) else 2
            if i + n > end:
                raise MidiError(f"{path}: truncated channel event at byte {i}")
            args = data[i:i + n]
            i += n
            if kind == 0x90 and args[1] > 0:
                ons.append((tick, status & 0x0F, args[0], args[1], k))
        i = end
        k += 1
    if k == 0:
        raise MidiError(f"{path}: no MTrk chunk")
    tempos.sort()

    def seconds(tick: int) -> float:
        if smpte:
            return tick * seconds_per_tick
        t, last_tick, us = 0.0, 0, 500000
        for tt, tempo in tempos:
            if tt >= tick:
                break
            t += (tt - last_tick) * us / division * 1e-6
            last_tick, us = tt, tempo
        return t + (tick - last_tick) * us / division * 1e-6

    notes = [MidiNote(p, seconds(tk), v / 127.0, ch, tr) for tk, ch, p, v, tr in ons
             if (track is None or tr == track) and (channel is None or ch == channel)]
    notes.sort(key=lambda n: (n.onset_s, n.pitch))
    return notes


def write_midi(path: str, notes: list[Note], tempo_bpm: float = 120.0, ticks_per_beat: int = 480,
               duration_s: float = 0.2) -> None:
    """Write ``notes`` as a format-0 MIDI file (channel 0, velocity = round(127 loudness))."""
    us = int(round(60e6 / tempo_bpm))
    tick_s = us * 1e-6 / ticks_per_beat
    events = []  # (tick, order, bytes)
    for n in notes:
        on = int(round(n.onset_s / tick_s))
        off = int(round((n.onset_s + duration_s) / tick_s))
        vel = max(1, min(127, int(round(127 * n.loudness))))
        events.append((on, 1, bytes([0x90, n.pitch, vel])))
        events.append((off, 0, bytes([0x80, n.pitch, 0])))
    events.sort(key=lambda e: (e[0], e[1]))
    body = bytearray(b"\x00\xFF\x51\x03" + us.to_bytes(3, "big"))
    last = 0
    for tick, _, ev in events:
        body += _encode_vlq(tick - last) + ev
        last = tick
    body += b"\x00\xFF\x2F\x00"
    out = b"MThd" + struct.pack(">IHHH", 6, 0, 1, ticks_per_beat) + b"MTrk" + struct.pack(">I", len(body)) + body
    from magman_drake.atomic import write_bytes

    write_bytes(path, out)


# ---------------------------------------------------------------------------
# Assignment of notes to balls (lanes)

@dataclass
class PlannedNote:
    """One note as the plan plays it.

    index: position in the song; ball, bar: who plays it where; knot: the strike knot
    index in the trajectory; onset_s: planned strike time [s] (on the control grid);
    song_onset_s: the song's onset + lead-in [s]; speed_mps: planned impact speed;
    strike_state / post_state: (4,) [x, xd, y, yd] just before and after the bounce.
    """

    index: int
    note: Note
    ball: int
    bar: int
    knot: int
    onset_s: float
    song_onset_s: float
    speed_mps: float
    strike_state: np.ndarray
    post_state: np.ndarray

    @property
    def label(self) -> str:
        return f"note {self.index} ({self.note.name} at {self.note.onset_s:.3f} s)"


@dataclass
class Lane:
    """A ball's strip of the plate: tangent interval [lo, hi] [m] and its bars (indices)."""

    lo: float
    hi: float
    bars: list[int]


@dataclass
class Assignment:
    lanes: list[Lane]          # per ball (scenario order)
    notes: list[list[int]]     # per ball: song note indices in time order
    min_slack_s: float
    worst: str | None = None   # why the tightest note is tight (or cannot be played)


def _strike_and_rest(inst: Instrument, platform: Platform, j: int):
    s = inst.bars[j].strike_point(platform)
    return s, s - inst.normal * inst.rest_depth_m


def _ball_schedule_slack(inst, platform, period, start, note_ids, knots, speeds, bars_of, song=None, brakes=None):
    """Slack [s] of each of one ball's notes (gap to the previous event minus the estimated need);
    ``brakes``: per bar the braking force [N] (default: :func:`brake_force`)."""
    if brakes is None:
        brakes = [brake_force(inst, platform, b.strike_point(platform)) for b in inst.bars]
    slacks, whys = [], []
    ax = inst.tangent_axis
    prev_t, prev_p, prev_is_start = 0.0, np.asarray(start, float), True
    prev_label = "its start"
    for i in note_ids:
        strike, rest = _strike_and_rest(inst, platform, bars_of[i])
        if prev_is_start:
            dist = float(np.linalg.norm(rest - prev_p))
            move = 0.0 if dist < 1e-9 else inst.estimate.move(dist)
        else:
            move = inst.estimate.move(rest[ax] - prev_p[ax])
        need = move + inst.approach_time(speeds[i], platform.m_eff, brakes[bars_of[i]])
        have = knots[i] * period - prev_t
        slacks.append(have - need)
        whys.append((i, need, have, prev_label))
        prev_t, prev_p, prev_is_start = knots[i] * period, strike, False
        prev_label = (f"note {i} ({song.notes[i].name} at {song.notes[i].onset_s:.3f} s)" if song is not None
                      else f"note {i}")
    return slacks, whys


def assign_notes(inst: Instrument, platform: Platform, starts, goals, song: Song, knots, period: float) -> Assignment:
    """Split the bars into contiguous lanes, one per ball, to maximise the smallest time slack.

    Args:
        starts, goals: (M, 2) ball start / end positions [m] (each must lie in its lane).
        knots: (n_notes,) strike knot index of each note; period: knot spacing [s].
    Returns:
        the best :class:`Assignment`; its ``min_slack_s`` < 0 means the song cannot be played
        (``worst`` says which note and why).  Raises XylophoneError if no split fits the balls.
    """
    starts, goals = np.atleast_2d(starts), np.atleast_2d(goals)
    M, B = starts.shape[0], len(inst.bars)
    ax = inst.tangent_axis
    rb = platform.ball_radius
    strike_t = np.array([inst.bars[j].strike_point(platform)[ax] for j in range(B)])
    sep = 2 * rb + inst.lane_margin_m
    gaps = [g for g in range(B - 1) if strike_t[g + 1] - strike_t[g] >= sep - 1e-12]
    order = np.argsort(starts[:, ax], kind="stable")
    bars_of = [inst.bar_index(n.pitch) for n in song.notes]
    speeds = [inst.speed(n.loudness) for n in song.notes]
    if M - 1 > len(gaps):
        raise XylophoneError(f"{M} balls need {M - 1} lane boundaries but only {len(gaps)} gaps between bars are "
                             f"at least 2 r_ball + lane_margin = {sep * 1e3:.1f} mm wide")
    best = None
    why_not = None
    brakes = [brake_force(inst, platform, b.strike_point(platform)) for b in inst.bars]
    for cuts in itertools.combinations(gaps, M - 1):
        bounds = [platform.plate_min[ax]] + [0.5 * (strike_t[g] + strike_t[g + 1]) for g in cuts] + \
            [platform.plate_max[ax]]
        lanes = [None] * M
        groups = np.split(np.arange(B), [g + 1 for g in cuts])
        ok = True
        for rank, k in enumerate(order):
            lo = bounds[rank] + (0.5 * sep if rank > 0 else 0.0)
            hi = bounds[rank + 1] - (0.5 * sep if rank < M - 1 else 0.0)
            for what, p in (("start", starts[k]), ("goal", goals[k])):
                if not lo - 1e-12 <= p[ax] <= hi + 1e-12:
                    ok = False
                    why_not = f"balls[{k}].{what} is not inside a lane of its own"
            lanes[k] = Lane(lo, hi, groups[rank].tolist())
        if not ok:
            continue
        per_ball = [[i for i in range(len(song.notes)) if bars_of[i] in lanes[k].bars] for k in range(M)]
        slack, worst = math.inf, None
        for k in range(M):
            s, whys = _ball_schedule_slack(inst, platform, period, starts[k], per_ball[k], knots, speeds, bars_of,
                                           song, brakes)
            for val, (i, need, have, prev) in zip(s, whys):
                if val < slack:
                    n = song.notes[i]
                    slack = val
                    worst = (f"note {i} ({n.name} at {n.onset_s:.3f} s, ball {k}): needs about {need:.2f} s after "
                             f"{prev} to reach bar {n.name} at {speeds[i]:.2f} m/s, has {have:.2f} s")
        cand = Assignment(lanes=lanes, notes=per_ball, min_slack_s=slack, worst=worst)
        if best is None or cand.min_slack_s > best.min_slack_s:
            best = cand
    if best is None:
        raise XylophoneError(f"no split of the {B} bars into {M} lanes fits the balls: {why_not}")
    return best


# ---------------------------------------------------------------------------
# Planning

@dataclass
class SongPlan:
    """trajectory: all balls on one grid; notes: PlannedNote per song note; lanes per ball;
    report: JSON-able planning summary."""

    trajectory: Trajectory
    notes: list[PlannedNote]
    lanes: list[Lane]
    lead_in_s: float
    report: dict


def brake_time(speed: float, depth_m: float, force_n: float, m_eff: float) -> float:
    """Time [s] to cover ``depth_m`` [m] ending at ``speed`` [m/s] under the constant braking
    force ``force_n`` [N] on mass ``m_eff`` [kg]: the root of v T + a T^2 / 2 = depth, a = F / m
    (``depth / speed`` for F = 0; 0 for depth = 0)."""
    if depth_m <= 0:
        return 0.0
    v = float(speed)
    a = float(force_n) / float(m_eff)
    if a <= 0:
        return depth_m / v
    return 2.0 * depth_m / (v + math.sqrt(v * v + 2.0 * a * depth_m))


def brake_segment(strike_state, normal, depth_m: float, force_n: float, m_eff: float, period: float):
    """The approach's last part: from the brake point ``depth_m`` before the strike point to
    ``strike_state`` under a constant force along ``-normal`` (exact on the held-force grid).

    Args:
        strike_state: (4,) [x, xd, y, yd] at the strike (velocity along ``normal``, speed > 0).
        normal: (2,) unit vector into the bar.  depth_m [m]: nominal braking distance (the
        segment spans the whole number n of periods nearest :func:`brake_time`, so the brake
        point is within about speed * period / 2 of it).  force_n [N] >= 0: the braking force.
    Returns:
        (x (n+1, 4), u (n, 2)): x[0] is the brake point state, x[-1] = strike_state; u [N] is
        the constant force -force_n normal.
    """
    xs = np.asarray(strike_state, float)
    n_vec = np.asarray(normal, float)
    p_s, v_s = xs[[0, 2]], xs[[1, 3]]
    speed = float(v_s @ n_vec)
    if speed <= 0:
        raise ValueError("brake_segment: the strike velocity must point into the bar")
    h = float(period)
    steps = max(1, int(round(brake_time(speed, depth_m, force_n, m_eff) / h)))
    T = steps * h
    a = max(0.0, float(force_n)) / m_eff
    # backwards from the strike: s(t) = distance still to go at time t before the strike
    tau = T - np.arange(steps + 1) * h  # time left at each knot
    dist = speed * tau + 0.5 * a * tau * tau
    vel = speed + a * tau
    p = p_s[None] - dist[:, None] * n_vec[None]
    v = vel[:, None] * n_vec[None] + (v_s - speed * n_vec)[None]
    x = np.column_stack([p[:, 0], v[:, 0], p[:, 1], v[:, 1]])
    x[-1] = xs
    u = np.repeat((-m_eff * a * n_vec)[None], steps, 0)
    return x, u


def max_pure_force(platform: Platform, position, direction) -> float:
    """Largest force [N] the coils can exert on a ball at ``position`` (2,) [m] exactly along the
    unit vector ``direction`` (2,) (no perpendicular component), activations in [0, 1]; 0 if none."""
    from scipy.optimize import linprog

    G = platform.G(np.asarray(position, float)).reshape(2, -1)
    d = np.asarray(direction, float)
    perp = np.array([-d[1], d[0]])
    res = linprog(-(d @ G), A_eq=(perp @ G)[None], b_eq=[0.0], bounds=[(0.0, 1.0)] * G.shape[1],
                  method="highs")
    return max(0.0, float(-res.fun)) if res.status == 0 else 0.0


def brake_force(inst: Instrument, platform: Platform, strike_point) -> float:
    """The approach's braking force [N] for a strike at ``strike_point`` (2,): ``inst.brake_force_n``,
    but at most BRAKE_SHARE of the smallest pure braking force available on the braking path
    (so the tracker can brake both less and more)."""
    if inst.brake_force_n <= 0 or inst.brake_depth_m <= 0:
        return 0.0
    n = inst.normal
    p = np.asarray(strike_point, float)
    avail = min(max_pure_force(platform, p - s * n, -n) for s in np.linspace(0.0, inst.brake_depth_m, 7))
    return min(inst.brake_force_n, BRAKE_SHARE * avail)


def _lane_platform(platform: Platform, inst: Instrument, lane: Lane) -> Platform:
    ax = inst.tangent_axis
    lo, hi = platform.plate_min.copy(), platform.plate_max.copy()
    lo[ax], hi[ax] = lane.lo, lane.hi
    return Platform(dataclasses.replace(platform.params, plate_min_m=lo.tolist(), plate_max_m=hi.tolist()))


def _segment(lane_platform: Platform, x0, x1, horizon: float, period: float, name: str, overrides: dict,
             use_planner: bool = True):
    """One single-ball segment from state x0 to x1 (4,) over ``horizon`` (a multiple of period).

    Returns (x (N, 4), u (N-1, 2), method).  Raises PlanningError-like XylophoneError text via ValueError.
    """
    from magman_drake.planning import planner
    from magman_drake.scenario import parse_scenario

    raw = {"name": name,
           "platform": {**overrides, "plate_min_m": lane_platform.plate_min.tolist(),
                        "plate_max_m": lane_platform.plate_max.tolist()},
           "balls": [{"start": [float(x0[0]), float(x0[2])], "goal": [float(x1[0]), float(x1[2])],
                      "start_velocity": [float(x0[1]), float(x0[3])],
                      "goal_velocity": [float(x1[1]), float(x1[3])]}],
           "plan": {"horizon": float(horizon), "init": "straight", "cost": "force", "solver": "scp"}}
    if use_planner:
        sc = parse_scenario(raw, name, limits=False)  # segments may be shorter than a file's horizon
        res = planner.plan(sc, lane_platform, period_s=period)
        traj = res.trajectory
        if traj.x.shape[0] != int(round(horizon / period)) + 1:
            raise ValueError(f"{name}: planner returned {traj.x.shape[0]} knots for {horizon} s")
        return traj.x[:, 0], traj.u[:, 0], "planner"
    traj = minimum_jerk(lane_platform, x0[None], x1[None], horizon, period)
    bad = _force_infeasible(lane_platform, traj)
    if bad is not None:
        raise ValueError(f"{name}: minimum-jerk segment needs {bad}")
    return traj.x[:, 0], traj.u[:, 0], "minimum_jerk"


def _force_infeasible(platform: Platform, traj: Trajectory) -> str | None:
    """None if every held force u[n] is in {G(x[n]) v : 0 <= v <= 1}, else a description."""
    from scipy.optimize import lsq_linear

    p = traj.x[:-1, 0][:, [0, 2]]
    for n in range(p.shape[0]):
        G = platform.G(p[n])
        r = lsq_linear(G, traj.u[n, 0], bounds=(0.0, 1.0))
        err = float(np.linalg.norm(G @ r.x - traj.u[n, 0]))
        if err > 1e-4 + 1e-3 * float(np.linalg.norm(traj.u[n, 0])):
            return (f"a force of {np.linalg.norm(traj.u[n, 0]) * 1e3:.1f} mN at t = {traj.t[n]:.2f} s that the coils "
                    f"cannot produce at ({p[n, 0] * 1e3:.0f}, {p[n, 1] * 1e3:.0f}) mm")
    return None


def _plan_with_retries(lane_platform, x0, x1, t_min: float, t_max: float, period: float, name: str, overrides,
                       use_planner: bool, progress, prefer: float | None = None):
    """Try the horizon ``prefer`` (clipped to [t_min, t_max]) first if given, then horizons from
    t_min (rounded up to the grid) in 0.05 s steps up to t_max; returns (x, u, method, steps)
    or raises XylophoneError with the last reason."""
    n_min = max(2, int(math.ceil(t_min / period - 1e-9)))
    n_max = int(math.floor(t_max / period + 1e-9))
    if n_max < n_min:
        raise XylophoneError(f"{name}: needs about {t_min:.2f} s, has {t_max:.2f} s")
    step = max(1, int(round(0.05 / period)))
    last = None
    tried = list(range(n_min, n_max + 1, step))
    if tried[-1] != n_max:
        tried.append(n_max)
    if prefer is not None:
        n_pref = min(n_max, max(n_min, int(math.floor(prefer / period + 1e-9))))
        tried = [n_pref] + [n for n in tried if n != n_pref]
    for n in tried:
        try:
            x, u, method = _segment(lane_platform, x0, x1, n * period, period, name, overrides, use_planner)
            return x, u, method, n
        except ValueError as e:  # PlanningError is a ValueError
            last = str(e)
        except Exception as e:  # noqa: BLE001 - a broken planner: fall back to minimum jerk once
            if not use_planner:
                raise
            last = f"planner error {type(e).__name__}: {e}"
            if progress:
                progress(f"  {name}: {last}; falling back to minimum-jerk segments")
            try:
                x, u, method = _segment(lane_platform, x0, x1, n * period, period, name, overrides, False)
                return x, u, method, n
            except ValueError as e2:
                last = str(e2)
    raise XylophoneError(f"{name}: no feasible motion in {n_min * period:.2f}-{n_max * period:.2f} s "
                         f"({last.split(': ', 1)[-1] if last else 'unknown'})")


def _plan_approach(lane_platform, x_strike, normal, depth_m: float, force_n: float, m_eff: float, x_rest,
                   t_min: float, t_max: float, period: float, name: str, overrides, use_planner: bool, progress):
    """rest -> strike in t_min..t_max [s]: a planned segment to the brake point ``depth_m`` [m] before
    the strike, then :func:`brake_segment` with the braking force ``force_n`` [N] (depth 0: planned
    to the strike).  Returns (x, u, method, steps) like :func:`_plan_with_retries`."""
    if depth_m <= 0:
        return _plan_with_retries(lane_platform, x_rest, x_strike, t_min, t_max, period, name, overrides,
                                  use_planner, progress)
    xb, ub = brake_segment(x_strike, normal, depth_m, force_n, m_eff, period)
    nb = ub.shape[0]
    bad = _force_infeasible(lane_platform, Trajectory(t=np.arange(nb + 1) * period, x=xb[:, None], u=ub[:, None]))
    if bad is not None:
        raise XylophoneError(f"{name}: the braking part needs {bad} (lower xylophone.brake_force_n)")
    x, u, method, n = _plan_with_retries(lane_platform, x_rest, xb[0], t_min - nb * period, t_max - nb * period,
                                         period, name, overrides, use_planner, progress)
    return np.concatenate([x, xb[1:]]), np.concatenate([u, ub]), method, n + nb


def plan_song(scenario, inst: Instrument, song: Song, platform: Platform, period_s: float = 0.01,
              progress=None, use_planner: bool = True) -> SongPlan:
    """Assign the notes to balls and plan every ball's strikes; see the module docstring.

    Raises XylophoneError naming the note that cannot be played and why.
    """
    period = float(period_s)
    M = scenario.num_balls
    starts = np.array([b.start for b in scenario.balls])
    goals = np.array([b.goal for b in scenario.balls])
    for k, b in enumerate(scenario.balls):
        if np.any(b.start_velocity != 0) or np.any(b.goal_velocity != 0):
            raise XylophoneError(f"{scenario.path}: balls[{k}]: a xylophone ball starts and ends at rest "
                                 f"(remove start_velocity / goal_velocity)")
    bars_of = []
    for i, n in enumerate(song.notes):
        j = inst.bar_index(n.pitch)
        if j is None:
            have = ", ".join(b.name for b in inst.bars)
            raise XylophoneError(f"note {i} ({n.name} at {n.onset_s:.3f} s) cannot be played: no bar has this "
                                 f"pitch (bars: {have})")
        bars_of.append(j)
    speeds = [inst.speed(n.loudness) for n in song.notes]
    # lead-in: enough for any ball to reach the song's first note
    if inst.lead_in_s is None:
        t0 = song.notes[0].onset_s
        _, rest0 = _strike_and_rest(inst, platform, bars_of[0])
        move = max(inst.estimate.move(float(np.linalg.norm(rest0 - s))) for s in starts)
        need = move + inst.approach_time(speeds[0], platform.m_eff,
                                         brake_force(inst, platform, inst.bars[bars_of[0]].strike_point(platform))) + 0.2
        lead = max(0.5, math.ceil((need - t0) / 0.1 - 1e-9) * 0.1)
    else:
        lead = inst.lead_in_s
    knots = [int(round((lead + n.onset_s) / period)) for n in song.notes]
    for i in range(len(song.notes)):
        for j in range(i):
            if knots[i] == knots[j] and bars_of[i] == bars_of[j]:
                n = song.notes[i]
                raise XylophoneError(f"note {i} ({n.name} at {n.onset_s:.3f} s) cannot be played: note {j} strikes "
                                     f"the same bar at the same time")
    asg = assign_notes(inst, platform, starts, goals, song, knots, period)
    if asg.min_slack_s < 0:
        raise XylophoneError(f"{asg.worst.split(':')[0]} cannot be played:{asg.worst.split(':', 1)[1]}"
                             f" (best split of {len(inst.bars)} bars among {M} ball(s))")
    say = progress or (lambda s: None)
    say("lanes: " + "; ".join(f"ball {k}: {', '.join(inst.bars[j].name for j in lane.bars) or '-'}"
                               for k, lane in enumerate(asg.lanes))
        + f" (smallest slack {asg.min_slack_s:.2f} s)")
    n_normal = inst.normal
    e = inst.restitution
    ax = inst.tangent_axis
    overrides = dict(scenario.platform_overrides)
    last_knot = max(knots)
    planned: list[PlannedNote | None] = [None] * len(song.notes)
    per_ball = []
    methods = {"planner": 0, "minimum_jerk": 0}
    tail_knots = []
    for k in range(M):
        lane_p = _lane_platform(platform, inst, asg.lanes[k])
        segs = []  # (knot0, x (n+1, 4), u (n, 2))
        cur_knot = 0
        cur = np.array([starts[k][0], 0.0, starts[k][1], 0.0])
        prev_label = "start"
        for i in asg.notes[k]:
            n = song.notes[i]
            label = f"note {i} ({n.name} at {n.onset_s:.3f} s, ball {k})"
            strike, rest = _strike_and_rest(inst, platform, bars_of[i])
            v = speeds[i] * n_normal
            x_strike = np.array([strike[0], v[0], strike[1], v[1]])
            x_post = np.array([strike[0], -e * v[0], strike[1], -e * v[1]])
            x_rest = np.array([rest[0], 0.0, rest[1], 0.0])
            gap = (knots[i] - cur_knot) * period
            if prev_label == "start":
                d = float(np.linalg.norm(rest - cur[[0, 2]]))
                t_mv = inst.estimate.move(d) if d > 1e-9 else 0.0
            else:
                t_mv = inst.estimate.move(rest[ax] - cur[2 * ax])
            # approach first (it ends at the strike knot), leaving the estimated move time before it,
            # then the move to rest in the time that is left (all but SETTLE_S of it if it can).  If
            # either fails, brake less (a faster brake point is harder to reach), then not at all.
            f_brake = brake_force(inst, platform, strike)
            variants = [(inst.brake_depth_m, f_brake), (inst.brake_depth_m, 0.5 * f_brake),
                        (inst.brake_depth_m, 0.0), (0.0, 0.0)]
            variants = [vr for j, vr in enumerate(variants) if vr not in variants[:j]]
            for depth, f in variants:
                t_app = inst.estimate.approach(speeds[i]) + brake_time(speeds[i], depth, f, platform.m_eff)
                move = None
                try:
                    xa, ua, meth_a, na = _plan_approach(lane_p, x_strike, n_normal, depth, f, platform.m_eff,
                                                        x_rest, t_app, gap - t_mv, period, f"{label}: approach",
                                                        overrides, use_planner, say)
                    if t_mv > 0:
                        move = _plan_with_retries(lane_p, cur, x_rest, t_mv, gap - na * period, period,
                                                  f"{label}: move from {prev_label} to rest", overrides,
                                                  use_planner, say, prefer=gap - na * period - SETTLE_S)
                    break
                except XylophoneError as err:
                    last = err
            else:
                raise XylophoneError(f"{label} cannot be played: {str(last).split(': ', 2)[-1]}") from None
            if (depth, f) != variants[0]:
                say(f"  {label}: braking {f * 1e3:.1f} mN over {depth * 1e3:.0f} mm instead")
            methods[meth_a] += 1
            if move is not None:
                x, u, meth, nk = move
                methods[meth] += 1
                segs.append((cur_knot, x, u))
                cur_knot += nk
            x, u, meth, nk = xa, ua, meth_a, na
            hold = knots[i] - nk - cur_knot
            if hold > 0:
                segs.append((cur_knot, np.repeat(x_rest[None], hold + 1, 0), np.zeros((hold, 2))))
            segs.append((knots[i] - nk, x, u))
            cur_knot = knots[i]
            cur = x_post
            prev_label = f"note {i}"
            planned[i] = PlannedNote(index=i, note=n, ball=k, bar=bars_of[i], knot=knots[i],
                                     onset_s=knots[i] * period, song_onset_s=lead + n.onset_s,
                                     speed_mps=speeds[i], strike_state=x_strike, post_state=x_post)
            say(f"  planned {label}: {meth}, approach {nk * period:.2f} s")
        # back to the goal
        x_goal = np.array([goals[k][0], 0.0, goals[k][1], 0.0])
        if prev_label != "start" or np.linalg.norm(cur - x_goal) > 1e-12:
            lateral = float(np.linalg.norm(goals[k] - cur[[0, 2]]))
            t_mv = inst.estimate.move(lateral)
            try:
                x, u, meth, nk = _plan_with_retries(lane_p, cur, x_goal, t_mv, t_mv + 2.0, period,
                                                    f"ball {k}: return to its goal after {prev_label}", overrides,
                                                    use_planner, say)
            except XylophoneError as err:
                raise XylophoneError(str(err)) from None
            methods[meth] += 1
            segs.append((cur_knot, x, u))
            cur_knot += nk
        per_ball.append((segs, cur_knot, x_goal))
        tail_knots.append(cur_knot)
    N = max(max(tail_knots), last_knot) + 1
    X = np.zeros((N, M, 4))
    U = np.zeros((N - 1, M, 2))
    for k, (segs, end_knot, x_goal) in enumerate(per_ball):
        for k0, x, u in segs:
            X[k0:k0 + x.shape[0], k] = x
            U[k0:k0 + u.shape[0], k] = u
        X[end_knot:, k] = x_goal
        # strike knots hold the post-bounce state (the later segment's first knot)
        for pn in planned:
            if pn is not None and pn.ball == k:
                X[pn.knot, k] = pn.post_state
    t = np.arange(N) * period
    report = {"kind": "xylophone", "song": song.name, "lead_in_s": lead, "balls": M,
              "lanes": [{"ball": k, "bars": [inst.bars[j].name for j in lane.bars], "lo_m": lane.lo, "hi_m": lane.hi}
                        for k, lane in enumerate(asg.lanes)],
              "min_slack_s": asg.min_slack_s, "segments": methods}
    traj = Trajectory(t=t, x=X, u=U, report=report)
    plan = SongPlan(trajectory=traj, notes=planned, lanes=asg.lanes, lead_in_s=lead, report=report)
    check_plan(plan, inst, platform)
    return plan


def _plan_with_retries_end(lane_platform, x0, x1, t_min, t_max, period, name, overrides, use_planner, progress):
    return _plan_with_retries(lane_platform, x0, x1, t_min, t_max, period, name, overrides, use_planner, progress)


def _arc_samples(traj: Trajectory, m_eff: float, sub: int = 8):
    """Positions (N-1, sub, M, 2) on each step's arc at s = h (1..sub)/(sub+1), under the held force."""
    h = np.diff(traj.t)[:, None, None, None]
    s = (np.arange(1, sub + 1) / (sub + 1))[None, :, None, None] * h
    p = traj.x[:-1, None][..., [0, 2]]
    v = traj.x[:-1, None][..., [1, 3]]
    a = traj.u[:, None] / m_eff
    return p + v * s + 0.5 * a * s * s


def check_plan(plan: SongPlan, inst: Instrument, platform: Platform) -> dict:
    """Verify a song plan: the strikes (via points), ball separation in continuous time and no bar
    contact except at the strikes.  Returns the measured margins; raises XylophoneError."""
    from magman_drake.planning.geometry import continuous_min_distances

    traj = plan.trajectory
    m_eff = platform.m_eff
    h = traj.t[1] - traj.t[0]
    worst_via = 0.0
    for pn in plan.notes:
        n = pn.knot
        x0, u0 = traj.x[n - 1, pn.ball], traj.u[n - 1, pn.ball]
        a = u0 / m_eff
        end = np.array([x0[0] + x0[1] * h + 0.5 * a[0] * h * h, x0[1] + a[0] * h,
                        x0[2] + x0[3] * h + 0.5 * a[1] * h * h, x0[3] + a[1] * h])
        err = float(np.max(np.abs(end - pn.strike_state)))
        worst_via = max(worst_via, err)
        if err > 1e-5:
            raise XylophoneError(f"{pn.label}: the planned arc misses the strike state by {err:.2e}")
    cont = continuous_min_distances(traj, [], platform.ball_radius, m_eff=m_eff,
                                    plate_min=platform.plate_min, plate_max=platform.plate_max)
    need = 2 * platform.ball_radius + inst.lane_margin_m
    if traj.num_balls > 1 and cont["min_separation_m"] < need - 1e-6:
        raise XylophoneError(f"balls come within {cont['min_separation_m'] * 1e3:.2f} mm of each other "
                             f"(need {need * 1e3:.1f} mm) at t = {cont['min_separation_at'][3]:.2f} s")
    # bar contact outside the strikes
    bmin = np.array([b.min for b in inst.bars])
    bmax = np.array([b.max for b in inst.bars])
    arcs = _arc_samples(traj, m_eff)  # (N-1, sub, M, 2)
    gaps, _ = bar_gaps(arcs.reshape(-1, 2), bmin, bmax, platform.ball_radius)
    gaps = gaps.min(axis=1).reshape(arcs.shape[:3])
    arc_min = gaps.min(axis=1)  # (N-1, M): closest approach to any bar on each step's arc
    mask = np.ones(arc_min.shape, bool)
    for pn in plan.notes:  # the arc ending at a strike touches its bar at its end only
        mask[pn.knot - 1, pn.ball] = False
    worst_bar = float(arc_min[mask].min()) if mask.any() else math.inf
    if worst_bar < -1e-6:
        n, k = np.argwhere((arc_min < -1e-6) & mask)[0]
        raise XylophoneError(f"ball {k} would touch a bar at t = {traj.t[n]:.2f} s outside a planned strike")
    out = {"max_via_point_error": worst_via, "min_separation_m": cont["min_separation_m"],
           "min_bar_gap_m": worst_bar, "min_plate_margin_m": cont["min_plate_margin_m"]}
    plan.report["checks"] = out
    return out


# ---------------------------------------------------------------------------
# After the simulation: strikes -> notes, WAV, report

DETECT_TOLERANCE_M = 0.003    # a bounce counts as a strike within this of the strike point along the normal
DETECT_MIN_SPEED_MPS = 0.02   # slowest approach that counts as a strike
DETECT_FIT_SAMPLES = 4        # fresh samples in each of the approach and rebound line fits


def _line_fit(t, d):
    """Least-squares d = a + b t; returns (a, b, residual sum of squares)."""
    A = np.stack([np.ones_like(t), t], axis=1)
    coef, *_ = np.linalg.lstsq(A, d, rcond=None)
    res = d - A @ coef
    return float(coef[0]), float(coef[1]), float(res @ res)


def detect_strikes(t, positions, bars: list[Bar], ball_radius: float, *, tolerance_m: float = DETECT_TOLERANCE_M,
                   min_speed_mps: float = DETECT_MIN_SPEED_MPS, fit_samples: int = DETECT_FIT_SAMPLES,
                   delay_s: float = 0.0, drop_repeats: bool = True, sample_delay_s=None) -> list[Strike]:
    """Strikes found in sampled ball positions (a hardware log: only what the camera saw).

    Per ball and bar side, ``d(t) = (p(t) - s) . n`` is the ball centre's distance past
    the strike plane (``s`` a bar's strike point, ``n`` its normal: ``d = 0`` touches the
    face).  A strike is a sample ``i`` where ``d`` has a local maximum above
    ``-tolerance_m`` between an approach (rising at >= ``min_speed_mps``) and a rebound
    (falling): lines fitted to the ``fit_samples`` samples before and after the bounce
    (sample ``i`` goes to the side that puts the lines' intersection in its interval)
    intersect at the contact, ``onset = t_c - delay_s``, and the approach line's slope is the
    impact speed.  The intersection must also lie within ``tolerance_m`` of the face.  The
    bar is the one of that side nearest the contact point along the face (within
    ``tolerance_m`` of its ends); a bounce beside the bars (off the plate bound) is no strike.

    Args:
        t: (S,) sample times [s] (e.g. ``log["t"]``, 10 ms apart).
        positions: (S, M, 2) ball centres [m] (``log["measured"]`` or ``log["x_hat"][..., [0, 2]]``).
        bars: the instrument's bars (bars.Bar, beyond a plate bound); ball_radius [m].
        delay_s: subtracted from every onset (the camera's capture-to-sample delay) [s].
        drop_repeats: ignore a ball's samples that repeat its previous position exactly (the
            hardware block holds the last measurement when no new frame came).
        sample_delay_s: optional (S,) age [s] of each sample's frame at its sample time (capture
            time = t - age), for the fits; better than one mean ``delay_s`` when the camera stalls.
    Returns:
        strikes (bars.Strike: time_s, ball, bar index, speed_mps, position (2,)) in time order.
    """
    t = np.asarray(t, float)
    sample_delay = 0.0 if sample_delay_s is None else np.broadcast_to(np.asarray(sample_delay_s, float), t.shape)
    P = np.asarray(positions, float)
    if P.ndim == 2:
        P = P.reshape(P.shape[0], -1, 2)
    if P.shape[0] != t.shape[0]:
        raise XylophoneError(f"detect_strikes: {t.shape[0]} times but {P.shape[0]} position samples")
    n_fit = max(2, int(fit_samples))
    M = P.shape[1]
    out = []
    sides = {}
    for j, b in enumerate(bars):
        sides.setdefault(b.side, []).append(j)
    for side, idx in sides.items():
        nrm = bars[idx[0]].normal()
        axis_n = int(np.flatnonzero(nrm)[0])
        axis_t = 1 - axis_n
        face = bars[idx[0]].min[axis_n] if nrm[axis_n] > 0 else bars[idx[0]].max[axis_n]
        plane = face - nrm[axis_n] * ball_radius   # the strike points' coordinate along the normal
        lo_t = np.array([bars[j].min[axis_t] for j in idx])
        hi_t = np.array([bars[j].max[axis_t] for j in idx])
        for k in range(M):
            tk, Pk = t - sample_delay, P[:, k]
            if drop_repeats:  # a sample repeating the previous one holds no new frame (a late camera)
                fresh = np.concatenate([[True], np.any(np.diff(Pk, axis=0) != 0, axis=1)])
                tk, Pk = tk[fresh], Pk[fresh]
            d = (Pk[:, axis_n] - plane) * nrm[axis_n]
            last = -10 ** 9
            for i in range(n_fit, len(tk) - n_fit):
                if not (d[i] > -tolerance_m and d[i] >= d[i - 1] and d[i] > d[i + 1]):
                    continue
                if np.any(d[max(0, i - n_fit):i + n_fit + 1] > d[i]):  # not the window's maximum (noise)
                    continue
                best = None
                for split in (0, 1):  # 0: sample i on the approach, 1: on the rebound
                    a_in = slice(i - n_fit + 1 - split, i + 1 - split)
                    a_out = slice(i + 1 - split, i + 1 - split + n_fit)
                    a1, b1, r1 = _line_fit(tk[a_in], d[a_in])
                    a2, b2, r2 = _line_fit(tk[a_out], d[a_out])
                    if b1 <= b2:
                        continue
                    tc = (a2 - a1) / (b1 - b2)
                    lo_i, hi_i = (i, i + 1) if split == 0 else (i - 1, i)
                    ok = tk[lo_i] <= tc <= tk[hi_i]
                    cand = (not ok, r1 + r2, min(max(tc, tk[lo_i]), tk[hi_i]), b1, b2, a1)
                    if best is None or cand[:2] < best[:2]:
                        best = cand
                if best is None:
                    continue
                _, _, tc, b1, b2, a1 = best
                if b1 < min_speed_mps or b2 >= 0 or abs(a1 + b1 * tc) > tolerance_m:
                    continue
                if i - last <= n_fit:  # one bounce, one strike
                    continue
                # the contact point: the ball's position interpolated at tc
                pos = np.array([np.interp(tc, tk, Pk[:, 0]), np.interp(tc, tk, Pk[:, 1])])
                pos[axis_n] = plane
                gap_t = np.maximum(lo_t - pos[axis_t], 0.0) + np.maximum(pos[axis_t] - hi_t, 0.0)
                jj = int(np.argmin(gap_t))
                if gap_t[jj] > tolerance_m:  # off the plate bound beside the bars: no strike
                    continue
                last = i
                out.append(Strike(float(tc - delay_s), int(k), int(idx[jj]), float(b1), pos))
    out.sort(key=lambda s: s.time_s)
    return out


def strikes_from_log(log: dict, inst: Instrument, platform: Platform, *, source: str = "measured",
                     delay_s: float = 0.0, **kwargs) -> list[Strike]:
    """:func:`detect_strikes` on a closed-loop log: ``source`` ``"measured"`` (the camera's
    positions, ``log["measured"]`` (S, M, 2)) or ``"x_hat"`` (the estimate's positions)."""
    if source == "measured":
        pos = np.asarray(log["measured"], float)
    elif source == "x_hat":
        pos = np.asarray(log["x_hat"], float)[..., [0, 2]]
    else:
        raise XylophoneError(f"strikes_from_log: source must be measured or x_hat, got {source!r}")
    return detect_strikes(log["t"], pos, inst.bars, platform.ball_radius, delay_s=delay_s, **kwargs)


def match_strikes(plan: SongPlan, strikes: list[Strike], window_s: float = MATCH_WINDOW_S) -> dict:
    """Pair each planned note with the first strike of its ball on its bar within ``window_s``.

    Returns ``{"notes": [...], "extra_strikes": [...]}`` (JSON-able); a note entry has
    pitch, bar, ball, planned_onset_s, song_onset_s, onset_s (or None), onset_error_ms,
    impact_speed_mps (or None), planned_speed_mps, played.
    """
    used = set()
    rows = []
    for pn in plan.notes:
        best = None
        for s_i, s in enumerate(strikes):
            if s_i in used or s.ball != pn.ball or s.bar != pn.bar:
                continue
            d = abs(s.time_s - pn.onset_s)
            if d <= window_s and (best is None or d < abs(strikes[best].time_s - pn.onset_s)):
                best = s_i
        row = {"index": pn.index, "pitch": pn.note.name, "bar": pn.bar, "ball": pn.ball,
               "planned_onset_s": pn.onset_s, "song_onset_s": pn.song_onset_s,
               "planned_speed_mps": pn.speed_mps, "loudness": pn.note.loudness}
        if best is None:
            row.update(onset_s=None, onset_error_ms=None, impact_speed_mps=None, played=False)
        else:
            used.add(best)
            s = strikes[best]
            row.update(onset_s=s.time_s, onset_error_ms=(s.time_s - pn.onset_s) * 1e3,
                       impact_speed_mps=s.speed_mps, played=True)
        rows.append(row)
    extra = [{"time_s": s.time_s, "ball": s.ball, "bar": s.bar, "speed_mps": s.speed_mps}
             for i, s in enumerate(strikes) if i not in used]
    return {"notes": rows, "extra_strikes": extra}


def song_report(plan: SongPlan, strikes: list[Strike], inst: Instrument) -> dict:
    """The report of issue item 4/5: per note, and a summary of the timing error."""
    m = match_strikes(plan, strikes)
    for row in m["notes"]:
        row["pitch"] = inst.bars[row["bar"]].name
    errs = np.array([r["onset_error_ms"] for r in m["notes"] if r["played"]], float)
    played = int(sum(r["played"] for r in m["notes"]))
    summary = {"notes": len(m["notes"]), "played": played,
               "max_abs_onset_error_ms": float(np.max(np.abs(errs))) if errs.size else None,
               "mean_onset_error_ms": float(np.mean(errs)) if errs.size else None,
               "rms_onset_error_ms": float(np.sqrt(np.mean(errs ** 2))) if errs.size else None,
               "within_tolerance": bool(played == len(m["notes"]) and errs.size
                                        and np.max(np.abs(errs)) < ONSET_TOLERANCE_S * 1e3),
               "extra_strikes": len(m["extra_strikes"])}
    speeds = [(r["impact_speed_mps"], r["planned_speed_mps"]) for r in m["notes"] if r["played"]]
    if speeds:
        summary["max_speed_error_mps"] = float(max(abs(a - b) for a, b in speeds))
    return {"song": plan.report.get("song"), "lead_in_s": plan.lead_in_s, "lanes": plan.report.get("lanes"),
            "notes": m["notes"], "extra_strikes": m["extra_strikes"], "summary": summary}


def format_table(report: dict) -> str:
    """The per-note table: planned vs simulated (or, on hardware, measured) onset and speed; with the
    emulator's truth (``true_onset_s``) a last column: detected minus true onset [ms]."""
    what = "simulated" if report.get("system_kind", "simulation") == "simulation" else "measured"
    truth = any("true_onset_s" in r for r in report["notes"])
    lines = [f"{'#':>3} {'pitch':<5} {'ball':>4} {'planned [s]':>11} {what + ' [s]':>13} {'error [ms]':>10} "
             f"{'speed plan/' + what[:4] + ' [mm/s]':>22}" + (f" {'det-true [ms]':>13}" if truth else "")]
    for r in report["notes"]:
        if r["played"]:
            line = (f"{r['index']:>3} {r['pitch']:<5} {r['ball']:>4} {r['planned_onset_s']:>11.3f} "
                    f"{r['onset_s']:>13.4f} {r['onset_error_ms']:>10.2f} "
                    f"{r['planned_speed_mps'] * 1e3:>10.0f} / {r['impact_speed_mps'] * 1e3:<9.1f}")
            if truth:
                tr = r.get("true_onset_s")
                line += f" {(r['onset_s'] - tr) * 1e3:>13.2f}" if tr is not None else f" {'-':>13}"
            lines.append(line)
        else:
            lines.append(f"{r['index']:>3} {r['pitch']:<5} {r['ball']:>4} {r['planned_onset_s']:>11.3f} "
                         f"{'MISSED':>13}")
    s = report["summary"]
    lines.append(f"played {s['played']}/{s['notes']} notes; onset error max {s['max_abs_onset_error_ms']:.2f} ms, "
                 f"RMS {s['rms_onset_error_ms']:.2f} ms; {s['extra_strikes']} extra strike(s)"
                 if s["max_abs_onset_error_ms"] is not None else f"played {s['played']}/{s['notes']} notes")
    return "\n".join(lines)


def synthesize(strikes, duration_s: float, sample_rate: int = SAMPLE_RATE_HZ, speed_ref_mps: float = 0.2,
               decay_s: float = 0.4) -> np.ndarray:
    """Mono signal in [-1, 1]: per strike (time_s, frequency_hz, speed_mps) a decaying tone
    a (sin 2 pi f t + 0.25 exp(-t/tau) sin 2 pi 3f t) exp(-t / decay), a = speed / speed_ref.

    The whole signal is scaled down only if it would clip.
    """
    n = int(math.ceil(duration_s * sample_rate)) + 1
    out = np.zeros(n)
    tail = int(min(6 * decay_s, duration_s + 6 * decay_s) * sample_rate)
    tt = np.arange(tail) / sample_rate
    env = np.exp(-tt / decay_s)
    for t0, f, speed in strikes:
        i0 = int(round(t0 * sample_rate))
        if i0 >= n or i0 < 0:
            continue
        a = float(speed) / speed_ref_mps
        tone = a * env * (np.sin(2 * np.pi * f * tt) + 0.25 * np.exp(-tt / (0.3 * decay_s)) * np.sin(6 * np.pi * f * tt))
        m = min(tail, n - i0)
        out[i0:i0 + m] += tone[:m]
    peak = float(np.max(np.abs(out))) if n else 0.0
    return out / peak if peak > 1.0 else out


def write_wav(path: str, signal: np.ndarray, sample_rate: int = SAMPLE_RATE_HZ) -> str:
    """16-bit mono PCM WAV of ``signal`` in [-1, 1]."""
    from magman_drake.atomic import atomic_path

    pcm = np.clip(np.round(np.asarray(signal) * 32767.0), -32768, 32767).astype("<i2")
    with atomic_path(path) as tmp:
        with wave.open(tmp, "wb") as w:
            w.setnchannels(1)
            w.setsampwidth(2)
            w.setframerate(int(sample_rate))
            w.writeframes(pcm.tobytes())
    return str(path)


def render_strikes_wav(path: str, strikes: list[Strike], inst: Instrument, duration_s: float) -> str:
    """The simulated performance as a WAV: one tone per detected strike at its bar's pitch."""
    events = [(s.time_s, inst.bars[s.bar].frequency_hz, s.speed_mps) for s in strikes]
    return write_wav(path, synthesize(events, duration_s + 1.0, speed_ref_mps=inst.speed_range_mps[1]))


def plot_timing(report: dict, out_dir: str) -> str:
    """Planned vs simulated onset error per note (PNG)."""
    from magman_drake.analysis import plots  # noqa: F401  (sets the Agg backend)
    import matplotlib.pyplot as plt

    rows = [r for r in report["notes"] if r["played"]]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    t = [r["planned_onset_s"] for r in rows]
    a1.stem(t, [r["onset_error_ms"] for r in rows])
    a1.axhline(ONSET_TOLERANCE_S * 1e3, color="r", lw=0.8, ls="--")
    a1.axhline(-ONSET_TOLERANCE_S * 1e3, color="r", lw=0.8, ls="--")
    a1.set_ylabel("onset error [ms]")
    a2.plot(t, [r["planned_speed_mps"] * 1e3 for r in rows], "o", label="planned")
    a2.plot(t, [r["impact_speed_mps"] * 1e3 for r in rows], "x", label="simulated")
    a2.set_ylabel("impact speed [mm/s]")
    a2.set_xlabel("t [s]")
    a2.legend()
    fig.suptitle(f"{report.get('song')}: strikes")
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "xylophone_timing.png")
    from magman_drake.atomic import save_figure

    try:
        save_figure(fig, path, dpi=120)
    finally:
        plt.close(fig)
    return path


# ---------------------------------------------------------------------------
# The command

def _resolve_system(path: str) -> str:
    try:
        from magman_drake.cli import _resolve_system_path

        return _resolve_system_path(path)
    except ImportError:
        return path


REALTIME_KINDS = ("emulated", "hardware")


@dataclass
class DetectedStrikes:
    """Strikes of a real-time run (the counterpart of XylophoneBars.strikes): ``strikes`` detected
    from the log (:func:`strikes_from_log`); ``truth``: the emulator's own bounces (emulated only),
    in the loop's time [s]."""

    strikes: list
    truth: list = field(default_factory=list)


def _truth_strikes(emulator, command_offset_s: float) -> list[Strike]:
    """The emulator's recorded bounces on the loop's clock: its first set packet acted at loop time
    ``command_offset_s`` (the hardware block's first command); ``[]`` without an emulator."""
    if emulator is None:
        return []
    try:
        events, t0 = emulator.bar_strikes, emulator.t_first_set
    except Exception:
        return []
    if t0 is None:
        return []
    return [Strike(float(t - t0 + command_offset_s), int(k), int(j), float(v), np.full(2, np.nan))
            for t, k, j, v in events]


def _add_truth(report: dict, plan, truth: list[Strike]) -> None:
    """Per note the emulator's true onset and speed beside the detected ones."""
    m = match_strikes(plan, truth)
    errs = []
    for row, tr in zip(report["notes"], m["notes"]):
        row["true_onset_s"] = tr["onset_s"]
        row["true_impact_speed_mps"] = tr["impact_speed_mps"]
        if row["played"] and tr["played"]:
            errs.append((row["onset_s"] - tr["onset_s"]) * 1e3)
    report["summary"]["true_played"] = int(sum(r["played"] for r in m["notes"]))
    report["summary"]["detection_vs_truth_max_ms"] = float(np.max(np.abs(errs))) if errs else None
    report["summary"]["detection_vs_truth_mean_ms"] = float(np.mean(errs)) if errs else None


def _sample_ages(session, t, lead: float):
    """(S,) age [s] at each log sample time t of the frame behind that sample, from
    ``session.frame_ages`` ((loop time [s], frame age [s]) per measurement update of the
    hardware block); None if the session keeps none.

    The hardware block measures ``lead`` = ``session.measure_lead_s`` before each tick,
    so the sample logged at t holds the measurement made at t - lead: its frame is that
    update's age plus ``lead`` old."""
    ages = getattr(session, "frame_ages", None)
    if not ages:
        return None
    a = np.asarray(ages, float).reshape(-1, 2)
    return lead + np.interp(np.asarray(t, float) - lead, a[:, 0], a[:, 1])


def _run_realtime(loop, duration: float) -> dict:
    """realtime.run_realtime (cmd_run's settings: one cv2 thread, 0.5 ms GIL switch interval,
    frozen GC; the session closed, coils off, on every exit path) returning the log, or
    re-raising what ended the run."""
    from magman_drake.hardware.realtime import run_realtime

    end = run_realtime(loop, duration)
    if end.error is not None:
        raise end.error
    return end.log


def play(scenario_path: str, system_path: str = "systems/simulation.yaml", *, html: str | None = None,
         meshcat=None, progress=None, use_planner: bool = True):
    """Plan a song and play it: simulated (kind ``simulation``; strikes from the simulated contact,
    XylophoneBars) or in real time (kind ``emulated`` / ``hardware``; strikes detected from the
    logged camera positions, :func:`strikes_from_log`).

    Returns (report dict, SongPlan, strikes holder (``.strikes``: XylophoneBars or DetectedStrikes),
    log, loop).  Real-time runs add ``report["realtime"]`` (the session's report: overruns,
    latency, ...) and ``report["detection"]``; emulated runs also the emulator's true onsets.
    """
    from magman_drake.model.bars import XylophoneBars, draw_bars
    from magman_drake.config import load_system_config
    from magman_drake.diagram import build_closed_loop, run_closed_loop, scenario_platform
    from magman_drake.scenario import load_scenario

    say = progress or (lambda s: None)
    scenario = load_scenario(scenario_path, extra_keys=SECTIONS)
    system_path = _resolve_system(system_path)
    config = load_system_config(system_path)
    if config.kind != "simulation" and config.kind not in REALTIME_KINDS:
        raise XylophoneError(f"{system_path}: kind is {config.kind!r}; `magman play` needs kind simulation, "
                             f"emulated or hardware")
    platform = scenario_platform(config, scenario.platform_overrides)
    _, inst, song = load_song_scenario(scenario_path, platform)
    say(f"planning {song.name}: {len(song.notes)} notes, {scenario.num_balls} ball(s), {len(inst.bars)} bars")
    plan = plan_song(scenario, inst, song, platform, config.control_period_s, progress=say, use_planner=use_planner)
    if html and meshcat is None:
        from magman_drake.visualization import make_meshcat

        meshcat = make_meshcat()
    if meshcat is not None:
        from magman_drake.visualization import draw_scene

        draw_scene(meshcat, platform, [], plan.trajectory)
        draw_bars(meshcat, inst.bars)
    duration = plan.trajectory.duration + inst.tail_s
    from magman_drake.interrupts import GUARD

    deferral = contextlib.ExitStack()
    try:
        if config.kind == "simulation":
            bars = XylophoneBars(platform, inst.bars, scenario.num_balls, inst.restitution,
                                 stiffness_n_per_m=inst.stiffness_n_per_m, meshcat=meshcat)
            loop = build_closed_loop(config, platform, plan.trajectory, meshcat=meshcat, config_path=system_path,
                                     extra_forces=[bars])
            say(f"simulating {duration:.2f} s")
            log = run_closed_loop(loop, duration)
            report = song_report(plan, bars.strikes, inst)
        else:
            say(f"opening {system_path} ({config.kind})")
            from magman_drake.hardware.realtime import collect_before_opening

            collect_before_opening()
            loop = build_closed_loop(config, platform, plan.trajectory, meshcat=meshcat, config_path=system_path,
                                     emulator_bars=(inst.bars, inst.restitution))  # the emulated balls bounce off them
            from magman_drake.hardware.realtime import run_realtime

            session = loop.hardware_session
            say(f"playing {duration:.2f} s in real time on {system_path}")
            end = run_realtime(loop, duration, say=say)  # coils off (and said) on every ending
            # the run happened: a signal from here on must not lose its report (play_command writes it)
            deferral.enter_context(GUARD.deferred())
            if end.unexpected:
                raise end.error
            log = end.log
            rt = dict(end.report)
            # a sample at t holds the measurement of t - lead (see _sample_ages); the monitor's
            # latency runs from that frame's capture to the command at t + offset
            offset = min(5e-4, config.control_period_s / 4)
            lead = float(getattr(session, "measure_lead_s", 0.0))
            lat = rt.get("latency_mean_s", float("nan"))
            delay = max(0.0, float(lat) - offset) if lat == lat else lead
            try:
                ages = _sample_ages(session, log["t"], lead)  # per-sample frame ages
                kw = {"sample_delay_s": ages} if ages is not None else {"delay_s": delay}
                detected = strikes_from_log(log, inst, platform, **kw)
            except Exception:
                if not end.fault:
                    raise
                detected, ages = [], None  # a run cut short: what it played is not worth a traceback
            try:
                truth = _truth_strikes(getattr(session, "emulator", None), offset)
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
            report["detection"] = {"source": "measured", "camera_delay_s": delay if ages is None else "per sample",
                                   "tolerance_m": DETECT_TOLERANCE_M, "fit_samples": DETECT_FIT_SAMPLES}
            if config.kind == "emulated":
                _add_truth(report, plan, bars.truth)
            if meshcat is not None:
                from magman_drake.model.bars import light_strikes

                light_strikes(meshcat, bars.strikes)
        report["planning"] = plan.report
        report["simulated_s"] = duration
        report["system_kind"] = config.kind
        report["wall_time_s"] = float(log["wall_time_s"]) if log is not None and "wall_time_s" in log else float("nan")
        if loop.visualizer is not None:
            loop.visualizer.finish(html)
        return report, plan, bars, log, loop
    finally:
        deferral.close()


def play_command(args) -> int:
    """``magman play SCENARIO [--html FILE] [--wav FILE] [--report FILE.json] [--system ...] [--plots DIR]``.

    Returns 0 if every note was played, 1 otherwise.  User errors raise XylophoneError
    (or ScenarioError / ConfigError), one line.
    """
    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    from magman_drake.interrupts import GUARD

    system = getattr(args, "system", None) or "systems/simulation.yaml"
    report, plan, bars, log, loop = play(args.scenario, system, html=getattr(args, "html", None), progress=say)
    with GUARD.deferred():  # after a real-time run: a signal must not cut the outputs short
        status = _play_outputs(args, report, bars, log, loop, say)
    if report.get("exit_status"):
        say(f"magman: {'interrupted by ' if report['exit_status'] >= 128 else 'error: run ended by a fault: '}"
            f"{report['fault'].removeprefix('signal ') if report['exit_status'] >= 128 else report['fault']}")
        return int(report["exit_status"])
    return status


def _play_outputs(args, report, bars, log, loop, say) -> int:
    say(format_table(report))
    rt = report.get("realtime")
    if rt:
        ms = {k: 1e3 * float(rt.get(k, float("nan"))) for k in ("loop_period_max_s", "latency_mean_s", "latency_max_s")}
        say(f"real time: {rt.get('overruns')} overrun(s) in {rt.get('ticks')} ticks, period max "
            f"{ms['loop_period_max_s']:.1f} ms, latency mean {ms['latency_mean_s']:.1f} ms / max "
            f"{ms['latency_max_s']:.1f} ms" + (f", fault: {rt['fault']}" if rt.get("fault") else ""))
    scenario_duration = report["simulated_s"]
    if getattr(args, "wav", None):
        _, inst, _ = load_song_scenario(args.scenario, loop.platform)
        render_strikes_wav(args.wav, bars.strikes, inst, scenario_duration)
        say(f"wrote {args.wav}")
    if getattr(args, "html", None):
        say(f"wrote HTML replay {args.html}")
    if getattr(args, "report", None):
        from magman_drake.atomic import write_text

        write_text(args.report, json.dumps(jsonable(report), indent=2))
        say(f"wrote {args.report}")
    if getattr(args, "plots", None) and log is not None and len(log.get("t", ())) > 1:
        from magman_drake.analysis import plots

        os.makedirs(args.plots, exist_ok=True)
        files = plots.plot_tracking(log, args.plots) + [plot_timing(report, args.plots)]
        say(f"wrote {len(files)} plots to {args.plots}/")
    return 0 if report["summary"]["played"] == report["summary"]["notes"] else 1


__all__ = ["XylophoneError", "MidiError", "Note", "Song", "Instrument", "TimeEstimate", "PlannedNote", "SongPlan",
           "Lane", "Assignment", "pitch_number", "pitch_name", "pitch_frequency", "parse_xylophone", "parse_song",
           "load_song_scenario", "read_midi", "write_midi", "assign_notes", "plan_song", "check_plan",
           "match_strikes", "song_report", "format_table", "synthesize", "write_wav", "render_strikes_wav",
           "plot_timing", "play", "play_command",
           "detect_strikes", "strikes_from_log", "DetectedStrikes", "brake_time", "brake_segment", "brake_force",
           "max_pure_force"]
