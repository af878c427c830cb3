"""Specialised Numba kernels for one feature set: the pair interaction (continuity + momentum,
and particle shifting's sums), cell binning with counting sort, the symplectic
predictor/corrector and Verlet step, probe interpolation, and the corrected (first-order)
interpolation that modified dynamic boundaries and wall pressure sensors use.

`kernels_for(features)` builds them as closures whose captured feature flags (dimension,
viscosity model, density diffusion, periodic axes, serial/parallel) are compile-time constants:
Numba folds the `if VISC == ...` tests and LLVM removes the dead code, so a scene without SPS
or periodicity compiles none of it. Numba's cache keys closures on their captured values,
so every specialisation is cached on disk separately (cache=True).

Layout (one row per particle, always three coordinates; 2-D runs in the x-z plane with y = 0):
  S  [n, 8]  x y z vx vy vz rho p      (one 64-byte cache line per particle)
  S0 [n, 7]  x y z vx vy vz rho at the start of the step (symplectic)
  A  [n, 5]  ax ay az drho/dt viscdt
  soa [9, n] the pair loop's copy of S by field, and 1/rho (in the binning's scratch buffer)
Particles are re-sorted by cell before every interaction, so a cell's particles are
contiguous and a row of cells along x is one contiguous range. The pair loop evaluates each
pair once: a particle takes the forward half of its neighbour cells (13 row ranges in 3-D,
3 in 2-D, see forward_ranges, trimmed to the cells within 2h) and adds the pair's terms to
both particles. Several threads run it race-free by colouring: slabs of cells (bin_sort cuts
them) of two colours, each colour's slabs far enough apart that no two write to one
particle, run one colour after the other (see interact).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numba as nb
import numpy as np

from .physics import (artificial_viscosity, density_rate, diffusion_fourtakas, diffusion_molteni,
                      laminar_viscosity, pressure_gradient, shift_displacement, sps_tau,
                      tait_pressure, wendland_t3, wendland_w)

FLUID = 0   # particle kinds (int8)
BOUND = 1   # fixed dynamic boundary particle (DBC)
BODY = 2    # moving boundary particle (body envelope, paddle): DBC whose position and velocity
            # are set from outside, and on which the fluid force is summed; see solver.py

# indices into the float parameter vector `par`
P_H, P_INV_H, P_FOUR_H2, P_CGRAD, P_ETA2, P_MASS, P_RHO0, P_B, P_ALPHA_H_CS, P_FOUR_NU, \
    P_KH_CS, P_HYD, P_BFAC, P_SMAG, P_BLIN, P_GX, P_GY, P_GZ, P_WALPHA, P_HCONST = range(20)
N_PAR = 20

# Cells are 2h/REACH wide and a particle scans REACH cells each way: with REACH = 2 the scanned
# volume is (5h)^3 instead of (6h)^3 for 2h cells, so 27 % instead of 15 % of the candidates
# are neighbours (the probe of this machine found the distance test dominating).
REACH = 2
# ranges in the forward half of the neighbour cells (each pair once): the own row from the
# particle on, REACH rows beside it, REACH layers of (2 REACH + 1) rows above; on a periodic x
# axis each cell of a row is its own range
NHALF = (2 * REACH + 1) * (REACH + (2 * REACH + 1) * REACH + 1)
# the pair loop's colouring (see interact): at most N_SLABS slabs, each at least SLAB_MIN
# cells wide along its axis. A slab's pairs write REACH cells either side of it along x and
# y (the forward half of the neighbour rows spans the whole row), but only forward along z.
SLAB_MIN = (2 * REACH, 2 * REACH, REACH)
N_SLABS = 64

# LLVM may fuse multiply-adds and use reciprocals in the pair loop; no 'nnan'/'ninf', so
# non-finite values still propagate to the divergence checks; no 'reassoc', because the loop
# is compiled both inside a parallel region and serially, and reassociated sums would then
# differ between the two builds (test_parallel caught it)
FASTMATH = {"contract", "arcp", "nsz"}

# load-balance weights: a boundary particle sums only continuity from fluid neighbours
W_FLUID, W_BOUND = 1.0, 0.35

VISC_ARTIFICIAL, VISC_LAMINAR, VISC_LAMINAR_SPS = 0, 1, 2
DDT_NONE, DDT_MOLTENI, DDT_FOURTAKAS = 0, 1, 2


@dataclass(frozen=True)
class Features:
    """What a scene uses; each distinct value compiles (once, then cached) its own kernels."""
    dim: int
    visc: int
    ddt: int
    periodic: tuple  # three bools (x, y, z) in internal axes
    parallel: bool
    bodies: bool = False  # moving boundary particles present: their fluid force is summed
    body_dynamic: bool = False  # body forces from the pressure less the still-water one
    shift: bool = False  # particle shifting: the pair loop sums grad C and div r

    def describe(self) -> str:
        v = ("artificial", "laminar", "laminar_sps")[self.visc]
        d = ("none", "molteni", "fourtakas")[self.ddt]
        p = "".join(a for a, f in zip("xyz", self.periodic) if f) or "none"
        return (f"{self.dim}D visc={v} ddt={d} periodic={p} "
                f"{'parallel' if self.parallel else 'serial'}{' bodies' if self.bodies else ''}"
                f"{' shifting' if self.shift else ''}")


@dataclass
class Kernels:
    interact: object
    bin_sort: object
    predictor: object
    corrector: object
    sps_update: object


@lru_cache(maxsize=None)
def kernels_for(f: Features) -> Kernels:
    return Kernels(_make_interaction(f.dim, f.visc, f.ddt, *f.periodic, f.parallel, f.bodies,
                                     f.body_dynamic, f.shift),
                   _make_bin_sort(*f.periodic), predictor, corrector, sps_update)


# ---------------------------------------------------------------- neighbour ranges
@nb.njit(cache=True, inline="always", error_model="numpy")
def forward_ranges(a, cx, cy, cz, xa, ya, za, cstart, ng, lg, dmin, csize, four_h2, rs, re, sxa,
                   sya, sza, px, py, pz, two_d):
    """The forward half of a's neighbour cells as index ranges (with the periodic image
    shift of each): rows above (dz > 0), rows beside in the same layer (dy > 0) and, in
    a's own row, the particles after a (cells are sorted along x, so a row is one range).
    Rows wholly beyond 2h of a are left out, and each row is cut to the cells within 2h
    along x, so fewer far candidates are tested (px, py, pz: periodic axes; two_d: no y). The cut relies on a lying in the cell
    it was binned into (cx, cy, cz): nothing may move particles between bin_sort and the
    pair loop. Returns the number of ranges."""
    nx = ng[0]
    ny = ng[1]
    nz = ng[2]
    csx = csize[0]
    csy = csize[1]
    csz = csize[2]
    # a's place in its cell (clamped: a particle on the domain's far face may sit just
    # past its cell, and a gap must never be over-estimated)
    lxa = min(max(xa - dmin[0] - cx * csx, 0.0), csx)
    lya = min(max(ya - dmin[1] - cy * csy, 0.0), csy)
    lza = min(max(za - dmin[2] - cz * csz, 0.0), csz)
    # gaps are shortened by a hair so that rounding never drops a neighbour
    hair = 1e-9 * csx
    nr = 0
    for dz in range(0, REACH + 1):
        iz = cz + dz
        shz = 0.0
        if pz:
            if iz >= nz:
                iz -= nz
                shz = -lg[2]
        elif iz >= nz:
            continue
        ez = max(dz * csz - lza - hair, 0.0) if dz > 0 else 0.0
        for dy in range(-REACH, REACH + 1):
            if two_d and dy != 0:
                continue
            if dz == 0 and dy < 0:
                continue
            own = dz == 0 and dy == 0
            iy = cy + dy
            shy = 0.0
            if py:
                if iy < 0:
                    iy += ny
                    shy = lg[1]
                elif iy >= ny:
                    iy -= ny
                    shy = -lg[1]
            elif iy < 0 or iy >= ny:
                continue
            if dy > 0:
                ey = max(dy * csy - lya - hair, 0.0)
            elif dy < 0:
                ey = max(lya + (-dy - 1) * csy - hair, 0.0)
            else:
                ey = 0.0
            rem = four_h2 - ey * ey - ez * ez
            if rem <= 0.0:
                continue        # the whole row lies beyond 2h
            rx = math.sqrt(rem) + hair
            lo = int(math.floor((lxa - rx) / csx))
            hi = int(math.floor((lxa + rx) / csx))
            lo = max(lo, -REACH)
            hi = min(hi, REACH)
            if own:
                lo = 0
            row = (iz * ny + iy) * nx
            if px:
                for dx in range(lo, hi + 1):
                    ix = cx + dx
                    shx = 0.0
                    if ix < 0:
                        ix += nx
                        shx = lg[0]
                    elif ix >= nx:
                        ix -= nx
                        shx = -lg[0]
                    rs[nr] = a + 1 if own and dx == 0 else cstart[row + ix]
                    re[nr] = cstart[row + ix + 1]
                    sxa[nr] = shx
                    sya[nr] = shy
                    sza[nr] = shz
                    nr += 1
            else:
                xs = max(cx + lo, 0)
                xe = min(cx + hi, nx - 1)
                if xe < xs:
                    continue
                rs[nr] = a + 1 if own else cstart[row + xs]
                re[nr] = cstart[row + xe + 1]
                sya[nr] = shy
                sza[nr] = shz
                nr += 1
    return nr


# ---------------------------------------------------------------- pair interaction
def _make_interaction(dim, visc, ddt, px, py, pz, parallel, bodies=False, body_dynamic=False,
                      shift=False):
    TWO_D = dim == 2
    # particle shifting's sums (grad C and div r, into sh) for fluid particles, from all
    # their neighbours: walls count, so a particle beside a wall is not shifted into it
    SHIFT = bool(shift)
    # A dummy envelope is much thicker than the blade it stands for: the still water's
    # pressure on its end faces and its excess volume would load the blade with forces the
    # real blade does not feel. With BODY_DYNAMIC the body's pair forces use the pressure
    # less the still-water hydrostatic pressure rho0 g.(x - x_surface) (the blade's own
    # buoyancy then belongs in the structure's gravity).
    BODY_DYNAMIC = bool(body_dynamic)
    # Body particles also sum the pair force from their fluid neighbours (the same symmetric
    # pressure and viscous terms the fluid particle gets, with the opposite sign), so the
    # force on a body is minus the force the body exerts on the fluid, pair by pair.
    BODIES = bool(bodies)
    VISC = visc
    DDT = ddt
    SPS = visc == VISC_LAMINAR_SPS
    PX, PY, PZ = bool(px), bool(py), bool(pz)
    # Numba's cache keys a closure on its code and captured values, not on the jit options:
    # the body must capture PARALLEL, or the serial and parallel builds share one cache entry
    PARALLEL = bool(parallel)


    # error_model="numpy": a division is not checked for zero (there is none to raise: every
    # divisor is a density or a sum of squares plus eta^2), so the pair loop has no exit path.
    # One kernel holds the whole pair loop: a jitted closure that called another would not
    # load from Numba's cache (a dispatcher in a closure's cells pickles differently in
    # every process), and every process would compile it again.
    @nb.njit(cache=True, parallel=parallel, nogil=True, fastmath=FASTMATH, error_model="numpy")
    def interact(n, threads, S, kind, cstart, ng, lg, dmin, csize, par, slabs, slab_work, A, tau,
                 gv, soa, sh):
        _parallel_build = PARALLEL  # noqa: F841 (see above)
        # The pair loop reads its neighbours from structure-of-arrays copies (one contiguous
        # array per field, in soa, the binning's scratch buffer, so no memory is added) with
        # 1/rho beside them, so a pair divides once (docs/fluid.md, Performance).
        gx = par[P_GX]
        gy = par[P_GY]
        gz = par[P_GZ]
        # The copy and the final scaling are serial loops: each costs under 1 % of the pair
        # loop, and a parallel region costs a small scene more than that (docs/fluid.md)
        for i in range(n):
            for j in range(8):
                soa[j, i] = S[i, j]
            soa[8, i] = 1.0 / S[i, 6]
            for j in range(5):
                A[i, j] = 0.0
            if SPS:
                for j in range(6):
                    gv[i, j] = 0.0
            if SHIFT:
                for j in range(4):
                    sh[i, j] = 0.0
        X = soa[0]
        Y = soa[1]
        Z = soa[2]
        VX = soa[3]
        VY = soa[4]
        VZ = soa[5]
        RHO = soa[6]
        PR = soa[7]
        IRHO = soa[8]   # 1/rho: a division per particle instead of one per pair
        nx = ng[0]
        ny = ng[1]
        nz = ng[2]
        inv_h = par[P_INV_H]
        four_h2 = par[P_FOUR_H2]
        eta2 = par[P_ETA2]
        ah2 = 2.0 * par[P_ALPHA_H_CS]
        four_nu = par[P_FOUR_NU]
        khcs = par[P_KH_CS]
        hyd = par[P_HYD]
        bfac = par[P_BFAC]
        # Fourtakas' hydrostatic density difference rho_b^H - rho_a^H = -(rho0/cs^2) g.r_ab
        ghyd_x = -hyd * gx
        ghyd_y = -hyd * gy
        ghyd_z = -hyd * gz
        rho0 = par[P_RHO0]
        hconst = par[P_HCONST]
        # Each pair once, its terms added to both particles. Race-free on several threads by
        # colouring: slabs of cells (see bin_sort) wide enough that a slab's pairs, which
        # reach REACH cells beyond it, never touch the next slab but one; the even slabs run
        # first, then the odd ones, each colour split among the threads in runs of equal
        # estimated work. Within a colour no two slabs write to one particle, so the order
        # of a particle's terms, and the result, do not depend on the thread count.
        nslab = slabs[1]
        ncolour = 2 if nslab > 1 else 1
        nt = threads if PARALLEL else 1
        runs = np.empty(nt + 1, np.int64)
        for colour in range(ncolour):
            ncol = (nslab - colour + ncolour - 1) // ncolour   # slabs colour, colour + 2, ...
            total = 0.0
            for ks in range(ncol):
                total += slab_work[ncolour * ks + colour]
            # each run ends at the slab boundary nearest its share of the work
            runs[0] = 0
            sacc = 0.0
            tt = 1
            for ks in range(ncol):
                sw = slab_work[ncolour * ks + colour]
                while tt < nt and sacc + sw >= total * tt / nt:
                    target = total * tt / nt
                    runs[tt] = ks + 1 if sacc + sw - target < target - sacc else ks
                    if runs[tt] < runs[tt - 1]:
                        runs[tt] = runs[tt - 1]
                    tt += 1
                sacc += sw
            while tt <= nt:
                runs[tt] = ncol
                tt += 1
            for th in nb.prange(nt):
                rs = np.empty(NHALF, np.int64)
                re = np.empty(NHALF, np.int64)
                sxa = np.zeros(NHALF)
                sya = np.zeros(NHALF)
                sza = np.zeros(NHALF)
                for ks in range(runs[th], runs[th + 1]):
                    s = ncolour * ks + colour
                    axis = slabs[0]
                    x0, x1, y0, y1, z0, z1 = 0, nx, 0, ny, 0, nz
                    if axis == 0:
                        x0, x1 = slabs[2 + s], slabs[3 + s]
                    elif axis == 1:
                        y0, y1 = slabs[2 + s], slabs[3 + s]
                    else:
                        z0, z1 = slabs[2 + s], slabs[3 + s]
                    for cz in range(z0, z1):
                        for cy in range(y0, y1):
                            crow = (cz * ny + cy) * nx
                            for cx in range(x0, x1):
                                for a in range(cstart[crow + cx], cstart[crow + cx + 1]):
                                    ka = kind[a]
                                    fluid_a = ka == FLUID
                                    nr = forward_ranges(a, cx, cy, cz, X[a], Y[a], Z[a], cstart, ng, lg,
                                                        dmin, csize, four_h2, rs, re, sxa, sya, sza, PX, PY, PZ,
                                            TWO_D)
                                    xa = X[a]
                                    ya = Y[a]
                                    za = Z[a]
                                    vxa = VX[a]
                                    vya = VY[a]
                                    vza = VZ[a]
                                    rhoa = RHO[a]
                                    inv_rhoa = IRHO[a]
                                    pa = PR[a]
                                    body_a = BODIES and ka == BODY
                                    pa_dyn = pa
                                    if BODY_DYNAMIC:
                                        ph = rho0 * (gx * xa + gy * ya + gz * za) - hconst
                                        pa_dyn = pa - (ph if ph > 0.0 else 0.0)
                                    dra = 0.0
                                    vdta = 0.0
                                    axa = 0.0
                                    aya = 0.0
                                    aza = 0.0
                                    if SPS:
                                        t0 = tau[a, 0]
                                        t1 = tau[a, 1]
                                        t2 = tau[a, 2]
                                        t3_ = tau[a, 3]
                                        t4 = tau[a, 4]
                                        t5 = tau[a, 5]
                                        gxx = 0.0
                                        gyy = 0.0
                                        gzz = 0.0
                                        gxy = 0.0
                                        gxz = 0.0
                                        gyz = 0.0
                                    if SHIFT:
                                        scx = 0.0
                                        scy = 0.0
                                        scz = 0.0
                                        sdiv = 0.0
                                    for r in range(nr):
                                        b0 = rs[r]
                                        b1 = re[r]
                                        # the image of a that the range's particles see
                                        xi = xa + sxa[r] if PX else xa
                                        yi = ya + sya[r] if PY else ya
                                        zi = za + sza[r] if PZ else za
                                        # views of the range: the inner loop's index runs from 0, so no
                                        # access needs the negative-index fix-up
                                        xb = X[b0:b1]
                                        yb = Y[b0:b1]
                                        zb = Z[b0:b1]
                                        vxb = VX[b0:b1]
                                        vyb = VY[b0:b1]
                                        vzb = VZ[b0:b1]
                                        rhobs = RHO[b0:b1]
                                        pbs = PR[b0:b1]
                                        irhobs = IRHO[b0:b1]
                                        kb_ = kind[b0:b1]
                                        Ab = A[b0:b1]
                                        if SPS:
                                            taub = tau[b0:b1]
                                            gvb = gv[b0:b1]
                                        if SHIFT:
                                            shb = sh[b0:b1]
                                        for k in range(b1 - b0):
                                            kb = kb_[k]
                                            fluid_b = kb == FLUID
                                            if not (fluid_a or fluid_b):
                                                continue   # walls and bodies do not interact
                                            ddx = xi - xb[k]
                                            ddy = yi - yb[k]
                                            ddz = zi - zb[k]
                                            r2 = ddx * ddx + ddy * ddy + ddz * ddz
                                            if r2 >= four_h2:
                                                continue
                                            # gradW = grad_a W_ab / c_grad; every term below leaves out
                                            # the factor m c_grad, applied per particle after the loop
                                            t3 = wendland_t3(math.sqrt(r2) * inv_h)
                                            grx = t3 * ddx
                                            gry = t3 * ddy
                                            grz = t3 * ddz
                                            rdotgw = t3 * r2
                                            dvx = vxa - vxb[k]
                                            dvy = vya - vyb[k]
                                            dvz = vza - vzb[k]
                                            rhob = rhobs[k]
                                            pb = pbs[k]
                                            inv_rhob = irhobs[k]
                                            # 1/(r^2+eta^2) and 1/(rho_a+rho_b) from one division
                                            r2e = r2 + eta2
                                            rho_sum = rhoa + rhob
                                            d_inv = 1.0 / (r2e * rho_sum)
                                            inv_r2e = d_inv * rho_sum
                                            inv_rho_sum = d_inv * r2e
                                            vdotr = dvx * ddx + dvy * ddy + dvz * ddz
                                            vdotgw = dvx * grx + dvy * gry + dvz * grz
                                            both = fluid_a and fluid_b
                                            # continuity and diffusion, each side with its own densities
                                            # (the diffusion is antisymmetric and between fluid only)
                                            dd = 0.0
                                            if DDT == DDT_MOLTENI:
                                                if both:
                                                    dd = diffusion_molteni(khcs, rhoa, rhob, rdotgw, inv_r2e)
                                            elif DDT == DDT_FOURTAKAS:
                                                if both:
                                                    dd = diffusion_fourtakas(khcs, rhoa, rhob, rdotgw, inv_r2e,
                                                                             ghyd_x * ddx + ghyd_y * ddy
                                                                             + ghyd_z * ddz)
                                            drho_a = density_rate(rhoa, vdotgw, dd, inv_rhob)
                                            drho_b = density_rate(rhob, vdotgw, -dd, inv_rhoa)
                                            # momentum: the pair force on a; b gets its opposite
                                            vf = 1.0 if both else bfac
                                            pv = 0.0
                                            if VISC == VISC_ARTIFICIAL:
                                                pv = vf * artificial_viscosity(ah2, vdotr, inv_r2e,
                                                                               inv_rho_sum)
                                            pf = pressure_gradient(pa, pb, inv_rhoa, inv_rhob) + pv
                                            fx = pf * grx
                                            fy = pf * gry
                                            fz = pf * grz
                                            lvx = 0.0
                                            lvy = 0.0
                                            lvz = 0.0
                                            if VISC != VISC_ARTIFICIAL:
                                                lv = vf * laminar_viscosity(four_nu, rdotgw, inv_r2e,
                                                                            inv_rho_sum)
                                                lvx = lv * dvx
                                                lvy = lv * dvy
                                                lvz = lv * dvz
                                                fx += lvx
                                                fy += lvy
                                                fz += lvz
                                            if SPS:
                                                if both:   # sub-particle stress and velocity gradient
                                                    sxx = t0 + taub[k, 0]
                                                    syy = t1 + taub[k, 1]
                                                    szz = t2 + taub[k, 2]
                                                    sxy = t3_ + taub[k, 3]
                                                    sxz = t4 + taub[k, 4]
                                                    syz = t5 + taub[k, 5]
                                                    fx += sxx * grx + sxy * gry + sxz * grz
                                                    fy += sxy * grx + syy * gry + syz * grz
                                                    fz += sxz * grx + syz * gry + szz * grz
                                                    # -(v_ab (x) gradW), symmetrised; each side times the
                                                    # other's 1/rho
                                                    qxx = -dvx * grx
                                                    qyy = -dvy * gry
                                                    qzz = -dvz * grz
                                                    qxy = -(dvx * gry + dvy * grx)
                                                    qxz = -(dvx * grz + dvz * grx)
                                                    qyz = -(dvy * grz + dvz * gry)
                                                    gxx += qxx * inv_rhob
                                                    gyy += qyy * inv_rhob
                                                    gzz += qzz * inv_rhob
                                                    gxy += qxy * inv_rhob
                                                    gxz += qxz * inv_rhob
                                                    gyz += qyz * inv_rhob
                                                    gvb[k, 0] += qxx * inv_rhoa
                                                    gvb[k, 1] += qyy * inv_rhoa
                                                    gvb[k, 2] += qzz * inv_rhoa
                                                    gvb[k, 3] += qxy * inv_rhoa
                                                    gvb[k, 4] += qxz * inv_rhoa
                                                    gvb[k, 5] += qyz * inv_rhoa
                                            w = abs(vdotr) * inv_r2e
                                            body_b = BODIES and kb == BODY
                                            bx = fx
                                            by = fy
                                            bz = fz
                                            if BODY_DYNAMIC:
                                                if body_a or body_b:
                                                    # the body's side: the pressures less the still water's
                                                    ph = rho0 * (gx * xb[k] + gy * yb[k] + gz * zb[k]) \
                                                        - hconst
                                                    pb_dyn = pb - (ph if ph > 0.0 else 0.0)
                                                    pfd = pressure_gradient(pa_dyn, pb_dyn, inv_rhoa,
                                                                            inv_rhob) + pv
                                                    bx = pfd * grx + lvx
                                                    by = pfd * gry + lvy
                                                    bz = pfd * grz + lvz
                                            if SHIFT:
                                                # sum V_b gradW and sum V_b r.gradW, each side
                                                # with the other's volume m/rho (m c_grad later)
                                                if fluid_a:
                                                    scx += inv_rhob * grx
                                                    scy += inv_rhob * gry
                                                    scz += inv_rhob * grz
                                                    sdiv += inv_rhob * rdotgw
                                                if fluid_b:
                                                    shb[k, 0] -= inv_rhoa * grx
                                                    shb[k, 1] -= inv_rhoa * gry
                                                    shb[k, 2] -= inv_rhoa * grz
                                                    shb[k, 3] += inv_rhoa * rdotgw
                                            dra += drho_a
                                            if w > vdta:
                                                vdta = w
                                            if fluid_a:
                                                axa += fx
                                                aya += fy
                                                aza += fz
                                            elif body_a:
                                                axa += bx
                                                aya += by
                                                aza += bz
                                            Ab[k, 3] += drho_b
                                            if w > Ab[k, 4]:
                                                Ab[k, 4] = w
                                            if fluid_b:
                                                Ab[k, 0] -= fx
                                                Ab[k, 1] -= fy
                                                Ab[k, 2] -= fz
                                            elif body_b:
                                                Ab[k, 0] -= bx
                                                Ab[k, 1] -= by
                                                Ab[k, 2] -= bz
                                    A[a, 0] += axa
                                    A[a, 1] += aya
                                    A[a, 2] += aza
                                    A[a, 3] += dra
                                    if vdta > A[a, 4]:
                                        A[a, 4] = vdta
                                    if SHIFT:
                                        if fluid_a:
                                            sh[a, 0] += scx
                                            sh[a, 1] += scy
                                            sh[a, 2] += scz
                                            sh[a, 3] += sdiv
                                    if SPS:
                                        if fluid_a:
                                            gv[a, 0] += gxx
                                            gv[a, 1] += gyy
                                            gv[a, 2] += gzz
                                            gv[a, 3] += gxy
                                            gv[a, 4] += gxz
                                            gv[a, 5] += gyz
        # the factor m c_grad the pair terms left out (physics.py), and gravity
        k_pair = par[P_MASS] * par[P_CGRAD]
        for i in range(n):
            for j in range(4):
                A[i, j] *= k_pair
            if kind[i] == FLUID:
                A[i, 0] += gx
                A[i, 1] += gy
                A[i, 2] += gz
            if SPS:
                for j in range(6):
                    gv[i, j] *= k_pair
            if SHIFT:
                # grad C = sum V_b grad_a W_ab; div r = -sum V_b r_ab . grad_a W_ab
                for j in range(3):
                    sh[i, j] *= k_pair
                sh[i, 3] *= -k_pair

    interact.pair_loop = interact   # for the benchmark's look at the compiled code
    return interact


@nb.njit(cache=True)
def sps_update(tau, gv, S, kind, n, smag, blin):
    """SPS stress (per rho) from the velocity gradient of the last interaction; used by the next
    one (one evaluation of lag, as DualSPHysics does, so SPS costs no extra neighbour pass)."""
    for i in range(n):
        sps_row(tau, gv, S, kind, i, smag, blin)


@nb.njit(cache=True, inline="always")
def sps_row(tau, gv, S, kind, i, smag, blin):
    """One particle's SPS stress (zero off the fluid); the CUDA kernel calls it too."""
    if kind[i] == FLUID:
        t = sps_tau(gv[i, 0], gv[i, 1], gv[i, 2], gv[i, 3], gv[i, 4], gv[i, 5], S[i, 6],
                    smag, blin)
        for k in range(6):
            tau[i, k] = t[k]
    else:
        for k in range(6):
            tau[i, k] = 0.0


