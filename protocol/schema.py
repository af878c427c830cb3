"""Declarative validation of case-file tables.

Every node describes the part of the case it owns with `Table` and `Field`; the broker
validates the whole case on load, and each node validates its section again on receipt,
so a bad key is caught before any process starts and a node started by hand (on another
host) is just as strict. Errors name the file and the dotted key and say what was expected.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable


class CaseError(ValueError):
    """A case file (or a --set override, or a message carrying a case section) is invalid."""


_MISSING = object()


@dataclass(frozen=True)
class Field:
    """One key of a table.

    kind: float, int, str, bool, list (with `item`), or a `Table` / `TableMap` for nested tables.
    default: `_MISSING` (the key is required) or the value used when the key is absent.
    check: optional predicate on the converted value; `expect` says in words what it wants.
    choices: allowed values for a str field.
    """

    kind: Any
    default: Any = _MISSING
    doc: str = ""
    unit: str = ""
    check: Callable[[Any], bool] | None = None
    expect: str = ""
    choices: tuple | None = None
    item: Any = None          # element kind for lists
    length: int | None = None  # exact list length, if fixed

    @property
    def required(self) -> bool:
        return self.default is _MISSING


@dataclass(frozen=True)
class Table:
    """A TOML table with a fixed set of keys."""

    fields: dict[str, Field]
    doc: str = ""
    # When set, extra keys are allowed and validated by the function (name, value, where).
    open_keys: Callable[[str, Any, str], Any] | None = None


@dataclass(frozen=True)
class TableMap:
    """A table whose keys are free names (bodies, probes) and whose values all follow `value`."""

    value: Table
    doc: str = ""
    min_items: int = 0


def required(kind, doc="", **kw) -> Field:
    return Field(kind, _MISSING, doc, **kw)


def optional(kind, default, doc="", **kw) -> Field:
    return Field(kind, default, doc, **kw)


# Common checks, with the words that go in the error.
def positive(x) -> bool:
    return x > 0


def non_negative(x) -> bool:
    return x >= 0


def in_unit_interval(x) -> bool:
    return 0 <= x <= 1


def _type_name(kind) -> str:
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false",
            list: "a list", dict: "a table"}.get(kind, "a table")


def _convert(value, fld: Field, where: str, origin: str):
    kind = fld.kind
    if isinstance(kind, (Table, TableMap)):
        if not isinstance(value, dict):
            raise CaseError(f"{origin}: [{where}] must be a table, got {_describe(value)}")
        return validate(kind, value, where, origin)
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CaseError(f"{origin}: {where} must be a number{_unit(fld)}, got {_describe(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise CaseError(f"{origin}: {where} must be finite, got {value}")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise CaseError(f"{origin}: {where} must be an integer, got {_describe(value)}")
    elif kind is bool:
        if not isinstance(value, bool):
            raise CaseError(f"{origin}: {where} must be true or false, got {_describe(value)}")
    elif kind is str:
        if not isinstance(value, str):
            raise CaseError(f"{origin}: {where} must be a string, got {_describe(value)}")
        if fld.choices is not None and value not in fld.choices:
            raise CaseError(f"{origin}: {where} must be one of {', '.join(map(repr, fld.choices))}, "
                            f"got {value!r}")
    elif kind is dict:  # a free-form table, validated further by its owner
        if not isinstance(value, dict):
            raise CaseError(f"{origin}: [{where}] must be a table, got {_describe(value)}")
    elif kind is list:
        if not isinstance(value, list):
            raise CaseError(f"{origin}: {where} must be a list, got {_describe(value)}")
        if fld.length is not None and len(value) != fld.length:
            raise CaseError(f"{origin}: {where} must have {fld.length} items, got {len(value)}")
        if fld.item is not None:
            item_field = Field(fld.item, choices=fld.choices)
            value = [_convert(v, item_field, f"{where}[{i}]", origin) for i, v in enumerate(value)]
    else:  # pragma: no cover - programming error in a schema
        raise TypeError(f"unsupported field kind {kind!r} at {where}")
    if fld.check is not None and not fld.check(value):
        expect = fld.expect or fld.check.__name__.replace("_", " ")
        raise CaseError(f"{origin}: {where} must be {expect}{_unit(fld)}, got {value!r}")
    return value


def _unit(fld: Field) -> str:
    return f" (in {fld.unit})" if fld.unit else ""


def _describe(value) -> str:
    if isinstance(value, dict):
        return "a table"
    return f"{type(value).__name__} {value!r}"


def validate(spec: Table | TableMap, data: dict, where: str, origin: str) -> dict:
    """Check `data` against `spec` and return a new dict with defaults filled in.

    where: dotted path of this table in the case ('' for the root); origin: the file name
    (or other source) quoted in errors.
    """
    prefix = f"{where}." if where else ""
    if isinstance(spec, TableMap):
        if len(data) < spec.min_items:
            raise CaseError(f"{origin}: [{where}] needs at least {spec.min_items} entr"
                            f"{'y' if spec.min_items == 1 else 'ies'}")
        out = {}
        for name, sub in data.items():
            if not isinstance(sub, dict):
                raise CaseError(f"{origin}: [{prefix}{name}] must be a table, got {_describe(sub)}")
            out[name] = validate(spec.value, sub, f"{prefix}{name}", origin)
        return out
    out = {}
    for key, value in data.items():
        if key in spec.fields:
            out[key] = _convert(value, spec.fields[key], prefix + key, origin)
        elif spec.open_keys is not None:
            out[key] = spec.open_keys(key, value, prefix + key)
        else:
            known = ", ".join(sorted(spec.fields)) or "(none)"
            raise CaseError(f"{origin}: unknown key {prefix + key!r}; expected one of: {known}")
    for key, fld in spec.fields.items():
        if key in out:
            continue
        if fld.required:
            what = "table" if isinstance(fld.kind, (Table, TableMap)) else _type_name(fld.kind)
            raise CaseError(f"{origin}: missing required key {prefix + key!r} ({what}{_unit(fld)}"
                            f"{': ' + fld.doc if fld.doc else ''})")
        if isinstance(fld.kind, (Table, TableMap)) and isinstance(fld.default, dict):
            out[key] = validate(fld.kind, fld.default, prefix + key, origin)
        else:
            out[key] = fld.default
    return out


def describe(spec: Table | TableMap, where: str = "") -> list[str]:
    """Lines documenting every key (name, type, unit, default, doc): used by `cosim keys`."""
    lines = []
    if isinstance(spec, TableMap):
        return describe(spec.value, f"{where}.<name>")
    for key, fld in spec.fields.items():
        path = f"{where}.{key}" if where else key
        if isinstance(fld.kind, (Table, TableMap)):
            lines.append(f"[{path}]  {fld.doc}")
            lines.extend(describe(fld.kind, path))
            continue
        default = "required" if fld.required else f"default {fld.default!r}"
        unit = f" [{fld.unit}]" if fld.unit else ""
        choices = f" one of {list(fld.choices)}" if fld.choices else ""
        lines.append(f"{path}: {_type_name(fld.kind)}{unit}{choices}, {default}. {fld.doc}".rstrip())
        if fld.kind is list and isinstance(fld.item, Table):   # [[path]] tables, each:
            lines.extend(describe(fld.item, f"{path}[]"))
    return lines
