"""The xylophone's errors: one line each, reported by ``magman`` like every MagmanError."""

from magman_drake.errors import MagmanError


class XylophoneError(MagmanError):
    """A song that cannot be played or a bad xylophone/song section (one line)."""


class MidiError(XylophoneError):
    """A MIDI file that cannot be read (one line naming the file)."""
