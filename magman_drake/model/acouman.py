"""The AcouMan platform model (platforms.md section 3): an array of 40 kHz ultrasonic transducers
pushing a floating ball with a focused pressure point.

Two layers:

* the acoustic field (the package's, 3.3): transducer k, a piston of radius a at a_k in the
  array plane, gives at a point r at distance z from that plane the complex pressure amplitude
  m_k(r) = (P0 / d_k) D(k a sin theta_k) exp(j k d_k), D(u) = 2 J1(u) / u, d_k = |r - a_k|; with
  phases phi the pressure is p(r) = sum_k m_k(r) exp(j phi_k) [Pa]
  (:meth:`AcouMan.transfer`, :meth:`AcouMan.pressure`);
* the lab's way of pushing a 4 mm floating ball, model A (3.4a, aa4cc/AcouMan): a force F on the
  ball is made by one pressure point at r_p = r - (R + gap) F / |F| of amplitude
  P = P_c |F| + P_off (P <= P_max, so |F| <= (P_max - P_off) / P_c = 13.7 uN).  Read the other way
  round, a pressure point (x_p, y_p) of amplitude P pushes the ball at r with
  F = (P - P_off) / P_c (r - r_p) / |r - r_p|: the force model of :class:`AcouPush`, whose inputs
  are the balls' pressure points.  The phases that make the points are the allocation's
  (:mod:`~magman_drake.model.acou_allocation`).

Identified dynamics per axis (3.5): x'' = -drag x' + gain F, sampled every 20 ms, the position
measured 80 ms late.  Pure NumPy/SciPy, SI units.
"""

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from scipy.special import j1


@dataclass
class AcouManParams:
    """Constants of AcouMan; defaults are DistCtrl4DistMan.jl's (field) and aa4cc/AcouMan's (model A)."""

    yaml_tag: ClassVar[str] = "AcouMan"  # selects it in a typed variant: platform: !AcouMan {...}

    transducer_rows: int = 8  # along y
    transducer_cols: int = 8  # along x
    transducer_pitch_m: float = 0.010
    transducer_origin_m: list[float] = field(default_factory=lambda: [0.0, 0.0])
    transducer_radius_m: float = 5e-3
    source_strength_pa_m: float = 5.0  # P0
    frequency_hz: float = 40e3
    sound_speed_m_s: float = 343.0
    # the distance of the pressure points' plane from the array (only its square enters)
    point_distance_m: float = 0.065
    # the package adds 1e-6 to sin(theta) (src/AcouMan.jl:L24), kept to reproduce its numbers
    sin_theta_offset: float = 1e-6
    # model A (ball on water): force -> pressure point
    ball_radius_m: float = 4e-3
    push_gap_m: float = 1.5e-3
    pressure_per_force_pa_per_n: float = 1.3065e8
    pressure_offset_pa: float = 709.08
    max_pressure_pa: float = 2500.0
    # two pressure points closer than this disturb each other (the package's 3.5 dx)
    min_point_separation_m: float = 0.035
    # identified dynamics x'' = -drag x' + gain F (ball on water, BOW/stateSpace.mat)
    drag_per_s: float = 1.9286
    force_gain_per_kg: float = 4347.8
    control_period_s: float = 0.02
    measurement_delay_s: float = 0.08


