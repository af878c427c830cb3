"""The periodic wave cell (`[fluid.wave_cell]`): its layout, and the particles of a steady
stream-function wave that fill it at t = 0.

Owns the geometry of the cell and its relaxation zone's per-particle update (written once
for the CPU loop and the CUDA kernel); the wave itself is fluid_node.stream_function's. The cell
spans x in [0, wavelengths * L] (and y in [0, width] in 3-D), periodic on those axes, over a
flat bed whose face lies at z = 0. Fluid particles sit on the dp lattice wherever their
centre lies below the solved surface, with the theory's velocity, and the density that the
equation of state gives the theory's pressure; bed particles take the theory's pressure at
their own position (the solution continued below the bed), so that the bed does not first
sink into the fluid.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from fluid_node.stream_function import cosine_at, series_at
from protocol.schema import CaseError

from .physics import tait_density
from .scheme import FLUID

#: The cell's length (and width) may differ from a whole number of dp by this fraction: the
#: lattice is then stretched (or squeezed) to fit, and each particle, carrying dp^d of
#: volume, sits in a cell that much larger or smaller. A kernel sum is off by as much, well
#: under the lattice's own error at the free surface (each column's top particle is cut
#: within half a dp of the wave's surface)
FIT_TOLERANCE = 1e-3


#: The largest error of the free-surface conditions between the collocation points (scaled
#: by g d) a cell accepts: the flume's wave holds them to 1e-10 with 20 terms; near the
#: highest wave 20 terms leave 1e-2, and the surface wiggles
MAX_RESIDUAL = 1e-4


def solve_wave(section: dict, origin: str = "fluid section"):
    """The StreamFunctionWave of a normalised section's wave_cell (CaseError on failure)."""
    from fluid_node.stream_function import StreamFunctionWave
    c = section["wave_cell"]
    try:
        wave = StreamFunctionWave(c["height"], c["period"], c["depth"], current=c["current"],
                                  terms=c["terms"], height_steps=c["height_steps"],
                                  crest_x=c["crest_x"], g=_g_mag(section))
    except ValueError as e:
        hint = (" (wave_cell.height_steps, wave_cell.terms)" if "converge" in str(e) else "")
        raise CaseError(f"{origin}: fluid.wave_cell: {e}{hint}") from None
    if wave.residual > MAX_RESIDUAL:
        raise CaseError(f"{origin}: fluid.wave_cell.terms: with {c['terms']} Fourier terms "
                        f"the surface conditions hold only to {wave.residual:.1e} g d between "
                        f"the collocation points (at most {MAX_RESIDUAL:g}): give more terms "
                        f"(up to 64), or a lower wave")
    return wave


def _g_mag(section):
    g = math.sqrt(sum(v * v for v in section["gravity"]))
    return g if g > 0 else 9.81


def _fit(length, dp, what, origin):
    """Particles along a periodic axis of this length, and their spacing."""
    n = length / dp
    whole = max(1, round(n))
    if abs(n - whole) > FIT_TOLERANCE * whole:
        lo, hi = max(1, math.floor(n)), math.ceil(n)
        raise CaseError(
            f"{origin}: fluid.dp: the wave cell's {what}, {length:.6g} m, holds {n:.3f} "
            f"particle spacings; it must hold a whole number (to {FIT_TOLERANCE:.1%} of it). "
            f"dp = {length / hi:.7g} or {length / lo:.7g} m would give {hi} or {lo}")
    return whole, length / whole


def layout(section: dict, wave, origin: str = "fluid section") -> dict:
    """Particle counts, spacings and the domain of the cell (internal 3-D coordinates)."""
    c, dim, dp = section["wave_cell"], section["dimensions"], section["dp"]
    h = section["coefh"] * math.sqrt(dim) * dp
    length = c["wavelengths"] * wave.wavelength
    nx, dx = _fit(length, dp, f"length ({c['wavelengths']} x L)",
                  origin)
    if dim == 3:
        ny, dy = _fit(c["width"], dp, "width", origin)
        width = c["width"]
    else:
        ny, dy, width = 1, dp, 0.0
    layers = c["layers"]
    # above the crest by one height and a kernel: nothing leaves a steady wave's cell there
    top = wave.crest + wave.height + 2.0 * h
    dmin = np.array([0.0, 0.0 if dim == 3 else -0.5 * dp, -layers * dp - 2.0 * h])
    dmax = np.array([length, width if dim == 3 else 0.5 * dp, top])
    return {"nx": nx, "dx": dx, "ny": ny, "dy": dy, "length": length, "width": width,
            "layers": layers, "dmin": dmin, "dmax": dmax}


