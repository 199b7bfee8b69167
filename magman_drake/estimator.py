"""State estimation from measured positions (thesis 5.2): the filtered derivative of eq. 5.7-5.8."""

import numpy as np
from pydrake.systems.framework import LeafSystem


def filtered_derivative_step(y, y_prev, v_prev, time_constant_s: float, period_s: float):
    """One step of D(z) = (z - 1) / (T z + Ts - T) (eq. 5.7).

    v[k] = ((T - Ts) v[k-1] + y[k] - y[k-1]) / T, elementwise [m/s] for positions [m].
    """
    T, Ts = time_constant_s, period_s
    return ((T - Ts) * v_prev + (y - y_prev)) / T


class FilteredDerivativeEstimator(LeafSystem):
    """Estimates [x, xd, y, yd] per ball from positions sampled every ``period_s`` (eq. 5.8).

    Positions pass through; velocities are the filtered derivative with time
    constant T (``time_constant_s``, thesis default 0.02 s; requires T >= Ts
    for a stable filter).  Discrete state: previous position (2M) and previous
    velocity estimate (2M), updated at every sample.  The output at the sample
    instant t_k is the estimate from the measurement at t_k.

    Ports:
        input ``ball_positions`` (2M) [m]; output ``estimated_states`` (4M).
    """

    def __init__(self, num_balls: int, period_s: float = 0.01, time_constant_s: float = 0.02,
                 initial_positions=None):
        super().__init__()
        if time_constant_s < period_s:
            raise ValueError(f"time_constant_s ({time_constant_s}) must be >= period_s ({period_s}) "
                             "for a stable filtered derivative")
        n = 2 * num_balls
        self._n = n
        self._T = float(time_constant_s)
        self._Ts = float(period_s)
        p0 = np.zeros(n) if initial_positions is None else np.asarray(initial_positions, float).ravel()
        self._state = self.DeclareDiscreteState(np.concatenate([p0, np.zeros(n)]))
        self._y = self.DeclareVectorInputPort("ball_positions", n)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)  # one sample on demand (tests, tools)
        self._out = self.DeclareVectorOutputPort(
            "estimated_states", 2 * n, self._calc_output,
            prerequisites_of_calc={self._y.ticket(), self.discrete_state_ticket(self._state)})

    def set_initial_positions(self, context, positions) -> None:
        """Start the filter at rest at ``positions`` (2M or (M, 2)) [m]."""
        p = np.asarray(positions, float).ravel()
        context.get_mutable_discrete_state(self._state).SetFromVector(np.concatenate([p, np.zeros(self._n)]))

    def _estimate(self, context):
        s = context.get_discrete_state(self._state).get_value()
        y = self._y.Eval(context)
        v = filtered_derivative_step(y, s[:self._n], s[self._n:], self._T, self._Ts)
        return y, v

    def _calc_output(self, context, output):
        y, v = self._estimate(context)
        out = np.empty(2 * self._n)
        out[0::4], out[2::4] = y[0::2], y[1::2]
        out[1::4], out[3::4] = v[0::2], v[1::2]
        output.SetFromVector(out)

    def _update(self, context, discrete_state):
        y, v = self._estimate(context)
        discrete_state.get_mutable_vector(self._state).SetFromVector(np.concatenate([y, v]))
