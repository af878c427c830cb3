"""FMI 3.0: fmus/spring_mass3 (the spring mass's model.c behind an FMI 3.0 frame, with array
variables force[1,3], position[1,3], ...) builds with FMPy from sources/buildDescription.xml,
passes FMPy's validation, runs through FMU3Slave, and reproduces the FMI 2.0 spring mass.
This drives FMPy directly; tests/fmu/test_fmi3_backend.py runs it through backend = "fmu"."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from .conftest import ROOT

pytestmark = pytest.mark.slow   # builds the FMI 3.0 FMU, about 6 s

SRC = ROOT / "fmus" / "spring_mass3"
K, C, U0 = 39.47841760435743, 0.3, [0.1, 0.0, -0.2]
VR = {"stiffness": 1, "damping": 2, "displacement": 6, "force": 15, "position": 18,
      "velocity": 21, "time": 24}


@pytest.fixture(scope="module")
def fmi3_fmu(tmp_path_factory):
    from fmpy.build import build_platform_binary
    from fmpy.util import create_zip_archive
    tmp = tmp_path_factory.mktemp("fmi3")
    unz = tmp / "spring_mass3"
    shutil.copytree(SRC, unz, symlinks=False)        # shared sources resolved
    (tmp / "build").mkdir()
    build_platform_binary(str(unz), build_dir=str(tmp / "build"))
    create_zip_archive(str(tmp / "spring_mass3.fmu"), str(unz))
    return unz, tmp / "spring_mass3.fmu"


def test_fmi3_spring_mass_validates_and_reproduces_fmi2(fmi3_fmu, spring_mass_fmu):
    from fmpy import read_model_description
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave
    from fmpy.validation import validate_fmu
    from structure_node.fmu import resolve

    unz, fmu = fmi3_fmu
    assert validate_fmu(str(fmu)) == []
    md3 = read_model_description(str(fmu), validate=True, validate_variable_names=True)
    assert md3.fmiVersion == "3.0"
    dims = {v.name: [int(d.start) for d in v.dimensions] for v in md3.modelVariables}
    assert dims["force"] == dims["position"] == dims["velocity"] == [1, 3]

    log = []
    s3 = FMU3Slave(guid=md3.guid, unzipDirectory=str(unz),
                   modelIdentifier=md3.coSimulation.modelIdentifier, instanceName="fmi3")
    s3.instantiate(logMessage=lambda env, status, category, message: log.append(message))
    s3.enterInitializationMode(startTime=0.0)
    s3.setFloat64([VR["stiffness"], VR["damping"]], [K, C])
    s3.setFloat64([VR["displacement"]], U0)                        # one array, 3 values
    s3.exitInitializationMode()

    u2 = resolve(spring_mass_fmu)
    md2 = read_model_description(str(u2))
    s2 = FMU2Slave(guid=md2.guid, unzipDirectory=str(u2), modelIdentifier="spring_mass",
                   instanceName="fmi2")
    s2.instantiate()
    s2.setupExperiment(startTime=0.0)
    s2.enterInitializationMode()
    s2.setReal([1, 2, 6, 7, 8], [K, C, *U0])
    s2.exitInitializationMode()

    h, worst, saved = 0.01, 0.0, None
    for k in range(200):
        f = [np.sin(2.0 * k * h), 0.0, 1.0 - np.cos(k * h)]
        s3.setFloat64([VR["force"]], f)
        s2.setReal([15, 16, 17], f)
        s3.doStep(k * h, h)
        s2.doStep(k * h, h)
        a = np.array(s3.getFloat64([VR["position"], VR["velocity"]], 6))
        b = np.array(s2.getReal(list(range(18, 24))))
        worst = max(worst, float(np.abs(a - b).max()))
        if k == 99:
            saved, at = s3.getFMUState(), a.copy()
    # The same model.c does the same arithmetic behind both frames: identical, not close.
    assert worst == 0.0
    assert s3.getFloat64([VR["time"]]) == pytest.approx([200 * h], rel=1e-12)
    assert np.abs(a).max() > 0.05                      # it moved: the comparison means something
    s3.setFMUState(saved)                               # fmi3GetFMUState / fmi3SetFMUState
    assert np.array_equal(s3.getFloat64([VR["position"], VR["velocity"]], 6), at)
    s3.freeFMUState(saved)
    # An array given the wrong number of values is an error the FMU explains.
    with pytest.raises(FMICallException):
        s3.setFloat64([VR["force"]], [1.0, 2.0])
    assert "nValues = 2, but the 1 value references hold 3 values" in log[-1].decode()
    for s in (s3, s2):
        s.terminate()
        s.freeInstance()
