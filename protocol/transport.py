"""The transport under a Participant: its Zenoh session and everything that is not the
coupling scheme.

It owns the keys a participant listens on (its control key, the broadcast key, its data key
through a Rust-side FIFO, the liveliness of the run), the publishers (to the broker, its
heartbeats, one per peer), the wait for data that ends at once when the run is aborted or a
peer or the broker disappears, the heartbeat that tells the broker where this participant
is, and the batched reports of completed windows and their output records. A scheme
(protocol.schemes) sends and receives through it; the Participant API (protocol.participant)
sits on top of both.
"""
from __future__ import annotations

import math
import os
import queue
import socket
import sys
import threading
import time

import numpy as np
import zenoh

from . import __version__
from .messages import (MAX_CONTROL_BYTES, MAX_DATA_BYTES, PROTOCOL_VERSION, RAGGED, Message,
                       MsgType, ProtocolError, check_control, decode, encode)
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


class CouplingError(RuntimeError):
    """The coupled run cannot go on: a peer died, the broker aborted, a window diverged."""


class JoinRefused(CouplingError):
    """The broker refused this participant (not in the case, already joined, run started)."""


class CouplingAborted(CouplingError):
    """Another process (or the broker) stopped the run; `reason` says why."""


class _Heartbeat(threading.Thread):
    """Calls transport.beat() every HEARTBEAT_S while the transport lives. A Python thread:
    a solver that holds the GIL for long delays it, which the watchdog's limit (many window
    times) allows for."""

    def __init__(self, transport):
        super().__init__(name="cosim-heartbeat", daemon=True)
        self._t, self._halt = transport, threading.Event()
        self.start()

    def run(self):
        while not self._halt.wait(HEARTBEAT_S):
            self._t.beat()

    def stop(self):
        self._halt.set()


