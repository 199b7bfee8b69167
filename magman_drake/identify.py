"""Identify the force-model gain, eddy-current drag and rolling resistance from a logged run.

Model, per ball and axis over each control period [t_k, t_k+1] (currents held):

    m_eff (v_k+1 - v_k) / h = kappa F_model - b v_mean - mu_r m g v_mean / |v_mean|

where F_model is the force of the logged currents at the logged position by
the platform model (eq. 1.8), kappa a gain of the whole force model, b the
drag [N s/m] and mu_r the rolling-resistance coefficient.  Linear in
(kappa, b, mu_r): solved by least squares (scipy.linalg.lstsq).  Samples where
a ball is slower than ``min_speed_mps`` are left out of the rolling term's
direction (it is undefined at rest).
"""

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lstsq

from .plant import GRAVITY_MPS2
from .platform import Platform


class IdentificationError(ValueError):
    """A log that cannot be identified from; one line."""


@dataclass
class Identified:
    force_gain: float
    viscous_drag_n_s_per_m: float
    rolling_resistance: float
    residual_rms_n: float
    samples: int

    def platform_overrides(self, platform: Platform) -> dict:
        """Platform fields that make the model match: the force constant c scaled by the gain."""
        return {"force_c": platform.params.force_c * self.force_gain}


def identify(log: dict, platform: Platform, min_speed_mps: float = 5e-3) -> Identified:
    """Fit (kappa, b, mu_r) to a log with keys t, x (S, M, 4), currents (S, K).

    The currents logged at t_k+1 are the ones held over [t_k, t_k+1].
    """
    for key in ("t", "x", "currents"):
        if key not in log:
            raise IdentificationError(f"the log has no '{key}' array (need t, x, currents)")
    t = np.asarray(log["t"], float)
    x = np.asarray(log["x"], float)
    cur = np.asarray(log["currents"], float)
    if len(t) < 10:
        raise IdentificationError(f"the log has {len(t)} samples; need at least 10")
    h = np.diff(t)
    v = x[:, :, [1, 3]]
    p = x[:, :, [0, 2]]
    s, m = x.shape[:2]
    rows_a, rows_y = [], []
    act = platform.current_to_activation(cur[1:])  # (S-1, K) held over [t_k, t_k+1]
    pmid = 0.5 * (p[1:] + p[:-1])
    G = platform.G(pmid.reshape(-1, 2)).reshape(s - 1, m, 2, -1)
    f_model = np.einsum("smak,sk->sma", G, act)
    vmean = 0.5 * (v[1:] + v[:-1])
    speed = np.linalg.norm(vmean, axis=-1, keepdims=True)
    moving = (speed > min_speed_mps)
    unit = np.divide(vmean, speed, out=np.zeros_like(vmean), where=moving)
    y = platform.m_eff * (v[1:] - v[:-1]) / h[:, None, None]
    rows_a = np.stack([f_model, -vmean, -platform.ball_mass * GRAVITY_MPS2 * unit], axis=-1).reshape(-1, 3)
    rows_y = y.reshape(-1)
    keep = np.repeat(moving, 2, axis=-1).reshape(-1)
    if keep.sum() < 10:
        raise IdentificationError("the balls hardly move in this log (need samples faster than "
                                  f"{min_speed_mps * 1e3:.0f} mm/s)")
    theta, *_ = lstsq(rows_a[keep], rows_y[keep])
    resid = rows_a[keep] @ theta - rows_y[keep]
    return Identified(force_gain=float(theta[0]), viscous_drag_n_s_per_m=float(theta[1]),
                      rolling_resistance=float(theta[2]), residual_rms_n=float(np.sqrt(np.mean(resid ** 2))),
                      samples=int(keep.sum()))


def write_identified(result: Identified, platform: Platform, path: str, source: str) -> None:
    """Write a system-config fragment (platform and plant sections) with the identified values."""
    import yaml

    doc = {
        "platform": result.platform_overrides(platform),
        "plant": {"viscous_drag_n_s_per_m": result.viscous_drag_n_s_per_m,
                  "rolling_resistance": result.rolling_resistance},
    }
    header = (f"# Identified by `magman identify {source}`: force gain {result.force_gain:.4f}, "
              f"{result.samples} samples, residual RMS {result.residual_rms_n * 1e3:.3f} mN.\n"
              "# Merge these sections into a systems/*.yaml to simulate the identified platform.\n")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(header + yaml.safe_dump(doc, sort_keys=False))
