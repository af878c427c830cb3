"""Unit tests of the wire format: round trips and every structural defect named."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from protocol.messages import (PROTOCOL_VERSION, Message, MsgType, ProtocolError, decode, encode,
                               expect)


def _state(n=3, **kw):
    arrays = {"b/position": np.arange(3.0 * n).reshape(n, 3),
              "b/orientation": np.tile([1.0, 0, 0, 0], (n, 1))}
    return Message(MsgType.STATE, "run1", "structure", "b", 7, 2, 0.25, 1e-3, 2,
                   {"residual": 1e-9}, arrays, **kw)


def test_round_trip_keeps_every_field():
    m = _state()
    d = decode(encode(m))
    assert (d.type, d.run_id, d.sender, d.body, d.window, d.iteration, d.time, d.dt, d.flags) \
        == (m.type, m.run_id, m.sender, m.body, m.window, m.iteration, m.time, m.dt, m.flags)
    assert d.meta == m.meta
    for k in m.arrays:
        assert d.arrays[k].shape == m.arrays[k].shape
        assert np.array_equal(d.arrays[k], m.arrays[k])


def test_scalars_and_empty_arrays_keep_their_shape():
    m = Message(MsgType.REPORT, "r", "s", arrays={"t": np.asarray(3.0), "e": np.zeros((0, 3))})
    d = decode(encode(m))
    assert d.arrays["t"].shape == () and d.arrays["t"] == 3.0
    assert d.arrays["e"].shape == (0, 3)


def test_arrays_are_little_endian_float64_and_aligned():
    raw = encode(_state())
    d = decode(raw)
    for a in d.arrays.values():
        assert a.dtype == np.dtype("<f8")
    # Each array starts at a multiple of 8 bytes from the message start, so a receiver can
    # view it in place.
    base = np.frombuffer(raw, dtype=np.uint8).ctypes.data
    assert all((a.ctypes.data - base) % 8 == 0 for a in d.arrays.values())


@pytest.mark.parametrize("mutate, words", [
    (lambda b: b"XXXX" + b[4:], "magic"),
    (lambda b: b[:4] + struct.pack("<H", PROTOCOL_VERSION + 1) + b[6:], "version"),
    (lambda b: b[:6] + bytes([99]) + b[7:], "unknown message type"),
    (lambda b: b[:-8], "bytes"),
    (lambda b: b + b"\0" * 8, "unexpected bytes"),
    (lambda b: b[:20], "too short"),
    (lambda b: b[:50], "truncated"),
])
def test_structural_defects_are_named(mutate, words):
    with pytest.raises(ProtocolError, match=words):
        decode(mutate(encode(_state())))


def test_non_finite_values_are_rejected_with_their_index():
    m = _state()
    m.arrays["b/position"][1, 2] = np.nan
    with pytest.raises(ProtocolError, match=r"b/position.*non-finite.*\(1, 2\)"):
        decode(encode(m))
    m.arrays["b/position"][1, 2] = np.inf
    with pytest.raises(ProtocolError, match="non-finite"):
        decode(encode(m))


def test_large_finite_values_whose_sum_overflows_are_accepted():
    m = _state()
    m.arrays["b/position"][:] = 1.5e308
    d = decode(encode(m))
    assert np.all(d.arrays["b/position"] == 1.5e308)


@pytest.mark.parametrize("kw, words", [
    (dict(run_id="other"), "belongs to run"),
    (dict(types=MsgType.LOADS), "expected LOADS"),
    (dict(sender="fluid"), "expected it from 'fluid'"),
    (dict(window=8), "expected window 8"),
    (dict(iteration=0), "expected iteration 0"),
    (dict(shapes={"b/position": (4, 3), "b/orientation": (3, 4)}), r"shape \(3, 3\), expected \(4, 3\)"),
    (dict(shapes={"b/position": (3, 3)}), "do not match"),
])
def test_expectation_mismatches_are_named(kw, words):
    base = dict(run_id="run1", types=MsgType.STATE)
    base.update(kw)
    with pytest.raises(ProtocolError, match=words):
        expect(decode(encode(_state())), **base)


def test_expected_message_passes():
    msg = expect(decode(encode(_state())), run_id="run1", types=MsgType.STATE, sender="structure",
                 window=7, iteration=2, shapes={"b/position": (3, 3), "b/orientation": (3, 4)})
    assert msg.window == 7


# ------------------------------------------------------------------ control-message schema
from protocol.messages import check_control  # noqa: E402

_ROW = {"window": 0, "time": 0.01, "dt": 0.01, "iterations": 1, "residual": 0.0,
        "converged": True, "compute_s": 1e-4, "wait_s": 1e-4, "overlap_s": 0.0}


def _control(mtype, meta, arrays=None):
    return decode(encode(Message(mtype, "run1", "mass1", meta=meta, arrays=arrays or {})))


@pytest.mark.parametrize("mtype, meta, arrays", [
    (MsgType.JOIN, {"node": "oscillator", "protocol_version": 1, "pid": 12}, None),
    (MsgType.INTERFACE, {"bodies": {"b": 3, "c": None}, "outputs": {"x/y": [3, 3]}, "pid": 1},
     None),
    (MsgType.REPORT, {"windows": [_ROW, dict(_ROW, window=1, residual=float("inf"))],
                      "pid": 1}, {"x/y": np.zeros((1, 3))}),     # recorded in one window of two
    (MsgType.DONE, {"time": 1.0, "pid": 1}, None),
    (MsgType.ABORT, {"reason": "diverged"}, None),
    (MsgType.HEARTBEAT, {"window": 3, "iteration": 0, "phase": "waiting", "phase_s": 0.5,
                         "pid": 1}, None),
    (MsgType.STOP, None, None),
])
def test_well_formed_control_messages_pass(mtype, meta, arrays):
    check_control(_control(mtype, meta, arrays))


@pytest.mark.parametrize("mtype, meta, arrays, words", [
    (MsgType.REPORT, {"pid": 1}, None, "field 'windows' is missing"),
    (MsgType.REPORT, {"windows": [], "pid": 1}, None, "field 'windows' is empty"),
    (MsgType.REPORT, {"windows": [dict(_ROW, time="soon")], "pid": 1}, None,
     "windows[0]: field 'time' must be int or float, got str"),
    (MsgType.REPORT, {"windows": [_ROW, dict(_ROW, window=5)], "pid": 1}, None,
     "windows[1] is window 5, expected 1"),
    (MsgType.REPORT, {"windows": [_ROW], "pid": 1}, {"x/y": np.zeros((2, 3))},
     "output 'x/y' has 2 rows for 1 windows"),
    (MsgType.REPORT, {"windows": [dict(_ROW, compute_s=float("nan"))], "pid": 1}, None,
     "field 'compute_s' is not finite"),
    (MsgType.ABORT, {"reason": 42}, None, "field 'reason' must be str, got int"),
    (MsgType.ABORT, {"reason": "x" * 5000}, None, "5000 characters long"),
    (MsgType.JOIN, {"node": "fluid", "protocol_version": "1", "pid": 3}, None,
     "field 'protocol_version' must be int, got str"),
    (MsgType.JOIN, {"node": "fluid", "protocol_version": 1, "pid": True}, None,
     "field 'pid' must be positive"),
    (MsgType.INTERFACE, {"bodies": {"b": 0}, "outputs": {}, "pid": 1}, None,
     "body 'b' has node count 0"),
    (MsgType.INTERFACE, {"bodies": {}, "outputs": {"p": [2, "3"]}, "pid": 1}, None,
     "output 'p' has shape [2, '3']"),
    (MsgType.HEARTBEAT, {"phase": "dozing"}, None, "phase 'dozing' is not one of"),
    (MsgType.DONE, {"time": 1.0, "pid": 1}, {"a": np.zeros(2)}, "a DONE carries no arrays"),
    (MsgType.LOADS, {}, None, "not a control message"),
])
def test_control_defects_are_named(mtype, meta, arrays, words):
    with pytest.raises(ProtocolError) as err:
        check_control(_control(mtype, meta, arrays))
    assert words in str(err.value)