class AcouMan:
    """The transducer array and its pressure field (the package's piston model)."""

    def __init__(self, params: AcouManParams | None = None):
        self.params = p = params if params is not None else AcouManParams()
        if p.transducer_rows < 1 or p.transducer_cols < 1 or not p.transducer_pitch_m > 0:
            raise ValueError("the transducer array needs rows, cols >= 1 and a pitch > 0")
        if not p.max_pressure_pa > p.pressure_offset_pa >= 0 or not p.pressure_per_force_pa_per_n > 0:
            raise ValueError("model A needs max_pressure_pa > pressure_offset_pa >= 0 and pressure_per_force_pa_per_n > 0")
        if not p.point_distance_m > 0 or not p.transducer_radius_m > 0 or not p.frequency_hz > 0:
            raise ValueError("point_distance_m, transducer_radius_m and frequency_hz must be > 0")
        ii, jj = np.meshgrid(np.arange(p.transducer_cols), np.arange(p.transducer_rows))
        self.transducer_positions = np.asarray(p.transducer_origin_m, dtype=float) + p.transducer_pitch_m * np.column_stack(
            [ii.ravel(), jj.ravel()])
        self.wavenumber = 2.0 * np.pi * p.frequency_hz / p.sound_speed_m_s  # [1/m]

    @property
    def num_transducers(self) -> int:
        return self.transducer_positions.shape[0]

    def transfer(self, points, transducers=None) -> np.ndarray:
        """(M, K') complex [Pa]: m_k at the pressure points ``points`` (M, 2) [m] (in the points'
        plane) for the transducers ``transducers`` (indices; all: None)."""
        p = self.params
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        ap = self.transducer_positions if transducers is None else self.transducer_positions[transducers]
        rho = np.linalg.norm(pts[:, None, :] - ap[None], axis=-1)  # lateral distance (M, K)
        d = np.sqrt(rho * rho + p.point_distance_m ** 2)
        u = self.wavenumber * p.transducer_radius_m * (rho / d + p.sin_theta_offset)
        directivity = np.where(u > 1e-8, 2.0 * j1(u) / np.where(u > 1e-8, u, 1.0), 1.0)
        return p.source_strength_pa_m / d * directivity * np.exp(1j * self.wavenumber * d)

    def pressure(self, points, phases) -> np.ndarray:
        """(M,) complex [Pa]: the pressure amplitude at ``points`` (M, 2) [m] of all transducers at
        ``phases`` (K,) [rad] (a NaN phase is a transducer switched off)."""
        phases = np.asarray(phases, dtype=float)
        if phases.shape != (self.num_transducers,):
            raise ValueError(f"expected {self.num_transducers} phases, got shape {phases.shape}")
        e = np.exp(1j * np.nan_to_num(phases))
        e[np.isnan(phases)] = 0.0
        return self.transfer(points) @ e

    def max_pressure(self, points) -> np.ndarray:
        """(M,) [Pa]: the largest |p| at each point alone, sum_k |m_k| (every transducer focused on it)."""
        return np.abs(self.transfer(points)).sum(axis=1)

    def acceleration(self, velocity, force) -> np.ndarray:
        """[m/s^2]: the identified dynamics x'' = -drag x' + gain F (per axis) for velocities [m/s] and forces [N]."""
        p = self.params
        return -p.drag_per_s * np.asarray(velocity, dtype=float) + p.force_gain_per_kg * np.asarray(force, dtype=float)


