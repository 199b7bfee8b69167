"""The simulated platform: coil force field (eq. 1.7-1.8) and ball dynamics (eq. 1.9-1.10).

Port conventions shared by every system in this package:

* ``ball_states``: 4M vector, per ball [x, xd, y, yd] [m, m/s], balls concatenated.
* ``ball_positions``: 2M vector, per ball [x, y] [m].
* ``forces`` / ``desired_forces``: 2M vector, per ball [Fx, Fy] [N].
* ``coil_currents``: K vector [A], in ``Platform.coil_positions`` order.
"""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from .platform import Platform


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
    """

    def __init__(self, platform: Platform, num_balls: int, initial_states=None):
        super().__init__()
        self._m_eff = platform.m_eff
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
    """

    def __init__(self, platform: Platform, num_balls: int):
        super().__init__()
        self._platform = platform
        self._currents = self.DeclareVectorInputPort("coil_currents", platform.num_coils)
        self._positions = self.DeclareVectorInputPort("ball_positions", 2 * num_balls)
        self._forces = self.DeclareVectorOutputPort(
            "forces", 2 * num_balls, self._calc_forces,
            prerequisites_of_calc={self._currents.ticket(), self._positions.ticket()})

    def _calc_forces(self, context, output):
        r = self._positions.Eval(context).reshape(-1, 2)
        i = self._currents.Eval(context)
        output.SetFromVector(self._platform.forces(r, i).ravel())
