"""The docs' generators: the YAML reference against the typed config dataclasses, the ports of
the LeafSystems against Drake's own, the thesis citations against the source."""

import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs" / "_ext"))

import ports  # noqa: E402
import yaml_reference  # noqa: E402

from magman_drake import scenario, typed_config  # noqa: E402
from magman_drake.config import ReplanConfig, SystemConfig  # noqa: E402


def _by_key(entries):
    return {e.key: e for e in entries}


def _keys(cls, prefix=""):
    """Every key of a dataclass, walked independently of the generator."""
    out = []
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        out.append(key)
        hint = f.type
        args = [a for a in getattr(hint, "__args__", ()) if a is not type(None)]
        inner = args[0] if len(args) == 1 and getattr(hint, "__origin__", None) is not list else hint
        if len(args) > 1 and all(dataclasses.is_dataclass(a) for a in args):  # a typed variant
            for a in args:
                out += _keys(a, f"{key} (!{getattr(a, 'yaml_tag', a.__name__)})")
        elif dataclasses.is_dataclass(inner):
            out += _keys(inner, key)
        elif getattr(hint, "__origin__", None) is list and dataclasses.is_dataclass(hint.__args__[0]):
            out += _keys(hint.__args__[0], f"{key}[]")
    return out


def test_the_scenario_reference_gives_the_horizon_range_unit_and_default():
    e = _by_key(yaml_reference.entries(scenario.ScenarioFile))["plan.horizon"]
    lo, hi = scenario.HORIZON_RANGE_S
    assert f"[{lo:g}, {hi:g}] s" in e.accepts and "[0.05, 60] s" in e.accepts
    assert e.unit == "s" and e.kind == "number or ``min``"
    assert e.default == repr(scenario.PlanConfig().horizon)
    page = yaml_reference.scenario_page()
    block = page[page.index("``plan.horizon``"):][:400]
    assert "[0.05, 60] s" in block and "control horizon T [s]" in block


def test_every_key_is_documented_once_with_its_registered_range():
    for cls in (scenario.ScenarioFile, SystemConfig):
        entries = yaml_reference.entries(cls)
        assert [e.key for e in entries] == _keys(cls)
        for e in entries:
            name = e.key.rsplit(".", 1)[-1]
            c = typed_config.check_of(e.owner, name)
            for bound in (c.lo, c.hi):
                if bound is not None:
                    assert yaml_reference.bounds_text(c) in e.accepts, e.key
            for choice in c.choices:
                assert f"``{choice}``" in e.accepts, e.key


def test_defaults_are_the_dataclasses():
    entries = _by_key(yaml_reference.entries(SystemConfig))
    assert entries["replan.time_limit_s"].default == repr(ReplanConfig().time_limit_s)
    assert entries["replan.enabled"].default == ("true" if ReplanConfig().enabled else "false")
    assert entries["tracker.q"].default == "[" + ", ".join(map(repr, SystemConfig().tracker.q)) + "]"
    assert entries["control_period_s"].accepts.startswith("[0.001, 0.1]")
    assert entries["control_period_s"].unit == "s"
    assert entries["platform.current_max_a"].unit == "A"
    assert entries["platform.scaling_a"].unit == ""  # a coefficient, not amperes
    sc = _by_key(yaml_reference.entries(scenario.ScenarioFile))
    assert sc["plan.time_limit_s"].default == repr(scenario.PlanConfig().time_limit_s)
    assert sc["plan.seed"].accepts.startswith(f"[0, {scenario.SEED_MAX}]")
    assert sc["balls[].start"].unit == "m" and "required" in sc["balls[].start"].accepts
    assert "one of ``current``, ``force``" in sc["plan.cost"].accepts


def test_descriptions_come_from_the_docstrings():
    d = yaml_reference.field_descriptions(ReplanConfig)
    assert d["error_threshold_m"] == "a ball this far from its plan [m] asks for a new plan."
    from magman_drake.hardware_config import EmulatorConfig

    assert "start this far" in yaml_reference.field_descriptions(EmulatorConfig)["initial_offset_m"]


