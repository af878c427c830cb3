"""float32 against float64 arithmetic in the CPU pair loop (issue 17): a measurement.

    python benchmarks/bench_float32.py [--dp 0.0085] [--rounds 7] [--out benchmarks/results]

The question the issue leaves to measurement: does float32 arithmetic, which doubles the
vector width and halves the bytes per neighbour read, make this machine's pair loop faster,
and by how much does it move the results? The shipped loop is scalar (docs/fluid.md,
"The pair loop against the CPU"), so the answer here is about scalar code.

What it runs: the 3-D dam break at DualSPHysics' settings (benchmarks/bench_sph.py, 171 k
particles at dp 0.0085) is built and stepped 20 times with the shipped solver, so the state
is a moving flow; its particles, sorted by cell as the solver keeps them, then go to one
gather kernel written once and compiled twice, for float64 and for float32 arrays (every
constant passed in the arrays' type, so no operation is promoted back to float64: the
script counts the double- and single-precision operations in each build's LLVM IR and
stops if the float32 build has any double arithmetic). The kernel evaluates the shipped
loop's fluid-fluid terms: Wendland gradient, continuity with Fourtakas diffusion, pressure
gradient and artificial viscosity, one division and one square root per pair, over the 27
cells of 2h around each particle. Positions are taken relative to the domain's corner
(1.6 m at most: float32 resolves 1.2e-7 m there, 1.4e-5 of dp).

Timing: float64 and float32 calls interleaved, `rounds` of each, serial and on two threads
(prange over particles; each writes its own row), median and range of the per-round ratio
float64 time / float32 time; the load average is recorded. Accuracy: the float32 results
against the float64 ones, as the largest difference over the field's largest magnitude
(the tests' measure) and the 99th percentile of the per-particle relative difference.
Writes <out>/float32.json and float32.md.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import llvmlite.binding as llvm
import numba as nb
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _kernel(parallel: bool, masked: bool):
    """The pair terms' kernel, in one of two forms (a compile-time constant): "branchy"
    leaves the inner loop at the distance test, as the shipped loop does; "masked" has no
    branch in it (far candidates and the particle itself masked to zero: at r = 0 every term
    vanishes), so that LLVM can vectorise it (reassoc on, which the sums' reduction needs and
    the shipped loop does not use)."""
    MASKED = bool(masked)
    flags = {"contract", "arcp", "nsz"} | ({"reassoc"} if MASKED else set())

    # not cached: the LLVM IR of a build loaded from Numba's cache cannot be inspected, and
    # the check that the float32 build holds no double arithmetic needs it (compile time is
    # reported apart)
    @nb.njit(cache=False, parallel=parallel, fastmath=flags, error_model="numpy")
    def pairs(X, Y, Z, VX, VY, VZ, RHO, P, IRHO, fluid, pcell, cstart, ng, c, out):
        """out[a] = (ax, ay, az, drho/dt) without the factor m c_grad (as the shipped loop);
        c = (4h^2, 1/h, eta^2, kh_cs, 2 alpha h cs, rho0 g, 0, 0.5, 1) in the arrays' type."""
        four_h2, inv_h, eta2, khcs, ah2, hyd = c[0], c[1], c[2], c[3], c[4], c[5]
        zero, half, one = c[6], c[7], c[8]
        nx, ny, nz = ng[0], ng[1], ng[2]
        for a in nb.prange(X.shape[0]):
            if not fluid[a]:
                continue
            ai = np.int64(a)   # (prange's index is unsigned: b == a would compare as doubles)
            xa, ya, za = X[a], Y[a], Z[a]
            vxa, vya, vza = VX[a], VY[a], VZ[a]
            rhoa, pa, irhoa = RHO[a], P[a], IRHO[a]
            cx, cy, cz = pcell[a, 0], pcell[a, 1], pcell[a, 2]   # (the sort's own cell)
            ax = zero
            ay = zero
            az = zero
            dra = zero
            for oz in range(max(cz - 1, 0), min(cz + 2, nz)):
                for oy in range(max(cy - 1, 0), min(cy + 2, ny)):
                    row = (oz * ny + oy) * nx
                    b0 = cstart[row + max(cx - 1, 0)]
                    b1 = cstart[row + min(cx + 2, nx)]
                    sx = zero
                    sy = zero
                    sz = zero
                    sd = zero
                    for b in range(b0, b1):
                        dx = xa - X[b]
                        dy = ya - Y[b]
                        dz = za - Z[b]
                        r2 = dx * dx + dy * dy + dz * dz
                        if MASKED:
                            t = one - half * (np.sqrt(r2) * inv_h)
                            t3 = t * t * t if r2 < four_h2 else zero
                        else:
                            if r2 >= four_h2 or b == ai:
                                continue
                            t = one - half * (np.sqrt(r2) * inv_h)
                            t3 = t * t * t
                        grx = t3 * dx
                        gry = t3 * dy
                        grz = t3 * dz
                        rdotgw = t3 * r2
                        dvx = vxa - VX[b]
                        dvy = vya - VY[b]
                        dvz = vza - VZ[b]
                        rhob = RHO[b]
                        irhob = IRHO[b]
                        r2e = r2 + eta2
                        rho_sum = rhoa + rhob
                        d_inv = one / (r2e * rho_sum)
                        inv_r2e = d_inv * rho_sum
                        inv_rho_sum = d_inv * r2e
                        vdotr = dvx * dx + dvy * dy + dvz * dz
                        vdotgw = dvx * grx + dvy * gry + dvz * grz
                        dd = khcs * ((rhoa - rhob) + hyd * dz) * rdotgw * inv_r2e \
                            if fluid[b] else zero
                        sd += (rhoa * vdotgw + dd) * irhob
                        pv = ah2 * vdotr * inv_r2e * inv_rho_sum if vdotr < zero else zero
                        pf = pv - (pa + P[b]) * irhoa * irhob
                        sx += pf * grx
                        sy += pf * gry
                        sz += pf * grz
                    ax += sx
                    ay += sy
                    az += sz
                    dra += sd
            out[a, 0] = ax
            out[a, 1] = ay
            out[a, 2] = az
            out[a, 3] = dra
    return pairs


