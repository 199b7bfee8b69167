"""Pitches (note names, MIDI numbers, frequencies) and the ``song:`` section: a list of notes or a MIDI file."""

import os
from dataclasses import dataclass
from pathlib import Path

from magman_drake.demos.xylophone.errors import XylophoneError
from magman_drake.demos.xylophone.midi import read_midi
from magman_drake.demos.xylophone.validation import check_keys, check_number

NOTE_NAMES = ("C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B")
_NAME_TO_SEMITONE = {"C": 0, "D": 2, "E": 4, "F": 5, "G": 7, "A": 9, "B": 11}
SONG_MAX_NOTES = 1000
SONG_MAX_S = 600.0  # the last onset [s]: a song is simulated (or played) to its end
DEFAULT_LOUDNESS = 0.7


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
    """A named list of notes sorted by onset; ``source``: ``"notes"`` or the MIDI file's path."""

    name: str
    notes: list[Note]
    source: str = ""


def parse_song(raw, path: str = "<scenario>") -> Song:
    """Validate the ``song:`` section (notes, or a MIDI file relative to ``path``).  Raises XylophoneError."""
    w = f"{path}: song"
    raw = check_keys(w, raw, {"name", "notes", "midi", "midi_track", "midi_channel", "transpose", "tempo_scale",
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
    scale = check_number(f"{w}.tempo_scale", raw.get("tempo_scale", 1.0), positive=True)
    if scale > 100:
        raise XylophoneError(f"{w}.tempo_scale: must be <= 100, got {scale!r}")
    if "notes" in raw:
        notes, source = _listed_notes(w, raw["notes"], transpose, scale), "notes"
    else:
        notes, source = _midi_notes(w, raw, path, transpose, scale)
    if "loudness" in raw:
        loud = check_number(f"{w}.loudness", raw["loudness"], unit=True)
        for n in notes:
            n.loudness = loud
    _check_notes(w, notes)
    notes.sort(key=lambda n: (n.onset_s, n.pitch))
    return Song(name=name, notes=notes, source=source)


def _listed_notes(w: str, listed, transpose: int, scale: float) -> list[Note]:
    """``notes:`` entries ``[pitch, onset_s, loudness]`` or ``{pitch, onset_s, loudness}``, transposed by
    ``transpose`` semitones, onsets [s] times ``scale``."""
    if not isinstance(listed, list) or not listed:
        raise XylophoneError(f"{w}.notes: expected a non-empty list of [pitch, onset_s, loudness]")
    notes = []
    for i, n in enumerate(listed):
        nw = f"{w}.notes[{i}]"
        if isinstance(n, (list, tuple)):
            if len(n) not in (2, 3):
                raise XylophoneError(f"{nw}: expected [pitch, onset_s, loudness], got {n!r}")
            p, t, loud = n[0], n[1], (n[2] if len(n) == 3 else DEFAULT_LOUDNESS)
        elif isinstance(n, dict):
            check_keys(nw, n, {"pitch", "onset_s", "loudness"}, ("pitch", "onset_s"))
            p, t, loud = n["pitch"], n["onset_s"], n.get("loudness", DEFAULT_LOUDNESS)
        else:
            raise XylophoneError(f"{nw}: expected [pitch, onset_s, loudness], got {n!r}")
        notes.append(Note(pitch_number(p, f"{nw}.pitch") + transpose,
                          check_number(f"{nw}.onset_s", t, nonneg=True) * scale,
                          check_number(f"{nw}.loudness", loud, unit=True)))
    return notes


def _midi_notes(w: str, raw: dict, path: str, transpose: int, scale: float) -> tuple[list[Note], str]:
    """The notes of ``midi:`` (relative to the scenario ``path``) on ``midi_track`` / ``midi_channel``
    (default: all), loudness from the velocity; returns (notes, the file's path)."""
    midi = raw["midi"]
    if not isinstance(midi, str):
        raise XylophoneError(f"{w}.midi: expected a file name")
    mpath = Path(path).parent / midi if not os.path.isabs(midi) else Path(midi)
    track = raw.get("midi_track")
    channel = raw.get("midi_channel")
    for key, v in (("midi_track", track), ("midi_channel", channel)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
            raise XylophoneError(f"{w}.{key}: expected an integer >= 0, got {v!r}")
    notes = [Note(n.pitch + transpose, n.onset_s * scale, n.loudness)
             for n in read_midi(str(mpath), track=track, channel=channel)]
    if not notes:
        raise XylophoneError(f"{w}.midi: {mpath} has no notes"
                             + (" on that track/channel" if track is not None or channel is not None else ""))
    return notes, str(mpath)


def _check_notes(w: str, notes: list[Note]) -> None:
    """Pitches in 0-127 after transposing, onsets at most SONG_MAX_S, at most SONG_MAX_NOTES notes."""
    for i, n in enumerate(notes):
        if not 0 <= n.pitch <= 127:
            raise XylophoneError(f"{w}: note {i}: transposed pitch {n.pitch} is outside 0-127")
        if n.onset_s > SONG_MAX_S:
            raise XylophoneError(f"{w}: note {i}: onset {n.onset_s:g} s (after tempo_scale) is past "
                                 f"{SONG_MAX_S:g} s, the longest song played")
    if len(notes) > SONG_MAX_NOTES:
        raise XylophoneError(f"{w}: {len(notes)} notes, at most {SONG_MAX_NOTES}")
