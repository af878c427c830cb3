"""The Participant: the one object through which a solver takes part in a coupled run.

In the spirit of preCICE's Participant API, a solver runs a short loop of plain verbs:

    p = Participant("structure", node="structure", run_id=..., connect=[...])
    section = p.join()                       # its part of the case, from the broker
    ... build the solver from `section` ...
    p.write(body, initial_data)              # for every body, before initialize
    p.initialize(bodies={"blade": 21}, outputs={"bodies/blade/node_position": (21, 3)})
    while p.is_coupling_ongoing():
        if p.requires_writing_checkpoint(): save
        dt = p.window_size()                 # first participant: min(own dt, p.max_window_size())
        data = p.read(body)                  # state (first) or loads (second) for this window
        ... advance the solver by dt ...
        p.write(body, result); p.record(path, values)
        p.advance(dt)
        if p.requires_reading_checkpoint(): restore
    p.finalize()

Roles: the first participant of `coupling.participants` (the fluid) proposes each window's
size, writes loads and reads states; the second (the structure) reads loads, writes states
and, in implicit schemes, measures convergence and accelerates the state it sends back.
Schemes: serial-explicit (first computes loads with S_k, second advances to S_k+1, first
goes on with S_k+1: the DualSPHysics-Chrono order), parallel-explicit (both advance at
once on the last data; needs a fixed window), serial-implicit (repeat each window from a
checkpoint until the interface state converges; constant, Aitken or IQN-ILS acceleration).
"""
from __future__ import annotations

import math
import os
import queue
import socket
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from . import __version__
from .acceleration import make_accelerator
from .data import LOAD_FIELDS, STATE_FIELDS, BodyState, NodalLoads
from .messages import (FLAG_CONVERGED, FLAG_ITERATE, FLAG_NOT_CONVERGED, MAX_CONTROL_BYTES,
                       MAX_DATA_BYTES, MAX_RAGGED_BYTES, PROTOCOL_VERSION, RAGGED, Message,
                       MsgType, ProtocolError, check_control, decode, encode, expect)
from .session import Credentials, Keys, check_name, open_session, session_config

_POLL = 0.05  # s between checks of the abort flag while blocked
HEARTBEAT_S = 1.0      # s between this participant's heartbeats to the broker
# The broker beats every 0.5 s. A participant that has heard nothing from it for this long
# waits before its next window instead of computing windows nobody records (a frozen or
# overloaded broker), and gives up after the watchdog's stall timeout.
BROKER_SILENCE_S = 1.5
PEER_GONE_GRACE_S = 1.0   # s to wait for the broker's ABORT after a peer's token went
STARTUP_STALL_S = 300.0  # the watchdog's limit until the broker sends the run's own
MAX_WARNINGS = 20        # dropped-message warnings printed before they are only counted


def warn(text: str) -> None:
    print(f"cosim: warning: {text}", file=sys.stderr, flush=True)


class _Meanwhile(threading.Thread):
    """Runs a participant's own work while advance() waits for the peer (see advance)."""

    def __init__(self, fn):
        super().__init__(name="cosim-meanwhile", daemon=True)
        self.fn, self.error, self.seconds = fn, None, 0.0
        self.start()

    def run(self):
        t0 = time.perf_counter()
        try:
            self.fn()
        except BaseException as e:  # noqa: BLE001 - raised by join() in the caller's thread
            self.error = e
        self.seconds = time.perf_counter() - t0

    def join(self, timeout=None):
        super().join(timeout)
        if self.error is not None:
            raise self.error


class _Heartbeat(threading.Thread):
    """Calls participant._beat() every HEARTBEAT_S while the participant lives. A Python
    thread: a solver that holds the GIL for long delays it, which the watchdog's limit (many
    window times) allows for."""

    def __init__(self, participant):
        super().__init__(name="cosim-heartbeat", daemon=True)
        self._p, self._halt = participant, threading.Event()
        self.start()

    def run(self):
        while not self._halt.wait(HEARTBEAT_S):
            self._p._beat()

    def stop(self):
        self._halt.set()


class CouplingError(RuntimeError):
    """The coupled run cannot go on: a peer died, the broker aborted, a window diverged."""


class JoinRefused(CouplingError):
    """The broker refused this participant (not in the case, already joined, run started)."""


class CouplingAborted(CouplingError):
    """Another process (or the broker) stopped the run; `reason` says why."""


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

    @classmethod
    def from_meta(cls, coupling: dict, run: dict) -> "CouplingSettings":
        return cls(tuple(coupling["participants"]), coupling["scheme"], run["end_time"],
                   coupling["window"], coupling["acceleration"], coupling["relaxation"],
                   coupling["max_iterations"], coupling["on_max_iterations"],
                   coupling["relative_tolerance"], coupling["absolute_tolerance"],
                   coupling["iqn_reuse_windows"])

    @property
    def implicit(self) -> bool:
        return self.scheme == "serial-implicit"


