"""backend = "fmu" drives FMI 3.0 co-simulation FMUs: fmus/spring_mass3 (array variables
force/position/velocity of dimensions [1, 3]) takes the place of mass 2 in the oscillator
through `cosim run` and reproduces the FMI 2.0 spring mass bit for bit (and so the monolithic
trapezoid); implicit coupling repeats windows through fmi3GetFMUState / fmi3SetFMUState;
the FMU the backend builds passes FMPy's validation; an FMI 3.0 FMU that breaks the array
form of the naming convention stops with an error naming the FMU and the variable."""
from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

from protocol.data import NodalLoads
from protocol.schema import validate
from structure_node.fmu import FMU_BODY, FMUBackend, FMUInterfaceError, resolve
from tests.coupling.conftest import monolithic_trapezoid, run_oscillator

from .conftest import ROOT
from .test_oscillator_fmu import IMPLICIT, _uv

SPRING_MASS3 = ROOT / "fmus" / "spring_mass3"
K = 39.47841760435743


@pytest.fixture(scope="module")
def fmi3_built():
    return resolve(SPRING_MASS3)          # first use builds (a few s), then the cache


def _backend(fmu, gravity=(0.0, 0.0, 0.0), **keys):
    return FMUBackend({"b": validate(FMU_BODY, {"fmu": str(fmu), **keys}, "b", "test")},
                      gravity)


@pytest.mark.slow
def test_fmi3_fmu_in_the_oscillator_matches_fmi2_and_the_monolithic_solution(
        tmp_path, fmi3_built, spring_mass_fmu):
    runs = {name: run_oscillator(tmp_path / name, *IMPLICIT, "mass2.backend=fmu",
                                 f"mass2.bodies.mass2.fmu={fmu}")
            for name, fmu in (("fmi3", SPRING_MASS3), ("fmi2", spring_mass_fmu))}
    r3, r2 = runs["fmi3"], runs["fmi2"]
    ref = monolithic_trapezoid(r3["dt"])
    rel = np.abs(_uv(r3) - ref).max() / np.abs(ref).max()
    print(f"FMI 3.0 spring mass: relative deviation from the monolithic trapezoid {rel:.2e}, "
          f"max |FMI 3.0 - FMI 2.0| {np.abs(_uv(r3) - _uv(r2)).max():.1e}; iterations per "
          f"window mean {r3['iterations'].mean():.2f}, min {r3['iterations'].min()}")
    # The bound of the FMI 2.0 test (tests/fmu/test_oscillator_fmu.py): the coupled fixed
    # point is the monolithic trapezoidal step, the 1e-12 coupling tolerance leaves far
    # less than 1e-8.
    assert rel < 1e-8
    # Same model.c, same arithmetic behind either frame, same deterministic coupling
    # (IQN-ILS on the same iterates): the two runs are identical, not close.
    assert np.array_equal(_uv(r3), _uv(r2))
    assert np.array_equal(r3["iterations"], r2["iterations"])
    assert r3["converged"].all()
    # Implicit coupling repeated windows (fmi3SetFMUState): without a correct restore each
    # repetition would step from the previous iterate and the match above would fail.
    assert r3["iterations"].min() > 1
    assert np.abs(ref[:, 1]).max() > 0.3            # mass 2 moved: the comparison means something


def test_fmi3_state_save_restore_in_process(fmi3_built):
    b = _backend(SPRING_MASS3, gravity=(0.0, 0.0, -9.81), mass=2.0, stiffness=K,
                 displacement=[0.1, 0.0, 0.0])
    try:
        loads = {"b": NodalLoads(np.array([[1.0, 0.0, 0.5]]), np.zeros((1, 3)))}
        b.set_initial_loads(loads)
        for k in range(5):
            b.advance(k * 0.01, 0.01, loads)
        token, before = b.save_state(), b.state()["b"]
        b.advance(0.05, 0.01, loads)
        first = b.state()["b"]
        b.restore_state(token)
        assert np.array_equal(b.state()["b"].position, before.position)
        b.advance(0.05, 0.01, loads)                    # the repeated window: identical
        again = b.state()["b"]
        assert np.array_equal(again.position, first.position)
        assert np.array_equal(again.velocity, first.velocity)
        assert not np.array_equal(first.position, before.position)
        # The section's gravity reached the FMU's gravity array: z falls below its
        # force-only path (F_z / m = 0.25 m/s^2 up against 9.81 down).
        assert first.velocity[0, 2] < 0
    finally:
        b.finalize()


