"""The load participant's loop: prescribed loads out, the body's state in (and recorded)."""
from __future__ import annotations

import numpy as np

from protocol.data import NodalLoads

from .section import loaded_bodies, validate_section


def solve(p, section: dict) -> None:
    s = validate_section(section, p.name, "the case section sent by the broker")
    bodies, n, idx = loaded_bodies(s), s["nodes"], s["node_index"]
    force, moment = np.array(s["force"]), np.array(s["moment"])

    def loads_at(t: float) -> NodalLoads:
        ramp = 1.0 if s["ramp_time"] == 0 else min(1.0, t / s["ramp_time"])
        loads = NodalLoads.zeros(n)
        loads.force[idx] = ramp * force
        loads.moment[idx] = ramp * moment
        return loads

    for body in bodies:
        p.write(body, loads_at(0.0))
    name = p.name
    p.initialize(bodies={body: n for body in bodies},
                 outputs={f"participants/{name}/time": (), f"participants/{name}/force": (3,)})
    while p.is_coupling_ongoing():
        dt = min(s["window"], p.max_window_size())
        loads = loads_at(p.time + dt)   # the load at the window's end, held over the window
        for body in bodies:
            p.write(body, loads)
        p.record(f"participants/{name}/time", p.time + dt)
        p.record(f"participants/{name}/force", loads.force[idx])
        p.advance(dt)


def main(args) -> int:
    from protocol.runner import node_main
    return node_main("load", solve, args)
