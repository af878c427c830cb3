"""The spring-mass FMU (fmus/spring_mass) takes the place of mass 2 in the partitioned
oscillator (cases/oscillator.toml) and reproduces the monolithic trapezoidal solution, as
the Python `mass` participant does. Three OS processes over Zenoh, through `cosim run`."""
from __future__ import annotations

import numpy as np
import pytest

from tests.coupling.conftest import monolithic_trapezoid, run_oscillator

pytestmark = pytest.mark.slow   # cosim runs, 15-20 s each

IMPLICIT = ["coupling.scheme=serial-implicit", "coupling.acceleration=iqn-ils",
            "coupling.relative_tolerance=1e-12", "mass1.window=0.01", "run.end_time=1.0"]


def _uv(r):
    return np.column_stack([r["u1"], r["u2"], r["v1"], r["v2"]])


def test_spring_mass_fmu_reproduces_the_monolithic_solution(tmp_path, spring_mass_fmu):
    fmu = run_oscillator(tmp_path / "fmu", *IMPLICIT, "mass2.backend=fmu",
                         f"mass2.bodies.mass2.fmu={spring_mass_fmu}")
    ref = monolithic_trapezoid(fmu["dt"])
    rel = np.abs(_uv(fmu) - ref).max() / np.abs(ref).max()
    py = run_oscillator(tmp_path / "py", *IMPLICIT)
    rel_py = np.abs(_uv(fmu) - _uv(py)).max() / np.abs(ref).max()
    print(f"spring-mass FMU: relative deviation from the monolithic trapezoid {rel:.2e}, "
          f"from the Python mass participant {rel_py:.2e}; iterations per window mean "
          f"{fmu['iterations'].mean():.2f}")
    # Same bound as the Python participant (tests/coupling/test_oscillator.py): the coupled
    # fixed point is the monolithic trapezoidal step, a 1e-12 tolerance leaves far less
    # than 1e-8. The C model does the Python backend's arithmetic in the same order, so the
    # two runs differ only by what the 1e-12 convergence tolerance lets through.
    assert rel < 1e-8
    assert rel_py < 1e-10
    assert fmu["converged"].all() and fmu["iterations"].max() < 20
    # Implicit coupling repeated windows, so fmi2GetFMUstate / fmi2SetFMUstate were used.
    assert fmu["iterations"].min() > 1


def test_section_fmu_key_and_backend_swap(tmp_path, spring_mass_fmu):
    # The section-level key lets one case run with either backend by changing only
    # mass2.backend: `fmu` is ignored by the mass backend, and the FMU takes the body's
    # mass / stiffness / displacement as start values of its parameters of those names.
    sets = [*IMPLICIT, f"mass2.fmu={spring_mass_fmu}"]
    runs = {b: run_oscillator(tmp_path / b, *sets, f"mass2.backend={b}") for b in ("mass", "fmu")}
    ref = monolithic_trapezoid(runs["fmu"]["dt"])
    for r in runs.values():
        assert np.abs(_uv(r) - ref).max() / np.abs(ref).max() < 1e-8
