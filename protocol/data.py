"""The data that crosses the fluid-structure interface, per body, per window.

Both directions are plain arrays of float64 with one row per interface node:
forces flow from the first participant (the fluid) to the second (the structure),
states flow back. Quaternions are stored (w, x, y, z) and rotate body-frame vectors
into the global frame. Units: SI (N, N m, m, m/s, rad/s).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Field name -> number of columns. Order is the wire order.
LOAD_FIELDS = {"force": 3, "moment": 3}
STATE_FIELDS = {"position": 3, "orientation": 4, "velocity": 3, "angular_velocity": 3}


@dataclass
class NodalLoads:
    """External loads on each node: force [n, 3] in N and moment [n, 3] in N m, global frame."""

    force: np.ndarray
    moment: np.ndarray

    @classmethod
    def zeros(cls, nodes: int) -> "NodalLoads":
        return cls(np.zeros((nodes, 3)), np.zeros((nodes, 3)))

    def as_arrays(self) -> dict[str, np.ndarray]:
        return {"force": self.force, "moment": self.moment}


@dataclass
class BodyState:
    """Kinematic state of each node, global frame.

    position [n, 3] m, orientation [n, 4] unit quaternion (w, x, y, z),
    velocity [n, 3] m/s, angular_velocity [n, 3] rad/s (global frame).
    """

    position: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray

    @classmethod
    def at_rest(cls, position: np.ndarray) -> "BodyState":
        n = len(position)
        q = np.zeros((n, 4))
        q[:, 0] = 1.0
        return cls(np.asarray(position, float).copy(), q, np.zeros((n, 3)), np.zeros((n, 3)))

    def as_arrays(self) -> dict[str, np.ndarray]:
        return {"position": self.position, "orientation": self.orientation,
                "velocity": self.velocity, "angular_velocity": self.angular_velocity}

    def copy(self) -> "BodyState":
        return BodyState(**{k: v.copy() for k, v in self.as_arrays().items()})
