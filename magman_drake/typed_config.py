"""One typed path for every YAML input (scenarios and system configs), with one-line errors.

A file goes through four steps, each reporting a problem as ``error("FILE: FIELD: message")``:

1. :func:`read_yaml` reads it: size, binary or non-UTF-8 bytes, invalid YAML, a key given twice,
   nesting too deep.  :func:`read_with_bases` also follows ``base: other.yaml`` (scenarios and
   system configs): in a file with a base, ``KEY: null`` removes the base's KEY (:func:`deep_merge`).
2. :func:`conform` walks the parsed data against the dataclass's field types: unknown and missing
   keys, wrong kinds of value, number-like strings (PyYAML, a YAML 1.1 reader, returns ``5e4``
   as a string: :func:`as_number` is the one place that reads it as the number 50000.0).
3. ``pydrake.common.yaml.yaml_load_typed`` builds the dataclass; fields the file leaves out
   keep their defaults (nested dataclasses and mappings are merged, lists replaced).
4. :func:`validate` checks the ranges registered with :func:`register` for each dataclass and
   then its cross-field rule (e.g. every ball on the plate).

:func:`load_typed` runs steps 2-4 on parsed data.  :func:`number`, :func:`integer`,
:func:`vec2` and :func:`mapping` apply the same rules to hand-parsed sections, reporting
through ``fail = failer(SomeError, path)``: ``fail(field, message)`` is the exception to raise.

Typed variants: a field whose type is a union of dataclasses (``platform: PlatformParams |
DepManParams | AcouManParams``) is written with a YAML tag naming the variant,
``platform: !DepMan {electrode_rows: 8}`` (the class's ``yaml_tag``, else its name); without a tag
it is the union's first class.  :class:`Tagged` carries the tag from step 1 to step 2.

This module has no ``from __future__ import annotations``: yaml_load_typed reads the field
types of the dataclasses, which must be real types, not strings.
"""

import copy
import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

# fail(field, message) raises the caller's error for one field of the file being loaded.
Fail = Callable[[str, str], Exception]


@dataclass(frozen=True)
class Check:
    """What a field accepts beyond its type.  Bounds are in the field's units.

    lo, hi: bounds (either may be None); ``open_lo``/``open_hi`` exclude the bound itself.
    bounds_style: report a violation as ``must be > lo`` / ``must be <= hi`` instead of
        ``must be in [lo, hi]``; ``low_msg``/``high_msg`` replace that text for one side.
    why: the unit or the reason, appended in parentheses.
    choices: the allowed strings.
    length, min_length, max_length: of a list or vector; ``shape`` describes the expected
        value in the message (``[x, y] (two numbers in metres)``).
    required: the key must be present and not null.
    null_word: for an optional field, the word that means None (``horizon: min``); YAML
        null itself is then rejected.
    note: what the class's cross-field rule checks of this field, for its documentation (the
        rule enforces it; the reference in docs/ prints it beside the range).
    """

    lo: float | None = None
    hi: float | None = None
    open_lo: bool = False
    open_hi: bool = False
    bounds_style: bool = False
    low_msg: str = ""
    high_msg: str = ""
    why: str = ""
    choices: tuple = ()
    length: int | None = None
    min_length: int = 0
    max_length: int | None = None
    shape: str = ""
    required: bool = False
    null_word: str | None = None
    note: str = ""


NO_CHECK = Check()
_CHECKS: dict[type, dict[str, Check]] = {}
_CROSS: dict[type, Callable] = {}


def register(cls: type, checks: dict[str, Check] | None = None, cross: Callable | None = None) -> None:
    """Register the field checks of dataclass ``cls`` and its cross-field rule
    ``cross(obj, where, fail, context)`` (run by :func:`validate` after the field checks)."""
    if checks:
        unknown = set(checks) - {f.name for f in dataclasses.fields(cls)}
        assert not unknown, f"{cls.__name__} has no fields {unknown}"
        _CHECKS.setdefault(cls, {}).update(checks)
    if cross is not None:
        _CROSS[cls] = cross


