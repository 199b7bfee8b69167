"""The simulated platform: coil force field (eq. 1.7-1.8) and ball dynamics (eq. 1.9-1.10).

Port conventions shared by every system in this package:

* ``ball_states``: 4M vector, per ball [x, xd, y, yd] [m, m/s], balls concatenated.
* ``ball_positions``: 2M vector, per ball [x, y] [m].
* ``forces`` / ``desired_forces``: 2M vector, per ball [Fx, Fy] [N].
* ``coil_currents``: K vector [A], in ``Platform.coil_positions`` order.
"""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from magman_drake.config import PlantEffectsConfig
from magman_drake.model.platform import Platform

GRAVITY_MPS2 = 9.81
ROLLING_SMOOTHING_MPS = 1e-3  # below this speed rolling resistance fades in linearly (tanh)
WALL_STIFFNESS_N_PER_M = 1000.0
WALL_DAMPING_N_S_PER_M = 2.0


def coil_gains(num_coils: int, effects: PlantEffectsConfig) -> np.ndarray:
    """Per-coil true gain (1 + e_n), e_n ~ N(0, coil_gain_std^2), seeded; (K,)."""
    if effects.coil_gain_std == 0.0:
        return np.ones(num_coils)
    rng = np.random.default_rng([effects.seed, 17])
    return 1.0 + rng.normal(0.0, effects.coil_gain_std, num_coils)


def resistive_forces(states: np.ndarray, platform: Platform, effects: PlantEffectsConfig,
                     mass_kg: float) -> np.ndarray:
    """Forces [N] (M, 2) of rolling resistance, eddy-current drag and the plate walls.

    Rolling resistance: -mu_r m g tanh(|v| / 1 mm/s) v / |v|; drag: -b v; walls: a
    spring-damper pushing the centre back inside the plate bounds where it is outside.
    """
    s = np.asarray(states, float).reshape(-1, 4)
    p, v = s[:, [0, 2]], s[:, [1, 3]]
    f = np.zeros_like(v)
    if effects.rolling_resistance:
        speed = np.linalg.norm(v, axis=1, keepdims=True)
        unit = np.divide(v, speed, out=np.zeros_like(v), where=speed > 0)
        f -= effects.rolling_resistance * mass_kg * GRAVITY_MPS2 * np.tanh(speed / ROLLING_SMOOTHING_MPS) * unit
    if effects.viscous_drag_n_s_per_m:
        f -= effects.viscous_drag_n_s_per_m * v
    if effects.walls:
        below = np.minimum(p - platform.plate_min, 0.0)
        above = np.maximum(p - platform.plate_max, 0.0)
        pen = below + above
        f -= WALL_STIFFNESS_N_PER_M * pen + WALL_DAMPING_N_S_PER_M * v * (pen != 0)
    return f


def positions_of(states: np.ndarray) -> np.ndarray:
    """(M, 2) positions from a 4M state vector [x, xd, y, yd, ...]."""
    s = np.asarray(states).reshape(-1, 4)
    return s[:, [0, 2]]


class BallPlant(LeafSystem):
    """M balls rolling on the plate: planar double integrators with mass m_eff.

    Continuous state 4M: per ball [x, xd, y, yd] [m, m/s].

    Ports:
        input ``forces`` (2M) [N] acting on each ball;
        output ``ball_states`` (4M), output ``ball_positions`` (2M) [m].

    With ``effects`` (PlantEffectsConfig), the ball's true mass differs by
    ``mass_error`` and rolling resistance, eddy-current drag and walls act
    (see ``resistive_forces``); the input is then the magnetic force only.
    """

    def __init__(self, platform: Platform, num_balls: int, initial_states=None,
                 effects: PlantEffectsConfig | None = None):
        super().__init__()
        self._effects = effects if effects is not None else PlantEffectsConfig()
        self._mass = platform.ball_mass * (1.0 + self._effects.mass_error)
        self._m_eff = 1.4 * self._mass
        self._resists = any([self._effects.rolling_resistance, self._effects.viscous_drag_n_s_per_m,
                             self._effects.walls])
        self._platform = platform
        self._num_balls = num_balls
        x0 = np.zeros(4 * num_balls) if initial_states is None else np.asarray(initial_states, float).ravel()
        if x0.shape != (4 * num_balls,):
            raise ValueError(f"initial_states must have 4M = {4 * num_balls} entries, got {x0.shape}")
        self._forces = self.DeclareVectorInputPort("forces", 2 * num_balls)
        state_index = self.DeclareContinuousState(BasicVector(x0), 2 * num_balls, 2 * num_balls, 0)
        self._states = self.DeclareStateOutputPort("ball_states", state_index)
        self._positions = self.DeclareVectorOutputPort(
            "ball_positions", 2 * num_balls, self._calc_positions,
            prerequisites_of_calc={self.all_state_ticket()})

    @property
    def num_balls(self) -> int:
        return self._num_balls

    def set_initial_states(self, context, states) -> None:
        """Set the plant's (M, 4) or 4M state in ``context``."""
        context.SetContinuousState(np.asarray(states, dtype=float).ravel())

    def DoCalcTimeDerivatives(self, context, derivatives):
        s = context.get_continuous_state_vector().CopyToVector().reshape(-1, 4)
        f = self._forces.Eval(context).reshape(-1, 2)
        if self._resists:
            f = f + resistive_forces(s, self._platform, self._effects, self._mass)
        d = np.empty_like(s)
        d[:, 0] = s[:, 1]
        d[:, 1] = f[:, 0] / self._m_eff
        d[:, 2] = s[:, 3]
        d[:, 3] = f[:, 1] / self._m_eff
        derivatives.get_mutable_vector().SetFromVector(d.ravel())

    def _calc_positions(self, context, output):
        s = context.get_continuous_state_vector().CopyToVector()
        output.SetFromVector(positions_of(s).ravel())


