"""Trajectory tracking (thesis 5.1): discrete LQR about the planned trajectory, eq. 5.5."""

import numpy as np
from pydrake.systems.controllers import DiscreteTimeLinearQuadraticRegulator
from pydrake.systems.framework import LeafSystem

from magman_drake.config import TrackerConfig
from magman_drake.model.platform import Platform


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


def _declare_tracker_ports(system: LeafSystem, num_balls: int, calc):
    """The ports every tracker shares: estimate and reference in, desired forces out."""
    system._xhat = system.DeclareVectorInputPort("estimated_states", 4 * num_balls)
    system._xref = system.DeclareVectorInputPort("reference_states", 4 * num_balls)
    system._uref = system.DeclareVectorInputPort("reference_forces", 2 * num_balls)
    system._out = system.DeclareVectorOutputPort(
        "desired_forces", 2 * num_balls, calc,
        prerequisites_of_calc={system._xhat.ticket(), system._xref.ticket(), system._uref.ticket()})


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
        _declare_tracker_ports(self, num_balls, self._calc)

    @property
    def gain(self) -> np.ndarray:
        return self._K.copy()

    def _calc(self, context, output):
        dx = (self._xhat.Eval(context) - self._xref.Eval(context)).reshape(-1, 4)
        u = self._uref.Eval(context).reshape(-1, 2) - dx @ self._K.T
        output.SetFromVector(u.ravel())


def _dare_cost(platform: Platform, period_s: float, cfg: TrackerConfig) -> np.ndarray:
    """LQR cost-to-go P (4 x 4) in scaled units, the MPC's terminal weight."""
    from scipy.linalg import solve_discrete_are

    Ad, Bd = platform.discrete_double_integrator(period_s)
    sx = np.diag(1.0 / np.array([cfg.position_unit_m, cfg.velocity_unit_mps] * 2))
    su = np.diag(1.0 / np.array([cfg.force_unit_n] * 2))
    As = sx @ Ad @ np.linalg.inv(sx)
    Bs = sx @ Bd @ np.linalg.inv(su)
    return solve_discrete_are(As, Bs, np.diag(cfg.q), np.diag(cfg.r))