def check_of(cls: type, name: str) -> Check:
    """The registered Check of field ``name`` of ``cls`` (NO_CHECK if none)."""
    return _CHECKS.get(cls, {}).get(name, NO_CHECK)


def dotted(where: str, name: str) -> str:
    """``where.name``, or ``name`` at the top level."""
    return f"{where}.{name}" if where else name


# ---------------------------------------------------------------------------
# Scalars, shared by the typed walk and by hand-parsed sections.

def as_number(value: Any) -> Any:
    """``value`` as a float if it is a number or a number-like string (``5e4``, ``1e-3``);
    other values unchanged.  An integer too large for a float becomes inf."""
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            return value
    if isinstance(value, int) and not isinstance(value, bool):
        try:
            return float(value)
        except OverflowError:
            return math.inf
    return value


def _fmt(x) -> str:
    return str(x) if isinstance(x, int) and not isinstance(x, bool) else f"{x:g}"


def _range_text(c: Check, value) -> str:
    if all(isinstance(x, int) for x in (c.lo, c.hi, value)) and not (c.open_lo or c.open_hi):
        return f"in {c.lo}..{c.hi}"
    return f"in {'(' if c.open_lo else '['}{_fmt(c.lo)}, {_fmt(c.hi)}{')' if c.open_hi else ']'}"


def check_range(value, name: str, c: Check, fail: Fail) -> None:
    """``value`` (a finite number) within the bounds of ``c``; else ``fail(name, ...)``."""
    low = c.lo is not None and (value <= c.lo if c.open_lo else value < c.lo)
    high = c.hi is not None and (value >= c.hi if c.open_hi else value > c.hi)
    if not (low or high):
        return
    why = f" ({c.why})" if c.why else ""
    if low and c.low_msg:
        text = c.low_msg
    elif high and c.high_msg:
        text = c.high_msg
    elif c.lo is not None and c.hi is not None and not c.bounds_style:
        text = f"must be {_range_text(c, value)}{why}"
    elif low:
        text = f"must be {'>' if c.open_lo else '>='} {_fmt(c.lo)}{why}"
    else:
        text = f"must be {'<' if c.open_hi else '<='} {_fmt(c.hi)}{why}"
    raise fail(name, f"{text}, got {value!r}")


def _number(value, name: str, fail: Fail, c: Check = NO_CHECK) -> float:
    value = as_number(value)
    if isinstance(value, bool) or not isinstance(value, float):
        raise fail(name, f"expected a finite number, got {value!r}")
    if not math.isfinite(value):
        raise fail(name, f"must be a finite number, got {value!r}")
    check_range(value, name, c, fail)
    return value


def _integer(value, name: str, fail: Fail, c: Check = NO_CHECK) -> int:
    if isinstance(value, str):
        value = as_number(value)
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        value = int(value)  # 1e6 or 1000.0: an integer written as a float
    if isinstance(value, bool) or not isinstance(value, int):
        raise fail(name, f"expected an integer, got {value!r}")
    if c.lo is None and c.hi is None and not -2 ** 63 <= value < 2 ** 63:
        raise fail(name, f"out of range, got {value}")
    check_range(value, name, c, fail)
    return value


def _choice(value, name: str, fail: Fail, c: Check) -> str:
    if c.choices and value not in c.choices:
        raise fail(name, f"must be one of {', '.join(c.choices)}, got {value!r}")
    return value


def _vector(value, name: str, fail: Fail, c: Check, elem=float) -> list:
    shape = c.shape or (f"{c.length} numbers" if c.length else
                        "a list of integers" if elem is int else "a list of numbers")
    if not isinstance(value, (list, tuple)) or (c.length is not None and len(value) != c.length):
        raise fail(name, f"expected {shape}, got {value!r}")
    conv = _integer if elem is int else _number
    return [conv(x, f"{name}[{i}]", fail, c) for i, x in enumerate(value)]


