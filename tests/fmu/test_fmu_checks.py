"""The FMU backend checks the FMU: FMPy's validation passes on the project's FMUs; a missing
variable, a wrong causality, an FMU that does not build or load, and a failing fmi2DoStep
each stop with an error that names the FMU and the cause (the FMU's own log message
included); an FMU without state save/restore is refused for implicit coupling."""
from __future__ import annotations

import re

import numpy as np
import pytest

from protocol.data import NodalLoads
from protocol.schema import validate
from structure_node.fmu import (FMU_BODY, FMUBackend, FMUCallError, FMUInterfaceError,
                                FMULoadError, resolve)
from tests.coupling.conftest import cosim, run_oscillator  # noqa: F401

from .conftest import BEAM, ROOT, SPRING_MASS, copy_source_fmu

CASE = ROOT / "cases" / "cantilever_elastica.toml"


def _backend(fmu, **keys):
    return FMUBackend({"b": validate(FMU_BODY, {"fmu": str(fmu), **keys}, "b", "test")})


def _edit(tmp_path, name, old, new, src=SPRING_MASS, file="modelDescription.xml"):
    d = copy_source_fmu(src, tmp_path / name)
    text = (d / file).read_text()
    assert re.search(old, text), old
    (d / file).write_text(re.sub(old, new, text, count=1))
    return d


@pytest.mark.parametrize("src", [SPRING_MASS, pytest.param(BEAM, marks=pytest.mark.slow)],
                         ids=["spring_mass", "beam"])
def test_fmpy_validation_passes_on_every_project_fmu(src, spring_mass_fmu, beam_fmu):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu
    unzipped = resolve(src)
    built = next(unzipped.parent.glob("*.fmu"))           # the archive the cache keeps
    assert validate_fmu(str(built)) == []
    # The stricter optional checks too (variable names per the naming convention
    # "structured", model structure against the causalities).
    read_model_description(str(built), validate=True, validate_variable_names=True,
                           validate_model_structure=True)


def test_missing_variable_is_named(tmp_path):
    # Drop the last variable (velocity[1,3], index 24) and its ModelStructure entries.
    d = _edit(tmp_path, "missing", r'\s*<ScalarVariable name="velocity\[1,3\]".*?</ScalarVariable>',
              "")
    md = d / "modelDescription.xml"
    md.write_text(re.sub(r'\s*<Unknown index="24"/>', "", md.read_text()))
    with pytest.raises(FMUInterfaceError) as e:
        _backend(d)
    assert str(d) in str(e.value) and "missing variable velocity[1,3] (output)" in str(e.value)


def test_wrong_causality_is_named(tmp_path):
    d = _edit(tmp_path, "causality",
              r'(name="force\[1,2\]" valueReference="16") causality="input" variability="continuous"',
              r'\1 causality="parameter" variability="fixed"')
    with pytest.raises(FMUInterfaceError) as e:
        _backend(d)
    assert "force[1,2] has causality 'parameter', expected 'input'" in str(e.value)


def test_unknown_start_value_key_is_named(spring_mass_fmu):
    with pytest.raises(FMUInterfaceError, match="body key 'stifness': the FMU has no variable"):
        _backend(spring_mass_fmu, stifness=3.0)


def test_fmu_that_does_not_load(tmp_path):
    bad = tmp_path / "broken.fmu"
    bad.write_text("not a zip")
    with pytest.raises(FMULoadError, match="is neither an FMU"):
        _backend(bad)
    # A GUID that the binary rejects: fmi2Instantiate returns NULL, and the message the FMU
    # logged through the callback says why.
    d = _edit(tmp_path, "guid", r'guid="\{[^}]*\}"', 'guid="{00000000-0000-0000-0000-000000000000}"')
    with pytest.raises(FMULoadError) as e:
        _backend(d)
    assert "fmi2Instantiate returned NULL: fmi2Instantiate: GUID does not match" in str(e.value)