def _packed(kernel, dtype):
    """Packed (vector) and scalar divisions in the build's machine code: the sign that the
    inner loop vectorised."""
    sig = next(sg for sg in kernel.signatures if sg[0].dtype == nb.from_dtype(np.dtype(dtype)))
    asm = kernel.inspect_asm(sig)
    return {"packed_div": len(re.findall(r"\tvdivp[sd]", asm)),
            "scalar_div": len(re.findall(r"\tvdivs[sd]", asm)),
            "packed_sqrt": len(re.findall(r"\tvsqrtp[sd]", asm))}


def _state(dp: float, steps: int):
    """The dam break's particles after `steps` steps, sorted by cells of 2h, with the cell
    starts, in float64; and the constants the kernel needs."""
    from benchmarks.bench_sph import dam_break_3d_dsph
    from fluid_node.sph import FluidSolver
    from fluid_node.sph import scheme as sc
    s = FluidSolver(dict(dam_break_3d_dsph(dp=dp), threads=0))
    for _ in range(steps):
        s.step(s.stable_dt())
    n = s.n
    st = s.S[:n].copy()
    kind = s.kind[:n].copy()
    lo = st[:, 0:3].min(axis=0)
    pos = st[:, 0:3] - lo                      # relative to the corner: float32 keeps 1e-7 m
    cell = 2.0 * s.h
    ng = np.maximum(1, np.ceil((pos.max(axis=0) + 1e-9) / cell)).astype(np.int64)
    ic = np.minimum((pos / cell).astype(np.int64), ng - 1)
    key = (ic[:, 2] * ng[1] + ic[:, 1]) * ng[0] + ic[:, 0]
    order = np.argsort(key, kind="stable")
    counts = np.bincount(key, minlength=int(ng.prod()))
    cstart = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    par = s._par
    g = float(np.linalg.norm(s.gravity))
    consts = [par[sc.P_FOUR_H2], par[sc.P_INV_H], par[sc.P_ETA2], par[sc.P_KH_CS],
              2.0 * par[sc.P_ALPHA_H_CS], par[sc.P_RHO0] * g, 0.0, 0.5, 1.0]
    cols = [pos[order, 0], pos[order, 1], pos[order, 2], st[order, 3], st[order, 4],
            st[order, 5], st[order, 6], st[order, 7], 1.0 / st[order, 6]]
    return {"cols": cols, "fluid": kind[order] == sc.FLUID, "cstart": cstart, "ng": ng,
            "pcell": np.ascontiguousarray(ic[order]), "consts": np.array(consts), "n": n,
            "fluid_n": int((kind == sc.FLUID).sum())}


def _args(state, dtype):
    cols = [np.ascontiguousarray(c, dtype) for c in state["cols"]]
    return (*cols, state["fluid"], state["pcell"], state["cstart"], state["ng"],
            state["consts"].astype(dtype), np.zeros((state["n"], 4), dtype))


def _ir_counts(kernel, dtype):
    """Floating-point arithmetic instructions (and square roots) in the LLVM IR of the build
    for `dtype` arrays: (double, float)."""
    sig = next(sg for sg in kernel.signatures if sg[0].dtype == nb.from_dtype(np.dtype(dtype)))
    ir = kernel.inspect_llvm(sig)
    found = re.findall(r"= (?:fadd|fsub|fmul|fdiv|fcmp)(?: [a-z]+)* (double|float) ", ir)
    dbl = found.count("double") + len(re.findall(r"call double @llvm\.sqrt\.f64", ir))
    flt = found.count("float") + len(re.findall(r"call float @llvm\.sqrt\.f32", ir))
    return dbl, flt


