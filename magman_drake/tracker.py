"""Trajectory tracking (thesis 5.1): discrete LQR about the planned trajectory, eq. 5.5."""

import numpy as np
from pydrake.systems.controllers import DiscreteTimeLinearQuadraticRegulator
from pydrake.systems.framework import LeafSystem

from .config import TrackerConfig
from .platform import Platform


def lqr_gain(platform: Platform, period_s: float, cfg: TrackerConfig) -> np.ndarray:
    """The 2 x 4 SI gain K [N/m, N s/m] of the discrete LQR on one ball's 10 ms model.

    Q and R (cfg.q, cfg.r) are weights on the scaled variables: position in
    units of cfg.position_unit_m, velocity in cfg.velocity_unit_mps, force in
    cfg.force_unit_n.  The returned K acts on SI deviations: du = -K dx.
    """
    Ad, Bd = platform.discrete_double_integrator(period_s)
    sx = np.diag(1.0 / np.array([cfg.position_unit_m, cfg.velocity_unit_mps] * 2))
    su = np.diag(1.0 / np.array([cfg.force_unit_n] * 2))
    As = sx @ Ad @ np.linalg.inv(sx)
    Bs = sx @ Bd @ np.linalg.inv(su)
    Ks, _ = DiscreteTimeLinearQuadraticRegulator(As, Bs, np.diag(cfg.q), np.diag(cfg.r))
    return np.linalg.inv(su) @ Ks @ sx


class LqrTracker(LeafSystem):
    """u = u* - K (x_hat - x*) per ball (eq. 5.5), with one K for every ball.

    After the trajectory ends the source holds the final state with zero
    feedforward (eq. 5.3), so this regulates the balls at their goals.

    Ports:
        input ``estimated_states`` (4M), ``reference_states`` (4M), ``reference_forces`` (2M) [N];
        output ``desired_forces`` (2M) [N].
    """

    def __init__(self, gain: np.ndarray, num_balls: int):
        super().__init__()
        self._K = np.asarray(gain, dtype=float)
        if self._K.shape != (2, 4):
            raise ValueError(f"gain must be 2 x 4, got {self._K.shape}")
        self._xhat = self.DeclareVectorInputPort("estimated_states", 4 * num_balls)
        self._xref = self.DeclareVectorInputPort("reference_states", 4 * num_balls)
        self._uref = self.DeclareVectorInputPort("reference_forces", 2 * num_balls)
        self._out = self.DeclareVectorOutputPort(
            "desired_forces", 2 * num_balls, self._calc,
            prerequisites_of_calc={self._xhat.ticket(), self._xref.ticket(), self._uref.ticket()})

    @property
    def gain(self) -> np.ndarray:
        return self._K.copy()

    def _calc(self, context, output):
        dx = (self._xhat.Eval(context) - self._xref.Eval(context)).reshape(-1, 4)
        u = self._uref.Eval(context).reshape(-1, 2) - dx @ self._K.T
        output.SetFromVector(u.ravel())
