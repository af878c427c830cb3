"""Static validation of the co-rotational beam: linear cantilever, large-deflection elastica,
torsion and out-of-plane bending, and the exactness of the Newton tangent."""
from __future__ import annotations

import math

import numpy as np
import pytest

from structure_node.beam import kernels as kn
from structure_node.beam.reference import (BISSHOPP_DRUCKER, elastica, linear_tip_load,
                                           linear_uniform_load)

from .beams import STRIP, backend, rotation_vector, strip_ei, tip, tip_loads

EI = strip_ei()
L = STRIP["length"]


def rel(a, b):
    return abs(a - b) / abs(b)


# ---- linear cantilever (issue: 0.1 % with 10 elements) ----
# Cubic Hermite elements reproduce the nodal values of the linear solution exactly for tip
# and for uniform loads (with consistent end moments), so the only error left is the
# geometric nonlinearity, O(alpha^2) = 1e-8 at alpha = 1e-4: 0.1 % is the figure.

LINEAR_ALPHA = 1e-4


def test_linear_tip_load():
    be = backend(elements=10)
    P = LINEAR_ALPHA * EI / L ** 2
    be.solve_static(tip_loads(be, force=(0.0, 0.0, P)), load_steps=1)
    d, q = tip(be)
    w_ref, th_ref = linear_tip_load(P, L, EI)
    assert rel(d[2], w_ref) < 1e-3
    # rotation about -y takes +x towards +z
    assert rel(-rotation_vector(q)[1], th_ref) < 1e-3


def test_linear_uniform_load():
    be = backend(elements=10)
    qz = LINEAR_ALPHA * EI / L ** 3
    be.solve_static(line_loads={"beam": (0.0, 0.0, qz)}, load_steps=1)
    d, q = tip(be)
    w_ref, th_ref = linear_uniform_load(qz, L, EI)
    assert rel(d[2], w_ref) < 1e-3
    assert rel(-rotation_vector(q)[1], th_ref) < 1e-3


def test_self_weight_is_a_uniform_load():
    g = 9.81
    be = backend(gravity=(0.0, 0.0, -g), elements=10, youngs_modulus=2e15)  # keep it linear
    be.solve_static(load_steps=1)
    d, _ = tip(be)
    rho_a = STRIP["density"] * STRIP["width"] * STRIP["thickness"]
    w_ref, _ = linear_uniform_load(-rho_a * g, L, strip_ei(dict(STRIP, youngs_modulus=2e15)))
    assert rel(d[2], w_ref) < 1e-3


def test_skew_beam_matches_axis_aligned():
    """The same cantilever along an arbitrary direction gives the same tip deflection: the
    element has no preferred global axes."""
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    width = np.cross(axis, [0.0, 0.0, 1.0])
    width /= np.linalg.norm(width)
    normal = np.cross(axis, width)
    be = backend(elements=10, direction=list(axis), width_axis=list(width), base=[1., 2., 3.])
    P = 1.0 * EI / L ** 2
    be.solve_static(tip_loads(be, force=P * normal), load_steps=4)
    d, _ = tip(be)
    ref = elastica(L, EI, tip_load=P)
    # 20-element accuracy is checked elsewhere; here the two runs must agree to round-off
    # of the Newton tolerance (1e-11 relative), so 1e-8 leaves margin.
    be2 = backend(elements=10)
    be2.solve_static(tip_loads(be2, force=(0.0, 0.0, P)), load_steps=4)
    d2, _ = tip(be2)
    assert abs(d @ normal - d2[2]) < 1e-8 * L
    assert abs(-(d @ axis) - (-d2[0])) < 1e-8 * L
    assert rel(d @ normal, ref.deflection) < 5e-3


# ---- large deflection (issue: Bisshopp & Drucker within 0.5 % with 20 elements) ----

@pytest.mark.parametrize("alpha", [1.0, 2.0])
def test_elastica_bisshopp_drucker(alpha):
    be = backend(elements=20)
    P = alpha * EI / L ** 2
    be.solve_static(tip_loads(be, force=(0.0, 0.0, P)), load_steps=4)
    d, _ = tip(be)
    w_ref, u_ref = BISSHOPP_DRUCKER[alpha]
    # Measured at 20 elements: w 6.6e-5 / 1.5e-4, u 3.6e-4 / 2.6e-4 (alpha 1 / 2); the error
    # is O(h^2) (benchmark).
    # 0.5 % is the figure and the published table has 4-5 significant digits.
    assert rel(d[2] / L, w_ref) < 5e-3
    assert rel(-d[0] / L, u_ref) < 5e-3


# Shooting-method elastica at other load levels, same 0.5 % criterion as Bisshopp & Drucker.
# Measured with 20 elements: largest error 5.1e-4 (shortening at alpha = 0.25: the chord of
# each element is slightly shorter than its arc, an O(h^2) relative error that does not
# vanish at small load); deflection and rotation errors 5e-6 .. 3.5e-4.
@pytest.mark.parametrize("alpha", [0.25, 0.5, 3.0, 5.0, 10.0])
def test_elastica_tip_load_shooting(alpha):
    be = backend(elements=20)
    P = alpha * EI / L ** 2
    be.solve_static(tip_loads(be, force=(0.0, 0.0, P)), load_steps=max(2, int(2 * alpha)))
    d, q = tip(be)
    ref = elastica(L, EI, tip_load=P)
    assert rel(d[2], ref.deflection) < 5e-3
    assert rel(-d[0], ref.shortening) < 5e-3
    assert rel(-rotation_vector(q)[1], ref.rotation) < 5e-3