def failer(error: Callable[[str], Exception], path: str = "",
           source: Callable[[str], str] | None = None) -> Fail:
    """A ``fail(field, message)`` that makes ``error("PATH: FIELD: message")`` (one line).

    ``source(field)``, if given, is the file that holds the field (a :class:`FieldSources` of a
    ``base:`` chain); it replaces PATH for errors that name a field."""
    def fail(name: str, msg: str) -> Exception:
        where = source(name) if source is not None and name else path
        return error(": ".join(p for p in (where, name, msg) if p))
    return fail


def number(value, name: str, fail: Fail, check: Check = NO_CHECK) -> float:
    """A finite number (int, float or a number-like string such as ``5e4``) within ``check``;
    else ``fail(name, ...)``.  The rules of the typed loader, for hand-parsed sections."""
    return _number(value, name, fail, check)


def integer(value, name: str, fail: Fail, check: Check = NO_CHECK) -> int:
    """An integer (also written ``1e6`` or ``1000.0``) within ``check``; else ``fail(name, ...)``."""
    return _integer(value, name, fail, check)


def vec2(value, name: str, fail: Fail, check: Check = NO_CHECK) -> np.ndarray:
    """``[x, y]``, two finite numbers (each within ``check``), as an array; else ``fail``."""
    c = dataclasses.replace(check, length=2, shape=check.shape or "[x, y] (two numbers in metres)")
    return np.array(_vector(value, name, fail, c))


def mapping(value, name: str, fail: Fail, allowed, required=()) -> dict:
    """``value`` as a mapping with only ``allowed`` keys and every ``required`` one; else
    ``fail(f"{name}.KEY", ...)``."""
    if not isinstance(value, dict):
        raise fail(name, f"expected a mapping, got {type(value).__name__}")
    for k in value:
        if k not in allowed:
            raise fail(dotted(name, str(k)), f"unknown key (allowed: {', '.join(sorted(map(str, allowed)))})")
    for k in required:
        if k not in value:
            raise fail(dotted(name, k), "missing")
    return value


# ---------------------------------------------------------------------------
# Step 2: the parsed data against the field types.

class Tagged(dict):
    """A YAML mapping written with a tag, ``!DepMan {...}``: the mapping, and the tag's name in
    :attr:`tag` (``DepMan``)."""

    def __init__(self, tag: str = "", data=()):
        super().__init__(data)
        self.tag = tag


def variant_tag(cls: type) -> str:
    """The YAML tag (without ``!``) that selects dataclass ``cls`` in a typed variant."""
    return getattr(cls, "yaml_tag", cls.__name__)


