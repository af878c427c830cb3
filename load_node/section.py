"""Case section of the load participant.

    [load]
    node = "load"
    body = "beam"           # the structure's body it loads
    bodies = []             # or several bodies, each loaded alike (a meadow's cost benchmark)
    nodes = 21              # node count of that body (checked against the structure)
    node_index = -1         # which node: 0 = base, -1 = tip
    force = [0, 0, -20.0]   # N, global frame, full value after the ramp
    moment = [0, 0, 0]      # N m
    ramp_time = 5.0         # s, linear ramp from zero; 0 applies the full load at once
    window = 0.01           # s, coupling window
"""
from __future__ import annotations

from protocol.schema import CaseError, Table, non_negative, optional, positive, required, validate


def _vec(doc, unit):
    return optional(list, [0.0, 0.0, 0.0], doc, unit=unit, item=float, length=3)


SECTION = Table({
    "node": required(str, "program of this participant", choices=("load",)),
    "body": optional(str, "", "name of the structure's body that receives the load (or "
                     "`bodies`)"),
    "bodies": optional(list, [], "names of several bodies, each receiving the same load "
                       "(possibly in different structure processes)", item=str),
    "nodes": required(int, "node count of that body (of each)", check=positive,
                      expect="positive"),
    "node_index": optional(int, -1, "loaded node: 0 is the base, -1 the tip"),
    "force": _vec("force at full load, global frame", "N"),
    "moment": _vec("moment at full load, global frame", "N m"),
    "ramp_time": optional(float, 0.0, "duration of the linear ramp from zero", unit="s",
                          check=non_negative, expect="zero or positive"),
    "window": required(float, "coupling window", unit="s", check=positive, expect="positive"),
})


def validate_section(raw: dict, where: str, origin: str) -> dict:
    section = validate(SECTION, raw, where, origin)
    n, i = section["nodes"], section["node_index"]
    if bool(section["body"]) == bool(section["bodies"]):
        raise CaseError(f"{origin}: {where} needs exactly one of `body` (a name) and `bodies` "
                        f"(a list of names)")
    if len(set(loaded_bodies(section))) != len(loaded_bodies(section)):
        raise CaseError(f"{origin}: {where}.bodies names a body twice")
    if not -n <= i < n:
        raise CaseError(f"{origin}: {where}.node_index = {i} is outside the body's {n} nodes")
    return section


def loaded_bodies(section: dict) -> list[str]:
    return section["bodies"] or [section["body"]]
