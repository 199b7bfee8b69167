"""The DEPMan platform model (platforms.md section 2): an electrode array moving dielectric
microparticles by (travelling-wave) dielectrophoresis.

Electrode k is driven by A cos(omega t + phi_k) with a fixed amplitude A [V]; the inputs are the
phases phi [rad] (periodic, unbounded).  With the phasors w_k = A exp(j phi_k), the field per volt
gamma_k and its gradient lam_a,k of each electrode (:class:`~magman_drake.model.dep_field.ElectrodeField`),
the field phasor E = sum_k w_k gamma_k and its derivatives D_a = d E / d r_a = sum_k w_k lam_a,k,
the time-averaged force on a particle of Clausius-Mossotti factor K is

    F_a = 2 k_DEP Re[ K sum_b E_b conj(D_a,b) ],   a = x, y, z,

a Hermitian quadratic form w^H H_a(r) w (hence non-convex allocation).  The particle centre is at
the fixed height ``height_m``; the planar dynamics are overdamped, x' = mu F_xy.

Every force evaluation sums over all electrodes (as the package does).  Pure NumPy, SI units.
"""

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from magman_drake.model.dep_field import ElectrodeField


@dataclass
class DepManParams:
    """Constants of DEPMan; defaults are DistCtrl4DistMan.jl's (platforms.md 2.1-2.4)."""

    yaml_tag: ClassVar[str] = "DepMan"  # selects it in a typed variant: platform: !DepMan {...}

    electrode_rows: int = 16  # along y
    electrode_cols: int = 16  # along x
    electrode_pitch_m: float = 100e-6
    electrode_origin_m: list[float] = field(default_factory=lambda: [0.0, 0.0])
    height_m: float = 100e-6  # the particle centre above the electrode plane
    amplitude_v: float = 20.0
    # k_DEP = pi eps0 eps_m R^3 [F m^2 = C^2 s^2/(kg m)... i.e. N m^2 / V^2]; Clausius-Mossotti factor
    k_dep_n_m2_per_v2: float = 3.47538687303371e-23
    cm_factor_real: float = -0.461847136009005
    cm_factor_imag: float = -0.145447673066018
    # overdamped dynamics x' = mu F [m/(N s)]
    mobility_m_per_n_s: float = 5.4426e5
    # the vertical force the allocation asks for (levitation, the package's simulation)
    levitation_force_n: float = 3.34e-11
    control_period_s: float = 0.04
    # the planner's lateral-force disc [N]: the smallest force the allocator reached, with the
    # levitation, in 12 directions at 15 positions over [0.2, 1.3] mm on the default array
    # (model/dep_allocation.reachable_lateral_force), rounded down
    max_lateral_force_n: float = 0.9e-9
    # inferred from k_DEP with eps_m = 80 (platforms.md 2.1): for drawing and contact only
    particle_radius_m: float = 25e-6
    # the centre distance particles keep in a plan: closer than ~200 um two particles share the
    # electrodes under them and the allocator misses the disc's 0.9 nN on each (2 particles,
    # random directions at 0.8 nN: 1-7 of 8 reached at 60-150 um, 8 of 8 at 200-400 um)
    min_separation_m: float = 200e-6


