"""A native beam and an FMU beam side by side in one run, each in its own structure
process, loaded by one load participant (the hub of protocol.topology's star).

The beams are cases/cantilever_linear.toml's; apart they are compared in
test_cantilever_linear.py. Together each must still settle on its own static answer and
their settled gap must still be the elastica's nonlinear correction (the same bounds and
reasons as there): the exchange routes each body's loads and states to its own process and
nothing else changes."""
from __future__ import annotations

import tomllib

import pytest

from broker.results import open_results, read_status
from structure_node.beam.reference import elastica
from tests.coupling.conftest import cosim

from .conftest import ROOT

pytestmark = pytest.mark.slow   # one cosim run of four processes, about 15 s

P, L, EI = 0.2, 1.0, 10.0
LINEAR = P * L ** 3 / (3 * EI)

BODY_KEYS = ("base", "direction", "width_axis", "length", "elements", "section", "width",
             "thickness", "youngs_modulus", "poisson_ratio", "density", "damping_ratio",
             "integrator", "substeps")


def _toml_value(v):
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def test_native_and_fmu_beams_in_two_processes_of_one_run(tmp_path, beam_fmu):
    with open(ROOT / "cases" / "cantilever_linear.toml", "rb") as f:
        base = tomllib.load(f)
    body = base["structure"]["bodies"]["beam"]
    table = "\n".join(f"{k} = {_toml_value(body[k])}" for k in BODY_KEYS)
    case = tmp_path / "side_by_side.toml"
    case.write_text(f"""
[run]
name = "side_by_side"
end_time = 2.5

[coupling]
participants = ["load", "native", "fmu"]
scheme = "serial-explicit"

[load]
node = "load"
bodies = ["beam_native", "beam_fmu"]
nodes = 21
node_index = -1
force = [0.0, 0.0, -0.2]
ramp_time = 1.0
window = 0.01

[native]
node = "structure"
backend = "native"
gravity = [0.0, 0.0, 0.0]

[native.bodies.beam_native]
{table}

[fmu]
node = "structure"
backend = "fmu"
fmu = "{ROOT / 'fmus' / 'beam'}"
gravity = [0.0, 0.0, 0.0]

[fmu.bodies.beam_fmu]
{table}
""")
    proc = cosim("run", case, "--out", tmp_path / "run")
    assert proc.returncode == 0, proc.stderr
    with open_results(tmp_path / "run" / "results.h5") as f:
        assert read_status(f) == "completed"
        assert sorted(f["coupling"].keys()) == ["fmu", "load", "native"]
        wn = -f["bodies/beam_native/node_position"][:, -1, 2]
        wf = -f["bodies/beam_fmu/node_position"][:, -1, 2]
        assert wn.shape == wf.shape == (250,)
    ref = elastica(L, EI, tip_load=P)
    nonlinear = (LINEAR - ref.deflection) / LINEAR
    # test_cantilever_linear.py's bounds, for the reasons given there
    assert abs(wf[-1] - LINEAR) / LINEAR < 1e-5
    assert abs(wn[-1] - ref.deflection) / ref.deflection < 1e-5
    gap = (wf[-1] - wn[-1]) / LINEAR
    assert abs(gap - nonlinear) < 0.05 * nonlinear
