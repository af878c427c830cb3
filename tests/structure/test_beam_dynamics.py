"""Dynamic validation of the beam: natural frequencies, energy behaviour of the
generalized-alpha integrator, Rayleigh damping, stiffness stress, Newton failure reporting and
the time-step convergence order."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import eigh

from structure_node.backend import BackendError
from structure_node.beam.reference import clamped_free_frequencies

from .beams import STRIP, backend, strip_ei, tip, tip_loads

EI = strip_ei()
L = STRIP["length"]
RHO_A = STRIP["density"] * STRIP["width"] * STRIP["thickness"]
W_REF = clamped_free_frequencies(EI, RHO_A, L)
T1 = 2.0 * math.pi / W_REF[0]


def mode_shape(be, index=0):
    """(omega, nodal shape [n, 6]) of a linearised mode, normalised to unit tip z."""
    K, _, free = be.system_matrix("beam")
    M, _, _ = be.system_matrix("beam", mass=1.0, stiffness=0.0)
    w2, V = eigh(0.5 * (K + K.T), 0.5 * (M + M.T), subset_by_index=[index, index])
    v = np.zeros(6 * be.node_counts()["beam"])
    v[free] = V[:, 0]
    v = v.reshape(-1, 6)
    return math.sqrt(w2[0]), v / v[-1, 2]


def start_in_mode(be, amplitude):
    """Initial velocity in mode 1 with tip displacement amplitude `amplitude`."""
    w1, v = mode_shape(be)
    v *= amplitude * w1
    be.set_state("beam", velocity=v[:, :3], angular_velocity=v[:, 3:])
    return w1


def run(be, dt, steps, record=None):
    out = []
    for k in range(steps):
        be.advance(k * dt, dt, {})
        if record is not None:
            out.append(record(be))
    return np.array(out)


# ---- natural frequencies (issue: first three within 1 % with 20 elements) ----

@pytest.mark.parametrize("mass, measured", [("consistent", 1.6e-5), ("lumped", 9.0e-3)])
def test_clamped_free_frequencies(mass, measured):
    """Linearised K, M eigenvalues against (beta_n L)^2 sqrt(EI / (rho A L^4)). Consistent
    mass converges as h^4 (measured 8e-7, 2e-6, 1.6e-5); lumped (HRZ) as h^2 (1.3e-3,
    5.0e-3, 9.0e-3): both meet the issue's 1 %."""
    be = backend(elements=20, mass=mass)
    w = be.natural_frequencies("beam", 8)
    for w_ref in W_REF:
        # the soft-axis bending modes interleave with torsion and stiff-axis modes
        err = np.min(np.abs(w - w_ref)) / w_ref
        assert err < 1e-2
        assert err < 1.5 * measured


def test_time_domain_period():
    """Free vibration in mode 1 (trapezoidal rule, 100 steps per period): the period from
    zero crossings matches omega_1 to 0.1 % (trapezoidal period elongation is
    (w dt)^2 / 12 = 3.3e-4)."""
    be = backend(elements=20, rho_inf=1.0, newton_tolerance=1e-12)
    start_in_mode(be, 1e-4)
    dt = T1 / 100
    z = run(be, dt, 2000, lambda b: tip(b)[0][2])
    t = dt * np.arange(1, len(z) + 1)
    i = np.where((z[:-1] < 0.0) & (z[1:] >= 0.0))[0]
    crossings = t[i] - z[i] * dt / (z[i + 1] - z[i])
    period = (crossings[-1] - crossings[0]) / (len(crossings) - 1)
    assert abs(period / T1 - 1.0) < 1e-3


# ---- energy ----

@pytest.mark.slow
def test_energy_bounded_without_dissipation():
    """rho_inf = 1 (trapezoidal rule), released from a small tip deflection (alpha = 1e-3,
    all modes excited, w_max dt ~ 1e3), 100 periods at 100 steps per period: the energy
    stays within 1e-5 of its initial value (measured 5e-7: the trapezoidal rule conserves
    the energy of the linear system exactly, what is left is the O(alpha^2) nonlinearity
    and the Newton tolerance) and shows no trend (measured 1e-7). Full Newton here: the
    iterates of modified Newton approach from one side, so stopping them leaves a small
    systematic bias that acts as damping (measured 4e-5 over the 100 periods with the
    default reuse at 1e-12 of L, on a motion of only 3e-4 L); the test is about the
    integrator, so it takes the Newton error out of the picture."""
    be = backend(elements=20, rho_inf=1.0, newton_tolerance=1e-10, jacobian="newton")
    be.solve_static(tip_loads(be, force=(0.0, 0.0, 1e-3 * EI)), load_steps=1)
    e0 = be.energy("beam")["total"]
    e = run(be, T1 / 100, 10000, lambda b: b.energy("beam")["total"]) / e0 - 1.0
    assert np.abs(e).max() < 1e-5
    assert abs(e[-1000:].mean() - e[:1000].mean()) < 1e-6


