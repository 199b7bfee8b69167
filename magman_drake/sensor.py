"""PositionSensor: a stand-in for the camera, sampling ball positions at the control rate."""

import numpy as np
from pydrake.systems.framework import LeafSystem


class PositionSensor(LeafSystem):
    """Samples the true ball positions every ``period_s`` with Gaussian noise and a delay.

    The measurement published at t_k = k * period is the true position at
    t_(k - delay_steps) plus white Gaussian noise of ``noise_std_m`` per axis.
    With ``delay_steps = 0`` the output at the sample instant t_k is the
    position at t_k (the control update at t_k sees it).

    Discrete state: the noise of the next sample (2M) and a ring of the last
    ``delay_steps`` measurements (2M each), plus the sample counter.

    Ports:
        input ``true_positions`` (2M) [m]; output ``ball_positions`` (2M) [m].
    """

    def __init__(self, num_balls: int, period_s: float = 0.01, noise_std_m: float = 0.0,
                 delay_steps: int = 0, seed: int = 0, initial_positions=None):
        super().__init__()
        if delay_steps < 0:
            raise ValueError("delay_steps must be >= 0")
        if noise_std_m < 0:
            raise ValueError("noise_std_m must be >= 0")
        n = 2 * num_balls
        self._n = n
        self._delay = int(delay_steps)
        self._noise = float(noise_std_m)
        self._seed = int(seed)
        p0 = np.zeros(n) if initial_positions is None else np.asarray(initial_positions, float).ravel()
        # State layout: [counter, next_noise (n), ring (delay * n), newest first].
        x0 = np.concatenate([[0.0], self._draw(0), np.tile(p0, self._delay)])
        self._state = self.DeclareDiscreteState(x0)
        self._true = self.DeclareVectorInputPort("true_positions", n)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)  # one sample on demand (tests, tools)
        if self._delay == 0:
            prereq = {self._true.ticket(), self.discrete_state_ticket(self._state)}
        else:
            prereq = {self.discrete_state_ticket(self._state)}
        self._measured = self.DeclareVectorOutputPort("ball_positions", n, self._calc_output,
                                                      prerequisites_of_calc=prereq)

    def _draw(self, k: int) -> np.ndarray:
        if self._noise == 0.0:
            return np.zeros(self._n)
        return np.random.default_rng([self._seed, k]).normal(0.0, self._noise, self._n)

    def set_initial_positions(self, context, positions) -> None:
        """Fill the delay ring with ``positions`` (2M or (M, 2)) [m]."""
        x = context.get_mutable_discrete_state(self._state).get_mutable_value()
        p = np.asarray(positions, float).ravel()
        for j in range(self._delay):
            x[1 + self._n * (1 + j): 1 + self._n * (2 + j)] = p

    def _calc_output(self, context, output):
        x = context.get_discrete_state(self._state).get_value()
        if self._delay == 0:
            output.SetFromVector(self._true.Eval(context) + x[1:1 + self._n])
        else:
            start = 1 + self._n * self._delay  # oldest entry of the ring
            output.SetFromVector(x[start:start + self._n])

    def _update(self, context, discrete_state):
        x = context.get_discrete_state(self._state).get_value()
        k = int(round(x[0]))
        sample = self._true.Eval(context) + x[1:1 + self._n]
        new = np.empty_like(x)
        new[0] = k + 1
        new[1:1 + self._n] = self._draw(k + 1)
        if self._delay:
            ring = x[1 + self._n:].reshape(self._delay, self._n)
            new[1 + self._n:] = np.vstack([sample[None, :], ring[:-1]]).ravel()
        discrete_state.get_mutable_vector(self._state).SetFromVector(new)
