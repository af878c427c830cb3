"""A cluster-pair pair loop (GROMACS' scheme) against the shipped one: a measurement (issue 17).

    python benchmarks/bench_cluster_pairs.py [--rounds 7] [--width 2.0] [--out benchmarks/results]

The question: the shipped pair loop is scalar, and three in four of the candidates it tests
lie beyond 2h (docs/fluid.md, Performance). GROMACS groups particles into clusters of four
and walks a list of cluster pairs whose bounding boxes are within the cut-off, so that the
inner loop is a fixed run of four j particles the compiler can turn into vector code. Would
that scheme, written in Numba, make this machine's pair loop faster, and by how much?

What it runs: the 3-D DualSPHysics dam break (benchmarks/bench_sph.py, 173,675 particles)
after 3 steps of the shipped solver, binned as the solver bins it. The shipped pair loop
(`FluidSolver._interact`, one thread) gives the reference results and the baseline time.
The same particles are then ordered for clusters: columns `--width` dp wide in x and y,
sorted by z within each column, every four consecutive particles of a column one cluster
(columns padded to a multiple of four with still particles far away, whose pairs are all
beyond 2h). A half list of cluster pairs (ci <= cj, boxes within 2h; within its own cluster
a particle pairs only with the ones after it) is built each evaluation, and timed apart.
The pair loops below walk it, all with the shipped fluid-fluid and fluid-wall terms
(Wendland gradient, continuity with Fourtakas diffusion, pressure gradient, artificial
viscosity with the wall factor, the largest |v.r|/(r^2+eta^2) for the time step; walls get no
acceleration, wall-wall pairs nothing), each pair once, both particles updated:
- `scalar`: the shipped loop's form over the cluster list (walked as the runs below: the
  same pairs in the same order): a branch at the distance test.
- `runs`: branch-free (far pairs masked to zero) in place: each i particle walks the runs of
  consecutive j clusters of its cluster's list (a column's clusters, z-sorted, come
  together, so a run is one contiguous range of slots) and stores the j sums as it goes.
  `runs 2-D`: the same with the fields in one 2-D array and the sums in another.
- `packed`: for each cluster ci, the j clusters of its list copied into contiguous buffers
  (one per field) and their sums zeroed; then each of ci's four particles runs one
  branch-free loop over all those lanes, which LLVM vectorises; then the buffers' sums are
  added back to the j particles. float64. `packed float32`: the same source compiled for
  float32 arrays (every constant in the arrays' type; positions relative to the domain's
  corner).
- `packed by runs`: as `packed`, the copies and the adding back done run by run and field by
  field, each a plain loop over contiguous slots (float64 and float32).
- `packing only`, `packing by runs only`: the copies and the adding back without the pair
  terms: what the data movement costs.
(A loop over each j cluster's four lanes in place is not vectorised: LLVM needs run-time
alias checks between the arrays read and written, and it adds none to a loop of four
iterations; Numba's njit has no option to declare arrays unaliased.)

Each loop's results are checked against the shipped loop's (largest difference over the
field's largest magnitude; ax ay az and drho/dt); the packed builds' machine code is counted
for packed (ymm) arithmetic, to show they vectorised. Timing: the shipped loop and the
cluster loops interleaved, `--rounds` rounds, one thread; the median of each and of the
per-round ratios shipped/loop (range). Writes <out>/cluster_pairs.md and .json.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import time
from pathlib import Path

import numba as nb
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

C = 4            # particles per cluster (four float64 lanes of AVX2)
FAR = 1.0e3      # m: where the padding particles sit, beyond every 2h


@nb.njit(cache=True)
def build_clusters(pos, w, lo):
    """Order the particles for clusters: columns w x w in x-y, z-sorted within each, each
    column padded to a multiple of C. Returns slot -> particle (-1 for padding), the column
    grid, each column's first cluster, the clusters' boxes and columns."""
    n = pos.shape[0]
    ncx = int((pos[:, 0].max() - lo[0]) / w) + 1
    ncy = int((pos[:, 1].max() - lo[1]) / w) + 1
    col = np.empty(n, np.int64)
    for i in range(n):
        col[i] = int((pos[i, 0] - lo[0]) / w) * ncy + int((pos[i, 1] - lo[1]) / w)
    ncol = ncx * ncy
    cnt = np.zeros(ncol, np.int64)
    for i in range(n):
        cnt[col[i]] += 1
    cstart = np.zeros(ncol + 1, np.int64)
    for c in range(ncol):
        cstart[c + 1] = cstart[c] + (cnt[c] + C - 1) // C
    nc = cstart[ncol]
    zmin = pos[:, 2].min()
    zspan = pos[:, 2].max() - zmin + 1e-9
    order = np.argsort(col.astype(np.float64) + (pos[:, 2] - zmin) / zspan * 0.999)
    perm = -np.ones(nc * C, np.int64)
    fill = np.zeros(ncol, np.int64)
    for k in range(n):
        i = order[k]
        perm[cstart[col[i]] * C + fill[col[i]]] = i
        fill[col[i]] += 1
    box = np.empty((nc, 6))
    ccol = np.empty(nc, np.int64)
    for c in range(ncol):
        for q in range(cstart[c], cstart[c + 1]):
            ccol[q] = c
            for d in range(3):
                box[q, 2 * d] = 1e30
                box[q, 2 * d + 1] = -1e30
            for lane in range(C):
                i = perm[q * C + lane]
                if i >= 0:
                    for d in range(3):
                        box[q, 2 * d] = min(box[q, 2 * d], pos[i, d])
                        box[q, 2 * d + 1] = max(box[q, 2 * d + 1], pos[i, d])
    return perm, ncx, ncy, cstart, box, ccol


@nb.njit(cache=True)
def build_pairs(ncx, ncy, cstart, box, ccol, w, R):
    """The half list of cluster pairs (ci <= cj) whose boxes are within R, as CSR."""
    nc = box.shape[0]
    reach = int(R / w) + 1
    lj = np.empty(nc * 64, np.int32)
    ls = np.zeros(nc + 1, np.int64)
    m = 0
    for ci in range(nc):
        cx = ccol[ci] // ncy
        cy = ccol[ci] % ncy
        for dx in range(0, reach + 1):
            x = cx + dx
            if x >= ncx:
                break
            for dy in range(-reach, reach + 1):
                y = cy + dy
                if y < 0 or y >= ncy or (dx == 0 and dy < 0):
                    continue
                c2 = x * ncy + y
                for cj in range(cstart[c2], cstart[c2 + 1]):
                    if cj < ci:
                        continue
                    gx = max(0.0, max(box[cj, 0] - box[ci, 1], box[ci, 0] - box[cj, 1]))
                    gy = max(0.0, max(box[cj, 2] - box[ci, 3], box[ci, 2] - box[cj, 3]))
                    gz = max(0.0, max(box[cj, 4] - box[ci, 5], box[ci, 4] - box[cj, 5]))
                    if gz > R and box[cj, 4] > box[ci, 5]:
                        break   # z-sorted: the rest of the column lies higher still
                    if gx * gx + gy * gy + gz * gz < R * R:
                        if m == lj.shape[0]:
                            grown = np.empty(2 * m, np.int32)
                            grown[:m] = lj
                            lj = grown
                        lj[m] = cj
                        m += 1
        ls[ci + 1] = m
    return ls, lj[:m]


# The pair loops are compiled in every run (cache=False, about 3 s each, reported apart): a
# build loaded from Numba's cache has no machine code to count the vector instructions in.
# k = (4h^2, 1/h, eta^2, 2 delta h cs, 2 alpha h cs, Fourtakas' hydrostatic factor along z,
#      wall viscosity factor, 0, 1/2, 1), a tuple of the arrays' type: the terms below restate
# the shipped ones (physics.py) with every constant in that type, so that the float32 build
# holds no double arithmetic (physics.py's literals are doubles).
BRANCHY = {"contract", "arcp", "nsz"}
MASKED = BRANCHY | {"reassoc"}    # the vectorised loops' sums are reductions


@nb.njit(inline="always")
def lane(near, r2, dx, dy, dz, dvx, dvy, dvz, rhoa, rhob, pa, pb, irhoa, irhob, fla, flb, k):
    """The pair terms of one pair (zero unless near): the force on a without m c_grad (b
    gets minus it where b is fluid), each side's density rate, and |v.r|/(r^2+eta^2)."""
    four_h2, inv_h, eta2, khcs, ah2, hyd, bfac, zero, half, one = k
    both = fla * flb
    t = one - half * (np.sqrt(r2) * inv_h)
    t3 = t * t * t * (fla + flb - both) if near else zero   # wall-wall pairs: nothing
    grx = t3 * dx
    gry = t3 * dy
    grz = t3 * dz
    rdotgw = t3 * r2
    r2e = r2 + eta2
    rho_sum = rhoa + rhob
    d_inv = one / (r2e * rho_sum)
    inv_r2e = d_inv * rho_sum
    inv_rho_sum = d_inv * r2e
    vdotr = dvx * dx + dvy * dy + dvz * dz
    vdotgw = dvx * grx + dvy * gry + dvz * grz
    dd = both * (khcs * ((rhoa - rhob) + hyd * dz) * rdotgw * inv_r2e)
    vf = bfac + (one - bfac) * both
    pv = vf * ah2 * vdotr * inv_r2e * inv_rho_sum if vdotr < zero else zero
    pf = pv - (pa + pb) * irhoa * irhob
    w = abs(vdotr) * inv_r2e if t3 != zero else zero
    return (pf * grx, pf * gry, pf * grz, (rhoa * vdotgw + dd) * irhob,
            (rhob * vdotgw - dd) * irhoa, w)


