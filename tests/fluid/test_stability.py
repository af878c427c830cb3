"""Stability: CFL and speed-of-sound sweep; beyond the stable range the run stops with a
FluidDivergence within a bounded number of steps and never produces non-finite output.

Stable range measured on the 2-D dam break at dp = a/10 to T = 3 (docs/fluid.md):
CFL 0.1 to 0.7 clean for coefsound 3 to 40; CFL 1.0-1.2 still runs but with density errors
up to 8 %; CFL 1.5 diverges (density out of bounds after 28-105 steps). coefsound 2 runs;
1.5 diverges after ~130 steps (30 % compression), 1.0 at the first step.
"""
import numpy as np
import pytest

from fluid_node.sph import FluidDivergence, FluidSolver

from .cases import dam_break_2d, run_front

A = 0.25


_REF = {}


def reference(coefsound):
    """Front at CFL 0.1 for this coefsound (Monaghan viscosity scales with cs, so the front
    depends on coefsound itself: compare time steps at equal cs)."""
    if coefsound not in _REF:
        _REF[coefsound] = run_front(FluidSolver(dam_break_2d(a=A, res=10, cfl=0.1,
                                                             coefsound=coefsound)), A, [1.5, 3.0])
    return _REF[coefsound]


# The quick subset keeps (0.7, 10); the others take 4-25 s, mostly the CFL 0.1 reference
# run at coefsound 40.
@pytest.mark.parametrize("cfl,coefsound", [pytest.param(0.4, 10, marks=pytest.mark.slow),
                                           (0.7, 10),
                                           pytest.param(0.4, 40, marks=pytest.mark.slow),
                                           pytest.param(0.7, 40, marks=pytest.mark.slow)])
def test_stable_range(cfl, coefsound):
    s = FluidSolver(dam_break_2d(a=A, res=10, cfl=cfl, coefsound=coefsound))
    z = run_front(s, A, [1.5, 3.0])
    d = s.diagnostics()
    ref = reference(coefsound)
    print(f"CFL {cfl} coefsound {coefsound}: front rel. change vs CFL 0.1 "
          f"{np.max(np.abs(z - ref) / ref):.1e} (tol 0.01), rho {d['rho_min']:.1f}..{d['rho_max']:.1f}")
    # inside the stable range the front does not depend on the time step: within 1 % of the
    # CFL 0.1 run (the symplectic scheme is second order in dt; measured differences are
    # ~1e-4 of Z, the 1 % allows for the front particle changing under a perturbation)
    assert np.all(np.abs(z - ref) <= 0.01 * ref), (z, ref)
    # and the density stays within the weakly compressible regime (< 2 % compression at
    # coefsound >= 10, i.e. Mach <= 0.14 with some splash)
    assert d["rho_max"] < 1.02 * 1000.0 and d["rho_min"] > 0.98 * 1000.0


@pytest.mark.parametrize("cfl,coefsound,max_steps", [(1.5, 20, 200), (2.5, 20, 50),
                                                     (0.2, 1.5, 200), (0.2, 1.0, 1)])
def test_beyond_range_stops_with_diagnosis(cfl, coefsound, max_steps):
    s = FluidSolver(dam_break_2d(a=A, res=10, cfl=cfl, coefsound=coefsound))
    with pytest.raises(FluidDivergence) as err:
        for _ in range(max_steps):
            s.step(s.stable_dt())
            # every state the caller can observe before the raise is finite
            assert np.isfinite(s.fluid_positions()).all()
            assert np.isfinite(s.fluid_density()).all()
    print(f"CFL {cfl} coefsound {coefsound}: {err.value.reason} at step {err.value.step} "
          f"(limit {max_steps})")
    assert err.value.reason in ("density", "speed", "nonfinite")
    assert err.value.step <= max_steps
    # after a divergence the solver refuses to go on or be sampled (no garbage downstream)
    with pytest.raises(FluidDivergence):
        s.step(1e-5)
    with pytest.raises(FluidDivergence):
        s.sample_probes()


def test_time_step_collapse_is_diagnosed():
    # The dam break's stable dt falls by ~2 % as the flow develops (h max|v.r|/r^2 grows);
    # a limit of 99.5 % of the first dt makes that a "collapse", exercising the real check.
    sec = dam_break_2d(a=A, res=10, limits=dict(dt_min_ratio=0.995))
    s = FluidSolver(sec)
    with pytest.raises(FluidDivergence) as err:
        for _ in range(2000):
            s.step(s.stable_dt())
    assert err.value.reason == "dt"
