"""The scenario and system YAML reference, generated from the typed config dataclasses.

Every key of a file is a field of a dataclass that :mod:`magman_drake.typed_config` loads; its
range, choices and length are the :class:`~magman_drake.typed_config.Check` registered for it
(:func:`~magman_drake.typed_config.check_of`), its default the dataclass's, its description the
class docstring's ``name: ...`` entry (or the comment above the field).  :func:`entries` walks a
dataclass into one :class:`Entry` per key; :func:`render` writes them as reStructuredText.
``python docs/_ext/yaml_reference.py scenario|system`` prints the page.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import sys
import types
import typing
from dataclasses import dataclass

import numpy as np

from magman_drake import typed_config
from magman_drake.config import ForceSetSystemConfig, SystemConfig
from magman_drake.demos.xylophone.instrument import XylophoneSection
from magman_drake.demos.xylophone.song import SongSection
from magman_drake.scenario import ScenarioFile
from magman_drake.typed_config import Check

# a field name's unit suffix -> the unit (longest suffix first)
SUFFIX_UNITS = (
    ("_n_s_per_m", "N s/m"), ("_kg_m3", "kg/m^3"), ("_per_a2", "1/A^2"), ("_per_a", "1/A"),
    ("_n_per_m", "N/m"), ("_per_mps_s", "s per m/s"), ("_mps", "m/s"), ("_hz", "Hz"), ("_px", "px"),
    ("_m", "m"), ("_s", "s"), ("_n", "N"), ("_a", "A"),
)
# the first word of a Check's ``why`` that names a unit
WHY_UNITS = {"metres": "m", "seconds": "s", "newtons": "N", "amperes": "A", "hz": "Hz", "m/s": "m/s",
             "n^2": "N^2", "semitones": "semitones", "control": "control periods"}


@dataclass(frozen=True)
class Entry:
    """One key of a YAML file: ``key`` dotted (``plan.horizon``, ``balls[].start``), the kind of
    value, its default as YAML text, what it accepts (range, choices, length), its unit, its
    description and the dataclass it belongs to."""

    key: str
    kind: str
    default: str
    accepts: str
    unit: str
    description: str
    owner: type


def _optional_of(hint):
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return None


def _num(x) -> str:
    return str(x) if isinstance(x, int) and not isinstance(x, bool) else f"{x:g}"


def _yaml_value(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_yaml_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return f'"{value}"' if value == "" else value
    return str(value)


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def bounds_text(c: Check) -> str:
    """The range of ``c`` as an interval (``[0.05, 60]``, ``(0, 1]``, ``>= 0``), or ""."""
    if c.lo is not None and c.hi is not None:
        return f"{'(' if c.open_lo else '['}{_num(c.lo)}, {_num(c.hi)}{')' if c.open_hi else ']'}"
    if c.lo is not None:
        return f"{'>' if c.open_lo else '>='} {_num(c.lo)}"
    if c.hi is not None:
        return f"{'<' if c.open_hi else '<='} {_num(c.hi)}"
    return ""


def accepts_text(c: Check) -> str:
    """What ``c`` accepts beyond the type: range, choices, lengths, required, its documented note."""
    parts = []
    if c.choices:
        parts.append("one of " + ", ".join(f"``{x}``" for x in c.choices))
    b = bounds_text(c)
    if b:
        parts.append(f"{b} ({c.why})" if c.why else b)
    if c.length is not None:
        parts.append(f"{c.length} values")
    if c.min_length:
        parts.append(f"at least {c.min_length} {'entry' if c.min_length == 1 else 'entries'}")
    if c.max_length is not None:
        parts.append(f"at most {c.max_length} entries")
    if c.required:
        parts.append("required")
    if c.note:
        parts.append(c.note)
    return "; ".join(parts)


def _kind(hint, c: Check) -> str:
    inner = _optional_of(hint)
    if inner is not None:
        alt = f"``{c.null_word}``" if c.null_word else "null"
        return f"{_kind(inner, c)} or {alt}"
    if hint is float:
        return "number"
    if hint is int:
        return "integer"
    if hint is bool:
        return "true/false"
    if hint is str:
        return "string"
    if hint is dict:
        return "mapping"
    if hint is np.ndarray:
        return c.shape or "list of numbers"
    if typing.get_origin(hint) is list:
        (elem,) = typing.get_args(hint)
        if elem in (float, int):
            return c.shape or f"list of {'integers' if elem is int else 'numbers'}"
        return "list of mappings" if dataclasses.is_dataclass(elem) else "list"
    if dataclasses.is_dataclass(hint):
        return "mapping"
    return getattr(hint, "__name__", str(hint))


def _unit(name: str, c: Check, description: str) -> str:
    """The unit of a field: its name's suffix, else the first ``[...]`` of its description if
    that is a short unit, else its Check's shape or reason if they name one; "" if none."""
    for suffix, unit in SUFFIX_UNITS:
        if name.endswith(suffix) and (suffix != "_a" or "current" in name):
            return unit
    m = re.search(r"\[([^\]\[]*)\]", description)
    if m and len(m.group(1)) <= 12 and not re.search(r"[,=]", m.group(1)):
        return m.group(1).replace("``", "")
    m = re.search(r"in (metres|m/s)\)", c.shape)
    if m:
        return {"metres": "m"}.get(m.group(1), m.group(1))
    first = c.why.split(";")[0].split(",")[0].split(" ")[0].lower() if c.why else ""
    return WHY_UNITS.get(first, "")


