"""Wire format of every message the broker and the participants exchange.

A message is a fixed little-endian header, three short strings (run id, sender, body), an
optional JSON document (control messages) and zero or more named float64 arrays with their
shapes (data messages), each array 8-byte aligned so the receiver can view it without a copy.
A data message carries every body its receiver shares with its sender at once: one array
per field ("force", "position", ...), the bodies' rows one after another in the order of
the case's coupling.exchange (protocol.schemes.Link); its body string is the body's name
when there is one, "*" otherwise.

    header  <4s H B B q i H I d d>  magic "CSIM", protocol version, type, flags,
                                    window index, iteration, array count, JSON length,
                                    time [s], dt [s]
    strings u8 length + UTF-8, three times: run id, sender, body
    json    u32 length + UTF-8 JSON (length 0: none)
    arrays  per array: u8 name length, name, u8 ndim, ndim x u32 dims, padding to 8, data

`decode` checks the structure (magic, version, lengths, finite values) and raises
`ProtocolError` saying what is wrong; what the receiver expects of a message (its type,
window, shapes) is checked by `expect` so that nothing is applied from a bad message.
"""
from __future__ import annotations

import enum
import json
import math
import struct
from dataclasses import dataclass, field

import numpy as np

PROTOCOL_VERSION = 2
MAGIC = b"CSIM"
_HEADER = struct.Struct("<4sHBBqiHIdd")


class MsgType(enum.IntEnum):
    JOIN = 1        # participant -> broker: name, node kind, versions
    CONFIG = 2      # broker -> participant: its case section and the coupling settings
    INTERFACE = 3   # participant -> broker: bodies, node counts, declared outputs
    START = 4       # broker -> all: every participant is ready and compatible
    LOADS = 5       # hub -> leaf: nodal loads of the leaf's bodies for (window, iteration)
    STATE = 6       # leaf -> hub: nodal state of the leaf's bodies
    VERDICT = 7     # hub -> leaf (serial-implicit): repeat the window or move on, in flags
    REPORT = 9      # participant -> broker: per-window coupling log and output records
    DONE = 10       # participant -> broker: reached the end time, finalized
    STOP = 11       # broker -> all: the run is over
    ABORT = 12      # anyone -> all: stop now, with a reason
    HEARTBEAT = 13  # participant -> broker: where it is; broker -> all: it is alive, and the
                    # watchdog's limit (see protocol.participant and broker.broker)


# Flags of a VERDICT (and of an explicit scheme's STATE, always converged): the verdict on
# the window. The hub owns it in implicit schemes, since it measures every leaf's state at
# once (protocol.schemes).
FLAG_ITERATE = 1         # the window did not converge: repeat it
FLAG_CONVERGED = 2       # the window is complete
FLAG_NOT_CONVERGED = 4   # with FLAG_CONVERGED: the iteration limit was reached, the run goes on


class ProtocolError(ValueError):
    """A message was malformed or not what the receiver expected. Nothing was applied."""


# Data messages carry every body's nodal arrays: 2 x 6 float64 per node, so 64 MiB is about
# 700,000 interface nodes.
MAX_DATA_BYTES = 64 * 2 ** 20
# Control messages are bounded before they are copied out of Zenoh. A REPORT batches 0.05 s
# of windows (kilobytes), or carries one particle snapshot (output.particles: 9 float64 per
# particle, 12.5 MB for the 173,675 particles of the 3-D dam break), so the bound is
# 32 MiB: far below what a flood could use to exhaust the broker's memory.
MAX_CONTROL_BYTES = 32 * 2 ** 20
# The largest ragged record (a particle snapshot) a participant may declare: a REPORT keeps
# 4 MiB for the rows of the windows that travel with it.
MAX_RAGGED_BYTES = MAX_CONTROL_BYTES - 4 * 2 ** 20
# The leading dimension of a ragged output's declared shape: its records have any number
# of rows, which follow one another in the results (participant.initialize).
RAGGED = -1


@dataclass
class Message:
    type: MsgType
    run_id: str
    sender: str
    body: str = ""
    window: int = 0
    iteration: int = 0
    time: float = 0.0
    dt: float = 0.0
    flags: int = 0
    meta: dict | None = None
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def describe(self) -> str:
        where = f" body {self.body!r}" if self.body else ""
        return (f"{self.type.name} from {self.sender!r}{where} (window {self.window}, "
                f"iteration {self.iteration})")


