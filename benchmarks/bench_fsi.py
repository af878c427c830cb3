"""FSI benchmark: the elastic gate (Antoci et al. 2007) against the experiment, the
light-structure stability limits of the coupling schemes, and the coupling overhead.

    python benchmarks/bench_fsi.py                 # everything (about 25 min here)
    python benchmarks/bench_fsi.py --skip-gate     # only the stability scan (coarse, ~5 min)
    python benchmarks/bench_fsi.py --gate-run runs/elastic_gate_2d   # reuse a finished run

Writes benchmarks/results/fsi.md, fsi.json and elastic_gate.png. Every run goes through
`cosim run` (broker, fluid and structure as three processes); run times are this machine's
wall clock (shared: expect +-30 %).
"""
from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from broker.results import open_results, read_status  # noqa: E402

GATE = ROOT / "cases" / "elastic_gate_2d.toml"
REF = ROOT / "cases" / "data" / "antoci_2007_gate_tip.csv"
RESULTS = ROOT / "benchmarks" / "results"
COARSE = ["fluid.dp=0.0025", "fluid.bodies.gate.layers=2", "fluid.probe_rate=2000",
          "run.end_time=0.03"]


def cosim_run(out: Path, sets, timeout=3600):
    if out.exists():
        shutil.rmtree(out)
    args = [sys.executable, "-m", "broker.cli", "run", str(GATE), "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    t0 = time.perf_counter()
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    return proc, time.perf_counter() - t0


def reference():
    rows = [r for r in csv.reader(line for line in REF.open() if not line.startswith("#"))][1:]
    out = {}
    for series in ("experiment", "antoci_sph"):
        for comp in ("x", "y"):
            pts = np.array([(float(r[2]), float(r[3])) for r in rows
                            if r[0] == series and r[1] == comp])
            pts[:, 1] -= pts[0, 1]   # as the source's own script does
            out[series, comp] = pts
    return out


def gate_result(run: Path, wall: float | None):
    ref = reference()
    with open_results(run / "results.h5") as f:
        assert read_status(f) == "completed", read_status(f)
        t = f["bodies/gate/time"][:]
        tip = f["bodies/gate/tip_position"][:]
        e = f["fluid/bodies/gate/interface_energy"][-1] if \
            "fluid/bodies/gate/interface_energy" in f else None
    status = json.loads((run / "status.json").read_text())
    log = (run / "logs" / "fluid.log").read_text()
    m = re.search(r"(\d+) fluid, (\d+) boundary and (\d+) body", log)
    dx, dz = tip[:, 0] - tip[0, 0], tip[:, 2] - tip[0, 2]
    res = {"fluid_particles": int(m.group(1)), "boundary_particles": int(m.group(2)),
           "body_particles": int(m.group(3)), "wall_s": wall or status["wall_s"],
           "coupling": status.get("coupling"),
           "max_dx_m": float(dx.max()), "t_max_dx_s": float(t[dx.argmax()]),
           "max_dz_m": float(dz.max()), "t_max_dz_s": float(t[dz.argmax()]),
           "created_over_exchanged": None if e is None else float(e[0] / e[1])}
    for series in ("experiment", "antoci_sph"):
        for comp, d in (("x", dx), ("y", dz)):
            pts = ref[series, comp]
            ours = np.interp(pts[:, 0], t, d)
            res[f"{series}_{comp}_max_m"] = float(pts[:, 1].max())
            res[f"{series}_{comp}_rms_diff_m"] = float(np.sqrt(np.mean((ours - pts[:, 1]) ** 2)))
            res[f"{series}_{comp}_max_abs_diff_m"] = float(np.abs(ours - pts[:, 1]).max())
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        for k, (comp, d, lab) in enumerate((("x", dx, "horizontal"), ("y", dz, "vertical"))):
            ax[k].plot(t, 1e3 * d, "k-", label="this code (cosim, SPH + beam)")
            e_ = ref["experiment", comp]
            s_ = ref["antoci_sph", comp]
            ax[k].plot(e_[:, 0], 1e3 * e_[:, 1], "o", color="tab:red", label="experiment")
            ax[k].plot(s_[:, 0], 1e3 * s_[:, 1], "--", color="tab:blue",
                       label="Antoci et al. 2007 (SPH)")
            ax[k].set_xlabel("t [s]")
            ax[k].set_ylabel(f"{lab} tip displacement [mm]")
            ax[k].grid(alpha=0.3)
        ax[0].legend(fontsize=8)
        fig.suptitle("Elastic gate: free-end displacement")
        fig.tight_layout()
        fig.savefig(RESULTS / "elastic_gate.png", dpi=110)
    except ImportError:
        pass
    return res


# the stability scan: the gate's density (structure-to-fluid density ratio) against the
# coupling scheme, each run a `cosim run` through `cosim sweep` (broker.sweep)
SCAN_DENSITIES = (1100.0, 550.0, 330.0, 220.0, 110.0)
SCAN_SCHEMES = (("serial-explicit", []), ("serial-explicit, cfl 0.1", ["fluid.cfl=0.1"]),
                ("serial-implicit", ["coupling.scheme=serial-implicit",
                                     "coupling.relative_tolerance=1e-4"]))


def stability_scan(out_dir: Path | None = None):
    """The scan in a folder of its own per invocation (a sweep started again in an old one
    would take the runs of older code for done)."""
    from broker.sweep import run_sweep, sweep_of
    out_dir = out_dir or Path("/tmp/bench_fsi") / time.strftime("scan-%Y%m%d-%H%M%S")
    table = [(density, scheme, [f"structure.bodies.gate.density={density}", *extra])
             for density in SCAN_DENSITIES for scheme, extra in SCAN_SCHEMES]
    sweep = sweep_of(GATE, COARSE, [sets for _, _, sets in table], out_dir)
    runs = run_sweep(sweep, out_dir)
    rows = []
    for (density, scheme, _), run in zip(table, runs):
        row = {"density": density, "ratio": density / 1000.0, "scheme": scheme,
               "wall_s": round(run.wall_s, 1) if run.wall_s is not None else None,
               "ok": run.status in ("completed", "skipped")}
        try:
            with open_results(run.folder / "results.h5") as f:
                e = f["fluid/bodies/gate/interface_energy"][:]
                t = f["fluid/time"][:]
                it = f["coupling/structure/iterations"][:]
                row["t_end_s"] = float(t[-1]) if len(t) else 0.0
                row["created_over_exchanged"] = float(e[-1, 0] / e[-1, 1]) \
                    if len(e) and e[-1, 1] > 0 else None
                row["iterations_mean"] = float(it.mean()) if len(it) else None
        except OSError:
            pass
        if not row["ok"]:
            row["error"] = run.cause[:160]
        print(row, flush=True)
        rows.append(row)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-gate", action="store_true")
    ap.add_argument("--skip-scan", action="store_true")
    ap.add_argument("--gate-run", help="a finished run directory of cases/elastic_gate_2d.toml")
    a = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = {}
    if not a.skip_gate:
        if a.gate_run:
            run, wall = Path(a.gate_run), None
        else:
            run = Path("/tmp/bench_fsi/gate_full")
            proc, wall = cosim_run(run, [])
            assert proc.returncode == 0, proc.stderr[-2000:]
        out["gate"] = gate_result(run, wall)
        print(out["gate"], flush=True)
    if not a.skip_scan:
        out["stability"] = stability_scan()
    old = json.loads((RESULTS / "fsi.json").read_text()) if (RESULTS / "fsi.json").exists() else {}
    old.update(out)
    (RESULTS / "fsi.json").write_text(json.dumps(old, indent=1) + "\n")
    write_md(old)


def write_md(r):
    lines = ["# FSI benchmark (benchmarks/bench_fsi.py)", ""]
    g = r.get("gate")
    if g:
        c = g.get("coupling") or {}
        lines += [
            "## Elastic gate (cases/elastic_gate_2d.toml, default resolution)", "",
            f"{g['fluid_particles']} fluid, {g['boundary_particles']} wall and "
            f"{g['body_particles']} gate particles (dp = 1 mm, the 5 mm gate as 5 layers), "
            f"20 beam elements, serial-explicit per fluid step: {c.get('windows')} windows, "
            f"wall time {g['wall_s']:.0f} s.", "",
            "| free-end displacement | this code | experiment | Antoci et al. SPH |",
            "|---|---|---|---|",
            f"| max horizontal [mm] | {1e3 * g['max_dx_m']:.1f} (t = {g['t_max_dx_s']:.2f} s) | "
            f"{1e3 * g['experiment_x_max_m']:.1f} | {1e3 * g['antoci_sph_x_max_m']:.1f} |",
            f"| max vertical [mm] | {1e3 * g['max_dz_m']:.1f} (t = {g['t_max_dz_s']:.2f} s) | "
            f"{1e3 * g['experiment_y_max_m']:.1f} | {1e3 * g['antoci_sph_y_max_m']:.1f} |",
            f"| RMS difference from the experiment, horizontal / vertical [mm] | "
            f"{1e3 * g['experiment_x_rms_diff_m']:.1f} / {1e3 * g['experiment_y_rms_diff_m']:.1f}"
            f" | | |",
            f"| largest difference from the experiment, horizontal / vertical [mm] | "
            f"{1e3 * g['experiment_x_max_abs_diff_m']:.1f} / "
            f"{1e3 * g['experiment_y_max_abs_diff_m']:.1f} | | |", "",
            f"Coupling: exchange overhead {c.get('overhead_per_window_us')} us per window, "
            f"{100 * (c.get('overhead_fraction') or 0):.1f} % of the wall time (fluid computed "
            f"{c.get('fluid_compute_s')} s, structure {c.get('structure_compute_s')} s). "
            f"Interface energy created / exchanged: {g['created_over_exchanged']}.", "",
            "![gate](elastic_gate.png)", ""]
    s = r.get("stability")
    if s:
        lines += ["## Light-structure stability (coarse gate, dp = 2.5 mm, 30 ms)", "",
                  "Gate density lowered from the rubber's 1100 kg/m^3; `created/exchanged` is "
                  "the interface energy the coupling itself creates, as a fraction of the "
                  "energy exchanged (the fluid node stops a run above 15 %).", "",
                  "| density ratio | scheme | outcome | created/exchanged | iterations/window "
                  "| wall [s] |", "|---|---|---|---|---|---|"]
        for row in s:
            outcome = "completed" if row["ok"] else \
                f"stopped at t = {row.get('t_end_s', 0):.4f} s"
            ce = row.get("created_over_exchanged")
            it = row.get("iterations_mean")
            lines.append(f"| {row['ratio']:.2f} | {row['scheme']} | {outcome} | "
                         f"{'' if ce is None else f'{ce:.3f}'} | "
                         f"{'' if it is None else f'{it:.1f}'} | {row['wall_s']} |")
        lines.append("")
    (RESULTS / "fsi.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