@pytest.mark.slow
def test_energy_decays_with_numerical_dissipation_at_large_deflection():
    """rho_inf = 0.9 released from alpha = 1 (tip deflection 0.3 L): the high-frequency
    content is dissipated and the first mode keeps the energy: it rises at most 1e-4 above
    its start (measured 2.8e-5 in the first steps: the physical energy is not the quantity
    the scheme dissipates monotonically), trends down, and the loss after 100 periods is
    under 1 % (measured 0.5 %). (Undamped trapezoidal steps are not energy-stable in this nonlinear
    regime with w_max dt ~ 1e3, a known property of the Newmark family, Kuhl & Crisfield
    1999; hence the default rho_inf = 0.8.)"""
    be = backend(elements=20, rho_inf=0.9, newton_tolerance=1e-10)
    be.solve_static(tip_loads(be, force=(0.0, 0.0, 1.0 * EI)), load_steps=2)
    e0 = be.energy("beam")["total"]
    e = run(be, T1 / 100, 10000, lambda b: b.energy("beam")["total"]) / e0 - 1.0
    assert e.max() < 1e-4
    assert e[-1000:].mean() < e[:1000].mean()
    assert e[-1] > -1e-2


# ---- Rayleigh damping ----

@pytest.mark.parametrize("alpha, beta", [(0.05, 0.002), (0.0, 0.004), (0.2, 0.0)])
def test_rayleigh_decay_matches_modal_damping(alpha, beta):
    """Mode-1 free vibration decays at zeta = alpha / (2 w) + beta w / 2 (classical damping
    of the discrete system; trapezoidal rule adds no numerical damping). Log-decrement
    fit over 10 periods at 200 steps per period: measured within 5e-4 relative; 1 %
    allows for the peak-picking."""
    be = backend(elements=20, rho_inf=1.0, rayleigh_alpha=alpha, rayleigh_beta=beta,
                 newton_tolerance=1e-12)
    w1 = start_in_mode(be, 1e-4)
    dt = T1 / 200
    z = run(be, dt, 2000, lambda b: tip(b)[0][2])
    peaks = [i for i in range(1, len(z) - 1) if z[i] > z[i - 1] and z[i] >= z[i + 1]]
    slope = np.polyfit(np.array(peaks) * dt, np.log(z[peaks]), 1)[0]
    zeta = alpha / (2 * w1) + beta * w1 / 2
    assert abs(-slope / w1 / zeta - 1.0) < 1e-2


def test_damping_ratio_key():
    """damping_ratio = 0.02 at the default frequency (first bending mode) gives zeta_1 = 0.02
    (measured 0.01999)."""
    be = backend(elements=20, rho_inf=1.0, damping_ratio=0.02, newton_tolerance=1e-12)
    w1 = start_in_mode(be, 1e-4)
    dt = T1 / 200
    z = run(be, dt, 2000, lambda b: tip(b)[0][2])
    peaks = [i for i in range(1, len(z) - 1) if z[i] > z[i - 1] and z[i] >= z[i + 1]]
    slope = np.polyfit(np.array(peaks) * dt, np.log(z[peaks]), 1)[0]
    assert abs(-slope / w1 / 0.02 - 1.0) < 1e-2


# ---- stiffness stress and failure reporting ----

@pytest.mark.parametrize("E, max_strain", [(1e5, 2.0), (1e7, 1e-2), (1e9, 1e-4), (2e11, 1e-6)])
def test_stiffness_range_stable_far_above_explicit_limit(E, max_strain):
    """A vertical blade (the Luhar & Nepf strip, 0.2 m) under gravity and a sideways tip load,
    E from a soft gel to steel, fixed 1 ms substeps as a coupled run would impose. The step
    is far above the explicit limit 2 / w_max of the linearised chain (dt w_max / 2 from
    the eigenvalues: 18 for E = 1e5, 2.5e4 for steel). Newton converges every step and
    the state stays finite with unit quaternions. Axial strain bounds, measured x 3-5:
    E = 1e5 is a limp string (q L^3 / EI = 5.6e4) that falls through and whips; 1 ms
    does not resolve the whip (strain 1.3 at 300 ms, 0.2 with 0.01 ms steps), so only
    stability is asserted there; stiffer blades measured 1.7e-3, 3.4e-6, 1.8e-8."""
    from protocol.data import NodalLoads
    from structure_node.beam import BeamBackend
    table = dict(length=0.2, direction=[0.0, 0.0, 1.0], width=0.02, thickness=0.000404,
                 youngs_modulus=E, poisson_ratio=0.46, density=950.0, elements=20)
    be = BeamBackend({"blade": table}, (0.0, 0.0, -9.81))
    K, _, _ = be.system_matrix("blade")
    M, _, _ = be.system_matrix("blade", mass=1.0, stiffness=0.0)
    w_max = math.sqrt(eigh(0.5 * (K + K.T), 0.5 * (M + M.T), eigvals_only=True)[-1])
    dt = 1e-3
    assert dt * w_max / 2.0 > 10.0
    f = np.zeros((21, 3))
    f[-1, 0] = 1e-3
    loads = {"blade": NodalLoads(f, np.zeros((21, 3)))}
    strain = 0.0
    for k in range(300):
        be.advance(k * dt, dt, loads)
        p = be.state()["blade"].position
        strain = max(strain, np.abs(np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.01 - 1).max())
    st = be.state()["blade"]
    assert np.all(np.isfinite(st.position)) and np.all(np.isfinite(st.velocity))
    assert np.allclose(np.linalg.norm(st.orientation, axis=1), 1.0, atol=1e-12)
    assert strain < max_strain


