"""The MagMan platform model (thesis 1.2.2): coil grid, current scaling, force field.

Pure NumPy, no Drake systems, so that the allocator, the planner, the
benchmarks and the LeafSystems share one implementation.  SI units throughout:
metres, seconds, newtons, amperes, kilograms.

Symbols follow the thesis:

* ``f(i)``  current scaling, eq. 1.2; ``v_n = f(i_n)^2`` in [0, 1], eq. 1.11.
* ``G(r)``  force model, eq. 1.6-1.8: the force on a ball at ``r`` is
  ``F = G(r) v`` with ``G_n(r) = c (r - r_n) / (|r - r_n|^2 + d^2)^3``.
"""


import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from magman_drake.model.force_model import linear_force_jacobians

# m_eff = ROLLING_MASS_FACTOR m for a solid ball rolling without slipping (eq. 1.10):
# m + I / r^2 with I = 2/5 m r^2.
ROLLING_MASS_FACTOR = 7.0 / 5.0

@dataclass
class PlatformParams:
    """Constants of the platform; every field may be overridden in a config.

    Defaults are the thesis's values (1.2.1, 1.2.2, eq. 3.7) and this
    project's ball (a 10 mm steel ball).
    """

    yaml_tag: ClassVar[str] = "MagMan"  # selects it in a typed variant: platform: !MagMan {...}

    coil_rows: int = 8
    coil_cols: int = 8
    coil_pitch_m: float = 0.025
    coil_origin_m: list[float] = field(default_factory=lambda: [0.0, 0.0])
    plate_min_m: list[float] = field(default_factory=lambda: [-0.025, -0.025])
    plate_max_m: list[float] = field(default_factory=lambda: [0.200, 0.200])
    # eq. 1.5: c [N m^5 per unit v] and d [m] for the 10 mm ball.
    force_c: float = -2.041e-10
    force_d_m: float = 0.0133
    # eq. 1.2: f(i) = a atan(b |i| + e i^2) sgn(i).
    scaling_a: float = 0.998
    scaling_b_per_a: float = 2.51
    scaling_e_per_a2: float = 5.38
    current_max_a: float = 0.44
    ball_radius_m: float = 0.010
    ball_density_kg_m3: float = 7850.0


def check_grid_within_plate(platform: "Platform") -> None:
    """Refuse (ValueError) a platform description whose coil grid reaches beyond its plate: a
    grid enlarged without its plate.  Not a property of every Platform: a region of the plate
    used on its own (a xylophone lane) is narrower than the grid on purpose."""
    p = platform.params
    lo, hi = platform.coil_positions.min(axis=0), platform.coil_positions.max(axis=0)
    if np.any(lo < platform.plate_min - 1e-12) or np.any(hi > platform.plate_max + 1e-12):
        pitch = p.coil_pitch_m
        raise ValueError(
            f"the {p.coil_rows} x {p.coil_cols} coil grid spans {np.round(lo, 4).tolist()} to "
            f"{np.round(hi, 4).tolist()} m, beyond the plate {platform.plate_min.tolist()} to "
            f"{platform.plate_max.tolist()} m (the plate does not follow the grid): set plate_min_m and "
            f"plate_max_m, e.g. {np.round(lo - pitch, 4).tolist()} and {np.round(hi + pitch, 4).tolist()} "
            f"(one pitch beyond the outer coils)")