def particles(section: dict, wave, lay: dict):
    """(fluid pos, vel), bed pos: [n, 3] internal coordinates."""
    dim, dp = section["dimensions"], section["dp"]
    xs = (np.arange(lay["nx"]) + 0.5) * lay["dx"]
    ys = (np.arange(lay["ny"]) + 0.5) * lay["dy"] if dim == 3 else np.zeros(1)
    # the surface is one curve along x: the columns are decided per x, then repeated along y
    eta = wave.elevation(xs, 0.0)
    nz = int(math.ceil(eta.max() / dp)) + 1
    X, Z = np.meshgrid(xs, (np.arange(nz) + 0.5) * dp, indexing="ij")
    wet = Z < eta[:, None]
    x2, z2 = X[wet], Z[wet]
    u, w = wave.velocity(x2, z2, 0.0)
    fvel = np.tile(np.stack([u, np.zeros_like(u), w], axis=1), (len(ys), 1))
    XB, ZB = np.meshgrid(xs, -(np.arange(lay["layers"]) + 0.5) * dp, indexing="ij")
    return (_extrude(x2, z2, ys), fvel), _extrude(XB.ravel(), ZB.ravel(), ys)


def theory_density(wave, pos, rho0, b_tait):
    """Density at t = 0 of particles at pos [n, 3] (fluid, bed, blocks, envelopes): the
    equation of state at the theory's pressure there (continued below the bed and into
    solids), clipped at 0, as a free surface holds no suction."""
    p = rho0 * wave.pressure(pos[:, 0], pos[:, 2], 0.0)
    return tait_density(np.clip(p, 0.0, None), rho0, b_tait)


def _extrude(x, z, ys):
    """Points (x, y, z) for the x-z points repeated at every y (y = 0 in 2-D)."""
    out = np.zeros((len(x) * len(ys), 3))
    out[:, 0], out[:, 2] = np.tile(x, len(ys)), np.tile(z, len(ys))
    out[:, 1] = np.repeat(ys, len(x))
    return out


# ---------------------------------------------------------------- the relaxation zone
#: the most Fourier terms the CUDA relaxation kernel holds per thread (its local copies of
#: the series): the most fluid.wave_cell.terms accepts
RELAX_MAX_TERMS = 64


#: StreamFunctionWave.series()'s entries in the order relax and the CUDA kernel take them
SERIES_ARGS = ("e", "b", "den", "kd", "ubar", "k", "crest_x", "celerity", "depth", "sqrt_gd")


@nb.njit(cache=True)
def relax_weight(S, kind, i, x0, half, rate_dt, length):
    """The fraction 1 - exp(-rate dt f) by which fluid particle i moves towards the wave
    (f = cos^2 of its distance from the zone's centre x0 over the half length, periodic
    over the cell's length); 0 outside the zone or for boundary particles."""
    if kind[i] != FLUID:
        return 0.0
    d = (S[i, 0] - x0 + 0.5 * length) % length - 0.5 * length
    if not abs(d) < half:
        return 0.0
    c = math.cos(0.5 * math.pi * d / half)
    return 1.0 - math.exp(-rate_dt * c * c)


@nb.njit(cache=True)
def relax_apply(S, i, w, t, e, b, den, kd, ubar, k, crest_x, celerity, depth, sqrt_gd):
    """Move particle i's velocity by the fraction w towards the wave's at time t (heights
    above the wave's surface take its value at the surface; StreamFunctionWave.series has
    the coefficients)."""
    x = S[i, 0]
    kx = k * (x - crest_x - celerity * t)
    z = min(S[i, 2], depth * cosine_at(kx, e))
    _, u, v = series_at(kx, z / depth, kd, b, den, ubar)
    u = u * sqrt_gd + celerity
    v = v * sqrt_gd
    S[i, 3] += w * (u - S[i, 3])
    S[i, 4] -= w * S[i, 4]
    S[i, 5] += w * (v - S[i, 5])


@nb.njit(cache=True)
def relax(S, kind, n, x0, half, rate_dt, length, t, e, b, den, kd, ubar, k, crest_x,
          celerity, depth, sqrt_gd):
    """The relaxation zone over the particles (relax_weight, then relax_apply)."""
    for i in range(n):
        w = relax_weight(S, kind, i, x0, half, rate_dt, length)
        if w > 0.0:
            relax_apply(S, i, w, t, e, b, den, kd, ubar, k, crest_x, celerity, depth, sqrt_gd)