def _put_str(parts: list, s: str) -> None:
    b = s.encode()
    if len(b) > 255:
        raise ProtocolError(f"string too long for the wire ({len(b)} bytes > 255): {s[:40]!r}...")
    parts.append(bytes((len(b),)))
    parts.append(b)


def encode(msg: Message) -> bytes:
    """Serialize a message. Arrays are converted to little-endian float64."""
    meta = b"" if msg.meta is None else json.dumps(msg.meta, separators=(",", ":")).encode()
    parts = [_HEADER.pack(MAGIC, PROTOCOL_VERSION, int(msg.type), msg.flags, msg.window,
                          msg.iteration, len(msg.arrays), len(meta), msg.time, msg.dt)]
    for s in (msg.run_id, msg.sender, msg.body):
        _put_str(parts, s)
    parts.append(meta)
    offset = sum(len(p) for p in parts)
    for name, arr in msg.arrays.items():
        a = np.asarray(arr, dtype="<f8", order="C")  # (ascontiguousarray would make 0-d 1-d)
        head = bytearray()
        nb = name.encode()
        head += bytes((len(nb),)) + nb + bytes((a.ndim,))
        head += struct.pack(f"<{a.ndim}I", *a.shape)
        pad = (-(offset + len(head))) % 8
        head += b"\0" * pad
        parts.append(bytes(head))
        parts.append(a.tobytes())
        offset += len(head) + a.nbytes
    return b"".join(parts)


def _quiet_sum(a: np.ndarray) -> float:
    # A finite sum proves every entry finite (the cheap path); only a non-finite sum, which
    # overflow can also cause, needs the entry-by-entry look. Overflow is not an error here.
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.add.reduce(a, axis=None)) if a.size else 0.0


def decode(buf: bytes | memoryview, *, check_finite: bool = True) -> Message:
    """Parse and structurally validate a message; raise ProtocolError on any defect."""
    buf = memoryview(buf)
    n = len(buf)
    if n < _HEADER.size:
        raise ProtocolError(f"message too short ({n} bytes, header needs {_HEADER.size})")
    magic, version, mtype, flags, window, iteration, narr, nmeta, t, dt = _HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise ProtocolError(f"not a cosim message (magic {bytes(magic)!r})")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {version} not supported (this build speaks "
                            f"version {PROTOCOL_VERSION})")
    try:
        mtype = MsgType(mtype)
    except ValueError:
        raise ProtocolError(f"unknown message type {mtype}") from None
    pos = _HEADER.size
    strings = []
    for what in ("run id", "sender", "body"):
        if pos >= n:
            raise ProtocolError(f"message truncated before its {what}")
        ln = buf[pos]
        pos += 1
        if pos + ln > n:
            raise ProtocolError(f"message truncated inside its {what}")
        try:
            strings.append(bytes(buf[pos:pos + ln]).decode())
        except UnicodeDecodeError:
            raise ProtocolError(f"{what} is not UTF-8") from None
        pos += ln
    meta = None
    if nmeta:
        if pos + nmeta > n:
            raise ProtocolError("message truncated inside its JSON part")
        try:
            meta = json.loads(bytes(buf[pos:pos + nmeta]))
        except (ValueError, UnicodeDecodeError) as e:
            raise ProtocolError(f"JSON part is invalid: {e}") from None
        pos += nmeta
    arrays = {}
    for _ in range(narr):
        if pos >= n:
            raise ProtocolError("message truncated before an array")
        ln = buf[pos]
        name = bytes(buf[pos + 1:pos + 1 + ln]).decode(errors="replace")
        pos += 1 + ln
        if pos >= n:
            raise ProtocolError(f"array {name!r}: truncated before its shape")
        ndim = buf[pos]
        pos += 1
        if pos + 4 * ndim > n:
            raise ProtocolError(f"array {name!r}: truncated inside its shape")
        shape = struct.unpack_from(f"<{ndim}I", buf, pos)
        pos += 4 * ndim
        pos += (-pos) % 8
        count = math.prod(shape)  # 1 for a scalar (ndim 0)
        nbytes = 8 * count
        if pos + nbytes > n:
            raise ProtocolError(f"array {name!r} of shape {shape} needs {nbytes} bytes, "
                                f"only {n - pos} left")
        a = np.frombuffer(buf, dtype="<f8", count=count, offset=pos).reshape(shape)
        if check_finite and not math.isfinite(_quiet_sum(a)) and not np.isfinite(a).all():
            bad = np.argwhere(~np.isfinite(a))[0]
            raise ProtocolError(f"array {name!r} holds a non-finite value at index "
                                f"{tuple(int(i) for i in bad)}")
        if name in arrays:
            raise ProtocolError(f"array {name!r} appears twice")
        arrays[name] = a
        pos += nbytes
    if pos != n:
        raise ProtocolError(f"{n - pos} unexpected bytes after the last array")
    return Message(mtype, strings[0], strings[1], strings[2], window, iteration, t, dt, flags,
                   meta, arrays)


