"""Matplotlib figures (Agg backend, PNG) of simulation logs and planned trajectories.

A simulation log is a mapping (dict or ``np.load`` result) sampled every
control period, SI units:

    t (S,) [s]; x, x_ref, x_hat (S, M, 4) [x, xd, y, yd] [m, m/s];
    forces_desired, forces (S, M, 2) [N]; currents (S, K) [A]; coils (K, 2) [m].

Plots show millimetres, millinewtons, amperes and seconds (thesis figs 4.3,
6.1, 6.3, 6.4).  The small data helpers (:func:`active_coils`,
:func:`coil_grid_indices`, :func:`tracking_error`, ...) are public so that
they can be tested and reused.
"""

from __future__ import annotations

from magman_drake.errors import MagmanError
import os

import numpy as np

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Circle as CirclePatch, Rectangle as RectanglePatch  # noqa: E402

from magman_drake.analysis.maps import draw_coils, draw_map, force_maps, save_plot  # noqa: E402
from magman_drake.model.platform import Platform  # noqa: E402
from magman_drake.model.obstacles import Circle, Rectangle  # noqa: E402

LOG_KEYS = ("t", "x", "x_ref", "currents")


class PlotError(MagmanError):
    """A log or trajectory that cannot be plotted (one line naming the field)."""


# ---------------------------------------------------------------------------
# Data helpers

def _get(log, key, required=True):
    try:
        return np.asarray(log[key])
    except (KeyError, IndexError, TypeError):
        if required:
            raise PlotError(f"log: missing '{key}'") from None
        return None


def check_log(log) -> dict:
    """Read and shape-check a log; returns a dict of arrays (optional keys may be None)."""
    out = {k: _get(log, k, required=k in LOG_KEYS) for k in
           ("t", "x", "x_ref", "x_hat", "forces_desired", "forces", "currents", "coils")}
    s = out["t"].shape[0] if out["t"].ndim == 1 else -1
    if s < 1:
        raise PlotError(f"log: 't' must be a non-empty 1-D array, got shape {out['t'].shape}")
    x = out["x"]
    if x.ndim != 3 or x.shape[0] != s or x.shape[2] != 4:
        raise PlotError(f"log: 'x' must be (S, M, 4) with S = {s}, got {x.shape}")
    m = x.shape[1]
    for k in ("x_ref", "x_hat"):
        if out[k] is not None and out[k].shape != x.shape:
            raise PlotError(f"log: '{k}' must have the shape of 'x' {x.shape}, got {out[k].shape}")
    for k in ("forces_desired", "forces"):
        if out[k] is not None and out[k].shape != (s, m, 2):
            raise PlotError(f"log: '{k}' must be (S, M, 2) = {(s, m, 2)}, got {out[k].shape}")
    c = out["currents"]
    if c.ndim != 2 or c.shape[0] != s:
        raise PlotError(f"log: 'currents' must be (S, K) with S = {s}, got {c.shape}")
    if out["coils"] is not None and out["coils"].shape != (c.shape[1], 2):
        raise PlotError(f"log: 'coils' must be (K, 2) = {(c.shape[1], 2)}, got {out['coils'].shape}")
    return out


def positions(x) -> np.ndarray:
    """States (..., 4) [x, xd, y, yd] -> positions (..., 2) [m]."""
    x = np.asarray(x)
    return x[..., [0, 2]]


def tracking_error(x, x_ref) -> np.ndarray:
    """Euclidean position error |r - r_ref| [m], shape (S, M)."""
    return np.linalg.norm(positions(x) - positions(x_ref), axis=-1)


def active_coils(currents, threshold_a: float = 1e-3) -> np.ndarray:
    """Indices of coils whose |current| ever exceeds ``threshold_a`` [A] (currents (S, K))."""
    c = np.abs(np.asarray(currents, dtype=float))
    return np.flatnonzero((c > threshold_a).any(axis=0))


def coil_grid_indices(coils) -> np.ndarray:
    """Grid position (i, j) of each coil (K, 2) [m]: i counts distinct x values, j distinct y values.

    Coordinates within 1 um are the same grid line; works for any rectangular grid.
    """
    coils = np.asarray(coils, dtype=float)
    out = np.zeros(coils.shape, dtype=int)
    for a in range(2):
        vals = np.round(coils[:, a] * 1e6).astype(np.int64)  # um
        uniq = np.unique(vals)
        out[:, a] = np.searchsorted(uniq, vals)
    return out


