"""A user backend, named in the case as python:module:Class, runs in the structure process."""
from __future__ import annotations

import numpy as np
import pytest

from broker.case import load_case
from broker.results import open_results
from protocol.schema import CaseError

from .conftest import ROOT, cosim

CASE = ROOT / "cases" / "cantilever_elastica.toml"
USER = ["structure.backend=python:examples.user_backend:SpringChain",
        "structure.bodies.beam={nodes = 21, mass = 1.0, stiffness = 100.0, substeps = 20}",
        "load.ramp_time=0.0", "load.force=[0.0, 0.0, -2.0]", "run.end_time=0.5"]


def _tip_error(tmp_path, substeps):
    args = ["run", CASE, "--out", tmp_path / str(substeps)]
    for s in USER:
        args += ["--set", s.replace("substeps = 20", f"substeps = {substeps}")]
    proc = cosim(*args)
    assert proc.returncode == 0, proc.stderr
    with open_results(tmp_path / str(substeps) / "results.h5") as f:
        t = f["bodies/beam/time"][:]
        z = f["bodies/beam/node_position"][:, -1, 2]
    # A step load F on m, k from rest: z(t) = -(F/k)(1 - cos(w t)), w = 10 rad/s.
    exact = -(2.0 / 100.0) * (1 - np.cos(10.0 * t))
    return np.abs(z - exact).max()


@pytest.mark.slow
def test_user_backend_matches_its_closed_form(tmp_path):
    # Symplectic Euler is first order: its displacement error is about (F/k) w h / 2
    # (5e-5 m at h = 0.5 ms) and halves with h. Both are checked, with 20 % slack on the
    # estimate's constant.
    e20, e40 = _tip_error(tmp_path, 20), _tip_error(tmp_path, 40)
    bound = (2.0 / 100.0) * 10.0 * (0.01 / 20) / 2
    assert e20 < 1.2 * bound and e40 < 1.2 * bound / 2
    assert abs(e20 / e40 - 2.0) < 0.2


def test_user_backend_schema_is_checked_before_anything_starts(tmp_path):
    bad = [s.replace("stiffness = 100.0", "stiffness = -1.0") for s in USER]
    try:
        load_case(CASE, bad)
    except CaseError as e:
        assert "structure.bodies.beam.stiffness must be positive" in str(e)
    else:
        raise AssertionError("a negative stiffness was accepted")
    proc = cosim("run", CASE, "--set", "structure.backend=python:examples.nowhere:X")
    assert proc.returncode == 2 and "cannot import 'examples.nowhere'" in proc.stderr
