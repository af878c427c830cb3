"""The Participant: the one object through which a solver takes part in a coupled run.

In the spirit of preCICE's Participant API, every solver runs the same short loop of plain
verbs, whichever data it writes:

    p = Participant("structure", node="structure", run_id=..., connect=[...])
    section = p.join()                       # its part of the case, from the broker
    ... build the solver from `section` ...
    p.write(body, initial_data)              # for every body, before initialize
    p.initialize(bodies={"blade": 21}, outputs={"bodies/blade/node_position": (21, 3)})
    while p.is_coupling_ongoing():
        if p.requires_writing_checkpoint(): save
        dt = min(own_dt, p.max_window_size())   # exactly that on a repeated window
        data = p.read(body)                  # or p.read(body, "position"): one field
        ... advance the solver by dt ...
        p.write(body, result); p.record(path, values)
        p.advance(dt)
        if p.requires_reading_checkpoint(): restore
    p.finalize()

Which participant writes which body's loads and states is the case's `coupling.exchange`
(protocol.topology): one hub (the fluid) writes every body's loads and proposes the windows,
any number of structure participants write the states of their own bodies. Inside, a
Participant is a transport (protocol.transport: session, waiting, liveliness, reports), a
coupling scheme (protocol.schemes) and this thin API; solvers use only the verbs and the
read-only properties below (time, end_time, window_index, repeating, fixed_window,
coupled, implicit, config).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .data import LOAD_FIELDS, STATE_FIELDS, BodyState, NodalLoads
from .messages import RAGGED, MAX_RAGGED_BYTES
from .schemes import SCHEMES, Link, Verdict
from .session import Credentials, check_name
from .topology import LOADS, STATE, Topology
# the exception types solvers and the runner catch, from where they meet the API
from .transport import CouplingAborted, CouplingError, JoinRefused, Transport  # noqa: F401

_FIELDS = {LOADS: LOAD_FIELDS, STATE: STATE_FIELDS}
_TYPES = {LOADS: NodalLoads, STATE: BodyState}


@dataclass(frozen=True)
class CouplingSettings:
    participants: tuple[str, ...]
    scheme: str
    end_time: float
    window: float
    acceleration: str
    relaxation: float
    max_iterations: int
    on_max_iterations: str
    relative_tolerance: float
    absolute_tolerance: float
    iqn_reuse_windows: int
    exchange: tuple = ()

    @classmethod
    def from_meta(cls, coupling: dict, run: dict) -> "CouplingSettings":
        return cls(tuple(coupling["participants"]), coupling["scheme"], run["end_time"],
                   coupling["window"], coupling["acceleration"], coupling["relaxation"],
                   coupling["max_iterations"], coupling["on_max_iterations"],
                   coupling["relative_tolerance"], coupling["absolute_tolerance"],
                   coupling["iqn_reuse_windows"], tuple(coupling.get("exchange") or ()))

    @property
    def implicit(self) -> bool:
        return self.scheme == "serial-implicit"


class Participant:
    def __init__(self, name: str, node: str, *, run_id: str, connect: list[str],
                 listen: list[str] | None = None, join_timeout: float = 60.0,
                 credentials: Credentials | None = None):
        self.name = check_name(name)
        self.node = node
        self.transport = Transport(name, node, run_id=run_id, connect=connect, listen=listen,
                                   join_timeout=join_timeout, credentials=credentials)
        self.config: dict = {}
        self.writes: str | None = None   # LOADS, STATE or None (alone), from the exchange
        self.peers: tuple[str, ...] = ()
        self.bodies: dict[str, int | None] = {}
        self._initialized = False
        self._out: dict[str, dict[str, np.ndarray]] = {}
        self._records: dict[str, np.ndarray] = {}
        self._outputs: dict[str, tuple] = {}
        self.t = 0.0
        self._window = 0
        self._iteration = 0
        self.settings: CouplingSettings | None = None   # from join()
        self.topology: Topology | None = None
        # window bookkeeping, set by initialize()
        self._fixed: float | None = None
        self._window_dt: float | None = None
        self._write_ckpt = self._read_ckpt = False
        self.not_converged_windows = 0
        self.initial_data: dict = {}
        self._in: dict = {}
        self._initial_out: dict = {}
        self._initial_sent = True
        self._link: Link | None = None
        self._scheme = None
        self._clock = time.perf_counter()
        self._window_compute = self._window_wait = self._window_overlap = 0.0

    # ---------------------------------------------------------------- what a solver may ask
    @property
    def time(self) -> float:
        """Simulated time at the start of the current window, s."""
        return self.t

    @property
    def end_time(self) -> float:
        return self.settings.end_time

    @property
    def window_index(self) -> int:
        """Windows completed so far (the current window's number)."""
        return self._window

    @property
    def repeating(self) -> bool:
        """The current window is a repetition (serial-implicit) from its checkpoint."""
        return self._iteration > 0

    @property
    def fixed_window(self) -> float:
        """coupling.window (s); 0 when the hub proposes each window."""
        return self.settings.window

    @property
    def coupled(self) -> bool:
        """This participant exchanges data with another (false for a scene alone)."""
        return bool(self.peers)

    @property
    def implicit(self) -> bool:
        return self.settings.implicit

    # ---------------------------------------------------------------- set-up
    def join(self) -> dict:
        """Announce this participant and wait for its case section; returns the section."""
        meta = self.transport.join()
        self.config = meta   # run, coupling and section as the broker sent them
        self.settings = CouplingSettings.from_meta(meta["coupling"], meta["run"])
        self.topology = Topology.from_exchange(self.settings.participants,
                                               list(self.settings.exchange))
        self.writes = self.topology.writes(self.name)
        self.peers = self.topology.peers(self.name)
        self.transport.connect_peers(self.peers)
        return meta["section"]

    def _check_body(self, body: str) -> None:
        if body not in self.bodies:
            raise KeyError(f"{self.name}: unknown body {body!r}; the interface has "
                           f"{sorted(self.bodies)}")

    def write(self, body: str, data: NodalLoads | BodyState) -> None:
        """Set this participant's output for `body` in the current window (or the initial one)."""
        want = _TYPES.get(self.writes)
        if want is None:
            raise CouplingError(f"{self.name}: couples no body, so it writes nothing")
        if not isinstance(data, want):
            raise TypeError(f"{self.name} writes the {self.writes} of its bodies "
                            f"({want.__name__}), got {type(data).__name__}")
        self._store(body, data.as_arrays())

    def write_field(self, body: str, field: str, values) -> None:
        """Set one field of `body`'s output (e.g. "force"); every field of every body must
        be written before advance()."""
        fields = _FIELDS.get(self.writes, {})
        if field not in fields:
            raise KeyError(f"{self.name}: writes the fields {list(fields)}, not {field!r}")
        self._store(body, {field: values}, partial=True)

    def _check_shapes(self, body: str, arrays: dict, nodes: int) -> None:
        for k, v in arrays.items():
            want = (nodes, _FIELDS[self.writes][k])
            if v.shape != want:
                raise ValueError(f"{self.name}: {k} of body {body!r} has shape {v.shape}, "
                                 f"expected {want}")

    def _store(self, body: str, arrays: dict, partial: bool = False) -> None:
        if self._initialized:
            self._check_body(body)
        arrays = {k: np.ascontiguousarray(v, dtype=float) for k, v in arrays.items()}
        if self._initialized:
            self._check_shapes(body, arrays, self.bodies[body])
        for k, v in arrays.items():
            if not math.isfinite(v.sum()) and not np.isfinite(v).all():
                raise CouplingError(f"{self.name}: non-finite {k} written for body {body!r} at "
                                    f"t = {self.t:.6g} s; the solver has diverged")
        if partial:
            self._out.setdefault(body, {}).update(arrays)
        else:
            self._out[body] = arrays

    def record(self, path: str, values) -> None:
        """Output for this window (kept only if the window converges), written by the broker.
        A ragged output (declared with a leading -1) takes any number of rows."""
        if path not in self._outputs:
            raise KeyError(f"{self.name}: output {path!r} was not declared in initialize()")
        a = np.asarray(values, dtype=float)
        shape = self._outputs[path]
        if shape[:1] == (RAGGED,):
            if a.shape[1:] != shape[1:] or a.ndim != len(shape):
                raise ValueError(f"{self.name}: ragged output {path!r} has shape {a.shape}, "
                                 f"declared (any, {', '.join(map(str, shape[1:]))})")
            window = a.nbytes + sum(v.nbytes for p, v in self._records.items()
                                    if p != path and self._outputs[p][:1] == (RAGGED,))
            if window > MAX_RAGGED_BYTES:
                raise ValueError(f"{self.name}: the ragged outputs of this window, {window} "
                                 f"bytes with {path!r}, are over the {MAX_RAGGED_BYTES} a "
                                 f"report carries")
        elif a.shape != shape:
            raise ValueError(f"{self.name}: output {path!r} has shape {a.shape}, declared "
                             f"{shape}")
        self._records[path] = a

    def initialize(self, bodies: dict[str, int | None],
                   outputs: dict[str, tuple] | None = None) -> None:
        """Declare the interface, wait for every participant, exchange the initial data.
        The hub may give a body's node count as None: it then takes the state writer's (a
        fluid builds its envelope from the structure's initial state).
        outputs: {path: row shape}; a shape starting with RAGGED (-1) declares a ragged
        output, whose records hold any number of rows (a particle snapshot)."""
        if self.writes == STATE and any(n is None for n in bodies.values()):
            raise CouplingError(f"{self.name}: a participant that writes states must give every "
                                f"body's node count")
        declared = {b: None if n is None else int(n) for b, n in bodies.items()}
        for b in declared:
            check_name(b, "body name")
        expected = set(self.topology.bodies_of(self.name))
        if set(declared) != expected:
            raise CouplingError(
                f"{self.name}: interfaces do not match: initialize() declares bodies "
                f"{sorted(declared)} but the case's coupling.exchange gives it "
                f"{sorted(expected)}" if expected else
                f"{self.name}: couples bodies {sorted(declared)} but the case has no "
                f"participant to exchange them with")
        missing = [b for b in declared if b not in self._out]
        if missing and self.writes == STATE:
            raise CouplingError(f"{self.name}: write() the initial state of bodies {missing} "
                                f"before initialize()")
        unknown = sorted(set(self._out) - set(declared))
        if unknown:
            raise CouplingError(f"{self.name}: initial data written for bodies {unknown} that "
                                f"initialize() does not declare ({sorted(declared)})")
        # everything whose node count is known is checked before the run starts
        for b, arrays in self._out.items():
            if declared[b] is not None:
                self._check_shapes(b, arrays, declared[b])
        if self.writes == STATE:
            self._check_complete(self._out, "initial ", declared)
        self._outputs = {k: tuple(int(x) for x in v) for k, v in (outputs or {}).items()}
        agreed = self.transport.declare_interface(declared, self._outputs)
        self.bodies = {b: int(agreed[b]) if n is None else n for b, n in declared.items()}
        self._initialized = True
        for b, arrays in self._out.items():   # a count the state writer gave: now known
            if declared[b] is None:
                self._check_shapes(b, arrays, self.bodies[b])
        self._initial_out, self._out = self._out, {}
        s = self.settings
        self._fixed = s.window if s.window > 0 else None
        self._window_dt = None
        self._write_ckpt = s.implicit
        self._read_ckpt = False
        self.not_converged_windows = 0
        self.initial_data = {}
        self._in = {}
        self._initial_sent = True
        self._window_compute = self._window_wait = self._window_overlap = 0.0
        if not self.peers:
            self.transport.set_phase("computing")
            self._clock = time.perf_counter()
            return
        self._link = Link(self.transport, self.topology, self.name, self.bodies)
        self._scheme = SCHEMES[s.scheme](self._link, s)
        self.transport.wait_for_peer_subscribers()
        # Initial data both ways: states S_0 to the hub, loads F_0 to the leaves. The hub
        # may compute its initial loads from S_0 (write_initial after initialize); they are
        # then sent with its first window.
        self._initial_sent = False
        if self.writes == STATE:
            self._link.send(-1, 0, 0.0, 0.0, self._initial_out, flags=0)
        elif len(self._initial_out) == len(self.bodies):
            self._send_initial_loads()
        self._in = self._link.receive(-1, 0)
        self.initial_data = self._in
        if self.writes == LOADS and s.implicit:
            self._scheme.start(self._in)
        if self.writes == STATE:
            first = self._scheme.leaf_first()
            if first is not None:
                self._in, self._window_dt = first, self._link.last_dt
        self.transport.set_phase("computing")
        self._clock = time.perf_counter()

    def write_initial(self, body: str, data: NodalLoads) -> None:
        """Hub: the loads at the start time, if computed after initialize()."""
        if self.writes != LOADS or self._initial_sent:
            raise CouplingError(f"{self.name}: write_initial() is for the participant that "
                                f"writes loads, before its first advance()")
        self._check_body(body)
        self.write(body, data)
        self._initial_out[body] = self._out.pop(body)

    def _send_initial_loads(self) -> None:
        missing = [b for b in self.bodies if b not in self._initial_out]
        if missing:
            raise CouplingError(f"{self.name}: no initial loads for bodies {missing}: write() "
                                f"them before initialize() or write_initial() them before the "
                                f"first advance()")
        self._check_complete(self._initial_out, "initial ")
        self._link.send(-1, 0, 0.0, 0.0, self._initial_out)
        self._initial_sent = True

    def _check_complete(self, out, what="", bodies=None) -> None:
        fields = _FIELDS[self.writes]
        for b in bodies if bodies is not None else self.bodies:
            lacking = [f for f in fields if f not in out.get(b, {})]
            if lacking and b in out:
                raise CouplingError(f"{self.name}: no {what}{', '.join(lacking)} written for "
                                    f"body {b!r} in window {self._window}")

    # ---------------------------------------------------------------- the loop verbs
    def is_coupling_ongoing(self) -> bool:
        return self.settings.end_time - self.t > 1e-12 * max(1.0, self.settings.end_time)

    def requires_writing_checkpoint(self) -> bool:
        r, self._write_ckpt = self._write_ckpt, False
        return r

    def requires_reading_checkpoint(self) -> bool:
        r, self._read_ckpt = self._read_ckpt, False
        return r

    def max_window_size(self) -> float:
        """The largest step this participant may take now (preCICE's max time-step size):
        for the hub, up to the fixed window or the end time; on a repeated window, and for
        every other participant, exactly the current window."""
        if self.writes == LOADS and self._iteration > 0:
            return self._window_dt
        if self.writes == STATE and self.settings.scheme != "parallel-explicit":
            return self._window_dt
        remaining = self.settings.end_time - self.t
        return min(self._fixed, remaining) if self._fixed else remaining

    def read(self, body: str, field: str | None = None):
        """The other side's data for `body` in this window (loads or state), or one field."""
        return self._read(self._in, body, field)

    def read_initial(self, body: str, field: str | None = None):
        """The other side's initial data (loads or state at the start time)."""
        return self._read(self.initial_data, body, field)

    def _read(self, box, body, field):
        self._check_body(body)
        kind = STATE if self.writes == LOADS else LOADS
        if field is None:
            return _TYPES[kind](**{f: box[body][f] for f in _FIELDS[kind]})
        if field not in _FIELDS[kind]:
            raise KeyError(f"{self.name}: reads the fields {list(_FIELDS[kind])}, not {field!r}")
        return box[body][field]

    def advance(self, dt: float, meanwhile=None) -> None:
        """Send this window's data, receive the peers', move on (or repeat the window).

        meanwhile (the hub only): a callable of the solver's own work that does not change
        the data just written (e.g. the end of a step whose loads are already known); it
        runs in a thread while the hub waits for the leaves, and must release the GIL to
        help. Its time is reported as overlap_s (compute hidden behind the exchange); its
        exception, if any, is raised here."""
        tr = self.transport
        tr.check_abort()
        tr.wait_for_broker()
        start = time.perf_counter()
        compute = start - self._clock
        dt = float(dt)
        missing = [b for b in self.bodies if b not in self._out]
        if missing:
            raise CouplingError(f"{self.name}: no data written for bodies {missing} in window "
                                f"{self._window}")
        if self.bodies:
            self._check_complete(self._out)
        self._check_dt(dt)
        k, i = self._window, self._iteration
        overlap = 0.0
        verdict = Verdict()
        if not self.peers:
            if meanwhile is not None:
                t0 = time.perf_counter()
                meanwhile()
                overlap = time.perf_counter() - t0
        elif self.writes == LOADS:
            if not self._initial_sent:
                self._send_initial_loads()
            (self._in, verdict), overlap = self._scheme.hub_advance(k, i, self.t, dt,
                                                                    self._out, meanwhile)
        else:
            if meanwhile is not None:
                raise CouplingError(f"{self.name}: advance(meanwhile=...) is for the "
                                    f"participant that writes loads")
            verdict = self._scheme.leaf_advance(k, i, self.t, dt, self._out)
        if verdict.converged:
            # Fixed windows: t = k * window, no summed drift. Either way a remainder below
            # 1e-9 of the window is rounding, not a window of its own: snap to the end.
            t_new = (k + 1) * self._fixed if self._fixed and dt == self._fixed \
                else self.t + dt
            if self.settings.end_time - t_new <= 1e-9 * dt:
                t_new = self.settings.end_time
            self.t = t_new
            self.not_converged_windows += int(verdict.limit_hit)
            self._window += 1
            self._iteration = 0
            self._write_ckpt = self.settings.implicit
        else:
            self._iteration += 1
            self._read_ckpt = True
        tr.where = (self._window, self._iteration)
        records, self._records = self._records, {}
        self._out = {}
        if self.writes == STATE:
            if self.is_coupling_ongoing():
                self._in = self._scheme.leaf_next(k, self._window, self._iteration)
                self._window_dt = self._link.last_dt
        else:
            self._window_dt = dt
        # a window's compute and wait times add up over its iterations
        now = time.perf_counter()
        self._window_compute += compute
        self._window_wait += now - start
        self._window_overlap += overlap
        if verdict.converged:
            tr.report({"window": k, "time": self.t, "dt": dt, "iterations": i + 1,
                       "residual": verdict.residual, "converged": not verdict.limit_hit,
                       "compute_s": self._window_compute, "wait_s": self._window_wait,
                       "overlap_s": self._window_overlap}, records)
            self._window_compute = self._window_wait = self._window_overlap = 0.0
        self._clock = now

    def _check_dt(self, dt: float) -> None:
        if not (dt > 0 and math.isfinite(dt)):
            raise CouplingError(f"{self.name}: window size must be positive and finite, got {dt}")
        expected = None
        if self.writes == STATE or self._iteration > 0:
            expected = self.max_window_size()
        elif self._fixed:
            expected = self.max_window_size()
        if expected is not None and abs(dt - expected) > 1e-12 * max(expected, 1e-300):
            raise CouplingError(f"{self.name}: advance({dt!r}) but window {self._window} is "
                                f"{expected!r} s long")
        remaining = self.settings.end_time - self.t
        if dt > remaining * (1 + 1e-12):
            raise CouplingError(f"{self.name}: window of {dt} s overshoots the end time "
                                f"({remaining} s left)")

    def finalize(self) -> None:
        """Tell the broker this participant is done, wait for its STOP, close the session."""
        if self.transport.started and self.is_coupling_ongoing():
            reason = (f"{self.name} finalized at t = {self.t:.6g} s, before the end time "
                      f"{self.settings.end_time:g} s")
            self.abort(reason)
            raise CouplingError(reason)
        self.transport.finish({"time": self.t, "windows": self._window,
                               "not_converged_windows": getattr(self, "not_converged_windows",
                                                                0)})

    def abort(self, reason: str, ack_timeout: float = 2.0) -> None:
        """Tell everyone to stop because of a failure in this participant."""
        self.transport.abort(reason, ack_timeout)

    @property
    def must_exit_now(self) -> bool:
        """The session was left open to a frozen broker: the process should end with
        os._exit, since the interpreter's clean-up would try to close it again."""
        return self.transport.must_exit_now

    def close(self) -> None:
        self.transport.close()
