"""PositionSensor: a stand-in for the camera, sampling ball positions at the control rate."""

import numpy as np
from pydrake.systems.framework import LeafSystem


class PositionSensor(LeafSystem):
    """Samples the true ball positions every ``period_s`` with Gaussian noise, delay and drops.

    The measurement published at t_k = k * period is the true position at
    t_(k - delay_steps) plus white Gaussian noise of ``noise_std_m`` per axis.
    With probability ``drop_probability`` a frame is lost and the previous
    measurement is repeated (as a camera pipeline does).  With
    ``delay_steps = 0`` the output at the sample instant t_k is the position
    at t_k (the control update at t_k sees it).

    Discrete state: [counter, noise of the next sample (2M), next sample dropped (1),
    last published sample (2M), ring of the last ``delay_steps`` samples (2M each)].

    Ports:
        input ``true_positions`` (2M) [m]; output ``ball_positions`` (2M) [m].
    """

    def __init__(self, num_balls: int, period_s: float = 0.01, noise_std_m: float = 0.0,
                 delay_steps: int = 0, seed: int = 0, initial_positions=None, drop_probability: float = 0.0):
        super().__init__()
        if delay_steps < 0:
            raise ValueError("delay_steps must be >= 0")
        if noise_std_m < 0:
            raise ValueError("noise_std_m must be >= 0")
        if not 0.0 <= drop_probability < 1.0:
            raise ValueError("drop_probability must be in [0, 1)")
        n = 2 * num_balls
        self._n = n
        self._delay = int(delay_steps)
        self._noise = float(noise_std_m)
        self._drop = float(drop_probability)
        self._seed = int(seed)
        p0 = np.zeros(n) if initial_positions is None else np.asarray(initial_positions, float).ravel()
        noise, drop = self._draw(0)
        x0 = np.concatenate([[0.0], noise, [drop], p0, np.tile(p0, self._delay)])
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

    # state slices
    def _parts(self, x):
        n = self._n
        return x[1:1 + n], x[1 + n], x[2 + n:2 + 2 * n], x[2 + 2 * n:].reshape(self._delay, n)

    def _draw(self, k: int):
        """Noise (2M) and drop flag for sample k, a pure function of (seed, k)."""
        if self._noise == 0.0 and self._drop == 0.0:
            return np.zeros(self._n), 0.0
        rng = np.random.default_rng([self._seed, k])
        noise = rng.normal(0.0, self._noise, self._n) if self._noise else np.zeros(self._n)
        drop = float(k > 0 and rng.random() < self._drop)
        return noise, drop

    def set_initial_positions(self, context, positions) -> None:
        """Set the last sample and the delay ring to ``positions`` (2M or (M, 2)) [m]."""
        x = context.get_mutable_discrete_state(self._state).get_mutable_value()
        p = np.asarray(positions, float).ravel()
        x[2 + self._n:] = np.tile(p, 1 + self._delay)

    def _sample_now(self, context, x):
        """The sample taken at this instant: a fresh noisy measurement, or the last one if dropped."""
        noise, drop, last, _ = self._parts(x)
        return last.copy() if drop else self._true.Eval(context) + noise

    def _calc_output(self, context, output):
        x = context.get_discrete_state(self._state).get_value()
        if self._delay == 0:
            output.SetFromVector(self._sample_now(context, x))
        else:
            output.SetFromVector(self._parts(x)[3][-1])

    def _update(self, context, discrete_state):
        x = context.get_discrete_state(self._state).get_value()
        k = int(round(x[0]))
        sample = self._sample_now(context, x)
        noise, drop = self._draw(k + 1)
        ring = self._parts(x)[3]
        if self._delay:
            ring = np.vstack([sample[None, :], ring[:-1]])
        new = np.concatenate([[k + 1], noise, [drop], sample, ring.ravel()])
        discrete_state.get_mutable_vector(self._state).SetFromVector(new)