def variants_of(hint) -> list:
    """The dataclasses of a typed-variant field type (a union of two or more), else []."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) >= 2 and all(dataclasses.is_dataclass(a) for a in args):
            return args
    return []


def _conform_variant(variants: list, value, name: str, fail: Fail, free: list, attrs: tuple) -> None:
    """The variant ``value`` selects by its tag (untagged: the first), built now and set on the
    loaded object later (through ``free``) because yaml_load_typed cannot see the tag."""
    from pydrake.common.yaml import yaml_load_typed

    tags = {variant_tag(v): v for v in variants}
    allowed = ", ".join(f"!{t}" for t in tags)
    if isinstance(value, Tagged):
        cls = tags.get(value.tag)
        if cls is None:
            raise fail(name, f"unknown variant !{value.tag} (allowed: {allowed})")
    elif value is None or isinstance(value, dict):
        cls = variants[0]
    else:
        raise fail(name, f"expected a mapping, optionally tagged with one of {allowed}, got {type(value).__name__}")
    inner: list = []
    clean = conform(cls, dict(value or {}), name, fail, inner)
    try:
        obj = yaml_load_typed(schema=cls, data=yaml.safe_dump(clean), defaults=cls(), retain_map_defaults=True)
    except (RuntimeError, ValueError, TypeError, AssertionError) as e:  # conform should have caught it
        raise fail(name, " ".join(str(e).split())) from None
    for sub, v in inner:
        _set_path(obj, sub, copy.deepcopy(v))
    free.append((attrs, obj))

def _optional_of(hint):
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0]
    return None


def _conform_value(hint, value, name: str, c: Check, fail: Fail, free: list, attrs: tuple):
    inner = _optional_of(hint)
    if inner is not None:
        if c.null_word is not None:
            if value == c.null_word:
                return None
            if value is None:
                kind = "a finite number" if inner in (float, int) else "a value"
                raise fail(name, f"expected {kind} or {c.null_word}, got None")
        elif value is None:
            return None
        hint = inner
    if hint is float:
        return _number(value, name, fail, c)
    if hint is int:
        return _integer(value, name, fail, c)
    if hint is bool:
        if not isinstance(value, bool):
            raise fail(name, f"expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise fail(name, f"expected a string, got {value!r}")
        return _choice(value, name, fail, c)
    if hint is dict:  # a free-form mapping: kept as parsed, checked by a cross-field rule
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise fail(name, f"expected a mapping, got {type(value).__name__}")
        free.append((attrs, value))
        return None
    if hint is np.ndarray:
        return _vector(value, name, fail, c)
    variants = variants_of(hint)
    if variants:
        return _conform_variant(variants, value, name, fail, free, attrs)
    if typing.get_origin(hint) is list:
        (elem,) = typing.get_args(hint)
        if elem in (float, int):
            return _vector(value, name, fail, c, elem)
        return _conform_list(elem, value, name, c, fail, free, attrs)
    if dataclasses.is_dataclass(hint):
        if value is None:
            value = {}
        return conform(hint, value, name, fail, free, attrs)
    raise TypeError(f"{name}: the type {hint} is not supported by the typed loader")


def _conform_list(elem, value, name, c: Check, fail, free, attrs):
    shape = c.shape or "a list"
    if value is None:
        value = []
    if not isinstance(value, list) or len(value) < c.min_length:
        got = type(value).__name__ if not isinstance(value, list) else "an empty list"
        raise fail(name, f"expected {shape}, got {got}")
    if c.max_length is not None and len(value) > c.max_length:
        raise fail(name, f"at most {c.max_length} entries, got {len(value)}")
    return [_conform_value(elem, v, f"{name}[{i}]", NO_CHECK, fail, free, attrs + (i,))
            for i, v in enumerate(value)]


def conform(schema: type, data, where: str, fail: Fail, free: list | None = None,
            attrs: tuple = ()) -> dict:
    """``data`` checked against dataclass ``schema`` and normalised for yaml_load_typed.

    Raises ``fail(field, msg)`` for an unknown or missing key or a value of the wrong kind;
    numbers come back as floats, integers as ints.  Free-form ``dict`` fields are left out of
    the result and appended to ``free`` as (attribute path, value)."""
    free = [] if free is None else free
    if not isinstance(data, dict):
        raise fail(where or "top level", f"expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for key in data:
        if key not in fields:
            raise fail(dotted(where, str(key)), f"unknown key (allowed: {', '.join(sorted(fields))})")
    out = {}
    for name, f in fields.items():
        c = check_of(schema, name)
        if c.required and data.get(name) is None:
            raise fail(dotted(where, name), "missing" if name not in data else f"expected {c.shape or 'a value'}")
        if name in data:
            value = _conform_value(f.type, data[name], dotted(where, name), c, fail, free, attrs + (name,))
            if not (f.type is dict or _optional_of(f.type) is dict or variants_of(f.type)):
                out[name] = value
    return out


# ---------------------------------------------------------------------------
# Step 3 and 4: build with yaml_load_typed, then validate.

def _set_path(obj, attrs: tuple, value) -> None:
    for a in attrs[:-1]:
        obj = obj[a] if isinstance(a, int) else getattr(obj, a)
    setattr(obj, attrs[-1], value)


def load_typed(schema: type, data, path: str, error: type, context: dict | None = None,
               source: Callable[[str], str] | None = None):
    """Parsed YAML ``data`` of file ``path`` as a validated ``schema`` instance.

    Raises ``error("PATH: FIELD: message")``, one line; with ``source`` (see :func:`failer`) PATH
    is the file of the ``base:`` chain that holds FIELD."""
    from pydrake.common.yaml import yaml_load_typed

    fail = failer(error, path, source)
    if data is None:
        raise fail("", "the file is empty")
    free: list = []
    clean = conform(schema, data, "", fail, free)
    try:
        obj = yaml_load_typed(schema=schema, data=yaml.safe_dump(clean), defaults=schema(),
                              retain_map_defaults=True)
    except (RuntimeError, ValueError, TypeError, AssertionError) as e:  # conform should have caught it
        raise fail("", " ".join(str(e).split())) from None
    for attrs, value in free:
        _set_path(obj, attrs, value if dataclasses.is_dataclass(value) else copy.deepcopy(value))
    validate(obj, "", fail, context or {})
    return obj


def validate(obj, where: str, fail: Fail, context: dict | None = None) -> None:
    """The registered ranges and choices of every field of dataclass ``obj`` (recursively),
    then the cross-field rule of each dataclass, innermost first."""
    context = context or {}
    cls = type(obj)
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = dotted(where, f.name)
        c = check_of(cls, f.name)
        if dataclasses.is_dataclass(value):
            validate(value, name, fail, context)
        elif isinstance(value, (list, np.ndarray)):
            for i, x in enumerate(value):
                if dataclasses.is_dataclass(x):
                    validate(x, f"{name}[{i}]", fail, context)
                else:
                    _validate_scalar(x, f"{name}[{i}]", c, fail)
        else:
            _validate_scalar(value, name, c, fail)
    if cls in _CROSS:
        _CROSS[cls](obj, where, fail, context)


def _validate_scalar(value, name: str, c: Check, fail: Fail) -> None:
    if value is None or isinstance(value, (bool, dict)):
        return
    if isinstance(value, str):
        _choice(value, name, fail, c)
    elif isinstance(value, (int, float, np.floating)):
        if not math.isfinite(value):
            raise fail(name, f"must be a finite number, got {value!r}")
        check_range(value, name, c, fail)


# ---------------------------------------------------------------------------
# Step 1: reading a file.

MAX_FILE_BYTES = 10 * 1024 * 1024
MAX_BASE_DEPTH = 16


class UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader that rejects a key given twice in one mapping (PyYAML lets the last win)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    continue  # the base class reports unhashable keys
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping", node.start_mark,
                        f"duplicate key {key!r} (first on line {seen[key] + 1})", key_node.start_mark)
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def _construct_tagged(loader: UniqueKeyLoader, suffix: str, node) -> Tagged:
    """``!Name {mapping}`` (or a bare ``!Name``: every field at its default) -> Tagged."""
    if isinstance(node, yaml.MappingNode):
        return Tagged(suffix, loader.construct_mapping(node, deep=True))
    if isinstance(node, yaml.ScalarNode) and node.value == "":
        return Tagged(suffix, {})
    raise yaml.constructor.ConstructorError(None, None, f"the tag !{suffix} must mark a mapping", node.start_mark)


UniqueKeyLoader.add_multi_constructor("!", _construct_tagged)


def _read_bytes(path: str, error: type) -> str:
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, expected a YAML file") from None
    except OSError as e:
        raise error(f"{path}: cannot read ({e.strerror or e})") from None
    if len(data) > MAX_FILE_BYTES:
        raise error(f"{path}: larger than {MAX_FILE_BYTES // (1024 * 1024)} MB; expected a small YAML file")
    if b"\0" in data:
        offset = data.index(b"\0")
        raise error(f"{path}: a binary file (NUL byte at offset {offset}), expected YAML text")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}); "
                    "save the file as UTF-8") from None


def read_yaml(path: str, error: type) -> Any:
    """Parse one YAML file; every problem is ``error("PATH: ...")`` (one line): a missing file, a
    directory, a binary or non-UTF-8 file, invalid YAML, a duplicated key, nesting too deep."""
    text = _read_bytes(path, error)
    try:
        return yaml.load(text, Loader=UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = " ".join(str(getattr(e, "problem", None) or str(e).splitlines()[0]).split())
        raise error(f"{path}: {where}invalid YAML ({problem})") from None
    except RecursionError:
        raise error(f"{path}: nested too deeply (YAML lists or mappings inside each other)") from None
    except (ValueError, OverflowError, MemoryError) as e:  # e.g. an integer of more than 4300 digits
        msg = " ".join(str(e).split())[:200]
        raise error(f"{path}: cannot read a value ({type(e).__name__}: {msg})") from None


def nulls_kept(schema: type, where: str = "") -> frozenset:
    """The dotted field paths of dataclass ``schema`` (recursively, not into lists) where a YAML
    null means something of its own: an optional field whose default is not None (null is a value,
    ``plan.coil_radius_m: null`` = all coils) or that spells None with a word (``horizon: min``:
    null is refused).  :func:`deep_merge` leaves a null there as written."""
    kept = set()
    for f in dataclasses.fields(schema):
        name = dotted(where, f.name)
        if dataclasses.is_dataclass(f.type):
            kept |= nulls_kept(f.type, name)
        elif _optional_of(f.type) is not None:
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            if default is not None or check_of(schema, f.name).null_word is not None:
                kept.add(name)
    return frozenset(kept)


def deep_merge(base, over, fail: Fail | None = None, keep_null: frozenset = frozenset(), where: str = ""):
    """``over`` (a file with ``base:``) on top of ``base``: mappings merged key by key (recursively),
    anything else (lists, scalars) replaced.

    ``KEY: null`` in a mapping of ``over`` removes KEY: the result is as if no file had set it, so
    its default applies (or a key given beside it: ``song: {notes: null, midi: x.mid}``).  Two
    exceptions: a null at a path in ``keep_null`` (:func:`nulls_kept`) is kept as written, and a
    null over a non-empty mapping of ``base`` (``plan: null``) would drop a whole section
    silently, so it is ``fail(FIELD, ...)``.  Inside a list (replaced whole) nothing is removed."""
    if not (isinstance(base, dict) and isinstance(over, dict)):
        return _without_nulls(over, keep_null, where)
    if isinstance(over, Tagged) and getattr(base, "tag", None) != over.tag:
        return _without_nulls(over, keep_null, where)  # another variant: the base's fields are not its
    out = copy.deepcopy(base)
    for k, v in over.items():
        name = dotted(where, str(k))
        if v is None and name not in keep_null:
            if isinstance(base.get(k), dict) and base[k]:
                keys = ", ".join(sorted(map(str, base[k])))
                raise (fail or failer(ValueError))(
                    name, f"null would discard the base's whole {name}: section (it sets {keys}); remove "
                          f"single keys with {_nested(name, 'KEY: null')} (each then takes its default), "
                          f"or leave {name}: out to keep it")
            out.pop(k, None)
        elif k in base:
            out[k] = deep_merge(base[k], v, fail, keep_null, name)
        else:
            out[k] = _without_nulls(v, keep_null, name)
    return out


def _nested(name: str, inner: str) -> str:
    """``a.b`` and ``KEY: null`` as the YAML flow ``a: {b: {KEY: null}}``."""
    for part in reversed(name.split(".")):
        inner = f"{part}: {{{inner}}}"
    return inner


def _without_nulls(value, keep_null: frozenset, where: str):
    """A copy of ``value`` (from a file with ``base:``, a key its base does not set) without the
    keys whose value is null (:func:`deep_merge`), recursively through mappings."""
    if not isinstance(value, dict):
        return copy.deepcopy(value)
    kept = {k: _without_nulls(v, keep_null, dotted(where, str(k))) for k, v in value.items()
            if v is not None or dotted(where, str(k)) in keep_null}
    return Tagged(value.tag, kept) if isinstance(value, Tagged) else kept


class FieldSources:
    """Which file of a ``base:`` chain holds each field of the merged data (:func:`read_with_bases`).

    ``files``: (file name, its parsed data without the ``base:`` key), nearest first.  Calling it
    with a field (``plan.horizon``, ``balls[1].start``, ``disturbances[0].ball``) follows
    :func:`deep_merge`: a mapping merges the files that give it (each key from the nearest file
    that has it), anything else (a list, a scalar) comes whole from the nearest file.  A field no
    file gives (``missing``) is the file that gives its nearest enclosing mapping."""

    _TOKEN = re.compile(r"\[(\d+)\]|([^.\[\]]+)")

    def __init__(self, path: str, files=()):
        self.path = path
        self.files = list(files) or [(path, None)]

    def __call__(self, field: str) -> str:
        live = self.files
        for index, name in self._TOKEN.findall(field):
            k = int(index) if index else name
            found = []
            for f, d in live:
                if isinstance(d, dict) and k in d:
                    found.append((f, d[k]))
                elif isinstance(d, list) and isinstance(k, int) and 0 <= k < len(d):
                    found.append((f, d[k]))
            if not found:
                break
            live = found[:1]
            if isinstance(found[0][1], dict):  # merged with the deeper files' mappings, down to a non-mapping
                for f, d in found[1:]:
                    if not isinstance(d, dict):
                        break
                    live.append((f, d))
        return live[0][0]


def read_with_bases(path: str, error: type, key: str = "base", bases: list | None = None,
                    keep_null: frozenset = frozenset(), _chain: tuple = (), sources: list | None = None) -> Any:
    """:func:`read_yaml`, then, if the top-level mapping has ``key: other.yaml`` (relative to
    this file), that file read the same way with this file's keys merged on top (:func:`deep_merge`:
    ``KEY: null`` removes the base's KEY, except at the paths ``keep_null``; a null over a whole
    section of the base is an error naming this file).
    The base files read are appended to ``bases`` (nearest first), and (file, its own data) of
    this file and every base to ``sources`` (nearest first; ``FieldSources(path, sources)`` then
    tells which file holds a field).  A cycle or a chain of more than MAX_BASE_DEPTH base files
    is one error line."""
    data = read_yaml(path, error)
    if sources is not None:
        sources.append((path, data))
    if not isinstance(data, dict) or key not in data:
        return data
    ref = data.pop(key)
    if not isinstance(ref, str) or not ref.strip():
        raise error(f"{path}: {key}: expected a file name relative to this file, got {ref!r}")
    target = Path(path).parent / ref
    chain = _chain + (str(Path(path).resolve()),)
    if str(target.resolve()) in chain:
        names = " -> ".join(Path(p).name for p in chain + (str(target.resolve()),))
        raise error(f"{path}: {key}: {ref} is a cycle of base files ({names})")
    if len(chain) > MAX_BASE_DEPTH:  # this file is base number len(chain) - 1, its base number len(chain)
        raise error(f"{path}: {key}: more than {MAX_BASE_DEPTH} base files in a chain")
    if bases is not None:
        bases.append(str(target))
    try:
        base = read_with_bases(str(target), error, key, bases, keep_null, chain, sources)
    except error as e:
        if _chain:
            raise
        raise error(f"{path}: {key}: {e}") from None
    if not isinstance(base, dict):
        raise error(f"{path}: {key}: {target} is not a mapping")
    return deep_merge(base, data, failer(error, path), keep_null)
