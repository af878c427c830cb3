"""Reference solutions the beam is validated against: linear cantilever formulas, the exact
inextensible elastica of a cantilever under a dead tip load or a dead uniform load (shooting
method with scipy), Bisshopp & Drucker's tabulated values, and clamped-free frequencies.

Used by tests/structure and benchmarks/bench_beam.py; nothing here is on the simulation path.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Bisshopp & Drucker (1945), alpha = P L^2 / EI: (tip deflection w/L, axial shortening u/L).
BISSHOPP_DRUCKER = {1.0: (0.30172, 0.05643), 2.0: (0.49346, 0.16064)}

# Clamped-free Euler-Bernoulli eigenvalues beta_n L.
CLAMPED_FREE_BETA_L = (1.8751040687119611, 4.6940911329741745, 7.8547574382376126)


@dataclass(frozen=True)
class ElasticaTip:
    deflection: float   # tip displacement along the load, m
    shortening: float   # tip displacement back along the undeformed axis, m
    rotation: float     # tip rotation, rad


def clamped_free_frequencies(ei: float, mass_per_length: float, length: float) -> np.ndarray:
    """First three bending frequencies of a cantilever, rad/s."""
    return np.array([bl ** 2 for bl in CLAMPED_FREE_BETA_L]) * math.sqrt(
        ei / (mass_per_length * length ** 4))


def linear_tip_load(P, L, EI):
    """(tip deflection, tip rotation) of a linear cantilever under a tip load."""
    return P * L ** 3 / (3.0 * EI), P * L ** 2 / (2.0 * EI)


def linear_uniform_load(q, L, EI):
    """(tip deflection, tip rotation) of a linear cantilever under a uniform load per length."""
    return q * L ** 4 / (8.0 * EI), q * L ** 3 / (6.0 * EI)


def elastica(length: float, ei: float, tip_load: float = 0.0, uniform_load: float = 0.0,
             rtol: float = 1e-11) -> ElasticaTip:
    """Inextensible cantilever (clamped at s = 0) under a dead tip load and/or a dead uniform
    load per length, both perpendicular to the undeformed axis:

        EI theta''(s) = -(P + q (L - s)) cos theta(s),  theta(0) = 0,  theta'(L) = 0,

    solved by shooting on the root curvature theta'(0) (scipy solve_ivp + brentq).
    """
    from scipy.integrate import solve_ivp
    from scipy.optimize import brentq

    P, q, L = tip_load, uniform_load, length

    def rhs(s, y):
        theta, kappa = y[0], y[1]
        return [kappa, -(P + q * (L - s)) * math.cos(theta) / ei, math.cos(theta),
                math.sin(theta)]

    def shoot(kappa0):
        sol = solve_ivp(rhs, (0.0, L), [0.0, kappa0, 0.0, 0.0], method="DOP853",
                        rtol=rtol, atol=rtol * 1e-3)
        return sol.y[:, -1]

    kappa_max = (P * L + 0.5 * q * L * L) / ei  # root moment of the undeformed beam
    if kappa_max == 0.0:
        return ElasticaTip(0.0, 0.0, 0.0)
    kappa0 = brentq(lambda k: shoot(k)[1], 0.0, kappa_max * (1.0 + 1e-9), xtol=1e-15,
                    rtol=1e-14)
    theta, _, x, z = shoot(kappa0)
    return ElasticaTip(z, L - x, theta)