def test_escape_keeps_literals_and_escapes_markup():
    assert yaml_reference.escape("v'v * x_ ``a*b_``") == r"v'v \* x\_ ``a*b_``"


def test_the_ports_read_from_the_source_are_drakes():
    from magman_drake.control.tracker import LqrTracker

    infos = {i.name: i for i in ports.leaf_systems(ROOT / "magman_drake")}
    assert {"QpAllocator", "LqrTracker", "BallPlant", "MagmanHardware", "TrajectorySource"} <= set(infos)
    system = LqrTracker(np.zeros((2, 4)), 2)
    drake_inputs = [system.get_input_port(i).get_name() for i in range(system.num_input_ports())]
    drake_outputs = [system.get_output_port(i).get_name() for i in range(system.num_output_ports())]
    got = infos["LqrTracker"].ports  # declared in a helper the constructor calls
    assert [p.name for p in got if p.direction == "input"] == drake_inputs
    assert [p.name for p in got if p.direction == "output"] == drake_outputs
    assert {p.size for p in got if p.name == "reference_states"} == {"state_width * num_balls"}


def test_thesis_citations_name_the_modules():
    import citations

    found = citations.thesis_citations()
    assert "magman_drake.control.allocator" in found["eq."]["1.17"]
    assert "magman_drake.planning.min_time" in found["Algorithm"]["2"]


def test_dataclass_docstrings_become_field_lists():
    import docstrings

    lines = ["Intro.", "horizon: control horizon", "    continued.", "cost: the cost.", "", "After."]
    assert docstrings.field_list_docstring(lines, {"horizon", "cost"}) == [
        "Intro.", "", "* horizon: control horizon continued.", "* cost: the cost.", "", "After."]
    prose = ["``cost``: the cost, applied to", "the plan.  ``horizon``: T."]
    assert docstrings.field_list_docstring(prose, {"horizon", "cost"}) == prose


def test_the_readme_is_a_front_page_with_a_picture_in_the_repository():
    import re

    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    (picture,) = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)[:1]
    assert picture.startswith("docs/") and (ROOT / picture).stat().st_size < 300_000
    # the two commands, as CI runs them (.ci/run installs '.[test,bench]' and runs .venv/bin/pytest)
    assert "python3 -m venv .venv && .venv/bin/pip install -e '.[test,bench]' && .venv/bin/magman sim " in text
    assert "\n    .venv/bin/pytest\n" in text
    ci = (ROOT / ".ci" / "run").read_text()
    assert ".venv/bin/pip install -q -e '.[test,bench]'" in ci and "\n.venv/bin/pytest\n" in ci
    links = re.findall(r"\]\((docs/[^)#]+)", text)
    assert len(links) > 10 and [p for p in links if not (ROOT / p).exists()] == []


def test_every_docs_image_is_small_and_used():
    images = sorted((ROOT / "docs").rglob("*.png"))
    pages = "\n".join(p.read_text() for p in [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
    for image in images:
        assert image.stat().st_size < 300_000, image
        assert image.name in pages, f"{image} is used by no page"
    assert sum(i.stat().st_size for i in images) < 1_000_000


def test_the_results_page_is_rebuilt_from_the_committed_bench_json(tmp_path):
    sys.path.insert(0, str(ROOT / "docs"))
    import json

    import results

    bench = ROOT / "docs" / "results" / "bench.json"
    rows = json.loads(bench.read_text())
    assert results.main([str(bench), "--out", str(tmp_path)]) == 0
    page = (tmp_path / "index.md").read_text()
    # the committed page is this command's output, and it tabulates every row with its unit
    assert page == (ROOT / "docs" / "results" / "index.md").read_text()
    for r in rows:
        assert f"| {r['case']} | {r['metric']} | {results.value_text(r['value'])} | {r['unit']} |" in page
    unit, shown = results.plotted_rows(results.by_provider(rows)["allocator"])
    assert unit == "ms" and len(shown) == sum(1 for r in rows if r["provider"] == "allocator" and r["unit"] == "ms")
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["allocator.png", "sim.png"]
