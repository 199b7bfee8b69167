"""Trajectory tracking (thesis 5.1): discrete LQR about the planned trajectory, eq. 5.5."""

import numpy as np
from pydrake.systems.controllers import DiscreteTimeLinearQuadraticRegulator
from pydrake.systems.framework import LeafSystem

from magman_drake.config import TrackerConfig
from magman_drake.control.allocator import initial_partition, solve_box_lsq_batch, solve_bvls
from magman_drake.control.mpc_qp import solve_racing
from magman_drake.model.force_set_platform import ObjectDynamics
from magman_drake.model.platform import Platform


def lqr_gain(platform: Platform, period_s: float, cfg: TrackerConfig) -> np.ndarray:
    """The 2 x 4 SI gain K [N/m, N s/m] of the discrete LQR on one ball's 10 ms model.

    Q and R (cfg.q, cfg.r) are weights on the scaled variables: position in
    units of cfg.position_unit_m, velocity in cfg.velocity_unit_mps, force in
    cfg.force_unit_n.  The returned K acts on SI deviations: du = -K dx.
    """
    Ad, Bd = platform.discrete_double_integrator(period_s)
    return scaled_lqr_gain(Ad, Bd, [cfg.position_unit_m, cfg.velocity_unit_mps] * 2, cfg.force_unit_n, cfg.q, cfg.r)


def scaled_lqr_gain(Ad: np.ndarray, Bd: np.ndarray, state_units, force_unit_n: float, q, r) -> np.ndarray:
    """The SI gain K (2, w) of the discrete LQR on x+ = Ad x + Bd u (one object, w states, a force
    (2,) [N]) whose weights ``q`` (w,) and ``r`` (2,) are on scaled variables: state entry i in
    units of ``state_units[i]`` (SI), the force in units of ``force_unit_n``.  du = -K dx."""
    sx = np.diag(1.0 / np.asarray(state_units, dtype=float))
    su = np.diag(np.full(Bd.shape[1], 1.0 / force_unit_n))
    As = sx @ Ad @ np.linalg.inv(sx)
    Bs = sx @ Bd @ np.linalg.inv(su)
    Ks, _ = DiscreteTimeLinearQuadraticRegulator(As, Bs, np.diag(np.asarray(q, float)), np.diag(np.asarray(r, float)))
    return np.linalg.inv(su) @ Ks @ sx


def dynamics_lqr_gain(dynamics: ObjectDynamics, period_s: float, position_unit_m: float, force_unit_n: float,
                      q_position: float, q_velocity: float, r_force: float) -> np.ndarray:
    """The SI gain K (2, w) of the discrete LQR on one object's ``dynamics`` sampled every
    ``period_s`` [s] (exact zero-order hold, ObjectDynamics.discrete), with per-axis weights
    ``q_position`` on the position in units of ``position_unit_m``, ``q_velocity`` on the
    velocity in units of ``position_unit_m`` per second (second order only) and ``r_force`` on
    the force in units of ``force_unit_n``."""
    Ad, Bd = dynamics.discrete(period_s)
    if dynamics.order == 1:
        units, q = [position_unit_m] * 2, [q_position] * 2
    else:
        units, q = [position_unit_m, position_unit_m] * 2, [q_position, q_velocity] * 2
    return scaled_lqr_gain(Ad, Bd, units, force_unit_n, q, [r_force] * 2)


def clip_to_disc(forces: np.ndarray, radius_n: float) -> np.ndarray:
    """Forces (M, 2) [N] scaled radially into |F| <= ``radius_n`` (those inside unchanged)."""
    f = np.asarray(forces, dtype=float)
    norm = np.linalg.norm(f, axis=-1, keepdims=True)
    return f * np.minimum(1.0, radius_n / np.maximum(norm, 1e-300))


def _declare_tracker_ports(system: LeafSystem, num_balls: int, calc, state_width: int = 4):
    """The ports every tracker shares: estimate and reference in (``state_width`` per ball),
    desired forces out."""
    system._xhat = system.DeclareVectorInputPort("estimated_states", state_width * num_balls)
    system._xref = system.DeclareVectorInputPort("reference_states", state_width * num_balls)
    system._uref = system.DeclareVectorInputPort("reference_forces", 2 * num_balls)
    system._out = system.DeclareVectorOutputPort(
        "desired_forces", 2 * num_balls, calc,
        prerequisites_of_calc={system._xhat.ticket(), system._xref.ticket(), system._uref.ticket()})