@nb.njit(cache=True)
def pair_runs(ls, lj):
    """The list as runs of consecutive j clusters (those of one column, z-sorted, come
    together): per i cluster, contiguous ranges of slots [start, end)."""
    nc = ls.shape[0] - 1
    rs = np.zeros(nc + 1, np.int64)
    r0 = np.empty(lj.shape[0], np.int64)
    r1 = np.empty(lj.shape[0], np.int64)
    m = 0
    for ci in range(nc):
        q = ls[ci]
        while q < ls[ci + 1]:
            e = q + 1
            while e < ls[ci + 1] and lj[e] == lj[e - 1] + 1:
                e += 1
            r0[m] = lj[q] * C
            r1[m] = (lj[e - 1] + 1) * C
            m += 1
            q = e
        rs[ci + 1] = m
    return rs, r0[:m], r1[:m]


@nb.njit(inline="always")
def runs_in_place(branchy, X, Y, Z, VX, VY, VZ, RHO, P, IRHO, FL, rs, r0, r1, k, AX, AY, AZ,
                  DR, WM):
    """Each i particle walks its cluster's runs in place, the j sums stored as it goes.
    branchy (a literal at every call, so the compiler drops the other form): leave at the
    distance test, as the shipped loop does; else branch-free, far pairs masked to zero."""
    four_h2 = k[0]
    zero = k[7]
    for ci in range(rs.shape[0] - 1):
        for li in range(C):
            a = ci * C + li
            xa, ya, za, vxa, vya, vza = X[a], Y[a], Z[a], VX[a], VY[a], VZ[a]
            rhoa, pa, irhoa, fla = RHO[a], P[a], IRHO[a], FL[a]
            sx = zero
            sy = zero
            sz = zero
            sd = zero
            for q in range(rs[ci], rs[ci + 1]):
                for b in range(r0[q], r1[q]):
                    dx = xa - X[b]
                    dy = ya - Y[b]
                    dz = za - Z[b]
                    r2 = dx * dx + dy * dy + dz * dz
                    flb = FL[b]
                    near = r2 < four_h2 and b > a
                    if branchy and (not near or fla + flb == 0.0):
                        continue
                    fx, fy, fz, dra, drb, w = lane(near, r2, dx, dy, dz,
                                                   vxa - VX[b], vya - VY[b], vza - VZ[b], rhoa,
                                                   RHO[b], pa, P[b], irhoa, IRHO[b], fla, flb, k)
                    sx += fx
                    sy += fy
                    sz += fz
                    sd += dra
                    AX[b] -= fx * flb
                    AY[b] -= fy * flb
                    AZ[b] -= fz * flb
                    DR[b] += drb
                    WM[b] = w if w > WM[b] else WM[b]
            AX[a] += sx * fla
            AY[a] += sy * fla
            AZ[a] += sz * fla
            DR[a] += sd


