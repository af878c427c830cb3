"""cases/cantilever_linear.toml runs with either structure backend by changing only
`--set structure.backend=...`: the native co-rotational beam as written, the linear beam FMU
(fmus/beam, named by the case's section-level `fmu`) with the same body table. Two real
`cosim run`s (broker, load participant and structure node as OS processes over Zenoh); the
tip deflections from both results.h5 are compared.

At alpha = P L^2 / EI = 0.02 the two models differ only by the geometric nonlinearity the
linear FMU leaves out. That gap is not a tolerance to tune: it is computed independently,
from the inextensible elastica (structure_node.beam.reference, shooting method), and the
measured gap must match it."""
from __future__ import annotations

import numpy as np
import pytest

from broker.results import open_results, read_status
from structure_node.beam.reference import elastica
from tests.coupling.conftest import cosim

from .conftest import ROOT

pytestmark = pytest.mark.slow   # two cosim runs, about 20 s

CASE = ROOT / "cases" / "cantilever_linear.toml"
P, L, EI = 0.2, 1.0, 10.0          # the case: tip load, length, E b t^3 / 12
LINEAR = P * L ** 3 / (3 * EI)      # static tip deflection of the linear cantilever


def _run(out, *sets):
    proc = cosim("run", CASE, "--out", out, *[a for s in sets for a in ("--set", s)])
    assert proc.returncode == 0, proc.stderr
    with open_results(out / "results.h5") as f:
        assert read_status(f) == "completed"
        return f["bodies/beam/time"][:], f["bodies/beam/node_position"][:]


def test_same_case_native_and_fmu_beam(tmp_path, beam_fmu):
    t, xn = _run(tmp_path / "native")
    tf, xf = _run(tmp_path / "fmu", "structure.backend=fmu")
    assert np.array_equal(t, tf) and xn.shape == xf.shape == (250, 21, 3)
    assert abs(t[-1] - 2.5) < 1e-12
    ref = elastica(L, EI, tip_load=P)
    nonlinear = (LINEAR - ref.deflection) / LINEAR     # 4.57e-5: what the FMU leaves out
    wn, wf = -xn[:, -1, 2], -xf[:, -1, 2]

    # 1. Each settles on its own static answer. The 1.5 s hold at damping ratio 0.7 leaves
    # exp(-0.7 omega_1 1.5 s) = 8e-6 of the ramp-end lag (2 zeta / (omega_1 T_ramp) = 0.13
    # of the load): about 1e-6 relative; bound 1e-5. Hermite elements (FMU) are exact at
    # the nodes for a tip load; the native beam's 20-element error here is below 1e-8.
    settle_f = abs(wf[-1] - LINEAR) / LINEAR
    settle_n = abs(wn[-1] - ref.deflection) / ref.deflection
    assert settle_f < 1e-5 and settle_n < 1e-5

    # 2. Settled tip gap = the elastica's nonlinear correction. Both runs carry the same
    # linear dynamic residue (same Newmark scheme, same dt, same damping), which cancels in
    # the difference; 5 % of the correction (2.3e-6) would cover even two uncancelled 1e-6
    # residues. A wrong mapping (I, rhoA, damping, elements) would be off by far more.
    gap = (wf[-1] - wn[-1]) / LINEAR
    assert abs(gap - nonlinear) < 0.05 * nonlinear

    # 3. Whole history, every node, z. The nonlinear gap grows as the square of the
    # deflection, so it peaks at the largest deflection (overshoot measured from the FMU
    # run); the native beam's rotary inertia (rho I, left out by the FMU) shifts the first
    # frequency by about 2e-5 and acts on the dynamic part of the response (at most 0.13 of
    # it): below 1e-5, added as a separate term.
    history = np.abs(xn[:, :, 2] - xf[:, :, 2]).max() / LINEAR
    peak = np.abs(wf).max() / LINEAR
    assert history < nonlinear * peak ** 2 + 1e-5

    # 4. Axially, the native tip shortens as the elastica says (within 1 %); the linear FMU
    # keeps x = L. This is the other face of the same nonlinearity.
    short_n, short_f = L - xn[-1, -1, 0], L - xf[-1, -1, 0]
    assert short_f == 0.0 and abs(short_n - ref.shortening) < 0.01 * ref.shortening
    print(f"cantilever_linear, alpha = 0.02: settled tip native {wn[-1]:.9e} m, FMU "
          f"{wf[-1]:.9e} m; gap {gap:.4e} vs elastica correction {nonlinear:.4e} "
          f"(ratio {gap / nonlinear:.4f}); history max |dz| / (PL^3/3EI) {history:.3e}; "
          f"settling residue native {settle_n:.1e}, FMU {settle_f:.1e}")
