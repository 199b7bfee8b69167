"""The README's Python API section runs as written and tracks the plan to its goal."""

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _readme_block() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python API"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_python_api_block(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    names: dict = {}
    exec(compile(_readme_block(), "README.md (Python API)", "exec"), names)
    out = capsys.readouterr().out
    goal = names["scenario"].balls[0].goal
    # the station's true state at the end: at the goal, at rest (the LQR regulates it there)
    np.testing.assert_allclose([names["x"], names["y"]], goal, atol=5e-4)
    assert abs(names["xd"]) < 5e-3 and abs(names["yd"]) < 5e-3
    assert out.startswith("ball at (") and "goal [0.1125, 0.0875] m" in out


def test_the_top_level_names_resolve():
    import magman_drake as mm

    for name in mm.__all__:
        assert getattr(mm, name) is not None
    assert mm.make_station.__module__ == "magman_drake.station"


def test_the_readme_names_modules_and_files_that_exist():
    import importlib.util

    text = (ROOT / "README.md").read_text()
    modules = set(re.findall(r"python -m ([A-Za-z_][\w.]*)", text))
    assert "magman_drake.planning.scenario_family" in modules
    assert [m for m in sorted(modules) if importlib.util.find_spec(m) is None] == []
    paths = set(re.findall(r"`((?:magman_drake|scenarios|systems|tests)/[\w/.-]+\.(?:py|yaml))`", text))
    assert len(paths) > 10
    assert [p for p in sorted(paths) if not (ROOT / p).exists()] == []
