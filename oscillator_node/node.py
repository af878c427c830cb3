"""The oscillator participant's solver loop.

Mass 1 obeys m1 a1 + (k1 + n k12) u1 = k12 sum_j u2_j, with u2_j the displacement of
partner j (one of n, each a body of a structure participant) at the end of the window as
read from the coupling; trapezoidal rule, implicit in u1. It writes the
force on each partner, k12 (u1 - u2_j), along x. At convergence of an implicit scheme the pair
is exactly the monolithic trapezoidal discretisation of the two-mass system.
"""
from __future__ import annotations

import numpy as np

from protocol.data import NodalLoads

from .section import partner_bodies, validate_section


def solve(p, section: dict) -> None:
    s = validate_section(section, p.name, "the case section sent by the broker")
    m, k1, k12 = s["mass"], s["stiffness"], s["coupling_stiffness"]
    partners = partner_bodies(s)
    anchor = np.array(s["partner_anchor"])
    u, v = s["displacement"], s["velocity"]
    k_all = k1 + k12 * len(partners)

    def partner_u(read) -> dict[str, float]:
        return {b: float(read(b, "position")[0, 0] - anchor[0]) for b in partners}

    def load(u1, u2) -> NodalLoads:
        loads = NodalLoads.zeros(1)
        loads.force[0, 0] = k12 * (u1 - u2)
        return loads

    outputs = {f"participants/{p.name}/time": (), f"participants/{p.name}/displacement": (),
               f"participants/{p.name}/velocity": ()}
    p.initialize(bodies={b: 1 for b in partners}, outputs=outputs)
    u2 = partner_u(p.read_initial)
    for b in partners:
        p.write_initial(b, load(u, u2[b]))
    a = (-k_all * u + k12 * sum(u2.values())) / m
    pattern, n = s["window_pattern"], 0
    saved = None
    while p.is_coupling_ongoing():
        if p.requires_writing_checkpoint():
            saved = (u, v, a, n)
        dt = p.max_window_size() if p.repeating else \
            min(s["window"] * pattern[n % len(pattern)], p.max_window_size())
        u2_end = partner_u(p.read)
        keff = k_all + 4 * m / dt ** 2
        u_new = (k12 * sum(u2_end.values()) + m * (4 * u / dt ** 2 + 4 * v / dt + a)) / keff
        v_new = 2 * (u_new - u) / dt - v
        a_new = 4 * (u_new - u) / dt ** 2 - 4 * v / dt - a
        for b in partners:
            p.write(b, load(u_new, u2_end[b]))
        p.record(f"participants/{p.name}/time", p.time + dt)
        p.record(f"participants/{p.name}/displacement", u_new)
        p.record(f"participants/{p.name}/velocity", v_new)
        p.advance(dt)
        if p.requires_reading_checkpoint():
            u, v, a, n = saved
        else:
            u, v, a, n = u_new, v_new, a_new, n + 1


def main(args) -> int:
    from protocol.runner import node_main
    return node_main("oscillator", solve, args)