@pytest.mark.slow
def test_fmu_that_does_not_build_stops_the_run_with_the_compiler_error(tmp_path):
    d = _edit(tmp_path, "nobuild", r"static void model_defaults", "static void model_defaults oops",
              file="sources/model.c")
    proc = cosim("run", CASE, "--out", tmp_path / "run", "--set", "structure.backend=fmu",
                 "--set", f'structure.bodies.beam={{fmu = "{d}"}}', "--set", "load.nodes=1",
                 "--set", "run.end_time=0.05")
    assert proc.returncode != 0
    assert f"FMU {d} (body 'beam'): building the platform binary" in proc.stderr
    assert "model.c" in proc.stderr and "error" in proc.stderr


@pytest.mark.slow
def test_failing_do_step_stops_the_run_with_the_fmu_message(tmp_path, spring_mass_fmu):
    # 1e308 N on a 1 kg mass overflows in the second step: the FMU's own non-finite check
    # makes fmi2DoStep return fmi2Error, and its log line reaches the user.
    proc = cosim("run", CASE, "--out", tmp_path / "run", "--set", "structure.backend=fmu",
                 "--set", f'structure.bodies.beam={{fmu = "{spring_mass_fmu}", stiffness = 1.0}}',
                 "--set", "load.nodes=1", "--set", "load.node_index=0", "--set",
                 "load.force=[0.0, 0.0, 1e308]", "--set", "load.ramp_time=0.0",
                 "--set", "run.end_time=0.1")
    assert proc.returncode != 0
    assert re.search(r"FMU \S+spring_mass \(body 'beam'\): fmi2DoStep failed with status 3 "
                     r"\(error\) \(t = [0-9.e-]+ s, h = 0.01 s\): fmi2DoStep: non-finite state",
                     proc.stderr), proc.stderr[-2000:]


def test_failing_call_in_process_carries_function_and_status(spring_mass_fmu):
    be = _backend(spring_mass_fmu)
    be.set_initial_loads({"b": NodalLoads.zeros(1)})
    loads = NodalLoads.zeros(1)
    loads.force[0, 2] = np.nan
    with pytest.raises(FMUCallError) as e:
        be.advance(0.0, 0.01, {"b": loads})
    assert (e.value.function, e.value.status) == ("fmi2SetReal", 3)
    assert "force[1,3] is not finite" in str(e.value)
    loads.force[0, 2] = 0.0
    loads.moment[0, 1] = 2.0      # the spring mass has no moment inputs: not silently dropped
    with pytest.raises(FMUInterfaceError, match=r"moment\[1,2\] = 2, which the FMU has no input"):
        be.advance(0.0, 0.01, {"b": loads})
    be.finalize()


@pytest.mark.slow
def test_state_save_restore_and_refusal_without_it(tmp_path, spring_mass_fmu):
    be = _backend(spring_mass_fmu, stiffness=10.0, displacement=[0.1, 0.0, 0.0])
    assert be.can_checkpoint
    be.set_initial_loads({"b": NodalLoads.zeros(1)})
    z = {"b": NodalLoads.zeros(1)}
    be.advance(0.0, 0.01, z)
    token, before = be.save_state(), be.state()["b"].position.copy()
    for k in range(5):
        be.advance(0.01 * (k + 1), 0.01, z)
    be.restore_state(token)
    assert np.array_equal(be.state()["b"].position, before)
    be.advance(0.01, 0.01, z)
    be.finalize()
    # Without canGetAndSetFMUstate the structure node refuses serial-implicit coupling.
    d = _edit(tmp_path, "nostate", 'canGetAndSetFMUstate="true"', 'canGetAndSetFMUstate="false"')
    proc = cosim("run", ROOT / "cases" / "oscillator.toml", "--out", tmp_path / "run",
                 "--set", "mass2.backend=fmu", "--set", f"mass2.bodies.mass2.fmu={d}")
    assert proc.returncode != 0
    assert "cannot save and restore its state, so the serial-implicit scheme" in proc.stderr
