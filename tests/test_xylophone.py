"""Xylophone: pitches, MIDI, sections, assignment, planned via points, a simulated song, WAV."""

import json
import re
import struct
import types
import wave

import numpy as np
import pytest
import yaml

from magman_drake.demos import xylophone as X
from magman_drake.model.platform import Platform
from magman_drake.scenario import parse_scenario

ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent

BARS = {"edge": "y_max", "bar_width_m": 0.022, "bar_depth_m": 0.03, "restitution": 0.6,
        "speed_range_mps": [0.06, 0.18], "rest_depth_m": 0.04,
        "bars": [{"pitch": p, "at": 0.025 * j} for j, p in enumerate(["C5", "D5", "E5", "F5", "G5", "A5", "B5", "C6"])]}


def _scenario(starts, notes, **xylo):
    raw = {"name": "t", "balls": [{"start": s, "goal": s} for s in starts],
           "xylophone": {**BARS, **xylo}, "song": {"name": "t", "notes": notes}}
    return raw


def _parse(raw):
    sc = parse_scenario(raw, "t.yaml", extra_keys=X.SECTIONS)
    P = Platform()
    return sc, X.parse_xylophone(raw["xylophone"], P, "t.yaml"), X.parse_song(raw["song"], "t.yaml"), P


def test_pitches():
    assert X.pitch_number("A4") == 69 and X.pitch_frequency(69) == pytest.approx(440.0)
    assert X.pitch_number("C4") == 60 and X.pitch_number("Bb3") == 58 and X.pitch_number("F#5") == 78
    assert X.pitch_frequency(72) == pytest.approx(523.2511, abs=1e-3)
    assert all(X.pitch_number(X.pitch_name(n)) == n for n in range(128))
    with pytest.raises(X.XylophoneError, match="note name"):
        X.pitch_number("H2")


def _vlq(v):
    """A MIDI variable-length number: 7 bits per byte, most significant first, high bit = more follow."""
    out = [v & 0x7F]
    v >>= 7
    while v:
        out.append(0x80 | (v & 0x7F))
        v >>= 7
    return bytes(reversed(out))


def test_midi_hand_assembled_format1_with_tempo_change(tmp_path):
    # 96 ticks per quarter; track 0: tempo 500000 us at 0, 250000 us at tick 192.
    # track 1: note 60 at tick 0, 64 at 96 (running status), 67 at 288 (vel 0 off in between).
    t0 = b"\x00\xFF\x51\x03" + (500000).to_bytes(3, "big") + _vlq(192) + b"\xFF\x51\x03" + \
        (250000).to_bytes(3, "big") + b"\x00\xFF\x2F\x00"
    t1 = (b"\x00\x90\x3C\x40" + _vlq(96) + b"\x40\x7F" + _vlq(10) + b"\x3C\x00" + _vlq(182) +
          b"\xB0\x07\x64" + b"\x00\x90\x43\x20" + b"\x00\xFF\x2F\x00")
    data = b"MThd" + struct.pack(">IHHH", 6, 1, 2, 96)
    for t in (t0, t1):
        data += b"MTrk" + struct.pack(">I", len(t)) + t
    p = tmp_path / "s.mid"
    p.write_bytes(data)
    notes = X.read_midi(str(p))
    assert [n.pitch for n in notes] == [60, 64, 67]
    # tick 96 = 0.5 s; tick 288 = 192 ticks at 0.5 s/beat (1.0 s) + 96 ticks at 0.25 s/beat
    assert [n.onset_s for n in notes] == pytest.approx([0.0, 0.5, 1.25])
    assert notes[1].loudness == pytest.approx(127 / 127) and notes[2].loudness == pytest.approx(32 / 127)
    assert [n.track for n in notes] == [1, 1, 1]
    with pytest.raises(X.MidiError, match="not a standard MIDI"):
        (tmp_path / "bad.mid").write_bytes(b"RIFF0000")
        X.read_midi(str(tmp_path / "bad.mid"))


def test_midi_roundtrip(tmp_path):
    notes = [X.Note(72, 0.0, 0.5), X.Note(76, 0.37, 1.0), X.Note(79, 1.111, 0.25)]
    X.write_midi(str(tmp_path / "r.mid"), notes, tempo_bpm=90)
    back = X.read_midi(str(tmp_path / "r.mid"))
    assert [n.pitch for n in back] == [72, 76, 79]
    assert [n.onset_s for n in back] == pytest.approx([0.0, 0.37, 1.111], abs=1e-3)  # 1.4 ms ticks
    assert [n.loudness for n in back] == pytest.approx([64 / 127, 1.0, 32 / 127])


def test_midi_written_by_mido_reads_as_the_same_song_as_notes(tmp_path):
    import mido

    # format 1, 240 ticks per quarter: tempo 120 bpm (0.5 s per quarter), 60 bpm from tick 480 on;
    # notes on two channels, one off by velocity 0, a controller between them
    tempo = mido.MidiTrack([mido.MetaMessage("set_tempo", tempo=500000, time=0),
                            mido.MetaMessage("set_tempo", tempo=1000000, time=480)])
    notes = mido.MidiTrack([mido.Message("note_on", note=72, velocity=127, time=0),
                            mido.Message("note_on", note=72, velocity=0, time=120),
                            mido.Message("note_on", note=74, velocity=64, time=120),
                            mido.Message("control_change", control=7, value=100, time=60),
                            mido.Message("note_off", note=74, velocity=0, time=60),
                            mido.Message("note_on", note=76, velocity=32, channel=3, time=120),
                            mido.Message("note_on", note=79, velocity=96, time=360)])
    mido.MidiFile(type=1, ticks_per_beat=240, tracks=[tempo, notes]).save(str(tmp_path / "m.mid"))
    # note-ons at ticks 0, 240, 480, 840: 0, 0.5, 1.0 s and 1.0 + 360 / 240 * 1.0 = 2.5 s
    from_midi = X.parse_song({"name": "m", "midi": "m.mid"}, str(tmp_path / "song.yaml"))
    from_text = X.parse_song({"name": "m", "notes": [["C5", 0.0, 127 / 127], ["D5", 0.5, 64 / 127],
                                                     ["E5", 1.0, 32 / 127], ["G5", 2.5, 96 / 127]]}, "song.yaml")
    assert from_midi.name == from_text.name and from_midi.source == str(tmp_path / "m.mid")
    assert [(n.pitch, n.loudness) for n in from_midi.notes] == [(n.pitch, n.loudness) for n in from_text.notes]
    assert [n.onset_s for n in from_midi.notes] == pytest.approx([n.onset_s for n in from_text.notes], abs=1e-12)
    on_3 = X.parse_song({"midi": "m.mid", "midi_channel": 3}, str(tmp_path / "song.yaml"))
    assert [(n.pitch, n.onset_s) for n in on_3.notes] == [(76, pytest.approx(1.0))]


