"""Identify the force-model gain, eddy-current drag and rolling resistance from a logged run.

Model, per ball and axis over each control period [t_k, t_k+1] (currents held):

    m_eff (v_k+1 - v_k) / h = kappa F_model - b v_mean - mu_r m g v_mean / |v_mean|

where F_model is the force of the coil currents at the logged position by
the platform model (eq. 1.8), kappa a gain of the whole force model, b the
drag [N s/m] and mu_r the rolling-resistance coefficient.  Linear in
(kappa, b, mu_r): solved by least squares (scipy.linalg.lstsq).  Samples where
a ball is slower than ``min_speed_mps`` are left out of the rolling term's
direction (it is undefined at rest).

The coils' current may lag the commanded (logged) current by a first-order
time constant tau; F_model then uses the period-average of the lagged current.
tau is found by a 1-D search (scipy.optimize.minimize_scalar, bounded) of the
least-squares residual, so a lag does not masquerade as a weaker force.
"""

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lstsq

from magman_drake import npz_input, typed_config
from magman_drake.atomic import write_text
from magman_drake.config import PLATFORM_CHECKS
from magman_drake.errors import MagmanError
from magman_drake.model.effects import PlantEffectsConfig
from magman_drake.model.plant import GRAVITY_MPS2
from magman_drake.model.platform import Platform


class IdentificationError(MagmanError):
    """A log that cannot be identified from; one line."""


@dataclass
class Identified:
    force_gain: float
    viscous_drag_n_s_per_m: float
    rolling_resistance: float
    residual_rms_n: float
    samples: int
    current_lag_s: float = 0.0
    # parameters the free fit put outside what the config loader accepts (name -> that value);
    # they were fitted again within the range (fit_ranges), and are not identifiable from the log
    outside_range: dict = field(default_factory=dict)

    def platform_overrides(self, platform: Platform) -> dict:
        """Platform fields that make the model match: the force constant c scaled by the gain."""
        return {"force_c": platform.params.force_c * self.force_gain}


def lagged_period_currents(commands: np.ndarray, period_s: float, lag_s: float) -> np.ndarray:
    """Period-average current [A] (S', K) of a first-order lag driven by held ``commands`` (S', K)."""
    if lag_s <= 0:
        return commands
    a = np.exp(-period_s / lag_s)
    w = lag_s / period_s * (1.0 - a)  # weight of the initial deviation in the period average
    out = np.empty_like(commands)
    i = commands[0].copy()  # assume settled at the first command
    for k, c in enumerate(commands):
        out[k] = c + (i - c) * w
        i = c + (i - c) * a
    return out


LOG_WHAT = "a log from `magman sim --log` or `magman run --log`"
MIN_SAMPLES = 10


def identify(log: dict, platform: Platform, min_speed_mps: float = 5e-3, max_lag_s: float = 0.03,
             lag_s: float | None = None, source: str = "<log>") -> Identified:
    """Fit (kappa, b, mu_r) and the current lag tau to a log with keys t, x (S, M, 4), currents (S, K).

    The currents logged at t_k+1 are the commands held over [t_k, t_k+1].  ``lag_s``
    fixes tau instead of searching it in [0, max_lag_s].  ``source`` names the log in errors:
    a log that cannot be identified from is one line ``SOURCE: FIELD: message``
    (IdentificationError, or NpzError for its arrays)."""
    from scipy.optimize import minimize_scalar

    data = _regression_data(log, platform, min_speed_mps, source)
    if lag_s is not None:
        return _fit(data, platform, lag_s)
    best0 = _fit(data, platform, 0.0)
    res = minimize_scalar(lambda tau: _fit(data, platform, tau).residual_rms_n, bounds=(1e-4, max_lag_s),
                          method="bounded", options={"xatol": 2e-4})
    best = _fit(data, platform, float(res.x))
    return best if best.residual_rms_n < best0.residual_rms_n else best0


def log_arrays(log: dict, num_coils: int, source: str = "<log>"):
    """(t (S,) [s], x (S, M, 4), currents (S, K) [A]) of ``log``, checked: shapes that agree with
    each other and with the platform's ``num_coils``, at least MIN_SAMPLES samples, time strictly
    increasing, finite time and currents (NaN states are left to the caller).  Raises NpzError
    ``SOURCE: KEY: message``."""
    hint = (" (this looks like a trajectory from `magman plan`, not a log)"
            if "u" in log and "x_hat" not in log else "")
    arrays = {k: np.asarray(v) for k, v in log.items()}
    t = npz_input.array(arrays, "t", source, "(S,) sample times [s]", ndim=1, hint=hint)
    x = npz_input.array(arrays, "x", source, f"(S, M, 4) = ({len(t)}, M, 4) states [x, xd, y, yd]", ndim=3,
                        finite=False, hint=hint)
    cur = npz_input.array(arrays, "currents", source, f"(S, K) = ({len(t)}, {num_coils}) coil currents [A]",
                          ndim=2, hint=hint)
    s = len(t)
    if s < MIN_SAMPLES:
        raise IdentificationError(f"{source}: t: {s} samples; need at least {MIN_SAMPLES}")
    if x.shape[0] != s:
        raise IdentificationError(f"{source}: x: {x.shape[0]} samples, but t has {s}{hint}")
    if x.shape[2] != 4 or x.shape[1] < 1:
        raise IdentificationError(f"{source}: x: expected (S, M, 4) states [x, xd, y, yd], got shape {x.shape}")
    if cur.shape[0] != s:
        raise IdentificationError(f"{source}: currents: {cur.shape[0]} samples, but t has {s}{hint}")
    if cur.shape[1] != num_coils:
        raise IdentificationError(f"{source}: currents: {cur.shape[1]} coils per sample, but the platform of the "
                                  f"system config (--system) has {num_coils}{hint}")
    npz_input.strictly_increasing(t, "t", source)
    return t, x, cur


