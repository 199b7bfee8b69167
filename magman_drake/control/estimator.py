"""State estimation from measured positions (thesis 5.2): the filtered derivative of eq. 5.7-5.8,
MagMan's Kalman filter, and the delay-compensating Kalman filter of any object dynamics
(:class:`DelayedKalmanEstimator`, the force-set platforms')."""

import numpy as np
from pydrake.systems.framework import LeafSystem
from scipy.linalg import solve_discrete_are

from magman_drake.model.force_set_platform import ObjectDynamics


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


def kalman_model(m_eff: float, period_s: float):
    """Per-axis model z = [p, v, d] (m, m/s, N) with force disturbance d: (A, B, C) for 10 ms steps."""
    h = period_s
    A = np.array([[1.0, h, 0.5 * h * h / m_eff], [0.0, 1.0, h / m_eff], [0.0, 0.0, 1.0]])
    B = np.array([[0.5 * h * h / m_eff], [h / m_eff], [0.0]])
    C = np.array([[1.0, 0.0, 0.0]])
    return A, B, C


def kalman_gain(m_eff: float, period_s: float, measurement_std_m: float, force_std_n: float,
                disturbance_std_n: float) -> np.ndarray:
    """Steady-state filter (current-estimate) gain (3, 1) of the per-axis model.

    Process noise: an unknown force of std ``force_std_n`` held over each step,
    plus a random walk of the disturbance of std ``disturbance_std_n`` per step.
    """
    from pydrake.systems.estimators import DiscreteTimeSteadyStateKalmanFilter

    A, B, C = kalman_model(m_eff, period_s)
    W = force_std_n ** 2 * (B @ B.T) + np.diag([0.0, 0.0, disturbance_std_n ** 2])
    W += 1e-18 * np.eye(3)
    V = np.array([[measurement_std_m ** 2]])
    L_pred = DiscreteTimeSteadyStateKalmanFilter(A, C, W, V)  # predictor form: A P C' S^-1
    return np.linalg.solve(A, L_pred)  # filter form: P C' S^-1


class KalmanEstimator(LeafSystem):
    """Steady-state Kalman filter per ball and axis on the double integrator with a force disturbance.

    x_hat[k|k] = x_hat[k|k-1] + L (y_k - p_hat[k|k-1]), x_hat[k|k-1] = A x_hat[k-1|k-1] + B u_(k-1),
    where u is the desired force the tracker asked for at the previous sample.

    With ``delay_steps`` D > 0 the measurement y_k is the position D periods old (a camera's
    latency): the filter runs on the measurement times (its prediction takes the force of
    D + 1 samples ago), and the estimate it outputs is carried forward over the D periods
    since with the forces the tracker asked for in them (a Smith predictor; exact for the
    model when the delay is D periods).

    Ports:
        input ``ball_positions`` (2M) [m], input ``applied_forces`` (2M) [N] (the
        tracker's desired forces; read at the update, so there is no algebraic loop);
        output ``estimated_states`` (4M), output ``estimated_disturbances`` (2M) [N].
    """

    def __init__(self, num_balls: int, m_eff: float, period_s: float = 0.01, measurement_std_m: float = 1e-4,
                 force_std_n: float = 2e-3, disturbance_std_n: float = 2e-4, initial_positions=None,
                 delay_steps: int = 0):
        super().__init__()
        n = 2 * num_balls  # number of axes
        self._n = n
        self._d = int(delay_steps)
        if self._d < 0:
            raise ValueError(f"delay_steps must be >= 0, got {delay_steps}")
        self._A, self._B, _ = kalman_model(m_eff, period_s)
        self._L = kalman_gain(m_eff, period_s, measurement_std_m, force_std_n, disturbance_std_n)[:, 0]
        # state: z (3 per axis: p, v, d) at the last measurement's time, then the applied forces of
        # the last D + 1 samples, oldest first (1 per axis each)
        z0 = np.zeros((n, 3))
        if initial_positions is not None:
            z0[:, 0] = np.asarray(initial_positions, float).ravel()
        self._state = self.DeclareDiscreteState(np.concatenate([z0.ravel(), np.zeros(n * (self._d + 1))]))
        self._y = self.DeclareVectorInputPort("ball_positions", n)
        self._u = self.DeclareVectorInputPort("applied_forces", n)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)
        prereq = {self._y.ticket(), self.discrete_state_ticket(self._state)}
        self._out = self.DeclareVectorOutputPort("estimated_states", 2 * n, self._calc_states,
                                                 prerequisites_of_calc=prereq)
        self._dist = self.DeclareVectorOutputPort("estimated_disturbances", n, self._calc_dist,
                                                  prerequisites_of_calc=prereq)

    @property
    def delay_steps(self) -> int:
        return self._d

    def set_initial_positions(self, context, positions) -> None:
        z = np.zeros((self._n, 3))
        z[:, 0] = np.asarray(positions, float).ravel()
        context.get_mutable_discrete_state(self._state).SetFromVector(
            np.concatenate([z.ravel(), np.zeros(self._n * (self._d + 1))]))

    def _split(self, context):
        s = context.get_discrete_state(self._state).get_value()
        z = s[:3 * self._n].reshape(self._n, 3)
        forces = s[3 * self._n:].reshape(self._d + 1, self._n)  # oldest first
        return z, forces

    def _corrected(self, context) -> np.ndarray:
        """The filtered estimate (n, 3) at the time of the present measurement."""
        z, forces = self._split(context)
        pred = z @ self._A.T + forces[0][:, None] * self._B[:, 0][None, :]
        innov = self._y.Eval(context) - pred[:, 0]
        return pred + innov[:, None] * self._L[None, :]

    def _now(self, context) -> np.ndarray:
        """The estimate (n, 3) carried from the measurement's time to now."""
        z = self._corrected(context)
        _, forces = self._split(context)
        for u in forces[1:]:
            z = z @ self._A.T + u[:, None] * self._B[:, 0][None, :]
        return z

    def _calc_states(self, context, output):
        z = self._now(context)
        out = np.empty(2 * self._n)
        out[0::4], out[2::4] = z[0::2, 0], z[1::2, 0]
        out[1::4], out[3::4] = z[0::2, 1], z[1::2, 1]
        output.SetFromVector(out)

    def _calc_dist(self, context, output):
        output.SetFromVector(self._corrected(context)[:, 2])

    def _update(self, context, discrete_state):
        z = self._corrected(context)
        _, forces = self._split(context)
        forces = np.vstack([forces[1:], self._u.Eval(context)[None, :]])
        discrete_state.get_mutable_vector(self._state).SetFromVector(np.concatenate([z.ravel(), forces.ravel()]))


