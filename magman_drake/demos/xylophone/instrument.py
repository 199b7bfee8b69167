"""The instrument: bars beyond one plate edge, restitution, impact speeds and planning settings
(the ``xylophone:`` section), and the loading of a xylophone scenario."""

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from magman_drake.demos.xylophone.braking import brake_time
from magman_drake.demos.xylophone.errors import XylophoneError
from magman_drake.demos.xylophone.song import parse_song, pitch_frequency, pitch_name, pitch_number
from magman_drake.demos.xylophone.validation import check_keys, check_number, check_vec2
from magman_drake.model.bars import DEFAULT_STIFFNESS_N_PER_M, SIDES, Bar, side_of
from magman_drake.model.platform import Platform

SECTIONS = {"xylophone", "song"}
XYLOPHONE_KEYS = {"edge", "bar_width_m", "bar_depth_m", "bars", "restitution", "speed_range_mps", "rest_depth_m",
                  "lane_margin_m", "lead_in_s", "tail_s", "stiffness_n_per_m", "brake_depth_m", "brake_force_n",
                  "time_estimate"}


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
class Instrument:
    """The bars (sorted along the edge), restitution, impact-speed range [m/s] and planning settings
    (lengths [m], times [s], forces [N]; the ``xylophone:`` keys of the same names)."""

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
    """Validate the ``xylophone:`` section against the platform.  Raises XylophoneError."""
    w = f"{path}: xylophone"
    raw = check_keys(w, raw, XYLOPHONE_KEYS, ("bars",))
    edge = raw.get("edge", "y_max")
    if edge not in SIDES:
        raise XylophoneError(f"{w}.edge: must be one of {', '.join(SIDES)}, got {edge!r}")
    width = check_number(f"{w}.bar_width_m", raw.get("bar_width_m", 0.022), positive=True)
    depth = check_number(f"{w}.bar_depth_m", raw.get("bar_depth_m", 0.03), positive=True)
    bars_raw = raw["bars"]
    if not isinstance(bars_raw, list) or not bars_raw:
        raise XylophoneError(f"{w}.bars: expected a non-empty list of {{pitch, at}} or {{pitch, min, max}}")
    bars = [_parse_bar(f"{w}.bars[{j}]", b, edge, width, depth, platform) for j, b in enumerate(bars_raw)]
    inst = Instrument(bars=_sorted_bars(w, bars, 1 if edge.startswith("x") else 0), edge=edge)
    _parse_settings(w, raw, inst, platform)
    return inst


def _parse_bar(bw: str, b, edge: str, width: float, depth: float, platform: Platform) -> Bar:
    """One ``bars:`` entry ``{pitch, at}`` (centre along the edge [m], ``width`` x ``depth`` [m]) or
    ``{pitch, min, max}`` (a rectangle [m]); its face must be at the plate bound + r_ball."""
    b = check_keys(bw, b, {"pitch", "at", "min", "max"}, ("pitch",))
    rb = platform.ball_radius
    axis_n = 0 if edge.startswith("x") else 1
    axis_t = 1 - axis_n
    upper = edge.endswith("max")
    bound = platform.plate_max[axis_n] if upper else platform.plate_min[axis_n]
    pitch = pitch_number(b["pitch"], f"{bw}.pitch")
    if "at" in b:
        if "min" in b or "max" in b:
            raise XylophoneError(f"{bw}: give either at or min/max, not both")
        at = check_number(f"{bw}.at", b["at"])
        lo, hi = np.zeros(2), np.zeros(2)
        lo[axis_t], hi[axis_t] = at - width / 2, at + width / 2
        if upper:
            lo[axis_n], hi[axis_n] = bound + rb, bound + rb + depth
        else:
            lo[axis_n], hi[axis_n] = bound - rb - depth, bound - rb
    else:
        if "min" not in b or "max" not in b:
            raise XylophoneError(f"{bw}: give at (position along the edge) or both min and max")
        lo, hi = check_vec2(f"{bw}.min", b["min"]), check_vec2(f"{bw}.max", b["max"])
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
    return Bar(pitch_name(pitch), pitch, pitch_frequency(pitch), lo, hi, side)


def _sorted_bars(w: str, bars: list[Bar], axis_t: int) -> list[Bar]:
    """The bars sorted along the edge (coordinate ``axis_t``); each pitch once, no two overlapping."""
    seen = {}
    for j, b in enumerate(bars):
        if b.pitch in seen:
            raise XylophoneError(f"{w}.bars[{j}]: pitch {b.name} already used by bars[{seen[b.pitch]}]")
        seen[b.pitch] = j
    bars = sorted(bars, key=lambda b: b.center[axis_t])
    for a, b in zip(bars, bars[1:]):
        if a.max[axis_t] > b.min[axis_t]:
            raise XylophoneError(f"{w}.bars: {a.name} and {b.name} overlap")
    return bars


def _parse_settings(w: str, raw: dict, inst: Instrument, platform: Platform) -> None:
    """The section's scalar settings into ``inst`` (restitution, speeds, depths, times, forces)."""
    inst.restitution = check_number(f"{w}.restitution", raw.get("restitution", inst.restitution), positive=True)
    if inst.restitution > 1:
        raise XylophoneError(f"{w}.restitution: must be in (0, 1], got {inst.restitution}")
    if "speed_range_mps" in raw:
        sr = raw["speed_range_mps"]
        if not isinstance(sr, (list, tuple)) or len(sr) != 2:
            raise XylophoneError(f"{w}.speed_range_mps: expected [slowest, fastest] in m/s, got {sr!r}")
        lo_s = check_number(f"{w}.speed_range_mps[0]", sr[0], positive=True)
        hi_s = check_number(f"{w}.speed_range_mps[1]", sr[1], positive=True)
        if hi_s < lo_s:
            raise XylophoneError(f"{w}.speed_range_mps: {hi_s} < {lo_s}")
        inst.speed_range_mps = (lo_s, hi_s)
    for key in ("rest_depth_m", "stiffness_n_per_m"):
        if key in raw:
            setattr(inst, key, check_number(f"{w}.{key}", raw[key], positive=True))
    for key in ("lane_margin_m", "tail_s", "brake_depth_m", "brake_force_n"):
        if key in raw:
            setattr(inst, key, check_number(f"{w}.{key}", raw[key], nonneg=True))
    if raw.get("lead_in_s") is not None:
        inst.lead_in_s = check_number(f"{w}.lead_in_s", raw["lead_in_s"], nonneg=True)
    if "time_estimate" in raw:
        te = check_keys(f"{w}.time_estimate", raw["time_estimate"],
                        {f.name for f in dataclasses.fields(TimeEstimate)})
        inst.estimate = TimeEstimate(**{k: check_number(f"{w}.time_estimate.{k}", v, nonneg=True)
                                        for k, v in te.items()})
    axis_n = 1 - inst.tangent_axis
    span = platform.plate_max[axis_n] - platform.plate_min[axis_n]
    if inst.rest_depth_m >= span:
        raise XylophoneError(f"{w}.rest_depth_m: {inst.rest_depth_m} m is deeper than the plate ({span:.3f} m)")
    if inst.brake_depth_m >= inst.rest_depth_m:
        raise XylophoneError(f"{w}.brake_depth_m: {inst.brake_depth_m} m must be less than rest_depth_m "
                             f"({inst.rest_depth_m} m): the ball brakes between its rest point and the strike")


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
