"""The performance as sound: a decaying tone per strike, written as a 16-bit mono WAV."""

import math
import wave

import numpy as np

from magman_drake.atomic import atomic_path
from magman_drake.model.bars import Strike

SAMPLE_RATE_HZ = 44100


def synthesize(strikes, duration_s: float, sample_rate: int = SAMPLE_RATE_HZ, speed_ref_mps: float = 0.2,
               decay_s: float = 0.4) -> np.ndarray:
    """Mono signal in [-1, 1] of ``duration_s`` [s] at ``sample_rate`` [Hz]: per strike (time_s [s],
    frequency_hz [Hz], speed_mps [m/s]) a decaying tone
    a (sin 2 pi f t + 0.25 exp(-t/tau) sin 2 pi 3f t) exp(-t / decay), a = speed / speed_ref, tau = 0.3 decay.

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
    """16-bit mono PCM WAV of ``signal`` in [-1, 1] at ``sample_rate`` [Hz] (written atomically)."""
    pcm = np.clip(np.round(np.asarray(signal) * 32767.0), -32768, 32767).astype("<i2")
    with atomic_path(path) as tmp:
        with wave.open(tmp, "wb") as w:
            w.setnchannels(1)
            w.setsampwidth(2)
            w.setframerate(int(sample_rate))
            w.writeframes(pcm.tobytes())
    return str(path)


def render_strikes_wav(path: str, strikes: list[Strike], inst, duration_s: float) -> str:
    """The performance as a WAV: one tone per strike at its bar's pitch, loudness from its speed
    (relative to the instrument's fastest), ``duration_s`` [s] plus 1 s to ring out."""
    events = [(s.time_s, inst.bars[s.bar].frequency_hz, s.speed_mps) for s in strikes]
    return write_wav(path, synthesize(events, duration_s + 1.0, speed_ref_mps=inst.speed_range_mps[1]))
