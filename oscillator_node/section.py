"""Case section of the oscillator participant (one mass, wall spring, coupling spring).

    [mass1]
    node = "oscillator"
    partner = "mass2"           # the body of the other participant it is coupled to
    partners = []               # or several bodies (a star of springs), each with k12
    mass = 1.0                  # kg
    stiffness = 39.478          # N/m, spring to the wall
    coupling_stiffness = 157.91 # N/m, spring to the partner
    displacement = 1.0          # m, initial, along x
    velocity = 0.0              # m/s, initial
    window = 0.01               # s, proposed window size
    window_pattern = [1.0]      # factors applied to `window` in turn (variable windows)
"""
from __future__ import annotations

from protocol.schema import CaseError, Table, non_negative, optional, positive, required, validate

SECTION = Table({
    "node": required(str, "program of this participant", choices=("oscillator",)),
    "partner": optional(str, "", "name of the partner's body (or `partners`)"),
    "partners": optional(list, [], "names of several partner bodies, each held to this mass "
                         "by its own coupling spring (possibly in different structure "
                         "processes)", item=str),
    "mass": required(float, "mass", unit="kg", check=positive, expect="positive"),
    "stiffness": required(float, "spring to the wall", unit="N/m", check=non_negative,
                          expect="zero or positive"),
    "coupling_stiffness": required(float, "spring to the partner", unit="N/m",
                                   check=non_negative, expect="zero or positive"),
    "displacement": optional(float, 0.0, "initial displacement along x", unit="m"),
    "velocity": optional(float, 0.0, "initial velocity along x", unit="m/s"),
    "partner_anchor": optional(list, [0.0, 0.0, 0.0], "rest position of the partner", unit="m",
                               item=float, length=3),
    "window": required(float, "proposed window size", unit="s", check=positive,
                       expect="positive"),
    "window_pattern": optional(list, [1.0], "factors applied to window in turn", item=float,
                               check=lambda xs: len(xs) > 0 and all(x > 0 for x in xs),
                               expect="a non-empty list of positive factors"),
})


def validate_section(raw: dict, where: str, origin: str) -> dict:
    s = validate(SECTION, raw, where, origin)
    if bool(s["partner"]) == bool(s["partners"]):
        raise CaseError(f"{origin}: {where} needs exactly one of `partner` (a body name) and "
                        f"`partners` (a list of body names)")
    names = partner_bodies(s)
    if len(set(names)) != len(names):
        raise CaseError(f"{origin}: {where}.partners names a body twice: {names}")
    return s


def partner_bodies(section: dict) -> list[str]:
    return section["partners"] or [section["partner"]]
