"""Cost per window against the number of blades: is a meadow's coupling linear in bodies?

One hub (the load node, writing the same tip load to every blade: it computes nothing, so
its wait is the structures' compute plus the exchange) and 1 or 4 structure processes
sharing N blades (the paper's 20 cm blade, 20 elements, native beam), N = 1, 10, 100,
1000, each run its own `cosim run` on loopback. From results.h5, per window (median over
the windows after the first WARMUP):
- beam: the slowest structure process's compute time (its beams' advance);
- exchange: the hub's wait beyond that (encode, send, decode, wake-ups; with 4 processes
  on a 2-core machine also the time they wait for a core);
- window: the hub's whole window (compute + wait).
Figures go to benchmarks/results/many_bodies.md and .json, with the machine's load.

    python benchmarks/bench_many_bodies.py [--blades 1 10 100 1000] [--processes 1 4]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
WARMUP = 5
BLADE = """base = [{x:.4f}, 0.0, 0.04]
direction = [0.0, 0.0, 1.0]
length = 0.20
elements = 20
section = "rectangular"
width = 0.02
thickness = 0.000404
youngs_modulus = 0.93e9
poisson_ratio = 0.46
density = 39830.0
rayleigh_beta = 0.0075
support = "clamped"
"""


def case_text(blades: int, processes: int, windows: int, window: float) -> str:
    names = [f"blade{i:04d}" for i in range(blades)]
    groups = [names[j::processes] for j in range(processes)]
    procs = [f"beams{j}" for j in range(processes)]
    lines = [
        "[run]", 'name = "many_bodies"', f"end_time = {windows * window!r}", "",
        "[coupling]", f"participants = {json.dumps(['load'] + procs)}",
        'scheme = "serial-explicit"', "",
        "[output]", "progress_interval = 1e9", "",
        "[load]", 'node = "load"', f"bodies = {json.dumps(names)}", "nodes = 21",
        "node_index = -1", "force = [0.001, 0.0, 0.0]", f"window = {window!r}", ""]
    for proc, group in zip(procs, groups):
        lines += [f"[{proc}]", 'node = "structure"', 'backend = "native"',
                  "gravity = [0.0, 0.0, 0.0]", "output_rate = 1.0", ""]
        for name in group:
            x = 0.12 * names.index(name)
            lines += [f"[{proc}.bodies.{name}]", BLADE.format(x=x)]
    return "\n".join(lines)


def measure(blades: int, processes: int, windows: int, window: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        case = Path(tmp) / "case.toml"
        case.write_text(case_text(blades, processes, windows, window))
        out = Path(tmp) / "run"
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "broker.cli", "run", str(case), "--out",
                               str(out)], cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(proc.stderr[-3000:])
        with h5py.File(out / "results.h5", "r") as f:
            hub_wait = f["coupling/load/wait_s"][WARMUP:]
            hub_compute = f["coupling/load/compute_s"][WARMUP:]
            beams = np.max([f[f"coupling/beams{j}/compute_s"][WARMUP:]
                            for j in range(processes)], axis=0)
    exchange = hub_wait - beams
    return {"blades": blades, "processes": processes, "windows": windows,
            "beam_ms": 1e3 * float(np.median(beams)),
            "beam_per_blade_us": 1e6 * float(np.median(beams)) * processes / blades,
            "exchange_ms": 1e3 * float(np.median(exchange)),
            "exchange_p90_ms": 1e3 * float(np.percentile(exchange, 90)),
            "window_ms": 1e3 * float(np.median(hub_wait + hub_compute)),
            "wall_s": wall, "load_1min": load0}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--blades", type=int, nargs="*", default=[1, 10, 100, 1000])
    ap.add_argument("--processes", type=int, nargs="*", default=[1, 4])
    ap.add_argument("--windows", type=int, default=60)
    ap.add_argument("--window", type=float, default=4e-4, help="s (an SPH step at dp 0.02)")
    args = ap.parse_args()
    rows = []
    for n in args.blades:
        for k in args.processes:
            if k > n:
                continue
            r = measure(n, k, args.windows, args.window)
            print(json.dumps(r), flush=True)
            rows.append(r)
    RESULTS.mkdir(parents=True, exist_ok=True)
    meta = {"machine": f"{os.cpu_count()} cores", "date": time.strftime("%Y-%m-%d %H:%M"),
            "windows": args.windows, "window_s": args.window, "warmup": WARMUP}
    (RESULTS / "many_bodies.json").write_text(json.dumps({"meta": meta, "rows": rows},
                                                         indent=2))
    lines = ["| blades | structure processes | beam ms/window (slowest process) | beam us per "
             "blade | exchange ms/window (median, p90) | hub window ms | run wall s | load |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['blades']} | {r['processes']} | {r['beam_ms']:.2f} | "
              f"{r['beam_per_blade_us']:.0f} | {r['exchange_ms']:.2f}, {r['exchange_p90_ms']:.2f} "
              f"| {r['window_ms']:.2f} | {r['wall_s']:.0f} | {r['load_1min']:.2f} |"
              for r in rows]
    (RESULTS / "many_bodies.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
