"""Strikes detected from what a real platform has: the logged camera positions.

A strike is a bounce at the strike plane: its onset is the intersection of line fits to the
approach and the rebound, minus the camera delay; the approach line's slope is the impact speed.
"""

from dataclasses import dataclass

import numpy as np

from magman_drake.demos.xylophone.errors import XylophoneError
from magman_drake.model.bars import Bar, Strike

DETECT_TOLERANCE_M = 0.003    # a bounce counts as a strike within this of the strike point along the normal
DETECT_MIN_SPEED_MPS = 0.02   # slowest approach that counts as a strike
DETECT_FIT_SAMPLES = 4        # fresh samples in each of the approach and rebound line fits


@dataclass
class _Side:
    """The bars beyond one plate bound: their indices, normal axis and sign, the strike plane's
    coordinate [m] along the normal and the bars' extents [m] along the edge."""

    idx: list[int]
    axis_n: int
    sign: float
    plane: float
    lo_t: np.ndarray
    hi_t: np.ndarray


def _sides(bars: list[Bar], ball_radius: float) -> list[_Side]:
    groups = {}
    for j, b in enumerate(bars):
        groups.setdefault(b.side, []).append(j)
    out = []
    for idx in groups.values():
        nrm = bars[idx[0]].normal()
        axis_n = int(np.flatnonzero(nrm)[0])
        axis_t = 1 - axis_n
        face = bars[idx[0]].min[axis_n] if nrm[axis_n] > 0 else bars[idx[0]].max[axis_n]
        out.append(_Side(idx, axis_n, float(nrm[axis_n]), face - nrm[axis_n] * ball_radius,
                         np.array([bars[j].min[axis_t] for j in idx]), np.array([bars[j].max[axis_t] for j in idx])))
    return out


def _line_fit(t, d):
    """Least-squares d = a + b t; returns (a, b, residual sum of squares)."""
    A = np.stack([np.ones_like(t), t], axis=1)
    coef, *_ = np.linalg.lstsq(A, d, rcond=None)
    res = d - A @ coef
    return float(coef[0]), float(coef[1]), float(res @ res)


def _fit_bounce(tk, d, i: int, n_fit: int):
    """Approach and rebound lines around the local maximum ``d[i]``: sample ``i`` goes to the side
    that puts the lines' intersection in its interval (else the better fit).  Returns (contact time
    t_c [s], approach slope [m/s], rebound slope [m/s], approach intercept [m]) or None."""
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
    return None if best is None else best[2:]


def _ball_strikes(tk, Pk, k: int, side: _Side, tolerance_m, min_speed_mps, n_fit, delay_s) -> list[Strike]:
    """Ball ``k``'s strikes on the bars of ``side`` from its fresh samples (times tk (S,) [s],
    positions Pk (S, 2) [m])."""
    d = (Pk[:, side.axis_n] - side.plane) * side.sign
    axis_t = 1 - side.axis_n
    out = []
    last = -10 ** 9
    for i in range(n_fit, len(tk) - n_fit):
        if not (d[i] > -tolerance_m and d[i] >= d[i - 1] and d[i] > d[i + 1]):
            continue
        if np.any(d[max(0, i - n_fit):i + n_fit + 1] > d[i]):  # not the window's maximum (noise)
            continue
        fit = _fit_bounce(tk, d, i, n_fit)
        if fit is None:
            continue
        tc, b1, b2, a1 = fit
        if b1 < min_speed_mps or b2 >= 0 or abs(a1 + b1 * tc) > tolerance_m:
            continue
        if i - last <= n_fit:  # one bounce, one strike
            continue
        # the contact point: the ball's position interpolated at tc
        pos = np.array([np.interp(tc, tk, Pk[:, 0]), np.interp(tc, tk, Pk[:, 1])])
        pos[side.axis_n] = side.plane
        gap_t = np.maximum(side.lo_t - pos[axis_t], 0.0) + np.maximum(pos[axis_t] - side.hi_t, 0.0)
        jj = int(np.argmin(gap_t))
        if gap_t[jj] > tolerance_m:  # off the plate bound beside the bars: no strike
            continue
        last = i
        out.append(Strike(float(tc - delay_s), int(k), int(side.idx[jj]), float(b1), pos))
    return out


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
    out = []
    for side in _sides(bars, ball_radius):
        for k in range(P.shape[1]):
            tk, Pk = t - sample_delay, P[:, k]
            if drop_repeats:  # a sample repeating the previous one holds no new frame (a late camera)
                fresh = np.concatenate([[True], np.any(np.diff(Pk, axis=0) != 0, axis=1)])
                tk, Pk = tk[fresh], Pk[fresh]
            out += _ball_strikes(tk, Pk, k, side, tolerance_m, min_speed_mps, n_fit, delay_s)
    out.sort(key=lambda s: s.time_s)
    return out


def strikes_from_log(log: dict, inst, platform, *, source: str = "measured", delay_s: float = 0.0,
                     **kwargs) -> list[Strike]:
    """:func:`detect_strikes` on a closed-loop log: ``source`` ``"measured"`` (the camera's
    positions, ``log["measured"]`` (S, M, 2) [m]) or ``"x_hat"`` (the estimate's positions)."""
    if source == "measured":
        pos = np.asarray(log["measured"], float)
    elif source == "x_hat":
        pos = np.asarray(log["x_hat"], float)[..., [0, 2]]
    else:
        raise XylophoneError(f"strikes_from_log: source must be measured or x_hat, got {source!r}")
    return detect_strikes(log["t"], pos, inst.bars, platform.ball_radius, delay_s=delay_s, **kwargs)
