"""The package's layering, as the architecture page of the docs (docs/guide/architecture.md) states it.

Each unit (a subpackage, or a top-level module) has a layer; a module imports only
from its own layer or lower ones, no two modules import each other (directly or
round a longer cycle), no module takes another's private names and none hides an import of the
package's own modules inside a function.  Sizes are not checked: a module is one concept
whatever its length.
"""

import ast
from pathlib import Path


PACKAGE = Path(__file__).resolve().parents[1] / "magman_drake"

# The architecture page's layers (docs/guide/architecture.md), lowest layer first.
LAYERS = [
    {"errors", "atomic", "interrupts", "typed_config", "npz_input"},
    {"model"},
    {"config", "hardware_config", "trajectory"},
    {"scenario", "control", "planning"},
    {"hardware", "station", "controller", "visualization", "force_set_visualization"},
    {"diagram", "force_set_loop"},
    {"realtime", "live", "live_requests", "live_page", "analysis", "study", "demos", "bench", "cli", "(package)"},
]
RANK = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}


def _modules():
    """{dotted module name: parsed tree} for every module of the package."""
    out = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        rel = p.relative_to(PACKAGE.parent).with_suffix("")
        name = ".".join(rel.parts).removesuffix(".__init__")
        out[name] = (p, ast.parse(p.read_text()))
    return out


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "(package)"


def _imports(name: str, tree, modules) -> set[str]:
    """Package modules that ``name`` imports anywhere (module level or inside functions)."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("magman_drake"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in modules else node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("magman_drake"))
    found.discard(name)
    return {m for m in found if m in modules}


def test_every_unit_has_a_layer():
    units = {_unit(m) for m in _modules()}
    assert units - set(RANK) == set()


def test_imports_go_down_the_layers():
    modules = _modules()
    wrong = []
    for name, (_, tree) in modules.items():
        for target in _imports(name, tree, modules):
            if RANK.get(_unit(target), -1) > RANK.get(_unit(name), -1):
                wrong.append(f"{name} -> {target}")
    assert wrong == []


def test_no_import_cycle():
    modules = _modules()
    graph = {n: _imports(n, t, modules) for n, (_, t) in modules.items()}
    # Tarjan's strongly connected components; a component of more than one module is a cycle.
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    # a package's __init__ re-exporting its modules is not a cycle of concepts
    cycles = [c for c in cycles if not all(m == c[0] or m.startswith(c[0] + ".") for m in c)]
    assert cycles == []


def _private_names_taken(name: str, tree, modules) -> list[str]:
    """``module._name`` of another package module that ``name`` imports or uses."""
    out, aliases = [], {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("magman_drake"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                if sub in modules:
                    aliases[alias.asname or alias.name] = sub
                elif alias.name.startswith("_") and not alias.name.startswith("__") and node.module != name:
                    out.append(f"{node.module}.{alias.name}")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases \
                and node.attr.startswith("_") and not node.attr.startswith("__"):
            out.append(f"{aliases[node.value.id]}.{node.attr}")
    return out


# No module takes another's private names (any unit), and no function hides an import of the
# package's own modules (a cycle being dodged shows as a function-local import), except in cli/
# (its commands import their modules when they run: `magman --help` starts in 0.4 s) and the
# lazy imports below, each of a heavy or optional dependency that its importer needs on one path only.
LAZY_UNITS = {"cli"}
LAZY_IMPORTS = {
    # OpenCV's vision (~0.6 s) and the serial/camera hardware block (~0.6 s) for every simulation
    # (station) and emulator start, though only hardware runs and calibration use them
    ("station.py", "magman_drake.hardware.block"): "hardware systems only",
    ("hardware/emulator_device.py", "magman_drake.hardware.vision"): "calibration only",
    ("hardware/emulator_process.py", "magman_drake.hardware.vision"): "calibration only",
    # optional parts probed with try/except ImportError
    ("realtime.py", "magman_drake.hardware.emulator"): "probed",
    ("realtime.py", "magman_drake.hardware.vision"): "probed",
    ("bench/planner.py", "magman_drake.planning"): "CasADi (the bench extra) probed",
    # imported for its side effect (matplotlib's Agg backend) before pyplot
    ("demos/xylophone/plots.py", "magman_drake.analysis"): "Agg backend first",
    # trajectory.py is being changed on other branches: its one (atomic, for save) moves there
    ("trajectory.py", "magman_drake.atomic"): "to move with the trajectory changes",
}


def _function_local_imports() -> list[tuple[str, int, str]]:
    """(path in the package, line, module) of every import of the package's own modules inside a function."""
    local = []
    for name, (p, tree) in _modules().items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for sub in ast.walk(node):
                    if isinstance(sub, ast.ImportFrom) and (sub.level or (sub.module or "").startswith("magman_drake")):
                        local.append((str(p.relative_to(PACKAGE)), sub.lineno, sub.module))
                    elif isinstance(sub, ast.Import) and any(a.name.startswith("magman_drake") for a in sub.names):
                        local.append((str(p.relative_to(PACKAGE)), sub.lineno, sub.names[0].name))
    return sorted(set(local))


def test_no_private_names_across_modules():
    mods = _modules()
    taken = {n: _private_names_taken(n, tree, mods) for n, (_, tree) in mods.items()}
    assert {n: t for n, t in taken.items() if t} == {}


def test_no_function_local_imports_of_the_package():
    local = [(path, line, module) for path, line, module in _function_local_imports()
             if path.split("/")[0] not in LAZY_UNITS]
    unlisted = [f"{path}:{line} {module}" for path, line, module in local if (path, module) not in LAZY_IMPORTS]
    assert unlisted == []
    # every listed one is still there (the list does not outlive the code)
    assert {(path, module) for path, _, module in local} == set(LAZY_IMPORTS)


# Errors that are the program's own business (a solver's internal failure or deadline, a garbled
# serial frame, the emulator's child dying, a benchmark provider that raised - its rows are
# written, the exit status is 1): everything else a user can cause is a MagmanError.
INTERNAL_ERRORS = {"ScpError", "_TimeLimit", "ProtocolError", "ChecksumError", "FramingError",
                   "EmulatorProcessError", "BenchFailed", "ReplanInfeasible"}


def test_every_user_facing_error_is_a_magman_error():
    import importlib

    from magman_drake.errors import MagmanError

    outside = set()
    for name in _modules():
        if name.endswith(".__main__"):  # runs the command when imported
            continue
        module = importlib.import_module(name)
        for attr, obj in vars(module).items():
            if (isinstance(obj, type) and issubclass(obj, Exception) and obj.__module__ == name
                    and not issubclass(obj, MagmanError)):
                outside.add(attr)
    assert outside - {"PlanningInterrupted"} == INTERNAL_ERRORS  # PlanningInterrupted is a KeyboardInterrupt


def test_the_repository_is_self_contained():
    """Code, tests and docs cite the thesis, not notes or issue numbers outside the repository."""
    import re

    pattern = re.compile(r"DESIGN\.md|\b[Ii]ssue\s*#?\d+")
    root = PACKAGE.parent
    files = [*PACKAGE.rglob("*.py"), *(root / "tests").glob("*.py"), root / "README.md",
             *(root / "docs").rglob("*.md"), *(root / "docs").rglob("*.rst"), *(root / "docs").rglob("*.py"),
             *(root / "systems").glob("*.yaml"), *(root / "scenarios").glob("*.yaml")]
    hits = [f"{p.relative_to(root)}:{i}" for p in files for i, line in enumerate(p.read_text().splitlines(), 1)
            if pattern.search(line) and p.name != "test_architecture.py"]
    assert hits == []
