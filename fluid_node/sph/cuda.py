"""The SPH step on an NVIDIA GPU through Numba's CUDA target (`fluid.device = "cuda"`).

Owns the device copies of the particle arrays and the kernels that advance them: cell
binning (a stable counting sort), the pair interaction, mDBC walls, the symplectic and
Verlet integrators, particle shifting, the time-step inputs, moving boundary particles and
their force sums, the damping zones, the wave cell's relaxation zone, point forces and every
probe. The solver (solver.py)
keeps its host arrays as a mirror, refreshed only when something on the host reads them
(snapshots, checkpoints, diagnostics); what crosses each step is what the coupling needs
(body motion in, body forces out), a few counters and the probes' values.

The physics is written once: the pair terms are physics.py's functions, compiled here as
device functions from their Python source (`py_func`), and each scene compiles only the
branches of its features (closure constants, as scheme.py does on the CPU).

On the GPU each thread gathers one particle's terms from all of its neighbours (each pair
is evaluated from both sides, with no atomics and no colouring): the sums are the CPU's
up to the order of addition, so the two paths agree to round-off per evaluation
(tests/fluid/test_cuda.py runs this under Numba's CUDA simulator and compares).

Without numba-cuda installed the module imports nothing from it and `available()` says
why; the solver turns that into a CaseError naming fluid.device.
"""
from __future__ import annotations

import math
import os
from functools import lru_cache

import numpy as np

from . import physics as ph
from . import scheme as sc
from . import wave_cell as wc
from .scheme import (BODY, DDT_FOURTAKAS, DDT_MOLTENI, FLUID, P_ALPHA_H_CS, P_B, P_BFAC,
                     P_BLIN, P_CGRAD, P_ETA2, P_FOUR_H2, P_FOUR_NU, P_GX, P_GY, P_GZ,
                     P_HCONST, P_HYD, P_INV_H, P_KH_CS, P_MASS, P_RHO0, P_SMAG, P_WALPHA,
                     REACH, VISC_ARTIFICIAL, VISC_LAMINAR_SPS)

try:   # an optional extra: pip install -e '.[gpu]'
    from numba import cuda
    _IMPORT_ERROR = None
except Exception as e:   # numba-cuda absent, or its runtime library missing
    cuda = None
    _IMPORT_ERROR = f"{type(e).__name__}: {e}"

# threads per block: 128 on a GPU; under the simulator every thread of a block is a Python
# thread contending for the GIL, and 16 ran the 3-D test scene 2-5x faster than 128 (no
# kernel here uses shared memory or block synchronisation, so the results do not depend on it)
THREADS = int(os.environ.get("COSIM_CUDA_THREADS", "16" if os.environ.get(
    "NUMBA_ENABLE_CUDASIM", "0") not in ("", "0") else "128"))
# numba-cuda's on-disk cache was not tried on a GPU here with these kernels (closures over
# feature constants, calling device functions): off by default, so that a first GPU run
# cannot fail on it; COSIM_CUDA_CACHE=1 turns it on. Compile time is reported apart
# (FluidSolver.compile_seconds) either way.
CACHE = os.environ.get("COSIM_CUDA_CACHE", "0") not in ("", "0")
SCAN_CHUNKS = 4096     # the cell-count scan: chunks summed in parallel, then one pass over them


def simulated() -> bool:
    return os.environ.get("NUMBA_ENABLE_CUDASIM", "0") not in ("", "0")


def available() -> str | None:
    """None when the CUDA path can run here (a GPU, or Numba's simulator), else why not."""
    if cuda is None:
        return ("numba-cuda is not installed (pip install -e '.[gpu]'; " + _IMPORT_ERROR + ")")
    if simulated():
        return None
    try:
        if cuda.is_available():
            return None
    except Exception as e:  # a driver that fails to load
        return f"no usable CUDA driver ({type(e).__name__}: {e})"
    return ("no CUDA GPU is visible (set NUMBA_ENABLE_CUDASIM=1 to run the CUDA path under "
            "Numba's simulator, slowly)")