def test_newton_failure_names_body_time_and_residual():
    be = backend(elements=10, newton_max_iterations=2)
    loads = tip_loads(be, force=(0.0, 0.0, 1e6))  # alpha = 3e6: absurd
    be.advance(0.0, 1e-3, tip_loads(be))
    with pytest.raises(BackendError) as info:
        be.advance(1e-3, 1e-3, loads)
    msg = str(info.value)
    assert "'beam'" in msg
    assert "t = 0.001 s" in msg
    assert "residual" in msg and "e+" in msg


# ---- convergence order in time ----

def test_time_step_convergence_order():
    """Generalized-alpha (rho_inf = 0.8) is second order: mode-1 motion with a 0.2 L tip
    amplitude (nonlinear), tip z at t = T1 / 2 (a zero crossing, where the phase error shows
    fully) against 1/3200 of a period. Measured ratios 4.07, 4.05 per halving: the observed
    order must be within [1.8, 2.2]."""
    def tip_at(div):
        be = backend(elements=20, rho_inf=0.8, newton_tolerance=1e-12)
        start_in_mode(be, 0.2)
        run(be, T1 / div, div // 2)
        return tip(be)[0][2]
    ref = tip_at(3200)
    errors = np.array([abs(tip_at(div) - ref) for div in (100, 200, 400)])
    orders = np.log2(errors[:-1] / errors[1:])
    assert np.all((orders > 1.8) & (orders < 2.2)), (errors, orders)


# ---- the integrator family ----

def test_newmark_trapezoidal_equals_generalized_alpha_without_dissipation():
    """Newmark (beta = 1/4, gamma = 1/2) and generalized-alpha with rho_inf = 1 are the same
    scheme (the pseudo-acceleration equals the acceleration): trajectories agree to the
    Newton tolerance (1e-12 of L; 1e-9 of L allows for its accumulation over 200 steps)."""
    tips = []
    for kw in (dict(integrator="newmark"), dict(integrator="generalized-alpha", rho_inf=1.0)):
        be = backend(elements=10, newton_tolerance=1e-12, jacobian="newton", **kw)
        be.solve_static(tip_loads(be, force=(0.0, 0.0, 0.5 * EI)), load_steps=2)
        tips.append(run(be, T1 / 100, 200, lambda b: tip(b)[0]))
    assert np.abs(tips[0] - tips[1]).max() < 1e-9 * L


@pytest.mark.parametrize("integrator", ["hht", "generalized-alpha"])
def test_dissipative_integrators_keep_the_first_mode(integrator):
    """HHT and generalized-alpha with rho_inf = 0.9 at 100 steps per period: the numerical
    damping of mode 1 is O((w dt)^3): amplitude loss over 10 periods measured 3.2e-4 (hht)
    and 1.9e-4 (generalized-alpha), asserted below 2e-3; the peak spacing gives the period
    of omega_1 (to the dt / 10 periods = 0.1 % the peaks resolve; 1 % asserted)."""
    be = backend(elements=20, integrator=integrator, rho_inf=0.9, newton_tolerance=1e-12)
    start_in_mode(be, 1e-4)
    dt = T1 / 100
    z = run(be, dt, 1000, lambda b: tip(b)[0][2])
    peaks = [i for i in range(1, len(z) - 1) if z[i] > z[i - 1] and z[i] >= z[i + 1]]
    assert 0.0 < 1.0 - z[peaks[-1]] / z[peaks[0]] < 2e-3
    period = (peaks[-1] - peaks[0]) * dt / (len(peaks) - 1)
    assert abs(period / T1 - 1.0) < 1e-2