# ---------------------------------------------------------------- cell list (counting sort)
def _make_bin_sort(px, py, pz):
    PX, PY, PZ = bool(px), bool(py), bool(pz)

    @nb.njit(cache=True, nogil=True)
    def bin_sort(n, S, S0, with_s0, kind, ids, tau, with_tau, cell, perm, counts, cstart,
                 cellid, scratch, iscratch, dmin, dmax, icell, ng, lg, par, slabs, slab_work):
        """Wrap periodic axes, bin by cell, drop particles outside the domain (sorted to the
        end, counted), reorder every per-particle array by cell, refresh pressure (EOS),
        and cut the cells into the pair loop's colouring slabs (slabs, slab_work).
        Returns (n_kept, fluid_removed, boundary_removed, non_finite)."""
        nx = ng[0]
        ny = ng[1]
        nz = ng[2]
        ncells = nx * ny * nz
        for c in range(ncells + 1):
            counts[c] = 0
        nonfinite = 0
        for i in range(n):
            x = S[i, 0]
            y = S[i, 1]
            z = S[i, 2]
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                cell[i] = ncells
                counts[ncells] += 1
                nonfinite += 1
                continue
            if PX:
                x = dmin[0] + (x - dmin[0]) % lg[0]
                S[i, 0] = x
            if PY:
                y = dmin[1] + (y - dmin[1]) % lg[1]
                S[i, 1] = y
            if PZ:
                z = dmin[2] + (z - dmin[2]) % lg[2]
                S[i, 2] = z
            if (x < dmin[0] or x > dmax[0] or y < dmin[1] or y > dmax[1]
                    or z < dmin[2] or z > dmax[2]):
                cell[i] = ncells
                counts[ncells] += 1
                continue
            ix = min(int((x - dmin[0]) * icell[0]), nx - 1)
            iy = min(int((y - dmin[1]) * icell[1]), ny - 1)
            iz = min(int((z - dmin[2]) * icell[2]), nz - 1)
            c = ix + nx * (iy + ny * iz)
            cell[i] = c
            counts[c] += 1
        cstart[0] = 0
        for c in range(ncells + 1):
            cstart[c + 1] = cstart[c] + counts[c]
            counts[c] = cstart[c]
        for i in range(n):
            c = cell[i]
            perm[counts[c]] = i
            counts[c] += 1
        kept = cstart[ncells]
        fl_rm = 0
        bd_rm = 0
        for k in range(kept, n):
            if kind[perm[k]] == FLUID:
                fl_rm += 1
            else:
                bd_rm += 1
        # reorder (through one scratch buffer, array by array)
        for k in range(kept):
            p = perm[k]
            for j in range(8):
                scratch[k, j] = S[p, j]
        rho0 = par[P_RHO0]
        b_tait = par[P_B]
        for k in range(kept):
            for j in range(7):
                S[k, j] = scratch[k, j]
            S[k, 7] = tait_pressure(scratch[k, 6], rho0, b_tait)
        if with_s0:
            for k in range(kept):
                p = perm[k]
                for j in range(7):
                    scratch[k, j] = S0[p, j]
            for k in range(kept):
                for j in range(7):
                    S0[k, j] = scratch[k, j]
        if with_tau:
            for k in range(kept):
                p = perm[k]
                for j in range(6):
                    scratch[k, j] = tau[p, j]
            for k in range(kept):
                for j in range(6):
                    tau[k, j] = scratch[k, j]
        for k in range(kept):
            iscratch[k] = ids[perm[k]]
        for k in range(kept):
            ids[k] = iscratch[k]
        for k in range(kept):
            iscratch[k] = kind[perm[k]]
        for k in range(kept):
            kind[k] = iscratch[k]
            cellid[k] = cell[perm[k]]
        # the slabs of the pair loop's colouring (see interact): cells cut along the axis on
        # which the fluid spans the most slabs, at least SLAB_MIN[axis] cells wide, where the
        # estimated work reaches an equal share; an even number, a multiple of 4 where there
        # are 4 or more. They depend on the particles alone, not on
        # the thread count. slabs = [axis, count, cut_0 = 0, ..., cut_count = n_axis].
        colw = np.zeros(nx + ny + nz)          # work per x column, y column, z layer
        colf = np.zeros(nx + ny + nz, np.int64)     # fluid particles in each
        for k in range(kept):
            c = cellid[k]
            fluid = kind[k] == FLUID
            w = W_FLUID if fluid else W_BOUND
            colw[c % nx] += w
            colw[nx + (c // nx) % ny] += w
            colw[nx + ny + c // (nx * ny)] += w
            if fluid:
                colf[c % nx] += 1
                colf[nx + (c // nx) % ny] += 1
                colf[nx + ny + c // (nx * ny)] += 1
        axis = 0
        best = -1
        off = 0
        for ax in range(3):
            na = ng[ax]
            spanned = 0                         # cells along the axis that hold fluid
            for i in range(na):
                if colf[off + i] > 0:
                    spanned += 1
            count = min(spanned // SLAB_MIN[ax], slab_work.shape[0], na // SLAB_MIN[ax])
            # a multiple of 4, so that two threads get an even share of either colour
            count -= count % 4 if count >= 4 else count % 2
            if count > best:
                best, axis = count, ax
            off += na
        nslab = best
        na = ng[axis]
        off = 0 if axis == 0 else (nx if axis == 1 else nx + ny)
        wmin = SLAB_MIN[axis]
        slabs[0] = axis
        if nslab < 2:
            nslab = 1
        slabs[1] = nslab
        slabs[2] = 0
        slabs[2 + nslab] = na
        total = 0.0
        for i in range(na):
            total += colw[off + i]
        acc = 0.0
        i = 0
        for t in range(1, nslab):
            while i < na and acc < total * t / nslab:
                acc += colw[off + i]
                i += 1
            lo = slabs[1 + t] + wmin
            hi = na - (nslab - t) * wmin
            slabs[2 + t] = min(max(i, lo), hi)
        for t in range(nslab):
            w = 0.0
            for i in range(slabs[2 + t], slabs[3 + t]):
                w += colw[off + i]
            slab_work[t] = w
        return kept, fl_rm, bd_rm, nonfinite

    return bin_sort


# ---------------------------------------------------------------- per-particle updates
# One particle's update, written once for both targets: the CPU kernels below loop over the
# particles and the CUDA kernels (cuda.py) run one particle per thread, compiling these
# functions from their Python source. Row codes of the step functions, for the reductions:
ROW_FLUID, ROW_BAD, ROW_BOUND = 0, 1, 2   # finite fluid, any non-finite, finite boundary


@nb.njit(cache=True, inline="always")
def row_code(fluid, rho, v2, xsum):
    """A particle's row code after its update (scalars, so the CUDA rows call it too)."""
    if not (math.isfinite(v2) and math.isfinite(rho) and math.isfinite(xsum)):
        return ROW_BAD
    return ROW_FLUID if fluid else ROW_BOUND


@nb.njit(cache=True, inline="always")
def dbc_density(rho, rho0):
    """DBC: a boundary particle's density may not fall below rho0 (it would attract fluid)."""
    return rho if rho > rho0 else rho0


@nb.njit(cache=True, inline="always")
def predict_row(S, S0, A, kind, i, dt, rho0):
    """Half step with the forces at t^n: r, v, rho to t^{n+1/2}; keeps t^n in S0."""
    h = 0.5 * dt
    for k in range(7):
        S0[i, k] = S[i, k]
    rho = S[i, 6] + h * A[i, 3]
    if kind[i] == FLUID:
        for k in range(3):
            S[i, k] += h * S[i, 3 + k]
            S[i, 3 + k] += h * A[i, k]
        S[i, 6] = rho
    else:
        S[i, 6] = dbc_density(rho, rho0)
        if kind[i] == BODY:   # prescribed velocity, held over the step
            for k in range(3):
                S[i, k] += h * S[i, 3 + k]


@nb.njit(cache=True, inline="always")
def correct_row(S, S0, A, kind, i, dt, rho0):
    """Full step with the forces at t^{n+1/2} (DualSPHysics' symplectic corrector).
    Returns (row code, fluid density, fluid speed^2)."""
    eps = -(A[i, 3] / S[i, 6]) * dt
    rho = S0[i, 6] * (2.0 - eps) / (2.0 + eps)
    if kind[i] == FLUID:
        v2 = 0.0
        for k in range(3):
            v1 = S0[i, 3 + k] + dt * A[i, k]
            S[i, k] = S0[i, k] + 0.5 * dt * (S0[i, 3 + k] + v1)
            S[i, 3 + k] = v1
            v2 += v1 * v1
        S[i, 6] = rho
        return row_code(True, rho, v2, S[i, 0] + S[i, 1] + S[i, 2]), rho, v2
    S[i, 6] = dbc_density(rho, rho0)
    if kind[i] == BODY:
        for k in range(3):
            S[i, k] = S0[i, k] + dt * S0[i, 3 + k]
    return row_code(False, rho, 0.0, 0.0), rho, 0.0


@nb.njit(cache=True, inline="always")
def verlet_row(S, S0, A, kind, i, dt, rho0, corrective):
    """One particle's Verlet step (see verlet). Returns (row code, density, speed^2)."""
    half_dt2 = 0.5 * dt * dt
    rho_n = S[i, 6]
    if corrective:
        rho = rho_n + dt * A[i, 3]
    else:
        rho = S0[i, 6] + 2.0 * dt * A[i, 3]
    S0[i, 6] = rho_n
    if kind[i] == FLUID:
        v2 = 0.0
        for k in range(3):
            v_n = S[i, 3 + k]
            if corrective:
                v1 = v_n + dt * A[i, k]
            else:
                v1 = S0[i, 3 + k] + 2.0 * dt * A[i, k]
            S0[i, 3 + k] = v_n
            S[i, k] += dt * v_n + half_dt2 * A[i, k]
            S[i, 3 + k] = v1
            v2 += v1 * v1
        S[i, 6] = rho
        return row_code(True, rho, v2, S[i, 0] + S[i, 1] + S[i, 2]), rho, v2
    S[i, 6] = dbc_density(rho, rho0)
    for k in range(3):
        S0[i, 3 + k] = S[i, 3 + k]
    if kind[i] == BODY:   # prescribed velocity, held over the step
        for k in range(3):
            S[i, k] += dt * S[i, 3 + k]
    return row_code(False, rho, 0.0, 0.0), rho, 0.0


@nb.njit(cache=True, inline="always")
def damp_row(S, i, dt, zones):
    """DualSPHysics-style velocity damping of one fluid particle (see apply_damping)."""
    for z in range(zones.shape[0]):
        ax = int(zones[z, 0])
        x0 = zones[z, 1]
        f = (S[i, ax] - x0) * (1.0 / (zones[z, 2] - x0))
        if f <= 0.0:
            continue
        if f > 1.0:
            f = 1.0
        r = 1.0 - (dt * zones[z, 3]) * f * f
        if r < 0.0:
            r = 0.0
        S[i, 3] *= r
        S[i, 4] *= r
        S[i, 5] *= r


@nb.njit(cache=True, inline="always")
def place_body_row(S, ids, k, id0, pos, vel):
    """Body particle k to row ids[k] - id0 of pos / vel."""
    j = ids[k] - id0
    for c in range(3):
        S[k, c] = pos[j, c]
        S[k, 3 + c] = vel[j, c]


@nb.njit(cache=True, inline="always")
def body_force_row(A, ids, k, id0, m, out):
    """out[ids[k] - id0] = m a of body particle k (gravity excluded)."""
    j = ids[k] - id0
    for c in range(3):
        out[j, c] = m * A[k, c]


@nb.njit(cache=True, inline="always")
def fold_row(code, rho, v2, rmin, rmax, v2max, bad):
    """A row's result into the step's reductions (fluid density range, largest fluid
    speed^2, non-finite count); the CUDA kernels fold with atomics instead."""
    if code == ROW_BAD:
        return rmin, rmax, v2max, bad + 1
    if code == ROW_FLUID:
        return min(rmin, rho), max(rmax, rho), max(v2max, v2), bad
    return rmin, rmax, v2max, bad


# ---------------------------------------------------------------- symplectic integration
@nb.njit(cache=True, nogil=True)
def predictor(S, S0, A, kind, n, dt, rho0):
    """Half step with the forces at t^n: r, v, rho to t^{n+1/2}; keeps t^n in S0."""
    for i in range(n):
        predict_row(S, S0, A, kind, i, dt, rho0)


@nb.njit(cache=True, nogil=True)
def corrector(S, S0, A, kind, n, dt, rho0):
    """Full step with the forces at t^{n+1/2} (DualSPHysics' symplectic corrector).
    Returns (fluid rho min, fluid rho max, max fluid speed^2, count of non-finite values)."""
    rmin = np.inf
    rmax = -np.inf
    v2max = 0.0
    bad = 0
    for i in range(n):
        code, rho, v2 = correct_row(S, S0, A, kind, i, dt, rho0)
        rmin, rmax, v2max, bad = fold_row(code, rho, v2, rmin, rmax, v2max, bad)
    return rmin, rmax, v2max, bad


# ---------------------------------------------------------------- Verlet integration
@nb.njit(cache=True, nogil=True)
def verlet(S, S0, A, kind, n, dt, rho0, corrective):
    """One Verlet step with the forces at t^n (DualSPHysics' Verlet scheme, one force
    evaluation per step against the symplectic scheme's two). On entry S holds t^n and S0
    the velocity and density at t^{n-1}; on return S holds t^{n+1} and S0 t^n.
      r^{n+1} = r^n + dt v^n + dt^2/2 a^n
      v^{n+1} = v^{n-1} + 2 dt a^n,   rho^{n+1} = rho^{n-1} + 2 dt drho^n
    and on a corrective step (the first, after a restore, and every verlet_steps, which keeps
    the two interleaved solutions of the leapfrog from drifting apart):
      v^{n+1} = v^n + dt a^n,         rho^{n+1} = rho^n + dt drho^n.
    Returns (fluid rho min, fluid rho max, max fluid speed^2, count of non-finite values)."""
    rmin = np.inf
    rmax = -np.inf
    v2max = 0.0
    bad = 0
    for i in range(n):
        code, rho, v2 = verlet_row(S, S0, A, kind, i, dt, rho0, corrective)
        rmin, rmax, v2max, bad = fold_row(code, rho, v2, rmin, rmax, v2max, bad)
    return rmin, rmax, v2max, bad


# ---------------------------------------------------------------- moving boundary particles
@nb.njit(cache=True)
def set_body_motion(S, kind, ids, n, id0, pos, vel):
    """Set the position and velocity of every body particle from rows pos/vel indexed by
    ids - id0 (the particles are re-sorted by cell, ids keep their identity). Returns the
    number of body particles found (a check that none has left the domain)."""
    found = 0
    for k in range(n):
        if kind[k] == BODY:
            place_body_row(S, ids, k, id0, pos, vel)
            found += 1
    return found


@nb.njit(cache=True)
def body_forces(A, kind, ids, n, id0, m, out):
    """out[ids - id0] = m a: the fluid force on every body particle from the last interaction
    (gravity excluded)."""
    found = 0
    for k in range(n):
        if kind[k] == BODY:
            body_force_row(A, ids, k, id0, m, out)
            found += 1
    return found


@nb.njit(cache=True, nogil=True)
def apply_damping(S, kind, n, dt, zones):
    """DualSPHysics-style velocity damping (JDsDamping, plane zones). For each zone row
    (axis, start, end, redumax) and each fluid particle at coordinate c on the axis,
    f = (c - start) / (end - start) (distance into the zone over its length; end < start
    runs the other way); where f > 0: v *= max(0, 1 - dt redumax min(f, 1)^2). Called after
    the corrector, on the velocities the next step starts from."""
    for i in range(n):
        if kind[i] == FLUID:
            damp_row(S, i, dt, zones)


@nb.njit(cache=True)
def dt_inputs(A, kind, n):
    """(max |a|^2 over fluid, max viscdt over all particles) for the variable time step."""
    a2 = 0.0
    vd = 0.0
    for i in range(n):
        if A[i, 4] > vd:
            vd = A[i, 4]
        if kind[i] == FLUID:
            s = A[i, 0] * A[i, 0] + A[i, 1] * A[i, 1] + A[i, 2] * A[i, 2]
            if s > a2 or not math.isfinite(s):
                a2 = s
    return a2, vd


# ---------------------------------------------------------------- probes and point forces
# the most fluid particles one point's kernel can reach (about 30 in 2-D, 180 in 3-D at the
# rest density; compression allowed for by far)
POINT_REACH_MAX = 8192


@nb.njit(cache=True, inline="always")
def _wrap_cell(i, n, periodic, length):
    """Cell i of an axis of n cells: (cell, image shift of the particles in it), or
    (-1, 0) past the end of a closed axis."""
    if 0 <= i < n:
        return i, 0.0
    if not periodic:
        return -1, 0.0
    return i % n, (length if i < 0 else -length)


@nb.njit(cache=True)
def point_neighbours(point, S, kind, cstart, ng, lg, dmin, dmax, icell, per, par, rows, w, dr):
    """Fluid particles within the kernel's reach of a point (wrapped on periodic axes):
    their rows in rows[:k], their kernel weights W(r) m / rho in w[:k] and point - x_b (to
    the image of b the point sees) in dr[:k]; returns k, or -1 when the point lies outside
    the domain on a non-periodic axis."""
    nx = ng[0]
    ny = ng[1]
    nz = ng[2]
    four_h2 = par[P_FOUR_H2]
    inv_h = par[P_INV_H]
    alpha = par[P_WALPHA]
    m = par[P_MASS]
    p = np.empty(3)
    ic = np.empty(3, np.int64)
    for k in range(3):
        x = point[k]
        if per[k]:
            x = dmin[k] + (x - dmin[k]) % lg[k]
        elif x < dmin[k] or x > dmax[k]:
            return -1
        p[k] = x
        ic[k] = min(max(int((x - dmin[k]) * icell[k]), 0), ng[k] - 1)
    found = 0
    for dz in range(-REACH, REACH + 1):
        iz, shz = _wrap_cell(ic[2] + dz, nz, per[2], lg[2])
        if iz < 0:
            continue
        for dy in range(-REACH, REACH + 1):
            iy, shy = _wrap_cell(ic[1] + dy, ny, per[1], lg[1])
            if iy < 0:
                continue
            for dx in range(-REACH, REACH + 1):
                ix, shx = _wrap_cell(ic[0] + dx, nx, per[0], lg[0])
                if ix < 0:
                    continue
                c = ix + nx * (iy + ny * iz)
                for b in range(cstart[c], cstart[c + 1]):
                    if kind[b] != FLUID:
                        continue
                    ddx = p[0] - S[b, 0] + shx
                    ddy = p[1] - S[b, 1] + shy
                    ddz = p[2] - S[b, 2] + shz
                    r2 = ddx * ddx + ddy * ddy + ddz * ddz
                    if r2 >= four_h2:
                        continue
                    if found == rows.shape[0]:
                        raise ValueError("more fluid particles in one kernel's reach than "
                                         "POINT_REACH_MAX")
                    rows[found] = b
                    w[found] = wendland_w(math.sqrt(r2) * inv_h, alpha) * m / S[b, 6]
                    dr[found, 0] = ddx
                    dr[found, 1] = ddy
                    dr[found, 2] = ddz
                    found += 1
    return found


@nb.njit(cache=True)
def interpolate(points, S, kind, cstart, ng, lg, dmin, dmax, icell, per, par, out):
    """Shepard-normalised kernel interpolation over fluid particles at each point.
    out[j] = (fluid volume fraction sum V W, P, vx, vy, vz); P and v are NaN where no fluid."""
    rows = np.empty(POINT_REACH_MAX, np.int64)
    w = np.empty(POINT_REACH_MAX)
    dr = np.empty((POINT_REACH_MAX, 3))
    for j in range(points.shape[0]):
        k = point_neighbours(points[j], S, kind, cstart, ng, lg, dmin, dmax, icell, per, par,
                             rows, w, dr)
        sw = 0.0
        sp = 0.0
        svx = 0.0
        svy = 0.0
        svz = 0.0
        for i in range(max(k, 0)):
            b = rows[i]
            sw += w[i]
            sp += w[i] * S[b, 7]
            svx += w[i] * S[b, 3]
            svy += w[i] * S[b, 4]
            svz += w[i] * S[b, 5]
        out[j, 0] = sw
        if sw > 0.0:
            out[j, 1] = sp / sw
            out[j, 2] = svx / sw
            out[j, 3] = svy / sw
            out[j, 4] = svz / sw
        else:
            for c in range(1, 5):
                out[j, c] = np.nan


@nb.njit(cache=True)
def spread_point_forces(points, forces, S, kind, cstart, ng, lg, dmin, dmax, icell, per, par,
                        A):
    """Add to the fluid accelerations A the forces [m, 3] acting on the fluid at points
    [m, 3], each spread over the fluid particles within the kernel's reach with Shepard
    weights W V_b / sum W V: particle b gets a += F w_b / (sum w) / m, so the momentum the
    fluid receives is exactly sum F per unit time. Returns the number of points with no
    fluid in reach (their force is not applied)."""
    rows = np.empty(POINT_REACH_MAX, np.int64)
    w = np.empty(POINT_REACH_MAX)
    dr = np.empty((POINT_REACH_MAX, 3))
    m = par[P_MASS]
    dry = 0
    for j in range(points.shape[0]):
        k = point_neighbours(points[j], S, kind, cstart, ng, lg, dmin, dmax, icell, per, par,
                             rows, w, dr)
        sw = 0.0
        for i in range(max(k, 0)):
            sw += w[i]
        if not sw > 0.0:
            dry += 1
            continue
        scale = 1.0 / (sw * m)
        for i in range(k):
            b = rows[i]
            for c in range(3):
                A[b, c] += forces[j, c] * w[i] * scale
    return dry



# ---------------------------------------------------------------- corrected interpolation
# The first-order (gradient-corrected) kernel fit of English et al. (2022), used for the
# ghost nodes of modified dynamic boundaries and for wall pressure sensors. Its limits are the
# method's: |det| of the (dimensionless) correction matrix below 1e-3 falls back to the
# Shepard average, and so does a point whose fluid covers less than 0.1 of the kernel.
FIT_DET_MIN = 1e-3
FIT_WET_MIN = 0.1
FIT_NONE, FIT_SHEPARD, FIT_LINEAR = -1, 0, 1


@nb.njit(cache=True, inline="always")
def _solve_in_place(M, b, m):
    """Solve M[:m, :m] x = b[:m] by Gaussian elimination with partial pivoting; x in b.
    Returns det M (0 when singular, b then undefined)."""
    det = 1.0
    for c in range(m):
        piv = c
        for r in range(c + 1, m):
            if abs(M[r, c]) > abs(M[piv, c]):
                piv = r
        if M[piv, c] == 0.0:
            return 0.0
        if piv != c:
            det = -det
            for j in range(m):
                t = M[c, j]
                M[c, j] = M[piv, j]
                M[piv, j] = t
            t = b[c]
            b[c] = b[piv]
            b[piv] = t
        det *= M[c, c]
        for r in range(c + 1, m):
            f = M[r, c] / M[c, c]
            for j in range(c, m):
                M[r, j] -= f * M[c, j]
            b[r] -= f * b[c]
    for c in range(m - 1, -1, -1):
        acc = b[c]
        for j in range(c + 1, m):
            acc -= M[c, j] * b[j]
        b[c] = acc / M[c, c]
    return det


@nb.njit(cache=True)
def fit_clear(M, rhs, out):
    """Zero the sums of a first-order fit (fit_add) before its first neighbour."""
    for i in range(4):
        rhs[i] = 0.0
        for j in range(4):
            M[i, j] = 0.0
    for j in range(8):
        out[j] = 0.0


@nb.njit(cache=True)
def fit_add(M, rhs, out, vw, f, rx, ry, rz, phi, vx, vy, vz, two_d):
    """One fluid neighbour b's share of the fit at a point (ghost_fit): vw = V_b W, f = V_b
    c_grad t3 (grad W over r), r = point - x_b, phi its field value, v its velocity. M's
    rows 4 and 5 are scratch. Written once for the CPU (ghost_fit) and the CUDA kernel."""
    wr = M[4]        # the row weights V_b [W, grad W] (2-D: no y) ...
    col = M[5]       # ... and columns (1, x_g - x_b) (2-D: no y)
    out[7] += vw
    out[4] += vw * vx
    out[5] += vw * vy
    out[6] += vw * vz
    wr[0] = vw
    col[0] = 1.0
    wr[1] = f * rx
    col[1] = rx
    m_dim = 3
    if two_d:
        wr[2] = f * rz
        col[2] = rz
    else:
        wr[2] = f * ry
        col[2] = ry
        wr[3] = f * rz
        col[3] = rz
        m_dim = 4
    for r in range(m_dim):
        for c in range(m_dim):
            M[r, c] += wr[r] * col[c]
        rhs[r] += wr[r] * phi


@nb.njit(cache=True)
def fit_finish(M, rhs, out, two_d):
    """Solve the fit from its sums (fit_add); returns FIT_LINEAR, FIT_SHEPARD or FIT_NONE
    as ghost_fit documents, with out[0] = phi_g, out[1:4] = grad phi, out[4:7] the Shepard
    velocity."""
    sw = out[7]
    if not sw > 0.0:
        return FIT_NONE
    for j in range(4, 7):
        out[j] /= sw
    shepard = rhs[0] / sw
    if sw < FIT_WET_MIN:
        out[0] = shepard
        return FIT_SHEPARD
    det = _solve_in_place(M, rhs, 3 if two_d else 4)
    if not abs(det) >= FIT_DET_MIN:
        out[0] = shepard
        return FIT_SHEPARD
    # the unknowns are (phi_g, -grad phi): the columns hold x_g - x_b
    out[0] = rhs[0]
    if two_d:
        out[1] = -rhs[1]
        out[3] = -rhs[2]
    else:
        out[1] = -rhs[1]
        out[2] = -rhs[2]
        out[3] = -rhs[3]
    return FIT_LINEAR


@nb.njit(cache=True)
def ghost_fit(point, col_field, S, kind, cstart, ng, lg, dmin, dmax, icell, per, par, two_d,
              rows, w, dr, M, rhs, out):
    """Fit the field S[:, col_field] of the fluid around a point to first order, phi(x) = phi_g +
    grad phi . (x - x_g), by the corrected kernel sums of the method:
        sum_b V_b [W, grad W] phi_b = sum_b V_b [W, grad W] (1, -(x_g - x_b)) (phi_g, grad phi)
    (grad W taken at the point, V_b = m / rho_b; 2-D leaves out y). out[0] = phi_g,
    out[1:4] = grad phi, out[4:7] = the Shepard average of the velocity, out[7] = sum V_b W.
    Returns FIT_LINEAR; FIT_SHEPARD (out[0] the Shepard average, no gradient) where the
    matrix is near singular or the kernel barely wetted; FIT_NONE where no fluid is in
    reach. rows, w, dr, M [6, 4] (the matrix in its first rows), rhs [4]: the caller's
    scratch. The sums are fit_add's, the solution fit_finish's (the CUDA path calls both)."""
    k = point_neighbours(point, S, kind, cstart, ng, lg, dmin, dmax, icell, per, par, rows, w,
                         dr)
    fit_clear(M, rhs, out)
    if k <= 0:
        return FIT_NONE
    inv_h = par[P_INV_H]
    c_grad = par[P_CGRAD]
    m = par[P_MASS]
    for i in range(k):
        b = rows[i]
        rx = dr[i, 0]
        ry = dr[i, 1]
        rz = dr[i, 2]
        # grad W(x_g - x_b) at the point over r, times V_b
        f = c_grad * wendland_t3(math.sqrt(rx * rx + ry * ry + rz * rz) * inv_h) * m / S[b, 6]
        fit_add(M, rhs, out, w[i], f, rx, ry, rz, S[b, col_field], S[b, 3], S[b, 4], S[b, 5],
                two_d)
    return fit_finish(M, rhs, out, two_d)


@nb.njit(cache=True)
def wall_pressure(points, S, kind, cstart, ng, lg, dmin, dmax, icell, per, par, two_d, out):
    """Pressure at points on a wall face as a sensor there reads it: the first-order fit of
    the fluid's pressure at the point (ghost_fit; a Shepard average cannot reach a face, it
    reads the pressure of the fluid's centroid, about h into the water). out[j] NaN where no
    fluid is in reach."""
    rows = np.empty(POINT_REACH_MAX, np.int64)
    w = np.empty(POINT_REACH_MAX)
    dr = np.empty((POINT_REACH_MAX, 3))
    M = np.empty((6, 4))
    rhs = np.empty(4)
    res = np.empty(8)
    for j in range(points.shape[0]):
        how = ghost_fit(points[j], 7, S, kind, cstart, ng, lg, dmin, dmax, icell, per, par,
                        two_d, rows, w, dr, M, rhs, res)
        out[j] = res[0] if how != FIT_NONE else np.nan


@nb.njit(cache=True)
def energy_flux_row(S, kind, i, x0, reach, length, mass, gx, gz, z_s):
    """Particle i's share of the energy flux through the vertical section at x0 (2-D;
    FluidSolver._energy_flux has the formula): (whether it counts, its share). Boundary
    particles and fluid beyond the bell's reach 2h do not count; length > 0 wraps a
    periodic x. Written once for the CPU (energy_flux) and the CUDA kernel."""
    if kind[i] != FLUID:
        return False, 0.0
    s = S[i, 0] - x0
    if length > 0.0:
        s -= length * math.floor(s / length + 0.5)
    if not abs(s) < reach:
        return False, 0.0
    q = s / reach
    wgt = 15.0 / (16.0 * reach) * (1.0 - q * q) ** 2
    vx = S[i, 3]
    speed2 = vx * vx + S[i, 4] * S[i, 4] + S[i, 5] * S[i, 5]
    # -g . (r - r_s): the potential per unit mass above the still-water point
    pot = -(gx * (S[i, 0] - x0) + gz * (S[i, 2] - z_s))
    energy = S[i, 7] * mass / S[i, 6] + mass * (pot + 0.5 * speed2)
    return True, wgt * energy * vx


@nb.njit(cache=True)
def energy_flux(S, kind, n, x0, reach, length, mass, gx, gz, z_s):
    """The energy flux [W/m] through the section at x0: the sum of energy_flux_row over the
    particles; NaN when no fluid is within reach."""
    total = 0.0
    counted = 0
    for i in range(n):
        near, share = energy_flux_row(S, kind, i, x0, reach, length, mass, gx, gz, z_s)
        if near:
            total += share
            counted += 1
    return total if counted > 0 else np.nan


@nb.njit(cache=True)
def fluid_extent(S, kind, n, out):
    """out[k] = the largest coordinate k of the fluid particles (-inf with none)."""
    for k in range(3):
        out[k] = -np.inf
    for i in range(n):
        if kind[i] == FLUID:
            for k in range(3):
                if S[i, k] > out[k]:
                    out[k] = S[i, k]


SLIP_WALL, SLIP_NO_SLIP, SLIP_FREE = 0, 1, 2


@nb.njit(cache=True)
def ghost_of(kind, ids, gnor, k):
    """(whether particle k is an mDBC particle, its ghost offset gx, gy, gz): boundary
    particles with a non-zero offset (zero = plain DBC), by particle id."""
    if kind[k] == FLUID:
        return False, 0.0, 0.0, 0.0
    pid = ids[k]
    gx = gnor[pid, 0]
    gy = gnor[pid, 1]
    gz = gnor[pid, 2]
    return not (gx == 0.0 and gy == 0.0 and gz == 0.0), gx, gy, gz


@nb.njit(cache=True)
def mdbc_row(S, k, kk, how, res, gx, gy, gz, rho0, b_tait, slip):
    """Boundary particle k (kind kk) from the fit at its ghost (ghost_fit's return `how` and
    its res; g = (gx, gy, gz) the offset to the ghost): its density, pressure and, on fixed
    walls, slip velocity, as mdbc_update documents. Written once for the CPU loop and the
    CUDA kernel."""
    if how == FIT_NONE:    # (the fit left the velocity sums at zero)
        rho = rho0
    elif how == FIT_LINEAR:
        rho = res[0] - (res[1] * gx + res[2] * gy + res[3] * gz)
    else:
        rho = res[0]
        if res[7] < FIT_WET_MIN and rho < rho0:
            rho = rho0
    S[k, 6] = rho
    S[k, 7] = tait_pressure(rho, rho0, b_tait)
    if kk == BOUND and slip == SLIP_NO_SLIP:
        S[k, 3] = -res[4]
        S[k, 4] = -res[5]
        S[k, 5] = -res[6]
    elif kk == BOUND and slip == SLIP_FREE:
        # the fluid's tangential velocity, its normal one reversed: the wall keeps its
        # impermeability (copying the normal part too would leave an approaching particle
        # no relative normal velocity to be stopped by)
        vn = (res[4] * gx + res[5] * gy + res[6] * gz) / (gx * gx + gy * gy + gz * gz)
        S[k, 3] = res[4] - 2.0 * vn * gx
        S[k, 4] = res[5] - 2.0 * vn * gy
        S[k, 5] = res[6] - 2.0 * vn * gz


@lru_cache(maxsize=None)
def mdbc_kernel(parallel: bool):
    """The modified dynamic boundary update (mdbc_update below), built for serial or
    parallel runs (each boundary particle writes its own row only: no races)."""
    PARALLEL = bool(parallel)

    @nb.njit(cache=True, parallel=PARALLEL, nogil=True)
    def mdbc_update(n, threads, S, kind, ids, gnor, cstart, ng, lg, dmin, dmax, icell, per, par,
                    two_d, slip):
        """Modified dynamic boundaries (English et al. 2022, DualSPHysics' mDBC): every
        boundary particle with a ghost offset g = gnor[id] (the mirror of the particle
        through the wall face, into the fluid; zero = plain DBC) takes its density from the
        first-order fit of the fluid's density at its ghost x_g = x + g, carried back to
        itself: rho = rho_g - grad rho . g, and its pressure from the equation of state. A
        barely wetted ghost (kernel sum under 0.1) takes the Shepard density and at least
        rho0; a dry one rho0. Fixed walls (BOUND) also take the velocity slip asks
        for: SLIP_WALL leaves the wall's (DBC's), SLIP_NO_SLIP mirrors the fluid's (2 v_w -
        v_g, v_w = 0), SLIP_FREE mirrors it through the wall (v_g - 2 (v_g . n) n, n along
        g). Moving particles (BODY) keep their prescribed velocity."""
        _parallel_build = PARALLEL  # noqa: F841 (the cache key must see the build)
        rho0 = par[P_RHO0]
        b_tait = par[P_B]
        nt = threads if PARALLEL else 1
        for th in nb.prange(nt):
            rows = np.empty(POINT_REACH_MAX, np.int64)
            w = np.empty(POINT_REACH_MAX)
            dr = np.empty((POINT_REACH_MAX, 3))
            M = np.empty((6, 4))
            rhs = np.empty(4)
            res = np.empty(8)
            g = np.empty(3)
            for k in range(th * n // nt, (th + 1) * n // nt):
                has, gx, gy, gz = ghost_of(kind, ids, gnor, k)
                if not has:
                    continue
                kk = kind[k]
                g[0] = S[k, 0] + gx
                g[1] = S[k, 1] + gy
                g[2] = S[k, 2] + gz
                how = ghost_fit(g, 6, S, kind, cstart, ng, lg, dmin, dmax, icell, per, par,
                                two_d, rows, w, dr, M, rhs, res)
                mdbc_row(S, k, kk, how, res, gx, gy, gz, rho0, b_tait, slip)

    return mdbc_update


@nb.njit(cache=True)
def shift_row(S, kind, sh, i, coef_h_dt, tfs, dim, max_step):
    """Move fluid particle i by its shift (physics.shift_displacement) from its sums grad C,
    div r (sh[i]). Written once for the CPU loop (apply_shifting) and the CUDA kernel."""
    if kind[i] != FLUID:
        return
    speed = math.sqrt(S[i, 3] * S[i, 3] + S[i, 4] * S[i, 4] + S[i, 5] * S[i, 5])
    dx, dy, dz = shift_displacement(sh[i, 0], sh[i, 1], sh[i, 2], sh[i, 3], speed, coef_h_dt,
                                    tfs, dim, max_step)
    S[i, 0] += dx
    S[i, 1] += dy
    S[i, 2] += dz


@nb.njit(cache=True, nogil=True)
def apply_shifting(S, kind, sh, n, coef_h_dt, tfs, dim, max_step):
    """Move each fluid particle by its shift from the sums grad C, div r of the last
    interaction (sh). Called after the step's position update."""
    for i in range(n):
        shift_row(S, kind, sh, i, coef_h_dt, tfs, dim, max_step)