class Transport:
    def __init__(self, name: str, node: str, *, run_id: str, connect: list[str],
                 listen: list[str] | None = None, join_timeout: float = 60.0,
                 credentials: Credentials | None = None):
        self.name = check_name(name)
        self.node = node
        self.keys = Keys(run_id)
        self.run_id = run_id
        self.join_timeout = join_timeout
        self.abort_reason: str | None = None
        self._ctl: queue.SimpleQueue = queue.SimpleQueue()
        self.members: set[str] = set()
        self.peers: set[str] = set()    # whose disappearance stops this participant
        self.finished = False
        self.started = False
        self.where = (0, 0)              # (window, iteration), for heartbeats and messages
        self._warnings = 0
        self._phase, self._phase_since = "setup", time.monotonic()
        self._broker_beat = time.monotonic()
        self.stall_timeout = STARTUP_STALL_S
        self._broker_acked = threading.Event()
        self._abandoned = None   # a session left open to a frozen broker (close)
        # Retrying the connection for the whole join timeout: on a loaded machine the
        # broker's router may come up late.
        self.session = open_session(session_config(
            "peer", connect=connect,
            listen=listen if listen is not None else ["tcp/127.0.0.1:0"],
            connect_timeout=join_timeout, credentials=credentials),
            who=f"{name}: ")
        s = self.session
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
        self._to_peer: dict[str, zenoh.Publisher] = {}
        # Completed windows are reported to the broker in batches: a message per window
        # woke the broker twice per window and cost the solvers CPU on a 2-core machine.
        # A process killed with -9 loses at most this much of its own records.
        self.report_interval = 0.05  # s
        self._outputs: dict[str, tuple] = {}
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
                self.stall_timeout = float(limit)
            return
        if msg.type in (MsgType.ABORT, MsgType.STOP):
            self._broker_acked.set()
        if msg.type == MsgType.ABORT:
            self.set_abort(msg.meta["reason"])
        self._ctl.put(msg)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        who = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self.members.add(who)
            return
        self.members.discard(who)
        if self.finished or not self.started:
            if who == "broker" and not self.finished:
                self.set_abort("the broker disappeared")
            return
        if who == "broker":
            self.set_abort("the broker disappeared (its process died or lost its connection)")
        elif who in self.peers:
            # A peer that failed sends its reason to the broker just before it leaves; the
            # broker's ABORT with it may arrive after the peer's token goes (another route).
            # Wait for it a moment, so the recorded cause is the real one.
            timer = threading.Timer(PEER_GONE_GRACE_S, self.set_abort, (
                f"participant {who!r} disappeared (its process died or lost its connection)",))
            timer.daemon = True
            timer.start()

    def set_abort(self, reason: str) -> None:
        """Record why the run must stop and wake the solver's thread if it waits for data
        (an empty sample on its own data key: the FIFO it blocks on has no timeout)."""
        if self.abort_reason is None:
            self.abort_reason = reason
        try:
            if self.session is not None:
                self.session.put(self.keys.data(self.name), b"")
        except Exception:  # noqa: BLE001 - the session may be closing
            pass

    # ---------------------------------------------------------------- blocking helpers
    def check_abort(self) -> None:
        if self.abort_reason is not None:
            raise CouplingAborted(self.abort_reason)

    def wait_data(self) -> bytes:
        """The next data message; no time limit of its own (a peer may compute for long:
        the broker's watchdog judges stalls), but the wait ends at once if the run is
        aborted or a peer or the broker disappears (`set_abort` wakes it)."""
        self.set_phase("waiting")
        while True:
            self.check_abort()
            payload = self._data_sub.recv().payload
            size = len(payload)
            if size > MAX_DATA_BYTES:
                # Not copied out of Zenoh, not decoded: the receiver then sees the defect as
                # a message that never came or, from the real peer, as a rejection below.
                raise self.reject(f"a data message of {size} bytes is over the bound of "
                                  f"{MAX_DATA_BYTES}")
            if size:
                self.set_phase("computing")
                return payload.to_bytes()

    def reject(self, why: str) -> CouplingError:
        reason = f"{self.name} rejected a message: {why}"
        self.abort(reason)
        return CouplingError(reason)

    def set_phase(self, phase: str) -> None:
        if phase != self._phase:
            self._phase, self._phase_since = phase, time.monotonic()

    def beat(self) -> None:
        """Heartbeat thread: say where this participant is (the broker's watchdog names the
        process that holds a run up), and stop if the broker itself has gone silent."""
        if self.session is None or self.finished:
            return
        now = time.monotonic()
        silent = now - self._broker_beat
        window, iteration = self.where
        if self.started and silent > self.stall_timeout:
            self.set_abort(f"the broker made no progress for {silent:.0f} s (no heartbeat; "
                           f"frozen or overloaded) while {self.name} was in window "
                           f"{window}; the watchdog's limit is "
                           f"{self.stall_timeout:g} s (coupling.stall_timeout)")
            return
        meta = {"window": window, "iteration": iteration,
                "phase": self._phase, "phase_s": round(now - self._phase_since, 3)}
        try:
            self._send(self._beats, self.control(MsgType.HEARTBEAT, meta))
        except Exception:  # noqa: BLE001 - the session may be closing
            return
        if self._pending_windows and self.broker_listening() and \
                time.monotonic() - self._last_report > HEARTBEAT_S:
            # windows completed just before a long wait (a stalled peer) still get recorded
            self.send_reports()

    def broker_listening(self) -> bool:
        """The broker beat within BROKER_SILENCE_S: it reads what is sent to it. A silent
        (frozen) one may not, and a blocking send to it would hold the sender."""
        return time.monotonic() - self._broker_beat < BROKER_SILENCE_S

    def wait_for_broker(self) -> None:
        """Before a window: do not run ahead of a broker that has stopped listening (what is
        computed then would never be recorded); go on as soon as it beats again."""
        while not self.broker_listening():
            self.check_abort()
            time.sleep(_POLL)

    def wait_control(self, types: tuple[MsgType, ...], timeout: float, what: str,
                     resend=None) -> Message:
        """The next control message of one of `types`, resending `resend` every 0.5 s
        (a JOIN sent before the broker is up is simply lost)."""
        deadline = time.monotonic() + timeout
        last_sent = -math.inf
        while True:
            self.check_abort()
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

    @staticmethod
    def _send(pub, msg: Message) -> None:
        pub.put(encode(msg))

    def control(self, mtype: MsgType, meta: dict | None = None, **kw) -> Message:
        # The pid tells the broker which process speaks: a second process started under a
        # participant's name by mistake must not be able to stop a healthy run.
        return Message(mtype, self.run_id, self.name, meta={**(meta or {}), "pid": os.getpid()},
                       **kw)

    def to_broker(self, msg: Message) -> None:
        self._send(self._to_broker, msg)

    # ---------------------------------------------------------------- data plane
    def connect_peers(self, peers) -> None:
        """Publishers to each peer's data key; their disappearance now stops this one."""
        self.peers = set(peers)
        for peer in peers:
            self._to_peer[peer] = self.session.declare_publisher(
                self.keys.data(peer), express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)

    def wait_for_peer_subscribers(self) -> None:
        timeout = self.join_timeout   # the peers' direct links may take long on a loaded machine
        deadline = time.monotonic() + timeout
        for peer, pub in self._to_peer.items():
            while not pub.matching_status.matching:
                self.check_abort()
                if time.monotonic() > deadline:
                    raise CouplingError(f"{self.name}: no route to participant {peer!r} "
                                        f"after {timeout:.0f} s")
                time.sleep(0.01)

    def send_data(self, peer: str, msg: Message) -> None:
        self._send(self._to_peer[peer], msg)

    # ---------------------------------------------------------------- set-up and end
    def join(self) -> dict:
        """Announce this participant and wait for its CONFIG; returns the CONFIG's meta."""
        join = self.control(MsgType.JOIN, {"node": self.node, "protocol_version": PROTOCOL_VERSION,
                                           "software_version": __version__,
                                           "host": socket.gethostname(), "pid": os.getpid()})
        msg = self.wait_control((MsgType.CONFIG,), self.join_timeout,
                                "the broker to answer (is it running, on the right endpoint and "
                                "run id?)", resend=lambda: self.to_broker(join))
        if "error" in msg.meta:
            raise JoinRefused(msg.meta["error"])
        if msg.meta["coupling"].get("stall_timeout", 0) > 0:
            self.stall_timeout = float(msg.meta["coupling"]["stall_timeout"])
        return msg.meta

    def declare_interface(self, bodies: dict, outputs: dict[str, tuple]) -> dict:
        """Send the interface, wait for START; returns the node counts the broker agreed."""
        self._outputs = outputs
        self.to_broker(self.control(MsgType.INTERFACE, {
            "bodies": bodies, "outputs": {k: list(v) for k, v in outputs.items()}}))
        start = self.wait_control((MsgType.START,), self.join_timeout, "the START signal")
        if (start.meta or {}).get("error"):
            raise CouplingError(start.meta["error"])
        self.started = True
        self._broker_beat = time.monotonic()
        return (start.meta or {}).get("bodies") or {}

    def finish(self, meta: dict) -> None:
        """Tell the broker this participant is done, wait for its STOP, close the session."""
        self.finished = True
        self.set_phase("finalizing")
        try:
            self.send_reports()
            self.to_broker(self.control(MsgType.DONE, meta))
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and "broker" in self.members:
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
        self.finished = True
        msg = self.control(MsgType.ABORT, {"reason": reason[:4000]})
        listening = self.broker_listening()   # else nothing that could block is sent
        try:
            if listening:
                self.send_reports()
            self._send(self._to_broker if listening else self._beats, msg)  # broker tells all
            if "broker" in self.members and listening:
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
        if self.session is None:
            return
        if self.started and not self.broker_listening():
            # Closing links to a broker that does not read (frozen) blocks until Zenoh's
            # close times out (10 s, and a panic when the session is dropped, measured):
            # keep the session referenced and let the process end without closing it
            # (`must_exit_now`; protocol.runner ends the process with os._exit).
            self._abandoned, self.session = self.session, None
            return
        try:
            self._token.undeclare()
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
        self.session = None

    # ---------------------------------------------------------------- reports
    def is_ragged(self, path: str) -> bool:
        return self._outputs[path][:1] == (RAGGED,)

    def report(self, row: dict, records: dict[str, np.ndarray]) -> None:
        """Queue one completed window (its coupling row and output records) for the broker."""
        ragged = any(self.is_ragged(p) for p in records)
        if ragged and any(self.is_ragged(p) for p in self._pending_records):
            # a snapshot still waits (the broker was briefly silent): it leaves first, so
            # that no message carries two (each may take most of MAX_CONTROL_BYTES)
            self.send_reports()
        with self._report_lock:
            self._pending_windows.append(row)
            for path, a in records.items():
                self._pending_records.setdefault(path, []).append(a)
        # a snapshot leaves at once (when the broker listens; else the heartbeat sends it)
        if (ragged or time.monotonic() - self._last_report >= self.report_interval) and \
                self.broker_listening():   # (else the heartbeat sends them later)
            self.send_reports()

    def send_reports(self) -> None:
        """One REPORT for every window completed since the last: rows stacked per output."""
        with self._report_lock:
            if not self._pending_windows:
                return
            windows, records = self._pending_windows, self._pending_records
            self._pending_windows, self._pending_records = [], {}
            self._last_report = time.monotonic()
            # fixed-shape rows are stacked, a ragged output's rows follow one another
            arrays = {path: np.concatenate(rows) if self.is_ragged(path)
                      else np.stack(rows) for path, rows in records.items()}
            last = windows[-1]
            meta = {"windows": windows, "pid": os.getpid()}
            ragged = [p for p in arrays if self.is_ragged(p)]
            if ragged:
                meta["ragged"] = ragged
            msg = Message(MsgType.REPORT, self.run_id, self.name, "", last["window"],
                          last["iterations"] - 1, last["time"], last["dt"], 0, meta, arrays)
            self.to_broker(msg)
