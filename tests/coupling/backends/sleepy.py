"""A point mass that stops answering: its advance() sleeps once it reaches `hang_at` s.

It is the user backend that blocks (a solver stuck in a linear solve, a licence server that
does not answer): the run must be stopped by the watchdog, naming this process.
"""
from __future__ import annotations

import time

from protocol.data import BodyState
from protocol.schema import Table, optional
from structure_node.backend import StructureBackend


class Sleepy(StructureBackend):
    BODY = Table({
        "hang_at": optional(float, 0.5, "simulated time at which advance() starts to sleep",
                            unit="s"),
    })

    def __init__(self, bodies, gravity=(0.0, 0.0, 0.0)):
        self.p = bodies
        self.x = {b: BodyState.at_rest([[0.0, 0.0, 0.0]]) for b in bodies}

    def node_counts(self):
        return {b: 1 for b in self.p}

    def state(self):
        return self.x

    def advance(self, t, dt, loads):
        if t >= min(q["hang_at"] for q in self.p.values()):
            time.sleep(3600)

    def save_state(self):
        return None

    def restore_state(self, token):
        pass