@pytest.mark.parametrize("beta", [1.0, 3.0, 10.0, 30.0])
def test_elastica_uniform_load_shooting(beta):
    """Dead uniform load q with q L^3 / EI = beta. Measured: largest error 5.7e-4
    (shortening, beta = 1); 5.2e-4 in deflection at beta = 30."""
    be = backend(elements=20)
    qz = beta * EI / L ** 3
    be.solve_static(line_loads={"beam": (0.0, 0.0, qz)}, load_steps=max(2, int(beta)))
    d, q = tip(be)
    ref = elastica(L, EI, uniform_load=qz)
    assert rel(d[2], ref.deflection) < 5e-3
    assert rel(-d[0], ref.shortening) < 5e-3
    assert rel(-rotation_vector(q)[1], ref.rotation) < 5e-3


# ---- 3-D ----

def test_tip_torque_twist():
    """Pure twist of a straight beam is linear at any angle: phi = T L / (G J), here 1 rad."""
    be = backend(elements=10)
    body = be.bodies["beam"]
    GJ = body.shear_modulus * body.torsion_constant
    T = 1.0 * GJ / L
    be.solve_static(tip_loads(be, moment=(T, 0.0, 0.0)), load_steps=2)
    d, q = tip(be)
    rv = rotation_vector(q)
    assert rel(rv[0], T * L / GJ) < 1e-6  # exact up to the Newton tolerance
    assert np.abs(d).max() < 1e-9 * L


def test_tip_load_at_45_degrees_circular_bends_both_ways_equally():
    """A circular section loaded at 45 degrees between y and z deflects equally in y and z,
    also at large deflection (alpha = 2): the symmetry must be exact to round-off."""
    be = backend(elements=20, section="circular", width=0.0, thickness=0.0, diameter=0.01)
    EIc = STRIP["youngs_modulus"] * math.pi * 0.01 ** 4 / 64.0
    P = 2.0 * EIc / L ** 2
    be.solve_static(tip_loads(be, force=(0.0, P / math.sqrt(2), P / math.sqrt(2))),
                    load_steps=4)
    d, _ = tip(be)
    assert abs(d[1] - d[2]) < 1e-9 * L
    ref = elastica(L, EIc, tip_load=P)
    # The circular rod (d/L = 0.01) is 1.6e5 times stiffer axially than in bending, so
    # axial strain adds < 1e-5: the 20-element 0.5 % criterion applies.
    assert rel(math.hypot(d[1], d[2]), ref.deflection) < 5e-3


def test_rectangular_section_uses_the_right_second_moment():
    """Linear tip load at 45 degrees on a 20 x 1 mm strip: the thin direction (z) takes
    I = b t^3/12 and the wide direction (y) I = t b^3/12; each component is within 0.1 %."""
    be = backend(elements=10)
    E, b, t = STRIP["youngs_modulus"], STRIP["width"], STRIP["thickness"]
    I_soft, I_stiff = b * t ** 3 / 12.0, t * b ** 3 / 12.0
    P = LINEAR_ALPHA * E * I_soft / L ** 2
    c = P / math.sqrt(2.0)
    be.solve_static(tip_loads(be, force=(0.0, c, c)), load_steps=1)
    d, _ = tip(be)
    assert rel(d[2], linear_tip_load(c, L, E * I_soft)[0]) < 1e-3
    assert rel(d[1], linear_tip_load(c, L, E * I_stiff)[0]) < 1e-3
    assert d[2] / d[1] == pytest.approx(I_stiff / I_soft, rel=1e-3)


# ---- the tangent ----

def test_tangent_matches_finite_differences():
    """The analytic tangent (with the eta terms of the co-rotated frame, the T_s^-1 terms and
    the line-load moments) equals central differences of the residual in a random large
    deformation, perturbing translations and spatial spins. Differences with step 1e-6 are
    accurate to ~1e-9 of max|K|, so 1e-7 separates an exact tangent from a missing term
    (the smallest missing term we introduced on purpose while developing was 1e-3)."""
    rng = np.random.default_rng(7)
    be = backend(gravity=(0.0, 0.0, -9.81), elements=3, support="free", youngs_modulus=1e7,
                 width=0.03, thickness=0.01, density=1000.0)
    st = be._rows("beam")
    st[:, 0:3] += rng.normal(scale=0.1, size=(4, 3))
    for i in range(4):
        st[i, 3:7] = kn.quat_exp(*rng.normal(scale=0.5, size=3))
    base = st.copy()
    K, _, _ = be.system_matrix("beam", free_only=False)
    eps = 1e-6
    K_fd = np.zeros_like(K)
    for j in range(24):
        i, k = divmod(j, 6)
        r = []
        for sign in (1.0, -1.0):
            st[:] = base
            if k < 3:
                st[i, k] += sign * eps
            else:
                spin = np.zeros(3)
                spin[k - 3] = sign * eps
                st[i, 3:7] = kn.quat_mul(*kn.quat_exp(*spin), *base[i, 3:7])
            r.append(be.system_matrix("beam", free_only=False)[1])
        K_fd[:, j] = (r[0] - r[1]) / (2 * eps)
    assert np.abs(K - K_fd).max() < 1e-7 * np.abs(K).max()


def test_newton_converges_quadratically():
    """Exact tangent => quadratic convergence: alpha = 2 in one load step needs few
    iterations (measured 8) where a modified Newton needs dozens."""
    be = backend(elements=20)
    P = 2.0 * EI / L ** 2
    its = be.solve_static(tip_loads(be, force=(0.0, 0.0, P)), load_steps=1)
    assert its["beam"] <= 10
