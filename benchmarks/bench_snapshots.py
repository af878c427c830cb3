"""What particle snapshots (output.particles) cost at the main job's settings.

The main job's case (cases/blade_waves_2d_morison_l20.toml) run with and without
`output.particles = { rate = 20.0 }` (every field), interleaved over several rounds on the
same machine, `cosim run` each time (broker, fluid and structure as separate processes).
Figures: the run's wall time (status.json) and the fluid's compute time (results.h5), their
medians and spread, the ratio with/without, the bytes one snapshot takes in results.h5 and
the load average. Written to benchmarks/results/snapshots.md and .json.

    python benchmarks/bench_snapshots.py [--end-time 1.0] [--rounds 3]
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

import h5py

ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "cases" / "blade_waves_2d_morison_l20.toml"
RESULTS = ROOT / "benchmarks" / "results"
SNAP = "output.particles={rate = 20.0}"


def one_run(out: Path, end_time: float, snapshots: bool) -> dict:
    sets = [f"run.end_time={end_time}"] + ([SNAP] if snapshots else [])
    cmd = [sys.executable, "-m", "broker.cli", "run", str(CASE), "--out", str(out),
           *[a for s in sets for a in ("--set", s)]]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"run failed: {proc.stderr[-2000:]}")
    status = json.loads((out / "status.json").read_text())
    with h5py.File(out / "results.h5", "r") as f:
        fluid = f["coupling/fluid/compute_s"][:].sum()
        snap_bytes = None
        if "particles" in f:
            g = f["particles"]
            n = len(g["count"])
            data = sum(g[k].id.get_storage_size() for k in g)
            snap_bytes = data / n
            count = int(g["count"][0])
    return {"wall_s": status["wall_s"], "fluid_compute_s": float(fluid),
            "file_bytes": (out / "results.h5").stat().st_size,
            "snapshot_bytes": snap_bytes, "particles": count if snapshots else None}


def spread(xs):
    return f"{statistics.median(xs):.1f} s ({min(xs):.1f}-{max(xs):.1f})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--end-time", type=float, default=1.0, help="simulated seconds (default 1)")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    runs = {False: [], True: []}
    loads = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        # a first run compiles (or loads) the Numba kernels; it is not counted
        one_run(Path(tmp) / "warm-up", 0.05, True)
        for r in range(args.rounds):
            for snap in ((False, True) if r % 2 == 0 else (True, False)):
                out = Path(tmp) / f"r{r}-{int(snap)}"
                res = one_run(out, args.end_time, snap)
                runs[snap].append(res)
                loads.append(os.getloadavg()[0])
                print(f"round {r + 1}: snapshots {'on ' if snap else 'off'} wall "
                      f"{res['wall_s']:.1f} s, fluid {res['fluid_compute_s']:.1f} s",
                      flush=True)
    off, on = runs[False], runs[True]
    ratio_wall = [b["wall_s"] / a["wall_s"] for a, b in zip(off, on)]
    ratio_fluid = [b["fluid_compute_s"] / a["fluid_compute_s"] for a, b in zip(off, on)]
    snap_bytes = on[0]["snapshot_bytes"]
    snaps = int(round(20.0 * args.end_time)) + 1
    summary = {
        "case": str(CASE.relative_to(ROOT)), "end_time_s": args.end_time,
        "rounds": args.rounds, "setting": SNAP, "particles": on[0]["particles"],
        "snapshot_bytes": snap_bytes, "snapshots_per_run": snaps,
        "file_bytes_off": off[0]["file_bytes"], "file_bytes_on": on[0]["file_bytes"],
        "wall_s_off": [x["wall_s"] for x in off], "wall_s_on": [x["wall_s"] for x in on],
        "fluid_s_off": [x["fluid_compute_s"] for x in off],
        "fluid_s_on": [x["fluid_compute_s"] for x in on],
        "wall_ratio_median": statistics.median(ratio_wall),
        "wall_ratio_range": [min(ratio_wall), max(ratio_wall)],
        "fluid_ratio_median": statistics.median(ratio_fluid),
        "load_average": [min(loads), max(loads)],
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "snapshots.json").write_text(json.dumps(summary, indent=2) + "\n")
    md = [
        "# Particle snapshots: cost at the main job's settings",
        "",
        f"`benchmarks/bench_snapshots.py`, {summary['date']}: `{summary['case']}` for "
        f"{args.end_time:g} s of simulated time, with and without `{SNAP}` (every field), "
        f"{args.rounds} interleaved rounds, `cosim run` (three processes) each time; load "
        f"average {min(loads):.1f}-{max(loads):.1f} on this 2-core machine.",
        "",
        "| | wall time, median (range) | fluid compute, median (range) | results.h5 |",
        "|---|---|---|---|",
        f"| snapshots off | {spread(summary['wall_s_off'])} | {spread(summary['fluid_s_off'])} "
        f"| {off[0]['file_bytes'] / 2 ** 20:.1f} MiB |",
        f"| snapshots on (20 Hz) | {spread(summary['wall_s_on'])} | "
        f"{spread(summary['fluid_s_on'])} | {on[0]['file_bytes'] / 2 ** 20:.1f} MiB |",
        "",
        f"- One snapshot of {on[0]['particles']} particles (position, kind, velocity, pressure, "
        f"density in float32) takes {snap_bytes / 1024:.0f} KiB in results.h5 "
        f"({snap_bytes / on[0]['particles']:.1f} B per particle).",
        f"- Wall time with snapshots / without: median {summary['wall_ratio_median']:.3f} "
        f"(rounds {min(ratio_wall):.3f}-{max(ratio_wall):.3f}); fluid compute "
        f"{summary['fluid_ratio_median']:.3f}.",
        "",
    ]
    (RESULTS / "snapshots.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
