"""Standard MIDI files through mido: note onsets of a song (times through the tempo map) and a writer.

Only note-on events with a velocity > 0, tempo changes and track names matter; every other event
is read and ignored.  Every file that cannot be read ends in one :class:`MidiError` line naming the file.
"""

import io
from dataclasses import dataclass
from pathlib import Path

import mido

from magman_drake.atomic import write_bytes
from magman_drake.demos.xylophone.errors import MidiError

DEFAULT_TEMPO_US = 500000  # microseconds per quarter note before the first tempo event (120 bpm)


@dataclass
class MidiNote:
    """One note-on: pitch (MIDI number), onset_s [s], loudness = velocity / 127, channel and track index."""

    pitch: int
    onset_s: float
    loudness: float
    channel: int
    track: int


def _load(path: str) -> mido.MidiFile:
    """The parsed file; MidiError for a file that cannot be opened, is not MIDI, or is damaged."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise MidiError(f"{path}: {e.strerror or e}") from None
    if data[:4] != b"MThd" or len(data) < 14:
        raise MidiError(f"{path}: not a standard MIDI file (no MThd header)")
    try:
        mid = mido.MidiFile(file=io.BytesIO(data))
    except EOFError:
        raise MidiError(f"{path}: truncated MIDI file (it ends inside a track)") from None
    except Exception as e:  # noqa: BLE001 - whatever mido finds wrong in the bytes, the file is unreadable
        detail = " ".join(str(e).split()) or type(e).__name__
        raise MidiError(f"{path}: not a readable MIDI file ({detail})") from None
    if mid.type not in (0, 1):
        raise MidiError(f"{path}: MIDI format {mid.type} not supported (only 0 and 1)")
    if not mid.tracks:
        raise MidiError(f"{path}: no MTrk chunk")
    return mid


def _tick_clock(mid: mido.MidiFile, tempos: list[tuple[int, int]], path: str):
    """A function tick -> seconds [s]: SMPTE divisions are frames per second times ticks per frame;
    otherwise ticks per quarter note through the tempo map ``tempos`` ((tick, microseconds per
    quarter note), sorted)."""
    division = mid.ticks_per_beat & 0xFFFF  # mido reads the header's division as a signed number
    if division & 0x8000:
        fps, per_frame = 256 - (division >> 8), division & 0xFF
        if per_frame == 0:
            raise MidiError(f"{path}: zero ticks per SMPTE frame")
        return lambda tick: tick / (fps * per_frame)
    if division == 0:
        raise MidiError(f"{path}: zero ticks per quarter note")

    def seconds(tick: int) -> float:
        t, last_tick, tempo = 0.0, 0, DEFAULT_TEMPO_US
        for tt, new_tempo in tempos:
            if tt >= tick:
                break
            t += mido.tick2second(tt - last_tick, division, tempo)
            last_tick, tempo = tt, new_tempo
        return t + mido.tick2second(tick - last_tick, division, tempo)

    return seconds


@dataclass
class MidiTrack:
    """One track of a MIDI file: ``index`` (from 0, in file order: ``song.midi_track``), ``name``
    (its track_name event, "" if none) and its note-ons (sorted by onset)."""

    index: int
    name: str
    notes: list[MidiNote]


def read_tracks(path: str, channel: int | None = None) -> list[MidiTrack]:
    """Every track of a standard MIDI file (format 0 or 1), with its note onsets on ``channel``
    (default: all), times [s] through the file's tempo map.  Raises MidiError (also for a tempo
    of 0, which would put every later note at one instant)."""
    mid = _load(path)
    tempos = []  # (tick, microseconds per quarter note) of every track: format 1 has one tempo map
    ons = []  # (tick, channel, pitch, velocity, track)
    names = []
    for k, messages in enumerate(mid.tracks):
        tick, name = 0, ""
        for msg in messages:
            tick += msg.time
            if msg.type == "end_of_track":
                break
            if msg.type == "track_name" and not name:
                name = " ".join(str(msg.name).split())
            elif msg.type == "set_tempo":
                if msg.tempo <= 0:
                    raise MidiError(f"{path}: track {k}: tempo {msg.tempo} microseconds per quarter note at tick "
                                    f"{tick}; a MIDI tempo must be > 0 ({DEFAULT_TEMPO_US} is 120 beats per minute)")
                tempos.append((tick, msg.tempo))
            elif msg.type == "note_on" and msg.velocity > 0:
                ons.append((tick, msg.channel, msg.note, msg.velocity, k))
        names.append(name)
    tempos.sort()
    seconds = _tick_clock(mid, tempos, path)
    notes = [MidiNote(p, seconds(tk), v / 127.0, ch, tr) for tk, ch, p, v, tr in ons
             if channel is None or ch == channel]
    notes.sort(key=lambda n: (n.onset_s, n.pitch))
    return [MidiTrack(k, name, [n for n in notes if n.track == k]) for k, name in enumerate(names)]


def read_midi(path: str, track: int | None = None, channel: int | None = None) -> list[MidiNote]:
    """Note onsets of a standard MIDI file (format 0 or 1) on ``track`` / ``channel`` (default: all).

    Returns notes sorted by onset; loudness = velocity / 127.  Raises MidiError.
    """
    notes = [n for t in read_tracks(path, channel) if track is None or t.index == track for n in t.notes]
    notes.sort(key=lambda n: (n.onset_s, n.pitch))
    return notes


def write_midi(path: str, notes, tempo_bpm: float = 120.0, ticks_per_beat: int = 480,
               duration_s: float = 0.2) -> None:
    """Write ``notes`` (pitch, onset_s [s], loudness in [0, 1]) as a format-0 MIDI file: channel 0,
    velocity round(127 loudness) (at least 1), each note ``duration_s`` [s] long, constant tempo
    ``tempo_bpm`` [quarter notes per minute]."""
    tempo = mido.bpm2tempo(tempo_bpm)
    tick_s = tempo * 1e-6 / ticks_per_beat
    events = []  # (tick, order: offs before ons at the same tick, message)
    for n in notes:
        on = int(round(n.onset_s / tick_s))
        off = int(round((n.onset_s + duration_s) / tick_s))
        vel = max(1, min(127, int(round(127 * n.loudness))))
        events.append((on, 1, mido.Message("note_on", channel=0, note=n.pitch, velocity=vel)))
        events.append((off, 0, mido.Message("note_off", channel=0, note=n.pitch, velocity=0)))
    events.sort(key=lambda e: (e[0], e[1]))
    messages = mido.MidiTrack([mido.MetaMessage("set_tempo", tempo=tempo, time=0)])
    last = 0
    for tick, _, msg in events:
        messages.append(msg.copy(time=tick - last))
        last = tick
    messages.append(mido.MetaMessage("end_of_track", time=0))
    buf = io.BytesIO()
    mido.MidiFile(type=0, ticks_per_beat=ticks_per_beat, tracks=[messages]).save(file=buf)

    write_bytes(path, buf.getvalue())