def _comments_above(cls: type) -> dict[str, str]:
    """Field name -> the ``#`` comment lines directly above it in the class body."""
    try:
        lines = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    out, pending = {}, []
    for line in lines[1:]:
        s = line.strip()
        if s.startswith("#"):
            pending.append(s.lstrip("#").strip())
            continue
        m = re.match(r"\s+(\w+)\s*:", line)
        if m and pending:
            out[m.group(1)] = " ".join(pending)
        pending = []
    return out


def field_descriptions(cls: type) -> dict[str, str]:
    """Field name -> its description in the class docstring (``name: text`` or
    ````name````: text, one name or several ``a, b: text``), else the comment above it."""
    doc = inspect.cleandoc(cls.__doc__ or "")
    names = [f.name for f in dataclasses.fields(cls)]
    alt = "|".join(re.escape(n) for n in sorted(names, key=len, reverse=True))
    name_re = rf"(?:``)?(?:{alt})(?:``)?"
    head = re.compile(rf"(?:(?<=\n)\s*|(?<=^)|(?<=;\s)|(?<=\.\s\s)|(?<=\.\s))({name_re}(?:\s*,\s*{name_re})*):\s")
    matches = list(head.finditer(doc))
    out = _comments_above(cls)
    for i, m in enumerate(matches):
        end = matches[i + 1].start() if i + 1 < len(matches) else len(doc)
        para = doc.find("\n\n", m.end())
        if 0 <= para < end:
            end = para
        text = " ".join(doc[m.end():end].split()).rstrip(";").strip()
        for n in re.findall(alt, m.group(1)):
            out[n] = text
    return out


