"""Obstacle shapes on the plate: circles and axis-aligned rectangles, with signed distances.

Plain data (scenario files load them; the planner, plots and Meshcat read them), SI units.
"""


from dataclasses import dataclass, field

import numpy as np


def _zeros2() -> np.ndarray:
    return np.zeros(2)


@dataclass
class Circle:
    """Circular obstacle: centre [m] and radius [m]."""

    center: np.ndarray = field(default_factory=_zeros2)
    radius: float = 0.0

    def distance(self, p) -> np.ndarray:
        """Signed distance [m] from points p (..., 2) to the circle's boundary (eq. 4.15)."""
        p = np.asarray(p, dtype=float)
        return np.linalg.norm(p - self.center, axis=-1) - self.radius


@dataclass
class Rectangle:
    """Axis-aligned rectangular obstacle [m]; the planner covers it with circles (fig. 4.2)."""

    min: np.ndarray = field(default_factory=_zeros2)
    max: np.ndarray = field(default_factory=_zeros2)

    def distance(self, p) -> np.ndarray:
        """Signed distance [m] from points p (..., 2) to the rectangle's boundary."""
        p = np.asarray(p, dtype=float)
        c = 0.5 * (self.min + self.max)
        h = 0.5 * (self.max - self.min)
        q = np.abs(p - c) - h
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(np.max(q, axis=-1), 0.0)
        return outside + inside