def _gap(a, b):
    scale = np.abs(a).max(axis=0)
    return float((np.abs(a - b).max(axis=0) / scale).max())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dp", type=float, default=0.0085)
    ap.add_argument("--steps", type=int, default=20, help="solver steps before measuring")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    a = ap.parse_args()
    t0 = time.perf_counter()
    state = _state(a.dp, a.steps)
    print(f"state: {state['n']} particles ({state['fluid_n']} fluid) in "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    res = {"dp": a.dp, "particles": state["n"], "fluid": state["fluid_n"],
           "cpu": os.popen("lscpu | grep 'Model name'").read().split(":")[-1].strip(),
           "llvm_target": llvm.get_host_cpu_name(), "builds": {}}
    loads = [os.getloadavg()[0]]
    ref = None      # the float64 branchy serial build's results: what the others are held to
    for variant in ("branchy", "masked"):
        for threads, parallel in ((1, False), (2, True)):
            nb.set_num_threads(min(threads, nb.config.NUMBA_NUM_THREADS))
            k = _kernel(parallel, variant == "masked")
            args = {dt: _args(state, dt) for dt in (np.float64, np.float32)}
            t_c = time.perf_counter()
            for dt in (np.float64, np.float32):
                k(*args[dt])
            compile_s = time.perf_counter() - t_c
            times = {np.float64: [], np.float32: []}
            for _ in range(a.rounds):
                for dt in (np.float64, np.float32):
                    t1 = time.perf_counter()
                    k(*args[dt])
                    times[dt].append(time.perf_counter() - t1)
                loads.append(os.getloadavg()[0])
            fl = state["fluid"]
            out64 = args[np.float64][-1][fl]
            out32 = args[np.float32][-1].astype(np.float64)[fl]
            if ref is None:
                ref = out64.copy()
            ratio = np.array(times[np.float64]) / np.array(times[np.float32])
            rel = np.abs(out32 - ref) / np.abs(ref).max(axis=0)
            ir = {dt.__name__: _ir_counts(k, dt) for dt in (np.float64, np.float32)}
            if ir["float32"][0]:
                raise SystemExit(f"the float32 build has {ir['float32'][0]} double operations:"
                                 " a constant was promoted; the comparison would not be float32")
            key = f"{variant} {threads}"
            res["builds"][key] = {
                "variant": variant, "threads": nb.get_num_threads(), "compile_s_both": compile_s,
                "float64_s": float(np.median(times[np.float64])),
                "float32_s": float(np.median(times[np.float32])),
                "float64_range": [float(min(times[np.float64])), float(max(times[np.float64]))],
                "float32_range": [float(min(times[np.float32])), float(max(times[np.float32]))],
                "ratio_median": float(np.median(ratio)), "ratio_min": float(ratio.min()),
                "ratio_max": float(ratio.max()),
                "gap64": _gap(ref, out64), "gap32": _gap(ref, out32),
                "rel99": [float(np.percentile(rel[:, j], 99)) for j in range(4)],
                "ir_double_float": ir,
                "asm": {dt.__name__: _packed(k, dt) for dt in (np.float64, np.float32)}}
            print(key, json.dumps(res["builds"][key]), flush=True)
    res["load_min_median_max"] = [float(min(loads)), float(np.median(loads)), float(max(loads))]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "float32.json").write_text(json.dumps(res, indent=1))
    lines = ["# float32 against float64 in the pair loop (benchmarks/bench_float32.py)", "",
             f"3-D dam break at DualSPHysics' settings, dp {a.dp}: {res['particles']:,} "
             f"particles ({res['fluid']:,} fluid) after {a.steps} steps; CPU {res['cpu']} "
             f"(LLVM target {res['llvm_target']}); 1-minute load "
             f"{'/'.join(f'{x:.2f}' for x in res['load_min_median_max'])} (min/median/max); "
             f"{a.rounds} interleaved rounds.", "",
             "Seconds per evaluation of the pair terms (median; the range over the rounds "
             "below), the per-round ratio, the float32 (and masked float64) results against "
             "the branchy float64 serial build (largest gap over the field's magnitude; "
             "99th percentile of the per-particle difference over the magnitude, ax ay az "
             "drho), and what the compiler made: double/float arithmetic in the IR, "
             "packed/scalar divisions in the machine code.", "",
             "| loop | threads | float64 [s] | float32 [s] | float64 / float32 (range) | gap "
             "f64; f32 | 99th pct f32 | IR double/float (f64; f32 build) | divisions "
             "packed/scalar (f64; f32) |", "|---|---|---|---|---|---|---|---|---|"]
    for b in res["builds"].values():
        asm = b["asm"]
        lines.append(
            f"| {b['variant']} | {b['threads']} | {b['float64_s']:.3f} "
            f"({b['float64_range'][0]:.3f}-{b['float64_range'][1]:.3f}) | {b['float32_s']:.3f} "
            f"({b['float32_range'][0]:.3f}-{b['float32_range'][1]:.3f}) | "
            f"{b['ratio_median']:.2f} ({b['ratio_min']:.2f}-{b['ratio_max']:.2f}) | "
            f"{b['gap64']:.1e}; {b['gap32']:.1e} | {', '.join(f'{x:.0e}' for x in b['rel99'])}"
            f" | {tuple(b['ir_double_float']['float64'])}; "
            f"{tuple(b['ir_double_float']['float32'])} | "
            f"{asm['float64']['packed_div']}/{asm['float64']['scalar_div']}; "
            f"{asm['float32']['packed_div']}/{asm['float32']['scalar_div']} |")
    (out / "float32.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