@nb.njit(cache=False, fastmath=BRANCHY, error_model="numpy")
def cluster_scalar(X, Y, Z, VX, VY, VZ, RHO, P, IRHO, FL, rs, r0, r1, k, AX, AY, AZ, DR, WM):
    """The shipped loop's form over the cluster list (as runs: the same pairs in the same
    order): leave at the distance test."""
    runs_in_place(True, X, Y, Z, VX, VY, VZ, RHO, P, IRHO, FL, rs, r0, r1, k, AX, AY, AZ, DR,
                  WM)


@nb.njit(cache=False, fastmath=MASKED, error_model="numpy")
def cluster_runs(X, Y, Z, VX, VY, VZ, RHO, P, IRHO, FL, rs, r0, r1, k, AX, AY, AZ, DR, WM):
    runs_in_place(False, X, Y, Z, VX, VY, VZ, RHO, P, IRHO, FL, rs, r0, r1, k, AX, AY, AZ, DR,
                  WM)


@nb.njit(cache=False, fastmath=MASKED, error_model="numpy")
def cluster_runs2d(F, rs, r0, r1, k, O):
    """runs_in_place with the fields in one 2-D array and the sums in another (two objects
    for LLVM's alias checks instead of fifteen)."""
    runs_in_place(False, F[0], F[1], F[2], F[3], F[4], F[5], F[6], F[7], F[8], F[9], rs, r0,
                  r1, k, O[0], O[1], O[2], O[3], O[4])