class AcouPush:
    """Model A as a force model of the balls' pressure points (the planner's view of AcouMan).

    Inputs, per ball m: the pressure point (x_p, y_p) [m] and its amplitude P [Pa], stacked as
    ``v[3 m : 3 m + 3]`` (K = 3 M); the force on ball m at r_m is
    F_m = (P_m - P_off) / P_c (r_m - r_p,m) / |r_m - r_p,m| (its own point only: the points are
    kept ``min_point_separation_m`` apart).  Admissible: P in [P_off, P_max], the points free.
    Nonlinear in the inputs; planned in the disc |F| <= :attr:`max_lateral_force_n` and inverted
    exactly by :meth:`inputs_for` (the lab's forceToPressure); the phases of the transducers that
    make the points are :class:`~magman_drake.model.acou_allocation.PushAllocator`'s.

    The interface's actuators are the transducers (:attr:`actuator_positions` (64, 2)), which do
    not correspond one to one to the inputs here (see model/force_model.py).
    """

    linear_in_inputs = False

    def __init__(self, array: AcouMan, num_balls: int):
        if num_balls < 1:
            raise ValueError("AcouPush needs at least one ball")
        self.array = array
        self.num_balls = int(num_balls)
        p = array.params
        self.max_lateral_force_n = (p.max_pressure_pa - p.pressure_offset_pa) / p.pressure_per_force_pa_per_n

    @property
    def num_inputs(self) -> int:
        """K = 3 M: (x_p, y_p, P) per ball."""
        return 3 * self.num_balls

    @property
    def actuator_positions(self) -> np.ndarray:
        """(64, 2) [m]: the transducer centres (the physical actuators, not one per input)."""
        return self.array.transducer_positions

    @property
    def input_lower(self) -> np.ndarray:
        """(K,): points free, P >= P_off (zero force)."""
        return np.tile([-np.inf, -np.inf, self.array.params.pressure_offset_pa], self.num_balls)

    @property
    def input_upper(self) -> np.ndarray:
        """(K,): points free, P <= P_max."""
        return np.tile([np.inf, np.inf, self.array.params.max_pressure_pa], self.num_balls)

    def _split(self, r, v):
        r = np.atleast_2d(np.asarray(r, dtype=float))
        v = np.asarray(v, dtype=float)
        if r.shape != (self.num_balls, 2) or v.shape != (self.num_inputs,):
            raise ValueError(f"expected r ({self.num_balls}, 2) and v ({self.num_inputs},), got {r.shape} and {v.shape}")
        v = v.reshape(self.num_balls, 3)
        d = r - v[:, :2]
        n = np.linalg.norm(d, axis=1)
        if np.any(n <= 0):
            raise ValueError("a pressure point sits at its ball's centre (the push direction is undefined)")
        p = self.array.params
        return d / n[:, None], n, (v[:, 2] - p.pressure_offset_pa) / p.pressure_per_force_pa_per_n

    def force(self, r, v) -> np.ndarray:
        """(M, 2) [N]: model A's push of each ball at ``r`` (M, 2) [m] by its pressure point."""
        e, _, f = self._split(r, v)
        return f[:, None] * e

    def force_jacobians(self, r, v):
        """(dF/dr (M, 2, 2) [N/m], dF/dv (M, 2, K) [N/m, N/Pa])."""
        e, n, f = self._split(r, v)
        M = self.num_balls
        P = (np.eye(2)[None] - e[:, :, None] * e[:, None, :]) / n[:, None, None]  # d e / d r
        Jr = f[:, None, None] * P
        Jv = np.zeros((M, 2, self.num_inputs))
        for m in range(M):
            Jv[m, :, 3 * m:3 * m + 2] = -Jr[m]
            Jv[m, :, 3 * m + 2] = e[m] / self.array.params.pressure_per_force_pa_per_n
        return Jr, Jv

    def actuators_near(self, r, radius):
        """The transducers within ``radius`` [m] of any position in ``r`` (M, 2)."""
        r = np.atleast_2d(np.asarray(r, dtype=float))
        d = np.linalg.norm(self.actuator_positions[None] - r[:, None], axis=-1)
        return np.flatnonzero(np.any(d <= radius, axis=0))

    def lateral_force_bound(self, r, directions: int = 16) -> np.ndarray:
        """(M,) [N]: for each ball at ``r`` (M, 2) [m] alone, the largest force model A reaches in
        every one of ``directions`` directions: its point, R + gap behind, gets at most
        sum_k |m_k| (every transducer focused on it), so |F| <= (min(that, P_max) - P_off) / P_c.
        An upper bound for several balls, which share the transducers."""
        p = self.array.params
        r = np.atleast_2d(np.asarray(r, dtype=float))
        a = 2.0 * np.pi * np.arange(directions) / directions
        e = np.column_stack([np.cos(a), np.sin(a)])
        pts = r[:, None, :] - (p.ball_radius_m + p.push_gap_m) * e[None]  # (M, D, 2)
        top = self.array.max_pressure(pts.reshape(-1, 2)).reshape(r.shape[0], directions)
        P = np.minimum(top, p.max_pressure_pa).min(axis=1)
        return np.maximum(P - p.pressure_offset_pa, 0.0) / p.pressure_per_force_pa_per_n

    def inputs_for(self, r, F, last_direction=None) -> np.ndarray:
        """(K,): the pressure points that push balls at ``r`` (M, 2) [m] with ``F`` (M, 2) [N]
        (the lab's forceToPressure; |F| above the disc is clipped to P_max).  A zero force keeps
        ``last_direction`` (M, 2) (default +x) for the point, at P_off."""
        p = self.array.params
        r = np.atleast_2d(np.asarray(r, dtype=float))
        F = np.atleast_2d(np.asarray(F, dtype=float))
        mag = np.linalg.norm(F, axis=1)
        e = np.tile([1.0, 0.0], (r.shape[0], 1)) if last_direction is None else np.array(last_direction, dtype=float)
        nz = mag > 0
        e[nz] = F[nz] / mag[nz, None]
        pts = r - (p.ball_radius_m + p.push_gap_m) * e
        P = np.minimum(p.pressure_per_force_pa_per_n * mag + p.pressure_offset_pa, p.max_pressure_pa)
        return np.column_stack([pts, P]).ravel()