def expect(msg: Message, *, run_id: str, types: tuple[MsgType, ...] | MsgType,
           sender: str | None = None, window: int | None = None,
           iteration: int | None = None, body: str | None = None,
           shapes: dict[str, tuple] | None = None) -> Message:
    """Check that a decoded message is the one the receiver waits for.

    shapes: exact set of array names with their shapes; extra or missing arrays are errors.
    """
    types = (types,) if isinstance(types, MsgType) else types
    what = msg.describe()
    if msg.run_id != run_id:
        raise ProtocolError(f"{what}: belongs to run {msg.run_id!r}, this is run {run_id!r}")
    if msg.type not in types:
        raise ProtocolError(f"{what}: expected {' or '.join(t.name for t in types)}")
    if sender is not None and msg.sender != sender:
        raise ProtocolError(f"{what}: expected it from {sender!r}")
    if window is not None and msg.window != window:
        raise ProtocolError(f"{what}: expected window {window}")
    if iteration is not None and msg.iteration != iteration:
        raise ProtocolError(f"{what}: expected iteration {iteration}")
    if body is not None and msg.body != body:
        raise ProtocolError(f"{what}: expected body {body!r}")
    if shapes is not None:
        missing = set(shapes) - set(msg.arrays)
        extra = set(msg.arrays) - set(shapes)
        if missing or extra:
            raise ProtocolError(f"{what}: arrays {sorted(msg.arrays)} do not match the expected "
                                f"{sorted(shapes)}")
        for name, shape in shapes.items():
            if msg.arrays[name].shape != tuple(shape):
                raise ProtocolError(f"{what}: array {name!r} has shape "
                                    f"{msg.arrays[name].shape}, expected {tuple(shape)}")
    if not (np.isfinite(msg.time) and np.isfinite(msg.dt)):
        raise ProtocolError(f"{what}: non-finite time {msg.time} or dt {msg.dt}")
    return msg


# ---------------------------------------------------------------- control-message schema
# Each control type's JSON part, field -> (accepted Python types, required). Numbers are
# finite unless the field is in _MAY_BE_INFINITE (a residual of an all-zero state is inf).
_NUM = (int, float)
_INT = (int,)
_STR = (str,)
_DICT = (dict,)
_LIST = (list,)
_MAX_TEXT = 4096
_CONTROL_SCHEMA: dict[MsgType, dict[str, tuple[tuple, bool]]] = {
    MsgType.JOIN: {"node": (_STR, True), "protocol_version": (_INT, True),
                   "software_version": (_STR, False), "host": (_STR, False),
                   "pid": (_INT, True)},
    MsgType.CONFIG: {"error": (_STR, False), "run": (_DICT, False), "coupling": (_DICT, False),
                     "section": (_DICT, False), "run_id": (_STR, False)},
    MsgType.INTERFACE: {"bodies": (_DICT, True), "outputs": (_DICT, True), "pid": (_INT, True)},
    MsgType.START: {"bodies": (_DICT, False), "error": (_STR, False)},
    MsgType.REPORT: {"windows": (_LIST, True), "pid": (_INT, True), "ragged": (_LIST, False)},
    MsgType.DONE: {"time": (_NUM, True), "windows": (_INT, False),
                   "not_converged_windows": (_INT, False), "pid": (_INT, True)},
    MsgType.STOP: {},
    MsgType.ABORT: {"reason": (_STR, True), "pid": (_INT, False)},
    MsgType.HEARTBEAT: {"pid": (_INT, False), "window": (_INT, False),
                        "iteration": (_INT, False), "phase": (_STR, False),
                        "phase_s": (_NUM, False), "stall_timeout": (_NUM, False)},
}
_REPORT_ROW = {"window": (_INT, True), "time": (_NUM, True), "dt": (_NUM, True),
               "iterations": (_INT, True), "residual": (_NUM, True), "converged": (_INT, True),
               "compute_s": (_NUM, True), "wait_s": (_NUM, True), "overlap_s": (_NUM, False)}
