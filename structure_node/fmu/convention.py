"""The nodal naming convention an FMU follows to be coupled, and its check.

Node i = 1..n and component j are 1-based, as Modelica exports an array `Real force[n,3]`:

    inputs   force[i,j]   (N, j = 1..3: x, y, z, global frame)
             moment[i,j]  (N m)                   - components may be left out (see below)
    outputs  position[i,j]          (m)     required for every node and j = 1..3
             velocity[i,j]          (m/s)   required for every node and j = 1..3
             orientation[i,k]       k = 1..4: quaternion w, x, y, z; optional (identity)
             angular_velocity[i,j]  (rad/s) optional (zero)
    parameters gravity[j]   optional: set from the section's gravity

The node count n is the largest i of position[i,j]. An FMU may declare only the load
components it models (a planar beam: force[i,3] and moment[i,2]); a load that arrives on a
component it does not declare must be zero, else the backend stops rather than drop it.
All variables are Real. The check names every problem it finds, not only the first.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from .errors import FMUInterfaceError

PATTERN = re.compile(r"^(force|moment|position|velocity|orientation|angular_velocity)"
                     r"\[(\d+),(\d+)\]$")
INPUTS = ("force", "moment")
OUTPUTS = {"position": 3, "velocity": 3, "orientation": 4, "angular_velocity": 3}
REQUIRED = ("position", "velocity")


@dataclass
class Layout:
    """Value references of the coupled variables, as arrays for one setReal / getReal each.

    in_vr[k] receives loads_flat[in_index[k]], where loads_flat is [force (n*3), moment
    (n*3)] row-major. out_vr holds every output; out_slices says where each field lies."""

    nodes: int
    in_vr: np.ndarray
    in_index: np.ndarray
    missing_in: np.ndarray            # bool mask over loads_flat: components the FMU lacks
    out_vr: np.ndarray
    out_slices: dict = field(default_factory=dict)   # field -> slice into out values
    gravity_vr: dict = field(default_factory=dict)   # component 0..2 -> vr


def check(md, fmu: str) -> Layout:
    by_name = {}
    problems = []
    for v in md.modelVariables:
        m = PATTERN.match(v.name)
        if m:
            by_name[(m.group(1), int(m.group(2)), int(m.group(3)))] = v
    positions = [i for (f, i, _) in by_name if f == "position"]
    if not positions:
        raise FMUInterfaceError(fmu, "declares no position[i,j] outputs, so it does not follow "
                                "the nodal convention (docs/backends.md): missing variable "
                                "position[1,1]")
    n = max(positions)

    def want(key, causality):
        v = by_name.get(key)
        name = f"{key[0]}[{key[1]},{key[2]}]"
        if v is None:
            return None, name
        if v.causality != causality:
            problems.append(f"{name} has causality {v.causality!r}, expected {causality!r}")
            return None, name
        if v.type != "Real":
            problems.append(f"{name} is {v.type}, expected Real")
            return None, name
        return v, name

    for (f, i, j), v in by_name.items():
        comps = 3 if f != "orientation" else 4
        if not (1 <= i <= n and 1 <= j <= comps):
            problems.append(f"{f}[{i},{j}] is outside nodes 1..{n}, components 1..{comps}")

    in_vr, in_index = [], []
    missing_in = np.ones(2 * n * 3, bool)
    for a, f in enumerate(INPUTS):
        for i in range(1, n + 1):
            for j in range(1, 4):
                if (f, i, j) not in by_name:
                    continue
                v, _ = want((f, i, j), "input")
                if v is not None:
                    k = a * n * 3 + (i - 1) * 3 + (j - 1)
                    in_vr.append(v.valueReference)
                    in_index.append(k)
                    missing_in[k] = False
    if not in_vr and not problems:
        problems.append("declares no force[i,j] or moment[i,j] inputs (missing variable "
                        "force[1,1])")

    out_vr, slices = [], {}
    for f, comps in OUTPUTS.items():
        present = [(i, j) for i in range(1, n + 1) for j in range(1, comps + 1)
                   if (f, i, j) in by_name]
        if f not in REQUIRED and not present:
            continue          # optional field left out entirely: defaults apply
        start = len(out_vr)
        for i in range(1, n + 1):
            for j in range(1, comps + 1):
                v, name = want((f, i, j), "output")
                if v is None:
                    if (f, i, j) not in by_name:
                        problems.append(f"missing variable {name} (output)")
                    continue
                out_vr.append(v.valueReference)
        slices[f] = slice(start, len(out_vr))

    gravity = {}
    for v in md.modelVariables:
        m = re.match(r"^gravity\[(\d)\]$", v.name)
        if m and 1 <= int(m.group(1)) <= 3:
            if v.causality != "parameter" or v.type != "Real":
                problems.append(f"{v.name} must be a Real parameter, is {v.type} "
                                f"{v.causality!r}")
            else:
                gravity[int(m.group(1)) - 1] = v.valueReference
    if problems:
        raise FMUInterfaceError(fmu, "does not follow the nodal convention (docs/backends.md): "
                                + "; ".join(problems))
    return Layout(n, np.array(in_vr, np.uint32), np.array(in_index, np.intp), missing_in,
                  np.array(out_vr, np.uint32), slices, gravity)
