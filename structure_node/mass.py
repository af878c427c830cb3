"""A point mass on a linear spring and damper: the simplest structure backend.

Each body is one node: m a + c v + k (x - anchor) = F, integrated with the trapezoidal rule
(Newmark beta = 1/4, gamma = 1/2: unconditionally stable, second order, energy-conserving
when c = 0). Loads are held at their window value over the window, so with one substep per
window the coupled result equals the monolithic trapezoidal solution. It is the structure
side of the partitioned-oscillator proof and a template for user backends.
"""
from __future__ import annotations

import numpy as np

from protocol.data import BodyState, NodalLoads
from protocol.schema import Table, non_negative, optional, positive, required

from .backend import BackendError, StructureBackend

BODY = Table({
    "mass": required(float, "mass", unit="kg", check=positive, expect="positive"),
    "stiffness": required(float, "spring to the anchor", unit="N/m", check=non_negative,
                          expect="zero or positive"),
    "damping": optional(float, 0.0, "dashpot to the anchor", unit="N s/m", check=non_negative,
                        expect="zero or positive"),
    "anchor": optional(list, [0.0, 0.0, 0.0], "rest position", unit="m", item=float, length=3),
    "displacement": optional(list, [0.0, 0.0, 0.0], "initial displacement from the anchor",
                             unit="m", item=float, length=3),
    "velocity": optional(list, [0.0, 0.0, 0.0], "initial velocity", unit="m/s", item=float,
                         length=3),
    "substeps": optional(int, 1, "trapezoidal steps per coupling window", check=positive,
                         expect="positive"),
    "gravity": optional(bool, False, "apply the section's gravity to this mass"),
})


class MassSpringBackend(StructureBackend):
    BODY = BODY

    def __init__(self, bodies: dict[str, dict], gravity=(0.0, 0.0, 0.0)):
        self.params = bodies
        self.gravity = np.asarray(gravity, float)
        self.u = {b: np.array(p["displacement"], float) for b, p in bodies.items()}
        self.v = {b: np.array(p["velocity"], float) for b, p in bodies.items()}
        self.a = {b: self._acceleration(b, self.u[b], self.v[b], np.zeros(3)) for b in bodies}

    def _weight(self, b):
        p = self.params[b]
        return p["mass"] * self.gravity if p["gravity"] else np.zeros(3)

    def _acceleration(self, b, u, v, f):
        p = self.params[b]
        return (f + self._weight(b) - p["stiffness"] * u - p["damping"] * v) / p["mass"]

    def set_initial_loads(self, loads: dict[str, NodalLoads]) -> None:
        for b in self.params:
            self.a[b] = self._acceleration(b, self.u[b], self.v[b], loads[b].force[0])

    def node_counts(self):
        return {b: 1 for b in self.params}

    def state(self):
        return {b: BodyState(
            position=(np.array(p["anchor"]) + self.u[b])[None, :],
            orientation=np.array([[1.0, 0.0, 0.0, 0.0]]),
            velocity=self.v[b][None, :].copy(),
            angular_velocity=np.zeros((1, 3))) for b, p in self.params.items()}

    def advance(self, t, dt, loads):
        for b, p in self.params.items():
            m, c, k = p["mass"], p["damping"], p["stiffness"]
            f = loads[b].force[0] + self._weight(b)
            h = dt / p["substeps"]
            u, v, a = self.u[b], self.v[b], self.a[b]
            # Trapezoidal rule solved for the new displacement (effective stiffness form).
            keff = k + 2 * c / h + 4 * m / h ** 2
            for _ in range(p["substeps"]):
                rhs = f + m * (4 * u / h ** 2 + 4 * v / h + a) + c * (2 * u / h + v)
                u_new = rhs / keff
                v_new = 2 * (u_new - u) / h - v
                a = 4 * (u_new - u) / h ** 2 - 4 * v / h - a
                u, v = u_new, v_new
            if not (np.isfinite(u).all() and np.isfinite(v).all()):
                raise BackendError(f"body {b!r}: non-finite state at t = {t + dt:.6g} s")
            self.u[b], self.v[b], self.a[b] = u, v, a

    def save_state(self):
        return {b: (self.u[b].copy(), self.v[b].copy(), self.a[b].copy()) for b in self.params}

    def restore_state(self, token):
        for b, (u, v, a) in token.items():
            self.u[b], self.v[b], self.a[b] = u.copy(), v.copy(), a.copy()
