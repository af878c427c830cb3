"""The coupling schemes: what crosses the interface in a window, in which order, and when a
window is complete.

A run is a star (protocol.topology): the hub writes every body's loads and proposes each
window's size; each leaf writes the state of its own bodies. A scheme has a hub half and a
leaf half; the Participant calls the half its role needs and never looks inside.

- SerialExplicit, the DualSPHysics-Chrono order: the hub sends F_k computed with S_k to every
  leaf, the leaves advance at once to S_k+1 and send it back, the hub goes on with S_k+1.
- ParallelExplicit: hub and leaves advance at once on the data of the window's start (needs a
  fixed window, since no one can propose it).
- SerialImplicit: as serial-explicit, repeated from a checkpoint until the interface state
  converges. The hub measures the residual of every body's state at once (one measure per
  field over all bodies of all leaves) and accelerates the joint state (constant, Aitken or
  IQN-ILS): preCICE's multi-coupling, where one participant owns the acceleration. It sends
  its verdict to every leaf, so that all repeat or all move on together.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from .acceleration import make_accelerator
from .data import LOAD_FIELDS, STATE_FIELDS
from .messages import (FLAG_CONVERGED, FLAG_ITERATE, FLAG_NOT_CONVERGED, Message, MsgType,
                       ProtocolError, decode, expect)
from .topology import LOADS, Topology
from .transport import CouplingError, Transport

FIELDS = {LOADS: LOAD_FIELDS, "state": STATE_FIELDS}
MSG_TYPE = {LOADS: MsgType.LOADS, "state": MsgType.STATE}


@dataclass(frozen=True)
class Verdict:
    converged: bool = True
    limit_hit: bool = False   # converged only because max_iterations was reached
    residual: float = 0.0


class _Meanwhile(threading.Thread):
    """Runs the hub's own work while it waits for the leaves (Participant.advance)."""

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