class CoilForceField(LeafSystem):
    """Force on every ball from the coil currents: F_k = sum_n f(i_n)^2 G_n(r_k) (eq. 1.7-1.8).

    Superposition over all K coils of the platform.

    Ports:
        input ``coil_currents`` (K) [A], input ``ball_positions`` (2M) [m];
        output ``forces`` (2M) [N].

    With ``gains`` (K,) and ``bias`` the true field is (1 + bias) G(r) diag(gains) v:
    per-coil gain errors and a bias of the force model (PlantEffectsConfig).
    """

    def __init__(self, platform: Platform, num_balls: int, gains=None, bias: float = 0.0):
        super().__init__()
        self._platform = platform
        self._gains = None if gains is None else np.asarray(gains, float)
        self._scale = 1.0 + float(bias)
        self._currents = self.DeclareVectorInputPort("coil_currents", platform.num_coils)
        self._positions = self.DeclareVectorInputPort("ball_positions", 2 * num_balls)
        self._forces = self.DeclareVectorOutputPort(
            "forces", 2 * num_balls, self._calc_forces,
            prerequisites_of_calc={self._currents.ticket(), self._positions.ticket()})

    def _calc_forces(self, context, output):
        r = self._positions.Eval(context).reshape(-1, 2)
        v = self._platform.current_to_activation(self._currents.Eval(context))
        if self._gains is not None:
            v = v * self._gains
        output.SetFromVector(self._scale * (self._platform.G(r) @ v).ravel())


class CoilDriver(LeafSystem):
    """The coils' current loop: quantisation to ``quantum_a`` and a first-order lag ``lag_s``.

    di/dt = (q(i_cmd) - i) / lag_s with q the rounding to the driver's
    resolution; with lag_s = 0 the (quantised) command passes straight through.

    Ports:
        input ``commanded_currents`` (K) [A]; output ``coil_currents`` (K) [A].
    """

    def __init__(self, num_coils: int, lag_s: float = 0.0, quantum_a: float = 0.0):
        super().__init__()
        if lag_s < 0 or quantum_a < 0:
            raise ValueError("current_lag_s and current_quantum_a must be >= 0")
        self._lag = float(lag_s)
        self._q = float(quantum_a)
        self._cmd = self.DeclareVectorInputPort("commanded_currents", num_coils)
        if self._lag > 0:
            idx = self.DeclareContinuousState(num_coils)
            self._out = self.DeclareStateOutputPort("coil_currents", idx)
        else:
            self._out = self.DeclareVectorOutputPort(
                "coil_currents", num_coils, lambda c, o: o.SetFromVector(self.quantize(self._cmd.Eval(c))),
                prerequisites_of_calc={self._cmd.ticket()})

    def quantize(self, i):
        """Round currents [A] to the driver's resolution."""
        i = np.asarray(i, float)
        return i if self._q == 0 else np.round(i / self._q) * self._q

    def DoCalcTimeDerivatives(self, context, derivatives):
        if self._lag == 0:  # no continuous state: quantisation only
            return
        i = context.get_continuous_state_vector().CopyToVector()
        derivatives.get_mutable_vector().SetFromVector((self.quantize(self._cmd.Eval(context)) - i) / self._lag)
