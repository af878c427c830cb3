"""The partitioned oscillator through `cosim run`: three OS processes over Zenoh loopback.

The monolithic solution is known exactly, so each scheme's coupling error is measurable.
"""
from __future__ import annotations

import numpy as np
import pytest

from .conftest import energy, exact, monolithic_trapezoid, partitioned_explicit, run_oscillator

WINDOWS = [0.004, 0.002, 0.001, 0.0005]


@pytest.mark.parametrize("scheme", ["serial-explicit", "parallel-explicit"])
@pytest.mark.slow
def test_explicit_schemes_exchange_the_data_they_claim(out, scheme):
    # Orders alone cannot tell Gauss-Seidel from Jacobi or spot a window of lag; the
    # hand-written partitioned steps can. Same arithmetic, different order of operations:
    # round-off only (1e-10 relative over 200 windows).
    sets = [f"coupling.scheme={scheme}", "mass1.window=0.005", "run.end_time=1.0"]
    if scheme == "parallel-explicit":
        sets.append("coupling.window=0.005")
    r = run_oscillator(out, *sets)
    ref = partitioned_explicit(r["dt"], serial=scheme == "serial-explicit")
    got = np.column_stack([r["u1"], r["u2"], r["v1"], r["v2"]])
    assert np.abs(got - ref).max() / np.abs(ref).max() < 1e-10
    other = partitioned_explicit(r["dt"], serial=scheme != "serial-explicit")
    assert np.abs(got - other).max() / np.abs(ref).max() > 1e-3   # the test can tell them apart


def _orders(errors):
    return [np.log2(errors[i] / errors[i + 1]) for i in range(len(errors) - 1)]


@pytest.mark.parametrize("scheme", ["serial-explicit", "parallel-explicit"])
@pytest.mark.slow
def test_explicit_schemes_converge_at_first_order(tmp_path, scheme):
    # Explicit coupling holds the partner's data constant over a window (a first-order
    # extrapolation), so the error against the exact solution falls like the window size,
    # whatever the (second-order) integrator inside each mass does.
    errors = []
    for w in WINDOWS:
        sets = [f"coupling.scheme={scheme}", f"mass1.window={w}", "run.end_time=1.0"]
        if scheme == "parallel-explicit":
            sets.append(f"coupling.window={w}")
        r = run_oscillator(tmp_path / f"{scheme}-{w}", *sets)
        u1, u2 = exact(r["t"])
        errors.append(max(np.abs(r["u1"] - u1).max(), np.abs(r["u2"] - u2).max()))
    orders = _orders(errors)
    print(f"{scheme}: max errors {errors}, observed orders {orders}")
    # Asymptotically, halving the window halves the error: the finest pair's observed
    # order must lie within 0.1 of 1. Coarser pairs are pre-asymptotic (parallel explicit
    # measured 1.24, 1.12, 1.06 here, tending to 1 from above), so for them only "at least
    # first order" is asserted.
    assert abs(orders[-1] - 1.0) < 0.1, orders
    assert all(p > 0.9 for p in orders), orders
    assert errors[-1] < 0.05


@pytest.mark.parametrize("acceleration", ["aitken", "iqn-ils"])
@pytest.mark.slow
def test_implicit_reaches_the_monolithic_discrete_solution(out, acceleration):
    r = run_oscillator(out, "coupling.scheme=serial-implicit",
                       f"coupling.acceleration={acceleration}", "coupling.relative_tolerance=1e-12",
                       "mass1.window=0.01", "run.end_time=1.0")
    ref = monolithic_trapezoid(r["dt"])
    got = np.column_stack([r["u1"], r["u2"], r["v1"], r["v2"]])
    rel = np.abs(got - ref).max() / np.abs(ref).max()
    print(f"{acceleration}: relative deviation {rel:.2e}, iterations per window "
          f"mean {r['iterations'].mean():.2f} max {r['iterations'].max()}")
    # The fixed point of the coupled iteration is exactly the monolithic trapezoidal step;
    # a 1e-12 convergence tolerance leaves far less than the 1e-8 the issue asks for.
    assert rel < 1e-8
    assert r["converged"].all()
    assert r["iterations"].max() < 20


