"""The fluid node process: the SPH solver behind a Participant, with the coupled bodies'
dummy envelopes (fluid_node.envelope) as moving boundary particles, or, for bodies with
model = "morison", their Morison line loads (fluid_node.morison) and the reaction on the
fluid.

Each coupling window: place every envelope from the body state the structure sent (the
state at the window's start: the DualSPHysics-Chrono order), advance the fluid over the
window (one SPH step by default; with a fixed `coupling.window`, as many steps as fit, the
loads then being the time average over them), gather the per-particle fluid forces into
nodal loads and send them. Implicit schemes repeat a window from a checkpoint of the fluid.
A scene without bodies runs alone (no structure process, no coupling data).

Outputs, sampled at the section's probe_rate (Hz), written by the broker to results.h5:
probes/time [s], probes/<name> (pressure Pa, velocity m/s, elevation m),
fluid/{time, particles, lost, rho_min, rho_max, v_max, extent_max}, with a wavemaker
fluid/wavemaker/{position, velocity, force} and, per body, fluid/bodies/<name>/force [3]
(N: the total the structure receives in that window) and interface_energy [2] (J); with
output.particles, particle snapshots particles/{time, count, position, kind, <fields>}.
"""
from __future__ import annotations

import math
import time

import numpy as np

from protocol.messages import RAGGED
from protocol.participant import CouplingError

from .section import validate_section

# windows before the interface-energy check may stop a run (the first ones exchange little)
ENERGY_WINDOWS = 100


def divergence_hint(bodies) -> str:
    """A fluid that blows up next to a light flexible body is, most often, the added-mass
    instability of explicit partitioned coupling; say so."""
    return (f"; next to the coupled bodies {sorted(bodies)} the likely cause is the added-mass "
            f"instability of explicit coupling with a light structure: use coupling.scheme = "
            f"\"serial-implicit\", a smaller window or a denser structure")


class Snapshots:
    """Particle snapshots (output.particles): every particle's position and kind and the
    fields asked for, at the end of the first window, of the first window at or after each
    multiple of 1 / rate, and of the last window. Records are ragged (a snapshot has as many
    rows as particles; particles leaving the domain are removed) and go to the broker in a
    report of their own (protocol.participant.record)."""

    def __init__(self, rate: float, fields):
        self.rate, self.fields = float(rate), list(fields)

    @classmethod
    def from_config(cls, config: dict) -> "Snapshots":
        snap = (config.get("output") or {}).get("particles") or {}
        return cls(snap.get("rate", 0.0), snap.get("fields", ()))

    def outputs(self) -> dict:
        if self.rate <= 0:
            return {}
        out = {"particles/time": (), "particles/count": (), "particles/position": (RAGGED, 3),
               "particles/kind": (RAGGED,)}
        out.update({f"particles/{f}": (RAGGED, 3) if f == "velocity" else (RAGGED,)
                    for f in self.fields})
        return out

    def due(self, t0: float, t1: float, first: bool) -> bool:
        """Whether the window from t0 to t1 takes a snapshot (the last window is the
        caller's to add). A function of the window alone, so that an implicit window
        repeated from its checkpoint decides as the first time."""
        if self.rate <= 0:
            return False
        return first or math.floor(t1 * self.rate + 1e-9) > math.floor(t0 * self.rate + 1e-9)

    def record(self, p, solver) -> None:
        if self.rate <= 0:
            return
        snap = solver.snapshot(self.fields)
        p.record("particles/time", solver.time)
        p.record("particles/count", len(snap["kind"]))
        for k, v in snap.items():
            p.record(f"particles/{k}", v)