def test_fmpy_validation_passes_on_the_built_fmi3_fmu(fmi3_built):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu
    built = next(fmi3_built.parent.glob("*.fmu"))          # the archive the cache keeps
    assert (fmi3_built / "binaries" / "x86_64-linux" / "spring_mass3.so").is_file()
    assert validate_fmu(str(built)) == []
    md = read_model_description(str(built), validate=True, validate_variable_names=True,
                                validate_model_structure=True)
    assert md.fmiVersion == "3.0"


def _edited(tmp_path, fmi3_built, name, old, new, drop=()):
    """An extracted copy of the built FMU (binary included, so nothing rebuilds) with its
    description edited."""
    d = tmp_path / name
    shutil.copytree(fmi3_built, d)
    md = d / "modelDescription.xml"
    text = md.read_text()
    assert re.search(old, text), old
    text = re.sub(old, new, text, count=1)
    for pattern in drop:
        assert re.search(pattern, text), pattern
        text = re.sub(pattern, "", text)
    md.write_text(text)
    return d


@pytest.mark.parametrize("edit, message", [
    ((r'(name="position".*?<Dimension start="1"/><Dimension start=")3', r"\g<1>2"),
     "position has dimensions [1, 2], expected dimensions [1, 3]"),
    ((r'(name="velocity".*?>)<Dimension start="1"/>', r"\g<1>"),
     "velocity has dimensions [3], expected dimensions [1, 3]"),
    ((r'(name="force".*?>)<Dimension start="1"/><Dimension start="3"/>', r"\g<1>"),
     "force has a scalar, expected dimensions [1, 3]"),
    ((r'name="velocity" valueReference="21" causality="output"',
      'name="velocity" valueReference="21" causality="local"', [r'\s*<Output valueReference="21"/>']),
     "velocity has causality 'local', expected 'output'"),
    ((r'<Float64 name="position"(.*?)</Float64>', r'<Float32 name="position"\1</Float32>'),
     "position is Float32, expected Float64"),
    ((r'<Float64 name="position".*?</Float64>', "",
      [r'\s*<(Output|InitialUnknown) valueReference="18"/>']),
     "missing variable position (an FMI 3.0 FMU declares it as one Float64 output array of "
     "dimensions [n, 3])"),
], ids=["position-dims", "velocity-1d", "force-scalar", "velocity-causality", "position-type",
        "position-missing"])
def test_fmi3_convention_errors_name_the_fmu_and_the_variable(tmp_path, fmi3_built, edit,
                                                                message):
    d = _edited(tmp_path, fmi3_built, "bad", *edit)
    with pytest.raises(FMUInterfaceError) as e:
        _backend(d)
    text = str(e.value)
    assert str(d) in text and "body 'b'" in text and message in text, text


def test_fmi3_start_value_of_the_wrong_size_is_named(fmi3_built):
    with pytest.raises(FMUInterfaceError, match=r"body key 'displacement': displacement is an "
                       r"array of dimensions \[3\] \(3 values\), got 2 values"):
        _backend(SPRING_MASS3, displacement=[0.1, 0.0])
    with pytest.raises(FMUInterfaceError, match=r"body key 'stiffnes': the FMU has no "
                       r"variable 'stiffnes'"):
        _backend(SPRING_MASS3, stiffnes=K)