@pytest.mark.slow
def test_iqn_ils_needs_fewer_iterations_than_constant_relaxation(tmp_path):
    its = {}
    for acc in ("constant", "iqn-ils"):
        r = run_oscillator(tmp_path / acc, "coupling.scheme=serial-implicit",
                           f"coupling.acceleration={acc}", "coupling.relaxation=0.5",
                           "coupling.max_iterations=200", "run.end_time=0.2")
        its[acc] = r["iterations"].mean()
    assert its["iqn-ils"] < its["constant"], its


def test_variable_windows_follow_the_first_participant(out):
    r = run_oscillator(out, "coupling.scheme=serial-implicit", "mass1.window=0.01",
                       "mass1.window_pattern=[1.0, 0.5, 0.25]", "run.end_time=0.5")
    assert set(np.round(r["dt"][:-1], 12)) == {0.01, 0.005, 0.0025}
    assert np.allclose(r["t"], r["t2"], rtol=0, atol=1e-12)   # both sides saw the same windows
    assert abs(r["t"][-1] - 0.5) < 1e-12                        # the last window is clipped
    ref = monolithic_trapezoid(r["dt"])
    got = np.column_stack([r["u1"], r["u2"], r["v1"], r["v2"]])
    assert np.abs(got - ref).max() / np.abs(ref).max() < 1e-8


@pytest.mark.slow
def test_implicit_trapezoid_conserves_energy_over_ten_periods(tmp_path):
    # The trapezoidal rule conserves the energy of a linear undamped system exactly; at
    # convergence the coupled pair is that scheme, so the energy may drift only by the
    # iteration error. Serial explicit is not conservative: shown for contrast.
    r = run_oscillator(tmp_path / "implicit", "coupling.scheme=serial-implicit",
                       "coupling.relative_tolerance=1e-12", "run.end_time=10.0")
    e = energy(r)
    e0 = 0.5 * (4 * np.pi ** 2 + 16 * np.pi ** 2)  # initial: both springs at u1 = 1
    drift = np.abs(e - e0).max() / e0
    rex = run_oscillator(tmp_path / "explicit", "coupling.scheme=serial-explicit",
                         "run.end_time=10.0")
    drift_explicit = np.abs(energy(rex) - e0).max() / e0
    print(f"energy drift over 10 periods: implicit {drift:.2e}, serial explicit "
          f"{drift_explicit:.2e}")
    assert drift < 1e-9
    assert drift_explicit > 100 * drift


def test_iteration_limit_stops_the_run_by_default(tmp_path):
    from .conftest import cosim, OSCILLATOR
    proc = cosim("run", OSCILLATOR, "--out", tmp_path, "--set", "coupling.max_iterations=2",
                 "--set", "coupling.acceleration=constant", "--set", "coupling.relaxation=0.1")
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert "window 0" in last and "did not converge in 2 iterations" in last, last


def test_iteration_limit_with_warn_is_reported_never_silent(tmp_path):
    from .conftest import cosim, OSCILLATOR
    import h5py
    proc = cosim("run", OSCILLATOR, "--out", tmp_path, "--set", "coupling.max_iterations=2",
                 "--set", "coupling.acceleration=constant", "--set", "coupling.relaxation=0.1",
                 "--set", "coupling.on_max_iterations=warn", "--set", "run.end_time=0.1")
    assert proc.returncode == 0, proc.stderr
    with h5py.File(tmp_path / "results.h5", "r") as f:
        converged = f["coupling/mass2/converged"][:]
        its = f["coupling/mass2/iterations"][:]
    assert converged.size == 10 and not converged.any() and (its == 2).all()
    assert "10 window(s) reached coupling.max_iterations" in proc.stderr