def _packed(with_pairs: bool, by_runs: bool):
    """The packed loop (see the module's docstring): each i cluster's j lanes copied into
    buffers, one vectorised loop per i particle, the sums added back. by_runs: the copies and
    the adding back run by run and field by field, over the list as runs (pair_runs), each a
    plain loop over contiguous slots; else cluster by cluster over the cluster list. Without
    the pair terms (with_pairs=False) only the data movement is left. Both compile-time
    constants."""
    PAIRS = bool(with_pairs)
    RUNS = bool(by_runs)

    @nb.njit(cache=False, fastmath=MASKED, error_model="numpy")
    def packed(X, Y, Z, VX, VY, VZ, RHO, P, IRHO, FL, starts, lo, hi, k, AX, AY, AZ, DR, WM):
        """starts, lo, hi: rs, r0, r1 (by runs) or ls, lj, lj (by clusters)."""
        four_h2 = k[0]
        zero = k[7]
        dt = X.dtype
        nc = starts.shape[0] - 1
        cap = 0
        for ci in range(nc):
            m = 0
            for q in range(starts[ci], starts[ci + 1]):
                m += hi[q] - lo[q] if RUNS else C
            cap = max(cap, m)
        # one allocation per field: LLVM then knows that no two of them overlap (rows of one
        # 2-D array would need alias checks it does not make, as cluster_runs2d shows)
        bx, by, bz = np.empty(cap, dt), np.empty(cap, dt), np.empty(cap, dt)
        bvx, bvy, bvz = np.empty(cap, dt), np.empty(cap, dt), np.empty(cap, dt)
        br, bp, bi, bf = np.empty(cap, dt), np.empty(cap, dt), np.empty(cap, dt), np.empty(cap, dt)
        bs = np.empty(cap, np.int32)   # the lane's slot (int32: as wide as a float32 lane)
        oax, oay, oaz = np.empty(cap, dt), np.empty(cap, dt), np.empty(cap, dt)
        odr, owm = np.empty(cap, dt), np.empty(cap, dt)
        for ci in range(nc):
            m = 0
            for q in range(starts[ci], starts[ci + 1]):
                if RUNS:
                    s0 = lo[q]
                    L = hi[q] - s0
                    for e in range(L):
                        bx[m + e] = X[s0 + e]
                    for e in range(L):
                        by[m + e] = Y[s0 + e]
                    for e in range(L):
                        bz[m + e] = Z[s0 + e]
                    for e in range(L):
                        bvx[m + e] = VX[s0 + e]
                    for e in range(L):
                        bvy[m + e] = VY[s0 + e]
                    for e in range(L):
                        bvz[m + e] = VZ[s0 + e]
                    for e in range(L):
                        br[m + e] = RHO[s0 + e]
                    for e in range(L):
                        bp[m + e] = P[s0 + e]
                    for e in range(L):
                        bi[m + e] = IRHO[s0 + e]
                    for e in range(L):
                        bf[m + e] = FL[s0 + e]
                    for e in range(L):
                        bs[m + e] = np.int32(s0 + e)
                    m += L
                else:
                    for b in range(lo[q] * C, lo[q] * C + C):
                        bx[m] = X[b]
                        by[m] = Y[b]
                        bz[m] = Z[b]
                        bvx[m] = VX[b]
                        bvy[m] = VY[b]
                        bvz[m] = VZ[b]
                        br[m] = RHO[b]
                        bp[m] = P[b]
                        bi[m] = IRHO[b]
                        bf[m] = FL[b]
                        bs[m] = np.int32(b)
                        m += 1
            oax[:m] = zero
            oay[:m] = zero
            oaz[:m] = zero
            odr[:m] = zero
            owm[:m] = zero
            for li in range(C if PAIRS else 0):
                a = ci * C + li
                a32 = np.int32(a)
                xa, ya, za, vxa, vya, vza = X[a], Y[a], Z[a], VX[a], VY[a], VZ[a]
                rhoa, pa, irhoa, fla = RHO[a], P[a], IRHO[a], FL[a]
                sx = zero
                sy = zero
                sz = zero
                sd = zero
                for e in range(m):
                    dx = xa - bx[e]
                    dy = ya - by[e]
                    dz = za - bz[e]
                    r2 = dx * dx + dy * dy + dz * dz
                    flb = bf[e]
                    fx, fy, fz, dra, drb, w = lane(r2 < four_h2 and bs[e] > a32, r2, dx, dy,
                                                   dz, vxa - bvx[e], vya - bvy[e],
                                                   vza - bvz[e], rhoa, br[e], pa, bp[e],
                                                   irhoa, bi[e], fla, flb, k)
                    sx += fx
                    sy += fy
                    sz += fz
                    sd += dra
                    oax[e] -= fx * flb
                    oay[e] -= fy * flb
                    oaz[e] -= fz * flb
                    odr[e] += drb
                    owm[e] = w if w > owm[e] else owm[e]
                AX[a] += sx * fla
                AY[a] += sy * fla
                AZ[a] += sz * fla
                DR[a] += sd
            if RUNS:
                m = 0
                for q in range(starts[ci], starts[ci + 1]):
                    s0 = lo[q]
                    L = hi[q] - s0
                    for e in range(L):
                        AX[s0 + e] += oax[m + e]
                    for e in range(L):
                        AY[s0 + e] += oay[m + e]
                    for e in range(L):
                        AZ[s0 + e] += oaz[m + e]
                    for e in range(L):
                        DR[s0 + e] += odr[m + e]
                    for e in range(L):
                        WM[s0 + e] = owm[m + e] if owm[m + e] > WM[s0 + e] else WM[s0 + e]
                    m += L
            else:
                for e in range(m):
                    b = bs[e]
                    AX[b] += oax[e]
                    AY[b] += oay[e]
                    AZ[b] += oaz[e]
                    DR[b] += odr[e]
                    if owm[e] > WM[b]:
                        WM[b] = owm[e]
    return packed


