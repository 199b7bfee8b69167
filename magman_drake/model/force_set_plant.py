"""The true objects of a :class:`~magman_drake.model.force_set_platform.ForceSetPlatform` in
simulation: the force the actuator inputs give, held over each control period, and the objects'
linear dynamics (:class:`~magman_drake.model.force_set_platform.ObjectDynamics`) solved exactly.

The force of a held input changes as the object moves (DEPMan's field varies by about 3 % per
micrometre; AcouMan's pressure point stays where it was put while the ball moves off it), so a
period can be cut into ``substeps``: on each the force at its start, ``platform.input_force(r,
inputs, detail)``, is held and the state advanced by the exact zero-order hold of the dynamics.
With ``substeps`` 1 the force of the period's start acts over the whole period.

Ports (the station's conventions of model/plant.py, with w = the dynamics' state width):

* input ``inputs`` (K): the actuator inputs held since the last tick (the allocator's output);
* input ``input_detail`` (D): what the force needs besides them, flattened
  (:class:`~magman_drake.model.force_set_platform.DetailLayout`; D = 0 for DEPMan, 3 M for AcouMan);
* output ``ball_states`` (w M): the true states at the context's time [m, m/s];
* output ``ball_positions`` (2 M) [m];
* output ``forces`` (2 M) [N]: the force acting now (of the substep the time is in; at a tick,
  before its update, the last substep's of the period that ends there).
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem

from magman_drake.model.force_set_platform import DetailLayout


class ForceSetPlant(LeafSystem):
    """M objects of ``platform`` under its actuator inputs (module docstring).

    Discrete state: [t_k [s], states at t_k (w M)], updated every ``period_s`` (offset 0) to the
    states the inputs held since t_k have reached; between ticks the outputs are the exact
    solution at the context's time, so the sensor and the loggers see the true state at a tick
    whether they run before or after its update.

    Args:
        platform: a ForceSetPlatform (``dynamics``, ``input_force``, ``actuator_positions``).
        num_objects: M.
        initial_states: (M, w) or w M states at t = 0.
        period_s: the control period [s] (the inputs change at its multiples).
        substeps: force evaluations per period (>= 1).
        detail_layout: how ``input_detail`` unflattens into the detail ``input_force`` takes
            (None: no detail, D = 0).
    """

    def __init__(self, platform, num_objects: int, initial_states, period_s: float, substeps: int = 1,
                 detail_layout: DetailLayout | None = None):
        super().__init__()
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        if not (np.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self._platform = platform
        self._dyn = platform.dynamics
        self._m = int(num_objects)
        self._w = self._dyn.state_width
        self._h = float(period_s)
        self._sub = int(substeps)
        self._dt = self._h / self._sub
        self._Ad, self._Bd = self._dyn.discrete(self._dt)
        self._layout = detail_layout = detail_layout if detail_layout is not None else DetailLayout()
        x0 = np.asarray(initial_states, dtype=float).ravel()
        if x0.shape != (self._w * self._m,):
            raise ValueError(f"initial_states must have w M = {self._w * self._m} entries, got {x0.shape}")
        k = platform.actuator_positions.shape[0]
        self._state = self.DeclareDiscreteState(np.concatenate([[0.0], x0]))
        self._inputs = self.DeclareVectorInputPort("inputs", k)
        self._detail = self.DeclareVectorInputPort("input_detail", detail_layout.size)
        self.DeclarePeriodicDiscreteUpdateEvent(self._h, 0.0, self._update)
        prereq = {self.time_ticket(), self.discrete_state_ticket(self._state), self._inputs.ticket(),
                  self._detail.ticket()}
        self.DeclareVectorOutputPort("ball_states", self._w * self._m,
                                     lambda c, o: o.SetFromVector(self._at(c)[0].ravel()), prerequisites_of_calc=prereq)
        self.DeclareVectorOutputPort("ball_positions", 2 * self._m,
                                     lambda c, o: o.SetFromVector(self._dyn.positions(self._at(c)[0]).ravel()),
                                     prerequisites_of_calc=prereq)
        self.DeclareVectorOutputPort("forces", 2 * self._m, lambda c, o: o.SetFromVector(self._at(c)[1].ravel()),
                                     prerequisites_of_calc=prereq)
        self._memo = (None, None)  # (key, (states (S+1, M, w), forces (S, M, 2))) of the last period
        self.force_evaluations = 0  # platform.input_force calls (for the cost of substeps)

    @property
    def substeps(self) -> int:
        return self._sub

    def set_initial_states(self, context, states) -> None:
        """Set the objects' states (M, w) or (w M,) at the context's time."""
        context.get_mutable_discrete_state(self._state).SetFromVector(
            np.concatenate([[context.get_time()], np.asarray(states, dtype=float).ravel()]))

    def period_solution(self, states, inputs, detail: dict | None):
        """(states (S+1, M, w) at the substeps' starts and the period's end, forces (S, M, 2) [N]
        held on each substep) from ``states`` (M, w) under ``inputs`` (K,) and ``detail``."""
        xs = np.empty((self._sub + 1, self._m, self._w))
        fs = np.empty((self._sub, self._m, 2))
        xs[0] = states
        for j in range(self._sub):
            fs[j] = self._platform.input_force(self._dyn.positions(xs[j]), inputs, detail)
            self.force_evaluations += 1
            xs[j + 1] = xs[j] @ self._Ad.T + fs[j] @ self._Bd.T
        return xs, fs

    def _period(self, context):
        s = context.get_discrete_state(self._state).get_value()
        inputs, detail = self._inputs.Eval(context), self._detail.Eval(context)
        key = (s.tobytes(), inputs.tobytes(), detail.tobytes())
        if self._memo[0] != key:
            d = self._layout.unflatten(detail) if self._layout.size else None
            self._memo = (key, self.period_solution(s[1:].reshape(self._m, self._w), inputs, d))
        return s[0], self._memo[1]

    def _at(self, context):
        """(states (M, w), force (M, 2)) at the context's time."""
        t0, (xs, fs) = self._period(context)
        tau = min(max(context.get_time() - t0, 0.0), self._h)
        j = min(int(np.floor(tau / self._dt + 1e-9)), self._sub)
        rest = tau - j * self._dt
        if j == self._sub or rest <= 1e-12 * self._h:
            return xs[j], fs[min(j, self._sub - 1)]
        Ad, Bd = self._dyn.discrete(rest)
        return xs[j] @ Ad.T + fs[j] @ Bd.T, fs[j]

    def _update(self, context, discrete_state):
        x, _ = self._at(context)
        discrete_state.get_mutable_vector(self._state).SetFromVector(np.concatenate([[context.get_time()], x.ravel()]))
