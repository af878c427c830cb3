"""The fluid participant's case section: `node = "fluid"` plus the SPH solver's keys.

The keys themselves are defined by the solver (fluid_node.sph); this module only adds the
`node` key and keeps the broker's import light until a fluid case is actually validated.
"""
from __future__ import annotations

from protocol.schema import CaseError, Table, required, validate


def _solver_section() -> Table:
    try:
        from .sph import FLUID_SECTION
    except ImportError as e:
        raise CaseError(f"the fluid solver is not available in this build ({e})") from None
    return FLUID_SECTION


def section_table() -> Table:
    solver = _solver_section()
    return Table(dict(solver.fields, node=required(str, "program of this participant",
                                                   choices=("fluid",))), doc=solver.doc)


def validate_section(raw: dict, where: str, origin: str) -> dict:
    return validate(section_table(), raw, where, origin)


def __getattr__(name):  # `SECTION` for `cosim keys`, built on first use
    if name == "SECTION":
        return section_table()
    raise AttributeError(name)