class Participant:
    def __init__(self, name: str, node: str, *, run_id: str, connect: list[str],
                 listen: list[str] | None = None, join_timeout: float = 60.0,
                 credentials: Credentials | None = None):
        self.name = check_name(name)
        self.node = node
        self.keys = Keys(run_id)
        self.run_id = run_id
        self.join_timeout = join_timeout
        self._abort_reason: str | None = None
        self._ctl: queue.SimpleQueue = queue.SimpleQueue()
        self._members: set[str] = set()
        self._finished = False
        self._started = False
        self._warnings = 0
        self._phase, self._phase_since = "setup", time.monotonic()
        self._broker_beat = time.monotonic()
        self._stall_timeout = STARTUP_STALL_S
        self._broker_acked = threading.Event()
        self._abandoned = None   # a session left open to a frozen broker (close)
        # Retrying the connection for the whole join timeout: on a loaded machine the
        # broker's router may come up late.
        self._session = open_session(session_config(
            "peer", connect=connect,
            listen=listen if listen is not None else ["tcp/127.0.0.1:0"],
            connect_timeout=join_timeout, credentials=credentials),
            who=f"{name}: ")
        s = self._session
        self._subs = [
            s.declare_subscriber(self.keys.control(name), self._on_control),
            s.declare_subscriber(self.keys.broadcast, self._on_control),
        ]
        # Data arrive through a Rust-side FIFO read by the solver's thread itself: no Python
        # callback thread has to take the GIL for every message.
        self._data_sub = s.declare_subscriber(self.keys.data(name),
                                              zenoh.handlers.FifoChannel(1024))
        self._alive_sub = s.liveliness().declare_subscriber(self.keys.alive_all, self._on_alive,
                                                            history=True)
        self._token = s.liveliness().declare_token(self.keys.alive(name))
        # Control traffic must never be dropped (Zenoh's default under congestion).
        self._to_broker = s.declare_publisher(self.keys.to_broker, express=True,
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        # Heartbeats may be lost, and must never block: a frozen broker stops reading, and
        # a blocked heartbeat thread could not notice that the broker went silent.
        self._beats = s.declare_publisher(self.keys.to_broker, express=True,
                                          congestion_control=zenoh.CongestionControl.DROP)
        self._to_peer = None
        self._out: dict[str, dict[str, np.ndarray]] = {}
        self._records: dict[str, np.ndarray] = {}
        # Completed windows are reported to the broker in batches: a message per window
        # woke the broker twice per window and cost the solvers CPU on a 2-core machine.
        # A process killed with -9 loses at most this much of its own records.
        self.report_interval = 0.05  # s
        self._pending_windows: list[dict] = []
        self._pending_records: dict[str, list] = {}
        self._last_report = 0.0
        self._report_lock = threading.Lock()   # the heartbeat sends reports left waiting
        self._heartbeat = _Heartbeat(self)

    # ---------------------------------------------------------------- callbacks (Zenoh threads)
    def _drop(self, why: str) -> None:
        """A control message that is not the protocol's is dropped, never obeyed: only the
        broker's well-formed ABORT stops a run."""
        self._warnings += 1
        if self._warnings <= MAX_WARNINGS:
            warn(f"{self.name} dropped a control message: {why}"
                 + (" (further ones are dropped silently)" if self._warnings == MAX_WARNINGS
                    else ""))

    def _on_control(self, sample: zenoh.Sample) -> None:
        size = len(sample.payload)
        if size > MAX_CONTROL_BYTES:
            self._drop(f"{size} bytes is over the bound of {MAX_CONTROL_BYTES}")
            return
        try:
            msg = check_control(decode(sample.payload.to_bytes()))
        except ProtocolError as e:
            self._drop(str(e))
            return
        if msg.run_id != self.run_id:
            return
        if msg.sender != "broker":
            self._drop(f"{msg.describe()}: control messages to a participant come from the "
                       f"broker")
            return
        if msg.type == MsgType.HEARTBEAT:
            self._broker_beat = time.monotonic()
            limit = (msg.meta or {}).get("stall_timeout")
            if limit and limit > 0:
                self._stall_timeout = float(limit)
            return
        if msg.type in (MsgType.ABORT, MsgType.STOP):
            self._broker_acked.set()
        if msg.type == MsgType.ABORT:
            self._set_abort(msg.meta["reason"])
        self._ctl.put(msg)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        who = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self._members.add(who)
            return
        self._members.discard(who)
        if self._finished or not self._started:
            if who == "broker" and not self._finished:
                self._set_abort("the broker disappeared")
            return
        if who == "broker":
            self._set_abort("the broker disappeared (its process died or lost its connection)")
        elif who == getattr(self, "peer", None):
            # A peer that failed sends its reason to the broker just before it leaves; the
            # broker's ABORT with it may arrive after the peer's token goes (another route).
            # Wait for it a moment, so the recorded cause is the real one.
            timer = threading.Timer(PEER_GONE_GRACE_S, self._set_abort, (
                f"participant {who!r} disappeared (its process died or lost its connection)",))
            timer.daemon = True
            timer.start()

    def _set_abort(self, reason: str) -> None:
        """Record why the run must stop and wake the solver's thread if it waits for data
        (an empty sample on its own data key: the FIFO it blocks on has no timeout)."""
        if self._abort_reason is None:
            self._abort_reason = reason
        try:
            if self._session is not None:
                self._session.put(self.keys.data(self.name), b"")
        except Exception:  # noqa: BLE001 - the session may be closing
            pass

    # ---------------------------------------------------------------- blocking helpers
    def _check_abort(self) -> None:
        if self._abort_reason is not None:
            raise CouplingAborted(self._abort_reason)

    def _wait_data(self) -> bytes:
        """The next data message; no time limit of its own (the peer may compute for long:
        the broker's watchdog judges stalls), but the wait ends at once if the run is
        aborted or the peer or the broker disappears (`_set_abort` wakes it)."""
        self._set_phase("waiting")
        while True:
            self._check_abort()
            payload = self._data_sub.recv().payload
            size = len(payload)
            if size > MAX_DATA_BYTES:
                # Not copied out of Zenoh, not decoded: the receiver then sees the defect as
                # a message that never came or, from the real peer, as a rejection below.
                raise self._reject(f"a data message of {size} bytes is over the bound of "
                                   f"{MAX_DATA_BYTES}")
            if size:
                self._set_phase("computing")
                return payload.to_bytes()

    def _set_phase(self, phase: str) -> None:
        if phase != self._phase:
            self._phase, self._phase_since = phase, time.monotonic()

    def _beat(self) -> None:
        """Heartbeat thread: say where this participant is (the broker's watchdog names the
        process that holds a run up), and stop if the broker itself has gone silent."""
        if self._session is None or self._finished:
            return
        now = time.monotonic()
        silent = now - self._broker_beat
        if self._started and silent > self._stall_timeout:
            self._set_abort(f"the broker made no progress for {silent:.0f} s (no heartbeat; "
                            f"frozen or overloaded) while {self.name} was in window "
                            f"{getattr(self, 'window', 0)}; the watchdog's limit is "
                            f"{self._stall_timeout:g} s (coupling.stall_timeout)")
            return
        meta = {"window": getattr(self, "window", 0), "iteration": getattr(self, "iteration", 0),
                "phase": self._phase, "phase_s": round(now - self._phase_since, 3)}
        try:
            self._send(self._beats, self._control(MsgType.HEARTBEAT, meta))
        except Exception:  # noqa: BLE001 - the session may be closing
            return
        if self._pending_windows and self._broker_listening() and \
                time.monotonic() - self._last_report > HEARTBEAT_S:
            # windows completed just before a long wait (a stalled peer) still get recorded
            self._send_reports()

    def _broker_listening(self) -> bool:
        """The broker beat within BROKER_SILENCE_S: it reads what is sent to it. A silent
        (frozen) one may not, and a blocking send to it would hold the sender."""
        return time.monotonic() - self._broker_beat < BROKER_SILENCE_S

    def _wait_for_broker(self) -> None:
        """Before a window: do not run ahead of a broker that has stopped listening (what is
        computed then would never be recorded); go on as soon as it beats again."""
        while not self._broker_listening():
            self._check_abort()
            time.sleep(_POLL)

    def _wait_control(self, types: tuple[MsgType, ...], timeout: float, what: str,
                      resend=None) -> Message:
        """The next control message of one of `types`, resending `resend` every 0.5 s
        (a JOIN sent before the broker is up is simply lost)."""
        deadline = time.monotonic() + timeout
        last_sent = -math.inf
        while True:
            self._check_abort()
            now = time.monotonic()
            if now > deadline:
                raise CouplingError(f"{self.name}: timed out after {timeout:.0f} s waiting for "
                                    f"{what}")
            if resend is not None and now - last_sent > 0.5:
                resend()
                last_sent = now
            try:
                msg = self._ctl.get(timeout=_POLL)
            except queue.Empty:
                continue
            if msg.type in types:
                return msg

    def _send(self, pub, msg: Message) -> None:
        pub.put(encode(msg))

    def _control(self, mtype: MsgType, meta: dict | None = None, **kw) -> Message:
        # The pid tells the broker which process speaks: a second process started under a
        # participant's name by mistake must not be able to stop a healthy run.
        return Message(mtype, self.run_id, self.name, meta={**(meta or {}), "pid": os.getpid()},
                       **kw)

    # ---------------------------------------------------------------- set-up
    def join(self) -> dict:
        """Announce this participant and wait for its case section; returns the section."""
        join = self._control(MsgType.JOIN, {"node": self.node, "protocol_version": PROTOCOL_VERSION,
                                            "software_version": __version__,
                                            "host": socket.gethostname(), "pid": os.getpid()})
        msg = self._wait_control((MsgType.CONFIG,), self.join_timeout,
                                 "the broker to answer (is it running, on the right endpoint and "
                                 "run id?)", resend=lambda: self._send(self._to_broker, join))
        if "error" in msg.meta:
            raise JoinRefused(msg.meta["error"])
        meta = msg.meta
        self.config = meta   # run, coupling and section as the broker sent them
        self.settings = CouplingSettings.from_meta(meta["coupling"], meta["run"])
        if meta["coupling"].get("stall_timeout", 0) > 0:
            self._stall_timeout = float(meta["coupling"]["stall_timeout"])
        names = self.settings.participants
        self.role = "first" if self.name == names[0] else "second"
        # A participant alone (a scene without bodies) has no peer: windows only move time.
        self.peer = None if len(names) == 1 else names[1] if self.role == "first" else names[0]
        if self.peer is not None:
            self._to_peer = self._session.declare_publisher(
                self.keys.data(self.peer), express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)
        return meta["section"]

    def write(self, body: str, data: NodalLoads | BodyState) -> None:
        """Set this participant's output for `body` in the current window (or the initial one)."""
        want = NodalLoads if self.role == "first" else BodyState
        if not isinstance(data, want):
            raise TypeError(f"{self.name} ({self.role} participant) writes {want.__name__}, "
                            f"got {type(data).__name__}")
        if hasattr(self, "bodies"):
            self._check_body(body)
        arrays = {k: np.ascontiguousarray(v, dtype=float) for k, v in data.as_arrays().items()}
        if hasattr(self, "bodies"):
            for k, v in arrays.items():
                if v.shape != self._out_shapes[body][k]:
                    raise ValueError(f"{self.name}: {k} of body {body!r} has shape {v.shape}, "
                                     f"expected {self._out_shapes[body][k]}")
        for k, v in arrays.items():
            if not math.isfinite(v.sum()) and not np.isfinite(v).all():
                raise CouplingError(f"{self.name}: non-finite {k} written for body {body!r} at "
                                    f"t = {getattr(self, 't', 0.0):.6g} s; the solver has "
                                    f"diverged")
        self._out[body] = arrays

    def _is_ragged(self, path: str) -> bool:
        return self._outputs[path][:1] == (RAGGED,)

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
                                    if p != path and self._is_ragged(p))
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
        The first participant may give a body's node count as None: it then takes the
        second's (a fluid builds its envelope from the structure's initial state).
        outputs: {path: row shape}; a shape starting with RAGGED (-1) declares a ragged
        output, whose records hold any number of rows (a particle snapshot)."""
        if self.role == "second" and any(n is None for n in bodies.values()):
            raise CouplingError(f"{self.name}: the second participant must give every body's "
                                f"node count")
        self.bodies = {b: None if n is None else int(n) for b, n in bodies.items()}
        for b in self.bodies:
            check_name(b, "body name")
        self._set_shapes()
        missing = [b for b in self.bodies if b not in self._out]
        if missing and self.role == "second":
            raise CouplingError(f"{self.name}: write() the initial state of bodies {missing} "
                                f"before initialize()")
        initial = self._out
        self._out = {}
        out_fields = LOAD_FIELDS if self.role == "first" else STATE_FIELDS
        for b in initial:
            self.write(b, self._wrap(initial[b], out_fields))
        self._initial_out, self._out = self._out, {}
        self._outputs = {k: tuple(int(x) for x in v) for k, v in (outputs or {}).items()}
        iface = self._control(MsgType.INTERFACE, {"bodies": self.bodies,
                                                  "outputs": {k: list(v) for k, v in
                                                              self._outputs.items()}})
        self._send(self._to_broker, iface)
        start = self._wait_control((MsgType.START,), self.join_timeout, "the START signal")
        if (start.meta or {}).get("error"):
            raise CouplingError(start.meta["error"])
        agreed = (start.meta or {}).get("bodies") or {}
        if any(n is None for n in self.bodies.values()):
            self.bodies = {b: int(agreed[b]) if n is None else n for b, n in self.bodies.items()}
            self._set_shapes()
        self._started = True
        self._broker_beat = time.monotonic()
        s = self.settings
        self.t = 0.0
        self.window = 0
        self.iteration = 0
        self._window_dt = None
        self._fixed_window = s.window if s.window > 0 else None
        self._write_ckpt = s.implicit
        self._read_ckpt = False
        self.not_converged_windows = 0
        self.initial_data = {}
        self._initial_sent = True
        self._clock = time.perf_counter()
        self._window_compute = self._window_wait = self._window_overlap = 0.0
        if self.peer is None:
            if self.bodies:
                raise CouplingError(f"{self.name}: couples bodies {sorted(self.bodies)} but the "
                                    f"case has no second participant")
            self._set_phase("computing")
            return
        self._wait_for_peer_subscriber()
        # Initial data both ways: state S_0 for the first, loads F_0 for the second. The
        # first participant may compute its initial loads from S_0 (write_initial after
        # initialize); they are then sent with its first window.
        self._initial_sent = False
        if self.role == "second":
            self._send_bodies(-1, 0, 0.0, 0.0, self._initial_out, flags=FLAG_CONVERGED)
        elif len(self._initial_out) == len(self.bodies):
            self._send_initial_loads()
        self._in = self._receive_bodies(-1, 0)
        self.initial_data = self._in
        if self.role == "second":
            self._x = self._state_vector(self._initial_out)
            if s.scheme != "parallel-explicit":
                self._in = self._receive_bodies(0, 0)
                self._window_dt = self._last_dt
        self._set_phase("computing")
        self._clock = time.perf_counter()

    def _set_shapes(self) -> None:
        out_fields = LOAD_FIELDS if self.role == "first" else STATE_FIELDS
        in_fields = STATE_FIELDS if self.role == "first" else LOAD_FIELDS
        self._out_shapes = {b: {f: (n, c) for f, c in out_fields.items()} for b, n in
                            self.bodies.items()}
        self._in_wire_shapes = {f"{b}/{f}": (n, c) for b, n in self.bodies.items()
                                for f, c in in_fields.items()}

    def write_initial(self, body: str, data: NodalLoads) -> None:
        """First participant: the loads at the start time, if computed after initialize()."""
        if self.role != "first" or self._initial_sent:
            raise CouplingError(f"{self.name}: write_initial() is for the first participant, "
                                f"before its first advance()")
        self._check_body(body)
        self.write(body, data)
        self._initial_out[body] = self._out.pop(body)

    def _send_initial_loads(self) -> None:
        missing = [b for b in self.bodies if b not in self._initial_out]
        if missing:
            raise CouplingError(f"{self.name}: no initial loads for bodies {missing}: write() "
                                f"them before initialize() or write_initial() them before the "
                                f"first advance()")
        self._send_bodies(-1, 0, 0.0, 0.0, self._initial_out)
        self._initial_sent = True

    def _wait_for_peer_subscriber(self) -> None:
        timeout = self.join_timeout   # the peers' direct link may take long on a loaded machine
        deadline = time.monotonic() + timeout
        while not self._to_peer.matching_status.matching:
            self._check_abort()
            if time.monotonic() > deadline:
                raise CouplingError(f"{self.name}: no route to participant {self.peer!r} "
                                    f"after {timeout:.0f} s")
            time.sleep(0.01)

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
        """Largest window the first participant may propose now (fixed window, end time)."""
        remaining = self.settings.end_time - self.t
        return min(self._fixed_window, remaining) if self._fixed_window else remaining

    def window_size(self) -> float:
        """The current window's size, for the second participant (set by the first)."""
        if self.role == "first":
            return self._window_dt if self.iteration > 0 else self.max_window_size()
        if self.settings.scheme == "parallel-explicit":
            return self.max_window_size()
        return self._window_dt

    def read(self, body: str) -> NodalLoads | BodyState:
        self._check_body(body)
        fields = STATE_FIELDS if self.role == "first" else LOAD_FIELDS
        return self._wrap(self._in[body], fields)

    def read_initial(self, body: str) -> NodalLoads | BodyState:
        """The peer's initial data (loads or state at the start time)."""
        self._check_body(body)
        fields = STATE_FIELDS if self.role == "first" else LOAD_FIELDS
        return self._wrap(self.initial_data[body], fields)

    def _reject(self, why: str) -> CouplingError:
        reason = f"{self.name} rejected a message: {why}"
        self.abort(reason)
        return CouplingError(reason)

    def advance(self, dt: float, meanwhile=None) -> None:
        """Send this window's data, receive the peer's, move on (or repeat the window).

        meanwhile: a callable of the solver's own work that does not change the data just
        written (e.g. the end of a step whose loads are already known); it runs in a thread
        while this participant waits for its peer, and must release the GIL to help. Its
        time is reported as overlap_s (compute hidden behind the exchange); its exception,
        if any, is raised here."""
        self._check_abort()
        self._wait_for_broker()
        start = time.perf_counter()
        compute = start - self._clock
        dt = float(dt)
        missing = [b for b in self.bodies if b not in self._out]
        if missing:
            raise CouplingError(f"{self.name}: no data written for bodies {missing} in window "
                                f"{self.window}")
        self._check_dt(dt)
        k, i = self.window, self.iteration
        residual, converged, limit_hit = 0.0, True, False
        overlap = 0.0
        if self.peer is None:
            if meanwhile is not None:
                t0 = time.perf_counter()
                meanwhile()
                overlap = time.perf_counter() - t0
        elif self.role == "first":
            if not self._initial_sent:
                self._send_initial_loads()
            self._send_bodies(k, i, self.t, dt)
            worker = _Meanwhile(meanwhile) if meanwhile is not None else None
            try:
                self._in = self._receive_bodies(k, i)
            finally:
                if worker is not None:
                    worker.join()
            overlap = worker.seconds if worker is not None else 0.0
            converged, limit_hit, residual = self._verdict
        else:
            if meanwhile is not None:
                raise CouplingError(f"{self.name}: advance(meanwhile=...) is for the first "
                                    f"participant")
            send = self._out
            if self.settings.implicit:
                converged, limit_hit, residual = self._measure_and_accelerate(k, i)
                if not converged:
                    send = self._accelerated
            flags = (FLAG_CONVERGED if converged else FLAG_ITERATE) | \
                (FLAG_NOT_CONVERGED if limit_hit else 0)
            self._send_bodies(k, i, self.t, dt, send, flags=flags, meta={"residual": residual})
        if converged:
            # Fixed windows: t = k * window, no summed drift. Either way a remainder below
            # 1e-9 of the window is rounding, not a window of its own: snap to the end.
            t_new = (k + 1) * self._fixed_window if self._fixed_window and \
                dt == self._fixed_window else self.t + dt
            if self.settings.end_time - t_new <= 1e-9 * dt:
                t_new = self.settings.end_time
            self.t = t_new
            self.not_converged_windows += int(limit_hit)
            report = (k, i + 1, dt, residual, not limit_hit)
            self.window += 1
            self.iteration = 0
            self._write_ckpt = self.settings.implicit
            if self.role == "second" and self.settings.implicit:
                self._x = self._state_vector(self._out)
        else:
            report = None
            self.iteration += 1
            self._read_ckpt = True
        records, self._records = self._records, {}
        self._out = {}
        if self.role == "second":
            if self.peer is not None and self.is_coupling_ongoing():
                if self.settings.scheme == "parallel-explicit":
                    self._in = self._receive_bodies(k, 0)
                else:
                    self._in = self._receive_bodies(self.window, self.iteration)
                    self._window_dt = self._last_dt
        else:
            self._window_dt = dt
        # a window's compute and wait times add up over its iterations
        now = time.perf_counter()
        self._window_compute += compute
        self._window_wait += now - start
        self._window_overlap += overlap
        if report is not None:
            self._records = records
            self._report(*report, self._window_compute, self._window_wait,
                         self._window_overlap)
            self._records = {}
            self._window_compute = self._window_wait = self._window_overlap = 0.0
        self._clock = now

    def finalize(self) -> None:
        """Tell the broker this participant is done, wait for its STOP, close the session."""
        if self._started and self.is_coupling_ongoing():
            reason = (f"{self.name} finalized at t = {self.t:.6g} s, before the end time "
                      f"{self.settings.end_time:g} s")
            self.abort(reason)
            raise CouplingError(reason)
        self._finished = True
        self._set_phase("finalizing")
        try:
            self._send_reports()
            self._send(self._to_broker, self._control(MsgType.DONE, {
                "time": getattr(self, "t", 0.0),
                "windows": getattr(self, "window", 0),
                "not_converged_windows": getattr(self, "not_converged_windows", 0)}))
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and "broker" in self._members:
                try:
                    msg = self._ctl.get(timeout=_POLL)
                except queue.Empty:
                    continue
                if msg.type in (MsgType.STOP, MsgType.ABORT):
                    break
        finally:
            self.close()

    def abort(self, reason: str, ack_timeout: float = 2.0) -> None:
        """Tell everyone to stop because of a failure in this participant. Waits (briefly)
        for the broker to pass the ABORT on before leaving: a session closed at once drops
        this participant's liveliness token, which could reach the broker first and be
        recorded as "disappeared" instead of the reason."""
        self._finished = True
        msg = self._control(MsgType.ABORT, {"reason": reason[:4000]})
        listening = self._broker_listening()   # else nothing that could block is sent
        try:
            if listening:
                self._send_reports()
            self._send(self._to_broker if listening else self._beats, msg)  # broker tells all
            if "broker" in self._members and listening:
                self._broker_acked.wait(ack_timeout)
            else:
                time.sleep(0.05)  # let Zenoh flush before the session closes
        except Exception:  # noqa: BLE001 - the session may already be gone
            pass
        self.close()

    @property
    def must_exit_now(self) -> bool:
        """The session was left open to a frozen broker: the process should end with
        os._exit, since the interpreter's clean-up would try to close it again."""
        return self._abandoned is not None

    def close(self) -> None:
        self._heartbeat.stop()
        if self._session is None:
            return
        if self._started and not self._broker_listening():
            # Closing links to a broker that does not read (frozen) blocks until Zenoh's
            # close times out (10 s, and a panic when the session is dropped, measured):
            # keep the session referenced and let the process end without closing it
            # (`must_exit_now`; protocol.runner ends the process with os._exit).
            self._abandoned, self._session = self._session, None
            return
        try:
            self._token.undeclare()
            self._session.close()
        except Exception:  # noqa: BLE001
            pass
        self._session = None

    # ---------------------------------------------------------------- internals
    def _check_body(self, body: str) -> None:
        if body not in self.bodies:
            raise KeyError(f"{self.name}: unknown body {body!r}; the interface has "
                           f"{sorted(self.bodies)}")

    def _check_dt(self, dt: float) -> None:
        if not (dt > 0 and math.isfinite(dt)):
            raise CouplingError(f"{self.name}: window size must be positive and finite, got {dt}")
        expected = None
        if self.role == "second" or self.iteration > 0:
            expected = self.window_size()
        elif self._fixed_window:
            expected = self.max_window_size()
        if expected is not None and abs(dt - expected) > 1e-12 * max(expected, 1e-300):
            raise CouplingError(f"{self.name}: advance({dt!r}) but window {self.window} is "
                                f"{expected!r} s long")
        remaining = self.settings.end_time - self.t
        if dt > remaining * (1 + 1e-12):
            raise CouplingError(f"{self.name}: window of {dt} s overshoots the end time "
                                f"({remaining} s left)")

    @staticmethod
    def _wrap(arrays: dict, fields: dict):
        cls = NodalLoads if fields is LOAD_FIELDS else BodyState
        return cls(**{f: arrays[f] for f in fields})

    def _send_bodies(self, k, i, t, dt, data=None, flags=0, meta=None) -> None:
        """One message with every body's arrays, named '<body>/<field>'."""
        mtype = MsgType.LOADS if self.role == "first" else MsgType.STATE
        data = data if data is not None else self._out
        arrays = {f"{b}/{f}": a for b in self.bodies for f, a in data[b].items()}
        body = next(iter(self.bodies)) if len(self.bodies) == 1 else "*"
        self._send(self._to_peer, Message(mtype, self.run_id, self.name, body, k, i, t, dt,
                                          flags, meta, arrays))

    def _receive_bodies(self, k, i) -> dict[str, dict[str, np.ndarray]]:
        mtype = MsgType.STATE if self.role == "first" else MsgType.LOADS
        raw = self._wait_data()
        try:
            msg = expect(decode(raw), run_id=self.run_id, types=mtype, sender=self.peer,
                         window=k, iteration=i, shapes=self._in_wire_shapes)
            if mtype == MsgType.STATE and not msg.flags & (FLAG_CONVERGED | FLAG_ITERATE):
                raise ProtocolError(f"{msg.describe()}: carries no iterate/converged verdict")
        except ProtocolError as e:
            raise self._reject(str(e)) from None
        self._last_dt = msg.dt
        self._verdict = (bool(msg.flags & FLAG_CONVERGED), bool(msg.flags & FLAG_NOT_CONVERGED),
                         float((msg.meta or {}).get("residual", 0.0)))
        got = {b: {} for b in self.bodies}
        for name, a in msg.arrays.items():
            b, f = name.split("/", 1)
            got[b][f] = a.copy()
        return got

    # Implicit coupling, second participant: convergence and acceleration of the state.
    def _state_vector(self, data) -> np.ndarray:
        return np.concatenate([data[b][f].ravel() for b in self.bodies for f in STATE_FIELDS])

    def _blocks(self):
        blocks, pos = {f: [] for f in STATE_FIELDS}, 0
        for b, n in self.bodies.items():
            for f, c in STATE_FIELDS.items():
                blocks[f].append(slice(pos, pos + n * c))
                pos += n * c
        return blocks

    def _measure_and_accelerate(self, k, i) -> tuple[bool, bool, float]:
        s = self.settings
        x, hx = self._x, self._state_vector(self._out)
        blocks = self._blocks()
        worst = 0.0
        converged = True
        for f, sl in blocks.items():
            r = np.concatenate([(hx - x)[b] for b in sl])
            h = np.concatenate([hx[b] for b in sl])
            rn, hn = np.linalg.norm(r), np.linalg.norm(h)
            if rn > s.relative_tolerance * hn + s.absolute_tolerance:
                converged = False
            if hn > 0:
                worst = max(worst, rn / hn)
            elif rn > 0:
                worst = max(worst, math.inf)
        if i == 0:
            scale = np.ones_like(hx)
            for f, sl in blocks.items():
                norm = np.linalg.norm(np.concatenate([hx[b] for b in sl]))
                for b in sl:
                    scale[b] = 1.0 / norm if norm > 0 else 1.0
            if not hasattr(self, "_acc"):
                self._acc = make_accelerator(s.acceleration, s.relaxation, s.iqn_reuse_windows)
            self._acc.start_window(scale)
        if converged or i + 1 >= s.max_iterations:
            limit_hit = not converged
            if limit_hit and s.on_max_iterations == "stop":
                reason = (f"window {k} (t = {self.t:.6g} s) did not converge in "
                          f"{s.max_iterations} iterations: relative residual {worst:.3e} > "
                          f"tolerance {s.relative_tolerance:g}; raise coupling.max_iterations, "
                          f"use a stronger acceleration or set on_max_iterations = \"warn\"")
                self.abort(reason)
                raise CouplingError(reason)
            self._acc.end_window()
            return True, limit_hit, worst
        x_new = self._acc.next(x, hx)
        # Unit quaternions stay unit after acceleration.
        acc = {}
        pos = 0
        for b, n in self.bodies.items():
            acc[b] = {}
            for f, c in STATE_FIELDS.items():
                a = x_new[pos:pos + n * c].reshape(n, c).copy()
                if f == "orientation":
                    a /= np.linalg.norm(a, axis=1, keepdims=True)
                acc[b][f] = a
                pos += n * c
        self._accelerated = acc
        self._x = self._state_vector(acc)
        return False, False, worst

    def _report(self, k, iterations, dt, residual, converged, compute, wait,
                overlap=0.0) -> None:
        ragged = any(self._is_ragged(p) for p in self._records)
        if ragged and any(self._is_ragged(p) for p in self._pending_records):
            # a snapshot still waits (the broker was briefly silent): it leaves first, so
            # that no message carries two (each may take most of MAX_CONTROL_BYTES)
            self._send_reports()
        with self._report_lock:
            self._pending_windows.append({
                "window": k, "time": self.t, "dt": dt, "iterations": iterations,
                "residual": residual, "converged": converged, "compute_s": compute,
                "wait_s": wait, "overlap_s": overlap})
            for path, a in self._records.items():
                self._pending_records.setdefault(path, []).append(a)
        # a snapshot leaves at once (when the broker listens; else the heartbeat sends it)
        if (ragged or time.monotonic() - self._last_report >= self.report_interval) and \
                self._broker_listening():   # (else the heartbeat sends them later)
            self._send_reports()

    def _send_reports(self) -> None:
        """One REPORT for every window completed since the last: rows stacked per output."""
        with self._report_lock:
            if not self._pending_windows:
                return
            windows, records = self._pending_windows, self._pending_records
            self._pending_windows, self._pending_records = [], {}
            self._last_report = time.monotonic()
            # fixed-shape rows are stacked, a ragged output's rows follow one another
            arrays = {path: np.concatenate(rows) if self._is_ragged(path)
                      else np.stack(rows) for path, rows in records.items()}
            last = windows[-1]
            meta = {"windows": windows, "pid": os.getpid()}
            ragged = [p for p in arrays if self._is_ragged(p)]
            if ragged:
                meta["ragged"] = ragged
            msg = Message(MsgType.REPORT, self.run_id, self.name, "", last["window"],
                          last["iterations"] - 1, last["time"], last["dt"], 0, meta, arrays)
            self._send(self._to_broker, msg)
