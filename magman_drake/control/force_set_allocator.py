"""The allocator of a :class:`~magman_drake.model.force_set_platform.ForceSetPlatform` as a Drake
system: every control period, the desired forces at the estimated positions -> the actuator
inputs (DEPMan's electrode phases, AcouMan's transducer phases and pressure points), warm-started
from the last period's inputs (the platform's own allocator, ``platform.make_allocator``).
"""

from __future__ import annotations

import time

import numpy as np
from pydrake.systems.framework import LeafSystem

from magman_drake.model.force_set_platform import DetailLayout
from magman_drake.trajectory import INPUT_DETAIL_KEYS


class ForceSetAllocator(LeafSystem):
    """Sampled allocation: desired forces -> actuator inputs, held between samples.

    Every ``period_s`` (offset 0) a discrete update solves the platform's allocation at the
    estimated positions, warm-started from the inputs in the state; the outputs are the discrete
    state (no direct feedthrough).  The state starts as the allocation of ``initial_forces`` at
    ``initial_positions`` (done at construction, from ``warm_start``): it fixes the layout of
    ``input_detail`` (the arrays of the allocation's detail named in :data:`INPUT_DETAIL_KEYS`)
    and is what the plant holds before the first tick (``allocated_forces`` starts at zero: no
    force has acted before the first tick).

    Ports:
        input ``desired_forces`` (2M) [N]; input ``estimated_states`` (w M) (the positions are
        taken from them: with a delayed sensor, the estimate carried to now);
        output ``inputs`` (K); output ``input_detail`` (D, :attr:`detail_layout`);
        output ``allocated_forces`` (2M) [N]: what the allocator's model says the inputs give at
        the estimated positions; output ``allocation_status`` (2): [wall time of the solve [s],
        1 if every object's force was reached within the allocator's tolerance else 0].

    ``allocation_times_s`` and ``failures`` also collect every tick's wall time [s] and the
    ticks that missed (as Python lists, for reports).
    """

    def __init__(self, platform, num_objects: int, period_s: float, initial_positions, initial_forces,
                 warm_start=None, seed: int = 0):
        super().__init__()
        if not (np.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self._dyn = platform.dynamics
        self._m = int(num_objects)
        self.allocator = platform.make_allocator(self._m, seed=seed)
        r0 = np.asarray(initial_positions, dtype=float).reshape(self._m, 2)
        f0 = np.asarray(initial_forces, dtype=float).reshape(self._m, 2)
        t0 = time.perf_counter()
        first = self.allocator.solve(r0, f0, None if warm_start is None else np.asarray(warm_start, dtype=float))
        wall = time.perf_counter() - t0
        self.detail_layout = DetailLayout.of(first.detail, INPUT_DETAIL_KEYS)
        k = platform.actuator_positions.shape[0]
        self._inputs = self.DeclareDiscreteState(np.asarray(first.inputs, dtype=float))
        self._detail = self.DeclareDiscreteState(self.detail_layout.flatten(first.detail))
        self._forces = self.DeclareDiscreteState(np.zeros(2 * self._m))  # nothing applied before the first tick
        self._status = self.DeclareDiscreteState(np.array([wall, float(first.success)]))
        if np.asarray(first.inputs).shape != (k,):
            raise ValueError(f"the allocator gave {np.shape(first.inputs)} inputs for {k} actuators")
        self._desired = self.DeclareVectorInputPort("desired_forces", 2 * self._m)
        self._xhat = self.DeclareVectorInputPort("estimated_states", self._dyn.state_width * self._m)
        self.DeclareStateOutputPort("inputs", self._inputs)
        self.DeclareStateOutputPort("input_detail", self._detail)
        self.DeclareStateOutputPort("allocated_forces", self._forces)
        self.DeclareStateOutputPort("allocation_status", self._status)
        self.DeclarePeriodicDiscreteUpdateEvent(float(period_s), 0.0, self._update)
        self.initial_allocation = first
        self.allocation_times_s: list[float] = []
        self.failures: list[float] = []  # the times [s] of the ticks whose allocation missed

    def _update(self, context, discrete_state):
        F = self._desired.Eval(context).reshape(self._m, 2)
        r = self._dyn.positions(self._xhat.Eval(context).reshape(self._m, -1))
        warm = context.get_discrete_state(self._inputs).get_value().copy()
        t0 = time.perf_counter()
        a = self.allocator.solve(r, F, warm)
        wall = time.perf_counter() - t0
        self.allocation_times_s.append(wall)
        if not a.success:
            self.failures.append(context.get_time())
        discrete_state.get_mutable_vector(self._inputs).SetFromVector(np.asarray(a.inputs, dtype=float))
        discrete_state.get_mutable_vector(self._detail).SetFromVector(self.detail_layout.flatten(a.detail))
        discrete_state.get_mutable_vector(self._forces).SetFromVector(np.asarray(a.force, dtype=float).ravel())
        discrete_state.get_mutable_vector(self._status).SetFromVector([wall, float(a.success)])