class Link:
    """The data plane of one participant: one message per peer and exchange, each holding
    one array per field with the rows of that peer's bodies one after another."""

    def __init__(self, transport: Transport, topology: Topology, me: str,
                 counts: dict[str, int]):
        self.transport, self.me = transport, me
        self.writes = topology.writes(me)
        self.reads = None if self.writes is None else \
            ("state" if self.writes == LOADS else LOADS)
        self.peers = topology.peers(me)
        self.bodies = {p: (topology.bodies_of(p) if self.writes == LOADS
                           else topology.bodies_of(me)) for p in self.peers}
        self.counts = counts
        # On the wire each field is one array: the rows of the peer's bodies one after
        # another, in the exchange's order (per-body arrays cost about 15 us each to
        # decode: 140 us per blade and window, as much as the beam itself).
        self._rows = {p: self._offsets(bodies) for p, bodies in self.bodies.items()}
        fields = FIELDS.get(self.reads, {})
        self._in_shapes = {p: {f: (self._rows[p][-1][2], c) for f, c in fields.items()}
                           for p in self.bodies}
        self.last_dt = 0.0   # the dt of the last message received (a leaf's window size)
        self._early: dict[str, Message] = {}

    def _offsets(self, bodies):
        rows, start = [], 0
        for b in bodies:
            rows.append((b, start, start + self.counts[b]))
            start += self.counts[b]
        return rows

    def send(self, k, i, t, dt, data, flags=0, meta=None) -> None:
        """One message to every peer; the initial one (k = -1) names its bodies in order,
        so that the receiver can check it splits the rows as the sender stacked them."""
        run_id = self.transport.run_id
        fields = FIELDS[self.writes]
        for peer, bodies in self.bodies.items():
            arrays = {f: data[bodies[0]][f] if len(bodies) == 1 else
                      np.concatenate([data[b][f] for b in bodies]) for f in fields}
            body = bodies[0] if len(bodies) == 1 else "*"
            m = {**(meta or {}), "bodies": bodies} if k == -1 else meta
            self.transport.send_data(peer, Message(
                MSG_TYPE[self.writes], run_id, self.me, body, k, i, t, dt, flags, m, arrays))

    def _layout(self, peer) -> str:
        rows = self._rows.get(peer, [])
        if len(rows) < 2:
            return ""
        shown = ", ".join(f"{b} {start}-{stop - 1}" for b, start, stop in rows[:12])
        return f" (its rows: {shown}{', ...' if len(rows) > 12 else ''})"

    def send_verdict(self, k, i, verdict: Verdict) -> None:
        flags = (FLAG_CONVERGED if verdict.converged else FLAG_ITERATE) | \
            (FLAG_NOT_CONVERGED if verdict.limit_hit else 0)
        for peer in self.peers:
            self.transport.send_data(peer, Message(
                MsgType.VERDICT, self.transport.run_id, self.me, "*", k, i, 0.0, 0.0, flags,
                {"residual": verdict.residual}, {}))

    def _next(self, types, k, i, waiting):
        """The next message of window k, iteration i from one of `waiting`. In the
        parallel scheme a leaf may run one window ahead of another (it needs only the hub's
        loads): its next message waits here until the hub asks for that window."""
        while True:
            early = next((self._early.pop(p) for p in sorted(waiting) if p in self._early),
                         None)
            msg = early if early is not None else self._decode(self.transport.wait_data())
            try:
                if msg.sender in self.peers and msg.sender not in waiting:
                    if msg.sender in self._early:
                        raise ProtocolError(f"{msg.describe()}: {msg.sender!r} is more than "
                                            f"one window ahead")
                    self._early[msg.sender] = msg
                    continue
                if msg.sender not in waiting:
                    raise ProtocolError(f"{msg.describe()}: expected it from "
                                        f"{' or '.join(map(repr, sorted(waiting)))}")
                try:
                    msg = expect(msg, run_id=self.transport.run_id, types=types, window=k,
                                 iteration=i, shapes=None if types == MsgType.VERDICT
                                 else self._in_shapes[msg.sender])
                except ProtocolError as e:
                    raise ProtocolError(f"{e}{self._layout(msg.sender)}") from None
                expected = self.bodies[msg.sender]
                if k == -1 and (msg.meta or {}).get("bodies") != expected:
                    raise ProtocolError(f"{msg.describe()}: its bodies come in the order "
                                        f"{(msg.meta or {}).get('bodies')}, this participant "
                                        f"expects {expected} (coupling.exchange differs?)")
                return msg
            except ProtocolError as e:
                raise self.transport.reject(str(e)) from None

    def _decode(self, raw: bytes) -> Message:
        try:
            return decode(raw)
        except ProtocolError as e:
            raise self.transport.reject(str(e)) from None

    def receive(self, k, i) -> dict[str, dict[str, np.ndarray]]:
        """One message from every peer for window k, iteration i; every body's fields."""
        got, waiting = {}, set(self.peers)
        while waiting:
            msg = self._next(MSG_TYPE[self.reads], k, i, waiting)
            waiting.discard(msg.sender)
            self.last_dt = msg.dt
            for f, a in msg.arrays.items():
                a = a.copy()   # out of the message's buffer; each body gets its rows
                for b, start, stop in self._rows[msg.sender]:
                    got.setdefault(b, {})[f] = a[start:stop]
        return got

    def receive_verdict(self, k, i) -> Verdict:
        msg = self._next(MsgType.VERDICT, k, i, set(self.peers))
        if not msg.flags & (FLAG_CONVERGED | FLAG_ITERATE):
            raise self.transport.reject(f"{msg.describe()}: carries no iterate/converged "
                                        f"verdict")
        return Verdict(bool(msg.flags & FLAG_CONVERGED), bool(msg.flags & FLAG_NOT_CONVERGED),
                       float((msg.meta or {}).get("residual", 0.0)))