class MpcProblem:
    """Short-horizon tracking MPC over coil activations for one ball.

    Every control period, for the horizon j = 0..H-1:

        min  sum_j |x_j+1 - x*_j+1|_Q^2 (terminal: LQR cost-to-go P) + |u_j - u*_j|_R^2 + mu |v_j|^2
        s.t. x_j+1 = Ad x_j + Bd u_j,  u_j = G(r_j) v_j,  0 <= v_j <= 1

    with the force model evaluated at the measured position for j = 0 and at the
    reference positions after (the linearised force model along the plan).  The
    states are condensed out, leaving a box-constrained least-squares problem in
    the activations of the coils near the ball, solved by the allocator's
    active-set box QP (allocator.solve_box_lsq), warm-started from the previous
    period.  The same Q, R and units as the LQR tracker.
    """

    def __init__(self, platform: Platform, period_s: float, cfg: TrackerConfig, horizon_steps: int = 10,
                 neighbourhood_radius_m: float = 0.06, regularization: float = 1e-6):
        self.platform = platform
        self.H = int(horizon_steps)
        self.radius = neighbourhood_radius_m
        self.Ad, self.Bd = platform.discrete_double_integrator(period_s)
        self.sx = 1.0 / np.array([cfg.position_unit_m, cfg.velocity_unit_mps] * 2)
        self.su = 1.0 / cfg.force_unit_n
        self.sqQ = np.sqrt(np.asarray(cfg.q, float))
        self.sqR = np.sqrt(np.asarray(cfg.r, float))
        self.Lp = np.linalg.cholesky(_dare_cost(platform, period_s, cfg)).T  # P = Lp' Lp
        self.mu = regularization * self.su ** 2
        self.powers = [np.linalg.matrix_power(self.Ad, j) for j in range(self.H + 1)]
        self._warm = {}

    def condensed(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray):
        """The box least-squares form min |A v - b|^2 + mu |v|^2, 0 <= v <= 1, of one ball's MPC.

        Args:
            x0: (4,) estimated state; xref: (H+1, 4) reference states from now;
            uref: (H, 2) reference forces [N].
        Returns:
            (A, b, G (H, 2, K'), coils (K',)); v stacks the H steps' activations of ``coils``.
        """
        H, pf = self.H, self.platform
        r = np.vstack([[x0[0], x0[2]], xref[1:H, [0, 2]]])  # force model positions per step
        coils = pf.coils_near(np.vstack([r, xref[:, [0, 2]]]), self.radius)
        k = coils.size
        G = pf.G(r, coils)  # (H, 2, k)
        BG = np.einsum("ab,hbk->hak", self.Bd, G)  # effect of step i's activations on the next state
        rows_a, rows_b = [], []
        for j in range(1, H + 1):  # state error after step j-1
            a = np.zeros((4, H * k))
            for i in range(j):
                a[:, i * k:(i + 1) * k] = self.powers[j - 1 - i] @ BG[i]
            e0 = self.powers[j] @ x0 - xref[j]
            w = self.Lp * self.sx[None, :] if j == H else (self.sqQ * self.sx)[:, None] * np.eye(4)
            rows_a.append(w @ a)
            rows_b.append(-(w @ e0))
        for j in range(H):  # force deviation
            a = np.zeros((2, H * k))
            a[:, j * k:(j + 1) * k] = G[j]
            rows_a.append((self.sqR * self.su)[:, None] * a)
            rows_b.append(self.sqR * self.su * uref[j])
        return np.vstack(rows_a), np.concatenate(rows_b), G, coils

    def solve(self, ball: int, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray):
        """Desired force (2,) [N] for one ball now, and the activations (H, K') with their coils.

        Arguments as for ``condensed``; ``ball`` keys the warm start.
        """
        from magman_drake.control.allocator import solve_box_lsq

        A, b, G, coils = self.condensed(x0, xref, uref)
        k = coils.size
        warm = self._warm.get(ball)
        x_init = None
        if warm is not None and np.array_equal(warm[0], coils):
            x_init = np.concatenate([warm[1][k:], warm[1][-k:]])  # shift by one step
        v, _ = solve_box_lsq(A, b, self.mu, x0=x_init)
        self._warm[ball] = (coils, v)
        vv = v.reshape(self.H, k)
        return G[0] @ vv[0], vv, coils


class MpcTracker(LeafSystem):
    """Model predictive tracking: re-solves MpcProblem for every ball each control period.

    Same ports as LqrTracker (the reference ports are read for the current
    knot; the future knots come from the trajectory given at construction).
    Balls are solved independently; the allocator afterwards resolves coils
    that neighbouring balls share.  ``solve_times_s`` collects the wall time of
    every period's solve (all balls), for the report.

    Ports:
        input ``estimated_states`` (4M), ``reference_states`` (4M), ``reference_forces`` (2M);
        output ``desired_forces`` (2M) [N].
    """

    def __init__(self, problem: MpcProblem, trajectory, period_s: float):
        super().__init__()
        m = trajectory.num_balls
        self._problem = problem
        self._traj = trajectory
        self._ts = period_s
        self.solve_times_s = []
        _declare_tracker_ports(self, m, self._calc)

    def _horizon(self, time: float):
        """Reference states (H+1, M, 4) and forces (H, M, 2) from ``time``, held after the end."""
        H = self._problem.H
        xs, us = [], []
        for j in range(H + 1):
            x, u = self._traj.reference_at(time + j * self._ts)
            xs.append(x)
            us.append(u)
        return np.array(xs), np.array(us[:H])

    def _calc(self, context, output):
        import time as _time

        t0 = _time.perf_counter()
        xh = self._xhat.Eval(context).reshape(-1, 4)
        xr, ur = self._horizon(context.get_time())
        out = np.empty((xh.shape[0], 2))
        for b in range(xh.shape[0]):
            out[b], _, _ = self._problem.solve(b, xh[b], xr[:, b], ur[:, b])
        self.solve_times_s.append(_time.perf_counter() - t0)
        output.SetFromVector(out.ravel())