def disturbed_model(dynamics: ObjectDynamics, period_s: float):
    """One object's model sampled every ``period_s`` [s] with a force disturbance d (2,) [N] held
    as a state: z = [state (w), d (2)], z+ = A z + B F, y = C z (the position): (A, B, C)."""
    Ad, Bd = dynamics.discrete(period_s)
    w = Ad.shape[0]
    A = np.eye(w + 2)
    A[:w, :w], A[:w, w:] = Ad, Bd
    B = np.vstack([Bd, np.zeros((2, 2))])
    C = np.zeros((2, w + 2))
    C[[0, 1], dynamics.position_index] = 1.0
    return A, B, C


def steady_state_filter_gain(A, C, W, V, scale) -> np.ndarray:
    """The steady-state Kalman filter (current-estimate) gain L = P C' (C P C' + V)^-1 of
    z+ = A z + w, y = C z + v (cov W, V), with P the prior covariance of the filtering DARE,
    solved on z scaled by 1/``scale`` (per state entry, SI) and y by 1/``scale`` of the first
    position entry (the SI numbers of a micrometre platform are too small for the solver)."""
    T = np.diag(1.0 / np.asarray(scale, dtype=float))
    Ti = np.linalg.inv(T)
    py = float(scale[int(np.flatnonzero(C[0])[0])])
    As, Cs = T @ A @ Ti, C @ Ti / py
    Ws, Vs = T @ W @ T.T, V / py ** 2
    P = solve_discrete_are(As.T, Cs.T, Ws, Vs)
    Ls = P @ Cs.T @ np.linalg.inv(Cs @ P @ Cs.T + Vs)
    return Ti @ Ls / py


