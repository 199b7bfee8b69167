"""Figures of plans and runs on a platform planned in its force set (DEPMan, AcouMan), drawn at the
platform's own scale (its ``display_unit``: micrometres for DEPMan, millimetres for AcouMan).

* :func:`plot_force_set_plan`: the paths over the actuator array, the workspace and the obstacles;
  each object's planned force against the disc the allocator reaches; the inputs (phases) per knot;
* :func:`plot_force_set_tracking`: the tracking error and the realised force of a closed-loop log.

Agg backend, PNG files written atomically (analysis.maps.save_plot).
"""

from __future__ import annotations

import os

import numpy as np

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Circle as CirclePatch, Rectangle as RectanglePatch  # noqa: E402

from magman_drake.analysis.maps import save_plot  # noqa: E402
from magman_drake.model.force_set_platform import ForceSetPlatform  # noqa: E402
from magman_drake.model.obstacles import Circle, Rectangle  # noqa: E402

FORCE_UNITS = {1e-6: (1e-9, "nN"), 1e-3: (1e-6, "uN")}  # display length unit -> force unit shown


def force_unit(platform: ForceSetPlatform) -> tuple[float, str]:
    """(newtons per unit, its name) for the platform's forces: nN on DEPMan, uN on AcouMan."""
    return FORCE_UNITS.get(platform.display_unit[0], (1.0, "N"))


def _colour(k: int):
    return plt.get_cmap("tab10")(k % 10)


def _scene(ax, platform: ForceSetPlatform, obstacles, scale: float) -> None:
    act = platform.actuator_positions / scale
    ax.plot(act[:, 0], act[:, 1], "s", ms=3, color="0.8", zorder=0, label="actuators")
    lo, hi = platform.workspace_min / scale, platform.workspace_max / scale
    ax.add_patch(RectanglePatch(lo, *(hi - lo), fill=False, ec="0.5", ls="--", label="workspace"))
    for j, obs in enumerate(obstacles or ()):
        lab = "obstacle" if j == 0 else None
        if isinstance(obs, Circle):
            ax.add_patch(CirclePatch(np.asarray(obs.center) / scale, obs.radius / scale, fc="0.3", alpha=0.8, label=lab))
        elif isinstance(obs, Rectangle):
            a, b = np.asarray(obs.min) / scale, np.asarray(obs.max) / scale
            ax.add_patch(RectanglePatch(a, *(b - a), fc="0.3", alpha=0.8, label=lab))


def plot_force_set_plan(trajectory, platform: ForceSetPlatform, obstacles, out_dir: str) -> list[str]:
    """Write plan_paths.png, plan_forces.png and (with inputs) plan_inputs.png to ``out_dir``."""
    scale, unit = platform.display_unit
    fscale, funit = force_unit(platform)
    r = trajectory.positions() / scale
    files = []
    fig, ax = plt.subplots(figsize=(6, 6))
    _scene(ax, platform, obstacles, scale)
    for k in range(r.shape[1]):
        c = _colour(k)
        ax.plot(r[:, k, 0], r[:, k, 1], "-", color=c, label=f"object {k}")
        ax.add_patch(CirclePatch(r[0, k], platform.object_radius_m / scale, fill=False, ec=c))
        ax.add_patch(CirclePatch(r[-1, k], platform.object_radius_m / scale, fc=c, alpha=0.5))
    ax.set_aspect("equal")
    ax.set_xlabel(f"x [{unit}]")
    ax.set_ylabel(f"y [{unit}]")
    ax.set_title(f"{platform.name}: planned paths (start: ring, goal: disc)")
    ax.legend(loc="upper right", fontsize=7)
    files.append(save_plot(fig, os.path.join(out_dir, "plan_paths.png")))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    t = trajectory.t[:-1]
    for k in range(trajectory.u.shape[1]):
        ax.step(t, np.linalg.norm(trajectory.u[:, k], axis=-1) / fscale, where="post", color=_colour(k),
                label=f"|u| object {k}")
    ax.axhline(platform.max_lateral_force_n / fscale, color="k", ls="--", label="reachable disc")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"force [{funit}]")
    ax.set_title(f"{platform.name}: planned force (the model's force of the allocated inputs)")
    ax.legend(fontsize=7)
    files.append(save_plot(fig, os.path.join(out_dir, "plan_forces.png")))

    if trajectory.inputs is not None:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        im = ax.imshow(np.mod(trajectory.inputs.T, 2 * np.pi), aspect="auto", cmap="hsv", vmin=0, vmax=2 * np.pi,
                       extent=[trajectory.t[0], trajectory.t[-2], trajectory.inputs.shape[1] - 0.5, -0.5],
                       interpolation="nearest")
        fig.colorbar(im, ax=ax, label=platform.input_label)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("actuator")
        ax.set_title(f"{platform.name}: allocated inputs per knot")
        files.append(save_plot(fig, os.path.join(out_dir, "plan_inputs.png")))
    return files


def plot_force_set_tracking(log, platform: ForceSetPlatform, out_dir: str) -> list[str]:
    """Write tracking_error.png and tracking_forces.png of a closed-loop log (diagram log keys:
    t, x, x_ref, forces_desired, forces) to ``out_dir``."""
    scale, unit = platform.display_unit
    fscale, funit = force_unit(platform)
    dyn = platform.dynamics
    t = np.asarray(log["t"])
    p = dyn.positions(np.asarray(log["x"]))
    pr = dyn.positions(np.asarray(log["x_ref"]))
    err = np.linalg.norm(p - pr, axis=-1) / scale
    files = []
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for k in range(err.shape[1]):
        ax.plot(t, err[:, k], color=_colour(k), label=f"object {k}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"|r - r*| [{unit}]")
    ax.set_title(f"{platform.name}: tracking error (true position against the plan)")
    ax.legend(fontsize=7)
    files.append(save_plot(fig, os.path.join(out_dir, "tracking_error.png")))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for k in range(err.shape[1]):
        ax.plot(t, np.linalg.norm(np.asarray(log["forces"])[:, k], axis=-1) / fscale, color=_colour(k),
                label=f"|F| object {k}")
        ax.plot(t, np.linalg.norm(np.asarray(log["forces_desired"])[:, k], axis=-1) / fscale, ":", color=_colour(k))
    ax.axhline(platform.max_lateral_force_n / fscale, color="k", ls="--", label="reachable disc")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"force [{funit}]")
    ax.set_title(f"{platform.name}: force acting (solid) and asked for (dotted)")
    ax.legend(fontsize=7)
    files.append(save_plot(fig, os.path.join(out_dir, "tracking_forces.png")))
    return files
