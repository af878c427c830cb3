"""How much of the pair loop is the search for neighbours, and so the most a neighbour list
could save (issue 17: "a neighbour list reused over several steps with a skin ... chosen by
measurement"). A list built every few steps spares the candidate tests (the distance test of
every particle in the cell ranges that are not neighbours), not the pair terms, so the loop
with the pair terms removed bounds its gain.

    python benchmarks/bench_candidates.py            # 3-D dam break, 1 thread, 5 rounds
    python benchmarks/bench_candidates.py --threads 2 --rounds 3

The script copies this tree's fluid_node into a temporary folder and edits one place of that
copy's pair loop: after the distance test, a neighbour's r^2 is summed into a's density rate
and the pair terms are skipped (the sum keeps LLVM from deleting the loop). Everything else
(binning, the forward cell ranges, the structure-of-arrays copy, the per-particle scaling) is
the shipped code. Each measurement is its own process: the 3-D DualSPHysics dam break
(173,675 particles) after 3 steps, binned, then the force evaluation timed `--evals` times;
the full loop and the candidates-only loop alternate, round by round.

Results: benchmarks/results/candidates.md and .json.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT / "benchmarks"))

DISTANCE_TEST = """                                            if r2 >= four_h2:
                                                continue
"""
CANDIDATES_ONLY = DISTANCE_TEST + """                                            dra += r2
                                            continue
"""


def candidates_only_tree(tmp: Path) -> Path:
    tree = tmp / "candidates_only"
    shutil.copytree(ROOT / "fluid_node", tree / "fluid_node",
                    ignore=shutil.ignore_patterns("__pycache__"))
    scheme = tree / "fluid_node" / "sph" / "scheme.py"
    src = scheme.read_text()
    if src.count(DISTANCE_TEST) != 1:
        raise SystemExit("bench_candidates: the pair loop's distance test is not where this "
                         "script expects it (fluid_node/sph/scheme.py changed): update "
                         "DISTANCE_TEST")
    scheme.write_text(src.replace(DISTANCE_TEST, CANDIDATES_ONLY))
    return tree


def worker(evals: int) -> dict:
    import numba
    from bench_sph import dam_break_3d_dsph
    from fluid_node.sph import FluidSolver
    s = FluidSolver(dam_break_3d_dsph())
    for _ in range(3):
        s.step(s.stable_dt())
    s._bin(False)
    ts = []
    for _ in range(evals):
        t0 = time.perf_counter()
        s._interact()
        ts.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(ts), "min_s": min(ts), "n": s.n,
            "threads": numba.get_num_threads(), "load": os.getloadavg()[0]}


def run(tree: Path, threads: int, evals: int) -> dict:
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads),
               PYTHONPATH=os.pathsep.join([str(tree), str(ROOT)]))
    r = subprocess.run([sys.executable, __file__, "--worker", str(evals)], env=env,
                       capture_output=True, text=True, cwd=tree)
    if r.returncode:
        raise RuntimeError(f"{tree} x{threads} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    from bench_sph_ab import cpu_name
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--evals", type=int, default=7)
    ap.add_argument("--worker", type=int)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(a.worker)))
        return 0
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"full": ROOT, "candidates_only": candidates_only_tree(Path(tmp))}
        for th in a.threads:
            for name, tree in trees.items():   # compile (or load the cache) before timing
                run(tree, th, 1)
            for rnd in range(a.rounds):
                for name, tree in trees.items():
                    r = run(tree, th, a.evals)
                    rows.setdefault(f"{th}", {}).setdefault(name, []).append(r)
                    print(th, rnd, name, r, flush=True)
    L = ["# The neighbour search's share of the pair loop (`benchmarks/bench_candidates.py`)", "",
         f"{time.strftime('%Y-%m-%d %H:%M')}, {cpu_name()}, {os.cpu_count()} cores. 3-D "
         "DualSPHysics dam break, 173,675 particles, after 3 steps; seconds per force "
         f"evaluation, the median of {a.evals} in each process, {a.rounds} alternating rounds "
         "(median over the rounds, and range). 'candidates only': the shipped loop with the "
         "pair terms removed after the distance test (what a neighbour list would spare).", "",
         "| threads | full loop [s] | candidates only [s] | share (per-round median, range) "
         "| most a neighbour list could gain | 1-minute load |", "|---|---|---|---|---|---|"]
    for th, d in rows.items():
        full = [r["median_s"] for r in d["full"]]
        cand = [r["median_s"] for r in d["candidates_only"]]
        share = [c / f for c, f in zip(cand, full)]
        loads = [r["load"] for v in d.values() for r in v]
        L.append(f"| {th} | {statistics.median(full):.3f} ({min(full):.3f}-{max(full):.3f}) | "
                 f"{statistics.median(cand):.3f} ({min(cand):.3f}-{max(cand):.3f}) | "
                 f"{100 * statistics.median(share):.0f} % ({100 * min(share):.0f}-"
                 f"{100 * max(share):.0f} %) | {1 / (1 - statistics.median(share)):.2f}x | "
                 f"{min(loads):.2f}-{max(loads):.2f} |")
    L += ["", "The bound assumes a list that costs nothing to build or to walk; a real one is "
          "rebuilt every few steps with a skin (more pairs to test than the 2h ones) and is "
          "walked through an index per pair."]
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "candidates.md").write_text("\n".join(L) + "\n")
    (RESULTS / "candidates.json").write_text(json.dumps(rows, indent=1))
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