class _Body:
    """One coupled body: its envelope, the forces accumulated over the window, and the
    energy the partitioned exchange creates at the interface.

    The fluid moves the envelope with the velocity v_k of the state it read and sends loads
    F_k; the structure then moves its nodes by x_k+1 - x_k. The fluid gave F_k . v_k dt, the
    structure took F_k . (x_k+1 - x_k): the difference is energy created (or destroyed) by
    the coupling alone. Stable coupling keeps it a small fraction of the energy exchanged;
    the added-mass instability of a light structure feeds on it."""

    def __init__(self, name, envelope=None, morison=None):
        self.name, self.envelope, self.morison = name, envelope, morison
        self.state = None
        self.positions = None
        self.loads = None       # a Morison body's loads for the current window
        self.impulse = np.zeros((envelope.n_particles if envelope else 0, 3))
        self.sent_total = np.zeros(3)
        self.created = 0.0      # J (J per metre of depth x width in 2-D: what the beam gets)
        self.exchanged = 0.0    # J, sum of |F . dx| over the windows
        self.windows = 0
        self._sent = None       # (x_k, v used by the fluid, F_k, dt) of the last window sent
        self.start = None       # (state, particle positions, ghost offsets) at the window's start

    def sent(self, force, dt) -> None:
        """The loads just sent for a window of dt, with the motion the fluid gave the body."""
        self._sent = (self.state.position, self.node_velocity, force, dt)

    def account(self, state) -> None:
        if self._sent is None:
            return
        x, v, force, dt = self._sent
        dx = state.position - x
        self.created += float(np.sum(force * (dx - v * dt)))
        self.exchanged += float(np.abs(np.sum(force * dx, axis=1)).sum())
        self.windows += 1
        self._sent = None

    def check_energy(self, limit: float, t: float, floor: float) -> None:
        """Stop a run whose coupling creates energy: more than `limit` of the energy
        exchanged, once ENERGY_WINDOWS windows and `floor` joules (below: round-off of a
        body at rest) have made the measure meaningful."""
        if limit <= 0 or self.windows < ENERGY_WINDOWS or self.created <= floor:
            return
        if self.created > limit * self.exchanged:
            raise CouplingError(
                f"coupling unstable at t = {t:.6g} s: the exchange with the structure created "
                f"{self.created:.3g} J on body {self.name!r}, {self.created / self.exchanged:.0%} "
                f"of the {self.exchanged:.3g} J exchanged (limit {limit:.0%}, "
                f"bodies.{self.name}.energy_limit); the likely cause is the added-mass "
                f"instability of explicit coupling with a light structure: use coupling.scheme "
                f"= \"serial-implicit\", a smaller window or a denser structure")


