"""Discrete trajectories (x*[n], u*[n]) and the straight-line minimum-jerk reference.

A :class:`Trajectory` is what the planner produces and what the tracker
follows: knots ``t`` (N,) [s], states ``x`` (N, M, 4) as [x, xd, y, yd]
[m, m/s] (or (N, M, 2) as [x, y] [m] where the dynamics are first order, DEPMan's), held forces
``u`` (N-1, M, 2) [N] (u[n] acts on [t_n, t_n+1)), and optionally MagMan's coil activations
``v`` (N-1, K), currents (N-1, K) [A] and the coil positions (K, 2) [m] they refer to.

Every platform's actuator inputs are ``inputs`` (N-1, K) (MagMan: the activations; DEPMan:
electrode phases [rad]; AcouMan: transducer phases [rad]) over ``actuators`` (K, 2) [m], and
``input_detail`` holds what else a knot's inputs need (AcouMan: ``pressure_points``
(N-1, M, 3) [m, m, Pa]); a plan file stores each under its own name.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import LeafSystem

from magman_drake import npz_input
from magman_drake.model.force_set_platform import ObjectDynamics
from magman_drake.model.platform import Platform
from magman_drake.npz_input import NpzError, read_npz

STATE_WIDTHS = (4, 2)  # [x, xd, y, yd] per ball, or [x, y] where the dynamics are first order
# scalars of the platform a plan file may carry (name -> what it is), Trajectory.constants
PLATFORM_CONSTANT_KEYS = {"height_m": "DEPMan's particle height above the electrodes [m]",
                          "amplitude_v": "DEPMan's electrode amplitude [V]"}
# input_detail arrays a plan file may carry (name -> what it is)
INPUT_DETAIL_KEYS = {"pressure_points": "(N-1, M, 3) pressure points [x m, y m, P Pa] (AcouMan)"}


@dataclass
class Trajectory:
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    v: np.ndarray | None = None
    currents: np.ndarray | None = None
    coils: np.ndarray | None = None
    report: dict = field(default_factory=dict)
    inputs: np.ndarray | None = None
    actuators: np.ndarray | None = None
    input_detail: dict = field(default_factory=dict)
    constants: dict = field(default_factory=dict)  # PLATFORM_CONSTANT_KEYS -> float

    def __post_init__(self):
        self.t = np.asarray(self.t, dtype=float)
        self.x = np.asarray(self.x, dtype=float)
        self.u = np.asarray(self.u, dtype=float)
        n = self.t.shape[0]
        if self.x.ndim != 3 or self.x.shape[0] != n or self.x.shape[2] not in STATE_WIDTHS:
            raise ValueError(f"x must be (N, M, 4) or (N, M, 2) with N = len(t) = {n}, got {self.x.shape}")
        if self.u.shape != (n - 1, self.x.shape[1], 2):
            raise ValueError(f"u must be (N-1, M, 2) = {(n - 1, self.x.shape[1], 2)}, got {self.u.shape}")
        if self.inputs is not None:
            self.inputs = np.asarray(self.inputs, dtype=float)
            if self.inputs.ndim != 2 or self.inputs.shape[0] != n - 1:
                raise ValueError(f"inputs must be (N-1, K) with N - 1 = {n - 1}, got {self.inputs.shape}")
        if self.actuators is not None:
            self.actuators = np.asarray(self.actuators, dtype=float)
            if self.inputs is not None and self.actuators.shape != (self.inputs.shape[1], 2):
                raise ValueError(f"actuators must be (K, 2) = ({self.inputs.shape[1]}, 2), got {self.actuators.shape}")
        self.input_detail = {k: np.asarray(a, dtype=float) for k, a in self.input_detail.items()}
        for k, a in self.input_detail.items():
            if a.shape[:1] != (n - 1,):
                raise ValueError(f"input_detail {k!r} must have N - 1 = {n - 1} rows, got {a.shape}")

    @property
    def state_width(self) -> int:
        """4 ([x, xd, y, yd]) or 2 ([x, y], first-order dynamics)."""
        return self.x.shape[2]

    @property
    def num_balls(self) -> int:
        return self.x.shape[1]

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def index_at(self, time: float) -> int:
        """Knot index n with t_n <= time < t_n+1 (clamped to [0, N-1])."""
        n = int(np.searchsorted(self.t, time + 1e-9, side="right")) - 1
        return min(max(n, 0), len(self.t) - 1)

    def reference_at(self, time: float):
        """(x*, u*) held at the knot at or before ``time``: (M, 4), (M, 2).

        After the last knot the final state is held with zero feedforward (eq. 5.3).
        """
        n = self.index_at(time)
        if n >= len(self.t) - 1:
            return self.x[-1], np.zeros_like(self.u[0])
        return self.x[n], self.u[n]

    def coil_reach(self, threshold: float = 0.05) -> float:
        """Largest distance [m] from a coil with activation > ``threshold`` to the nearest ball.

        NaN without activations.  Compare with the allocator's neighbourhood radius.
        """
        if self.v is None or self.coils is None or not np.any(self.v > threshold):
            return float("nan")
        r = self.positions()[:-1]  # (N-1, M, 2) positions over each held step
        d = np.linalg.norm(r[:, :, None, :] - self.coils[None, None, :, :], axis=-1).min(axis=1)  # (N-1, K)
        return float(d[self.v > threshold].max())

    def positions(self) -> np.ndarray:
        """(N, M, 2) ball positions [m]."""
        return self.x if self.state_width == 2 else self.x[:, :, [0, 2]]

    def save(self, path: str) -> None:
        """Write an .npz with t, x, u, v, currents, coils and the report as JSON text."""
        arrays = {"t": self.t, "x": self.x, "u": self.u}
        for k in ("v", "currents", "coils", "inputs", "actuators"):
            if getattr(self, k) is not None:
                arrays[k] = getattr(self, k)
        if self.inputs is None and self.v is not None and self.coils is not None:
            arrays["inputs"], arrays["actuators"] = self.v, self.coils  # every platform's names
        for k, a in self.input_detail.items():
            if k in arrays or k == "report":
                raise ValueError(f"input_detail {k!r} would overwrite the plan file's {k!r}")
            arrays[k] = a
        for k, c in self.constants.items():
            if k not in PLATFORM_CONSTANT_KEYS:
                raise ValueError(f"constant {k!r} is not one of {', '.join(PLATFORM_CONSTANT_KEYS)}")
            arrays[k] = np.array(float(c))
        arrays["report"] = np.array(json.dumps(jsonable(self.report)))
        from magman_drake.atomic import save_npz

        save_npz(path, **arrays)  # exactly ``path``, atomically

    @classmethod
    def load(cls, path: str) -> "Trajectory":
        """Read a trajectory written by :meth:`save` (``magman plan --out``).

        Every problem is one NpzError line ``PATH: KEY: message``: not a readable .npz, an array
        missing or of the wrong shape, NaN or inf anywhere, fewer than 2 knots, times that do
        not increase strictly.  Whether the motion is possible on a platform is
        :func:`check_on_platform`."""
        what = "a trajectory from `magman plan --out`"
        data = read_npz(path, what)
        hint = (" (this looks like a log from `magman sim --log`, not a trajectory)"
                if "currents" in data and "x_hat" in data else "")
        t = npz_input.array(data, "t", path, "(N,) knot times [s]", ndim=1, hint=hint)
        if len(t) < 2:
            raise NpzError(f"{path}: t: {len(t)} knot{'s' if len(t) != 1 else ''}; a trajectory needs at least 2")
        npz_input.strictly_increasing(t, "t", path)
        n = len(t)
        x_shape = f"(N, M, 4) = ({n}, M, 4) states [x, xd, y, yd] (or ({n}, M, 2) [x, y])"
        x = npz_input.array(data, "x", path, x_shape, ndim=3, hint=hint)
        if x.shape[0] != n or x.shape[2] not in STATE_WIDTHS or x.shape[1] < 1:
            raise NpzError(f"{path}: x: expected {x_shape}, got shape {x.shape}")
        m = x.shape[1]
        u_shape = f"(N-1, M, 2) = ({n - 1}, {m}, 2) forces [N]"
        u = npz_input.array(data, "u", path, u_shape, ndim=3, hint=hint)
        if u.shape != (n - 1, m, 2):
            raise NpzError(f"{path}: u: expected {u_shape}, got shape {u.shape}")
        kw = {"t": t, "x": x, "u": u}
        coils = None
        if "coils" in data:
            coils = npz_input.array(data, "coils", path, "(K, 2) coil positions [m]", ndim=2)
            if coils.shape[1] != 2:
                raise NpzError(f"{path}: coils: expected (K, 2) coil positions [m], got shape {coils.shape}")
            kw["coils"] = coils
        for k in ("v", "currents"):
            if k not in data:
                continue
            k_coils = "K" if coils is None else str(len(coils))
            shape = f"(N-1, K) = ({n - 1}, {k_coils}) per coil"
            a = npz_input.array(data, k, path, shape, ndim=2)
            if a.shape[0] != n - 1:
                raise NpzError(f"{path}: {k}: expected {shape}, got shape {a.shape}")
            if coils is None:
                raise NpzError(f"{path}: {k}: given without coils (K, 2), the positions its columns refer to")
            if a.shape[1] != len(coils):
                raise NpzError(f"{path}: {k}: {a.shape[1]} columns, but coils has {len(coils)} coils")
            kw[k] = a
        if "inputs" in data and "v" not in data:
            a = npz_input.array(data, "inputs", path, f"(N-1, K) = ({n - 1}, K) actuator inputs", ndim=2)
            act = npz_input.array(data, "actuators", path, "(K, 2) actuator positions [m]", ndim=2)
            if a.shape[0] != n - 1 or act.shape != (a.shape[1], 2):
                raise NpzError(f"{path}: inputs: expected (N-1, K) = ({n - 1}, K) over actuators (K, 2), "
                               f"got {a.shape} and {act.shape}")
            kw["inputs"], kw["actuators"] = a, act
            detail = {}
            for k, what in INPUT_DETAIL_KEYS.items():
                if k in data:
                    d = npz_input.array(data, k, path, what, ndim=3)
                    if d.shape[0] != n - 1:
                        raise NpzError(f"{path}: {k}: expected {what}, got shape {d.shape}")
                    detail[k] = d
            kw["input_detail"] = detail
            constants = {}
            for k, what in PLATFORM_CONSTANT_KEYS.items():
                if k in data:
                    c = npz_input.array(data, k, path, what, ndim=0)
                    constants[k] = float(c)
            kw["constants"] = constants
        report = {}
        if "report" in data:
            try:
                report = json.loads(str(data["report"]))
            except ValueError as e:
                raise NpzError(f"{path}: report: not JSON text ({e})") from None
            if not isinstance(report, dict):
                raise NpzError(f"{path}: report: expected a JSON object, got {type(report).__name__}")
        return cls(report=report, **kw)


# A trajectory faster than the coils can make a ball is refused: the bound is the speed reached
# from the scenario's fastest start or goal speed by the strongest force all coils together can
# put on a ball anywhere on the plate (an upper bound: sum of each coil's force at full activation)
# over the plate's diagonal, with this margin.
SPEED_MARGIN = 1.25
PLATE_TOLERANCE_M = 1e-4


def coil_speed_limit(platform: Platform, start_speed_mps: float = 0.0, grid: int = 41) -> float:
    """The fastest [m/s] a ball can move on ``platform``: from ``start_speed_mps``, accelerated over
    the plate's diagonal by an upper bound of the coils' force, times SPEED_MARGIN."""
    lo, hi = platform.plate_min, platform.plate_max
    xs, ys = np.meshgrid(np.linspace(lo[0], hi[0], grid), np.linspace(lo[1], hi[1], grid))
    g = platform.G(np.column_stack([xs.ravel(), ys.ravel()]))  # (S, 2, K) [N] per unit activation
    f_max = float(np.linalg.norm(g, axis=1).sum(axis=-1).max())
    a_max = f_max / platform.m_eff
    return SPEED_MARGIN * math.sqrt(start_speed_mps ** 2 + 2.0 * a_max * float(np.linalg.norm(hi - lo)))


def check_on_platform(traj: Trajectory, platform: Platform, path: str, start_speed_mps: float = 0.0) -> None:
    """Every knot's position on the plate and speed within :func:`coil_speed_limit`; else NpzError
    ``PATH: x: knot n, ball k: ...`` for the first knot that is not."""
    r = traj.positions()
    tol = PLATE_TOLERANCE_M  # a planned knot on the edge may be a solver tolerance beyond it
    on = np.all((r >= platform.plate_min - tol) & (r <= platform.plate_max + tol), axis=-1)
    if not on.all():
        n, k = (int(i) for i in np.argwhere(~on)[0])
        raise NpzError(f"{path}: x: knot {n}, ball {k}: position [{r[n, k, 0]:.4g}, {r[n, k, 1]:.4g}] m is off the "
                       f"plate [{platform.plate_min.tolist()}, {platform.plate_max.tolist()}] m")
    speed = np.linalg.norm(traj.x[:, :, [1, 3]], axis=-1)
    limit = coil_speed_limit(platform, start_speed_mps)
    if speed.max() > limit:
        n, k = np.unravel_index(int(np.argmax(speed)), speed.shape)
        raise NpzError(f"{path}: x: knot {n}, ball {k}: speed {speed[n, k]:.4g} m/s is more than the coils can "
                       f"give a ball on this plate ({limit:.2f} m/s)")


def concatenate(first: Trajectory, second: Trajectory, tol_m: float = 1e-6) -> Trajectory:
    """``first`` followed by ``second`` (whose t[0] is shifted to first's end).

    The final state of ``first`` must equal the initial state of ``second``
    (positions within ``tol_m``).  Coil activations are kept only when both
    trajectories give them over the same coils.
    """
    if first.num_balls != second.num_balls:
        raise ValueError(f"cannot join {first.num_balls} and {second.num_balls} balls")
    gap = np.abs(first.x[-1][:, [0, 2]] - second.x[0][:, [0, 2]]).max()
    if gap > tol_m:
        raise ValueError(f"trajectories do not meet: {gap * 1e3:.3f} mm apart")
    t = np.concatenate([first.t, second.t[1:] - second.t[0] + first.t[-1]])
    x = np.concatenate([first.x, second.x[1:]])
    u = np.concatenate([first.u, second.u])
    kw = {}
    if (first.v is not None and second.v is not None and first.coils is not None
            and second.coils is not None and np.array_equal(first.coils, second.coils)):
        kw = {"v": np.concatenate([first.v, second.v]), "coils": first.coils}
        if first.currents is not None and second.currents is not None:
            kw["currents"] = np.concatenate([first.currents, second.currents])
    report = {"segments": [first.report, second.report], "segment_start_s": [0.0, float(first.t[-1])]}
    return Trajectory(t=t, x=x, u=u, report=report, **kw)


def jsonable(o):
    """``o`` with NumPy arrays and scalars turned into plain Python, non-finite floats into
    None / "inf" / "-inf", recursively through dicts, lists and tuples (for strict JSON)."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else (None if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def knot_count(horizon: float, period: float) -> int:
    """N = ceil(T / Ts) + 1 knots (eq. 4.16), tolerant of float round-off."""
    return int(math.ceil(horizon / period - 1e-9)) + 1


def _quintic(p0, v0, p1, v1, T, tau):
    """Quintic with zero end accelerations: positions, velocities at tau = t/T in [0, 1]."""
    # Basis for p(s) = sum c_k s^k, s in [0, 1], with dp/ds = T v.
    dp = p1 - p0
    a0, a1 = p0, v0 * T
    a3 = 10 * dp - 6 * v0 * T - 4 * v1 * T
    a4 = -15 * dp + 8 * v0 * T + 7 * v1 * T
    a5 = 6 * dp - 3 * v0 * T - 3 * v1 * T
    s = tau[:, None]
    pos = a0 + a1 * s + a3 * s ** 3 + a4 * s ** 4 + a5 * s ** 5
    vel = (a1 + 3 * a3 * s ** 2 + 4 * a4 * s ** 3 + 5 * a5 * s ** 4) / T
    return pos, vel


def minimum_jerk(platform: Platform, starts, goals, horizon: float, period: float = 0.01) -> Trajectory:
    """Straight-line minimum-jerk reference from start to goal states.

    Args:
        starts, goals: (M, 4) states [x, xd, y, yd] (positions in m, velocities in m/s).
        horizon: T [s]; period: knot spacing target Ts [s] (N = ceil(T/Ts) + 1).
    Returns:
        A Trajectory whose feedforward u*[n] = m_eff (xd*[n+1] - xd*[n]) / h is the
        minimum-jerk acceleration averaged over each step, so that the held force
        reproduces the knot velocities exactly.
    """
    starts = np.atleast_2d(starts)
    goals = np.atleast_2d(goals)
    n = knot_count(horizon, period)
    t = np.linspace(0.0, horizon, n)
    tau = t / horizon
    m = starts.shape[0]
    x = np.zeros((n, m, 4))
    for k in range(m):
        for axis, (ip, iv) in enumerate(((0, 1), (2, 3))):
            pos, vel = _quintic(starts[k, ip], starts[k, iv], goals[k, ip], goals[k, iv], horizon, tau)
            x[:, k, ip] = pos[:, 0]
            x[:, k, iv] = vel[:, 0]
    h = np.diff(t)[:, None, None]
    u = platform.m_eff * (x[1:, :, [1, 3]] - x[:-1, :, [1, 3]]) / h
    return Trajectory(t=t, x=x, u=u, report={"kind": "minimum_jerk", "horizon_s": horizon})


def minimum_jerk_rollout(dynamics: ObjectDynamics, starts_m, goals_m, horizon: float, period: float) -> Trajectory:
    """A straight-line reference of objects with linear ``dynamics`` (a force-set platform's), at rest
    at both ends, that is an exact trajectory of the model sampled every knot.

    The minimum-jerk (quintic) profile from ``starts_m`` to ``goals_m`` (M, 2) [m] over ``horizon``
    [s] gives the targets; each knot's held force u*[n] [N] makes the highest derivative the state
    holds (the position for first order, the velocity for second) reach the profile's at the next
    knot from the state the forces before it reached, and x*[n+1] = Ad x*[n] + Bd u*[n]
    (ObjectDynamics.discrete over the knot spacing; N = ceil(T / period) + 1).  First order: the
    positions are the profile's exactly; second order: the velocities are, and the positions drift
    from the profile by the held force's difference from the profile's (the last knot's are the
    goal to that drift).
    """
    starts = np.atleast_2d(np.asarray(starts_m, dtype=float))
    goals = np.atleast_2d(np.asarray(goals_m, dtype=float))
    n = knot_count(horizon, period)
    t = np.linspace(0.0, horizon, n)
    h = float(t[1] - t[0])
    m, w = starts.shape[0], dynamics.state_width
    pos, vel = _quintic(starts.ravel(), np.zeros(2 * m), goals.ravel(), np.zeros(2 * m), horizon, t / horizon)
    profile = np.stack([dynamics.state(p, v) for p, v in zip(pos.reshape(-1, 2), vel.reshape(-1, 2))])
    profile = profile.reshape(n, m, w)
    Ad, Bd = dynamics.discrete(h)
    rows = np.asarray(dynamics.position_index) + (dynamics.order - 1)  # position (order 1) or velocity rows
    Binv = np.linalg.inv(Bd[rows])
    x = np.zeros((n, m, w))
    u = np.zeros((n - 1, m, 2))
    x[0] = profile[0]
    for k in range(n - 1):
        free = x[k] @ Ad.T
        u[k] = (profile[k + 1][:, rows] - free[:, rows]) @ Binv.T
        x[k + 1] = free + u[k] @ Bd.T
    return Trajectory(t=t, x=x, u=u, report={"kind": "minimum_jerk_rollout", "horizon_s": horizon})


class TrajectorySource(LeafSystem):
    """A planned discrete trajectory as reference signals, held at each knot.

    Outputs at time t the knot n with t_n <= t < t_n+1: ``reference_states``
    (4M, or 2M for first-order states) x*[n] and ``reference_forces`` (2M) u*[n] [N]; after the last knot,
    x*[N-1] and zero force (eq. 5.3).
    """

    def __init__(self, trajectory: Trajectory):
        super().__init__()
        self._traj = trajectory
        m = trajectory.num_balls
        self._x = self.DeclareVectorOutputPort(
            "reference_states", trajectory.state_width * m, self._calc_x, prerequisites_of_calc={self.time_ticket()})
        self._u = self.DeclareVectorOutputPort(
            "reference_forces", 2 * m, self._calc_u, prerequisites_of_calc={self.time_ticket()})

    @property
    def trajectory(self) -> Trajectory:
        return self._traj

    def _calc_x(self, context, output):
        output.SetFromVector(self._traj.reference_at(context.get_time())[0].ravel())

    def _calc_u(self, context, output):
        output.SetFromVector(self._traj.reference_at(context.get_time())[1].ravel())