class Platform:
    """Coil grid, ball and force model of one MagMan configuration.

    Coils are numbered row-major: coil ``n = j * cols + i`` sits at
    ``origin + pitch * (i, j)``.  The first implementation of the force-model interface
    (:class:`~magman_drake.model.force_model.LinearForceModel`): inputs are the coil
    activations v in [0, 1], F = G(r) v.
    """

    linear_in_inputs = True

    def __init__(self, params: PlatformParams | None = None):
        self.params = p = params if params is not None else PlatformParams()
        if p.coil_rows < 1 or p.coil_cols < 1:
            raise ValueError("coil_rows and coil_cols must be >= 1")
        if p.force_d_m <= 0 or p.coil_pitch_m <= 0 or p.ball_radius_m <= 0:
            raise ValueError("force_d_m, coil_pitch_m and ball_radius_m must be > 0")
        ii, jj = np.meshgrid(np.arange(p.coil_cols), np.arange(p.coil_rows))
        self.coil_positions = np.column_stack(
            [ii.ravel() * p.coil_pitch_m + p.coil_origin_m[0],
             jj.ravel() * p.coil_pitch_m + p.coil_origin_m[1]])
        self.plate_min = np.asarray(p.plate_min_m, dtype=float)
        self.plate_max = np.asarray(p.plate_max_m, dtype=float)
        self.c = float(p.force_c)
        self.d2 = float(p.force_d_m) ** 2
        self.ball_radius = float(p.ball_radius_m)
        self.ball_mass = 4.0 / 3.0 * math.pi * p.ball_radius_m ** 3 * p.ball_density_kg_m3
        self.m_eff = ROLLING_MASS_FACTOR * self.ball_mass
        self.current_limit = float(p.current_max_a)
        # The current at which v = f(i)^2 reaches 1 (the model's saturation).
        self.current_at_full = float(self.f_inv(1.0))

    @property
    def num_coils(self) -> int:
        return self.coil_positions.shape[0]

    # ---- what every platform has (the force-set ones' names, model/force_set_platform.py) ----
    @property
    def object_radius_m(self) -> float:
        """[m]: the ball's radius."""
        return self.ball_radius

    @property
    def workspace_min(self) -> np.ndarray:
        """(2,) [m]: the plate's lower corner."""
        return self.plate_min.copy()

    @property
    def workspace_max(self) -> np.ndarray:
        """(2,) [m]: the plate's upper corner."""
        return self.plate_max.copy()

    # ---- the force-model interface (model/force_model.py) -----------------
    @property
    def num_inputs(self) -> int:
        """K: one activation per coil."""
        return self.num_coils

    @property
    def actuator_positions(self) -> np.ndarray:
        """(K, 2) [m]: the coil centres."""
        return self.coil_positions

    @property
    def input_lower(self) -> np.ndarray:
        """(K,) zeros: an activation v = f(i)^2 is never negative."""
        return np.zeros(self.num_coils)

    @property
    def input_upper(self) -> np.ndarray:
        """(K,) ones: v = 1 is the model's saturation (eq. 1.11)."""
        return np.ones(self.num_coils)

    def force(self, r, v):
        """(M, 2) [N]: G(r) v for positions ``r`` (M, 2) [m] and activations ``v`` (K,)."""
        return self.G(np.atleast_2d(r)) @ np.asarray(v, dtype=float)

    def force_jacobians(self, r, v):
        """(dF/dr (M, 2, 2) [N/m], dF/dv = G (M, 2, K))."""
        return linear_force_jacobians(self, r, v)

    def actuators_near(self, r, radius):
        """The coils within ``radius`` [m] of any position in ``r`` (M, 2)."""
        return self.coils_near(r, radius)

    # ---- current scaling, eq. 1.2 and 1.12 -------------------------------
    def f(self, i):
        """f(i) of eq. 1.2 (dimensionless), elementwise for currents ``i`` [A]."""
        p = self.params
        i = np.asarray(i, dtype=float)
        a = np.abs(i)
        return p.scaling_a * np.arctan(p.scaling_b_per_a * a + p.scaling_e_per_a2 * a * a) * np.sign(i)

    def f_inv(self, s):
        """Inverse of f for ``s`` >= 0: the non-negative current [A] with f(i) = s."""
        p = self.params
        s = np.asarray(s, dtype=float)
        z = np.tan(np.clip(s, 0.0, None) / p.scaling_a)
        b, e = p.scaling_b_per_a, p.scaling_e_per_a2
        return (-b + np.sqrt(b * b + 4.0 * e * z)) / (2.0 * e)

    def activation_to_current(self, v):
        """Coil activation v in [0, 1] -> current [A], eq. 1.12: i = f^-1(sqrt(v))."""
        return self.f_inv(np.sqrt(np.clip(np.asarray(v, dtype=float), 0.0, 1.0)))

    def current_to_activation(self, i):
        """Coil current [A] -> activation v = f(i)^2 (eq. 1.11)."""
        return self.f(i) ** 2

    # ---- force model, eq. 1.6-1.8 ----------------------------------------
    def G(self, r, coils=None):
        """Force model for balls at ``r``.

        Args:
            r: ball positions [m], shape (M, 2) (or (2,) for one ball).
            coils: optional index array selecting K' of the K coils.
        Returns:
            (M, 2, K') array [N per unit activation]; the force on ball k is
            ``G[k] @ v``.  For ``r`` of shape (2,) the result is (2, K').
        """
        r = np.asarray(r, dtype=float)
        single = r.ndim == 1
        r = np.atleast_2d(r)
        cp = self.coil_positions if coils is None else self.coil_positions[coils]
        delta = r[:, None, :] - cp[None, :, :]  # (M, K, 2)
        s = np.einsum("mka,mka->mk", delta, delta) + self.d2
        g = self.c * delta / (s ** 3)[:, :, None]  # (M, K, 2)
        g = np.transpose(g, (0, 2, 1))  # (M, 2, K)
        return g[0] if single else g

    def dG(self, r, coils=None):
        """Position derivative of G: ``dG[k, a, b, n] = d G_{a,n}(r_k) / d r_b``.

        Args:
            r: ball positions [m], shape (M, 2).
        Returns:
            (M, 2, 2, K') array [N/m per unit activation].
        """
        r = np.atleast_2d(np.asarray(r, dtype=float))
        cp = self.coil_positions if coils is None else self.coil_positions[coils]
        delta = r[:, None, :] - cp[None, :, :]  # (M, K, 2)
        s = np.einsum("mka,mka->mk", delta, delta) + self.d2  # (M, K)
        s3 = s ** -3
        s4 = s ** -4
        eye = np.eye(2)
        # c [delta_ab s^-3 - 6 delta_a delta_b s^-4]
        out = self.c * (eye[None, None] * s3[:, :, None, None]
                        - 6.0 * delta[:, :, :, None] * delta[:, :, None, :] * s4[:, :, None, None])
        return np.transpose(out, (0, 2, 3, 1))  # (M, 2, 2, K)

    def forces(self, r, currents):
        """Force [N] on each ball at ``r`` (M, 2) from coil ``currents`` (K,) [A]: (M, 2)."""
        return self.force(r, self.current_to_activation(currents))

    def coils_near(self, r, radius):
        """Indices of coils within ``radius`` [m] of any of the positions ``r`` (M, 2)."""
        r = np.atleast_2d(np.asarray(r, dtype=float))
        d2 = ((r[:, None, :] - self.coil_positions[None, :, :]) ** 2).sum(-1)
        return np.flatnonzero((d2 <= radius * radius).any(axis=0))

    # ---- geometry ----------------------------------------------------------
    def on_plate(self, r) -> np.ndarray:
        """Whether each position (M, 2) [m] lies within the plate bounds (eq. 3.7)."""
        r = np.atleast_2d(np.asarray(r, dtype=float))
        return np.all((r >= self.plate_min - 1e-12) & (r <= self.plate_max + 1e-12), axis=1)

    def double_integrator(self):
        """Continuous (A, B) of one ball, state [x, xd, y, yd], input [Fx, Fy] (eq. 3.6)."""
        A = np.zeros((4, 4))
        A[0, 1] = A[2, 3] = 1.0
        B = np.zeros((4, 2))
        B[1, 0] = B[3, 1] = 1.0 / self.m_eff
        return A, B

    def discrete_double_integrator(self, h):
        """Exact ZOH discretisation (Ad, Bd) with step ``h`` [s]; equals RK4 of eq. 4.10."""
        Ad = np.eye(4)
        Ad[0, 1] = Ad[2, 3] = h
        Bd = np.zeros((4, 2))
        Bd[0, 0] = Bd[2, 1] = 0.5 * h * h / self.m_eff
        Bd[1, 0] = Bd[3, 1] = h / self.m_eff
        return Ad, Bd