def entries(cls: type, prefix: str = "", skip: tuple = ()) -> list[Entry]:
    """One :class:`Entry` per key of dataclass ``cls`` under ``prefix`` (depth first: a nested
    dataclass's keys follow its own entry; a list of dataclasses as ``key[].field``)."""
    out = []
    described = field_descriptions(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        key = typed_config.dotted(prefix, f.name)
        c = typed_config.check_of(cls, f.name)
        hint = f.type
        inner = _optional_of(hint) or hint
        description = described.get(f.name, "")
        default = _default(f)
        nested = None
        variants = typed_config.variants_of(hint)
        if variants:  # a typed variant: each class's keys under ``key (!Tag)``
            tags = [typed_config.variant_tag(v) for v in variants]
            kind = f"mapping tagged {', '.join('!' + t for t in tags)} (untagged: !{tags[0]})"
            out.append(Entry(key=key, kind=kind, default="(the keys below)", accepts=accepts_text(c),
                             unit="", description=description, owner=cls))
            for v, t in zip(variants, tags):
                out.extend(entries(v, f"{key} (!{t})"))
            continue
        if dataclasses.is_dataclass(inner):
            nested, shown = inner, "(the keys below)" if default is not None else "null"
        elif typing.get_origin(inner) is list and dataclasses.is_dataclass(typing.get_args(inner)[0]):
            nested, shown = typing.get_args(inner)[0], _yaml_value(default)
            key_below = f"{key}[]"
        elif c.required:
            shown = "(no default: required)"
        else:
            shown = "(none)" if default is dataclasses.MISSING else _yaml_value(default)
        out.append(Entry(key=key, kind=_kind(hint, c), default=shown, accepts=accepts_text(c),
                         unit=_unit(f.name, c, description), description=description, owner=cls))
        if nested is not None:
            below = key_below if typing.get_origin(inner) is list else key
            if dataclasses.is_dataclass(nested):
                out.extend(entries(nested, below))
    return out


def escape_keeping_literals(text: str) -> str:
    """:func:`escape`: the name says that ````literals```` pass through unchanged."""
    return escape(text)


def escape(text: str) -> str:
    """``text`` (docstring prose) safe as reStructuredText: ``*``, ``|`` and a trailing ``_``
    escaped outside double-backquoted literals, whose markup is kept."""
    parts = re.split(r"(``.+?``)", text)
    for i in range(0, len(parts), 2):
        p = parts[i].replace("\\", "\\\\").replace("*", r"\*").replace("|", r"\|")
        parts[i] = re.sub(r"(\w)_(?=\W|$)", r"\1\\_", p)
    return "".join(parts)


def _section_of(e: Entry) -> str:
    return e.key.rsplit(".", 1)[0] if "." in e.key else ""


def render(cls: type, title: str, intro: str = "", prefix: str = "", skip: tuple = (),
           underlines: str = "=-") -> str:
    """The reference of dataclass ``cls`` as reStructuredText: one section per dataclass (its
    keys as definition-list items: kind, default, unit, what it accepts, description), in the
    order the keys first appear.  ``underlines``: the title's and the sections' characters."""
    lines = [title, underlines[0] * len(title), ""]
    if intro:
        lines += [intro, ""]
    sections: dict[str, list[Entry]] = {}
    for e in entries(cls, prefix, skip):
        sections.setdefault(_section_of(e), []).append(e)
    for section, items in sections.items():
        owner = items[0].owner
        name = f"``{section}``" if section != prefix or prefix else "Top level"
        summary = escape(" ".join(inspect.cleandoc(owner.__doc__ or "").split("\n\n")[0].split()))
        lines += [name, underlines[1] * len(name), "",
                  f"{summary} (:class:`{owner.__module__}.{owner.__qualname__}`)", ""]
        for e in items:
            lines += _entry_lines(e, title)
    return "\n".join(lines) + "\n"


def _entry_lines(e: Entry, title: str) -> list[str]:
    facts = [escape_keeping_literals(e.kind), e.default if e.default.startswith("(") else f"default ``{e.default}``"]
    if e.unit:
        facts.append(f"unit {escape(e.unit)}")
    if e.accepts:
        facts.append(escape_keeping_literals(e.accepts))
    anchor = "yaml-" + re.sub(r"[^a-z0-9]+", "-", f"{title}-{e.key}".lower()).strip("-")
    lines = [f".. _{anchor}:", "", f"``{e.key}``", "    " + " · ".join(facts), ""]
    if e.description:
        lines += ["    " + escape(e.description), ""]
    return lines


def scenario_page() -> str:
    """The scenario file reference (scenario.ScenarioFile, then the xylophone and song sections)."""
    intro = ("Every key of a scenario file, generated from the dataclasses the loader reads "
             "(:class:`magman_drake.scenario.ScenarioFile`) and the ranges registered for them. "
             "Besides these keys, ``base: other.yaml`` (relative to the file) reads that scenario first "
             "and lays this file's keys over it (mappings merged key by key, lists replaced), and "
             "``disturbances:`` lists pushes and holds (:mod:`magman_drake.model.disturbances`). "
             "A key left out keeps its default; a value out of range is one error line "
             "``magman: error: FILE: FIELD: message``.")
    page = render(ScenarioFile, "Scenario files", intro)
    page += "\n" + render(XylophoneSection, "The xylophone section (magman play)", prefix="xylophone",
                          underlines="-~")
    page += "\n" + render(SongSection, "The song section (magman play)", prefix="song", underlines="-~")
    return page


def system_page() -> str:
    """The system config reference (config.SystemConfig)."""
    intro = ("Every key of a system config (``systems/*.yaml``), generated from "
             ":class:`magman_drake.config.SystemConfig` and the ranges registered for its fields. "
             "A key left out keeps its default; ``base: other.yaml`` reads another config first. "
             "A scenario's ``platform:`` section takes the same keys as ``platform:`` here.")
    page = render(SystemConfig, "System configs", intro)
    page += "\n" + render(ForceSetSystemConfig, "DEPMan and AcouMan system configs", (
        "``systems/depman.yaml`` and ``systems/acouman.yaml`` (a config whose ``platform:`` is "
        "``!DepMan`` or ``!AcouMan``): generated from "
        ":class:`magman_drake.config.ForceSetSystemConfig`."), underlines="-~")
    return page


PAGES = {"scenario": scenario_page, "system": system_page}


if __name__ == "__main__":
    sys.stdout.write(PAGES[sys.argv[1]]())
