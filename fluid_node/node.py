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

from protocol.data import NodalLoads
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


class CoupledBody:
    """What every coupled body shares, whatever its model: the state read at the window's
    start, the loads sent, and the energy the partitioned exchange creates at its interface.

    The fluid moves the body with the velocity v_k of the state it read and sends loads
    F_k; the structure then moves its nodes by x_k+1 - x_k. The fluid gave F_k . v_k dt, the
    structure took F_k . (x_k+1 - x_k): the difference is energy created (or destroyed) by
    the coupling alone. Stable coupling keeps it a small fraction of the energy exchanged;
    the added-mass instability of a light structure feeds on it."""

    def __init__(self, name: str, cfg: dict):
        self.name, self.cfg = name, cfg
        self.state = None
        self.node_velocity = None
        self.free_nodes = np.zeros(0, int)   # nodes checked against the walls
        self.sent_total = np.zeros(3)
        self.created = 0.0      # J (J per metre of depth x width in 2-D: what the beam gets)
        self.exchanged = 0.0    # J, sum of |F . dx| over the windows
        self.windows = 0
        self._sent = None       # (x_k, v used by the fluid, F_k, dt) of the last window sent
        self._start = None      # the state of the window's start (implicit repetitions)

    def start_window(self, state, solver) -> None:
        """A new window starts from the state read, moving on with its velocity (the
        explicit predictor)."""
        self._start = self.state = state
        self.node_velocity = state.velocity

    def repeat_window(self, state, window: float, solver) -> None:
        """An implicit repetition starts again from the window's start state and moves
        towards the structure's latest end-of-window iterate, so that at convergence the
        fluid saw the motion the structure made."""
        self.state = self._start
        self.node_velocity = (state.position - self._start.position) / window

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


class EnvelopeBody(CoupledBody):
    """A body resolved as the paper does: an envelope of moving boundary particles
    (fluid_node.envelope) whose fluid forces, summed over the window, become nodal loads."""

    def __init__(self, name: str, cfg: dict, envelope):
        super().__init__(name, cfg)
        self.envelope = envelope
        self.mdbc = cfg["boundary"] == "mdbc"
        self.impulse = np.zeros((envelope.n_particles, 3))
        self.positions = None
        self._start_positions = None
        self._ghosts = None     # mDBC ghost offsets of the window's start

    def start_window(self, state, solver) -> None:
        super().start_window(state, solver)
        pos, vel = self.envelope.place(state)
        ghosts = self.envelope.ghost_offsets(state) if self.mdbc else None
        self._start_positions = self.positions = pos
        solver.set_body_motion(self.name, pos, vel, ghosts)
        self._ghosts = ghosts

    def repeat_window(self, state, window: float, solver) -> None:
        super().repeat_window(state, window, solver)
        pos = self.positions = self._start_positions
        vel = (self.envelope.place(state)[0] - pos) / window
        solver.set_body_motion(self.name, pos, vel, self._ghosts)

    def loads(self, solver) -> NodalLoads:
        return self.envelope.gather(self.impulse, self.positions, self.state)

    def initial_loads(self, solver) -> NodalLoads:
        return self.envelope.gather(solver.body_forces(self.name), self.positions, self.state)


class LineBody(CoupledBody):
    """A body as a Morison line load (fluid_node.morison): drag and added mass from the
    fluid velocity sampled at its nodes, and the reaction spread back into the fluid."""

    def __init__(self, name: str, cfg: dict, morison):
        super().__init__(name, cfg)
        self.morison = morison
        self.window_loads = None

    def compute_loads(self, solver) -> None:
        """The loads for the window starting now, from the fluid as it is."""
        self.window_loads = self.morison.loads(self.state, self.node_velocity, solver.time,
                                               solver.sample_velocity)

    def loads(self, solver) -> NodalLoads:
        return self.window_loads

    initial_loads = loads


def solve(p, section: dict) -> None:
    FluidNode(p, section).run()


