"""The study's summary rows, markdown table, findings and plots."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from magman_drake.atomic import save_figure, write_text
from magman_drake.study.fixes import TARGET_RMS_M
from magman_drake.trajectory import jsonable

OPEN_LOOP_NOTE = ("Replanning off (the thesis's open loop: every run tracks its one plan, whatever the "
                  "system files' replan: section says).")


@dataclass
class StudyResult:
    runs: list            # one dict per simulated run
    summary: list         # one dict per (scenario, fix, plant): the table rows
    plans: dict           # (scenario, fix) -> plan info
    identified: dict | None
    duration_s: float
    seeds: int
    logs: dict            # (scenario, fix, plant) -> {"t", "x", "x_ref"} of the first seed


def summarise(scenario: str, fix: str, plant: str, recs: list, info: dict, crashed: list | None = None) -> dict:
    """One table row (SI units; None where there were no runs).  ``crashed``: runs whose
    simulation raised ({seed, error}); they count as failures in ``success_rate``."""
    crashed = list(crashed or [])
    row = {"scenario": scenario, "fix": fix, "plant": plant, "runs": len(recs) + len(crashed),
           "plan_error": info.get("error"), "horizon_s": info.get("horizon_s"),
           "headroom_method": info.get("headroom_method"), "drag_in": info.get("drag_in"),
           "crashed": crashed}
    if not recs:
        row.update(rms_mean_m=None, rms_max_m=None, max_error_m=None, final_error_m=None, overshoot_m=None, lead_m=None,
                   saturated_fraction=None, collisions=None, success_rate=0.0)
        return row
    rms = np.array([r["rms_error_m"] for r in recs])
    row.update(
        rms_mean_m=float(rms.mean()), rms_std_m=float(rms.std()), rms_max_m=float(rms.max()),
        max_error_m=float(max(r["max_error_m"] for r in recs)),
        final_error_m=float(np.median([r["final_error_m"] for r in recs])),
        overshoot_m=float(np.mean([r["overshoot_m"] for r in recs])),
        lead_m=float(np.mean([r["lead_m"] for r in recs])),
        saturated_fraction=float(np.mean([r["saturated_fraction"] for r in recs])),
        collisions=int(sum(r["collision"] for r in recs)),
        success_rate=float(np.sum([r["success"] for r in recs]) / (len(recs) + len(crashed))),
        sim_wall_time_s=float(np.sum([r["wall_time_s"] for r in recs])))
    times = [t for r in recs for t in r.get("solve_times_s", [])]
    if times:
        t = np.array(times)
        row.update(mpc_solve_median_s=float(np.median(t)), mpc_solve_p95_s=float(np.percentile(t, 95)),
                   mpc_solve_max_s=float(t.max()), mpc_over_period=float(np.mean(t > 0.01)))
    cpu = [t for r in recs for t in r.get("solve_cpu_s", [])]
    if cpu:
        c = np.array(cpu)
        row.update(mpc_cpu_median_s=float(np.median(c)), mpc_cpu_p95_s=float(np.percentile(c, 95)),
                   mpc_cpu_max_s=float(c.max()), mpc_cpu_over_period=float(np.mean(c > 0.01)))
    return row


def _mm(v, digits=2):
    return "-" if v is None else f"{v * 1e3:.{digits}f}"


def format_row(row: dict) -> str:
    """One progress line."""
    if row["plan_error"]:
        return f"{row['scenario']:24s} {row['fix']:20s} {row['plant']:9s} PLAN FAILED: {row['plan_error']}"
    return (f"{row['scenario']:24s} {row['fix']:20s} {row['plant']:9s} T {row['horizon_s']:.2f} s  "
            f"rms {_mm(row['rms_mean_m'])} mm  max {_mm(row['max_error_m'])} mm  "
            f"overshoot {_mm(row['overshoot_m'])} mm  success {row['success_rate'] * 100:.0f} %"
            + (f"  ({len(row['crashed'])} run(s) crashed: {row['crashed'][0]['error']})" if row.get("crashed") else ""))


HEAD = ("scenario", "fix", "plant", "T [s]", "RMS [mm] mean (worst)", "max [mm]", "overshoot [mm]", "lead [mm]",
        "final [mm]", "saturated [%]", "collisions", "success", "MPC solve wall med/p95/max [ms]",
        "MPC solve CPU med/p95/max [ms] (replay, seed 0)")


def markdown_table(summary: list) -> str:
    """The study table (markdown)."""
    lines = ["| " + " | ".join(HEAD) + " |", "|" + "---|" * len(HEAD)]
    for r in summary:
        if r["plan_error"]:
            cells = [r["scenario"], r["fix"], r["plant"], "-", f"**plan failed**: {r['plan_error']}"] + \
                ["-"] * 6 + ["0/0", "-", "-"]
        else:
            solve = cpu = "-"
            if "mpc_solve_median_s" in r:
                solve = (f"{r['mpc_solve_median_s'] * 1e3:.2f}/{r['mpc_solve_p95_s'] * 1e3:.2f}/"
                         f"{r['mpc_solve_max_s'] * 1e3:.1f}")
            if "mpc_cpu_median_s" in r:
                cpu = (f"{r['mpc_cpu_median_s'] * 1e3:.2f}/{r['mpc_cpu_p95_s'] * 1e3:.2f}/"
                       f"{r['mpc_cpu_max_s'] * 1e3:.1f}")
            cells = [r["scenario"], r["fix"], r["plant"], f"{r['horizon_s']:.2f}",
                     f"{_mm(r['rms_mean_m'])} ({_mm(r['rms_max_m'])})", _mm(r["max_error_m"]),
                     _mm(r["overshoot_m"]), _mm(r["lead_m"]), _mm(r["final_error_m"]),
                     f"{r['saturated_fraction'] * 100:.0f}", str(r["collisions"]),
                     f"{round(r['success_rate'] * r['runs'])}/{r['runs']}", solve, cpu]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary_entry(summary, scenario, fix, plant="realistic"):
    return next((r for r in summary if r["scenario"] == scenario and r["fix"] == fix and r["plant"] == plant),
                None)


def findings(result: StudyResult) -> list[str]:
    """The thesis questions answered from the table (one markdown bullet each)."""
    s = result.summary
    out = []

    def rms(r):
        return "plan failed" if r is None or r["plan_error"] else f"{_mm(r['rms_mean_m'])} mm RMS"

    for mt in ("thesis_min_time", "study_min_time_force"):
        b = summary_entry(s, mt, "thesis") or summary_entry(s, mt, "baseline")
        if b is None:
            continue
        if b["plan_error"]:
            out.append(f"Minimum time ({mt}): the planner failed: {b['plan_error']}")
            continue
        n = summary_entry(s, mt, b["fix"], "nominal")
        good = [r for r in s if r["scenario"] == mt and r["plant"] == "realistic" and not r["plan_error"]
                and r["rms_max_m"] is not None and r["rms_max_m"] < TARGET_RMS_M]
        out.append(f"Minimum time ({mt}, {b['fix']}, T = {b['horizon_s']:.2f} s): realistic plant {rms(b)} "
                   f"(success {b['success_rate'] * 100:.0f} %), nominal {rms(n)}: "
                   + ("tracked" if b["rms_max_m"] < TARGET_RMS_M else "not tracked (thesis 6.3 reproduced)")
                   + "; fixes under the 2 mm target on every seed: "
                   + (", ".join(f"{r['fix']} ({_mm(r['rms_mean_m'])} mm, T = {r['horizon_s']:.2f} s)"
                                for r in good) or "none"))
    for cur, frc in (("thesis_simple_current", "thesis_simple_force"), ("thesis_complex", "study_complex_force")):
        a, b = summary_entry(s, cur, "baseline"), summary_entry(s, frc, "baseline")
        if a is None or b is None:
            continue
        if a["plan_error"] or b["plan_error"]:
            out.append(f"Force vs current cost ({cur} / {frc}): planning failed: "
                       f"{a['plan_error'] or ''} {b['plan_error'] or ''}".strip())
            continue
        an, bn = summary_entry(s, cur, "baseline", "nominal"), summary_entry(s, frc, "baseline", "nominal")
        more = b["overshoot_m"] > a["overshoot_m"] + 1e-4 or b["lead_m"] > a["lead_m"] + 1e-4
        out.append(f"Force vs current cost ({frc} vs {cur}), realistic baseline: goal overshoot "
                   f"{_mm(b['overshoot_m'])} vs {_mm(a['overshoot_m'])} mm, lead on the reference "
                   f"{_mm(b['lead_m'])} vs {_mm(a['lead_m'])} mm, RMS {_mm(b['rms_mean_m'])} vs "
                   f"{_mm(a['rms_mean_m'])} mm, saturated {b['saturated_fraction'] * 100:.0f} vs "
                   f"{a['saturated_fraction'] * 100:.0f} %"
                   + (f" (nominal: overshoot {_mm(bn['overshoot_m'])} vs {_mm(an['overshoot_m'])} mm, lead "
                      f"{_mm(bn['lead_m'])} vs {_mm(an['lead_m'])} mm)" if an and bn and not an["plan_error"]
                      and not bn["plan_error"] else "")
                   + ": the force cost " + ("overshoots more (thesis 6.1/6.2 reproduced)" if more
                                            else "does not overshoot more (thesis 6.1/6.2 not reproduced)"))
    for fam in ("thesis_eta_straight", "thesis_eta_s"):
        rows = [(sfx, summary_entry(s, f"{fam}_{sfx}", "baseline"), summary_entry(s, f"{fam}_{sfx}", "baseline", "nominal"))
                for sfx in ("0", "0005", "01")]
        if all(r[1] is None for r in rows):
            continue
        eta = {"0": "0", "0005": "0.005", "01": "0.1"}
        out.append(f"eta ({fam}_*), baseline realistic / nominal: " + "; ".join(
            f"eta {eta[sfx]}: {rms(r)} / {rms(n)}" for sfx, r, n in rows))
    e = [r for r in s if r["scenario"] == "thesis_eight_balls" and r["plant"] == "realistic"]
    if e:
        out.append("Eight-ball swap, realistic plant, collisions per fix: " + ", ".join(
            f"{r['fix']}: " + ("plan failed" if r["plan_error"] else f"{r['collisions']}/{r['runs']}") for r in e))
    return out


def write_plots(result: StudyResult, out_dir) -> list[str]:
    """x(t) of the first ball, first seed, per scenario (every fix vs its reference); RMS bars per fix."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    files = []
    scenarios = list(dict.fromkeys(r["scenario"] for r in result.summary))
    fixes = list(dict.fromkeys(r["fix"] for r in result.summary))
    for scen in scenarios:
        keys = [k for k in result.logs if k[0] == scen]
        if not keys:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
        for ax, plant in zip(axes, ("nominal", "realistic")):
            refs_drawn = set()
            for j, fix in enumerate(fixes):
                lg = result.logs.get((scen, fix, plant))
                if lg is None:
                    continue
                c = f"C{j % 10}"
                ref = lg["x_ref"][:, 0, 0]
                sig = (fix.startswith("headroom") or fix == "all", "identified" in fix or fix == "all")
                if sig not in refs_drawn:
                    ax.plot(lg["t"], ref * 1e3, "--", color=c, lw=1, alpha=0.7)
                    refs_drawn.add(sig)
                ax.plot(lg["t"], lg["x"][:, 0, 0] * 1e3, color=c, lw=1.3, label=fix)
            ax.set_title(f"{scen}: {plant} plant (seed 0); dashed: reference")
            ax.set_xlabel("t [s]")
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("x of ball 0 [mm]")
        axes[1].legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        path = out_dir / f"x_{scen}.png"
        save_figure(fig, path, dpi=110)
        plt.close(fig)
        files.append(str(path))
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(scenarios) * len(fixes) / 4), 4.5))
    width = 0.8 / max(len(fixes), 1)
    for j, fix in enumerate(fixes):
        vals, errs = [], []
        for scen in scenarios:
            r = summary_entry(result.summary, scen, fix)
            ok = r is not None and not r["plan_error"] and r["rms_mean_m"] is not None
            vals.append(r["rms_mean_m"] * 1e3 if ok else np.nan)
            errs.append(r["rms_std_m"] * 1e3 if ok else 0.0)
        ax.bar(np.arange(len(scenarios)) + j * width, vals, width, yerr=errs, label=fix, color=f"C{j % 10}")
    ax.axhline(TARGET_RMS_M * 1e3, color="k", ls=":", lw=1, label="2 mm target")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(scenarios)) + 0.4 - width / 2)
    ax.set_xticklabels(scenarios, rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("RMS error [mm], realistic plant (mean over seeds)")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    path = out_dir / "rms_by_fix.png"
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    files.append(str(path))
    return files


def write_outputs(result: StudyResult, out_dir, json_path=None, plots: bool = True) -> str:
    """study.md, study.json (runs without solve-time lists, summary, plans, identification), plots.
    Returns the markdown text."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md = ["# Tracking study", "",
          f"{result.seeds} realistic-plant seed(s); nominal plant once; {len(result.runs)} runs in "
          f"{result.duration_s:.1f} s.  {OPEN_LOOP_NOTE}  "
          f"Success: no collision, final error < 2 mm, max error < 5 mm.  "
          f"Overshoot: past the goal along the final approach direction; lead: ahead of the moving "
          f"reference along its velocity.  Saturated: share of samples whose desired force the "
          f"currents did not achieve.  MPC solve times: wall time per period (all balls) in the closed "
          f"loop, and process CPU time of a replay of seed 0 (OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}; multi-threaded BLAS on these small "
          f"matrices costs ~10x on a loaded 2-core machine).", ""]
    if result.identified:
        i = result.identified
        md += [f"Identified from {i['scenario']} (realistic, seed 0): force gain {i['force_gain']:.4f}, drag "
               f"{i['viscous_drag_n_s_per_m']:.4g} N s/m, rolling resistance {i['rolling_resistance']:.4g}.", ""]
    md += ["## Findings", ""] + [f"- {f}" for f in findings(result)] + ["", "## Table", "",
                                                                         markdown_table(result.summary), ""]
    text = "\n".join(md)
    write_text(out_dir / "study.md", text)
    runs = [{k: v for k, v in r.items() if k not in ("solve_times_s", "solve_cpu_s")} for r in result.runs]
    doc = {"duration_s": result.duration_s, "seeds": result.seeds, "identified": result.identified,
           "plans": [{"scenario": k[0], "fix": k[1], **v} for k, v in result.plans.items()],
           "summary": result.summary, "runs": runs}
    write_text(out_dir / "study.json", json.dumps(jsonable(doc), indent=1))
    if json_path:
        write_text(json_path, json.dumps(jsonable(result.summary), indent=1))
    if plots:
        write_plots(result, out_dir)
    return text
