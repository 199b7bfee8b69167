"""AcouMan as a :class:`~magman_drake.model.force_set_platform.ForceSetPlatform`: floating balls
pushed by model A's pressure points (platforms.md 3.4a), x'' = -drag x' + gain F, planned in the
disc |F| <= 13.7 uN, each knot's and tick's force turned into a pressure point behind the ball and
the 64 transducers' phases that make it (:class:`~magman_drake.model.acou_allocation.PushAllocator`,
warm-started).  The sensor reports positions ``measurement_delay_s`` (80 ms) late.  SI units.
"""

from __future__ import annotations

import numpy as np

from magman_drake.model.acou_allocation import PressureAllocator, PushAllocator
from magman_drake.model.acouman import AcouMan, AcouManParams, AcouPush
from magman_drake.model.force_set_platform import InputAllocation, ObjectDynamics

# The workspace keeps the balls' centres this many pitches inside the outer transducers' centres.
WORKSPACE_INSET_PITCHES = 1.0


class AcouManAllocator:
    """Forces -> pressure points -> transducer phases (the interface's allocator around
    :class:`PushAllocator`); ``detail['pressure_points']`` (M, 3) [m, m, Pa] are the points asked for."""

    def __init__(self, array: AcouMan, num_objects: int, seed: int = 0):
        self.push = AcouPush(array, num_objects)
        self.allocator = PushAllocator(self.push, PressureAllocator(array, seed=seed))

    def solve(self, r, F, warm_start=None) -> InputAllocation:
        a = self.allocator.solve(r, F, warm_start)
        points = a.inputs.reshape(-1, 3).copy()
        return InputAllocation(inputs=a.phases, force=a.force, success=a.success,
                               detail={"pressure_points": points, "pressure_pa": a.pressure.pressure.copy()})


class AcouManPlatform:
    """AcouMan's transducer array, model A and its allocation behind the force-set interface."""

    name = "AcouMan"
    input_label = "transducer phase [rad]"
    display_unit = (1e-3, "mm")
    actuator_shape = "disc"

    def __init__(self, params: AcouManParams | None = None):
        self.params = p = params if params is not None else AcouManParams()
        self.array = AcouMan(p)
        self._dynamics = ObjectDynamics(order=2, gain=float(p.force_gain_per_kg), drag_per_s=float(p.drag_per_s))
        pos = self.array.transducer_positions
        inset = WORKSPACE_INSET_PITCHES * p.transducer_pitch_m
        self._lo = pos.min(axis=0) + inset
        self._hi = pos.max(axis=0) - inset
        if np.any(self._hi <= self._lo):
            raise ValueError(f"a {p.transducer_cols} x {p.transducer_rows} transducer array leaves no workspace "
                             f"{WORKSPACE_INSET_PITCHES:g} pitch inside its outer transducers")

    def force_model(self, num_objects: int) -> AcouPush:
        """Model A for ``num_objects`` balls (its inputs are the balls' pressure points)."""
        return AcouPush(self.array, num_objects)

    @property
    def dynamics(self) -> ObjectDynamics:
        return self._dynamics

    @property
    def control_period_s(self) -> float:
        return float(self.params.control_period_s)

    @property
    def measurement_delay_s(self) -> float:
        return float(self.params.measurement_delay_s)

    @property
    def object_radius_m(self) -> float:
        return float(self.params.ball_radius_m)

    @property
    def min_separation_m(self) -> float:
        """Two balls' pressure points, each R + gap behind its ball, stay min_point_separation_m apart
        whatever the push directions: the balls' centres 2 (R + gap) more."""
        p = self.params
        return float(p.min_point_separation_m + 2.0 * (p.ball_radius_m + p.push_gap_m))

    @property
    def max_lateral_force_n(self) -> float:
        p = self.params
        return float((p.max_pressure_pa - p.pressure_offset_pa) / p.pressure_per_force_pa_per_n)

    @property
    def workspace_min(self) -> np.ndarray:
        return self._lo.copy()

    @property
    def workspace_max(self) -> np.ndarray:
        return self._hi.copy()

    @property
    def actuator_positions(self) -> np.ndarray:
        return self.array.transducer_positions

    @property
    def actuator_size_m(self) -> float:
        return 2.0 * float(self.params.transducer_radius_m)

    def make_allocator(self, num_objects: int, seed: int = 0) -> AcouManAllocator:
        return AcouManAllocator(self.array, num_objects, seed=seed)

    def plan_constants(self) -> dict:
        """None: the pressure points (input_detail) and the phases say it all."""
        return {}

    def input_force(self, r, inputs, detail=None) -> np.ndarray:
        """(M, 2) [N]: model A's push of the pressure points ``detail['pressure_points']`` (M, 2)
        [m] at the amplitudes the phases ``inputs`` (64,) [rad] make there, on balls at ``r``."""
        if detail is None or "pressure_points" not in detail:
            raise ValueError("AcouMan's force needs the pressure points (detail['pressure_points'])")
        pts = np.asarray(detail["pressure_points"], dtype=float).reshape(-1, 3)[:, :2]
        reached = np.abs(self.array.pressure(pts, inputs))
        return self.force_model(pts.shape[0]).force(r, np.column_stack([pts, reached]).ravel())