def _blocks(n: int) -> int:
    return max(1, (n + THREADS - 1) // THREADS)


@lru_cache(maxsize=None)
def _device_terms():
    """physics.py's pair terms (and scheme.py's periodic cell wrap) as CUDA device
    functions, from the same Python source."""
    dev = cuda.jit(device=True)
    return (dev(ph.wendland_t3.py_func), dev(ph.tait_pressure.py_func),
            dev(ph.density_rate.py_func), dev(ph.diffusion_molteni.py_func),
            dev(ph.diffusion_fourtakas.py_func), dev(ph.pressure_gradient.py_func),
            dev(ph.artificial_viscosity.py_func), dev(ph.laminar_viscosity.py_func),
            dev(ph.wendland_w.py_func),
            dev(sc._wrap_cell.py_func))


@lru_cache(maxsize=None)
def _interaction(dim, visc, ddt, px, py, pz, bodies, body_dynamic, shift=False):
    """The gather kernel for one feature set: thread a sums a's terms over its neighbours
    (with shift, also particle shifting's grad C and div r, into sh)."""
    (wendland_t3, _, density_rate, diffusion_molteni, diffusion_fourtakas, pressure_gradient,
     artificial_viscosity, laminar_viscosity, _, wrap_cell) = _device_terms()
    TWO_D = dim == 2
    VISC, DDT = visc, ddt
    SPS = visc == VISC_LAMINAR_SPS
    PX, PY, PZ = bool(px), bool(py), bool(pz)
    BODIES, BODY_DYNAMIC = bool(bodies), bool(body_dynamic)
    SHIFT = bool(shift)
    R = REACH
    RY = 0 if TWO_D else REACH   # 2-D runs in the x-z plane: one cell along y

    @cuda.jit(cache=CACHE)
    def interact(n, S, irho, kind, cstart, ng, lg, dmin, icell, par, A, tau, gv, sh):
        a = cuda.grid(1)
        if a >= n:
            return
        nx = ng[0]
        ny = ng[1]
        nz = ng[2]
        gx = par[P_GX]
        gy = par[P_GY]
        gz = par[P_GZ]
        inv_h = par[P_INV_H]
        four_h2 = par[P_FOUR_H2]
        eta2 = par[P_ETA2]
        ah2 = 2.0 * par[P_ALPHA_H_CS]
        four_nu = par[P_FOUR_NU]
        khcs = par[P_KH_CS]
        hyd = par[P_HYD]
        bfac = par[P_BFAC]
        rho0 = par[P_RHO0]
        hconst = par[P_HCONST]
        ka = kind[a]
        fluid_a = ka == FLUID
        body_a = BODIES and ka == BODY
        xa = S[a, 0]
        ya = S[a, 1]
        za = S[a, 2]
        vxa = S[a, 3]
        vya = S[a, 4]
        vza = S[a, 5]
        rhoa = S[a, 6]
        pa = S[a, 7]
        inv_rhoa = irho[a]
        pa_dyn = pa
        if BODY_DYNAMIC:
            phy = rho0 * (gx * xa + gy * ya + gz * za) - hconst
            pa_dyn = pa - (phy if phy > 0.0 else 0.0)
        cxa = min(int((xa - dmin[0]) * icell[0]), nx - 1)
        cya = min(int((ya - dmin[1]) * icell[1]), ny - 1)
        cza = min(int((za - dmin[2]) * icell[2]), nz - 1)
        dra = 0.0
        vdta = 0.0
        axa = 0.0
        aya = 0.0
        aza = 0.0
        # the sub-particle stress (per rho) of the last evaluation, and the velocity
        # gradient's sums for the next (SPS)
        t0 = tau[a, 0] if SPS else 0.0
        t1 = tau[a, 1] if SPS else 0.0
        t2 = tau[a, 2] if SPS else 0.0
        t3_ = tau[a, 3] if SPS else 0.0
        t4 = tau[a, 4] if SPS else 0.0
        t5 = tau[a, 5] if SPS else 0.0
        gxx = 0.0
        gyy = 0.0
        gzz = 0.0
        gxy = 0.0
        gxz = 0.0
        gyz = 0.0
        scx = 0.0
        scy = 0.0
        scz = 0.0
        sdiv = 0.0
        for oz in range(-R, R + 1):
            cz, shz = wrap_cell(cza + oz, nz, PZ, lg[2])
            if cz < 0:
                continue
            for oy in range(-RY, RY + 1):
                cy, shy = wrap_cell(cya + oy, ny, PY, lg[1])
                if cy < 0:
                    continue
                row = (cz * ny + cy) * nx
                for ox in range(-R, R + 1):
                    cx, shx = wrap_cell(cxa + ox, nx, PX, lg[0])
                    if cx < 0:
                        continue
                    xi = xa + shx
                    yi = ya + shy
                    zi = za + shz
                    for b in range(cstart[row + cx], cstart[row + cx + 1]):
                        if b == a:
                            continue
                        kb = kind[b]
                        fluid_b = kb == FLUID
                        if not (fluid_a or fluid_b):
                            continue   # walls and bodies do not interact
                        ddx = xi - S[b, 0]
                        ddy = yi - S[b, 1]
                        ddz = zi - S[b, 2]
                        r2 = ddx * ddx + ddy * ddy + ddz * ddz
                        if r2 >= four_h2:
                            continue
                        t3 = wendland_t3(math.sqrt(r2) * inv_h)
                        grx = t3 * ddx
                        gry = t3 * ddy
                        grz = t3 * ddz
                        rdotgw = t3 * r2
                        dvx = vxa - S[b, 3]
                        dvy = vya - S[b, 4]
                        dvz = vza - S[b, 5]
                        rhob = S[b, 6]
                        pb = S[b, 7]
                        inv_rhob = irho[b]
                        r2e = r2 + eta2
                        rho_sum = rhoa + rhob
                        d_inv = 1.0 / (r2e * rho_sum)
                        inv_r2e = d_inv * rho_sum
                        inv_rho_sum = d_inv * r2e
                        vdotr = dvx * ddx + dvy * ddy + dvz * ddz
                        vdotgw = dvx * grx + dvy * gry + dvz * grz
                        both = fluid_a and fluid_b
                        dd = 0.0
                        if DDT == DDT_MOLTENI:
                            if both:
                                dd = diffusion_molteni(khcs, rhoa, rhob, rdotgw, inv_r2e)
                        elif DDT == DDT_FOURTAKAS:
                            if both:
                                dd = diffusion_fourtakas(khcs, rhoa, rhob, rdotgw, inv_r2e,
                                                         -hyd * (gx * ddx + gy * ddy
                                                                 + gz * ddz))
                        dra += density_rate(rhoa, vdotgw, dd, inv_rhob)
                        w = abs(vdotr) * inv_r2e
                        if w > vdta:
                            vdta = w
                        if SHIFT and fluid_a:
                            # sum V_b grad W and sum V_b r . grad W over every neighbour,
                            # walls included (m c_grad later)
                            scx += inv_rhob * grx
                            scy += inv_rhob * gry
                            scz += inv_rhob * grz
                            sdiv += inv_rhob * rdotgw
                        if not (fluid_a or body_a):
                            continue   # a wall particle sums its density rate only
                        vf = 1.0 if both else bfac
                        pv = 0.0
                        if VISC == VISC_ARTIFICIAL:
                            pv = vf * artificial_viscosity(ah2, vdotr, inv_r2e, inv_rho_sum)
                        pf = pressure_gradient(pa, pb, inv_rhoa, inv_rhob) + pv
                        if BODY_DYNAMIC and body_a:
                            # the body's side: the pressures less the still water's
                            phy = rho0 * (gx * S[b, 0] + gy * S[b, 1] + gz * S[b, 2]) - hconst
                            pb_dyn = pb - (phy if phy > 0.0 else 0.0)
                            pf = pressure_gradient(pa_dyn, pb_dyn, inv_rhoa, inv_rhob) + pv
                        axa += pf * grx
                        aya += pf * gry
                        aza += pf * grz
                        if VISC != VISC_ARTIFICIAL:
                            lv = vf * laminar_viscosity(four_nu, rdotgw, inv_r2e, inv_rho_sum)
                            axa += lv * dvx
                            aya += lv * dvy
                            aza += lv * dvz
                        if SPS:
                            if both:
                                sxx = t0 + tau[b, 0]
                                syy = t1 + tau[b, 1]
                                szz = t2 + tau[b, 2]
                                sxy = t3_ + tau[b, 3]
                                sxz = t4 + tau[b, 4]
                                syz = t5 + tau[b, 5]
                                axa += sxx * grx + sxy * gry + sxz * grz
                                aya += sxy * grx + syy * gry + syz * grz
                                aza += sxz * grx + syz * gry + szz * grz
                                gxx -= dvx * grx * inv_rhob
                                gyy -= dvy * gry * inv_rhob
                                gzz -= dvz * grz * inv_rhob
                                gxy -= (dvx * gry + dvy * grx) * inv_rhob
                                gxz -= (dvx * grz + dvz * grx) * inv_rhob
                                gyz -= (dvy * grz + dvz * gry) * inv_rhob
        k_pair = par[P_MASS] * par[P_CGRAD]
        if SPS:
            f = k_pair if fluid_a else 0.0
            gv[a, 0] = f * gxx
            gv[a, 1] = f * gyy
            gv[a, 2] = f * gzz
            gv[a, 3] = f * gxy
            gv[a, 4] = f * gxz
            gv[a, 5] = f * gyz
        if fluid_a:
            A[a, 0] = k_pair * axa + gx
            A[a, 1] = k_pair * aya + gy
            A[a, 2] = k_pair * aza + gz
        else:
            A[a, 0] = k_pair * axa
            A[a, 1] = k_pair * aya
            A[a, 2] = k_pair * aza
        A[a, 3] = k_pair * dra
        A[a, 4] = vdta
        if SHIFT:   # grad C = sum V_b grad_a W_ab; div r = -sum V_b r_ab . grad_a W_ab
            sh[a, 0] = k_pair * scx
            sh[a, 1] = k_pair * scy
            sh[a, 2] = k_pair * scz
            sh[a, 3] = -k_pair * sdiv

    return interact


@lru_cache(maxsize=None)
def _binning(px, py, pz):
    """The stable counting sort's kernels (the CPU's bin_sort, step by step)."""
    PX, PY, PZ = bool(px), bool(py), bool(pz)
    tait_pressure = _device_terms()[1]

    @cuda.jit(cache=CACHE)
    def zero(arr, m):
        i = cuda.grid(1)
        if i < m:
            arr[i] = 0

    @cuda.jit(cache=CACHE)
    def cells(n, S, dmin, dmax, icell, ng, lg, cell, counts, flags):
        """Wrap periodic axes, find each particle's cell (ncells: outside, or not finite)."""
        i = cuda.grid(1)
        if i >= n:
            return
        nx = ng[0]
        ny = ng[1]
        nz = ng[2]
        ncells = nx * ny * nz
        x = S[i, 0]
        y = S[i, 1]
        z = S[i, 2]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            cell[i] = ncells
            cuda.atomic.add(counts, ncells, 1)
            cuda.atomic.add(flags, 0, 1)
            return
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
            cuda.atomic.add(counts, ncells, 1)
            return
        ix = min(int((x - dmin[0]) * icell[0]), nx - 1)
        iy = min(int((y - dmin[1]) * icell[1]), ny - 1)
        iz = min(int((z - dmin[2]) * icell[2]), nz - 1)
        c = ix + nx * (iy + ny * iz)
        cell[i] = c
        cuda.atomic.add(counts, c, 1)

    @cuda.jit(cache=CACHE)
    def chunk_sums(counts, m, chunk, sums):
        t = cuda.grid(1)
        if t * chunk >= m:
            if t < sums.shape[0]:
                sums[t] = 0
            return
        s = 0
        for c in range(t * chunk, min(m, (t + 1) * chunk)):
            s += counts[c]
        sums[t] = s

    @cuda.jit(cache=CACHE)
    def scan_sums(sums, nchunks):
        # one thread: a few thousand additions, against a step of milliseconds
        if cuda.grid(1) == 0:
            acc = 0
            for t in range(nchunks):
                s = sums[t]
                sums[t] = acc
                acc += s

    @cuda.jit(cache=CACHE)
    def chunk_scan(counts, m, chunk, sums, cstart, fill):
        """cstart[c] = particles in cells before c; fill[c] = cstart[c] (the scatter's slots)."""
        t = cuda.grid(1)
        if t * chunk >= m:
            return
        acc = sums[t]
        for c in range(t * chunk, min(m, (t + 1) * chunk)):
            cstart[c] = acc
            fill[c] = acc
            acc += counts[c]
        if (t + 1) * chunk >= m:
            cstart[m] = acc

    @cuda.jit(cache=CACHE)
    def scatter(n, cell, fill, perm):
        i = cuda.grid(1)
        if i < n:
            perm[cuda.atomic.add(fill, cell[i], 1)] = i

    @cuda.jit(cache=CACHE)
    def order_cells(m, cstart, perm):
        """The atomics fill a cell in any order: sort each cell's (few) entries by index, so
        the order is the CPU's stable counting sort's, run after run."""
        c = cuda.grid(1)
        if c >= m:
            return
        lo = cstart[c]
        hi = cstart[c + 1]
        for k in range(lo + 1, hi):
            v = perm[k]
            j = k - 1
            while j >= lo and perm[j] > v:
                perm[j + 1] = perm[j]
                j -= 1
            perm[j + 1] = v

    @cuda.jit(cache=CACHE)
    def removed(n, kept, perm, kind, flags):
        k = cuda.grid(1) + kept
        if k < n:
            if kind[perm[k]] == FLUID:
                cuda.atomic.add(flags, 1, 1)
            else:
                cuda.atomic.add(flags, 2, 1)

    @cuda.jit(cache=CACHE)
    def reorder(kept, perm, S, S0, kind, ids, with_s0, So, S0o, kindo, idso, irho, rho0,
                b_tait, tau, with_tau, tauo):
        """Gather every per-particle array into cell order (into the spare buffers), with
        the pressure from the equation of state and 1/rho for the pair loop."""
        k = cuda.grid(1)
        if k >= kept:
            return
        p = perm[k]
        for j in range(7):
            So[k, j] = S[p, j]
        So[k, 7] = tait_pressure(S[p, 6], rho0, b_tait)
        irho[k] = 1.0 / S[p, 6]
        if with_s0:
            for j in range(7):
                S0o[k, j] = S0[p, j]
        if with_tau:
            for j in range(6):
                tauo[k, j] = tau[p, j]
        kindo[k] = kind[p]
        idso[k] = ids[p]

    return zero, cells, chunk_sums, scan_sums, chunk_scan, scatter, order_cells, removed, reorder


@lru_cache(maxsize=None)
def _step_kernels():
    """Integrators, time-step inputs, bodies and damping: one thread per particle running
    scheme.py's per-particle functions, the reductions (density range, speed, non-finite
    count) by atomics."""
    dev = cuda.jit(device=True)
    predict_row, correct_row, verlet_row, damp_row, place_body_row, body_force_row = (
        dev(f.py_func) for f in (sc.predict_row, sc.correct_row, sc.verlet_row, sc.damp_row,
                                 sc.place_body_row, sc.body_force_row))
    ROW_FLUID, ROW_BAD = sc.ROW_FLUID, sc.ROW_BAD

    @cuda.jit(cache=CACHE)
    def predictor(S, S0, A, kind, n, dt, rho0):
        i = cuda.grid(1)
        if i < n:
            predict_row(S, S0, A, kind, i, dt, rho0)

    @cuda.jit(device=True)
    def _reduce(red, bad, code, rho, v2):
        if code == ROW_BAD:
            cuda.atomic.add(bad, 0, 1)
        elif code == ROW_FLUID:
            cuda.atomic.min(red, 0, rho)
            cuda.atomic.max(red, 1, rho)
            cuda.atomic.max(red, 2, v2)

    @cuda.jit(cache=CACHE)
    def corrector(S, S0, A, kind, n, dt, rho0, red, bad):
        i = cuda.grid(1)
        if i < n:
            code, rho, v2 = correct_row(S, S0, A, kind, i, dt, rho0)
            _reduce(red, bad, code, rho, v2)

    @cuda.jit(cache=CACHE)
    def verlet(S, S0, A, kind, n, dt, rho0, corrective, red, bad):
        i = cuda.grid(1)
        if i < n:
            code, rho, v2 = verlet_row(S, S0, A, kind, i, dt, rho0, corrective)
            _reduce(red, bad, code, rho, v2)

    @cuda.jit(cache=CACHE)
    def dt_inputs(A, kind, n, red, bad):
        """red[0] = max |a|^2 over fluid, red[1] = max viscdt; bad counts non-finite |a|^2."""
        i = cuda.grid(1)
        if i >= n:
            return
        cuda.atomic.max(red, 1, A[i, 4])
        if kind[i] == FLUID:
            s = A[i, 0] * A[i, 0] + A[i, 1] * A[i, 1] + A[i, 2] * A[i, 2]
            if math.isfinite(s):
                cuda.atomic.max(red, 0, s)
            else:
                cuda.atomic.add(bad, 0, 1)

    @cuda.jit(cache=CACHE)
    def set_body_motion(S, kind, ids, n, id0, pos, vel, found):
        k = cuda.grid(1)
        if k < n and kind[k] == BODY:
            place_body_row(S, ids, k, id0, pos, vel)
            cuda.atomic.add(found, 0, 1)

    @cuda.jit(cache=CACHE)
    def body_forces(A, kind, ids, n, id0, m, out, found):
        k = cuda.grid(1)
        if k < n and kind[k] == BODY:
            body_force_row(A, ids, k, id0, m, out)
            cuda.atomic.add(found, 0, 1)

    @cuda.jit(cache=CACHE)
    def damping(S, kind, n, dt, zones):
        i = cuda.grid(1)
        if i < n and kind[i] == FLUID:
            damp_row(S, i, dt, zones)

    sps_row, shift_row = dev(sc.sps_row.py_func), dev(sc.shift_row.py_func)

    @cuda.jit(cache=CACHE)
    def shifting(S, kind, sh, n, coef_h_dt, tfs, dim, max_step):
        """Particle shifting after the step's update, from the last interaction's sums."""
        i = cuda.grid(1)
        if i < n:
            shift_row(S, kind, sh, i, coef_h_dt, tfs, dim, max_step)

    @cuda.jit(cache=CACHE)
    def sps_update(tau, gv, S, kind, n, smag, blin):
        """SPS stress from the last evaluation's velocity gradient, for the next one."""
        i = cuda.grid(1)
        if i < n:
            sps_row(tau, gv, S, kind, i, smag, blin)

    return (predictor, corrector, verlet, dt_inputs, set_body_motion, body_forces, damping,
            sps_update, shifting)


@lru_cache(maxsize=None)
def _points(px, py, pz):
    """Kernels at points (one thread per point): the Shepard interpolation of the probes
    and of sample_velocity, the spreading of point forces, the first-order fit of the
    wall_pressure probe and of the mDBC walls' ghosts (scheme.interpolate,
    spread_point_forces, wall_pressure and mdbc_update on the CPU, which walk the cells in
    the same order)."""
    wendland_t3, wendland_w, wrap_cell = (_device_terms()[k] for k in (0, 8, 9))
    dev = cuda.jit(device=True)
    fit_clear, fit_add, fit_finish, mdbc_row, ghost_of = (
        dev(f.py_func) for f in (sc.fit_clear, sc.fit_add, sc.fit_finish, sc.mdbc_row,
                                 sc.ghost_of))
    PER = (bool(px), bool(py), bool(pz))
    PX, PY, PZ = PER
    FIT_NONE = sc.FIT_NONE

    @cuda.jit(device=True)
    def _cell_of(x, k, dmin, dmax, icell, ng, lg, periodic):
        """(wrapped coordinate, cell index), or (x, -1) outside a closed axis."""
        if periodic:
            x = dmin[k] + (x - dmin[k]) % lg[k]
        elif x < dmin[k] or x > dmax[k]:
            return x, -1
        return x, min(max(int((x - dmin[k]) * icell[k]), 0), ng[k] - 1)

    def walk_for(mode):
        """The walk over the fluid neighbours of the point (px0, py0, pz0), for one use, a
        compile-time constant:
        "sums" returns sum w, sum w P, sum w v (w = W m / rho); "spread" adds F_j w scale
        to each neighbour's acceleration; "fit" adds each neighbour to the fit's sums in
        M, rhs, res (scheme.fit_add) of the field in column col."""
        SPREAD, FIT = mode == "spread", mode == "fit"

        @cuda.jit(device=True)
        def walk(px0, py0, pz0, j, S, kind, cstart, ng, lg, dmin, dmax, icell, par, forces, A,
                 scale, M, rhs, res, col, two_d):
            nx = ng[0]
            ny = ng[1]
            nz = ng[2]
            four_h2 = par[P_FOUR_H2]
            inv_h = par[P_INV_H]
            alpha = par[P_WALPHA]
            c_grad = par[P_CGRAD]
            m = par[P_MASS]
            x, ix = _cell_of(px0, 0, dmin, dmax, icell, ng, lg, PX)
            y, iy = _cell_of(py0, 1, dmin, dmax, icell, ng, lg, PY)
            z, iz = _cell_of(pz0, 2, dmin, dmax, icell, ng, lg, PZ)
            sw = 0.0
            sp = 0.0
            svx = 0.0
            svy = 0.0
            svz = 0.0
            if ix < 0 or iy < 0 or iz < 0:
                return sw, sp, svx, svy, svz
            for oz in range(-REACH, REACH + 1):
                cz, shz = wrap_cell(iz + oz, nz, PZ, lg[2])
                if cz < 0:
                    continue
                for oy in range(-REACH, REACH + 1):
                    cy, shy = wrap_cell(iy + oy, ny, PY, lg[1])
                    if cy < 0:
                        continue
                    for ox in range(-REACH, REACH + 1):
                        cx, shx = wrap_cell(ix + ox, nx, PX, lg[0])
                        if cx < 0:
                            continue
                        c = cx + nx * (cy + ny * cz)
                        for b in range(cstart[c], cstart[c + 1]):
                            if kind[b] != FLUID:
                                continue
                            ddx = x - S[b, 0] + shx
                            ddy = y - S[b, 1] + shy
                            ddz = z - S[b, 2] + shz
                            r2 = ddx * ddx + ddy * ddy + ddz * ddz
                            if r2 >= four_h2:
                                continue
                            r = math.sqrt(r2)
                            w = wendland_w(r * inv_h, alpha) * m / S[b, 6]
                            if SPREAD:
                                f = w * scale
                                cuda.atomic.add(A, (b, 0), forces[j, 0] * f)
                                cuda.atomic.add(A, (b, 1), forces[j, 1] * f)
                                cuda.atomic.add(A, (b, 2), forces[j, 2] * f)
                            elif FIT:
                                f = c_grad * wendland_t3(r * inv_h) * m / S[b, 6]
                                fit_add(M, rhs, res, w, f, ddx, ddy, ddz, S[b, col], S[b, 3],
                                        S[b, 4], S[b, 5], two_d)
                            else:
                                sw += w
                                sp += w * S[b, 7]
                                svx += w * S[b, 3]
                                svy += w * S[b, 4]
                                svz += w * S[b, 5]
            return sw, sp, svx, svy, svz
        return walk

    sums, spread_walk, fit_walk = walk_for("sums"), walk_for("spread"), walk_for("fit")

    @cuda.jit(cache=CACHE)
    def interpolate(points, S, kind, cstart, ng, lg, dmin, dmax, icell, par, out):
        """out[j] = (fluid volume fraction, P, vx, vy, vz); NaN where no fluid."""
        j = cuda.grid(1)
        if j >= points.shape[0]:
            return
        sw, sp, svx, svy, svz = sums(points[j, 0], points[j, 1], points[j, 2], j, S, kind,
                                     cstart, ng, lg, dmin, dmax, icell, par, out, out, 0.0,
                                     out, out, out, 0, False)
        out[j, 0] = sw
        if sw > 0.0:
            out[j, 1] = sp / sw
            out[j, 2] = svx / sw
            out[j, 3] = svy / sw
            out[j, 4] = svz / sw
        else:
            for c in range(1, 5):
                out[j, c] = math.nan

    @cuda.jit(cache=CACHE)
    def spread(points, forces, S, kind, cstart, ng, lg, dmin, dmax, icell, par, A, dry):
        """Each point's force over its fluid neighbours, Shepard-weighted: momentum sum F
        per second exactly (to the atomics' order of addition); dry[0] counts the points
        with no fluid in reach."""
        j = cuda.grid(1)
        if j >= points.shape[0]:
            return
        sw = sums(points[j, 0], points[j, 1], points[j, 2], j, S, kind, cstart, ng, lg, dmin,
                  dmax, icell, par, forces, A, 0.0, A, A, A, 0, False)[0]
        if not sw > 0.0:
            cuda.atomic.add(dry, 0, 1)
            return
        spread_walk(points[j, 0], points[j, 1], points[j, 2], j, S, kind, cstart, ng, lg, dmin,
                    dmax, icell, par, forces, A, 1.0 / (sw * par[P_MASS]), A, A, A, 0, False)

    @cuda.jit(cache=CACHE)
    def wall_fit(points, S, kind, cstart, ng, lg, dmin, dmax, icell, par, two_d, out):
        """out[j] = the first-order fit of the fluid's pressure at point j (a sensor on a
        wall face; scheme.wall_pressure); NaN where no fluid is in reach."""
        j = cuda.grid(1)
        if j >= points.shape[0]:
            return
        M = cuda.local.array((6, 4), np.float64)
        rhs = cuda.local.array(4, np.float64)
        res = cuda.local.array(8, np.float64)
        fit_clear(M, rhs, res)
        fit_walk(points[j, 0], points[j, 1], points[j, 2], j, S, kind, cstart, ng, lg, dmin,
                 dmax, icell, par, points, points, 0.0, M, rhs, res, 7, two_d)
        how = fit_finish(M, rhs, res, two_d)
        out[j] = res[0] if how != FIT_NONE else math.nan

    @cuda.jit(cache=CACHE)
    def mdbc(n, S, irho, kind, ids, gnor, cstart, ng, lg, dmin, dmax, icell, par, two_d, slip):
        """Modified dynamic boundaries (scheme.mdbc_update): each boundary particle with a
        ghost offset takes its density (and, on fixed walls, its slip velocity) from the fit
        of the fluid's density at its ghost. A thread per particle; each writes its own row
        and reads fluid rows only; 1/rho, which the binning stored, is renewed with rho."""
        k = cuda.grid(1)
        if k >= n:
            return
        has, gx, gy, gz = ghost_of(kind, ids, gnor, k)
        if not has:
            return
        kk = kind[k]
        M = cuda.local.array((6, 4), np.float64)
        rhs = cuda.local.array(4, np.float64)
        res = cuda.local.array(8, np.float64)
        fit_clear(M, rhs, res)
        fit_walk(S[k, 0] + gx, S[k, 1] + gy, S[k, 2] + gz, k, S, kind, cstart, ng, lg, dmin,
                 dmax, icell, par, S, S, 0.0, M, rhs, res, 6, two_d)
        how = fit_finish(M, rhs, res, two_d)
        mdbc_row(S, k, kk, how, res, gx, gy, gz, par[P_RHO0], par[P_B], slip)
        irho[k] = 1.0 / S[k, 6]

    return interpolate, spread, wall_fit, mdbc


@lru_cache(maxsize=None)
def _sums_over_particles():
    """Sums and extremes over the particles, one thread each: the energy_flux probe (each
    adds its share, scheme.energy_flux_row) and the fluid's extent."""
    energy_flux_row = cuda.jit(device=True)(sc.energy_flux_row.py_func)

    @cuda.jit(cache=CACHE)
    def energy_flux(S, kind, n, x0, reach, length, mass, gx, gz, z_s, out, counted):
        i = cuda.grid(1)
        if i >= n:
            return
        near, share = energy_flux_row(S, kind, i, x0, reach, length, mass, gx, gz, z_s)
        if near:
            cuda.atomic.add(out, 0, share)
            cuda.atomic.add(counted, 0, 1)

    @cuda.jit(cache=CACHE)
    def extent(S, kind, n, out):
        """out[k] = max over fluid of coordinate k (out starts at -inf)."""
        i = cuda.grid(1)
        if i < n and kind[i] == FLUID:
            for k in range(3):
                cuda.atomic.max(out, k, S[i, k])

    return energy_flux, extent


@lru_cache(maxsize=None)
def _relax_kernel():
    """The wave cell's relaxation zone: one thread per particle (wave_cell.relax_weight and
    relax_apply, the stream-function series evaluated on the device)."""
    dev = cuda.jit(device=True)
    relax_weight, relax_apply = dev(wc.relax_weight.py_func), dev(wc.relax_apply.py_func)
    MAXT = wc.RELAX_MAX_TERMS
    MAXE = MAXT + 1          # (a local array's size must be a constant, not an expression)

    @cuda.jit(cache=CACHE)
    def relax(S, kind, n, x0, half, rate_dt, length, t, e, b, den, kd, ubar, k, crest_x,
              celerity, depth, sqrt_gd):
        i = cuda.grid(1)
        if i >= n:
            return
        w = relax_weight(S, kind, i, x0, half, rate_dt, length)
        if w > 0.0:
            # the series' coefficients in the thread's own arrays: relax_apply calls
            # stream_function's compiled functions, which the simulator (running this as
            # Python) can only hand host arrays
            el = cuda.local.array(MAXE, np.float64)
            bl = cuda.local.array(MAXT, np.float64)
            dl = cuda.local.array(MAXT, np.float64)
            ne = e.shape[0]
            nt = b.shape[0]
            for j in range(ne):
                el[j] = e[j]
            for j in range(nt):
                bl[j] = b[j]
                dl[j] = den[j]
            relax_apply(S, i, w, t, el[:ne], bl[:nt], dl[:nt], kd, ubar, k, crest_x,
                        celerity, depth, sqrt_gd)

    return relax


class CudaStep:
    """Device arrays of one solver and the calls of its step, each the GPU twin of a CPU
    kernel in scheme.py (same arguments where it makes sense, same results)."""

    def __init__(self, features, n, ncells, par, dmin, dmax, icell, ng, lg, periodic,
                 n_bodies, damping_zones, ghosts=None, slip=0, wave=None):
        """ghosts: the mDBC ghost offsets by particle id [n, 3] (FluidSolver._gnor), or None
        without mDBC walls; slip: scheme.SLIP_* for the fixed mDBC walls; wave: the
        relaxation zone's StreamFunctionWave.series(), or None without one."""
        px, py, pz = (bool(p) for p in periodic)
        self.features = features
        self._interact = _interaction(features.dim, features.visc, features.ddt, px, py, pz,
                                      features.bodies, features.body_dynamic, features.shift)
        self._bin = _binning(px, py, pz)
        (self._predictor, self._corrector, self._verlet, self._dt_inputs,
         self._set_body_motion, self._body_forces, self._damping,
         self._sps_update, self._shifting) = _step_kernels()
        self._interpolate, self._spread, self._wall_fit, self._mdbc = _points(px, py, pz)
        self._energy_flux, self._extent = _sums_over_particles()
        self.sps = features.visc == VISC_LAMINAR_SPS
        self.two_d = features.dim == 2
        self.smag, self.blin = float(par[P_SMAG]), float(par[P_BLIN])
        self.ncells = int(ncells)
        self.rho0 = float(par[P_RHO0])
        self.b_tait = float(par[P_B])
        self.mass = float(par[P_MASS])
        todev = cuda.to_device
        self.par = todev(np.ascontiguousarray(par, float))
        self.dmin, self.dmax = todev(np.asarray(dmin, float)), todev(np.asarray(dmax, float))
        self.icell, self.lg = todev(np.asarray(icell, float)), todev(np.asarray(lg, float))
        self.ng = todev(np.asarray(ng, np.int64))
        self.S = cuda.device_array((n, 8))
        self.S0 = cuda.device_array((n, 7))
        self.A = cuda.device_array((n, 5))
        self.kind = cuda.device_array(n, np.int8)
        self.ids = cuda.device_array(n, np.int64)
        # the spare buffers the binning gathers into (then swapped with the live ones)
        self._So = cuda.device_array((n, 8))
        self._S0o = cuda.device_array((n, 7))
        self._kindo = cuda.device_array(n, np.int8)
        self._idso = cuda.device_array(n, np.int64)
        self.irho = cuda.device_array(n)
        nt = n if self.sps else 1
        self.tau = cuda.device_array((nt, 6))
        self.tau.copy_to_device(np.zeros((nt, 6)))
        self._tauo = cuda.device_array((nt, 6))
        self.gv = cuda.device_array((nt, 6))
        self.sh = cuda.device_array((n if features.shift else 1, 4))   # grad C, div r
        self.cell = cuda.device_array(n, np.int64)
        self.perm = cuda.device_array(n, np.int64)
        m = self.ncells + 1                       # the cells and the "removed" bin
        self.counts = cuda.device_array(m, np.int64)
        self.fill = cuda.device_array(m, np.int64)
        self.cstart = cuda.device_array(m + 1, np.int64)
        self._chunk = max(1, -(-m // SCAN_CHUNKS))
        self._nchunks = -(-m // self._chunk)
        self._sums = cuda.device_array(self._nchunks, np.int64)
        self.flags = cuda.device_array(3, np.int64)
        self.red = cuda.device_array(3)
        self.bad = cuda.device_array(1, np.int64)
        self.found = cuda.device_array(1, np.int64)
        self.body_pos = cuda.device_array((max(n_bodies, 1), 3))
        self.body_vel = cuda.device_array((max(n_bodies, 1), 3))
        self.body_force = cuda.to_device(np.zeros((max(n_bodies, 1), 3)))
        self.zones = None if damping_zones is None else todev(np.asarray(damping_zones, float))
        self.gnor = None if ghosts is None else todev(np.ascontiguousarray(ghosts, float))
        self.slip = int(slip)
        self.wave = None
        if wave is not None:
            if len(wave["b"]) > wc.RELAX_MAX_TERMS:
                raise ValueError(f"{len(wave['b'])} Fourier terms: the relaxation kernel holds "
                                 f"{wc.RELAX_MAX_TERMS}")
            self._relax = _relax_kernel()
            self.wave = [todev(wave[key]) if isinstance(wave[key], np.ndarray)
                         else float(wave[key]) for key in wc.SERIES_ARGS]

    # -------------------------------------------------------------- host <-> device
    def upload(self, S, S0, kind, ids, n, tau=None):
        pairs = [(self.S, S), (self.S0, S0), (self.kind, kind), (self.ids, ids)]
        if self.sps and tau is not None:
            pairs.append((self.tau, tau))
        for dst, src in pairs:
            if n:
                dst[:n].copy_to_device(np.ascontiguousarray(src[:n]))

    def download(self, S, S0, kind, ids, cstart, n, tau=None):
        """The particle arrays into the host mirrors (and the cell starts, for the host's
        probes)."""
        if n:
            S[:n] = self.S[:n].copy_to_host()
            S0[:n] = self.S0[:n].copy_to_host()
            kind[:n] = self.kind[:n].copy_to_host()
            ids[:n] = self.ids[:n].copy_to_host()
            if self.sps and tau is not None:
                tau[:n] = self.tau[:n].copy_to_host()
        cstart[:self.ncells + 2] = self.cstart.copy_to_host()

    def forces(self, n):
        """A [n, 5] on the host (tests and diagnostics)."""
        return self.A[:n].copy_to_host()

    # -------------------------------------------------------------- the step's parts
    def bin(self, n, with_s0):
        """The CPU's bin_sort: returns (n_kept, fluid_removed, boundary_removed, non_finite)."""
        zero, cells, chunk_sums, scan_sums, chunk_scan, scatter, order_cells, removed, \
            reorder = self._bin
        m = self.ncells + 1
        zero[_blocks(m), THREADS](self.counts, m)
        zero[_blocks(3), THREADS](self.flags, 3)
        cells[_blocks(n), THREADS](n, self.S, self.dmin, self.dmax, self.icell, self.ng,
                                   self.lg, self.cell, self.counts, self.flags)
        chunk_sums[_blocks(self._nchunks), THREADS](self.counts, m, self._chunk, self._sums)
        scan_sums[1, 1](self._sums, self._nchunks)
        chunk_scan[_blocks(self._nchunks), THREADS](self.counts, m, self._chunk, self._sums,
                                                    self.cstart, self.fill)
        scatter[_blocks(n), THREADS](n, self.cell, self.fill, self.perm)
        order_cells[_blocks(m), THREADS](m, self.cstart, self.perm)
        kept = int(self.cstart[self.ncells:self.ncells + 1].copy_to_host()[0])
        # launched even with nothing to do, so that the warm-up compiles them
        removed[_blocks(n - kept), THREADS](n, kept, self.perm, self.kind, self.flags)
        reorder[_blocks(kept), THREADS](kept, self.perm, self.S, self.S0, self.kind,
                                        self.ids, bool(with_s0), self._So, self._S0o,
                                        self._kindo, self._idso, self.irho, self.rho0,
                                        self.b_tait, self.tau, self.sps, self._tauo)
        self.S, self._So = self._So, self.S
        if self.sps:
            self.tau, self._tauo = self._tauo, self.tau
        self.kind, self._kindo = self._kindo, self.kind
        self.ids, self._idso = self._idso, self.ids
        if with_s0:
            self.S0, self._S0o = self._S0o, self.S0
        flags = self.flags.copy_to_host()
        return kept, int(flags[1]), int(flags[2]), int(flags[0])

    def set_ghosts(self, start, rows):
        """mDBC ghost offsets [m, 3] of the particles with ids start .. start + m - 1 (an
        envelope's, which move with it)."""
        if len(rows):
            self.gnor[start:start + len(rows)].copy_to_device(np.ascontiguousarray(rows, float))

    def interact(self, n):
        if self.gnor is not None:   # mDBC walls first, from the fluid they see now
            self._mdbc[_blocks(n), THREADS](n, self.S, self.irho, self.kind, self.ids,
                                            self.gnor, self.cstart, self.ng, self.lg,
                                            self.dmin, self.dmax, self.icell, self.par,
                                            self.two_d, self.slip)
        self._interact[_blocks(n), THREADS](n, self.S, self.irho, self.kind, self.cstart,
                                            self.ng, self.lg, self.dmin, self.icell, self.par,
                                            self.A, self.tau, self.gv, self.sh)
        if self.sps:
            self._sps_update[_blocks(n), THREADS](self.tau, self.gv, self.S, self.kind, n,
                                                  self.smag, self.blin)

    def interpolate(self, points):
        """[m, 5] (fluid fraction, P, vx, vy, vz) at points [m, 3]; only these cross."""
        pts = cuda.to_device(np.ascontiguousarray(points, float))
        out = cuda.device_array((max(len(points), 1), 5))
        self._interpolate[_blocks(len(points)), THREADS](pts, self.S, self.kind, self.cstart,
                                                         self.ng, self.lg, self.dmin,
                                                         self.dmax, self.icell, self.par, out)
        return out.copy_to_host()[:len(points)]

    def wall_pressure(self, points):
        """[m] the wall_pressure probe's fit at points [m, 3]; only these cross."""
        pts = cuda.to_device(np.ascontiguousarray(points, float))
        out = cuda.device_array(max(len(points), 1))
        self._wall_fit[_blocks(len(points)), THREADS](pts, self.S, self.kind, self.cstart,
                                                      self.ng, self.lg, self.dmin, self.dmax,
                                                      self.icell, self.par, self.two_d, out)
        return out.copy_to_host()[:len(points)]

    def energy_flux(self, n, x0, reach, length, mass, gx, gz, z_s):
        """The energy_flux probe at x0 [W/m] (FluidSolver._energy_flux); NaN with no fluid
        within reach. Summed by atomics, so equal to the CPU's up to the order of addition."""
        out = cuda.to_device(np.zeros(1))
        counted = cuda.to_device(np.zeros(1, np.int64))
        self._energy_flux[_blocks(n), THREADS](self.S, self.kind, n, x0, reach, length, mass,
                                               gx, gz, z_s, out, counted)
        return float(out.copy_to_host()[0]) if int(counted.copy_to_host()[0]) else math.nan

    def fluid_extent(self, n):
        """[3] the largest coordinates of the fluid (-inf with none); only these cross."""
        out = cuda.to_device(np.full(3, -np.inf))
        self._extent[_blocks(n), THREADS](self.S, self.kind, n, out)
        return out.copy_to_host()

    def spread_point_forces(self, points, forces):
        """Adds the point forces to the accelerations; returns the points with no fluid."""
        pts = cuda.to_device(np.ascontiguousarray(points, float))
        f = cuda.to_device(np.ascontiguousarray(forces, float))
        self.found.copy_to_device(np.zeros(1, np.int64))
        self._spread[_blocks(len(points)), THREADS](pts, f, self.S, self.kind, self.cstart,
                                                    self.ng, self.lg, self.dmin, self.dmax,
                                                    self.icell, self.par, self.A, self.found)
        return int(self.found.copy_to_host()[0])

    def predictor(self, n, dt):
        self._predictor[_blocks(n), THREADS](self.S, self.S0, self.A, self.kind, n, dt,
                                             self.rho0)

    def _reset_reductions(self):
        self.red.copy_to_device(np.array([np.inf, -np.inf, 0.0]))
        self.bad.copy_to_device(np.zeros(1, np.int64))

    def _reductions(self):
        r = self.red.copy_to_host()
        return float(r[0]), float(r[1]), float(r[2]), int(self.bad.copy_to_host()[0])

    def corrector(self, n, dt):
        """(fluid rho min, fluid rho max, max fluid speed^2, non-finite count), as the CPU's."""
        self._reset_reductions()
        self._corrector[_blocks(n), THREADS](self.S, self.S0, self.A, self.kind, n, dt,
                                             self.rho0, self.red, self.bad)
        return self._reductions()

    def verlet(self, n, dt, corrective):
        self._reset_reductions()
        self._verlet[_blocks(n), THREADS](self.S, self.S0, self.A, self.kind, n, dt, self.rho0,
                                          bool(corrective), self.red, self.bad)
        return self._reductions()

    def dt_inputs(self, n):
        """(max |a|^2 over fluid, max viscdt): NaN for |a|^2 when one is not finite."""
        self.red.copy_to_device(np.zeros(3))
        self.bad.copy_to_device(np.zeros(1, np.int64))
        self._dt_inputs[_blocks(n), THREADS](self.A, self.kind, n, self.red, self.bad)
        r = self.red.copy_to_host()
        a2 = math.nan if self.bad.copy_to_host()[0] else float(r[0])
        return a2, float(r[1])

    def set_body_motion(self, n, id0, pos, vel):
        """Returns the number of body particles found (as the CPU kernel)."""
        self.body_pos.copy_to_device(np.ascontiguousarray(pos, float))
        self.body_vel.copy_to_device(np.ascontiguousarray(vel, float))
        self.found.copy_to_device(np.zeros(1, np.int64))
        self._set_body_motion[_blocks(n), THREADS](self.S, self.kind, self.ids, n, id0,
                                                   self.body_pos, self.body_vel, self.found)
        return int(self.found.copy_to_host()[0])

    def body_forces(self, n, id0, out):
        self.found.copy_to_device(np.zeros(1, np.int64))
        self._body_forces[_blocks(n), THREADS](self.A, self.kind, self.ids, n, id0, self.mass,
                                               self.body_force, self.found)
        out[:] = self.body_force[:len(out)].copy_to_host()
        return int(self.found.copy_to_host()[0])

    def damping(self, n, dt):
        self._damping[_blocks(n), THREADS](self.S, self.kind, n, dt, self.zones)

    def relax(self, n, x0, half, rate_dt, length, t):
        """The wave cell's relaxation zone towards the wave at time t."""
        self._relax[_blocks(n), THREADS](self.S, self.kind, n, x0, half, rate_dt, length, t,
                                         *self.wave)

    def shifting(self, n, coef_h_dt, tfs, dim, max_step):
        self._shifting[_blocks(n), THREADS](self.S, self.kind, self.sh, n, coef_h_dt, tfs, dim,
                                            max_step)

    def synchronize(self):
        cuda.synchronize()

    def memory_bytes(self) -> int:
        """Bytes of device memory this step holds (every device array it allocated; the
        kernels' code and Numba's own buffers are not counted)."""
        return int(sum(v.nbytes for v in vars(self).values() if hasattr(v, "copy_to_host")))


def compile_ptx(features, periodic, cc=(9, 0)) -> dict:
    """Compile every kernel of one feature set to PTX for compute capability cc, with the
    argument types CudaStep launches them with; needs no GPU (numba-cuda's NVVM, from the
    nvidia-cuda-nvcc-cu12 and nvidia-cuda-nvrtc-cu12 wheels) and not the simulator.
    Returns {kernel: PTX size in bytes}; raises what the compiler raises."""
    from numba import types as nt
    i8, f8, b1 = nt.int64, nt.float64, nt.boolean
    v_f8, m_f8 = nt.Array(f8, 1, "C"), nt.Array(f8, 2, "C")
    v_i8, v_k = nt.Array(i8, 1, "C"), nt.Array(nt.int8, 1, "C")
    px, py, pz = (bool(p) for p in periodic)
    interact = _interaction(features.dim, features.visc, features.ddt, px, py, pz,
                            features.bodies, features.body_dynamic, features.shift)
    zero, cells, chunk_sums, scan_sums, chunk_scan, scatter, order_cells, removed, reorder = \
        _binning(px, py, pz)
    predictor, corrector, verlet, dt_inputs, set_body_motion, body_forces, damping, \
        sps_update, shifting = _step_kernels()
    interpolate, spread, wall_fit, mdbc = _points(px, py, pz)
    sigs = {
        "interact": (interact, (i8, m_f8, v_f8, v_k, v_i8, v_i8, v_f8, v_f8, v_f8, v_f8, m_f8,
                                m_f8, m_f8, m_f8)),
        "zero": (zero, (v_i8, i8)),
        "cells": (cells, (i8, m_f8, v_f8, v_f8, v_f8, v_i8, v_f8, v_i8, v_i8, v_i8)),
        "chunk_sums": (chunk_sums, (v_i8, i8, i8, v_i8)),
        "scan_sums": (scan_sums, (v_i8, i8)),
        "chunk_scan": (chunk_scan, (v_i8, i8, i8, v_i8, v_i8, v_i8)),
        "scatter": (scatter, (i8, v_i8, v_i8, v_i8)),
        "order_cells": (order_cells, (i8, v_i8, v_i8)),
        "removed": (removed, (i8, i8, v_i8, v_k, v_i8)),
        "reorder": (reorder, (i8, v_i8, m_f8, m_f8, v_k, v_i8, b1, m_f8, m_f8, v_k, v_i8,
                              v_f8, f8, f8, m_f8, b1, m_f8)),
        "predictor": (predictor, (m_f8, m_f8, m_f8, v_k, i8, f8, f8)),
        "corrector": (corrector, (m_f8, m_f8, m_f8, v_k, i8, f8, f8, v_f8, v_i8)),
        "verlet": (verlet, (m_f8, m_f8, m_f8, v_k, i8, f8, f8, b1, v_f8, v_i8)),
        "dt_inputs": (dt_inputs, (m_f8, v_k, i8, v_f8, v_i8)),
        "set_body_motion": (set_body_motion, (m_f8, v_k, v_i8, i8, i8, m_f8, m_f8, v_i8)),
        "body_forces": (body_forces, (m_f8, v_k, v_i8, i8, i8, f8, m_f8, v_i8)),
        "damping": (damping, (m_f8, v_k, i8, f8, m_f8)),
        "sps_update": (sps_update, (m_f8, m_f8, m_f8, v_k, i8, f8, f8)),
        "shifting": (shifting, (m_f8, v_k, m_f8, i8, f8, f8, f8, f8)),
        "interpolate": (interpolate, (m_f8, m_f8, v_k, v_i8, v_i8, v_f8, v_f8, v_f8, v_f8,
                                      v_f8, m_f8)),
        "spread": (spread, (m_f8, m_f8, m_f8, v_k, v_i8, v_i8, v_f8, v_f8, v_f8, v_f8, v_f8,
                            m_f8, v_i8)),
        "wall_fit": (wall_fit, (m_f8, m_f8, v_k, v_i8, v_i8, v_f8, v_f8, v_f8, v_f8, v_f8, b1,
                                v_f8)),
        "mdbc": (mdbc, (i8, m_f8, v_f8, v_k, v_i8, m_f8, v_i8, v_i8, v_f8, v_f8, v_f8, v_f8, v_f8, b1,
                        i8)),
        "energy_flux": (_sums_over_particles()[0], (m_f8, v_k, i8, f8, f8, f8, f8, f8, f8, f8,
                                                    v_f8, v_i8)),
        "extent": (_sums_over_particles()[1], (m_f8, v_k, i8, v_f8)),
        "relax": (_relax_kernel(), (m_f8, v_k, i8, f8, f8, f8, f8, f8, v_f8, v_f8, v_f8, f8, f8,
                                    f8, f8, f8, f8, f8)),
    }
    # numba-cuda asks the current device for its compute capability when a kernel calls a
    # device function; with no GPU there is none, so the check answers for it
    from unittest import mock
    from numba.cuda import dispatcher

    class _Device:
        compute_capability = tuple(cc)

    out = {}
    with mock.patch.object(dispatcher, "get_current_device", lambda: _Device()):
        for name, (kernel, args) in sigs.items():
            ptx, _ = cuda.compile_ptx(kernel.py_func, nt.void(*args), cc=cc)
            out[name] = len(ptx)
    return out