class SerialExplicit:
    implicit = False

    def __init__(self, link: Link, settings):
        self.link, self.settings = link, settings

    def hub_advance(self, k, i, t, dt, out, meanwhile=None):
        """Send the loads, receive every leaf's state, judge the window (the leaves hear
        the verdict while the hub's own work may still run). Returns ((states, verdict),
        overlap_s)."""
        self.link.send(k, i, t, dt, out)
        worker = _Meanwhile(meanwhile) if meanwhile is not None else None
        try:
            judged = self.judge(k, i, t, self.link.receive(k, i))
        finally:
            if worker is not None:
                worker.join()
        return judged, worker.seconds if worker is not None else 0.0

    def judge(self, k, i, t, states):
        return states, Verdict()

    def leaf_advance(self, k, i, t, dt, out) -> Verdict:
        self.link.send(k, i, t, dt, out, flags=FLAG_CONVERGED)
        return Verdict()

    def leaf_first(self):
        """A leaf's loads for window 0, received during initialize (None: it has them)."""
        return self.link.receive(0, 0)

    def leaf_next(self, k_done, window, iteration):
        """The loads a leaf computes its next window (or iteration) with."""
        return self.link.receive(window, iteration)


class ParallelExplicit(SerialExplicit):
    def leaf_first(self):
        return None   # window 0 runs on the initial loads, beside the hub

    def leaf_next(self, k_done, window, iteration):
        return self.link.receive(k_done, 0)   # the hub's loads of the window just done


class SerialImplicit(SerialExplicit):
    implicit = True

    def __init__(self, link: Link, settings):
        super().__init__(link, settings)
        self._acc = make_accelerator(settings.acceleration, settings.relaxation,
                                     settings.iqn_reuse_windows)
        self._x = None     # the joint state the hub computed this iteration's loads with

    def start(self, initial_states) -> None:
        """The hub's first iterate: the leaves' initial state."""
        self._x = self._vector(initial_states)

    def leaf_advance(self, k, i, t, dt, out) -> Verdict:
        self.link.send(k, i, t, dt, out)
        return self.link.receive_verdict(k, i)

    # the hub's half: one convergence measure and one acceleration for every body
    def _bodies(self):
        return [(b, self.link.counts[b]) for bodies in self.link.bodies.values()
                for b in bodies]

    def _vector(self, data) -> np.ndarray:
        return np.concatenate([data[b][f].ravel() for b, _ in self._bodies()
                               for f in STATE_FIELDS])

    def _blocks(self):
        blocks, pos = {f: [] for f in STATE_FIELDS}, 0
        for b, n in self._bodies():
            for f, c in STATE_FIELDS.items():
                blocks[f].append(slice(pos, pos + n * c))
                pos += n * c
        return blocks

    def judge(self, k, i, t, states):
        verdict, use = self._measure_and_accelerate(k, i, t, states)
        self.link.send_verdict(k, i, verdict)
        return use, verdict

    def _measure_and_accelerate(self, k, i, t, states):
        s = self.settings
        x, hx = self._x, self._vector(states)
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
            self._acc.start_window(scale)
        if converged or i + 1 >= s.max_iterations:
            limit_hit = not converged
            if limit_hit and s.on_max_iterations == "stop":
                reason = (f"window {k} (t = {t:.6g} s) did not converge in "
                          f"{s.max_iterations} iterations: relative residual {worst:.3e} > "
                          f"tolerance {s.relative_tolerance:g}; raise coupling.max_iterations, "
                          f"use a stronger acceleration or set on_max_iterations = \"warn\"")
                self.link.transport.abort(reason)
                raise CouplingError(reason)
            self._acc.end_window()
            self._x = hx
            return Verdict(True, limit_hit, worst), states
        x_new = self._acc.next(x, hx)
        # Unit quaternions stay unit after acceleration.
        acc, pos = {}, 0
        for b, n in self._bodies():
            acc[b] = {}
            for f, c in STATE_FIELDS.items():
                a = x_new[pos:pos + n * c].reshape(n, c).copy()
                if f == "orientation":
                    a /= np.linalg.norm(a, axis=1, keepdims=True)
                acc[b][f] = a
                pos += n * c
        self._x = self._vector(acc)
        return Verdict(False, False, worst), acc


SCHEMES = {"serial-explicit": SerialExplicit, "parallel-explicit": ParallelExplicit,
           "serial-implicit": SerialImplicit}
