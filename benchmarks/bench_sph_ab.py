"""Side-by-side throughput of the SPH fluid: this tree against a baseline commit, in one
sitting, interleaved, so that the machine's load hits both alike.

    python benchmarks/bench_sph_ab.py --base 23839a1            # 3 rounds, 1 and 2 threads
    python benchmarks/bench_sph_ab.py --base REV --rounds 5 --threads 1

The baseline is checked out into a temporary git worktree (its Numba cache starts cold; the
compile is done before any timing). Each measurement is its own process (NUMBA_NUM_THREADS
set before Numba loads): build the scene, take warm-up steps, then time `steps` steps.
Scenes: the 3-D DualSPHysics dam break (173,675 particles) and the fluid of the main job,
the 2-D blade flume of cases/blade_waves_2d_morison_l20.toml without its blade. Rounds run
base, this tree (symplectic), this tree (Verlet) in turn; the report gives medians, the
spread of the per-round ratios, and the load average over the run.

Results: benchmarks/results/sph_ab.json and sph_ab.md. A particle-step is one particle
advanced by one step of the integrator named (symplectic: two force evaluations; Verlet:
one), so the Verlet rows are a cheaper step, not a faster force loop: see the ratio rows.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT / "benchmarks"))


def flume_2d():
    import tomllib
    with open(ROOT / "cases" / "blade_waves_2d_morison_l20.toml", "rb") as f:
        fluid = tomllib.load(f)["fluid"]
    keep = {"dimensions", "dp", "coefh", "coefsound", "cfl", "probe_rate", "viscosity",
            "density_diffusion", "boxes", "fills", "wavemaker", "damping", "probes", "domain",
            "h_swl", "rho0", "limits"}
    return {k: v for k, v in fluid.items() if k in keep}


def dam_break_3d():
    from bench_sph import dam_break_3d_dsph
    return dam_break_3d_dsph()


SCENES = {"3d_dam_break": (dam_break_3d, 3, 12), "2d_flume": (flume_2d, 20, 400)}


def worker(spec: dict) -> dict:
    import numba
    from fluid_node.sph import FluidSolver
    sec = SCENES[spec["scene"]][0]()
    if spec.get("integrator"):
        sec["integrator"] = spec["integrator"]
    s = FluidSolver(sec)
    warm, steps = SCENES[spec["scene"]][1:]
    for _ in range(warm):
        s.step(s.stable_dt())
    counts = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        counts += s.n
        s.step(s.stable_dt())
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {**pair_loop_code(s), "particles": s.n, "rate": counts / wall, "rate_cpu": counts / cpu * numba.get_num_threads(),
            "wall_s": wall, "cpu_s": cpu, "compile_or_cache_s": s.compile_seconds,
            "bytes_per_particle": s.memory_bytes() / s.n, "sim_time": s.time,
            "threads": numba.get_num_threads()}


def cpu_name() -> str:
    """The CPU as LLVM targets it, and its model name: the machine type changes between
    sittings, so a report names the one it ran on."""
    import llvmlite.binding as ll
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model} (LLVM target {ll.get_host_cpu_name()})".strip()


def pair_loop_code(s) -> dict:
    """Floating-point arithmetic instructions in the compiled pair loop, packed (vector) and
    scalar double: whether LLVM vectorised it."""
    import re
    fn = getattr(s.k.interact, "pair_loop", s.k.interact)   # the baseline has one kernel
    try:
        asm = "\n".join(fn.inspect_asm().values())
    except Exception as e:                                  # noqa: BLE001 (a report, not a test)
        return {"asm": f"not available: {e}"}
    ops = r"(?:add|sub|mul|div|sqrt|fmadd\w*|fnmadd\w*|fmsub\w*|fnmsub\w*|max|min)"
    packed = len(re.findall(r"\bv" + ops + r"pd\b", asm))
    scalar = len(re.findall(r"\bv" + ops + r"sd\b", asm))
    if packed + scalar == 0:   # a kernel loaded from Numba's cache keeps no assembly
        return {"asm": "not available (loaded from Numba's cache)"}
    return {"asm_packed_double": packed, "asm_scalar_double": scalar}


def run(tree: Path, spec: dict, threads: int, cache_dir: str | None = None) -> dict:
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads), PYTHONPATH=str(tree))
    if cache_dir:
        env["NUMBA_CACHE_DIR"] = cache_dir
    r = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)], env=env,
                       capture_output=True, text=True, cwd=tree, timeout=3600)
    if r.returncode:
        raise RuntimeError(f"{tree} {spec} x{threads} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", help="baseline git revision (required)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))
    ap.add_argument("--worker")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite sph_ab.md from sph_ab.json, running nothing")
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(json.loads(a.worker))))
        return 0
    if a.report_only:
        (RESULTS / "sph_ab.md").write_text(report(json.loads((RESULTS / "sph_ab.json")
                                                            .read_text())))
        return 0
    if not a.base:
        ap.error("--base REV is required (the commit to compare against)")
    base_rev = subprocess.run(["git", "rev-parse", "--short", a.base], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout.strip()
    head_rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                cwd=ROOT, capture_output=True, text=True).stdout.strip())
    variants = [("base", None), ("head", None), ("head_verlet", "verlet")]
    rows, loads = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "worktree", "add", "--detach", str(base), a.base], cwd=ROOT,
                       check=True, capture_output=True)
        try:
            trees = {"base": base, "head": ROOT, "head_verlet": ROOT}
            # compile time from a cold cache (an empty NUMBA_CACHE_DIR), parallel build
            cold, cold_asm = {}, {}
            for name in ("base", "head"):
                for scene in a.scenes:
                    with tempfile.TemporaryDirectory() as cache:
                        res = run(trees[name], {"scene": scene}, max(a.threads), cache)
                    cold[f"{scene}|{name}"] = res["compile_or_cache_s"]
                    # a cold process compiles, so its kernel's assembly is there to count
                    cold_asm[f"{scene}|{name}"] = {k: v for k, v in res.items()
                                                   if k.startswith("asm")}
                    print(f"cold compile {scene} {name}: {res['compile_or_cache_s']:.1f} s",
                          flush=True)
            for scene in a.scenes:
                for th in a.threads:
                    for rnd in range(a.rounds):
                        for name, integ in variants:
                            spec = {"scene": scene, "integrator": integ}
                            res = run(trees[name], spec, th)
                            loads.append(os.getloadavg()[0])
                            rows.setdefault(f"{scene}|{th}|{name}", []).append(res)
                            print(f"{scene} x{th} {name} round {rnd + 1}: "
                                  f"{res['rate']:.3g} particle-steps/s "
                                  f"(cpu-based {res['rate_cpu']:.3g}), load {loads[-1]:.2f}",
                                  flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT,
                           capture_output=True)
    out = {"base": base_rev, "head": head_rev + ("+dirty" if dirty else ""),
           "date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(), "cpu": cpu_name(),
           "load_min_median_max": [min(loads), statistics.median(loads), max(loads)],
           "cold_compile_s": cold, "cold_asm": cold_asm, "rows": rows}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "sph_ab.json").write_text(json.dumps(out, indent=1) + "\n")
    (RESULTS / "sph_ab.md").write_text(report(out))
    print(report(out))
    return 0


def report(out: dict) -> str:
    lines = [f"# SPH throughput, side by side: {out['head']} against {out['base']}", "",
             f"{out['date']}, {out['cpus']} CPUs, {out.get('cpu', 'CPU not recorded')}; "
             "generated by `benchmarks/bench_sph_ab.py`, "
             f"raw runs in `sph_ab.json`. 1-minute load average during the runs "
             f"{out['load_min_median_max'][0]:.2f} / {out['load_min_median_max'][1]:.2f} / "
             f"{out['load_min_median_max'][2]:.2f} (min / median / max). Rates in "
             "particle-steps per second, median over rounds (wall clock); the ratio is "
             "the median of the per-round ratios to the baseline run beside it, with their "
             "range.", "",
             "| scene | threads | variant | particles | rate | ratio to base (range) | "
             "B/particle |", "|---|---|---|---|---|---|---|"]
    for key, runs in out["rows"].items():
        scene, th, name = key.split("|")
        base = out["rows"][f"{scene}|{th}|base"]
        ratios = [r["rate"] / b["rate"] for r, b in zip(runs, base)]
        lines.append(f"| {scene} | {th} | {name} | {runs[0]['particles']} | "
                     f"{statistics.median(r['rate'] for r in runs):.3g} | "
                     f"{statistics.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f}) | "
                     f"{runs[0]['bytes_per_particle']:.0f} |")
    lines += ["", "Compile time from a cold cache (parallel build; scene set-up excluded):", ""]
    lines += [f"- {k.replace('|', ', ')}: {v:.1f} s"
              for k, v in out.get("cold_compile_s", {}).items()]
    lines += ["", "The compiled pair loop's double-precision arithmetic instructions (packed "
              "= vectorised), counted in the cold-cache builds:", ""]
    for key, r in out.get("cold_asm", {}).items():
        lines.append(f"- {key.replace('|', ', ')}: "
                     + (f"{r['asm_packed_double']} packed, {r['asm_scalar_double']} scalar"
                        if "asm_packed_double" in r else r.get("asm", "not recorded")))
    if out.get("cold_asm_note"):
        lines += ["", f"({out['cold_asm_note']})"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