class DelayedKalmanEstimator(LeafSystem):
    """Steady-state Kalman filter of M objects with linear ``dynamics`` (ObjectDynamics: first or
    second order), run on a measurement ``delay_steps`` D periods late and carried forward to now.

    Per object the model is :func:`disturbed_model`: its state and a force disturbance d [N]
    (an unknown force the allocation or the model leaves, as a random walk), driven by the
    forces applied.  Every period the filter predicts from the last measurement's time over one
    period with the force applied then and corrects with the measurement y_k (the position at
    t_(k-D)); the estimate it outputs is that corrected one carried over the D periods since
    with the forces applied in them (a Smith predictor: exact for the model when the delay is D
    periods, and with D = 0 the filter of the present measurement).

    Process noise: a force of std ``force_std_n`` [N] held over each period, plus a random walk
    of d of std ``disturbance_std_n`` [N] per period; measurement noise ``measurement_std_m`` [m].

    Discrete state: z (M, w + 2) at the last measurement's time, then the forces (2M each) of the
    D periods after it, oldest first.

    Ports:
        input ``ball_positions`` (2M) [m] (the delayed measurement);
        input ``applied_forces`` (2M) [N]: the force applied over the period that ends now (the
        allocator's output, held since the last tick; no direct feedthrough from it to anything
        that feeds it, so there is no algebraic loop);
        output ``estimated_states`` (w M); output ``estimated_disturbances`` (2M) [N].
    """

    def __init__(self, dynamics: ObjectDynamics, num_objects: int, period_s: float, measurement_std_m: float,
                 force_std_n: float, disturbance_std_n: float = 0.0, delay_steps: int = 0, initial_states=None):
        super().__init__()
        if int(delay_steps) != delay_steps or delay_steps < 0:
            raise ValueError(f"delay_steps must be an integer >= 0, got {delay_steps!r}")
        if not (measurement_std_m > 0 and force_std_n > 0 and disturbance_std_n >= 0):
            raise ValueError("measurement_std_m and force_std_n must be > 0, disturbance_std_n >= 0")
        self._dyn = dynamics
        self._m = int(num_objects)
        self._w = w = dynamics.state_width
        self._d = int(delay_steps)
        self._A, self._B, self._C = disturbed_model(dynamics, period_s)
        W = force_std_n ** 2 * (self._B @ self._B.T)
        W[w:, w:] += np.eye(2) * max(disturbance_std_n, 1e-9 * force_std_n) ** 2
        vel = measurement_std_m / period_s
        scale = ([measurement_std_m] * 2 if w == 2 else [measurement_std_m, vel] * 2) + [force_std_n] * 2
        self.gain = steady_state_filter_gain(self._A, self._C, W, np.eye(2) * measurement_std_m ** 2, scale)
        z0 = np.zeros((self._m, w + 2))
        if initial_states is not None:
            z0[:, :w] = np.asarray(initial_states, dtype=float).reshape(self._m, w)
        self._state = self.DeclareDiscreteState(np.concatenate([z0.ravel(), np.zeros(2 * self._m * self._d)]))
        self._y = self.DeclareVectorInputPort("ball_positions", 2 * self._m)
        self._u = self.DeclareVectorInputPort("applied_forces", 2 * self._m)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)
        prereq = {self._y.ticket(), self._u.ticket(), self.discrete_state_ticket(self._state)}
        self.DeclareVectorOutputPort("estimated_states", w * self._m,
                                     lambda c, o: o.SetFromVector(self._now(c)[:, :w].ravel()), prerequisites_of_calc=prereq)
        self.DeclareVectorOutputPort("estimated_disturbances", 2 * self._m,
                                     lambda c, o: o.SetFromVector(self._now(c)[:, w:].ravel()), prerequisites_of_calc=prereq)

    @property
    def delay_steps(self) -> int:
        return self._d

    def _split(self, context):
        s = context.get_discrete_state(self._state).get_value()
        n = self._m * (self._w + 2)
        return s[:n].reshape(self._m, self._w + 2), s[n:].reshape(self._d, self._m, 2)

    def _step(self, z, force):
        return z @ self._A.T + force @ self._B.T

    def _corrected(self, context):
        """(z (M, w + 2) corrected at the present measurement's time, the forces (D, M, 2) after it)."""
        z, ring = self._split(context)
        now = self._u.Eval(context).reshape(self._m, 2)
        forces = np.concatenate([ring, now[None]])  # D + 1 periods from the last measurement's time
        pred = self._step(z, forces[0])
        innov = self._y.Eval(context).reshape(self._m, 2) - pred @ self._C.T
        return pred + innov @ self.gain.T, forces[1:]

    def _now(self, context):
        z, after = self._corrected(context)
        for f in after:
            z = self._step(z, f)
        return z

    def _update(self, context, discrete_state):
        z, after = self._corrected(context)
        discrete_state.get_mutable_vector(self._state).SetFromVector(np.concatenate([z.ravel(), after.ravel()]))
