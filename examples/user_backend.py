"""A user structure backend in 40 lines: a chain of point masses on springs, one body.

Use it from a case with `backend = "python:examples.user_backend:SpringChain"` (the module
must be importable: run `cosim` from the folder that holds `examples/`, or install yours).
Each body table needs `nodes`, `mass` (kg per node), `stiffness` (N/m, each node to its
anchor); nodes start at `anchor + i * spacing` along x. Symplectic Euler substeps: simple,
explicit, and stable for substep < 2 sqrt(m/k).
"""
from __future__ import annotations

import numpy as np

from protocol.data import BodyState
from protocol.schema import Table, optional, positive, required
from structure_node.backend import BackendError, StructureBackend


class SpringChain(StructureBackend):
    BODY = Table({   # validated by the broker before any process starts
        "nodes": required(int, "number of masses", check=positive, expect="positive"),
        "mass": required(float, "mass of each node", unit="kg", check=positive, expect="positive"),
        "stiffness": required(float, "spring of each node to its anchor", unit="N/m",
                              check=positive, expect="positive"),
        "spacing": optional(float, 0.1, "distance between anchors along x", unit="m"),
        "substeps": optional(int, 10, "explicit substeps per window", check=positive,
                             expect="positive"),
    })

    def __init__(self, bodies, gravity=(0.0, 0.0, 0.0)):
        self.p = bodies
        self.anchor = {b: np.c_[np.arange(q["nodes"]) * q["spacing"], np.zeros((q["nodes"], 2))]
                       for b, q in bodies.items()}
        self.u = {b: np.zeros((q["nodes"], 3)) for b, q in bodies.items()}
        self.v = {b: np.zeros((q["nodes"], 3)) for b, q in bodies.items()}

    def node_counts(self):
        return {b: q["nodes"] for b, q in self.p.items()}

    def state(self):
        out = {}
        for b in self.p:
            s = BodyState.at_rest(self.anchor[b] + self.u[b])
            s.velocity[:] = self.v[b]
            out[b] = s
        return out

    def advance(self, t, dt, loads):
        for b, q in self.p.items():
            h = dt / q["substeps"]
            for _ in range(q["substeps"]):
                self.v[b] += h * (loads[b].force - q["stiffness"] * self.u[b]) / q["mass"]
                self.u[b] += h * self.v[b]
            if not np.isfinite(self.u[b]).all():
                raise BackendError(f"body {b!r}: non-finite state at t = {t + dt:.6g} s")

    def save_state(self):
        return {b: (self.u[b].copy(), self.v[b].copy()) for b in self.p}

    def restore_state(self, token):
        for b, (u, v) in token.items():
            self.u[b], self.v[b] = u.copy(), v.copy()
