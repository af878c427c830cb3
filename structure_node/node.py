"""The structure node process: one Participant serving every body of one backend.

Loop per window (the preCICE verbs): checkpoint if asked, read the loads, advance the
backend over the window with its own substeps, write the new state, record outputs.
Outputs per body, written by the broker to results.h5 under bodies/<name>/:
time (window end, s), node_position [nodes, 3] (m), node_velocity [nodes, 3] (m/s),
force [3] (total applied load, N).
"""
from __future__ import annotations

import numpy as np

from protocol.participant import CouplingError

from .backends import backend_class
from .section import validate_section


def solve(p, section: dict) -> None:
    section = validate_section(section, p.name, "the case section sent by the broker")
    cls = backend_class(section["backend"], f"{p.name}.backend")
    # The section-level `fmu` (one FMU for every body) is the FMU backend's own argument.
    extra = {"fmu": section["fmu"]} if section["backend"] == "fmu" else {}
    if section["backend"] == "native":   # so its errors name the real case keys
        extra = {"where": f"{p.name}.bodies", "origin": "the case"}
    backend = cls(section["bodies"], tuple(section["gravity"]), **extra)
    if p.settings.implicit and not backend.can_checkpoint:
        raise CouplingError(f"{p.name}: backend {section['backend']!r} cannot save and restore "
                            f"its state, so the serial-implicit scheme cannot repeat windows; "
                            f"use serial-explicit or parallel-explicit")
    counts = backend.node_counts()
    for body, st in backend.state().items():
        p.write(body, st)
    outputs = {}
    for body, n in counts.items():
        outputs[f"bodies/{body}/time"] = ()
        outputs[f"bodies/{body}/node_position"] = (n, 3)
        outputs[f"bodies/{body}/node_velocity"] = (n, 3)
        outputs[f"bodies/{body}/force"] = (3,)
    p.initialize(bodies=counts, outputs=outputs)
    backend.set_initial_loads({b: p.read_initial(b) for b in counts})
    checkpoint = None
    try:
        while p.is_coupling_ongoing():
            if p.requires_writing_checkpoint():
                checkpoint = backend.save_state()
            dt = p.window_size()
            loads = {b: p.read(b) for b in counts}
            backend.advance(p.t, dt, loads)
            for body, st in backend.state().items():
                p.write(body, st)
                p.record(f"bodies/{body}/time", p.t + dt)
                p.record(f"bodies/{body}/node_position", st.position)
                p.record(f"bodies/{body}/node_velocity", st.velocity)
                p.record(f"bodies/{body}/force", np.sum(loads[body].force, axis=0))
            p.advance(dt)
            if p.requires_reading_checkpoint():
                backend.restore_state(checkpoint)
    finally:
        backend.finalize()


def main(args) -> int:
    from protocol.runner import node_main
    return node_main("structure", solve, args)