_MAY_BE_INFINITE = {"residual"}
PHASES = ("setup", "computing", "waiting", "finalizing")


def _check_fields(meta, spec: dict, what: str) -> None:
    if not isinstance(meta, dict):
        raise ProtocolError(f"{what}: its JSON part must be an object, got "
                            f"{type(meta).__name__}")
    for key, (types, needed) in spec.items():
        if key not in meta:
            if needed:
                raise ProtocolError(f"{what}: field {key!r} is missing")
            continue
        v = meta[key]
        # bool is an int in Python; a JSON true is only accepted where an int flag is meant
        if not isinstance(v, types) or (isinstance(v, bool) and types is not _INT):
            raise ProtocolError(f"{what}: field {key!r} must be "
                                f"{' or '.join(t.__name__ for t in types)}, got "
                                f"{type(v).__name__}")
        if isinstance(v, float) and not math.isfinite(v) and key not in _MAY_BE_INFINITE:
            raise ProtocolError(f"{what}: field {key!r} is not finite ({v})")
        if isinstance(v, str) and len(v) > _MAX_TEXT:
            raise ProtocolError(f"{what}: field {key!r} is {len(v)} characters long (at most "
                                f"{_MAX_TEXT})")


def check_control(msg: Message) -> Message:
    """Check a control message's JSON part against its type's schema (the fields the
    receiver reads, with their types); raise ProtocolError naming the first defect. Data
    messages (LOADS, STATE) are checked by `expect` instead."""
    spec = _CONTROL_SCHEMA.get(msg.type)
    what = msg.describe()
    if spec is None:
        raise ProtocolError(f"{what}: not a control message")
    meta = {} if msg.meta is None else msg.meta
    _check_fields(meta, spec, what)
    if msg.type == MsgType.JOIN and (isinstance(meta["pid"], bool) or meta["pid"] <= 0):
        raise ProtocolError(f"{what}: field 'pid' must be positive")
    if msg.type == MsgType.INTERFACE:
        for body, n in meta["bodies"].items():
            if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 1):
                raise ProtocolError(f"{what}: body {body!r} has node count {n!r}, expected a "
                                    f"positive integer or null")
        for path, shape in meta["outputs"].items():
            rows = shape[1:] if isinstance(shape, list) and shape[:1] == [RAGGED] else shape
            if not isinstance(shape, list) or not all(
                    isinstance(d, int) and not isinstance(d, bool) and d >= 1 for d in rows):
                raise ProtocolError(f"{what}: output {path!r} has shape {shape!r}, expected a "
                                    f"list of positive integers (the first may be {RAGGED}: "
                                    f"ragged)")
    if msg.type == MsgType.REPORT:
        rows = meta["windows"]
        if not rows:
            raise ProtocolError(f"{what}: field 'windows' is empty")
        for j, row in enumerate(rows):
            _check_fields(row, _REPORT_ROW, f"{what}: windows[{j}]")
            if j and row["window"] != rows[j - 1]["window"] + 1:
                raise ProtocolError(f"{what}: windows[{j}] is window {row['window']}, expected "
                                    f"{rows[j - 1]['window'] + 1}")
        ragged = meta.get("ragged") or []
        if not all(isinstance(r, str) and r in msg.arrays for r in ragged):
            raise ProtocolError(f"{what}: field 'ragged' must name arrays of the message, got "
                                f"{ragged!r}"[:_MAX_TEXT])
        for name, a in msg.arrays.items():
            # an output may be recorded in some windows only (a probe rate), never more;
            # a ragged one's records hold any number of rows each
            if a.ndim == 0 or (a.shape[0] > len(rows) and name not in ragged):
                raise ProtocolError(f"{what}: output {name!r} has {a.shape[0] if a.ndim else 0} "
                                    f"rows for {len(rows)} windows")
    if msg.type == MsgType.HEARTBEAT and "phase" in meta and meta["phase"] not in PHASES:
        raise ProtocolError(f"{what}: phase {meta['phase']!r} is not one of {PHASES}")
    if msg.type != MsgType.REPORT and msg.arrays:
        raise ProtocolError(f"{what}: a {msg.type.name} carries no arrays")
    return msg
