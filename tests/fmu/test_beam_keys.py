"""One beam body table for both structure backends: the FMU backend maps the native beam's
keys (BEAM_BODY) onto the beam FMU's parameters, and refuses, with a CaseError naming the
key and the reason, every key whose value the linear x-z FMU cannot represent."""
from __future__ import annotations

import re

import pytest

from broker.case import load_case
from protocol.schema import CaseError
from structure_node.fmu import FMUBackend
from tests.coupling.conftest import cosim

from .conftest import ROOT

CASE = ROOT / "cases" / "cantilever_linear.toml"


def _fmu(*sets, fmu=None):
    case = load_case(CASE, ["structure.backend=fmu", *sets])
    s = case["structure"]
    be = FMUBackend(s["bodies"], tuple(s["gravity"]), fmu=str(fmu or ROOT / s["fmu"]),
                    where="structure.bodies", origin="the case")
    body = be.bodies["beam"]
    starts, p = dict(body.starts), dict(body.p)
    be.finalize()
    return starts, p


def test_native_keys_become_the_fmu_parameters(beam_fmu):
    starts, p = _fmu()
    b, t, E, rho = 0.1, 0.01, 1.2e9, 1000.0
    omega1 = 1.8751040687119611 ** 2 * (E * b * t ** 3 / 12 / (rho * b * t)) ** 0.5
    assert starts == pytest.approx({"E": E, "I": b * t ** 3 / 12, "rhoA": rho * b * t, "L": 1.0,
                                    "N": 20, "rayleigh_alpha": 0.0,
                                    "rayleigh_beta": 2 * 0.7 / omega1}, rel=1e-15)
    assert isinstance(starts["N"], int) and p["substeps"] == 2
    # Width along z: bending about y is then the stiff axis, I = t b^3 / 12. The damping
    # ratio still refers to the soft axis, as in the native beam (same rayleigh_beta).
    starts, _ = _fmu("structure.bodies.beam.width_axis=[0.0, 0.0, 1.0]")
    assert starts["I"] == pytest.approx(t * b ** 3 / 12, rel=1e-15)
    assert starts["rayleigh_beta"] == pytest.approx(2 * 0.7 / omega1, rel=1e-15)
    # Circular section; max_substep is the FMU backend's max_step.
    starts, p = _fmu("structure.bodies.beam.section=\"circular\"", "structure.bodies.beam.width=0.0",
                     "structure.bodies.beam.thickness=0.0", "structure.bodies.beam.diameter=0.02",
                     "structure.bodies.beam.max_substep=0.001")
    assert starts["I"] == pytest.approx(3.141592653589793 * 0.02 ** 4 / 64, rel=1e-15)
    assert starts["rhoA"] == pytest.approx(1000 * 3.141592653589793 * 0.02 ** 2 / 4, rel=1e-15)
    assert p["max_step"] == 0.001


@pytest.mark.parametrize("key, value, reason", [
    ("direction", "[0.0, 0.0, 1.0]", "it models a beam along global x"),
    ("width_axis", "[0.0, 1.0, 1.0]", "bends only in the x-z plane"),
    ("base", "[0.0, 0.0, 1.0]", "no base[1..3] parameters"),
    ("elements", "10", "it has 21 nodes (20 elements); set elements = 20"),
    ("support", '"pinned"', "clamped at node 0 only"),
    ("clamped_nodes", "[20]", "clamped at node 0 only"),
    ("mass", '"lumped"', "consistent mass matrix"),
    ("integrator", '"hht"', "Newmark average acceleration"),
    ("newmark_beta", "0.3", "Newmark average acceleration"),
])
def test_keys_the_fmu_cannot_honour_are_refused_by_name(beam_fmu, key, value, reason):
    with pytest.raises(CaseError) as e:
        _fmu(f"structure.bodies.beam.{key}={value}")
    msg = str(e.value)
    assert msg.startswith(f"the case: structure.bodies.beam.{key} = "), msg
    assert "cannot be honoured by FMU" in msg and reason in msg, msg


def test_left_out_key_with_a_native_default_the_fmu_lacks(tmp_path, beam_fmu):
    # The native default integrator is generalized-alpha: a table that leaves it out is not
    # the FMU's beam, and the message says the value came from the default.
    text = CASE.read_text().replace('integrator = "newmark"', "")
    case = tmp_path / "case.toml"
    case.write_text(text)
    s = load_case(case, ["structure.backend=fmu"])["structure"]
    with pytest.raises(CaseError, match=r"structure.bodies.beam.integrator = 'generalized-alpha' "
                       r"\(the native default: the key is left out\) cannot be honoured"):
        FMUBackend(s["bodies"], (0, 0, 0), fmu=str(beam_fmu), where="structure.bodies",
                   origin="the case")


def test_conflicts_and_fmus_without_beam_parameters(beam_fmu, spring_mass_fmu):
    with pytest.raises(CaseError, match=r"structure.bodies.beam.E sets the FMU parameter E "
                       r"directly, but the beam key 'youngs_modulus' sets it too"):
        _fmu("structure.bodies.beam.E=2e9")
    with pytest.raises(CaseError, match=r"structure.bodies.beam.length: native beam keys need an "
                       r"FMU that declares the beam parameters E, I, rhoA, L .*has no parameter "
                       r"E, I, rhoA, L"):
        _fmu(fmu=spring_mass_fmu)
    # The broker checks each native key by the native beam's own rule before any process
    # starts, also with backend = "fmu".
    with pytest.raises(CaseError, match="structure.bodies.beam.mass must be one of 'consistent', "
                       "'lumped', got 'lumpd'"):
        load_case(CASE, ["structure.backend=fmu", "structure.bodies.beam.mass=lumpd"])


@pytest.mark.slow
def test_refusal_stops_cosim_run_with_one_line(tmp_path, beam_fmu):
    proc = cosim("run", CASE, "--out", tmp_path, "--set", "structure.backend=fmu",
                 "--set", "structure.bodies.beam.direction=[0.0, 0.0, 1.0]")
    assert proc.returncode != 0
    assert re.search(r"bodies\.beam\.direction = \[0\.0, 0\.0, 1\.0\] cannot be honoured by FMU "
                     r"fmus/beam \(body 'beam'\): it models a beam along global x", proc.stderr), \
        proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