# "Twinkle twinkle" as a format-1 file: track 0 the tempo map, track 1 the melody C5-A5 (a note
# every beat), track 2 a bass C3-E4 (every other beat), 480 ticks per beat
TWINKLE = [72, 72, 79, 79, 81, 81, 79]
BASS = [48, 52, 53, 64]


def _two_track_midi(path, melody=TWINKLE, bass=BASS, tempo_us=500000, beat_ticks=480):
    """Write the melody (one note per beat) and the bass (one per two beats) as tracks 1 and 2;
    returns the melody's onsets [s] at tempo ``tempo_us`` [us per quarter note]."""
    import mido

    def track(name, pitches, beats):
        t = mido.MidiTrack([mido.MetaMessage("track_name", name=name, time=0)])
        for k, p in enumerate(pitches):
            t.append(mido.Message("note_on", note=p, velocity=90, time=0 if k == 0 else beats * beat_ticks // 2))
            t.append(mido.Message("note_off", note=p, velocity=0, time=beats * beat_ticks // 2))
        return t

    tempo = mido.MidiTrack([mido.MetaMessage("set_tempo", tempo=tempo_us, time=0)])
    mido.MidiFile(type=1, ticks_per_beat=beat_ticks,
                  tracks=[tempo, track("Melody", melody, 1), track("Bass", bass, 2)]).save(str(path))
    return [k * tempo_us * 1e-6 for k in range(len(melody))]


def test_midi_tracks_are_read_with_names_and_the_song_keeps_them(tmp_path):
    onsets = _two_track_midi(tmp_path / "tw.mid")
    tracks = X.read_tracks(str(tmp_path / "tw.mid"))
    assert [(t.index, t.name, len(t.notes)) for t in tracks] == [(0, "", 0), (1, "Melody", 7), (2, "Bass", 4)]
    assert [n.onset_s for n in tracks[2].notes] == pytest.approx([0.0, 1.0, 2.0, 3.0])  # 2 beats of 0.5 s
    song = X.parse_song({"midi": "tw.mid", "midi_track": 1, "transpose": 2, "tempo_scale": 1.5},
                        str(tmp_path / "s.yaml"))
    assert [n.pitch for n in song.notes] == [p + 2 for p in TWINKLE] and {n.track for n in song.notes} == {1}
    assert [n.onset_s for n in song.notes] == pytest.approx([1.5 * t for t in onsets])
    assert [(t.label, t.range_text) for t in song.tracks] == [('1 "Melody"', "D5-B5"), ('2 "Bass"', "D3-F#4")]
    both = X.parse_song({"midi": "tw.mid"}, str(tmp_path / "s.yaml"))
    assert len(both.notes) == 11 and [n.track for n in both.notes[:2]] == [2, 1]  # C3 before C5 at 0 s
    for track, text in [(3, r"song.midi_track: 3, but \S+tw.mid has 3 track\(s\), numbered from 0 in file order; "
                            r'tracks with notes: 1 "Melody" \(C5-A5, 7 notes\), 2 "Bass" \(C3-E4, 4 notes\)$'),
                        (0, r"song.midi_track: track 0 of \S+tw.mid has no notes; tracks with notes: 1 ")]:
        with pytest.raises(X.XylophoneError, match=rf"^\S+s.yaml: {text}"):
            X.parse_song({"midi": "tw.mid", "midi_track": track}, str(tmp_path / "s.yaml"))


def test_a_midi_tempo_of_0_is_blamed_on_the_tempo(tmp_path):
    _two_track_midi(tmp_path / "t0.mid", tempo_us=0)
    with pytest.raises(X.MidiError) as e:
        X.parse_song({"midi": "t0.mid", "midi_track": 1}, str(tmp_path / "s.yaml"))
    assert str(e.value) == (f"{tmp_path / 't0.mid'}: track 0: tempo 0 microseconds per quarter note at tick 0; "
                            "a MIDI tempo must be > 0 (500000 is 120 beats per minute)")


def test_a_midi_note_no_bar_plays_names_its_track_and_the_tracks_that_fit(tmp_path):
    _two_track_midi(tmp_path / "tw.mid")
    raw = _scenario([[0.1, 0.16]], [["C5", 0.0]])
    bars = "bars: C5, D5, E5, F5, G5, A5, B5, C6"
    listing = ('tracks of {}: 1 "Melody" C5-A5 (7 notes, all on bars), 2 "Bass" C3-E4 (4 notes, {}); '
               "song.midi_track: N plays track N alone (tracks are numbered from 0 in file order; without it every "
               "track plays): ")
    path = tmp_path / "all.yaml"
    mid = tmp_path / "tw.mid"
    for song, field, first, bass, advice in [
        ({"midi": "tw.mid"}, "song.midi", "note 0 (C3 at 0.000 s) of track 2", "none on a bar",
         "midi_track: 1 fits the bars"),
        ({"midi": "tw.mid", "midi_track": 2, "transpose": 24}, "song.midi_track", "note 3 (E6 at 3.000 s) of track 2",
         "3 on bars", "no track fits the bars as it is; midi_track: 1 with transpose: 2 would (song.transpose: "
                      "semitones added to every pitch, now 24)")]:  # the melody 22 semitones down: D5-B5
        path.write_text(yaml.safe_dump({**raw, "song": song}))
        with pytest.raises(X.XylophoneError) as e:
            X.load_song_scenario(str(path))
        lst = listing.format(mid, bass)
        if "transpose" in song:
            lst = lst.replace("C5-A5 (7 notes, all on bars)", "C7-A7 (7 notes, none on a bar)")
            lst = lst.replace("C3-E4", "C5-E6")
        assert str(e.value) == (f'{path}: {field}: {first} "Bass" cannot be played: no bar has this pitch ({bars}); '
                                + lst + advice)
    # the same message from the planner, for a song given to it directly
    sc, inst, song, P = _parse({**raw, "song": {"midi": str(mid)}})
    with pytest.raises(X.XylophoneError, match=r'^t.yaml: song.midi: note 0 \(C3 at 0.000 s\) of track 2 "Bass" '):
        X.plan_song(sc, inst, song, P, 0.01)
    # a bass that doubles the melody's first note on the same bar at the same time
    _two_track_midi(mid, bass=[72, 76])
    sc, inst, song, P = _parse({**raw, "song": {"midi": str(mid)}})
    with pytest.raises(X.XylophoneError, match=r"^t.yaml: song: note 1 \(C5 at 0.000 s\) cannot be played: "
                                               r"note 0 strikes the same bar at the same time \(tracks \d and \d "
                                               r"both play it: song.midi_track picks one\)$"):
        X.plan_song(sc, inst, song, P, 0.01)


def test_damaged_midi_files_fail_in_one_line(tmp_path):
    X.write_midi(str(tmp_path / "ok.mid"), [X.Note(72, 0.0, 0.5), X.Note(74, 0.5, 0.5), X.Note(76, 1.0, 0.5)])
    data = (tmp_path / "ok.mid").read_bytes()
    cases = {"truncated.mid": data[:len(data) - 7],                      # ends inside the track
             "garbage.mid": data[:14] + b"MTrk\x00\x00\x00\x08\x00\x3C\x40\x00\x00\xFF\x2F\x00",  # no status
             "undefined.mid": data[:14] + b"MTrk\x00\x00\x00\x07\x00\xF4\x00\x00\xFF\x2F\x00",  # no such event
             "long_vlq.mid": data[:14] + b"MTrk\x00\x00\x00\x10" + bytes(range(200, 216)),  # runs past the end
             "alien.mid": data[:14] + b"XXXX\x00\x00\x00\x00",          # no MTrk chunk where one should be
             "noise.mid": bytes(range(256)),
             "empty.mid": b""}
    for name, payload in cases.items():
        (tmp_path / name).write_bytes(payload)
        with pytest.raises(X.MidiError) as info:
            X.read_midi(str(tmp_path / name))
        msg = str(info.value)
        assert "\n" not in msg and msg.startswith(f"{tmp_path / name}: "), msg
    with pytest.raises(X.MidiError, match=r"truncated\.mid: truncated MIDI file"):
        X.read_midi(str(tmp_path / "truncated.mid"))
    with pytest.raises(X.MidiError, match=r"noise\.mid: not a standard MIDI file"):
        X.read_midi(str(tmp_path / "noise.mid"))
    with pytest.raises(X.MidiError, match=r"missing\.mid: No such file"):
        X.read_midi(str(tmp_path / "missing.mid"))
    # the song section reports the MIDI file's error as it is
    with pytest.raises(X.MidiError, match=r"garbage\.mid: not a readable MIDI file"):
        X.parse_song({"midi": "garbage.mid"}, str(tmp_path / "song.yaml"))
    fmt2 = bytearray(data)
    fmt2[9] = 2
    (tmp_path / "fmt2.mid").write_bytes(bytes(fmt2))
    with pytest.raises(X.MidiError, match=r"MIDI format 2 not supported \(only 0 and 1\)"):
        X.read_midi(str(tmp_path / "fmt2.mid"))


def test_song_from_midi_in_scenario(tmp_path):
    X.write_midi(str(tmp_path / "s.mid"), [X.Note(72, 0.0, 0.5), X.Note(74, 0.5, 0.5)])
    song = X.parse_song({"midi": "s.mid", "tempo_scale": 2.0, "transpose": -12}, str(tmp_path / "song.yaml"))
    assert [(n.pitch, n.onset_s) for n in song.notes] == [(60, 0.0), (62, pytest.approx(1.0, abs=1e-3))]


def test_sections_errors():
    P = Platform()
    bad = {**BARS, "bars": [{"pitch": "C5", "min": [0.0, 0.215], "max": [0.02, 0.24]}]}
    with pytest.raises(X.XylophoneError, match=r"bars\[0\]: face at 0.2150 m; it must be at"):
        X.parse_xylophone(bad, P, "t.yaml")
    on_plate = {**BARS, "bars": [{"pitch": "C5", "min": [0.0, 0.1], "max": [0.02, 0.12]}]}
    with pytest.raises(X.XylophoneError, match="overlaps the plate"):
        X.parse_xylophone(on_plate, P, "t.yaml")
    with pytest.raises(X.XylophoneError, match=r"notes\[1\].loudness: must be in \[0, 1\]"):
        X.parse_song({"notes": [["C5", 0, 0.5], ["C5", 1, 2.0]]}, "t.yaml")
    inst = X.parse_xylophone(BARS, P, "t.yaml")
    assert inst.bars[2].strike_point(P) == pytest.approx([0.05, 0.2])
    assert inst.speed(0.5) == pytest.approx(0.12)


MARY = "scenarios/xylophone_mary.yaml"


def _mary_with(tmp_path, xylophone_text="", song_text="", plan_text=""):
    """scenarios/xylophone_mary.yaml with ``  key: value`` lines set in its xylophone: and song:
    sections (replacing the line of that key, if any) and ``plan_text`` appended, written as
    YAML text so that PyYAML reads the numbers."""
    text = (ROOT / MARY).read_text()
    for lines, after in ((xylophone_text, "  rest_depth_m: 0.04\n"), (song_text, "  name: Mary had a little lamb\n")):
        for line in lines.splitlines(keepends=True):
            key = line.split(":")[0] + ":"
            old = re.search(f"^{re.escape(key)}.*\n", text, re.M)
            text = text.replace(old.group(0), line, 1) if old else text.replace(after, after + line, 1)
    path = tmp_path / "mary.yaml"
    path.write_text(text + plan_text)
    return path


@pytest.mark.parametrize("written", ["5e4", "5.0e+4", "50000", "5.0e4", "50000.0"])
def test_numbers_read_alike_in_xylophone_and_scenario_fields(tmp_path, written):
    # PyYAML (YAML 1.1) reads 5e4 and 5e-3 as strings; the typed loader reads them as numbers
    # in a xylophone field as in a scenario field
    path = _mary_with(tmp_path, f"  stiffness_n_per_m: {written}\n  brake_force_n: 7e-3\n",
                      plan_text="plan: {safety_margin: 5e-3}\n")
    sc, inst, song = X.load_song_scenario(str(path))
    assert inst.stiffness_n_per_m == 50000.0 and isinstance(inst.stiffness_n_per_m, float)
    assert inst.brake_force_n == 0.007 and sc.plan.safety_margin == 0.005


@pytest.mark.parametrize("xylophone, song, field, text", [
    ("  stiffness_n_per_m: -5e4\n", "", "xylophone.stiffness_n_per_m", "must be > 0, got -50000.0"),
    ("  restitution: 1.5\n", "", "xylophone.restitution", "must be in (0, 1]"),
    ("  brake_depth_m: 0.05\n", "", "xylophone.brake_depth_m", "must be less than rest_depth_m"),
    ("  speed_range_mps: [0.2, 0.1]\n", "", "xylophone.speed_range_mps", "below the slowest"),
    ("  speed_range_mps: [0.2]\n", "", "xylophone.speed_range_mps", "expected [slowest, fastest] in m/s"),
    ("  edge: top\n", "", "xylophone.edge", "must be one of x_min, x_max, y_min, y_max"),
    ("  time_estimate: {return_s: -1}\n", "", "xylophone.time_estimate.return_s", "must be >= 0"),
    ("  time_estimate: {returns: 1}\n", "", "xylophone.time_estimate.returns", "unknown key"),
    ("  restitutoin: 0.5\n", "", "xylophone.restitutoin", "unknown key"),
    ("  lead_in_s: soon\n", "", "xylophone.lead_in_s", "expected a finite number"),
    ("", "  tempo_scale: 0\n", "song.tempo_scale", "must be > 0"),
    ("", "  transpose: 200\n", "song.transpose", "must be in -127..127"),
    ("", "  transpose: 70\n", "song.notes[0]", "transposed pitch 146 is outside 0-127"),
    ("", "  midi: x.mid\n", "song", "give exactly one of notes or midi"),
    ("", "  loudness: 2\n", "song.loudness", "must be in [0, 1]"),
    ("", "  midi_track: -1\n", "song.midi_track", "must be >= 0"),
])
def test_section_errors_are_one_line_naming_the_field(tmp_path, xylophone, song, field, text):
    path = _mary_with(tmp_path, xylophone, song)
    with pytest.raises(X.XylophoneError) as e:
        X.load_song_scenario(str(path))
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{path}: {field}: ") and text in msg, msg


def test_bar_and_note_entries():
    P = Platform()
    bars = [{"pitch": 72, "at": 0.0}, {"pitch": "74", "min": [0.0145, 0.21], "max": [0.0365, 0.24]}]
    inst = X.parse_xylophone({"bars": bars}, P, "t.yaml")  # a MIDI number, also as digits
    assert [b.name for b in inst.bars] == ["C5", "D5"] and inst.bars[1].max == pytest.approx([0.0365, 0.24])
    for bar, field, text in [({"pitch": "C5"}, "xylophone.bars[0]", "give at (position along the edge)"),
                             ({"pitch": "C5", "at": 0.0, "min": [0, 0.21]}, "xylophone.bars[0]", "not both"),
                             ({"at": 0.0}, "xylophone.bars[0].pitch", "missing"),
                             ({"pitch": True, "at": 0.0}, "xylophone.bars[0].pitch", "expected a string"),
                             ({"pitch": 200, "at": 0.0}, "xylophone.bars[0].pitch", "outside the MIDI range"),
                             ({"pitch": "C5", "min": [0.0, 0.21], "max": [0.0, 0.24]}, "xylophone.bars[0]",
                              "must exceed min")]:
        with pytest.raises(X.XylophoneError) as e:
            X.parse_xylophone({"bars": [bar]}, P, "t.yaml")
        assert str(e.value).startswith(f"t.yaml: {field}: ") and text in str(e.value), str(e.value)
    with pytest.raises(X.XylophoneError, match=r"^t.yaml: xylophone.bars: missing$"):
        X.parse_xylophone({}, P, "t.yaml")
    with pytest.raises(X.XylophoneError, match=r"^t.yaml: xylophone.bars\[1\]: pitch C5 already used by bars\[0\]"):
        X.parse_xylophone({"bars": [{"pitch": "C5", "at": 0.0}, {"pitch": 72, "at": 0.1}]}, P, "t.yaml")
    song = X.parse_song({"notes": [{"pitch": 74, "onset_s": 1}, ["C5", 0]]}, "t.yaml")
    assert [(n.name, n.onset_s, n.loudness) for n in song.notes] == [("C5", 0.0, 0.7), ("D5", 1.0, 0.7)]
    assert song.name == "t" and song.source == "notes"
    for notes, field, text in [([["C5"]], "song.notes[0]", "expected [pitch, onset_s, loudness]"),
                               (["C5"], "song.notes[0]", "expected [pitch, onset_s, loudness]"),
                               ([{"pitch": "C5"}], "song.notes[0].onset_s", "missing"),
                               ([["C5", -1]], "song.notes[0].onset_s", "must be >= 0"),
                               ([["X5", 0]], "song.notes[0].pitch", "expected a note name"),
                               ([], "song.notes", "expected a non-empty list")]:
        with pytest.raises(X.XylophoneError) as e:
            X.parse_song({"notes": notes}, "t.yaml")
        assert str(e.value).startswith(f"t.yaml: {field}: ") and text in str(e.value), str(e.value)


def test_assignment_respects_travel_time():
    # notes 0.4 s apart hopping over the keyboard: one ball cannot (it needs ~0.85 s), three can
    notes = [["C5", 0.0], ["G5", 0.4], ["C6", 0.8], ["D5", 1.2], ["G5", 1.6], ["B5", 2.0], ["E5", 2.4]]
    raw = _scenario([[0.025, 0.16], [0.1, 0.16], [0.175, 0.16]], notes)
    sc, inst, song, P = _parse(raw)
    knots = [int(round((1.5 + n.onset_s) / 0.01)) for n in song.notes]
    starts = np.array([b.start for b in sc.balls])
    asg = X.assign_notes(inst, P, starts, starts, song, knots, 0.01)
    assert asg.min_slack_s >= 0
    assert sorted(i for ns in asg.notes for i in ns) == list(range(len(notes)))  # every note, once
    est = inst.estimate
    brakes = [X.brake_force(inst, P, b.strike_point(P)) for b in inst.bars]
    for k, ids in enumerate(asg.notes):
        lane = asg.lanes[k]
        for i in ids:  # each note's bar lies in its ball's lane
            assert lane.lo <= inst.bars[inst.bar_index(song.notes[i].pitch)].strike_point(P)[0] <= lane.hi
        for a, b in zip(ids, ids[1:]):  # and consecutive strikes leave the estimated travel time
            ja, jb = inst.bar_index(song.notes[a].pitch), inst.bar_index(song.notes[b].pitch)
            lateral = abs(inst.bars[ja].center[0] - inst.bars[jb].center[0])
            need = est.move(lateral) + inst.approach_time(inst.speed(song.notes[b].loudness), P.m_eff, brakes[jb])
            assert (knots[b] - knots[a]) * 0.01 >= need - 1e-9
    for a in range(3):  # lanes are separated by 2 r_ball + margin
        for b in range(a + 1, 3):
            la, lb = sorted([asg.lanes[a], asg.lanes[b]], key=lambda ln: ln.lo)
            assert lb.lo - la.hi >= 2 * P.ball_radius + inst.lane_margin_m - 1e-12
    one = _scenario([[0.1, 0.16]], notes, lead_in_s=1.5)
    sc1, inst1, song1, P1 = _parse(one)
    with pytest.raises(X.XylophoneError) as e:
        X.plan_song(sc1, inst1, song1, P1, 0.01)
    m = re.fullmatch(r"t.yaml: song: note \d \([A-G]5 at [\d.]+ s, ball 0\) cannot be played: needs about "
                     r"[\d.]+ s after note \d .*, has [\d.]+ s \(best split of 8 bars among 1 ball\(s\)\); "
                     r"by the time estimates "
                     r"it fits at song.tempo_scale: ([\d.]+) \(now 1; the onsets \[s\] are multiplied by it\), or with "
                     r"(\d) balls at this tempo \(lanes ([A-G0-9 |-]+), each ball starting at rest in front of its "
                     r"lane's middle bar\)", str(e.value))
    assert m, str(e.value)
    scale, balls = float(m.group(1)), int(m.group(2))

    def slack(starts, f):  # the one ball's (or the balls') smallest slack at onsets times f
        slow = X.Song("t", [X.Note(n.pitch, n.onset_s * f, n.loudness) for n in song1.notes])
        kn = [int(round((1.5 + n.onset_s) / 0.01)) for n in slow.notes]
        return X.assign_notes(inst1, P1, starts, starts, slow, kn, 0.01).min_slack_s

    # the tempo said is the first multiple of 0.05 that leaves every note its estimated time
    assert round(scale / 0.05) * 0.05 == pytest.approx(scale, abs=1e-9)
    assert slack([[0.1, 0.16]], scale) >= 0 > slack([[0.1, 0.16]], scale - 0.05)
    # and the balls said, one resting in front of the middle bar of each lane said, have time at this tempo
    lanes = [[inst1.bar_index(X.pitch_number(p)) for p in lane.split("-")] for lane in m.group(3).split(" | ")]
    assert len(lanes) == balls <= 3 and lanes[0][0] == 0 and lanes[-1][-1] == 7
    mids = [(a + b) // 2 for a, b in (ln if len(ln) == 2 else ln * 2 for ln in lanes)]
    starts = [inst1.bars[j].strike_point(P1) - [0, inst1.rest_depth_m] for j in mids]
    assert slack(starts, 1.0) >= 0


def test_brake_segment_is_exact_and_brakes():
    P = Platform()
    m, h = P.m_eff, 0.01
    for speed, depth, force in ((0.132, 0.03, 0.007), (0.06, 0.03, 0.005), (0.18, 0.02, 0.0)):
        T = X.brake_time(speed, depth, force, m)
        assert speed * T + 0.5 * force / m * T * T == pytest.approx(depth, rel=1e-12)  # closed form root
        xs = np.array([0.05, 0.0, 0.2, speed])
        x, u = X.brake_segment(xs, np.array([0.0, 1.0]), depth, force, m, h)
        assert x.shape[0] == u.shape[0] + 1 == int(round(T / h)) + 1
        assert np.all(u[:, 0] == 0) and np.all(u[:, 1] <= 0) and np.ptp(u[:, 1]) == 0  # constant, pure brake
        assert x[0, 0] == 0.05 and abs(x[0, 2] - (0.2 - depth)) <= speed * h / 2 + force / m * T * h
        assert -u[0, 1] == pytest.approx(force, abs=1e-15)
        s = x[0].copy()
        for k in range(u.shape[0]):  # the held-force double integrator reproduces every knot
            a = u[k] / m
            s = np.array([s[0] + s[1] * h + 0.5 * a[0] * h * h, s[1] + a[0] * h,
                          s[2] + s[3] * h + 0.5 * a[1] * h * h, s[3] + a[1] * h])
            assert s == pytest.approx(x[k + 1], abs=1e-12)
        assert x[-1] == pytest.approx(xs, abs=1e-12)


def test_no_coil_pushes_towards_the_bars_beyond_the_last_row():
    # one coil at the origin: the largest pure force towards it is its full pull, away from it none
    from magman_drake.model.platform import PlatformParams
    one = Platform(PlatformParams(coil_rows=1, coil_cols=1))
    r = 0.01
    full = abs(one.c) * r / (r * r + one.d2) ** 3
    assert X.max_pure_force(one, [r, 0.0], [-1.0, 0.0]) == pytest.approx(full, rel=1e-6)
    assert X.max_pure_force(one, [r, 0.0], [1.0, 0.0]) == pytest.approx(0.0, abs=1e-12)
    # the default grid's last row is at y = 175 mm: beyond it the coils only pull back (why an approach brakes)
    P = Platform()
    for y in (0.18, 0.19, 0.2):
        assert X.max_pure_force(P, [0.1, y], [0.0, 1.0]) == pytest.approx(0.0, abs=1e-9)
        assert X.max_pure_force(P, [0.1, y], [0.0, -1.0]) > 0.01
    inst = X.parse_xylophone(BARS, P, "t.yaml")
    corner, middle = (X.brake_force(inst, P, inst.bars[j].strike_point(P)) for j in (7, 4))
    avail = min(X.max_pure_force(P, [0.175, y], [0.0, -1.0]) for y in np.linspace(0.17, 0.2, 7))
    assert corner == pytest.approx(X.BRAKE_SHARE * avail) and corner < inst.brake_force_n == middle


def test_an_approach_that_saturates_the_coils_is_planned_longer():
    # rest at y = 100 mm to 180 mm/s at y = 170 mm (a loud strike's run-up): the shortest feasible
    # horizon asks for over 90 % of the coils' force on most of its knots; with headroom the next
    # longer one that does not is taken (saturated shares recomputed independently)
    from magman_drake.demos.xylophone import segments as S
    from magman_drake.planning.headroom import force_utilisation
    from magman_drake.trajectory import Trajectory
    P = Platform()

    def saturated(x, u):
        traj = Trajectory(t=np.arange(x.shape[0]) * 0.01, x=x[:, None], u=u[:, None])
        return float(np.mean(np.nan_to_num(force_utilisation(P, traj)[:, 0]) > S.SATURATED_UTILISATION))

    x0, x1 = np.array([0.05, 0.0, 0.10, 0.0]), np.array([0.05, 0.0, 0.17, 0.18])
    xa, ua, _, na = S.plan_with_retries(P, x0, x1, 0.15, 0.6, 0.01, "t", {}, True, None)
    xb, ub, _, nb = S.plan_with_retries(P, x0, x1, 0.15, 0.6, 0.01, "t", {}, True, None, headroom=True)
    assert saturated(xa, ua) > S.SATURATED_SHARE >= saturated(xb, ub)
    assert nb == na + round(S.RETRY_STEP_S / 0.01)          # the next horizon tried, not any longer one
    assert xb[0] == pytest.approx(x0) and xb[-1] == pytest.approx(x1, abs=1e-9)
    # no longer horizon in reach: the saturated one all the same
    xc, uc, _, nc = S.plan_with_retries(P, x0, x1, na * 0.01, na * 0.01, 0.01, "t", {}, True, None, headroom=True)
    assert nc == na and np.array_equal(xc, xa)


def test_impossible_song_fails_clearly():
    sc, inst, song, P = _parse(_scenario([[0.1, 0.16]], [["G5", 0.0], ["G5", 0.3]]))
    with pytest.raises(X.XylophoneError) as info:
        X.plan_song(sc, inst, song, P, 0.01)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("t.yaml: song: note 1 (G5 at 0.300 s, ball 0) cannot be played")
    # the same bar twice, 0.3 s apart: a slower tempo helps, more balls do not (one lane holds the bar)
    need = float(re.search(r"needs about ([\d.]+) s", msg).group(1))
    scale = float(re.search(r"it fits at song.tempo_scale: ([\d.]+) \(now 1;", msg).group(1))
    assert 0.3 * scale >= need - 0.01 and 0.3 * (scale - 0.05) < need + 0.01, msg
    assert msg.endswith("; more balls do not help at this tempo"), msg
    # a last note at 500 s leaves room for tempo_scale 1.2 at most: not enough
    sc, inst, song, P = _parse(_scenario([[0.1, 0.16]], [["G5", 0.0], ["G5", 0.3], ["C5", 500.0]]))
    with pytest.raises(X.XylophoneError, match=r"; no tempo_scale up to 1.2 \(which puts the last onset at 600 s, the "
                                               r"longest song played\) gives it time with 1 ball\(s\); more balls do "
                                               r"not help at this tempo$"):
        X.plan_song(sc, inst, song, P, 0.01)
    sc, inst, song, P = _parse(_scenario([[0.1, 0.16]], [["D6", 0.0]]))
    with pytest.raises(X.XylophoneError, match=r"note 0 \(D6 at 0.000 s\) cannot be played: no bar has this pitch"):
        X.plan_song(sc, inst, song, P, 0.01)


SHORT = [["F5", 0.0, 0.8], ["G5", 1.3, 0.3]]


@pytest.fixture(scope="module")
def short_plan():
    sc, inst, song, P = _parse(_scenario([[0.075, 0.16]], SHORT, lead_in_s=0.8, tail_s=0.3))
    return sc, inst, song, P, X.plan_song(sc, inst, song, P, 0.01)


def test_via_points_hold_in_the_plan(short_plan):
    sc, inst, song, P, plan = short_plan
    traj = plan.trajectory
    assert np.allclose(np.diff(traj.t), 0.01)
    h, m = 0.01, P.m_eff
    for pn, (pitch, onset, loud) in zip(plan.notes, SHORT):
        assert pn.onset_s == pytest.approx(0.8 + onset) and traj.t[pn.knot] == pytest.approx(pn.onset_s)
        x0, u0 = traj.x[pn.knot - 1, 0], traj.u[pn.knot - 1, 0]
        y_end = x0[2] + x0[3] * h + 0.5 * u0[1] / m * h * h
        vy_end = x0[3] + u0[1] / m * h
        x_end = x0[0] + x0[1] * h + 0.5 * u0[0] / m * h * h
        strike = inst.bars[inst.bar_index(X.pitch_number(pitch))].strike_point(P)
        assert [x_end, y_end] == pytest.approx(strike, abs=1e-6)  # on the bound, in front of the bar
        assert vy_end == pytest.approx(0.06 + loud * 0.12, abs=1e-6)  # speed from the loudness
        assert traj.x[pn.knot, 0, 3] == pytest.approx(-0.6 * vy_end, abs=1e-9)  # reflected with e
        # the last brake_depth_m is braked with a constant pure -y force (so the tracker can brake less)
        f = X.brake_force(inst, P, strike)
        nb = int(round(X.brake_time(vy_end, inst.brake_depth_m, f, m) / h))
        ub = traj.u[pn.knot - nb:pn.knot, 0]
        assert np.all(ub[:, 0] == 0) and ub[:, 1] == pytest.approx(-f, abs=1e-12)
        assert traj.x[pn.knot - nb, 0, 2] == pytest.approx(0.2 - inst.brake_depth_m, abs=vy_end * h)
        assert np.all(np.diff(traj.x[pn.knot - nb:pn.knot, 0, 3]) < 0)  # slowing down to the impact speed
    # the ball stays on the plate (so off the bars) at every knot and on every arc
    arcs = X.arc_samples(traj, m).reshape(-1, 2)
    assert np.max(arcs[:, 1]) <= 0.2 + 1e-7 and np.max(traj.x[:, 0, 2]) <= 0.2 + 1e-9
    assert traj.x[0, 0] == pytest.approx([0.075, 0, 0.16, 0]) and traj.x[-1, 0] == pytest.approx([0.075, 0, 0.16, 0])


def test_short_song_plays_in_simulation(tmp_path, short_plan):
    raw = _scenario([[0.075, 0.16]], SHORT, lead_in_s=0.8, tail_s=0.3)
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(raw))
    args = types.SimpleNamespace(scenario=str(path), system="systems/simulation.yaml", html=None,
                                 wav=str(tmp_path / "s.wav"), report=str(tmp_path / "r.json"), plots=None)
    assert X.play_command(args) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert [n["pitch"] for n in rep["notes"]] == ["F5", "G5"]
    for n in rep["notes"]:
        assert set(n) >= {"pitch", "planned_onset_s", "onset_s", "impact_speed_mps", "played"}
        assert n["played"] and abs(n["onset_s"] - n["planned_onset_s"]) < 0.010
        assert n["impact_speed_mps"] == pytest.approx(n["planned_speed_mps"], rel=0.2)
    assert rep["summary"]["extra_strikes"] == 0
    with wave.open(str(tmp_path / "s.wav")) as w:
        assert (w.getnchannels(), w.getsampwidth(), w.getframerate()) == (1, 2, 44100)
        sig = np.frombuffer(w.readframes(w.getnframes()), "<i2").astype(float)
    # the first strike's sound starts at its detected onset, at F5's pitch
    i0 = int(round(rep["notes"][0]["onset_s"] * 44100))
    assert np.all(sig[:i0 - 1] == 0) and np.max(np.abs(sig[i0:i0 + 100])) > 0
    seg = sig[i0:i0 + 8192] * np.hanning(8192)
    f = np.fft.rfftfreq(8192, 1 / 44100)[np.argmax(np.abs(np.fft.rfft(seg)))]
    assert f == pytest.approx(X.pitch_frequency(77), abs=44100 / 8192)


def test_a_song_derived_from_a_bundled_one_plays_one_track_of_a_midi_file(tmp_path, capsys):
    # xylophone_mary.yaml's bars, ball and tempo_scale 1.3; its notes replaced by the melody track
    # of a two-track file at 60 beats per minute: 1.3 s per note, as Mary's
    from magman_drake.cli import main

    melody = [72, 76, 79]
    _two_track_midi(tmp_path / "tw.mid", melody=melody, bass=[48, 52], tempo_us=1_000_000)
    path = tmp_path / "twinkle.yaml"
    path.write_text(f"base: {ROOT / MARY}\nsong: {{name: Twinkle, notes: null, midi: tw.mid, midi_track: 1}}\n"
                    "xylophone: {tail_s: 0.3}\n")
    sc, inst, song = X.load_song_scenario(str(path))
    assert [n.pitch for n in song.notes] == melody and song.tempo_scale == 1.3 and sc.num_balls == 1
    assert main(["play", str(path), "--report", str(tmp_path / "r.json")]) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["summary"]["played"] == rep["summary"]["notes"] == 3 and rep["summary"]["extra_strikes"] == 0
    assert [n["pitch"] for n in rep["notes"]] == ["C5", "E5", "G5"]
    planned = [n["planned_onset_s"] for n in rep["notes"]]
    assert np.diff(planned) == pytest.approx([1.3, 1.3], abs=0.005)  # one beat of 1 s, times 1.3
    for n in rep["notes"]:
        assert abs(n["onset_s"] - n["planned_onset_s"]) < X.ONSET_TOLERANCE_S
    assert "Twinkle" in capsys.readouterr().err


def test_synthesize_amplitude_follows_speed():
    sig = X.synthesize([(0.1, 440.0, 0.05), (1.0, 440.0, 0.1)], 2.0, speed_ref_mps=1.0)
    a1 = np.max(np.abs(sig[int(0.1 * 44100):int(0.11 * 44100)]))
    a2 = np.max(np.abs(sig[int(1.0 * 44100):int(1.01 * 44100)]))
    tail1 = 0.05 * np.exp(-0.9 / 0.4)  # the first tone's decay under the second
    assert a2 / a1 == pytest.approx((0.1 + tail1) / 0.05, rel=0.05)


# ---------------------------------------------------------------------------
# strikes detected from a hardware log (camera positions only)

def _bounce_log(tc, vc, e, a, x, y_plane=0.2, t_end=1.6, h=0.01, d_max=None):
    """One ball along y: braked at a [m/s^2] towards the strike plane, contact at tc with speed vc,
    rebound -e vc (still braked).  With d_max it turns back d_max short of the plane instead (no contact)."""
    t = np.arange(0.0, t_end, h)
    tau = t - tc
    if d_max is None:
        y = np.where(tau < 0, y_plane + vc * tau - 0.5 * a * tau ** 2, y_plane - e * vc * tau - 0.5 * a * tau ** 2)
    else:  # a smooth turn: y = y_plane + d_max - 0.5 k tau^2
        y = y_plane + d_max - 0.5 * 2.0 * tau ** 2
    return t, np.stack([np.full_like(t, x), y], axis=-1)[:, None, :]


def test_detect_strikes_closed_form_bounce():
    inst = X.parse_xylophone(BARS, Platform(), "t.yaml")
    rb = Platform().ball_radius
    # constant speed: the line fits are exact
    t, p = _bounce_log(0.8537, 0.12, 0.6, 0.0, 0.075)
    (s,) = X.detect_strikes(t, p, inst.bars, rb)
    assert s.time_s == pytest.approx(0.8537, abs=1e-9) and s.speed_mps == pytest.approx(0.12, abs=1e-9)
    assert (s.ball, inst.bars[s.bar].name) == (0, "F5") and s.position == pytest.approx([0.075, 0.2], abs=1e-9)
    # the delay of the camera comes off the onset
    (s,) = X.detect_strikes(t, p, inst.bars, rb, delay_s=0.004)
    assert s.time_s == pytest.approx(0.8497, abs=1e-9)
    # braked (0.2 m/s^2, the planned braking force / m_eff): onset within 0.3 ms, the speed is the
    # approach fit window's mean, at most a * 3 samples above the impact speed
    for tc in (0.8501, 0.8537, 0.8599):
        t, p = _bounce_log(tc, 0.12, 0.6, 0.2, 0.075)
        (s,) = X.detect_strikes(t, p, inst.bars, rb)
        assert abs(s.time_s - tc) < 3e-4
        assert 0.12 <= s.speed_mps <= 0.12 + 0.2 * 0.03
    # a late camera: the hardware block repeats the last measurement; repeats hold no information
    t, p = _bounce_log(0.8537, 0.12, 0.6, 0.0, 0.075)
    i = np.searchsorted(t, 0.8537)
    p[i - 2:i] = p[i - 3]  # the two samples before the contact repeat the one before them
    (s,) = X.detect_strikes(t, p, inst.bars, rb)
    assert s.time_s == pytest.approx(0.8537, abs=1e-9) and s.speed_mps == pytest.approx(0.12, abs=1e-9)
    (s,) = X.detect_strikes(t, p, inst.bars, rb, drop_repeats=False)
    assert abs(s.time_s - 0.8537) > 1e-3  # taken at face value, the stalled samples bend the fit
    # camera noise 0.1 mm: still one strike, onset within 2 ms
    rng = np.random.default_rng(1)
    t, p = _bounce_log(0.8537, 0.08, 0.6, 0.2, 0.025)
    for _ in range(5):
        (s,) = X.detect_strikes(t, p + rng.normal(0, 1e-4, p.shape), inst.bars, rb)
        assert abs(s.time_s - 0.8537) < 2e-3 and s.speed_mps == pytest.approx(0.08, abs=0.01)
        assert inst.bars[s.bar].name == "D5"


def test_detect_strikes_ignores_turns_short_of_the_bar_and_bounces_beside_it():
    inst = X.parse_xylophone(BARS, Platform(), "t.yaml")
    rb = Platform().ball_radius
    t, p = _bounce_log(0.85, 0.12, 0.6, 0.0, 0.075, d_max=-0.008)  # turns 8 mm short
    assert X.detect_strikes(t, p, inst.bars, rb) == []
    t, p = _bounce_log(0.85, 0.12, 0.6, 0.0, 0.195)  # off the plate bound beyond the last bar (C6 ends at 0.186)
    assert X.detect_strikes(t, p, inst.bars, rb) == []
    # two balls, one strike each, from a log dict (the measured positions)
    t, p1 = _bounce_log(0.5, 0.1, 0.6, 0.0, 0.0)
    _, p2 = _bounce_log(1.2, 0.15, 0.6, 0.0, 0.15)
    log = {"t": t, "measured": np.concatenate([p1, p2], axis=1)}
    got = X.strikes_from_log(log, inst, Platform())
    assert [(s.ball, inst.bars[s.bar].name) for s in got] == [(0, "C5"), (1, "B5")]
    assert [s.time_s for s in got] == pytest.approx([0.5, 1.2], abs=1e-9)


def test_realtime_run_closes_the_session_on_every_path(monkeypatch):
    # the real-time run that play uses: the process settings hold during the run and are
    # restored after it, and the session is closed, however the run ends
    import gc
    import sys

    from magman_drake.realtime import realtime_process, run_realtime

    class Session:
        closed = 0

        def close(self):
            Session.closed += 1
            return True

    loop = types.SimpleNamespace(hardware_session=Session())
    switch = sys.getswitchinterval()

    def fail(loop, duration, realtime_rate=0.0):
        assert realtime_rate == 1.0 and sys.getswitchinterval() == pytest.approx(5e-4) and gc.get_freeze_count() > 0
        raise KeyboardInterrupt

    monkeypatch.setattr("magman_drake.realtime.run_closed_loop", fail)
    end = run_realtime(loop, 1.0, say=lambda s: None)
    assert isinstance(end.error, KeyboardInterrupt) and end.exit_status == 130
    assert Session.closed == 1 and sys.getswitchinterval() == switch and gc.get_freeze_count() == 0
    monkeypatch.setattr("magman_drake.realtime.run_closed_loop", lambda loop, duration, realtime_rate=0.0: {"t": np.zeros(1)})
    end = run_realtime(loop, 1.0, say=lambda s: None)
    assert "t" in end.log and end.error is None and Session.closed == 2
    with pytest.raises(RuntimeError):  # the context manager alone restores on an exception too
        with realtime_process(say=lambda s: None):
            assert sys.getswitchinterval() == pytest.approx(5e-4)
            raise RuntimeError
    assert sys.getswitchinterval() == switch and gc.get_freeze_count() == 0


def test_detect_strikes_uses_per_sample_frame_ages():
    # frames of irregular age (a stalling camera): with the ages the fit sees the capture times
    inst = X.parse_xylophone(BARS, Platform(), "t.yaml")
    t = np.arange(0.0, 1.6, 0.01)
    age = 0.005 + 0.009 * (np.sin(7.0 * t) > 0.3)  # 5 or 14 ms old (capture times still increase)
    tc, vc = 0.8537, 0.12
    cap = t - age
    y = np.where(cap < tc, 0.2 + vc * (cap - tc), 0.2 - 0.6 * vc * (cap - tc))
    p = np.stack([np.full_like(t, 0.075), y], axis=-1)[:, None, :]
    (s,) = X.detect_strikes(t, p, inst.bars, Platform().ball_radius, sample_delay_s=age)
    assert s.time_s == pytest.approx(tc, abs=1e-9) and s.speed_mps == pytest.approx(vc, abs=1e-9)


def test_log_sample_holds_the_measurement_made_lead_before_the_tick():
    # What sample_ages relies on: with the hardware block's measurement update at
    # n T - lead, a logger publishing at n T holds that measurement; and an update at n T
    # itself would only reach the other updates of n T one period later.
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder, LeafSystem
    from pydrake.systems.primitives import LogVectorOutput

    from magman_drake.demos.xylophone import sample_ages

    class Stamp(LeafSystem):
        def __init__(self, offset):
            super().__init__()
            self.s = self.DeclareDiscreteState(1)
            self.DeclarePeriodicDiscreteUpdateEvent(0.01, offset, self.upd)
            self.DeclareStateOutputPort("y", self.s)

        def upd(self, ctx, ds):
            ds.get_mutable_vector(self.s).SetFromVector([ctx.get_time()])

    for offset, lag in ((0.009, 0.001), (0.0, 0.01)):
        b = DiagramBuilder()
        s = b.AddSystem(Stamp(offset))
        lg = LogVectorOutput(s.get_output_port(), b, 0.01)
        sim = Simulator(b.Build())
        sim.Initialize()
        sim.AdvanceTo(0.05)
        log = lg.FindLog(sim.get_context())
        np.testing.assert_allclose(log.data()[0, 1:], log.sample_times()[1:] - lag, atol=1e-12)

    class Session:
        frame_ages = [(0.009, 0.004), (0.019, 0.006), (0.029, 0.008)]

    ages = sample_ages(Session(), np.array([0.01, 0.02, 0.03]), 0.001)
    np.testing.assert_allclose(ages, [0.005, 0.007, 0.009])


def test_strikes_from_the_camera_frames_on_the_loop_clock_and_the_truth_on_the_same_clock():
    """HardwareSession keeps every frame (capture time on time.monotonic, positions) and the
    monotonic time of each measurement update; the loop clock is monotonic minus the smallest
    update delay (updates run late, never early).  A bounce seen in the frames is found at its
    loop time, and the emulator's true strike is put on the same clock."""
    from types import SimpleNamespace

    from magman_drake.demos.xylophone.runner import camera_strikes, truth_strikes
    from magman_drake.hardware.block import HardwareSession

    inst = X.parse_xylophone(BARS, Platform(), "t.yaml")
    session = HardwareSession.__new__(HardwareSession)  # only the clock and the frame history
    base = 5000.0  # time.monotonic at loop time 0 [s]
    late = np.array([0.0003, 0.0, 0.0021, 0.0007])  # how late each update ran [s]
    session.update_clock = [(t, base + t + d) for t, d in zip([0.009, 0.019, 0.029, 0.039], late)]
    assert session.loop_clock_offset_s() == pytest.approx(base)
    tc, vc = 0.5, 0.12  # the bounce [s, loop time], approach speed [m/s]
    t_cap = np.arange(0.3, 0.7, 0.01) + 0.0037  # frames, not on the loop's grid
    y = np.where(t_cap < tc, 0.2 + vc * (t_cap - tc), 0.2 - 0.6 * vc * (t_cap - tc))
    hist = [(base + t, np.array([[0.075, yy]])) for t, yy in zip(t_cap, y)]
    session.camera = SimpleNamespace(history=hist)
    (s,) = camera_strikes(session, inst, Platform())
    assert s.time_s == pytest.approx(tc, abs=1e-9) and s.speed_mps == pytest.approx(vc, abs=1e-9)
    emulator = SimpleNamespace(bar_strikes=[(base + 0.5, 0, 2, 0.12)], t_first_set=base + 0.0025)
    assert truth_strikes(emulator, 5e-4, session.loop_clock_offset_s())[0].time_s == pytest.approx(0.5)
    assert truth_strikes(emulator, 5e-4)[0].time_s == pytest.approx(0.5 - 0.002)  # the first-packet rule
    session.camera = SimpleNamespace(history=[])
    assert camera_strikes(session, inst, Platform()) is None
