"""GPU benchmark of the CUDA path (fluid.device = "cuda", issue 14): one prepared call.

    python benchmarks/bench_gpu.py --out "$OUT"            # on a GPU machine: every part
    python benchmarks/bench_gpu.py --out "$OUT" --blade    # part 5 again, longer, if time is left
    NUMBA_ENABLE_CUDASIM=1 python benchmarks/bench_gpu.py --smoke   # here: the script's check

One call does it all within --budget (540 s by default: a lent task has 15 minutes of
device time in all, its start included, and one command may run 10): the parts run in
order of what matters most, each within its own limit and what is left of the budget, and
a part that runs out is recorded as such while the others' figures stay.

What it measures, each part in its own process (so one failure does not lose the rest) and
time-boxed; the figures go to <out>/gpu.json and gpu.md as they come:
  1. the device: name, compute capability, driver, CPU cores, load average;
  2. the CUDA path against the CPU path, step for step, on the small scenes of
     tests/fluid/cuda_scenes.py (on the real GPU: the tests check them under the simulator);
  3. particle-steps per second of the 3-D dam break at DualSPHysics' settings
     (benchmarks/bench_sph.py, the anchors' case) at about 170 k and 1.7 M particles,
     symplectic and Verlet, JIT compile time apart;
  4. the CPU path on the same machine's cores, 170 k particles, for the ratio;
  5. the coupled 3-D blade cell (cases/blade_cell_3d_l20.toml) through `cosim run` for a
     few hundred steps: simulated seconds per wall second, and the exchange's share,
     estimated against the same fluid stepped alone.
A particle-step is one particle advanced by one step (symplectic: two force evaluations).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: dp of the 3-D dam break for about 1.7 M particles (171,496 at 0.0085; N ~ dp^-3)
DP_1M7 = 0.0085 / 10 ** (1 / 3)


def _throughput(spec: dict) -> dict:
    """Build the scene, take warm-up steps, then step until `seconds` of wall time (at
    least `min_steps`); particle-steps per second over the timed steps."""
    from benchmarks.bench_sph import dam_break_3d_dsph
    from fluid_node.sph import FluidSolver
    sec = dam_break_3d_dsph(dp=spec["dp"])
    sec.update(device=spec["device"], integrator=spec["integrator"], threads=spec["threads"])
    t0 = time.perf_counter()
    s = FluidSolver(sec)
    build = time.perf_counter() - t0
    sync = (lambda: s._gpu.synchronize()) if s._gpu is not None else (lambda: None)
    for _ in range(spec["warm"]):
        s.step(s.stable_dt())
    sync()
    t0 = time.perf_counter()
    steps = 0
    while steps < spec["min_steps"] or time.perf_counter() - t0 < spec["seconds"]:
        s.step(s.stable_dt())
        steps += 1
    sync()
    wall = time.perf_counter() - t0
    d = s.diagnostics()
    return dict(spec, particles=s.n, steps=steps, wall_s=wall, build_s=build,
                compile_s=s.compile_seconds, rate=s.n * steps / wall,
                sim_time=s.time, rho_range=[d["rho_min"], d["rho_max"]])


def _device() -> dict:
    import numba
    info = {"cpu_count": os.cpu_count(), "loadavg": list(os.getloadavg()),
            "numba": numba.__version__}
    info["simulator"] = os.environ.get("NUMBA_ENABLE_CUDASIM", "0") not in ("", "0")
    try:
        from numba import cuda
        dev = cuda.get_current_device()
        info.update(gpu=dev.name.decode() if isinstance(dev.name, bytes) else str(dev.name),
                    compute_capability=list(dev.compute_capability))
        try:
            info["driver"] = list(cuda.cudadrv.driver.driver.get_version())
        except Exception:
            pass
        free, total = cuda.current_context().get_memory_info()
        info["gpu_memory_gib"] = total / 2 ** 30
    except Exception as e:
        info["gpu_error"] = f"{type(e).__name__}: {e}"
    return info


def _scenes(names: list[str]) -> dict:
    """The scenes' comparisons; after each, what is done so far goes to stdout as an @@
    line, so that a part stopped by its time limit keeps the scenes it finished."""
    from tests.fluid import cuda_scenes
    out = {}
    for name in names:
        out[name] = cuda_scenes.SCENES[name]()
        print("@@" + json.dumps(out), flush=True)
    return out


def _blade_cell(spec: dict) -> dict:
    """The coupled 3-D blade cell on the GPU through cosim run, and its fluid alone."""
    import tomllib
    from fluid_node.sph import FluidSolver
    case = ROOT / "cases" / "blade_cell_3d_l20.toml"
    out = Path(spec["out"]) / "blade_cell_3d"
    args = [sys.executable, "-m", "broker.cli", "run", str(case), "--out", str(out),
            "--set", 'fluid.device="cuda"', "--set", f"run.end_time={spec['end_time']}"]
    t0 = time.perf_counter()
    rc, stdout, stderr = _run_group(args, spec["timeout"])
    wall = time.perf_counter() - t0
    res = {"rc": rc, "wall_s": wall, "end_time": spec["end_time"],
           "tail": (stderr + stdout)[-1500:]}
    if rc is None:
        res["error"] = f"cosim run timed out after {spec['timeout']} s (its processes killed)"
    status = out / "status.json"
    if status.exists():
        res["status"] = json.loads(status.read_text())
    # the same fluid without the blade, stepped alone, over the same simulated time
    fluid = tomllib.loads(case.read_text())["fluid"]
    fluid.pop("bodies", None)
    fluid.pop("node", None)
    fluid.update(device="cuda")
    t0 = time.perf_counter()
    s = FluidSolver(fluid)
    res["alone_build_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    steps = 0
    while s.time < spec["end_time"]:
        s.step(min(s.stable_dt(), spec["end_time"] - s.time))
        steps += 1
    s._gpu.synchronize()
    res.update(alone_wall_s=time.perf_counter() - t0, alone_steps=steps, particles=s.n)
    return res


def _run_group(args: list, timeout: float) -> tuple:
    """Run a command in its own process group; at the time limit the whole group is stopped
    (a `cosim run` leaves no broker or node behind on the GPU). Returns (rc or None when it
    timed out, its stdout, its stderr)."""
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
        return proc.returncode, out, err
    except subprocess.TimeoutExpired:
        # SIGTERM first: `cosim run` then stops its nodes (each in its own session; they
        # also get SIGTERM from the kernel when the launcher dies)
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate()
        return None, out, err


def _run_part(name: str, spec: dict, timeout: float) -> dict:
    """One part in its own process (Numba's CUDA target, or the simulator, is chosen at
    import), with a hard time limit; a part that runs out keeps what it reported so far
    (its last @@ line) beside the error."""
    code = (f"import json, sys; sys.path.insert(0, {str(ROOT)!r}); "
            f"from benchmarks.bench_gpu import {name}; "
            f"print('@@' + json.dumps({name}(json.loads({json.dumps(json.dumps(spec))}))))")
    t0 = time.perf_counter()
    rc, out, err = _run_group([sys.executable, "-c", code], timeout)
    lines = [ln for ln in out.splitlines() if ln.startswith("@@")]
    partial = json.loads(lines[-1][2:]) if lines else {}
    if rc is None:
        return dict(partial, error=f"timed out after {timeout:.0f} s")
    if rc != 0 or not lines:
        return dict(partial, error=f"rc {rc}", stderr=err[-2500:],
                    seconds=time.perf_counter() - t0)
    return partial


# the parts _run_part calls by name, each with its spec
def device_part(spec):
    return _device()


def scenes_part(spec):
    return _scenes(spec["names"])


def throughput_part(spec):
    return _throughput(spec)


def blade_part(spec):
    return _blade_cell(spec)


def report(res: dict) -> str:
    lines = ["# GPU benchmark (benchmarks/bench_gpu.py)", ""]
    dev = res.get("device", {})
    lines.append(f"Device: {dev.get('gpu', '?')} (compute capability "
                 f"{dev.get('compute_capability', '?')}, {dev.get('gpu_memory_gib', 0):.0f} GiB"
                 f"{', SIMULATOR' if dev.get('simulator') else ''}); {dev.get('cpu_count')} "
                 f"CPU cores; load average {dev.get('loadavg')}; written {res['written']}.")
    lines += ["", "## CUDA against CPU, step for step (largest gap / field magnitude)", ""]
    flat = {}
    for name, r in res.get("scenes", {}).items():   # (the mdbc scene holds two variants)
        parts = {k: v for k, v in r.items() if isinstance(v, dict) and "gaps" in v} \
            if isinstance(r, dict) and "gaps" not in r else {}
        if parts:
            flat.update({f"{name} {k}": v for k, v in parts.items()})
        else:
            flat[name] = r
    for name, r in flat.items():
        if isinstance(r, dict) and "gaps" in r:
            g = ", ".join(f"{k} {v:.1e}" for k, v in r["gaps"].items())
            lines.append(f"- {name} ({r['n']} particles): {g}; order "
                         f"{'same' if r['same_order'] else 'DIFFERENT'}")
        else:
            lines.append(f"- {name}: {r}")
    lines += ["", "## 3-D dam break, DualSPHysics settings", "",
              "| path | integrator | threads | particles | steps | wall [s] | particle-steps/s "
              "| compile [s] |", "|---|---|---|---|---|---|---|---|"]
    for r in res.get("throughput", []):
        if "error" in r:
            lines.append(f"| {r.get('device')} | {r.get('integrator')} | | | | | error: "
                         f"{r['error']} | |")
            continue
        lines.append(f"| {r['device']} | {r['integrator']} | {r['threads'] or 'all'} | "
                     f"{r['particles']:,} | {r['steps']} | {r['wall_s']:.2f} | "
                     f"{r['rate']:.3g} | {r['compile_s']:.1f} |")
    b = res.get("blade_cell")
    if b:
        lines += ["", "## Coupled 3-D blade cell", ""]
        if "error" in b:
            lines.append(f"error: {b}")
        else:
            st = b.get("status", {})
            lines.append(f"cosim run to t = {b['end_time']} s: rc {b['rc']}, wall {b['wall_s']:.1f}"
                         f" s (run status: {st.get('state')}, its wall {st.get('wall_s')}); "
                         f"the fluid alone: {b['alone_steps']} steps in "
                         f"{b['alone_wall_s']:.1f} s ({b['particles']:,} particles).")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"),
                    help="folder for gpu.json / gpu.md (default benchmarks/results)")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny sizes and steps: checks the script (under the simulator)")
    ap.add_argument("--blade", action="store_true",
                    help="run part 5 only (the coupled 3-D blade cell), adding to gpu.json")
    ap.add_argument("--budget", type=float, default=None,
                    help="seconds the whole call may take (default 540: the device tool's "
                         "10-minute command limit, less the copying of the results; 3600 "
                         "with --smoke); each part stops at its own limit or at what is "
                         "left of this")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"written": time.strftime("%Y-%m-%d %H:%M:%S")}

    def save():
        (out / "gpu.json").write_text(json.dumps(res, indent=1))
        (out / "gpu.md").write_text(report(res))

    smoke = a.smoke
    budget = a.budget if a.budget is not None else (3600.0 if smoke else 540.0)
    deadline = time.perf_counter() + budget

    def run(name, spec, limit):
        """A part within its own limit and what is left of the call's budget."""
        left = deadline - time.perf_counter()
        if left < 10:
            return {"error": f"not run: the call's {budget:.0f} s budget was spent"}
        return _run_part(name, spec, min(limit, left))

    if a.blade:   # part 5 only, beside what an earlier call wrote
        old = out / "gpu.json"
        if old.exists():
            res = dict(json.loads(old.read_text()), written=res["written"])
        res["blade_cell"] = run("blade_part", {"out": str(out), "end_time": 0.05,
                                               "timeout": 270}, 330)
        save()
        print(report(res))
        return
    res["device"] = run("device_part", {}, 30)
    save()
    # (spec, time limit [s]) in order of what matters most, so that a call cut short by
    # the budget loses the least: the step on the card against the CPU's (every kernel
    # and feature set, once), the 171 k and 1.7 M throughput, the CPU beside it, the
    # coupled blade, Verlet, then the rest of the comparisons. 171 k particles build in
    # seconds, 1.7 M in about a minute.
    first = ["dam_break_3d", "mdbc", "shifting", "sps_box", "body_dynamic"]
    rest = ["periodic_box", "point_forces", "loss_and_nonfinite", "dam_break_2d",
            "flume_verlet"]
    tput = (lambda **k: ("throughput_part", dict(dict(threads=0, warm=20, min_steps=50,
                                                      seconds=15.0), **k)))
    plan = ([("scenes_part", {"names": ["periodic_box"]}, 900),
             (*tput(device="cuda", dp=0.1, integrator="symplectic", threads=1, warm=1,
                    min_steps=1, seconds=0.0), 900)] if smoke else
            [("scenes_part", {"names": first}, 75),
             (*tput(device="cuda", dp=0.0085, integrator="symplectic", seconds=20.0), 80),
             (*tput(device="cuda", dp=DP_1M7, integrator="symplectic", warm=5, min_steps=10,
                    seconds=30.0), 130),
             (*tput(device="cpu", dp=0.0085, integrator="symplectic", warm=2, min_steps=3),
              50),
             ("blade_part", {"out": str(out), "end_time": 0.02, "timeout": 110}, 170),
             (*tput(device="cuda", dp=0.0085, integrator="verlet"), 60),
             ("scenes_part", {"names": rest}, 60)])
    res["scenes"], res["throughput"] = {}, []
    for name, spec, limit in plan:
        r = run(name, spec, limit)
        if name == "scenes_part":
            res["scenes"].update(r if "error" not in r else {", ".join(spec["names"]): r})
        elif name == "blade_part":
            res["blade_cell"] = r
        else:
            res["throughput"].append(dict(spec, **r))
        save()
        print(name, json.dumps(r)[:300], flush=True)
    print(report(res))


if __name__ == "__main__":
    main()
