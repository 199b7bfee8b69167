"""Plot of a performance's timing: onset error and impact speed per note."""

import os

from magman_drake.atomic import save_figure
from magman_drake.demos.xylophone.report import ONSET_TOLERANCE_S


def plot_timing(report: dict, out_dir: str) -> str:
    """Planned vs played onset error [ms] and impact speed [mm/s] per note; writes
    ``out_dir/xylophone_timing.png`` and returns its path."""
    from magman_drake.analysis import plots  # noqa: F401  (sets the Agg backend)
    import matplotlib.pyplot as plt

    rows = [r for r in report["notes"] if r["played"]]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    t = [r["planned_onset_s"] for r in rows]
    a1.stem(t, [r["onset_error_ms"] for r in rows])
    a1.axhline(ONSET_TOLERANCE_S * 1e3, color="r", lw=0.8, ls="--")
    a1.axhline(-ONSET_TOLERANCE_S * 1e3, color="r", lw=0.8, ls="--")
    a1.set_ylabel("onset error [ms]")
    a2.plot(t, [r["planned_speed_mps"] * 1e3 for r in rows], "o", label="planned")
    a2.plot(t, [r["impact_speed_mps"] * 1e3 for r in rows], "x", label="simulated")
    a2.set_ylabel("impact speed [mm/s]")
    a2.set_xlabel("t [s]")
    a2.legend()
    fig.suptitle(f"{report.get('song')}: strikes")
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "xylophone_timing.png")
    try:
        save_figure(fig, path, dpi=120)
    finally:
        plt.close(fig)
    return path
