"""The physics of the SPH scheme as small named Numba functions: kernel, equation of state,
and one function per pair term of the continuity and momentum equations.

A scheme (scheme.py) composes these; adding a term means one function here and one call
there. Conventions: r_ab = r_a - r_b, v_ab = v_a - v_b, and the kernel gradient is
grad_a W_ab = fac * r_ab with `fac` from `wendland_fac` (no 1/r, so no division per pair).
All are scalar functions on floats so LLVM inlines them into the pair loop. Divisions limit
the pair loop on this project's CPUs (a division or square root takes several times a
multiplication's throughput; docs/fluid.md, Performance), so the terms take the reciprocals
a pair needs, which the caller computes once: inv_rho_a per particle, inv_rho_b per particle
(read, not divided, per pair), and inv_r2e = 1/(r^2 + eta^2) and inv_rho_sum =
1/(rho_a + rho_b) from one division per pair.
"""
from __future__ import annotations

import math

import numba as nb

GAMMA = 7  # Tait exponent; written as multiplications in tait_pressure (no pow call per particle)


# ---------------------------------------------------------------- Wendland C2 kernel
def wendland_alpha(dim: int, h: float) -> float:
    """Normalisation aD: 7/(4 pi h^2) in 2-D, 21/(16 pi h^3) in 3-D."""
    return 7.0 / (4.0 * math.pi * h * h) if dim == 2 else 21.0 / (16.0 * math.pi * h ** 3)


@nb.njit(cache=True, inline="always")
def wendland_w(q, alpha):
    """W(q) = aD (1 - q/2)^4 (2q + 1) for q < 2, else 0."""
    if q >= 2.0:
        return 0.0
    t = 1.0 - 0.5 * q
    t2 = t * t
    return alpha * t2 * t2 * (2.0 * q + 1.0)


@nb.njit(cache=True, inline="always")
def wendland_fac(q, c_grad):
    """grad W = fac * r_ab with fac = (dW/dr)/r = -5 aD (1 - q/2)^3 / h^2; c_grad = -5 aD / h^2."""
    t = 1.0 - 0.5 * q
    return c_grad * t * t * t


# ---------------------------------------------------------------- equation of state
@nb.njit(cache=True, inline="always")
def tait_pressure(rho, rho0, b_tait):
    """P = B ((rho/rho0)^7 - 1), B = cs^2 rho0 / 7; x^7 as four multiplications."""
    x = rho / rho0
    x2 = x * x
    x3 = x2 * x
    return b_tait * (x3 * x3 * x - 1.0)


def hydrostatic_density(depth, rho0, b_tait, g):
    """Density whose Tait pressure is rho0 g depth (numpy, used at set-up only)."""
    return rho0 * (1.0 + rho0 * g * depth / b_tait) ** (1.0 / GAMMA)


# ---------------------------------------------------------------- continuity terms
@nb.njit(cache=True, inline="always")
def continuity(m_b, vdotgw, rho_a, inv_rho_b):
    """drho_a/dt += m_b (rho_a/rho_b) v_ab . grad W (DualSPHysics form)."""
    return m_b * vdotgw * rho_a * inv_rho_b


@nb.njit(cache=True, inline="always")
def diffusion_molteni(kh_cs, m_b, rho_a, rho_b, inv_rho_b, rdotgw, inv_r2e):
    """Molteni & Colagrossi (2009) delta-SPH: -2 delta h cs (rho_a/rho_b - 1) m_b r.gradW/(r^2+eta^2)
    (DualSPHysics' DDT form); kh_cs = 2 delta h cs."""
    return kh_cs * (rho_a - rho_b) * rdotgw * m_b * inv_rho_b * inv_r2e


@nb.njit(cache=True, inline="always")
def diffusion_fourtakas(kh_cs, m_b, rho_a, rho_b, inv_rho_b, rdotgw, inv_r2e, drho_hydro):
    """Fourtakas et al. (2019): the diffusion acts on the dynamic density only,
    -2 delta h cs ((rho_b - rho_a) - (rho_b^H - rho_a^H)) r.gradW m_b / (rho_b (r^2+eta^2)).
    drho_hydro = rho_b^H - rho_a^H to first order (see scheme.py): no pow per pair."""
    return -kh_cs * ((rho_b - rho_a) - drho_hydro) * rdotgw * m_b * inv_rho_b * inv_r2e


# ---------------------------------------------------------------- momentum terms (factor of grad W)
@nb.njit(cache=True, inline="always")
def pressure_gradient(m_b, p_a, p_b, inv_rho_a, inv_rho_b):
    """dv_a/dt += -m_b (P_a + P_b)/(rho_a rho_b) grad W: returns the factor of grad W."""
    return -m_b * (p_a + p_b) * inv_rho_a * inv_rho_b


@nb.njit(cache=True, inline="always")
def artificial_viscosity(m_b, alpha_h_cs, vdotr, inv_r2e, inv_rho_sum):
    """Monaghan (1992) with cbar = cs (as DualSPHysics): only approaching pairs (v.r < 0);
    Pi = -alpha cs mu / rhobar, mu = h v.r/(r^2+eta^2), rhobar = (rho_a + rho_b)/2;
    returns -m_b Pi (factor of grad W)."""
    if vdotr >= 0.0:
        return 0.0
    mu = vdotr * inv_r2e  # h is folded into alpha_h_cs
    return m_b * alpha_h_cs * mu * 2.0 * inv_rho_sum


@nb.njit(cache=True, inline="always")
def laminar_viscosity(m_b, four_nu, rdotgw, inv_r2e, inv_rho_sum):
    """Lo & Shao (2002): dv_a/dt += m_b 4 nu (r.gradW) v_ab / ((rho_a+rho_b)(r^2+eta^2));
    returns the factor of v_ab."""
    return m_b * four_nu * rdotgw * inv_rho_sum * inv_r2e


@nb.njit(cache=True, inline="always")
def sps_tau(gxx, gyy, gzz, gxy, gxz, gyz, rho, smag, blin):
    """SPS (Smagorinsky) sub-particle stress divided by rho, from the velocity gradient
    (Dalrymple & Rogers 2006, DualSPHysics' ComputeSpsTau). g.. are the symmetric gradient
    components (gxy = du/dy + dv/dx). smag = (Cs dp)^2, blin = 2/3 CI dp^2.
    Returns (txx, tyy, tzz, txy, txz, tyz)."""
    pow1 = gxx * gxx + gyy * gyy + gzz * gzz
    prr = pow1 + pow1 + gxy * gxy + gxz * gxz + gyz * gyz
    visc = smag * math.sqrt(prr)
    div_u = gxx + gyy + gzz
    sumsps = -((2.0 / 3.0) * visc * div_u + blin * prr)
    two_visc = visc + visc
    inv = 1.0 / rho
    return (inv * (two_visc * gxx + sumsps), inv * (two_visc * gyy + sumsps),
            inv * (two_visc * gzz + sumsps), inv * visc * gxy, inv * visc * gxz,
            inv * visc * gyz)
