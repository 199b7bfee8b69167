"""The ``plant:`` section of a system config: the real platform's unmodelled effects, which
the simulated plant and the emulated platform apply (model.plant, model.contacts)."""

from dataclasses import dataclass


@dataclass
class PlantEffectsConfig:
    """Unmodelled effects of the real platform (thesis 6.3, 6.6), each off at 0 / false.

    rolling_resistance: coefficient mu_r; force -mu_r m g v/|v| (smoothed below 1 mm/s).
    viscous_drag_n_s_per_m: eddy-current drag b; force -b v [N s/m].
    coil_gain_std: per-coil relative gain error, drawn once (seeded): true v_n' = (1 + e_n) v_n.
    force_model_bias: relative bias of the whole force model: true c = (1 + bias) c.
    current_lag_s: first-order lag of the coil currents behind the command [s].
    current_quantum_a: the coil driver's current resolution [A] (0 = continuous).
    mass_error: relative error of the ball mass: true m = (1 + mass_error) m.
    walls: a stiff wall at the plate bounds (the ball centre cannot leave them).
    seed: for the drawn gain errors.
    """

    rolling_resistance: float = 0.0
    viscous_drag_n_s_per_m: float = 0.0
    coil_gain_std: float = 0.0
    force_model_bias: float = 0.0
    current_lag_s: float = 0.0
    current_quantum_a: float = 0.0
    mass_error: float = 0.0
    walls: bool = False
    seed: int = 0