class LqrTracker(LeafSystem):
    """u = u* - K (x_hat - x*) per ball (eq. 5.5), with one K for every ball.

    After the trajectory ends the source holds the final state with zero
    feedforward (eq. 5.3), so this regulates the balls at their goals.

    The gain is (2, 4) on [x, xd, y, yd] (MagMan, AcouMan) or (2, 2) on [x, y] (first-order
    dynamics, DEPMan); w below is its width.  With ``max_force_n`` every ball's force is
    clipped radially into the disc ``|u| <= max_force_n`` (the force set of a
    ForceSetPlatform); None: not clipped (MagMan's allocator saturates instead).

    Ports:
        input ``estimated_states`` (w M), ``reference_states`` (w M), ``reference_forces`` (2M) [N];
        output ``desired_forces`` (2M) [N].
    """

    def __init__(self, gain: np.ndarray, num_balls: int, max_force_n: float | None = None):
        super().__init__()
        self._K = np.asarray(gain, dtype=float)
        if self._K.ndim != 2 or self._K.shape[0] != 2 or self._K.shape[1] not in (2, 4):
            raise ValueError(f"gain must be 2 x 4 or 2 x 2, got {self._K.shape}")
        if max_force_n is not None and not max_force_n > 0:
            raise ValueError(f"max_force_n must be > 0 or None, got {max_force_n!r}")
        self._w = self._K.shape[1]
        self._max = max_force_n
        _declare_tracker_ports(self, num_balls, self._calc, self._w)

    @property
    def gain(self) -> np.ndarray:
        return self._K.copy()

    def _calc(self, context, output):
        dx = (self._xhat.Eval(context) - self._xref.Eval(context)).reshape(-1, self._w)
        u = self._uref.Eval(context).reshape(-1, 2) - dx @ self._K.T
        if self._max is not None:
            u = clip_to_disc(u, self._max)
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


class StepBlocks:
    """B matrices ``M_b = U blockdiag(G_b,0, ..., G_b,H-1)`` (the MPC's reduced problem) as
    allocator.solve_box_lsq_batch uses them, without forming M.

    Args:
        U: (m, H p) shared factor; G: (B, H, p, k) per problem and step;
        products: ``StepBlocks.products(U, H)``, passed to reuse it.
    """

    def __init__(self, U: np.ndarray, G: np.ndarray, products=None, _gg=None):
        B, H, p, k = G.shape
        self.U, self.G = U, G
        self._GT = G.transpose(0, 1, 3, 2)
        self._GG = ((G[:, :, :, None, :] * G[:, :, None, :, :]).reshape(B, H, p * p, k) if _gg is None
                    else _gg)  # G_ak G_bk
        self._P, self._Cjj = products if products is not None else self.products(U, H)
        self.shape = (B, U.shape[0], H * k)

    @staticmethod
    def products(U: np.ndarray, H: int):
        """(P (H p p, m m): row (j, a, b) the outer product ``u_ja u_jb'`` of U's columns
        (j p + a, j p + b); Cjj (H, p, p): the diagonal blocks of U'U)."""
        m = U.shape[0]
        Uc = U.reshape(m, H, -1).transpose(1, 2, 0)  # (H, p, m): column a of block j
        P = (Uc[:, :, None, :, None] * Uc[:, None, :, None, :]).reshape(-1, m * m)
        return P, np.einsum("jai,jbi->jab", Uc, Uc)

    def matvec(self, x):
        """M x (B, m) for x (B, H k)."""
        B, H, p, k = self.G.shape
        return (self.G @ x.reshape(B, H, k, 1)).reshape(B, H * p) @ self.U.T

    def rmatvec(self, w):
        """M' w (B, H k) for w (B, m)."""
        B, H, p, k = self.G.shape
        return (self._GT @ (w @ self.U).reshape(B, H, p, 1)).reshape(B, H * k)

    def gram(self, cols):
        """M_F M_F' (B, m, m) = sum_j U_j G_j,F G_j,F' U_j' over the columns F where ``cols`` is True."""
        B, H, p, k = self.G.shape
        D = self._GG @ cols.reshape(B, H, k, 1).astype(float)  # (B, H, p p, 1): G_j,F G_j,F'
        m = self.U.shape[0]
        return (D.reshape(B, H * p * p) @ self._P).reshape(B, m, m)

    def take(self, rows):
        """The problems selected by ``rows`` (a (B,) mask or indices)."""
        return StepBlocks(self.U, self.G[rows], (self._P, self._Cjj), self._GG[rows])

    def column_norms_sq(self):
        """diag(M'M) (B, H k): ``G_j[:, k]' U_j'U_j G_j[:, k]``."""
        B, H, p, k = self.G.shape
        out = np.zeros((B, H, k))
        for a in range(p):
            for b in range(p):
                out += self._Cjj[None, :, a, b, None] * self.G[:, :, a] * self.G[:, :, b]
        return out.reshape(B, H * k)


