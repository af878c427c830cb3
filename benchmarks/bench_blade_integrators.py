"""Symplectic against Verlet on the blade-under-waves cases (issue 17: "let each shipped case
use the cheaper one where its error allows; time to solution at equal error is the figure
that counts"): each case runs through `cosim run` twice, once per integrator, both at once,
one fluid thread each, so the machine's load falls on both alike; the same analysis as
bench_blades.py (the tip's excursions and sway and Fx over the last whole periods after 8 s,
the first wave, the near-bed velocity at the blade) then compares the two with each other and
with the paper.

    python benchmarks/bench_blade_integrators.py                    # m20 (the main job), 25 s
    python benchmarks/bench_blade_integrators.py --cases m05 m10 m20
    python benchmarks/bench_blade_integrators.py --reuse            # re-analyse finished runs
    python benchmarks/bench_blade_integrators.py --reference-cfl 0.1   # and the first wave
                                                                       # at half the step
    python benchmarks/bench_blade_integrators.py --verlet-steps 10 5   # Verlet's corrective
                                                                       # step more often

Results: benchmarks/results/blade_integrators.md and .json. The wall times are the runs'
own (status.json); the Verlet run ends first and the symplectic one then has the machine
to itself, which favours symplectic, so the measured ratio understates Verlet's gain.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
RESULTS = ROOT / "benchmarks" / "results"
INTEGRATORS = ("symplectic", "verlet")
METRICS = ("forward", "backward", "sway", "fx_max", "fx_min", "u_max", "u_min")
PAPER_EXCURSIONS = ("forward", "backward", "sway")


def load_sampler(stop: threading.Event, out: list) -> None:
    while not stop.wait(10.0):
        out.append(os.getloadavg()[0])


def run_pair(bb, key: str, runs: Path, end: float, reuse: bool, tag: str = "",
             sets: tuple = (), integrators: tuple = INTEGRATORS) -> dict:
    """Both integrators of one case at once (with the case keys `sets` changed); returns
    {integrator: analysed run, "pair": when it ran and the 1-minute load every 10 s
    meanwhile}. The pair's record is kept in runs/<key><tag>_pair.json, so a re-analysis
    (--reuse) reports the load the runs saw."""
    record = runs / f"{key}{tag}_pair.json"
    stop, loads = threading.Event(), []
    sampler = threading.Thread(target=load_sampler, args=(stop, loads), daemon=True)
    sampler.start()
    started = time.strftime("%Y-%m-%d %H:%M")
    procs = {}
    for integ in integrators:
        out = runs / f"{key}{tag}_{integ}"
        if reuse and (out / "status.json").exists():
            continue
        args = [sys.executable, "-m", "broker.cli", "run", str(ROOT / "cases" / bb.CASES[key]),
                "--out", str(out), "--overwrite", "--set", f"run.end_time={end}",
                "--set", f"fluid.integrator={integ}"]
        for kv in sets:
            args += ["--set", kv]
        env = dict(os.environ, NUMBA_NUM_THREADS="1")
        log = open(runs / f"{key}{tag}_{integ}.log", "w")
        procs[integ] = (subprocess.Popen(args, cwd=ROOT, env=env, stdout=log,
                                         stderr=subprocess.STDOUT), log)
    for integ, (p, log) in procs.items():
        p.wait()
        log.close()
        print(f"{key} {integ}: exit {p.returncode}", flush=True)
    stop.set()
    if procs:
        record.write_text(json.dumps(dict(started=started, load=loads, end_time=end,
                                          ran=sorted(procs))))
    res = {"pair": json.loads(record.read_text()) if record.exists() else
           dict(started="unknown", load=[], end_time=end, ran=[])}
    for integ in integrators:
        r = bb.run_case(key, runs / f"{key}{tag}_{integ}", list(sets), finished=True)
        r = bb.first_wave(bb.analyse(r, key), key)
        r.pop("_series", None)
        res[integ] = r
    return res


def fluid_setting(run: dict, key: str):
    """A fluid key as the run used it: from the case its results.h5 records, defaults
    filled in (so nothing here restates the case file or the section's defaults)."""
    from broker.results import open_results
    with open_results(Path(run["out"]) / "results.h5") as f:
        return json.loads(f["manifest"].attrs["case"])["fluid"][key]


def reference_table(rows: dict, refs: dict, bb) -> list[str]:
    """The first wave of both integrators at the case's CFL number and at the finer one,
    each against symplectic at the finer one (the time step's own error, as far as halving
    it shows)."""
    L = ["| case | run | first wave: forward / backward / sway [cm] | mean difference from "
         "symplectic at the finer CFL |", "|---|---|---|---|"]
    for key, ref in refs.items():
        cfl = fluid_setting(rows[key]["symplectic"], "cfl")
        fine = fluid_setting(ref["symplectic"], "cfl")
        base = ref["symplectic"].get("first_wave")
        for label, r in ((f"symplectic, CFL {cfl:g}", rows[key]["symplectic"]),
                         (f"Verlet, CFL {cfl:g}", rows[key]["verlet"]),
                         (f"symplectic, CFL {fine:g}", ref["symplectic"]),
                         (f"Verlet, CFL {fine:g}", ref["verlet"])):
            fw = r.get("first_wave")
            if not fw:
                L.append(f"| {key} | {label} | {r.get('cause') or 'no first wave'} | - |")
                continue
            d = ([rel(fw[k], base[k]) for k in PAPER_EXCURSIONS] if base else [])
            dd = f"{100 * sum(d) / len(d):.1f} %" if d else "-"
            L.append(f"| {key} | {label} | {100 * fw['forward']:.2f} / "
                     f"{100 * fw['backward']:.2f} / {100 * fw['sway']:.2f} | {dd} |")
    return L


def verlet_steps_table(rows: dict, steps: dict, refs: dict) -> list[str]:
    """Verlet with other corrective intervals against symplectic at 25 s, and their first
    wave against the time-step reference where there is one."""
    L = ["| case | verlet_steps | wall [min] | forward / backward / sway [cm] | Fx max / min "
         "[N] | against symplectic: forward / backward / sway / Fx max / Fx min | first "
         "wave against symplectic at the finer CFL |", "|---|---|---|---|---|---|---|"]
    for key, by_n in steps.items():
        s = rows[key]["symplectic"]
        base = refs.get(key, {}).get("symplectic", {}).get("first_wave")
        default = fluid_setting(rows[key]["verlet"], "verlet_steps")
        for n, r in [(default, rows[key]["verlet"])] + sorted(by_n.items(), reverse=True):
            if not r.get("analysed"):
                L.append(f"| {key} | {n} | {r['wall_s'] / 60:.1f} | "
                         f"{r.get('cause') or 'no analysis'} | - | - | - |")
                continue
            d = " / ".join(f"{100 * rel(r[k], s[k]):.1f} %"
                           for k in ("forward", "backward", "sway", "fx_max", "fx_min"))
            fw = r.get("first_wave")
            dd = "-"
            if base and fw:
                dd = f"{100 * sum(rel(fw[k], base[k]) for k in PAPER_EXCURSIONS) / 3:.1f} %"
            L.append(f"| {key} | {n}{' (default)' if n == default else ''} | {r['wall_s'] / 60:.1f} "
                     f"| {100 * r['forward']:.1f} / {100 * r['backward']:.1f} / "
                     f"{100 * r['sway']:.1f} | {r['fx_max']:+.3f} / {r['fx_min']:+.3f} | {d} "
                     f"| {dd} |")
    return L


def cpu() -> str:
    from bench_sph_ab import cpu_name
    return f"{cpu_name()}, {os.cpu_count()} cores"


def rel(a, b):
    return abs(a - b) / abs(b) if a is not None and b not in (None, 0) else None


def table(rows: dict, bb) -> list[str]:
    L = ["| case | integrator | status | wall [min] | fluid steps/s | forward / backward / "
         "sway [cm] | Fx max / min [N] | u at the blade max / min [m/s] | first wave: "
         "forward / backward / sway [cm] | mean difference from the paper (3 excursions) |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for key, res in rows.items():
        paper = bb.PAPER[key]
        for integ in INTEGRATORS:
            r = res[integ]
            st = "ran" if r.get("analysed") else (r.get("cause") or "no analysis")
            cm = lambda k: f"{100 * r[k]:.1f}" if r.get(k) is not None else "-"
            fw = r.get("first_wave", {})
            fwcm = lambda k: f"{100 * fw[k]:.1f}" if k in fw else "-"
            errs = [rel(r.get(k), paper.get(k)) for k in PAPER_EXCURSIONS if paper.get(k)]
            err = (f"{100 * sum(errs) / len(errs):.0f} %" if errs and None not in errs
                   else "-")
            L.append(f"| {key} | {integ} | {st} | {r['wall_s'] / 60:.1f} | "
                     f"{r.get('steps_per_s', float('nan')):.1f} | {cm('forward')} / "
                     f"{cm('backward')} / {cm('sway')} | {r.get('fx_max', float('nan')):+.3f} "
                     f"/ {r.get('fx_min', float('nan')):+.3f} | "
                     f"{r.get('u_max', float('nan')):.3f} / {r.get('u_min', float('nan')):.3f}"
                     f" | {fwcm('forward')} / {fwcm('backward')} / {fwcm('sway')} | {err} |")
    L += ["", "Verlet against symplectic, the same case (|verlet - symplectic| / |symplectic|; "
          "wall ratio = symplectic / Verlet):", "",
          "| case | wall ratio | " + " | ".join(METRICS) + " |",
          "|---|---|" + "---|" * len(METRICS)]
    for key, res in rows.items():
        s, v = res["symplectic"], res["verlet"]
        d = [rel(v.get(k), s.get(k)) for k in METRICS]
        L.append(f"| {key} | {s['wall_s'] / v['wall_s']:.2f} | "
                 + " | ".join("-" if x is None else f"{100 * x:.1f} %" for x in d) + " |")
    return L


def main(argv=None) -> int:
    import bench_blades as bb
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", default=["m20"], choices=["m05", "m10", "m20"])
    ap.add_argument("--end-time", type=float, default=25.0)
    ap.add_argument("--runs", default=str(ROOT / "runs" / "bench_blade_integrators"))
    ap.add_argument("--reuse", action="store_true",
                    help="analyse the runs already finished in --runs")
    ap.add_argument("--reference-cfl", type=float, default=None,
                    help="also run both integrators to the end of the first wave at this "
                         "CFL number (the time-step reference; e.g. 0.1, half the cases')")
    ap.add_argument("--reference-cases", nargs="+", choices=["m05", "m10", "m20"],
                    help="the cases of the reference runs (default: --cases)")
    ap.add_argument("--verlet-steps", type=int, nargs="*", default=[],
                    help="also run Verlet with these corrective intervals (fluid.verlet_steps;"
                         " the default is 40) on --verlet-steps-cases, to the end time")
    ap.add_argument("--verlet-steps-cases", nargs="+", default=["m20"],
                    choices=["m05", "m10", "m20"])
    a = ap.parse_args(argv)
    runs = Path(a.runs)
    runs.mkdir(parents=True, exist_ok=True)
    rows = {key: run_pair(bb, key, runs, a.end_time, a.reuse) for key in a.cases}
    refs = {}
    if a.reference_cfl:
        for key in a.reference_cases or a.cases:
            refs[key] = run_pair(bb, key, runs, bb.SWEEP_END, a.reuse,
                                 tag=f"_cfl{a.reference_cfl:g}",
                                 sets=(f"fluid.cfl={a.reference_cfl}",))
    steps = {}
    for key in (a.verlet_steps_cases if a.verlet_steps else []):
        steps[key] = {n: run_pair(bb, key, runs, a.end_time, a.reuse, tag=f"_vs{n}",
                                  sets=(f"fluid.verlet_steps={n}",),
                                  integrators=("verlet",))["verlet"]
                      for n in a.verlet_steps}

    def when(runs_by_case):
        """When each case's runs started and the 1-minute load meanwhile (min/median/max)."""
        def load(x):
            return (f"{min(x):.2f} / {sorted(x)[len(x) // 2]:.2f} / {max(x):.2f}" if x
                    else "not recorded")
        return "; ".join(f"{k} started {r['pair']['started']}, load {load(r['pair']['load'])}"
                         for k, r in runs_by_case.items())
    L = ["# Symplectic or Verlet on the blade cases (`benchmarks/bench_blade_integrators.py`)",
         "",
         f"{a.end_time:g} s of each case at its own dp, both integrators at once, one fluid "
         "thread each (the Verlet run ends first, after which the symplectic run has the "
         "machine to itself: the wall ratio understates Verlet's gain). 1-minute load during "
         f"each pair's runs, min / median / max: {when(rows)}. Machine: {cpu()}. Analysis as in "
         "bench_blades.py: the last whole periods after 8 s (up to 6); the first wave "
         f"{bb.FIRST_WAVE[0]}-{bb.FIRST_WAVE[1]} s; u: the u_blade probe's horizontal "
         "velocity. Paper: El Rahi et al. 2023, 10.2 / 7.1 / 17.4 cm for the 20 cm blade.",
         ""] + table(rows, bb)
    if refs:
        L += ["", f"## The time step's share: the first wave at CFL {a.reference_cfl:g}", "",
              f"Both integrators again, to {bb.SWEEP_END:g} s at the finer CFL number, both at "
              f"once as above ({when(refs)}). The first wave ({bb.FIRST_WAVE[0]}-"
              f"{bb.FIRST_WAVE[1]} s) of every run against symplectic at the finer CFL: how "
              "far each integrator at the case's time step is from the solution with half "
              "the step.", ""] + reference_table(rows, refs, bb)
    if steps:
        L += ["", "## Verlet's corrective step: other intervals", "",
              f"Verlet with a corrective (Euler) step every `verlet_steps` steps, {a.end_time:g} s "
              "of the case (wall times: each run's own, not side by side with the symplectic run). "
              "Differences: |run - symplectic| / |symplectic| over the last periods; the first "
              "wave against symplectic at the finer CFL (mean over the three excursions).", ""]
        L += verlet_steps_table(rows, steps, refs)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "blade_integrators.md").write_text("\n".join(L) + "\n")
    (RESULTS / "blade_integrators.json").write_text(json.dumps(
        dict(end_time=a.end_time, rows=rows, references=refs, verlet_steps=steps), indent=1,
        default=str))
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