def coil_labels(indices, coils=None) -> list[str]:
    """Labels 'coil n (i,j)' for coil ``indices`` (grid position if ``coils`` (K, 2) is given)."""
    grid = coil_grid_indices(coils) if coils is not None else None
    labels = []
    for n in indices:
        labels.append(f"coil {n} ({grid[n, 0]},{grid[n, 1]})" if grid is not None else f"coil {n}")
    return labels


def force_magnitudes(forces) -> np.ndarray:
    """|F| per sample and ball [N] from forces (S, M, 2)."""
    return np.linalg.norm(np.asarray(forces, dtype=float), axis=-1)


def _colour(k: int):
    return plt.get_cmap("tab10")(k % 10)


# ---------------------------------------------------------------------------
# Simulation logs

MIN_POSITION_SPAN_MM = 1.0   # a coordinate that stays on a line is drawn flat, not as float noise
MIN_ERROR_SPAN_MM = 0.01


def _at_least(ax, span: float):
    """Widen the y axis about its centre to at least ``span`` (data units)."""
    lo, hi = ax.get_ylim()
    if hi - lo < span:
        mid = 0.5 * (lo + hi)
        ax.set_ylim(mid - 0.5 * span, mid + 0.5 * span)


def plot_tracking(log, out_dir: str) -> list[str]:
    """Reference vs actual positions and the tracking error, per ball, and a top view.

    Writes ``tracking_ball<k>.png`` (x and y [mm] vs t [s], reference dashed,
    estimate dotted if logged; tracking error |r - r_ref| [mm]) for every ball
    and ``tracking_paths.png`` (the plate seen from above, reference vs actual
    paths).  Returns the paths written.
    """
    d = check_log(log)
    os.makedirs(out_dir, exist_ok=True)
    t, x, xr, xh = d["t"], d["x"], d["x_ref"], d["x_hat"]
    err = tracking_error(x, xr) * 1e3
    written = []
    for k in range(x.shape[1]):
        fig, axes = plt.subplots(3, 1, figsize=(7.5, 7.5), sharex=True)
        for ax, idx, name in ((axes[0], 0, "x"), (axes[1], 2, "y")):
            ax.plot(t, xr[:, k, idx] * 1e3, "--", color="k", lw=1.2, label=f"{name} reference")
            ax.plot(t, x[:, k, idx] * 1e3, color=_colour(k), lw=1.5, label=f"{name} actual")
            if xh is not None:
                ax.plot(t, xh[:, k, idx] * 1e3, ":", color="tab:gray", lw=1.0, label=f"{name} estimate")
            ax.set_ylabel(f"{name} [mm]")
            _at_least(ax, MIN_POSITION_SPAN_MM)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="best")
        axes[2].plot(t, err[:, k], color="tab:red", lw=1.2)
        axes[2].set_ylim(0.0, max(1.05 * float(err[:, k].max()), MIN_ERROR_SPAN_MM))
        axes[2].set_ylabel("|r - r_ref| [mm]")
        axes[2].set_xlabel("t [s]")
        axes[2].grid(alpha=0.3)
        axes[0].set_title(f"Ball {k}: tracking (max error {err[:, k].max():.2f} mm, "
                          f"final {err[-1, k]:.2f} mm)")
        written.append(save_plot(fig, os.path.join(out_dir, f"tracking_ball{k}.png")))

    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    if d["coils"] is not None:
        draw_coils(ax, d["coils"], c="0.6")
    for k in range(x.shape[1]):
        pr, pa = positions(xr[:, k]) * 1e3, positions(x[:, k]) * 1e3
        ax.plot(pr[:, 0], pr[:, 1], "--", color=_colour(k), lw=1.2, label=f"ball {k} reference")
        ax.plot(pa[:, 0], pa[:, 1], "-", color=_colour(k), lw=1.8, alpha=0.8, label=f"ball {k} actual")
        ax.plot(*pr[0], "o", color=_colour(k), ms=5)
        ax.plot(*pr[-1], "*", color=_colour(k), ms=9)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title("Reference (dashed) vs actual paths; o start, * goal")
    written.append(save_plot(fig, os.path.join(out_dir, "tracking_paths.png")))
    return written