def solve(p, section: dict) -> None:
    from .envelope import Envelope
    from .morison import MorisonBody
    from .sph import FluidDivergence, FluidSolver

    section = validate_section(section, p.name, "the case section sent by the broker")
    body_cfg = section["bodies"]
    solver_section = {k: v for k, v in section.items() if k not in ("node", "bodies")}
    dim = section["dimensions"]
    outputs = {}
    # The solver is built after initialize(): the envelopes need the bodies' rest state,
    # which the structure sends with its initial data. Output shapes that depend on the
    # particle set (probes) are declared from the section alone.
    probes = section["probes"]
    if probes:
        outputs["probes/time"] = ()
    for name, pr in probes.items():
        outputs[f"probes/{name}"] = (dim,) if pr["kind"] == "velocity" else ()
    outputs.update({f"fluid/{k}": () for k in ("time", "particles", "lost", "rho_min",
                                               "rho_max", "v_max")})
    outputs["fluid/extent_max"] = (dim,)
    wavemaker = section.get("wavemaker") is not None
    if wavemaker:
        outputs.update({"fluid/wavemaker/position": (), "fluid/wavemaker/velocity": (),
                        "fluid/wavemaker/force": (dim,)})
    for name in body_cfg:
        outputs[f"fluid/bodies/{name}/force"] = (3,)
        outputs[f"fluid/bodies/{name}/interface_energy"] = (2,)
    snapshots = Snapshots.from_config(p.config)
    outputs.update(snapshots.outputs())
    p.initialize(bodies={name: None for name in body_cfg}, outputs=outputs)

    t0 = time.perf_counter()
    bodies = {}
    for name, cfg in body_cfg.items():
        rest = p.read_initial(name)
        where = f"{p.name}.bodies.{name}"
        if cfg["model"] == "morison":
            bodies[name] = _Body(name, morison=MorisonBody(
                name, rest, dim=dim, rho=section["rho0"], width=cfg["width"],
                drag_coefficient=cfg["drag_coefficient"],
                added_mass_coefficient=cfg["added_mass_coefficient"],
                friction_coefficient=cfg["friction_coefficient"], spacing=cfg["spacing"],
                acceleration_window=cfg["acceleration_window"], where=where))
            continue
        env = Envelope(name, rest, dp=section["dp"], dim=dim, width=cfg["width"],
                       layers=cfg["layers"], width_axis=cfg["width_axis"] or None,
                       block_lateral=cfg["block_lateral"], block_axial=cfg["block_axial"],
                       where=where)
        bodies[name] = _Body(name, env)
    enveloped = {n: b for n, b in bodies.items() if b.envelope is not None}
    lines = {n: b for n, b in bodies.items() if b.morison is not None}
    pressure = next((c["pressure"] for c in body_cfg.values() if c["model"] == "envelope"),
                    "full")
    solver = FluidSolver(solver_section, origin=f"[{p.name}]",
                         bodies={n: b.envelope.place(p.read_initial(n))[0]
                                 for n, b in enveloped.items()}, body_pressure=pressure,
                         mdbc_bodies=[n for n in enveloped if body_cfg[n]["boundary"] == "mdbc"],
                         point_forces=any(b.morison.spacing > 0 for b in lines.values()))
    setup_s = time.perf_counter() - t0
    counts = solver.particle_counts()
    print(f"fluid: {counts['fluid']} fluid, {counts['boundary']} boundary and "
          f"{counts['body']} body particles, set up (with Numba compile or cache load) in "
          f"{setup_s:.1f} s", flush=True)
    for note in solver.notes:
        print(f"fluid: {note}", flush=True)

    # The beams have no contact: a body bent into a wall would pass through it. Stop then,
    # rather than write what follows. Nodes that start next to a wall (the clamped base
    # on its box) are not checked.
    from scipy.spatial import cKDTree
    walls = solver.wall_positions()
    wall_tree = cKDTree(walls) if len(walls) else None
    reach = 0.5 * section["dp"]
    for b in bodies.values():
        rest_nodes = p.read_initial(b.name).position
        near = wall_tree.query(rest_nodes)[0] < 2.0 * section["dp"] if wall_tree else \
            np.zeros(len(rest_nodes), bool)
        b.free_nodes = np.nonzero(~near)[0]

    def check_walls(b):
        if wall_tree is None or not len(b.free_nodes):
            return
        d, _ = wall_tree.query(b.state.position[b.free_nodes])
        if d.min() < reach:
            node = int(b.free_nodes[d.argmin()])
            raise CouplingError(
                f"body {b.name!r} runs into a fixed wall at t = {solver.time:.6g} s (node "
                f"{node} within {d.min():.3g} m of a wall particle): the structure has no "
                f"contact, so what would follow is not physical")

    def place(state_of, window=0.0, repeat=False):
        """Envelopes from the structure's state. A new window starts from the state read
        (moving on with its velocity, the explicit predictor); an implicit repetition
        starts again from that state and moves towards the structure's latest end-of-window
        iterate, so at convergence the fluid saw the motion the structure made."""
        for b in bodies.values():
            st = state_of(b.name)
            if not repeat:
                b.state, b.node_velocity = st, st.velocity
                pos = vel = ghosts = None
                if b.envelope is not None:
                    pos, vel = b.envelope.place(st)
                    if b.name in solver.mdbc_bodies:
                        ghosts = b.envelope.ghost_offsets(st)
                b.start = (st, pos, ghosts)
            else:
                st0, pos, ghosts = b.start
                b.state = st0
                b.node_velocity = (st.position - st0.position) / window
                if b.envelope is not None:
                    vel = (b.envelope.place(st)[0] - pos) / window
            if b.envelope is not None:   # a Morison body has nothing to place
                solver.set_body_motion(b.name, pos, vel, ghosts)
                b.positions = pos
        if lines:
            line_loads()

    def line_loads():
        """The Morison bodies' loads for the window starting now (from the fluid as it is
        and the state just read), and their reaction on the fluid over the window."""
        points, forces = [], []
        for b in lines.values():
            b.loads = b.morison.loads(b.state, b.node_velocity, solver.time,
                                      solver.sample_velocity)
            if b.morison.spacing > 0:
                x, f = b.morison.reaction()
                points.append(x)
                forces.append(f)
        if points:
            solver.set_point_forces(np.concatenate(points), np.concatenate(forces))

    def send_loads(forces_of, write, dt=0.0):
        for b in bodies.values():
            loads = (b.loads if b.morison is not None
                     else b.envelope.gather(forces_of(b), b.positions, b.state))
            b.sent_total = loads.force.sum(axis=0)
            write(b.name, loads)
            # window 0 is left out: a structure may start from a state it computed after
            # the initial exchange (initial = "static"), a jump that is not the coupling's
            if dt > 0 and p.window_index > 0:
                b.sent(loads.force, dt)

    if bodies:   # the loads at the start time, from the fluid at rest around the bodies
        place(p.read_initial)
        if enveloped:
            solver.evaluate_body_forces()
        send_loads(lambda b: solver.body_forces(b.name), p.write_initial)

    def sample():
        if probes:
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
        if wavemaker:
            for k, v in solver.wavemaker_state().items():
                p.record(f"fluid/wavemaker/{k}", v)
        for b in bodies.values():
            p.record(f"fluid/bodies/{b.name}/force", b.sent_total)
            p.record(f"fluid/bodies/{b.name}/interface_energy", (b.created, b.exchanged))

    g = float(np.linalg.norm(section["gravity"])) or 9.81

    def energy_floor(b):
        # 1 % of the work of lifting one fluid particle by dp (times the span in 2-D):
        # created energy below it is round-off around a body at rest, not an instability
        w = body_cfg[b.name]["width"] if dim == 2 else 1.0
        return 0.01 * section["rho0"] * g * section["dp"] ** (dim + 1) * w

    fixed = p.fixed_window > 0
    end_time = p.end_time
    checkpoint = None
    try:
        while p.is_coupling_ongoing():
            if p.requires_writing_checkpoint():
                checkpoint = solver.save_state()
            window = p.max_window_size()   # a repeated (implicit) window keeps its size
            if bodies:
                if not p.repeating:
                    for b in bodies.values():
                        b.account(p.read(b.name))
                        b.check_energy(body_cfg[b.name]["energy_limit"], solver.time,
                                       energy_floor(b))
                place(p.read, window, repeat=p.repeating)
                if not p.repeating:
                    for b in bodies.values():
                        check_walls(b)
            t_start = solver.time
            finisher = None
            if not fixed:
                # one SPH step per window, clipped to the end time
                dt = window if p.repeating else min(solver.stable_dt(), window)
                last_window = dt >= p.max_window_size()
                solver.begin_step(dt)
                for b in enveloped.values():
                    b.impulse[:] = solver.body_forces(b.name)
                window = dt
                if bodies and not last_window and not solver.probes_due_at(t_start + dt) \
                        and not snapshots.due(t_start, t_start + dt, p.window_index == 0):
                    # The loads are known at mid-step: send them, and let the rest of the
                    # step (corrector, checks, binning; GIL released) run while the
                    # structure computes, instead of waiting idle for its answer.
                    finisher = solver.finish_step
                else:
                    solver.finish_step()
            else:
                # several SPH steps fill the fixed window; the loads are their time average
                # (a Morison body's loads are those of the window's start)
                for b in enveloped.values():
                    b.impulse[:] = 0.0
                t_end = t_start + window
                while t_end - solver.time > 1e-12 * max(1.0, t_end):
                    dt = min(solver.stable_dt(), t_end - solver.time)
                    solver.step(dt)
                    for b in enveloped.values():
                        b.impulse += dt * solver.body_forces(b.name)
                elapsed = solver.time - t_start
                for b in enveloped.values():
                    if elapsed > 0:
                        b.impulse /= elapsed
                    else:   # a window within 1e-12 t of its end (rounding): no SPH step
                        b.impulse[:] = solver.body_forces(b.name)
            if bodies:
                send_loads(lambda b: b.impulse, p.write, window)
            if finisher is None:
                # the window that reaches the end time (with a fixed coupling.window every
                # window is as large as max_window_size(), so that is no test of the last)
                last_window = end_time - solver.time <= 1e-9 * max(1.0, end_time)
                if solver.probes_due() or last_window:
                    sample()
                if last_window or snapshots.due(t_start, solver.time, p.window_index == 0):
                    snapshots.record(p, solver)
                p.advance(window)
            else:
                p.advance(window, meanwhile=finisher)
            if p.requires_reading_checkpoint():
                solver.restore_state(checkpoint)
    except FluidDivergence as e:
        if not bodies:
            raise
        raise CouplingError(f"{e}{divergence_hint(bodies)}") from None


def main(args) -> int:
    from protocol.runner import node_main
    return node_main("fluid", solve, args)
