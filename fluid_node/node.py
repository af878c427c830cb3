"""The fluid node process: the SPH solver behind a Participant.

One coupling window is one fluid time step, sized by the solver's stability limit and
clipped to the end time. A scene without bodies runs alone (no structure process, no
coupling data). Outputs, sampled at the section's probe_rate (Hz), written by the broker to
results.h5: probes/time [s], probes/<name> (pressure Pa, velocity m/s, elevation m) and
fluid/{time, particles, lost, rho_min, rho_max, v_max, extent_max}.
"""
from __future__ import annotations

import time

import numpy as np

from .section import validate_section


def solve(p, section: dict) -> None:
    from .sph import FluidSolver

    section = validate_section(section, p.name, "the case section sent by the broker")
    solver_section = {k: v for k, v in section.items() if k != "node"}
    t0 = time.perf_counter()
    solver = FluidSolver(solver_section, origin=f"[{p.name}]")
    setup_s = time.perf_counter() - t0
    dim = section["dimensions"]
    layout = solver.probe_layout()
    outputs = {"probes/time": ()} if layout else {}
    outputs.update({f"probes/{name}": shape for name, shape in layout.items()})
    outputs.update({f"fluid/{k}": () for k in ("time", "particles", "lost", "rho_min",
                                               "rho_max", "v_max")})
    outputs["fluid/extent_max"] = (dim,)
    counts = solver.particle_counts()
    print(f"fluid: {counts['fluid']} fluid and {counts['boundary']} boundary particles, "
          f"set up (with Numba compile or cache load) in {setup_s:.1f} s", flush=True)
    p.initialize(bodies={}, outputs=outputs)

    def sample():
        if layout:
            p.record("probes/time", solver.time)
            for name, value in solver.sample_probes().items():
                p.record(f"probes/{name}", value)
        d = solver.diagnostics()
        p.record("fluid/time", solver.time)
        p.record("fluid/particles", d["particles"])
        p.record("fluid/lost", d["lost"])
        for k in ("rho_min", "rho_max", "v_max"):
            p.record(f"fluid/{k}", d[k] if d[k] is not None else np.nan)
        p.record("fluid/extent_max", solver.fluid_positions().max(axis=0))

    while p.is_coupling_ongoing():
        dt = min(solver.stable_dt(), p.max_window_size())
        last_window = dt >= p.max_window_size()
        solver.step(dt)
        if solver.probes_due() or last_window:
            sample()
        p.advance(dt)


def main(args) -> int:
    from protocol.runner import node_main
    return node_main("fluid", solve, args)
