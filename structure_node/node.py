"""The structure node process: one Participant serving every body of one backend.

Loop per window (the preCICE verbs): checkpoint if asked, read the loads, advance the
backend over the window with its own substeps, write the new state, record outputs.
Outputs per body, written by the broker to results.h5 under bodies/<name>/:
time (window end, s), node_position [nodes, 3] (m), node_velocity [nodes, 3] (m/s),
tip_position [3] (the last node's position, m), force [3] (total load received in the
window, the sum over nodes: in FSI the total hydrodynamic force, N).

Rows are written every window, or at the section's output_rate (Hz): one window FSI runs
have one window per fluid step, far more rows than anyone plots. See `OutputSchedule`.
"""
from __future__ import annotations

import numpy as np

from protocol.participant import CouplingError

from .backend import BackendError
from .backends import backend_class
from .section import validate_section


class OutputSchedule:
    """Which windows write rows: with rate 0, every window; otherwise the first window, the
    first window ending at or after each multiple of 1/rate (the fluid's probe grid, so both
    sample the same windows at the same rate), and the last window.

    `due` may be asked on every iteration of a repeated (serial-implicit) window: only
    `advance`, called once the window converged, moves the schedule on.
    """

    def __init__(self, rate: float, end_time: float):
        self.interval = 1.0 / rate if rate > 0 else 0.0
        self.end_time = end_time
        self.next = 0.0     # the first window is always due

    def due(self, t_end: float, dt: float) -> bool:
        if self.interval == 0.0:
            return True
        last = self.end_time - t_end <= 1e-9 * dt   # the Participant snaps this to the end
        return last or t_end >= self.next * (1 - 1e-12)

    def advance(self, t_end: float) -> None:
        """A row was written for the converged window ending at t_end."""
        if self.interval > 0.0:
            k = int(t_end * (1 + 1e-12) // self.interval) + 1
            self.next = k * self.interval


def solve(p, section: dict) -> None:
    section = validate_section(section, p.name, "the case section sent by the broker")
    cls = backend_class(section["backend"], f"{p.name}.backend")
    # The section-level `fmu` (one FMU for every body) is the FMU backend's own argument.
    extra = {}
    if section["backend"] in ("native", "fmu"):   # so their errors name the real case keys
        extra = {"where": f"{p.name}.bodies", "origin": "the case"}
    if section["backend"] == "fmu":   # the section-level fmu: one FMU for every body
        extra["fmu"] = section["fmu"]
    backend = cls(section["bodies"], tuple(section["gravity"]), **extra)
    if p.implicit and not backend.can_checkpoint:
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
        outputs[f"bodies/{body}/tip_position"] = (3,)
        outputs[f"bodies/{body}/force"] = (3,)
    p.initialize(bodies=counts, outputs=outputs)
    backend.set_initial_loads({b: p.read_initial(b) for b in counts})
    checkpoint = None
    schedule = OutputSchedule(section["output_rate"], p.end_time)
    try:
        while p.is_coupling_ongoing():
            if p.requires_writing_checkpoint():
                checkpoint = backend.save_state()
            dt = p.max_window_size()
            loads = {b: p.read(b) for b in counts}
            try:
                backend.advance(p.time, dt, loads)
            except BackendError as e:
                if not p.coupled:
                    raise
                # a structure that fails under a coupled load is, most often, being driven
                # by an unstable exchange: say so
                raise BackendError(f"{e}; in a coupled run this is often a coupling "
                                   f"instability (a light structure under explicit coupling):"
                                   f" try coupling.scheme = \"serial-implicit\" or a smaller "
                                   f"window") from None
            t_end, window = p.time + dt, p.window_index
            due = schedule.due(t_end, dt)
            for body, st in backend.state().items():
                p.write(body, st)
                if due:   # kept by the Participant only if the window converges
                    p.record(f"bodies/{body}/time", t_end)
                    p.record(f"bodies/{body}/node_position", st.position)
                    p.record(f"bodies/{body}/node_velocity", st.velocity)
                    p.record(f"bodies/{body}/tip_position", st.position[-1])
                    p.record(f"bodies/{body}/force", np.sum(loads[body].force, axis=0))
            p.advance(dt)
            if due and p.window_index > window:   # converged: the row was kept
                schedule.advance(t_end)
            if p.requires_reading_checkpoint():
                backend.restore_state(checkpoint)
    finally:
        backend.finalize()


def main(args) -> int:
    from protocol.runner import node_main
    return node_main("structure", solve, args)
