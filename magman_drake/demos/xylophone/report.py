"""Planned notes against strikes: matching, the per-note report with its timing summary, the table."""

import numpy as np

from magman_drake.model.bars import Strike

MATCH_WINDOW_S = 0.1          # a strike counts for a note within this of its planned onset [s]
ONSET_TOLERANCE_S = 0.010     # target onset error [s] (one control period)


def match_strikes(plan, strikes: list[Strike], window_s: float = MATCH_WINDOW_S) -> dict:
    """Pair each planned note of the SongPlan with the nearest strike of its ball on its bar within
    ``window_s`` [s] (each strike used once).

    Returns ``{"notes": [...], "extra_strikes": [...]}`` (JSON-able); a note entry has
    pitch, bar, ball, planned_onset_s, song_onset_s, onset_s (or None), onset_error_ms,
    impact_speed_mps (or None), planned_speed_mps, played.
    """
    used = set()
    rows = []
    for pn in plan.notes:
        best = None
        for s_i, s in enumerate(strikes):
            if s_i in used or s.ball != pn.ball or s.bar != pn.bar:
                continue
            d = abs(s.time_s - pn.onset_s)
            if d <= window_s and (best is None or d < abs(strikes[best].time_s - pn.onset_s)):
                best = s_i
        row = {"index": pn.index, "pitch": pn.note.name, "bar": pn.bar, "ball": pn.ball,
               "planned_onset_s": pn.onset_s, "song_onset_s": pn.song_onset_s,
               "planned_speed_mps": pn.speed_mps, "loudness": pn.note.loudness}
        if best is None:
            row.update(onset_s=None, onset_error_ms=None, impact_speed_mps=None, played=False)
        else:
            used.add(best)
            s = strikes[best]
            row.update(onset_s=s.time_s, onset_error_ms=(s.time_s - pn.onset_s) * 1e3,
                       impact_speed_mps=s.speed_mps, played=True)
        rows.append(row)
    extra = [{"time_s": s.time_s, "ball": s.ball, "bar": s.bar, "speed_mps": s.speed_mps}
             for i, s in enumerate(strikes) if i not in used]
    return {"notes": rows, "extra_strikes": extra}


def song_report(plan, strikes: list[Strike], inst) -> dict:
    """The performance's report: per note planned and played onset and speed, and a summary of the
    timing error [ms] (``within_tolerance``: every note played within ONSET_TOLERANCE_S)."""
    m = match_strikes(plan, strikes)
    for row in m["notes"]:
        row["pitch"] = inst.bars[row["bar"]].name
    errs = np.array([r["onset_error_ms"] for r in m["notes"] if r["played"]], float)
    played = int(sum(r["played"] for r in m["notes"]))
    summary = {"notes": len(m["notes"]), "played": played,
               "max_abs_onset_error_ms": float(np.max(np.abs(errs))) if errs.size else None,
               "mean_onset_error_ms": float(np.mean(errs)) if errs.size else None,
               "rms_onset_error_ms": float(np.sqrt(np.mean(errs ** 2))) if errs.size else None,
               "within_tolerance": bool(played == len(m["notes"]) and errs.size
                                        and np.max(np.abs(errs)) < ONSET_TOLERANCE_S * 1e3),
               "extra_strikes": len(m["extra_strikes"])}
    speeds = [(r["impact_speed_mps"], r["planned_speed_mps"]) for r in m["notes"] if r["played"]]
    if speeds:
        summary["max_speed_error_mps"] = float(max(abs(a - b) for a, b in speeds))
    return {"song": plan.report.get("song"), "lead_in_s": plan.lead_in_s, "lanes": plan.report.get("lanes"),
            "notes": m["notes"], "extra_strikes": m["extra_strikes"], "summary": summary}


def add_truth(report: dict, plan, truth: list[Strike]) -> None:
    """Per note the emulator's true onset [s] and speed [m/s] beside the detected ones, and the
    detection's error against them [ms] in the summary."""
    m = match_strikes(plan, truth)
    errs = []
    for row, tr in zip(report["notes"], m["notes"]):
        row["true_onset_s"] = tr["onset_s"]
        row["true_impact_speed_mps"] = tr["impact_speed_mps"]
        if row["played"] and tr["played"]:
            errs.append((row["onset_s"] - tr["onset_s"]) * 1e3)
    report["summary"]["true_played"] = int(sum(r["played"] for r in m["notes"]))
    report["summary"]["detection_vs_truth_max_ms"] = float(np.max(np.abs(errs))) if errs else None
    report["summary"]["detection_vs_truth_mean_ms"] = float(np.mean(errs)) if errs else None


def format_table(report: dict) -> str:
    """The per-note table: planned vs simulated (or, on hardware, measured) onset and speed; with the
    emulator's truth (``true_onset_s``) a last column: detected minus true onset [ms]."""
    what = "simulated" if report.get("system_kind", "simulation") == "simulation" else "measured"
    truth = any("true_onset_s" in r for r in report["notes"])
    lines = [f"{'#':>3} {'pitch':<5} {'ball':>4} {'planned [s]':>11} {what + ' [s]':>13} {'error [ms]':>10} "
             f"{'speed plan/' + what[:4] + ' [mm/s]':>22}" + (f" {'det-true [ms]':>13}" if truth else "")]
    for r in report["notes"]:
        if r["played"]:
            line = (f"{r['index']:>3} {r['pitch']:<5} {r['ball']:>4} {r['planned_onset_s']:>11.3f} "
                    f"{r['onset_s']:>13.4f} {r['onset_error_ms']:>10.2f} "
                    f"{r['planned_speed_mps'] * 1e3:>10.0f} / {r['impact_speed_mps'] * 1e3:<9.1f}")
            if truth:
                tr = r.get("true_onset_s")
                line += f" {(r['onset_s'] - tr) * 1e3:>13.2f}" if tr is not None else f" {'-':>13}"
            lines.append(line)
        else:
            lines.append(f"{r['index']:>3} {r['pitch']:<5} {r['ball']:>4} {r['planned_onset_s']:>11.3f} "
                         f"{'MISSED':>13}")
    s = report["summary"]
    lines.append(f"played {s['played']}/{s['notes']} notes; onset error max {s['max_abs_onset_error_ms']:.2f} ms, "
                 f"RMS {s['rms_onset_error_ms']:.2f} ms; {s['extra_strikes']} extra strike(s)"
                 if s["max_abs_onset_error_ms"] is not None else f"played {s['played']}/{s['notes']} notes")
    return "\n".join(lines)
