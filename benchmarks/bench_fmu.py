"""Overhead per coupling window of the FMU structure backend against the native beam.

The body is the 20-element cantilever of cases/cantilever_elastica.toml at small tip load
(0.2 N, the linear regime), one window of 10 ms with 2 substeps, both Newmark average
acceleration. Per window the structure node calls backend.advance then backend.state();
that pair is timed for
- native: structure_node.beam.BeamBackend (co-rotational, Newton, Numba kernels);
- fmu:    structure_node.fmu.FMUBackend on fmus/beam (linear, one setReal of 42 inputs,
          2 doStep, one getReal of 273 outputs through FMPy's ctypes functions);
plus, for the FMU, the bare fmi2 calls alone, and a checkpoint (save_state + restore_state,
fmi2GetFMUstate / fmi2SetFMUstate) as implicit coupling does once per iteration.
Timings: blocks of 200 windows after a warm-up; median and p10/p90 over the blocks, in us.

Writes benchmarks/results/fmu.json and fmu.md.  Run: python benchmarks/bench_fmu.py [--quick]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol.data import NodalLoads  # noqa: E402
from protocol.schema import TableMap, validate  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
WINDOW, SUBSTEPS, NODES = 0.01, 2, 21
OMEGA1 = 1.8751040687119611 ** 2 * 10.0 ** 0.5
NATIVE = dict(base=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], width_axis=[0.0, 1.0, 0.0],
              length=1.0, elements=20, section="rectangular", width=0.1, thickness=0.01,
              youngs_modulus=1.2e9, poisson_ratio=0.3, density=1000.0, damping_ratio=0.7,
              substeps=SUBSTEPS, integrator="newmark")
FMU = dict(fmu=str(ROOT / "fmus" / "beam"), E=1.2e9, I=8.333333333333334e-09, rhoA=1.0, L=1.0,
           rayleigh_beta=2 * 0.7 / OMEGA1, substeps=SUBSTEPS)


def stats(samples):
    a = np.asarray(samples)
    return {"median_us": float(np.median(a)), "p10_us": float(np.percentile(a, 10)),
            "p90_us": float(np.percentile(a, 90)), "blocks": int(a.size)}


def make(kind):
    if kind == "native":
        from structure_node.beam import BEAM_BODY, BeamBackend
        return BeamBackend(validate(TableMap(BEAM_BODY), {"beam": NATIVE}, "b", "bench"),
                           (0.0, 0.0, 0.0))
    from structure_node.fmu import FMU_BODY, FMUBackend
    return FMUBackend(validate(TableMap(FMU_BODY), {"beam": FMU}, "b", "bench"), (0.0, 0.0, 0.0))


def time_windows(be, blocks, per_block, checkpoint=False):
    loads = NodalLoads.zeros(NODES)
    be.set_initial_loads({"beam": loads})
    t = 0.0
    out = []
    for b in range(blocks + 1):               # block 0 is the warm-up
        t0 = time.perf_counter()
        for _ in range(per_block):
            loads.force[-1, 2] = -0.2 * min(1.0, t / 2.0)   # the ramp of the test case
            if checkpoint:
                token = be.save_state()
            be.advance(t, WINDOW, {"beam": loads})
            be.state()
            if checkpoint:
                be.restore_state(token)
                be.advance(t, WINDOW, {"beam": loads})
                be.state()
            t += WINDOW
        if b:
            out.append((time.perf_counter() - t0) / per_block * 1e6)
    return out, t


def time_bare_calls(be, blocks, per_block):
    """setReal + 2 doStep + getReal on the ctypes functions, no Python around them."""
    x = be.bodies["beam"]
    set_real, do_step, get_real = (x._fn[f] for f in ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal"))
    comp, h = x.slave.component, WINDOW / SUBSTEPS
    nin, nout = len(x._in_vr), len(x._out_vr)
    out, t = [], 100.0
    for b in range(blocks + 1):
        t0 = time.perf_counter()
        for _ in range(per_block):
            set_real(comp, x._in_vr, nin, x._in_buf)
            do_step(comp, t, h, 1)
            do_step(comp, t + h, h, 1)
            get_real(comp, x._out_vr, nout, x._out_buf)
            t += WINDOW
        if b:
            out.append((time.perf_counter() - t0) / per_block * 1e6)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer blocks (a smoke run)")
    args = ap.parse_args(argv)
    blocks, per = (3, 50) if args.quick else (15, 200)
    res = {"machine": {"python": platform.python_version(), "cpu": platform.processor() or
                       platform.machine()},
           "setup": {"elements": 20, "window_s": WINDOW, "substeps": SUBSTEPS,
                     "windows_per_block": per, "blocks": blocks}}
    t0 = time.perf_counter()
    make("fmu").finalize()
    res["setup"]["fmu_first_use_s"] = time.perf_counter() - t0   # cached build: load only
    for kind in ("native", "fmu"):
        be = make(kind)
        samples, _ = time_windows(be, blocks, per)
        res[kind] = stats(samples)
        ck, _ = time_windows(make(kind), max(2, blocks // 3), per, checkpoint=True)
        res[f"{kind}_implicit_iteration"] = stats(np.asarray(ck) / 2)
        if kind == "fmu":
            res["fmu_bare_calls"] = stats(time_bare_calls(be, blocks, per))
        be.finalize()
    res["fmu_minus_native_us"] = res["fmu"]["median_us"] - res["native"]["median_us"]
    res["fmu_python_overhead_us"] = res["fmu"]["median_us"] - res["fmu_bare_calls"]["median_us"]
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "fmu.json").write_text(json.dumps(res, indent=2) + "\n")
    rows = [("native beam, advance + state", res["native"]),
            ("FMU beam, advance + state", res["fmu"]),
            ("FMU beam, bare fmi2 calls (setReal, 2 doStep, getReal)", res["fmu_bare_calls"]),
            ("native, implicit iteration (save, advance, restore) / 2",
             res["native_implicit_iteration"]),
            ("FMU, implicit iteration (getFMUstate, advance, setFMUstate) / 2",
             res["fmu_implicit_iteration"])]
    md = ["# FMU backend: time per coupling window", "",
          f"20-element cantilever (cases/cantilever_elastica.toml), window {WINDOW} s, "
          f"{SUBSTEPS} substeps, Newmark average acceleration, linear-regime load. "
          f"{blocks} blocks of {per} windows; us per window. Python {res['machine']['python']},"
          " this 2-core machine shared with other work (spread is contention as much as code).",
          "", "| what | median | p10 | p90 |", "|---|---:|---:|---:|"]
    md += [f"| {n} | {s['median_us']:.1f} | {s['p10_us']:.1f} | {s['p90_us']:.1f} |"
           for n, s in rows]
    md += ["", f"FMU minus native: {res['fmu_minus_native_us']:.1f} us per window (negative: "
           "the FMU is faster; it is linear, one factorisation reused, where the native beam "
           "runs Newton on the co-rotational model). Python around the FMU calls (loads "
           f"check, one setReal/getReal, BodyState): {res['fmu_python_overhead_us']:.1f} us "
           "per window. First use with a cached build (read + validate the model description,"
           f" load, instantiate): {res['setup']['fmu_first_use_s'] * 1e3:.0f} ms.", ""]
    (RESULTS / "fmu.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