class MpcProblem:
    """Short-horizon tracking MPC over coil activations for one ball.

    Every control period, for the horizon j = 0..H-1:

        min  sum_j |x_j+1 - x*_j+1|_Q^2 (terminal: LQR cost-to-go P) + |u_j - u*_j|_R^2 + mu |v_j|^2
        s.t. x_j+1 = Ad x_j + Bd u_j,  u_j = G(r_j) v_j,  0 <= v_j <= 1

    with the force model evaluated at the measured position for j = 0 and at the
    reference positions after (the linearised force model along the plan).  The
    states are condensed out, leaving a box-constrained least-squares problem in
    the activations of the coils near the ball (``condensed``).  ``solve`` forms
    the same problem with 2H instead of 6H rows (``reduced``) from the per-step G
    and the horizon's constant prediction blocks (precomputed once) and solves
    it with the allocator's block pivoting (allocator.solve_box_lsq_batch, all balls
    in lockstep) with racing restarts for a slow ball (mpc_qp.solve_racing),
    warm-started from the previous period's activations shifted by one step
    (coils matched by index), in at most ``cfg.mpc_max_rounds`` rounds (a ball left
    unsolved gets the LQR law for the period).  The same Q, R and units as the LQR tracker.
    """

    def __init__(self, platform: Platform, period_s: float, cfg: TrackerConfig, horizon_steps: int = 10,
                 neighbourhood_radius_m: float = 0.06, regularization: float = 1e-6):
        self.platform = platform
        self.H = int(horizon_steps)
        self.max_rounds = int(cfg.mpc_max_rounds) or None
        self._K = lqr_gain(platform, period_s, cfg)  # the fallback of a ball past max_rounds
        self.fallbacks = 0  # ball-periods that got the LQR law (QP not solved in max_rounds)
        self.radius = neighbourhood_radius_m
        self.Ad, self.Bd = platform.discrete_double_integrator(period_s)
        self.sx = 1.0 / np.array([cfg.position_unit_m, cfg.velocity_unit_mps] * 2)
        self.su = 1.0 / cfg.force_unit_n
        self.sqQ = np.sqrt(np.asarray(cfg.q, float))
        self.sqR = np.sqrt(np.asarray(cfg.r, float))
        self.Lp = np.linalg.cholesky(_dare_cost(platform, period_s, cfg)).T  # P = Lp' Lp
        self.mu = regularization * self.su ** 2
        self.powers = [np.linalg.matrix_power(self.Ad, j) for j in range(self.H + 1)]
        self._precompute()
        self._warm = {}
        self.qp_method = "racing"  # or "pivoting": allocator.solve_box_lsq_batch alone (the reference)
        self.last_iterations = None  # the last solve's rounds per ball

    def _precompute(self):
        """The horizon's constant prediction blocks, weights folded in.

        ``_W`` (H, 4, 4): the state-error weight after step j (sqrt Q scaled; the last
        one the terminal factor Lp scaled); ``_Phi`` (H, H, 4, 2): block (j, i) is
        ``W_j Ad^(j-i) Bd``, the weighted effect of step i's force [N] on the state after
        step j (zero for i > j); ``_Pw`` (H, 4, 4): ``Ad^(j+1)``; ``_rw`` (2,): force weight;
        ``_U3`` (H, 2H, 2): the column blocks of the upper Cholesky factor U of the
        2H x 2H Hessian in forces C (block (i, l) ``sum_j Phi_ji' Phi_jl``, plus ``rw^2``
        on the diagonal blocks), so that ``condensed``'s A'A is ``M'M`` with
        ``M = U blockdiag(G_i)`` (2H rows instead of A's 6H); ``_Kb`` (2H, 4H) and
        ``_Ku`` (2H, 2H): ``U'^-1 Phi'`` and ``U'^-1 rw^2``, so that A'b is ``M'c`` with
        ``c = Kb b_state + Ku u*``; ``_cx``, ``_cy`` (K,): coil coordinates [m].
        """
        from scipy.linalg import solve_triangular

        H = self.H
        W = np.empty((H, 4, 4))
        W[:] = (self.sqQ * self.sx)[:, None] * np.eye(4)
        W[-1] = self.Lp * self.sx[None, :]
        self._W = W
        self._Phi = np.zeros((H, H, 4, 2))
        for j in range(H):
            for i in range(j + 1):
                self._Phi[j, i] = W[j] @ (self.powers[j - i] @ self.Bd)
        self._Pw = np.array(self.powers[1:])
        self._rw = self.sqR * self.su
        C = np.einsum("jiab,jlac->iblc", self._Phi, self._Phi).reshape(2 * H, 2 * H)
        C += np.diag(np.tile(self._rw ** 2, H))
        L = np.linalg.cholesky(C)  # C = L L', U = L'
        self._U = np.ascontiguousarray(L.T)
        self._U3 = np.ascontiguousarray(self._U.reshape(2 * H, H, 2).transpose(1, 0, 2))
        self._products = StepBlocks.products(self._U, H)
        self._Kb = solve_triangular(L, self._Phi.transpose(1, 3, 0, 2).reshape(2 * H, 4 * H), lower=True)
        self._Ku = solve_triangular(L, np.diag(np.tile(self._rw ** 2, H)), lower=True)
        self._cx, self._cy = (np.ascontiguousarray(c) for c in self.platform.coil_positions.T)

    def _setup(self, x0s, xrefs, urefs):
        """The per-ball data of one period for B balls at once.

        Args:
            x0s: (B, 4) estimated states; xrefs: (H+1, B, 4) reference states from
            now; urefs: (H, B, 2) reference forces [N].
        Returns:
            near (B, K) bool: the coils within the radius [m] of the ball or of its
            reference over the horizon (Platform.coils_near's test); r (B, H, 2): the
            force model positions [m], the measured one for step 0 and the reference
            after; c (B, 2H): the ``reduced`` right-hand sides; b (B, H, 4): the
            weighted free-response state errors ``-W_j (Ad^(j+1) x0 - x*_j+1)``.
        """
        H, B = self.H, x0s.shape[0]
        r = np.empty((B, H, 2))
        r[:, 0, 0], r[:, 0, 1] = x0s[:, 0], x0s[:, 2]
        r[:, 1:] = xrefs[1:H][:, :, [0, 2]].transpose(1, 0, 2)
        px = np.concatenate([x0s[:, :1], xrefs[:, :, 0].T], axis=1)  # (B, H + 2) [m]
        py = np.concatenate([x0s[:, 2:3], xrefs[:, :, 2].T], axis=1)
        dx = px[:, :, None] - self._cx
        dy = py[:, :, None] - self._cy
        near = (dx * dx + dy * dy <= self.radius * self.radius).any(axis=1)
        e0 = np.matmul(self._Pw, x0s[:, None, :, None])[..., 0] - xrefs[1:H + 1].transpose(1, 0, 2)
        b = -np.matmul(self._W, e0[..., None])[..., 0]  # (B, H, 4)
        c = b.reshape(B, 4 * H) @ self._Kb.T + urefs[:H].transpose(1, 0, 2).reshape(B, 2 * H) @ self._Ku.T
        return near, r, c, b

    def condensed(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray):
        """The box least-squares form min |A v - b|^2 + mu |v|^2, 0 <= v <= 1, of one ball's MPC.

        Args:
            x0: (4,) estimated state; xref: (H+1, 4) reference states from now;
            uref: (H, 2) reference forces [N].
        Returns:
            (A, b, G (H, 2, K'), coils (K',)); v stacks the H steps' activations of ``coils``.
        """
        H = self.H
        near, r, _, bs = self._setup(x0[None], xref[:, None], uref[:, None])
        coils = np.flatnonzero(near[0])
        k = coils.size
        G = self.platform.G(r[0], coils)  # (H, 2, k)
        A = np.zeros((6 * H, H * k))
        # state rows: block (j, i) = W_j Ad^(j-i) Bd G_i, block lower triangular
        A[:4 * H] = np.matmul(self._Phi, G[None]).transpose(0, 2, 1, 3).reshape(4 * H, H * k)
        # force rows: block diagonal sqrt(R) G_j
        A[4 * H:].reshape(H, 2, H, k)[np.arange(H), :, np.arange(H), :] = self._rw[:, None] * G
        b = np.concatenate([bs[0].ravel(), (self._rw * uref[:H]).ravel()])
        return A, b, G, coils

    def reduced(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray):
        """``condensed``'s problem with 2H rows: (M (2H, n), c (2H,), G (H, 2, K'), coils (K',))
        with ``M'M = A'A`` and ``M'c = A'b`` (the same minimiser), formed without A."""
        near, r, c, _ = self._setup(x0[None], xref[:, None], uref[:, None])
        coils = np.flatnonzero(near[0])
        G = self.platform.G(r[0], coils)
        return self._reduced_matrix(G), c[0], G, coils

    def _reduced_matrix(self, G):
        """M (2H, H K') of ``reduced``: U blockdiag(G_j) from one ball's G (H, 2, K')."""
        return np.matmul(self._U3, G).transpose(1, 0, 2).reshape(2 * self.H, G.shape[0] * G.shape[2])

    def _warm_guess(self, key, coils):
        """Last period's activations (H, K') under ``key`` shifted by one step (the last step
        repeated) on ``coils``; NaN for coils it did not have (or no last period)."""
        warm = self._warm.get(key)
        if warm is not None and np.array_equal(warm[0], coils):
            return np.vstack([warm[1][1:], warm[1][-1:]])
        guess = np.full((self.H, coils.size), np.nan)
        if warm is not None and warm[0].size:
            prev_coils, prev_v = warm
            shifted = np.vstack([prev_v[1:], prev_v[-1:]])
            pos = np.minimum(np.searchsorted(prev_coils, coils), prev_coils.size - 1)
            hit = prev_coils[pos] == coils
            guess[:, hit] = shifted[:, pos[hit]]
        return guess

    def _solve_balls(self, keys, x0s, xrefs, urefs):
        """Forces (B, 2) [N] now and per ball (activations (H, K'), coils (K',), G (H, 2, K')).

        The B reduced problems are padded to the widest coil set (zero columns, held
        at 0) and solved together (mpc_qp.solve_racing: allocator.solve_box_lsq_batch's
        pivoting with racing restarts for the slow ones; ``qp_method = "pivoting"``: the
        pivoting alone), each warm-started under its key.  A ball whose problem is not
        solved in ``max_rounds`` rounds gets the LQR law, u* - K (x_hat - x*) (what the MPC
        gives while no bound is active, its terminal weight being the LQR cost-to-go); its
        activations are then its warm start (last period's shifted, NaN where none), kept
        for the next period.
        """
        H, B = self.H, x0s.shape[0]
        near, r, c, _ = self._setup(x0s, xrefs, urefs)
        coils = [np.flatnonzero(row) for row in near]
        kmax = max(cb.size for cb in coils)
        G = np.zeros((B, H, 2, kmax))
        guess = np.zeros((B, H, kmax))
        for b, (key, cb) in enumerate(zip(keys, coils)):
            G[b, :, :, :cb.size] = self.platform.G(r[b], cb)
            guess[b, :, :cb.size] = self._warm_guess(key, cb)
        M = StepBlocks(self._U, G, self._products)
        state = initial_partition(guess.reshape(B, -1), M.rmatvec(c))
        solver = solve_racing if self.qp_method == "racing" else solve_box_lsq_batch
        v, self.last_iterations = solver(M, c, self.mu, state, max_iter=self.max_rounds)
        unsolved = np.flatnonzero(np.isnan(v[:, 0]) if kmax else [])
        if self.max_rounds is None:  # unbounded: finish every problem exactly
            for b in unsolved:
                v[b] = solve_bvls(self._reduced_matrix(G[b]), c[b], self.mu)[0]
            unsolved = unsolved[:0]
        vv = v.reshape(B, H, kmax)
        forces = np.einsum("bak,bk->ba", G[:, 0], vv[:, 0])
        if unsolved.size:  # out of rounds: the LQR law, warm start kept
            forces[unsolved] = urefs[0, unsolved] - (x0s[unsolved] - xrefs[0, unsolved]) @ self._K.T
            vv[unsolved] = guess[unsolved]
            self.fallbacks += unsolved.size
        per_ball = []
        for b, (key, cb) in enumerate(zip(keys, coils)):
            vb = vv[b, :, :cb.size].copy()
            per_ball.append((vb, cb, G[b, :, :, :cb.size]))
            self._warm[key] = (cb, vb)
        return forces, per_ball

    def solve(self, ball: int, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray):
        """Desired force (2,) [N] for one ball now, and the activations (H, K') with their coils.

        Arguments as for ``condensed``; ``ball`` keys the warm start.
        """
        forces, [(vv, coils, _)] = self._solve_balls([ball], x0[None], xref[:, None], uref[:, None])
        return forces[0], vv, coils

    def solve_all(self, x0s: np.ndarray, xrefs: np.ndarray, urefs: np.ndarray) -> np.ndarray:
        """Desired forces (B, 2) [N] for B balls now: ``solve`` for every ball b (warm start
        keyed b), the B problems formed and solved together.

        Args:
            x0s: (B, 4) estimated states; xrefs: (H+1, B, 4) reference states from now;
            urefs: (H, B, 2) reference forces [N].
        """
        return self._solve_balls(range(x0s.shape[0]), x0s, xrefs, urefs)[0]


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

    def summary(self) -> str:
        """One line on the periods solved so far: solve wall times [ms] and the ball-periods
        that got the LQR law (``tracker.mpc_max_rounds``)."""
        t = np.asarray(self.solve_times_s) * 1e3
        if t.size == 0:
            return "MPC: no period solved"
        balls = t.size * self._traj.num_balls
        fb, rounds = self._problem.fallbacks, self._problem.max_rounds
        bound = f"QP unsolved in {rounds} rounds" if rounds else "no round bound"
        return (f"MPC: {t.size} periods, solve median {np.median(t):.1f} / p99 {np.percentile(t, 99):.1f} / "
                f"max {t.max():.1f} ms; {fb} of {balls} ball-periods ({100.0 * fb / balls:.1f} %) on the "
                f"LQR law ({bound})")

    def _horizon(self, time: float):
        """Reference states (H+1, M, 4) and forces (H, M, 2) from ``time``, held after the end
        (Trajectory.reference_at at time + j period, j = 0..H)."""
        tr, H = self._traj, self._problem.H
        n = np.searchsorted(tr.t, time + np.arange(H + 1) * self._ts + 1e-9, side="right") - 1
        n = np.clip(n, 0, len(tr.t) - 1)
        if len(tr.t) < 2:
            return tr.x[n], np.zeros((H,) + tr.x.shape[1:2] + (2,))
        us = tr.u[np.minimum(n[:H], len(tr.t) - 2)]
        us[n[:H] >= len(tr.t) - 1] = 0.0
        return tr.x[n], us

    def _calc(self, context, output):
        import time as _time

        t0 = _time.perf_counter()
        xh = self._xhat.Eval(context).reshape(-1, 4)
        xr, ur = self._horizon(context.get_time())
        out = self._problem.solve_all(xh, xr, ur)
        self.solve_times_s.append(_time.perf_counter() - t0)
        output.SetFromVector(out.ravel())