def _regression_data(log: dict, platform: Platform, min_speed_mps: float, source: str = "<log>") -> dict:
    t, x, cur = log_arrays(log, platform.num_coils, source)
    h = np.diff(t)
    v = x[:, :, [1, 3]]
    p = x[:, :, [0, 2]]
    s, m = x.shape[:2]
    finite = np.all(np.isfinite(x), axis=-1)  # (S, M): a state estimate may be NaN before the first frame
    pair = finite[1:] & finite[:-1]
    if not pair.any():
        raise IdentificationError(f"{source}: x: not finite: every state is NaN or inf, nothing to fit")
    p = np.where(finite[..., None], p, 0.0)
    v = np.where(finite[..., None], v, 0.0)
    pmid = 0.5 * (p[1:] + p[:-1])
    vmean = 0.5 * (v[1:] + v[:-1])
    speed = np.linalg.norm(vmean, axis=-1, keepdims=True)
    moving = (speed > min_speed_mps) & pair[..., None]
    keep = np.repeat(moving, 2, axis=-1).reshape(-1)
    if keep.sum() < 10:
        raise IdentificationError(f"{source}: x: the balls hardly move in this log (need samples faster than "
                                  f"{min_speed_mps * 1e3:.0f} mm/s)")
    unit = np.divide(vmean, speed, out=np.zeros_like(vmean), where=moving)
    return {"G": platform.G(pmid.reshape(-1, 2)).reshape(s - 1, m, 2, -1), "commands": cur[1:],
            "period_s": float(np.median(h)), "vmean": vmean, "unit": unit, "keep": keep,
            "y": (platform.m_eff * (v[1:] - v[:-1]) / h[:, None, None]).reshape(-1)}


PARAMETERS = ("force_gain", "viscous_drag_n_s_per_m", "rolling_resistance")


def fit_ranges(platform: Platform) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) bounds of (kappa, b, mu_r): what the system-config loader accepts for the
    written force_c = kappa c, plant.viscous_drag_n_s_per_m and plant.rolling_resistance."""
    fc = PLATFORM_CHECKS["force_c"]
    c = platform.params.force_c  # negative: kappa scales it within [fc.lo, fc.hi]
    drag = typed_config.check_of(PlantEffectsConfig, "viscous_drag_n_s_per_m")
    roll = typed_config.check_of(PlantEffectsConfig, "rolling_resistance")
    return np.array([fc.hi / c, drag.lo, roll.lo]), np.array([fc.lo / c, drag.hi, roll.hi])


def _fit(d: dict, platform: Platform, lag_s: float) -> Identified:
    """Least squares for (kappa, b, mu_r) with the currents lagged by ``lag_s``; if the free fit
    leaves :func:`fit_ranges`, the bounded fit (scipy.optimize.lsq_linear) within them."""
    from scipy.optimize import lsq_linear

    act = platform.current_to_activation(lagged_period_currents(d["commands"], d["period_s"], lag_s))
    f_model = np.einsum("smak,sk->sma", d["G"], act)
    keep = d["keep"]
    rows_a = np.stack([f_model, -d["vmean"], -platform.ball_mass * GRAVITY_MPS2 * d["unit"]], axis=-1).reshape(-1, 3)
    theta, *_ = lstsq(rows_a[keep], d["y"][keep])
    lo, hi = fit_ranges(platform)
    outside = {name: float(v) for name, v, a, b in zip(PARAMETERS, theta, lo, hi) if not a <= v <= b}
    if outside:
        theta = lsq_linear(rows_a[keep], d["y"][keep], bounds=(lo, hi), method="bvls").x
        theta = np.clip(theta, lo, hi)  # lsq_linear may end a rounding error outside
    resid = rows_a[keep] @ theta - d["y"][keep]
    return Identified(force_gain=float(theta[0]), viscous_drag_n_s_per_m=float(theta[1]),
                      rolling_resistance=float(theta[2]), residual_rms_n=float(np.sqrt(np.mean(resid ** 2))),
                      samples=int(keep.sum()), current_lag_s=float(lag_s), outside_range=outside)


def write_identified(result: Identified, platform: Platform, path: str, source: str) -> None:
    """Write a system-config fragment (platform and plant sections) with the identified values."""
    import yaml

    doc = {
        "platform": result.platform_overrides(platform),
        "plant": {"viscous_drag_n_s_per_m": result.viscous_drag_n_s_per_m,
                  "rolling_resistance": result.rolling_resistance,
                  "current_lag_s": result.current_lag_s},
    }
    header = (f"# Identified by `magman identify {source}`: force gain {result.force_gain:.4f}, "
              f"{result.samples} samples, residual RMS {result.residual_rms_n * 1e3:.3f} mN.\n"
              + "".join(f"# {name}: the free fit gave {v:.4g}, outside the range the config accepts; fitted "
                        "within it (not identifiable from this log).\n" for name, v in result.outside_range.items())
              + "# Merge these sections into a systems/*.yaml to simulate the identified platform.\n")

    write_text(path, header + yaml.safe_dump(doc, sort_keys=False))
