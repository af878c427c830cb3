"""The linear beam FMU (fmus/beam) against the native co-rotational beam under the same load
history: cases/cantilever_elastica.toml (load-only participant, ramped tip load, heavy
stiffness-proportional damping) with a small tip force, both through `cosim run`."""
from __future__ import annotations

import numpy as np
import pytest

from broker.results import open_results
from tests.coupling.conftest import cosim

from .conftest import ROOT

pytestmark = pytest.mark.slow   # cosim runs of the beam FMU, about 2 min

CASE = ROOT / "cases" / "cantilever_elastica.toml"
EI, L = 10.0, 1.0
# The case's beam: E = 1.2e9 Pa, b x t = 0.1 x 0.01 m (I = b t^3 / 12), rho A = 1 kg/m.
# damping_ratio 0.7 at the first mode is rayleigh_beta = 2 * 0.7 / omega_1.
OMEGA1 = 1.8751040687119611 ** 2 * float(np.sqrt(EI / (1.0 * L ** 4)))
FMU_BODY = ("structure.bodies.beam={{fmu = \"{fmu}\", E = 1.2e9, I = 8.333333333333334e-09, "
            "rhoA = 1.0, L = 1.0, rayleigh_beta = %r, substeps = 2}}" % (2 * 0.7 / OMEGA1))
# A shorter history than the case's (2 s ramp, 2 s hold: the hold still damps the first
# mode by exp(-0.7 omega_1 2 s) ~ 1e-7); both integrate with Newmark average acceleration.
COMMON = ["load.ramp_time=2.0", "run.end_time=4.0"]


def _tip(tmp_path, tag, force, *sets):
    out = tmp_path / tag
    proc = cosim("run", CASE, "--out", out, "--set", f"load.force=[0.0, 0.0, {-force!r}]",
                 *[a for s in (*COMMON, *sets) for a in ("--set", s)])
    assert proc.returncode == 0, proc.stderr
    with open_results(out / "results.h5") as f:
        return f["bodies/beam/time"][:], f["bodies/beam/node_position"][:]


def test_linear_fmu_beam_agrees_with_the_native_beam_at_small_load(tmp_path, beam_fmu):
    rel, static = {}, {}
    for force in (0.2, 0.4):                     # alpha = P L^2 / EI = 0.02, 0.04
        t, xn = _tip(tmp_path, f"native{force}", force, "structure.bodies.beam.integrator=newmark")
        tf, xf = _tip(tmp_path, f"fmu{force}", force, "structure.backend=fmu",
                      FMU_BODY.format(fmu=beam_fmu))
        assert np.array_equal(t, tf) and xn.shape == xf.shape == (t.size, 21, 3)
        linear = force * L ** 3 / (3 * EI)
        # The FMU settles on the linear static answer P L^3 / 3 EI (cubic Hermite elements
        # are exact at the nodes for a tip load; 1e-6 covers the damped residue of the hold).
        assert abs(-xf[-1, -1, 2] - linear) / linear < 1e-6
        # Whole history, every node, deflection z, relative to the peak tip deflection.
        rel[force] = np.abs(xn[:, :, 2] - xf[:, :, 2]).max() / linear
        static[force] = abs(xn[-1, -1, 2] - xf[-1, -1, 2]) / linear
    ratio = static[0.4] / static[0.2]
    print(f"native vs FMU beam, relative to P L^3/3EI: history max |dz| alpha 0.02: "
          f"{rel[0.2]:.2e}, alpha 0.04: {rel[0.4]:.2e}; settled tip alpha 0.02: "
          f"{static[0.2]:.2e}, alpha 0.04: {static[0.4]:.2e}, ratio {ratio:.2f}")
    # Settled tip: the linear model drops the geometric nonlinearity of the co-rotational
    # beam, a relative effect of order alpha^2 (about 0.1 alpha^2). The gap must grow like
    # alpha^2 (ratio 4 for a doubled load; 3.5..4.5 leaves room for the alpha^4 term),
    # which shows it is the nonlinearity and not a model or load-history mismatch.
    assert static[0.2] < 1e-4
    assert 3.5 < ratio < 4.5
    # History: during the ramp the native beam also carries rotary inertia (rho I, which
    # the Euler-Bernoulli FMU leaves out: relative (beta_1 t / L)^2 / 12 ~ 3e-5 on the first
    # mode), so the bound is the sum of both, rounded up: 1e-4 at alpha = 0.02.
    assert rel[0.2] < 1e-4
