"""Platforms planned in a force set: the seam between a nonlinear force model and the planner,
the tracker, the simulated station and the replay (thesis 4.6, 7.1).

MagMan's force is linear in its activations, so its transcription keeps u = G(x) v (eq. 4.12).
DEPMan's (a Hermitian form in the electrode phasors) and AcouMan's (a pressure point behind the
ball) are not: the planner plans the lateral force u in the disc |u| <= ``max_lateral_force_n``
the platform's allocator can reach everywhere in its workspace, and the allocator turns each
knot's (or tick's) force into the actuator inputs, warm-started from the last ones.  What the
rest of the project needs from such a platform is :class:`ForceSetPlatform`:

* the force model (:class:`~magman_drake.model.force_model.NonlinearForceModel`), for the
  independent recomputation of a plan's forces from its stored inputs;
* the objects' dynamics (:class:`ObjectDynamics`): per axis first order r' = gain F (DEPMan,
  overdamped) or second order r'' = -drag r' + gain F (AcouMan, MagMan), linear in the force,
  hence linear equalities of the transcription;
* the allocator (:meth:`ForceSetPlatform.make_allocator`): forces (M, 2) [N] at positions
  (M, 2) [m] -> inputs (K,), with the force those inputs really give;
* the workspace, the objects' size and separation, the control period and the sensor's delay,
  and how to draw it (its actuators and the length unit a person reads it in).

Implementations: :class:`~magman_drake.model.depman_platform.DepManPlatform`,
:class:`~magman_drake.model.acouman_platform.AcouManPlatform`.  SI units throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class ObjectDynamics:
    """Per-axis linear dynamics of one object under the lateral force F [N].

    ``order`` 1: r' = gain F (gain a mobility [m/(N s)]); the object's state is [x, y] [m].
    ``order`` 2: r'' = -drag_per_s r' + gain F (gain [1/kg] = m/(N s^2)); the state is
    [x, xd, y, yd] [m, m/s] (MagMan's layout).
    """

    order: int
    gain: float
    drag_per_s: float = 0.0

    def __post_init__(self):
        if self.order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {self.order!r}")
        if not self.gain > 0 or not self.drag_per_s >= 0:
            raise ValueError("gain must be > 0 and drag_per_s >= 0")

    @property
    def state_width(self) -> int:
        """Entries of one object's state: 2 ([x, y]) or 4 ([x, xd, y, yd])."""
        return 2 * self.order

    @property
    def position_index(self) -> list[int]:
        """Where x and y sit in one object's state."""
        return [0, 1] if self.order == 1 else [0, 2]

    def positions(self, x) -> np.ndarray:
        """(..., 2) [m]: the positions of states ``x`` (..., state_width)."""
        return np.asarray(x)[..., self.position_index]

    def velocities(self, x, force=None) -> np.ndarray:
        """(..., 2) [m/s]: second order, the states' velocities; first order, gain * ``force``
        (the velocity the held force gives; zero without one)."""
        x = np.asarray(x)
        if self.order == 2:
            return x[..., [1, 3]]
        if force is None:
            return np.zeros(x.shape[:-1] + (2,))
        return self.gain * np.asarray(force)

    def state(self, position, velocity=None) -> np.ndarray:
        """One object's state (state_width,) from a position (2,) [m] (and a velocity [m/s],
        ignored for first order)."""
        p = np.asarray(position, dtype=float)
        if self.order == 1:
            return p.copy()
        v = np.zeros(2) if velocity is None else np.asarray(velocity, dtype=float)
        return np.array([p[0], v[0], p[1], v[1]])

    def continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (w, w), B (w, 2)): x' = A x + B F for one object."""
        if self.order == 1:
            return np.zeros((2, 2)), self.gain * np.eye(2)
        a = np.array([[0.0, 1.0], [0.0, -self.drag_per_s]])
        b = np.array([[0.0], [self.gain]])
        A = np.zeros((4, 4))
        B = np.zeros((4, 2))
        A[:2, :2] = A[2:, 2:] = a
        B[:2, :1] = B[2:, 1:] = b
        return A, B

    def discrete(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(Ad, Bd): exact zero-order-hold discretisation over ``h`` [s] (F held)."""
        A, B = self.continuous()
        w = A.shape[0]
        E = np.zeros((w + 2, w + 2))
        E[:w, :w], E[:w, w:] = A, B
        Ed = expm(E * h)
        return Ed[:w, :w], Ed[:w, w:]


@dataclass
class InputAllocation:
    """What an allocator made of requested forces.

    inputs: (K,) the actuator inputs (DEPMan: electrode phases [rad]; AcouMan: transducer
        phases [rad]).
    force: (M, 2) [N]: the lateral force those inputs give the objects (the model's, at the
        positions asked for).
    success: every object's force within the allocator's tolerance.
    detail: platform-specific arrays worth keeping (AcouMan: ``pressure_points`` (M, 3)
        [m, m, Pa]).
    """

    inputs: np.ndarray
    force: np.ndarray
    success: bool
    detail: dict = field(default_factory=dict)


@runtime_checkable
class InputAllocator(Protocol):
    def solve(self, r: np.ndarray, F: np.ndarray, warm_start: np.ndarray | None = None) -> InputAllocation:
        """Inputs giving forces ``F`` (M, 2) [N] to objects at ``r`` (M, 2) [m], from the inputs
        ``warm_start`` (K,) (the last tick's; None: the allocator's own start)."""


@runtime_checkable
class ForceSetPlatform(Protocol):
    """A platform planned in its reachable force disc (module docstring)."""

    #: the platform's name for people ("DEPMan", "AcouMan")
    name: str
    #: what one input is, with its unit (for plots and reports), e.g. "electrode phase [rad]"
    input_label: str
    #: the unit positions are shown in: (metres per unit, its name), e.g. (1e-6, "um")
    display_unit: tuple[float, str]
    #: how one actuator is drawn: "square" (an electrode, side ``actuator_size_m``) or "disc"
    #: (a transducer, diameter ``actuator_size_m``)
    actuator_shape: str

    @property
    def dynamics(self) -> ObjectDynamics: ...

    @property
    def control_period_s(self) -> float: ...

    @property
    def measurement_delay_s(self) -> float:
        """[s]: how late the sensor reports a position (0: none)."""

    @property
    def object_radius_m(self) -> float: ...

    @property
    def min_separation_m(self) -> float:
        """[m]: the centre distance two objects must keep (before the plan's safety margin)."""

    @property
    def max_lateral_force_n(self) -> float:
        """[N]: the radius of the force disc the planner uses."""

    @property
    def workspace_min(self) -> np.ndarray:
        """(2,) [m]: the lower corner of where the objects' centres may go."""

    @property
    def workspace_max(self) -> np.ndarray:
        """(2,) [m]: the upper corner."""

    @property
    def actuator_positions(self) -> np.ndarray:
        """(K, 2) [m]: one per input column of a plan file's ``inputs``."""

    @property
    def actuator_size_m(self) -> float:
        """[m]: the side (electrode) or diameter (transducer) of one actuator, for drawing."""

    def make_allocator(self, num_objects: int, seed: int = 0) -> InputAllocator: ...

    def plan_constants(self) -> dict:
        """The platform's scalars a plan file stores beside its inputs (trajectory.PLATFORM_CONSTANT_KEYS;
        DEPMan: ``height_m``, ``amplitude_v``), without which its inputs do not say what they give."""

    def input_force(self, r: np.ndarray, inputs: np.ndarray, detail: dict | None = None) -> np.ndarray:
        """(M, 2) [N]: the force the stored ``inputs`` (K,) (and ``detail``, one knot's) give
        objects at ``r`` (M, 2): the model's recomputation a plan's forces are checked against."""


def disc_polygon(radius: float, sides: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """(A (sides, 2), b (sides,)): A u <= b is the regular polygon inscribed in the disc
    |u| <= ``radius`` (a convex, linear inner approximation: every u it admits is reachable)."""
    a = 2.0 * np.pi * (np.arange(sides) + 0.5) / sides
    A = np.column_stack([np.cos(a), np.sin(a)])
    return A, np.full(sides, radius * np.cos(np.pi / sides))


@dataclass(frozen=True)
class DetailLayout:
    """How one tick's ``InputAllocation.detail`` travels as a flat vector between Drake systems
    (the allocator's ``input_detail`` output, the plant's input): the arrays named in ``fields``
    as (name, shape), concatenated in that order.  DEPMan's force needs no detail (size 0);
    AcouMan's needs ``pressure_points`` (M, 3) [m, m, Pa] (size 3 M)."""

    fields: tuple = ()

    @classmethod
    def of(cls, detail: dict, keys) -> "DetailLayout":
        """The layout of the arrays of ``detail`` whose names are in ``keys`` (in ``keys``' order)."""
        return cls(tuple((k, tuple(np.shape(detail[k]))) for k in keys if k in detail))

    @property
    def size(self) -> int:
        return int(sum(int(np.prod(shape)) for _, shape in self.fields))

    def flatten(self, detail: dict) -> np.ndarray:
        """(size,): the layout's arrays of ``detail``, raveled and concatenated."""
        parts = [np.asarray(detail[k], dtype=float).reshape(shape).ravel() for k, shape in self.fields]
        return np.concatenate(parts) if parts else np.zeros(0)

    def unflatten(self, vector) -> dict:
        """The detail dict of a flat ``vector`` (size,)."""
        v = np.asarray(vector, dtype=float)
        if v.shape != (self.size,):
            raise ValueError(f"a detail vector of this layout has {self.size} entries, got {v.shape}")
        out, i = {}, 0
        for k, shape in self.fields:
            n = int(np.prod(shape))
            out[k] = v[i:i + n].reshape(shape).copy()
            i += n
        return out
