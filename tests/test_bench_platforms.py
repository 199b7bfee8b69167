"""The platform bench's rows: consistent, and the allocations reached (times are reported, not asserted)."""

import pytest

from magman_drake.bench import platforms


def test_bench_platforms_rows_consistent():
    rows = platforms.rows(quick=True)
    by = {(r["case"], r["metric"]): r["value"] for r in rows}
    periods = {"DEPMan": 40.0, "AcouMan": 20.0}
    scenario_cases = {r["case"] for r in rows if r["case"].endswith("(plan + sim)")}
    cases = {r["case"] for r in rows} - scenario_cases
    assert len(cases) == 6
    # the bundled one-object scenarios, planned and tracked: within the budgets (10 um, 2 mm)
    assert scenario_cases == {"depman_one_particle (plan + sim)", "acouman_one_ball (plan + sim)"}
    assert 0 < by[("depman_one_particle (plan + sim)", "final error")] < 10.0          # um
    assert 0 < by[("acouman_one_ball (plan + sim)", "final error")] < 2.0              # mm
    for case, period in (("depman_one_particle (plan + sim)", 40.0), ("acouman_one_ball (plan + sim)", 20.0)):
        assert by[(case, "knots")] == round(float(case.startswith("dep") and 3.0 or 5.0) * 1e3 / period) + 1
        assert by[(case, "allocation median / period")] == pytest.approx(100.0 * by[(case, "allocation median")] / period)
        assert by[(case, "ticks short of the force")] == 0
    for case in cases:
        med, p95 = by[(case, "median")], by[(case, "p95")]
        assert 0.0 < med <= p95
        assert by[(case, "median / period")] == pytest.approx(100.0 * med / periods[case.split(",")[0]])
    for case in ("DEPMan, 1 particle, random, cold", "DEPMan, 1 particle, path, warm",
                 "DEPMan, 3 particles, path, warm", "AcouMan, 1 ball, path, warm"):
        assert by[(case, "reached")] == 100.0
        assert by[(case, "max rel. error")] < 1e-3
        assert by[(case, "calls")] == 15