def _vector_counts(kernel):
    """Packed 256-bit double and single arithmetic, and packed divisions, in the machine
    code of the kernel's build (every loop here is compiled, not loaded from the cache)."""
    asm = kernel.inspect_asm(kernel.signatures[0])
    arith = r"\tv(?:add|sub|mul|div|sqrt|max|min|f[n]?m(?:add|sub)\w*)p%s\t.*ymm"
    return {"ymm_pd": len(re.findall(arith % "d", asm)),
            "ymm_ps": len(re.findall(arith % "s", asm)),
            "div_packed": len(re.findall(r"\tvdivp[sd]", asm)),
            "div_scalar": len(re.findall(r"\tvdivs[sd]", asm))}


def main():
    from bench_sph import dam_break_3d_dsph
    from bench_sph_ab import cpu_name
    from fluid_node.sph import FluidSolver
    from fluid_node.sph import scheme as sc
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--width", type=float, default=2.0,
                    help="column width in dp (tried by hand, packed loop: 1.5 and 2 equal "
                         "within the noise, 2.5 and 3 slower: more lanes per cluster)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    a = ap.parse_args()
    if a.rounds < 1 or a.width <= 0:
        ap.error("--rounds must be >= 1 and --width > 0")
    nb.set_num_threads(1)
    s = FluidSolver(dict(dam_break_3d_dsph(), threads=1))
    for _ in range(3):
        s.step(s.stable_dt())
    s._bin(False)
    s._interact()
    n = s.n
    S = s.S[:n].copy()
    kind = s.kind[:n].copy()
    ref = s.A[:n].copy()
    par = s._par
    R = 2.0 * par[sc.P_H]
    dp = dam_break_3d_dsph()["dp"]
    pos = np.ascontiguousarray(S[:, 0:3])
    lo = pos.min(axis=0)
    w = a.width * dp
    t0 = time.perf_counter()
    perm, ncx, ncy, cstart, box, ccol = build_clusters(pos, w, lo)
    ls, lj = build_pairs(ncx, ncy, cstart, box, ccol, w, R)
    build_compile = time.perf_counter() - t0
    builds = []
    for _ in range(3):
        t0 = time.perf_counter()
        perm, ncx, ncy, cstart, box, ccol = build_clusters(pos, w, lo)
        t1 = time.perf_counter()
        ls, lj = build_pairs(ncx, ncy, cstart, box, ccol, w, R)
        builds.append((t1 - t0, time.perf_counter() - t1))
    nc = box.shape[0]
    slots = nc * C
    real = perm >= 0
    cols = []
    for j in range(8):
        v = np.zeros(slots)
        v[real] = S[perm[real], j]
        cols.append(v)
    for j in range(3):
        cols[j][real] -= lo[j]                    # float32 resolves 1e-7 m over the tank
        cols[j][~real] = FAR * (j + 1) + 10.0 * np.arange((~real).sum())
    cols[6][~real] = par[sc.P_RHO0]
    cols.append(1.0 / cols[6])
    fl = np.zeros(slots)
    fl[real] = kind[perm[real]] == sc.FLUID
    cols.append(fl)
    consts = np.array([par[sc.P_FOUR_H2], par[sc.P_INV_H], par[sc.P_ETA2], par[sc.P_KH_CS],
                       2.0 * par[sc.P_ALPHA_H_CS], -par[sc.P_HYD] * par[sc.P_GZ],
                       par[sc.P_BFAC], 0.0, 0.5, 1.0])
    rs, r0, r1 = pair_runs(ls, lj)
    variants = {"scalar": (cluster_scalar, np.float64), "runs": (cluster_runs, np.float64),
                "runs 2-D": (cluster_runs2d, np.float64),
                "packed": (_packed(True, False), np.float64),
                "packed float32": (_packed(True, False), np.float32),
                "packing only": (_packed(False, False), np.float64),
                "packed by runs": (_packed(True, True), np.float64),
                "packed by runs float32": (_packed(True, True), np.float32),
                "packing by runs only": (_packed(False, True), np.float64)}
    args, compile_s, gaps, vec, outs_of = {}, {}, {}, {}, {}
    kp = par[sc.P_MASS] * par[sc.P_CGRAD]
    fluid = kind == sc.FLUID
    for name, (k, dt) in variants.items():
        lists = (rs, r0, r1) if name == "scalar" or "runs" in name else (ls, lj, lj)
        kt = tuple(dt(x) for x in consts)
        if name == "runs 2-D":
            o = np.zeros((5, slots))
            args[name] = (np.array(cols), *lists, kt, o)
            outs_of[name] = list(o)
        else:
            args[name] = (*[np.ascontiguousarray(c, dt) for c in cols], *lists, kt,
                          *[np.zeros(slots, dt) for _ in range(5)])
            outs_of[name] = list(args[name][-5:])
        t0 = time.perf_counter()
        k(*args[name])
        compile_s[name] = time.perf_counter() - t0
        vec[name] = _vector_counts(k)
        if name.endswith("only"):
            continue
        out = outs_of[name]
        A = np.zeros((n, 4))
        for j in range(4):
            A[perm[real], j] = out[j][real].astype(np.float64) * kp
        A[fluid, 0] += par[sc.P_GX]
        A[fluid, 1] += par[sc.P_GY]
        A[fluid, 2] += par[sc.P_GZ]
        gaps[name] = [float(np.abs(A[:, j] - ref[:, j]).max() / np.abs(ref[:, j]).max())
                      for j in range(4)] + [float(abs(out[4].max() - ref[:, 4].max())
                                                  / ref[:, 4].max())]
        print(name, "gaps ax ay az drho vmax:", [f"{g:.1e}" for g in gaps[name]], flush=True)
    times = {"shipped": [], **{k: [] for k in variants}}
    loads = [os.getloadavg()[0]]
    for r in range(a.rounds):
        t0 = time.perf_counter()
        s._interact()
        times["shipped"].append(time.perf_counter() - t0)
        for name, (k, dt) in variants.items():
            for o in outs_of[name]:
                o[:] = 0
            t0 = time.perf_counter()
            k(*args[name])
            times[name].append(time.perf_counter() - t0)
        loads.append(os.getloadavg()[0])
        print("round", r, {k: round(v[-1], 4) for k, v in times.items()}, flush=True)
    lanes = int(ls[-1]) * C * C
    runs_per_cluster = len(r0) / nc
    res = {"cpu": cpu_name(), "particles": n, "clusters": int(nc), "padding": int(slots - n),
           "width_dp": a.width, "cluster_pairs": int(ls[-1]), "lanes": lanes,
           "list_bytes_per_particle": 4.0 * int(ls[-1]) / n, "runs_per_cluster": runs_per_cluster,
           "build_s": {"clusters": statistics.median(b[0] for b in builds),
                       "pairs": statistics.median(b[1] for b in builds),
                       "first_call_with_compile": build_compile},
           "compile_or_cache_s": compile_s, "gaps": gaps, "vector_code": vec,
           "times": times, "load_min_median_max": [min(loads), statistics.median(loads),
                                                   max(loads)]}
    sh = np.array(times["shipped"])
    ratios = {k: sh / np.array(v) for k, v in times.items() if k != "shipped"}
    res["ratio"] = {k: [float(np.median(v)), float(v.min()), float(v.max())]
                    for k, v in ratios.items()}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "cluster_pairs.json").write_text(json.dumps(res, indent=1))
    med = {k: statistics.median(v) for k, v in times.items()}
    L = ["# A cluster-pair pair loop against the shipped one (`benchmarks/bench_cluster_pairs.py`)",
         "", f"{time.strftime('%Y-%m-%d %H:%M')}, {res['cpu']}, one thread; 1-minute load "
         f"{'/'.join(f'{x:.2f}' for x in res['load_min_median_max'])} (min/median/max). 3-D "
         f"DualSPHysics dam break, {n:,} particles after 3 steps: {nc:,} clusters of {C} "
         f"(columns {a.width} dp wide, {slots - n:,} padding slots), {int(ls[-1]):,} cluster "
         f"pairs in the half list ({int(ls[-1]) / nc:.1f} per cluster, "
         f"{res['list_bytes_per_particle']:.0f} B per particle), {lanes / 1e6:.1f} M lanes "
         "(pairs of slots the vector loop evaluates, far ones masked), in "
         f"{runs_per_cluster:.1f} runs of consecutive clusters per cluster. Building the clusters "
         f"and the list: {res['build_s']['clusters']:.3f} + {res['build_s']['pairs']:.3f} s "
         "(serial, not in the loop times below).", "",
         f"Seconds per evaluation of the pair terms, median of {a.rounds} interleaved rounds "
         "(range); speed against the shipped loop = the median of the per-round ratios "
         "shipped / loop (range); results against the shipped loop's (largest difference "
         "over the field's largest magnitude: ax, ay, az, drho/dt, and the time step's "
         "largest |v.r|/(r^2+eta^2)); packed 256-bit arithmetic in the machine code "
         "(double; single). Compile time (each loop, apart): "
         + ", ".join(f"{k} {v:.1f} s" for k, v in compile_s.items()) + ".", "",
         "| loop | time [s] | speed vs shipped | results vs shipped | ymm pd; ps |",
         "|---|---|---|---|---|",
         f"| shipped (`FluidSolver._interact`) | {med['shipped']:.3f} "
         f"({min(times['shipped']):.3f}-{max(times['shipped']):.3f}) | 1 | - | - |"]
    for k in variants:
        g = gaps.get(k)
        v = vec[k]
        L.append(f"| {k} | {med[k]:.3f} ({min(times[k]):.3f}-{max(times[k]):.3f}) | "
                 f"{res['ratio'][k][0]:.2f} ({res['ratio'][k][1]:.2f}-{res['ratio'][k][2]:.2f})"
                 f" | {', '.join(f'{x:.0e}' for x in g) if g else '-'} | "
                 f"{v['ymm_pd']}; {v['ymm_ps']} |")
    L += ["", "The pair terms alone in the packed loop: packed minus packing only, "
          f"{med['packed'] - med['packing only']:.3f} s (float64), "
          f"{(med['packed'] - med['packing only']) / lanes * 1e9:.1f} ns per lane."]
    (out / "cluster_pairs.md").write_text("\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
