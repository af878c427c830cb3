"""The fluid participant's case section: `node = "fluid"` plus the SPH solver's keys.

The keys themselves are defined by the solver (fluid_node.sph.FLUID_SECTION, documented in
docs/fluid.md); this module adds the `node` key and keeps the broker's import light until a
fluid case is actually validated.
"""
from __future__ import annotations

from protocol.schema import CaseError, Table, required


def _solver():
    try:
        from . import sph
    except ImportError as e:
        raise CaseError(f"the fluid solver is not available in this build ({e})") from None
    return sph


def section_table() -> Table:
    solver = _solver().FLUID_SECTION
    return Table(dict(solver.fields, node=required(str, "program of this participant",
                                                   choices=("fluid",))), doc=solver.doc)


def validate_section(raw: dict, where: str, origin: str) -> dict:
    """Validate and normalise (dimension-dependent defaults filled in); `node` is kept."""
    rest = dict(raw)
    node = rest.pop("node", None)
    if node != "fluid":
        raise CaseError(f"{origin}: {where}.node must be 'fluid', got {node!r}")
    section = _solver().normalise(rest, origin, where)
    section["node"] = node
    return section


def __getattr__(name):  # `SECTION` for `cosim keys`, built on first use
    if name == "SECTION":
        return section_table()
    raise AttributeError(name)
