"""DEPMan as a :class:`~magman_drake.model.force_set_platform.ForceSetPlatform`: particles at a
fixed height over the electrode array, overdamped (x' = mu F), planned in the lateral-force disc
the phase allocation reaches, their phases found per knot and per tick by
:class:`~magman_drake.model.dep_allocation.DepAllocator` (warm-started).  SI units.
"""

from __future__ import annotations

import numpy as np

from magman_drake.model.dep_allocation import DepAllocator
from magman_drake.model.depman import DepMan, DepManParams
from magman_drake.model.force_set_platform import InputAllocation, ObjectDynamics

# The workspace keeps the particles' centres this many pitches inside the outer electrodes' centres:
# the lateral-force disc (DepManParams.max_lateral_force_n) was measured over that region.
WORKSPACE_INSET_PITCHES = 2.0


class DepManAllocator:
    """Phases for lateral forces (the interface's allocator around :class:`DepAllocator`)."""

    def __init__(self, model: DepMan, seed: int = 0):
        self.model = model
        self.allocator = DepAllocator(model, seed=seed)

    def solve(self, r, F, warm_start=None) -> InputAllocation:
        a = self.allocator.solve(r, F, warm_start)
        return InputAllocation(inputs=a.phases, force=a.force[:, :2].copy(), success=a.success,
                               detail={"vertical_force_n": a.force[:, 2].copy(),
                                       "relative_error": a.relative_error.copy()})


class DepManPlatform:
    """DEPMan's electrodes, particles and allocation behind the force-set interface."""

    name = "DEPMan"
    input_label = "electrode phase [rad]"
    display_unit = (1e-6, "um")
    actuator_shape = "square"

    def __init__(self, params: DepManParams | None = None):
        self.params = p = params if params is not None else DepManParams()
        self.model = DepMan(p)
        self._dynamics = ObjectDynamics(order=1, gain=float(p.mobility_m_per_n_s))
        pos = self.model.actuator_positions
        inset = WORKSPACE_INSET_PITCHES * p.electrode_pitch_m
        self._lo = pos.min(axis=0) + inset
        self._hi = pos.max(axis=0) - inset
        if np.any(self._hi <= self._lo):
            raise ValueError(f"a {p.electrode_cols} x {p.electrode_rows} electrode array leaves no workspace "
                             f"{WORKSPACE_INSET_PITCHES:g} pitches inside its outer electrodes")

    @property
    def force_model(self) -> DepMan:
        return self.model

    @property
    def dynamics(self) -> ObjectDynamics:
        return self._dynamics

    @property
    def control_period_s(self) -> float:
        return float(self.params.control_period_s)

    @property
    def measurement_delay_s(self) -> float:
        return 0.0

    @property
    def object_radius_m(self) -> float:
        return float(self.params.particle_radius_m)

    @property
    def min_separation_m(self) -> float:
        """[m]: DepManParams.min_separation_m (at least two radii): where the force disc holds."""
        return max(float(self.params.min_separation_m), 2.0 * self.object_radius_m)

    @property
    def max_lateral_force_n(self) -> float:
        return self.model.max_lateral_force_n

    @property
    def workspace_min(self) -> np.ndarray:
        return self._lo.copy()

    @property
    def workspace_max(self) -> np.ndarray:
        return self._hi.copy()

    @property
    def actuator_positions(self) -> np.ndarray:
        return self.model.actuator_positions

    @property
    def actuator_size_m(self) -> float:
        return 0.8 * float(self.params.electrode_pitch_m)

    def make_allocator(self, num_objects: int, seed: int = 0) -> DepManAllocator:
        return DepManAllocator(self.model, seed=seed)

    def plan_constants(self) -> dict:
        """The particles' height [m] and the electrodes' amplitude [V]: what the phases' force depends on."""
        return {"height_m": float(self.params.height_m), "amplitude_v": float(self.params.amplitude_v)}

    def input_force(self, r, inputs, detail=None) -> np.ndarray:
        """(M, 2) [N]: the lateral DEP force of the phases ``inputs`` (K,) [rad] at ``r`` (M, 2)."""
        return self.model.force(r, inputs)