def plot_currents(log, out_dir: str, threshold_a: float = 1e-3) -> str:
    """Coil currents [A] vs t (only coils ever above ``threshold_a``) and desired vs achieved |F| [mN].

    Writes ``currents.png`` and returns its path.
    """
    d = check_log(log)
    os.makedirs(out_dir, exist_ok=True)
    t, cur = d["t"], d["currents"]
    act = active_coils(cur, threshold_a)
    have_f = d["forces"] is not None or d["forces_desired"] is not None
    fig, axes = plt.subplots(2 if have_f else 1, 1, figsize=(8, 7 if have_f else 4), sharex=True, squeeze=False)
    ax = axes[0, 0]
    labels = coil_labels(act, d["coils"])
    cmap = plt.get_cmap("tab20")
    for j, (n, lab) in enumerate(zip(act, labels)):
        ax.plot(t, cur[:, n], lw=1.1, color=cmap(j % 20), label=lab)
    ax.set_ylabel("current [A]")
    ax.set_title(f"Coil currents ({len(act)} of {cur.shape[1]} coils active)")
    ax.grid(alpha=0.3)
    if len(act):
        ax.legend(fontsize=6, ncol=max(1, min(4, (len(act) + 7) // 8)), loc="upper right")
    if have_f:
        ax = axes[1, 0]
        m = d["x"].shape[1]
        for k in range(m):
            if d["forces_desired"] is not None:
                ax.plot(t, force_magnitudes(d["forces_desired"])[:, k] * 1e3, "--", color=_colour(k),
                        lw=1.1, label=f"ball {k} desired")
            if d["forces"] is not None:
                ax.plot(t, force_magnitudes(d["forces"])[:, k] * 1e3, "-", color=_colour(k), lw=1.4,
                        label=f"ball {k} achieved")
        ax.set_ylabel("|F| [mN]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    return save_plot(fig, os.path.join(out_dir, "currents.png"))


# ---------------------------------------------------------------------------
# Plans

def _draw_obstacles(ax, obstacles, cover):
    for j, obs in enumerate(obstacles or ()):
        lab = "obstacle" if j == 0 else None
        if isinstance(obs, Circle):
            ax.add_patch(CirclePatch(np.asarray(obs.center) * 1e3, obs.radius * 1e3, fc="0.25", ec="k",
                                     alpha=0.85, label=lab, zorder=2))
        elif isinstance(obs, Rectangle):
            lo, hi = np.asarray(obs.min) * 1e3, np.asarray(obs.max) * 1e3
            ax.add_patch(RectanglePatch(lo, *(hi - lo), fc="0.25", ec="k", alpha=0.85, label=lab, zorder=2))
        else:
            raise PlotError(f"obstacles[{j}]: expected a Circle or Rectangle, got {type(obs).__name__}")
    for j, item in enumerate(cover or ()):
        try:
            centre, radius = item
            centre = np.asarray(centre, dtype=float).reshape(2)
            radius = float(radius)
        except (TypeError, ValueError):
            raise PlotError(f"cover[{j}]: expected (center (2,), radius) in metres") from None
        ax.add_patch(CirclePatch(centre * 1e3, radius * 1e3, fill=False, ec="tab:cyan", lw=1.0, ls="-",
                                 label="circle cover" if j == 0 else None, zorder=3))


def plan_activations(trajectory, platform: Platform | None = None) -> np.ndarray | None:
    """Coil activations v (N-1, K) of a trajectory: ``v`` or, failing that, f(currents)^2."""
    if trajectory.v is not None:
        return np.asarray(trajectory.v, dtype=float)
    if trajectory.currents is not None and platform is not None:
        return platform.current_to_activation(trajectory.currents)
    return None


def _plan_coil_labels(columns, trajectory, platform: Platform) -> list[str]:
    """Labels for columns of a plan's v: 'coil n (i,j)' with n the platform coil index.

    ``trajectory.coils`` (K', 2), when given, says which platform coils the columns are
    (the planner may keep only the coils near the path); each is matched to the nearest
    platform coil.
    """
    full_grid = coil_grid_indices(platform.coil_positions)
    if trajectory.coils is not None:
        cp = np.asarray(trajectory.coils, dtype=float)
        d2 = ((cp[:, None, :] - platform.coil_positions[None]) ** 2).sum(-1)
        idx = np.argmin(d2, axis=1)
    else:
        idx = np.arange(platform.num_coils)
    out = []
    for c in columns:
        if c < len(idx):
            n = int(idx[c])
            out.append(f"coil {n} ({full_grid[n, 0]},{full_grid[n, 1]})")
        else:
            out.append(f"column {c}")
    return out


def plot_plan(trajectory, platform: Platform, obstacles, out_dir: str, rrt_path=None, cover=None,
              maps: dict | None = None, resolution_m: float = 0.0025) -> list[str]:
    """Figures of a planned trajectory (thesis figs 4.3, 6.1, 6.4).

    Args:
        trajectory: magman_drake.trajectory.Trajectory.
        obstacles: scenario Circle / Rectangle obstacles.
        rrt_path: optional RRT* path (P, M, 2) [m] drawn dashed.
        cover: optional circle cover of the obstacles, list of (center (2,), radius) [m].
        maps: a maps.force_maps result to reuse (else computed at ``resolution_m``).
    Writes ``plan_paths.png`` (paths over the max-force map with obstacles, cover
    and coils; RRT* dashed vs optimised solid) and ``plan_forces.png`` (|u| [mN]
    per ball and the coil activations v of the active coils vs t).  Returns the paths.
    """
    os.makedirs(out_dir, exist_ok=True)
    pos = trajectory.positions()  # (N, M, 2)
    m = pos.shape[1]
    if rrt_path is not None:
        rrt_path = np.asarray(rrt_path, dtype=float)
        if rrt_path.ndim == 2 and m == 1 and rrt_path.shape[1] == 2:
            rrt_path = rrt_path[:, None, :]
        if rrt_path.ndim != 3 or rrt_path.shape[1:] != (m, 2):
            raise PlotError(f"rrt_path must be (P, M, 2) with M = {m}, got {rrt_path.shape}")
    if maps is None:
        maps = force_maps(platform, resolution_m)
    written = []

    fig, ax = plt.subplots(figsize=(7.2, 6.2))
    draw_map(ax, maps, "max_force", 1e3, "max |F| [mN]", cmap="viridis")
    draw_coils(ax, maps["coils"])
    _draw_obstacles(ax, obstacles, cover)
    for k in range(m):
        c = _colour(k)
        if rrt_path is not None:
            ax.plot(rrt_path[:, k, 0] * 1e3, rrt_path[:, k, 1] * 1e3, "--", color=c, lw=1.2, marker=".",
                    ms=4, label=f"ball {k} RRT*")
        ax.plot(pos[:, k, 0] * 1e3, pos[:, k, 1] * 1e3, "-", color=c, lw=2.0, label=f"ball {k} optimised")
        ax.plot(*(pos[0, k] * 1e3), "o", color=c, mec="w", ms=7)
        ax.plot(*(pos[-1, k] * 1e3), "*", color=c, mec="w", ms=12)
    lo, hi = platform.plate_min * 1e3, platform.plate_max * 1e3
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.legend(fontsize=7, loc="upper right", framealpha=0.8)
    ax.set_title("Planned paths over the maximal-force map; o start, * goal")
    written.append(save_plot(fig, os.path.join(out_dir, "plan_paths.png")))

    v = plan_activations(trajectory, platform)
    t = trajectory.t
    fig, axes = plt.subplots(2 if v is not None else 1, 1, figsize=(8, 6.5 if v is not None else 3.6),
                             sharex=True, squeeze=False)
    ax = axes[0, 0]
    fmag = force_magnitudes(trajectory.u) * 1e3  # (N-1, M)
    for k in range(m):
        ax.step(t, np.append(fmag[:, k], fmag[-1, k]), where="post", color=_colour(k), lw=1.3,
                label=f"ball {k}")
    ax.set_ylabel("|u| [mN]")
    ax.set_title("Planned force magnitude")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if v is not None:
        ax = axes[1, 0]
        act = active_coils(v, 1e-3)
        labels = _plan_coil_labels(act, trajectory, platform)
        cmap = plt.get_cmap("tab20")
        for j, (n, lab) in enumerate(zip(act, labels)):
            ax.step(t, np.append(v[:, n], v[-1, n]), where="post", lw=1.0, color=cmap(j % 20), label=lab)
        ax.set_ylabel("v [-]")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"Coil activations ({len(act)} of {v.shape[1]} coils with v > 1e-3)")
        ax.grid(alpha=0.3)
        if len(act):
            ax.legend(fontsize=6, ncol=max(1, min(4, (len(act) + 7) // 8)), loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    written.append(save_plot(fig, os.path.join(out_dir, "plan_forces.png")))
    return written


__all__ = ["PlotError", "check_log", "positions", "tracking_error", "active_coils", "coil_grid_indices",
           "coil_labels", "force_magnitudes", "plan_activations", "plot_tracking", "plot_currents", "plot_plan"]