class FluidNode:
    """The fluid's side of the coupling: the SPH solver and its coupled bodies."""

    def __init__(self, p, section: dict):
        self.p = p
        self.section = section = validate_section(section, p.name,
                                                  "the case section sent by the broker")
        self.dim = section["dimensions"]
        self.body_cfg = section["bodies"]
        self.probes = section["probes"]
        self.wavemaker = section.get("wavemaker") is not None
        self.snapshots = Snapshots.from_config(p.config)
        # The solver is built after initialize(): the envelopes need the bodies' rest
        # state, which the structure sends with its initial data.
        p.initialize(bodies={name: None for name in self.body_cfg}, outputs=self._outputs())
        t0 = time.perf_counter()
        self.bodies = self._build_bodies()
        self.enveloped = [b for b in self.bodies.values() if isinstance(b, EnvelopeBody)]
        self.lines = [b for b in self.bodies.values() if isinstance(b, LineBody)]
        self.solver = self._build_solver()
        setup_s = time.perf_counter() - t0
        counts = self.solver.particle_counts()
        print(f"fluid: {counts['fluid']} fluid, {counts['boundary']} boundary and "
              f"{counts['body']} body particles, set up (with Numba compile or cache load) in "
              f"{setup_s:.1f} s", flush=True)
        for note in self.solver.notes:
            print(f"fluid: {note}", flush=True)
        self._find_free_nodes()

    def _outputs(self) -> dict:
        """Output shapes; those that depend on the particle set (probes) come from the
        section alone."""
        dim, outputs = self.dim, {}
        if self.probes:
            outputs["probes/time"] = ()
        for name, pr in self.probes.items():
            outputs[f"probes/{name}"] = (dim,) if pr["kind"] == "velocity" else ()
        outputs.update({f"fluid/{k}": () for k in ("time", "particles", "lost", "rho_min",
                                                   "rho_max", "v_max")})
        outputs["fluid/extent_max"] = (dim,)
        if self.wavemaker:
            outputs.update({"fluid/wavemaker/position": (), "fluid/wavemaker/velocity": (),
                            "fluid/wavemaker/force": (dim,)})
        for name in self.body_cfg:
            outputs[f"fluid/bodies/{name}/force"] = (3,)
            outputs[f"fluid/bodies/{name}/interface_energy"] = (2,)
        outputs.update(self.snapshots.outputs())
        return outputs

    def _build_bodies(self) -> dict:
        from .envelope import Envelope
        from .morison import MorisonBody
        p, section, bodies = self.p, self.section, {}
        for name, cfg in self.body_cfg.items():
            rest = p.read_initial(name)
            where = f"{p.name}.bodies.{name}"
            if cfg["model"] == "morison":
                bodies[name] = LineBody(name, cfg, MorisonBody(
                    name, rest, dim=self.dim, rho=section["rho0"], width=cfg["width"],
                    drag_coefficient=cfg["drag_coefficient"],
                    added_mass_coefficient=cfg["added_mass_coefficient"],
                    friction_coefficient=cfg["friction_coefficient"], spacing=cfg["spacing"],
                    acceleration_window=cfg["acceleration_window"], where=where))
            else:
                bodies[name] = EnvelopeBody(name, cfg, Envelope(
                    name, rest, dp=section["dp"], dim=self.dim, width=cfg["width"],
                    layers=cfg["layers"], width_axis=cfg["width_axis"] or None,
                    block_lateral=cfg["block_lateral"], block_axial=cfg["block_axial"],
                    where=where))
        return bodies

    def _build_solver(self):
        from .sph import FluidSolver
        p = self.p
        solver_section = {k: v for k, v in self.section.items() if k not in ("node", "bodies")}
        pressure = next((b.cfg["pressure"] for b in self.enveloped), "full")
        return FluidSolver(
            solver_section, origin=f"[{p.name}]",
            bodies={b.name: b.envelope.place(p.read_initial(b.name))[0] for b in self.enveloped},
            body_pressure=pressure, mdbc_bodies=[b.name for b in self.enveloped if b.mdbc],
            point_forces=any(b.morison.spacing > 0 for b in self.lines))

    def _find_free_nodes(self) -> None:
        """The beams have no contact: a body bent into a wall would pass through it. Nodes
        that start next to a wall (the clamped base on its box) are not checked."""
        from scipy.spatial import cKDTree
        walls = self.solver.wall_positions()
        self.wall_tree = cKDTree(walls) if len(walls) else None
        for b in self.bodies.values():
            rest_nodes = self.p.read_initial(b.name).position
            if self.wall_tree is not None:
                near = self.wall_tree.query(rest_nodes)[0] < 2.0 * self.section["dp"]
                b.free_nodes = np.nonzero(~near)[0]

    def _check_walls(self, b: CoupledBody) -> None:
        """Stop a body that runs into a fixed wall, rather than write what follows."""
        if self.wall_tree is None or not len(b.free_nodes):
            return
        d, _ = self.wall_tree.query(b.state.position[b.free_nodes])
        if d.min() < 0.5 * self.section["dp"]:
            node = int(b.free_nodes[d.argmin()])
            raise CouplingError(
                f"body {b.name!r} runs into a fixed wall at t = {self.solver.time:.6g} s (node "
                f"{node} within {d.min():.3g} m of a wall particle): the structure has no "
                f"contact, so what would follow is not physical")

    def _place(self, read, window=0.0, repeat=False) -> None:
        """Every body from the structure's state (CoupledBody.start_window/repeat_window),
        then the Morison bodies' loads for the window and their reaction on the fluid."""
        for b in self.bodies.values():
            if repeat:
                b.repeat_window(read(b.name), window, self.solver)
            else:
                b.start_window(read(b.name), self.solver)
        points, forces = [], []
        for b in self.lines:
            b.compute_loads(self.solver)
            if b.morison.spacing > 0:
                x, f = b.morison.reaction()
                points.append(x)
                forces.append(f)
        if points:
            self.solver.set_point_forces(np.concatenate(points), np.concatenate(forces))

    def _send_loads(self, write, loads_of, dt=0.0) -> None:
        for b in self.bodies.values():
            loads = loads_of(b)
            b.sent_total = loads.force.sum(axis=0)
            write(b.name, loads)
            # window 0 is left out: a structure may start from a state it computed after
            # the initial exchange (initial = "static"), a jump that is not the coupling's
            if dt > 0 and self.p.window_index > 0:
                b.sent(loads.force, dt)

    def _sample(self) -> None:
        p, solver = self.p, self.solver
        if self.probes:
            p.record("probes/time", solver.time)
            for name, value in solver.sample_probes().items():
                p.record(f"probes/{name}", value)
        d = solver.diagnostics()
        p.record("fluid/time", solver.time)
        p.record("fluid/particles", d["particles"])
        p.record("fluid/lost", d["lost"])
        for k in ("rho_min", "rho_max", "v_max"):
            p.record(f"fluid/{k}", d[k] if d[k] is not None else np.nan)
        p.record("fluid/extent_max", solver.fluid_extent_max())
        if self.wavemaker:
            for k, v in solver.wavemaker_state().items():
                p.record(f"fluid/wavemaker/{k}", v)
        for b in self.bodies.values():
            p.record(f"fluid/bodies/{b.name}/force", b.sent_total)
            p.record(f"fluid/bodies/{b.name}/interface_energy", (b.created, b.exchanged))

    def _energy_floor(self, b: CoupledBody) -> float:
        # 1 % of the work of lifting one fluid particle by dp (times the span in 2-D):
        # created energy below it is round-off around a body at rest, not an instability
        s = self.section
        g = float(np.linalg.norm(s["gravity"])) or 9.81
        w = b.cfg["width"] if self.dim == 2 else 1.0
        return 0.01 * s["rho0"] * g * s["dp"] ** (self.dim + 1) * w

    def _start_of_window(self, window: float) -> None:
        """Account the energy of the last exchange, check it, place the bodies."""
        p = self.p
        if not p.repeating:
            for b in self.bodies.values():
                b.account(p.read(b.name))
                b.check_energy(b.cfg["energy_limit"], self.solver.time, self._energy_floor(b))
        self._place(p.read, window, repeat=p.repeating)
        if not p.repeating:
            for b in self.bodies.values():
                self._check_walls(b)

    def _one_step_window(self, window: float):
        """One SPH step per window, clipped to the end time. Returns (dt, finisher): the
        rest of the step, to run while the structure computes, or None."""
        p, solver = self.p, self.solver
        t_start = solver.time
        dt = window if p.repeating else min(solver.stable_dt(), window)
        last_window = dt >= p.end_time - p.time
        solver.begin_step(dt)
        for b in self.enveloped:
            b.impulse[:] = solver.body_forces(b.name)
        if self.bodies and not last_window and not solver.probes_due_at(t_start + dt) \
                and not self.snapshots.due(t_start, t_start + dt, p.window_index == 0):
            # The loads are known at mid-step: send them, and let the rest of the step
            # (corrector, checks, binning; GIL released) run while the structure computes,
            # instead of waiting idle for its answer.
            return dt, solver.finish_step
        solver.finish_step()
        return dt, None

    def _fixed_window(self, window: float) -> None:
        """Several SPH steps fill the fixed window; an envelope's loads are their time
        average (a Morison body's loads are those of the window's start)."""
        solver = self.solver
        t_start = solver.time
        for b in self.enveloped:
            b.impulse[:] = 0.0
        t_end = t_start + window
        while t_end - solver.time > 1e-12 * max(1.0, t_end):
            dt = min(solver.stable_dt(), t_end - solver.time)
            solver.step(dt)
            for b in self.enveloped:
                b.impulse += dt * solver.body_forces(b.name)
        elapsed = solver.time - t_start
        for b in self.enveloped:
            if elapsed > 0:
                b.impulse /= elapsed
            else:   # a window within 1e-12 t of its end (rounding): no SPH step
                b.impulse[:] = solver.body_forces(b.name)

    def run(self) -> None:
        from .sph import FluidDivergence
        p, solver = self.p, self.solver
        if self.bodies:   # the loads at the start time, from the fluid at rest around them
            self._place(p.read_initial)
            if self.enveloped:
                solver.evaluate_body_forces()
            self._send_loads(p.write_initial, lambda b: b.initial_loads(solver))
        fixed = p.fixed_window > 0
        end_time = p.end_time
        checkpoint = None
        try:
            while p.is_coupling_ongoing():
                if p.requires_writing_checkpoint():
                    checkpoint = solver.save_state()
                window = p.max_window_size()   # a repeated (implicit) window keeps its size
                if self.bodies:
                    self._start_of_window(window)
                t_start = solver.time
                finisher = None
                if fixed:
                    self._fixed_window(window)
                else:
                    window, finisher = self._one_step_window(window)
                if self.bodies:
                    self._send_loads(p.write, lambda b: b.loads(solver), window)
                if finisher is None:
                    # the window that reaches the end time (with a fixed coupling.window
                    # every window is as large as max_window_size(), so that is no test)
                    last_window = end_time - solver.time <= 1e-9 * max(1.0, end_time)
                    if solver.probes_due() or last_window:
                        self._sample()
                    if last_window or self.snapshots.due(t_start, solver.time,
                                                         p.window_index == 0):
                        self.snapshots.record(p, solver)
                    p.advance(window)
                else:
                    p.advance(window, meanwhile=finisher)
                if p.requires_reading_checkpoint():
                    solver.restore_state(checkpoint)
        except FluidDivergence as e:
            if not self.bodies:
                raise
            raise CouplingError(f"{e}{divergence_hint(self.bodies)}") from None


def main(args) -> int:
    from protocol.runner import node_main
    return node_main("fluid", solve, args)