class DepMan:
    """Electrode array and DEP force of one DEPMan configuration (a nonlinear force model:
    :class:`~magman_drake.model.force_model.NonlinearForceModel`).

    Inputs are the electrode phases [rad] in the electrode order of
    :class:`~magman_drake.model.dep_field.ElectrodeField` (n = j * cols + i, like MagMan's coils).
    :meth:`force` is the lateral force (the interface's); :meth:`force3` the full 3-D one.
    """

    linear_in_inputs = False

    def __init__(self, params: DepManParams | None = None):
        self.params = p = params if params is not None else DepManParams()
        if not p.height_m > 0 or not p.amplitude_v > 0 or not p.mobility_m_per_n_s > 0:
            raise ValueError("height_m, amplitude_v and mobility_m_per_n_s must be > 0")
        self.field = ElectrodeField(p.electrode_cols, p.electrode_rows, p.electrode_pitch_m,
                                    p.electrode_origin_m)
        self.height = float(p.height_m)
        self.amplitude = float(p.amplitude_v)
        self.cm = complex(p.cm_factor_real, p.cm_factor_imag)
        self.k_dep = float(p.k_dep_n_m2_per_v2)
        #: the radius [N] of the lateral-force disc the planner may use (a measurement of the
        #: reachable set, :func:`~magman_drake.model.dep_allocation.reachable_lateral_force`)
        self.max_lateral_force_n = float(p.max_lateral_force_n)

    # ---- the force-model interface (model/force_model.py) -----------------
    @property
    def num_inputs(self) -> int:
        """K: one phase per electrode."""
        return self.field.electrode_positions.shape[0]

    @property
    def actuator_positions(self) -> np.ndarray:
        """(K, 2) [m]: the electrode centres."""
        return self.field.electrode_positions

    @property
    def input_lower(self) -> np.ndarray:
        """(K,) -inf: phases are periodic, unbounded."""
        return np.full(self.num_inputs, -np.inf)

    @property
    def input_upper(self) -> np.ndarray:
        """(K,) inf."""
        return np.full(self.num_inputs, np.inf)

    def force(self, r, v):
        """(M, 2) [N]: the lateral DEP force on particles at ``r`` (M, 2) [m] from phases ``v`` (K,) [rad]."""
        return self.force3(r, v)[:, :2]

    def force_jacobians(self, r, v):
        """(dF/dr (M, 2, 2) [N/m], dF/dphi (M, 2, K) [N/rad]) of the lateral force."""
        r = np.atleast_2d(np.asarray(r, dtype=float))
        Jr = np.empty((r.shape[0], 2, 2))
        Jv = np.empty((r.shape[0], 2, self.num_inputs))
        for k, rk in enumerate(r):
            _, jr, jv = self.force3_jacobians(rk, v)
            Jr[k], Jv[k] = jr[:2, :2], jv[:2]
        return Jr, Jv

    def actuators_near(self, r, radius):
        """The electrodes within ``radius`` [m] of any position in ``r`` (M, 2)."""
        r = np.atleast_2d(np.asarray(r, dtype=float))
        d = np.linalg.norm(self.actuator_positions[None] - r[:, None], axis=-1)
        return np.flatnonzero(np.any(d <= radius, axis=0))

    # ---- the DEP force --------------------------------------------------
    def phasors(self, phi) -> np.ndarray:
        """(K,) [V]: w = A exp(j phi); a NaN phase is an electrode switched off (0 V), as in the package."""
        phi = np.asarray(phi, dtype=float)
        if phi.shape != (self.num_inputs,):
            raise ValueError(f"expected {self.num_inputs} phases, got shape {phi.shape}")
        w = self.amplitude * np.exp(1j * np.nan_to_num(phi))
        w[np.isnan(phi)] = 0.0
        return w

    def point(self, r) -> np.ndarray:
        """(3,) [m]: a planar position (2,) at the particle height (a (3,) point is kept)."""
        r = np.asarray(r, dtype=float).ravel()
        return np.array([r[0], r[1], self.height]) if r.size == 2 else r

    def field_matrix(self, r) -> np.ndarray:
        """(K, 12): the electrodes' field data at ``r`` (2,) or (3,) [m], all the force needs:
        columns 0-2 gamma_k [1/m], column 3 + 3 a + b lam_a,k,b [1/m^2]."""
        g, lam, _ = self.field.derivatives(self.point(r))
        return np.hstack([g, lam.transpose(1, 0, 2).reshape(g.shape[0], 9)])

    @staticmethod
    def _fields(G, w):
        """(E (3,), D (3, 3)) [V/m, V/m^2]: the field phasor and D[a, b] = d E_b / d r_a."""
        ED = w @ G
        return ED[:3], ED[3:].reshape(3, 3)

    def force3_from(self, G, w) -> np.ndarray:
        """(3,) [N] from the field matrix ``G`` of :meth:`field_matrix` and the phasors ``w`` (K,)."""
        E, D = self._fields(G, w)
        return 2.0 * self.k_dep * np.real(self.cm * (np.conj(D) @ E))

    def force3(self, r, phi) -> np.ndarray:
        """(M, 3) [N]: the DEP force on particles at ``r`` (M, 2) (at the height) or (M, 3) [m]."""
        r = np.atleast_2d(np.asarray(r, dtype=float))
        w = self.phasors(phi)
        return np.array([self.force3_from(self.field_matrix(rk), w) for rk in r])

    def phase_jacobian_from(self, G, w) -> np.ndarray:
        """(3, K) [N/rad]: dF_a/dphi_k from the field matrix and phasors (d w_k / d phi_k = j w_k)."""
        E, D = self._fields(G, w)
        gD = np.conj(D) @ G[:, :3].T  # (3, K): gamma_k . conj(D_a)
        lE = (G[:, 3:].reshape(-1, 3, 3) @ E).T  # (3, K): lam_a,k . E
        return 2.0 * self.k_dep * np.real(self.cm * 1j * (w[None] * gD - np.conj(w)[None] * lE))

    def force3_jacobians(self, r, phi):
        """At one position ``r`` (2,) or (3,) [m]: ``(F (3,) [N], dF/dr (3, 3) [N/m],
        dF/dphi (3, K) [N/rad])``; ``dF/dr[a, c] = d F_a / d r_c``."""
        g, lam, third = self.field.derivatives(self.point(r), third=True)
        w = self.phasors(phi)
        E = w @ g
        D = np.einsum("k,akb->ab", w, lam)
        T = np.einsum("k,cakb->cab", w, third)  # T[c, a, b] = d D[a, b] / d r_c
        F = 2.0 * self.k_dep * np.real(self.cm * (np.conj(D) @ E))
        # dF_a/dr_c = 2 k Re[K sum_b (D_cb conj(D_ab) + E_b conj(T_cab))]
        Jr = 2.0 * self.k_dep * np.real(self.cm * (np.conj(D) @ D.T + np.einsum("b,cab->ac", E, np.conj(T))))
        G = np.hstack([g, lam.transpose(1, 0, 2).reshape(g.shape[0], 9)])
        return F, Jr, self.phase_jacobian_from(G, w)

    def velocity(self, r, phi) -> np.ndarray:
        """(M, 2) [m/s]: the overdamped dynamics x' = mu F_xy."""
        return self.params.mobility_m_per_n_s * self.force(r, phi)
