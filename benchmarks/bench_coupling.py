"""Coupling round trip per window over Zenoh loopback, for 20, 200 and 2000 nodes.

Three OS processes, as in a real run: this process is the broker (embedded router), and it
starts a first participant (writes loads [n, 3] x 2, reads states [n, 13]) and a second
(the reverse) that do no solver work. The first participant times each `advance()` (send
its loads, the peer's receive-copy-send, receive the state and the verdict), which is the
coupling cost a solver pays per serial-explicit window. Figures: median, p10, p90, p99 in
microseconds, written to benchmarks/results/coupling.json and coupling.md.

    python benchmarks/bench_coupling.py [--windows 3000] [--nodes 20 200 2000]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from broker.broker import Broker  # noqa: E402
from protocol.data import BodyState, NodalLoads  # noqa: E402
from protocol.participant import Participant  # noqa: E402
from protocol.session import free_tcp_port  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def case_for(windows: int, scheme: str) -> dict:
    return {
        "run": {"name": "bench", "end_time": float(windows), "join_timeout": 30.0},
        "coupling": {"participants": ["first", "second"], "scheme": scheme, "window": 1.0,
                     "acceleration": "constant", "relaxation": 0.5, "max_iterations": 5,
                     "on_max_iterations": "stop", "relative_tolerance": 1e-8,
                     "absolute_tolerance": 1e-14, "iqn_reuse_windows": 0,
                     "exchange": [{"data": "loads", "from": "first", "to": "second",
                                   "bodies": ["body"]},
                                  {"data": "state", "from": "second", "to": "first",
                                   "bodies": ["body"]}]},
        "network": {"router": "", "port": 0, "listen": "tcp/127.0.0.1:0"},
        "output": {"flush_interval": 0.5, "progress_interval": 1e9},
        "first": {"node": "bench"}, "second": {"node": "bench"},
    }


def participant_main(role: str, nodes: int, run_id: str, endpoint: str, out: str) -> None:
    if os.environ.get("BENCH_SWITCH"):
        sys.setswitchinterval(float(os.environ["BENCH_SWITCH"]))
    p = Participant(role, "bench", run_id=run_id, connect=[endpoint])
    p.join()
    body = "body"
    loads = NodalLoads(np.ones((nodes, 3)), np.zeros((nodes, 3)))
    state = BodyState.at_rest(np.zeros((nodes, 3)))
    p.write(body, loads if role == "first" else state)
    p.initialize(bodies={body: nodes})
    times = []
    while p.is_coupling_ongoing():
        dt = p.max_window_size()
        p.read(body)
        p.write(body, loads if role == "first" else state)
        t0 = time.perf_counter()
        p.advance(dt)
        times.append(time.perf_counter() - t0)
    p.finalize()
    if role == "first":
        np.save(out, np.array(times))


def measure(nodes: int, windows: int, scheme: str = "serial-explicit",
            cores: list[int] | None = None) -> dict:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = f"bench-{nodes}-{os.getpid()}"
    with tempfile.TemporaryDirectory() as tmp:
        broker = Broker(case_for(windows, scheme), case_source="", run_id=run_id,
                        out_dir=Path(tmp), listen=endpoint, router=None, command=["bench"])
        code = {}
        th = threading.Thread(target=lambda: code.setdefault("rc", broker.run()))
        th.start()
        out = Path(tmp) / "times.npy"
        pin = (lambda: os.sched_setaffinity(0, cores)) if cores else None
        procs = [subprocess.Popen([sys.executable, __file__, "--role", role, "--nodes",
                                   str(nodes), "--run-id", run_id, "--endpoint", endpoint,
                                   "--times", str(out)], preexec_fn=pin)
                 for role in ("first", "second")]
        for pr in procs:
            pr.wait()
        th.join()
        times = np.load(out)[50:] * 1e6  # drop the warm-up windows
    return {"nodes": nodes, "windows": int(times.size), "scheme": scheme,
            "cores": "same core" if cores else "any core",
            "median_us": float(np.median(times)), "p10_us": float(np.percentile(times, 10)),
            "p90_us": float(np.percentile(times, 90)), "p99_us": float(np.percentile(times, 99)),
            "broker_exit": code.get("rc")}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role")
    ap.add_argument("--nodes", type=int, nargs="*", default=[20, 200, 2000])
    ap.add_argument("--run-id")
    ap.add_argument("--endpoint")
    ap.add_argument("--times")
    ap.add_argument("--windows", type=int, default=3000)
    args = ap.parse_args()
    if args.role:
        if os.environ.get("BENCH_PROFILE"):
            import cProfile
            cProfile.runctx("participant_main(args.role, args.nodes[0], args.run_id, "
                            "args.endpoint, args.times)", globals(), locals(),
                            f"/tmp/prof_{args.role}.out")
        else:
            participant_main(args.role, args.nodes[0], args.run_id, args.endpoint, args.times)
        return
    rows = [measure(n, args.windows, cores=cores) for cores in (None, [0]) for n in args.nodes]
    RESULTS.mkdir(parents=True, exist_ok=True)
    meta = {"machine": f"{os.cpu_count()} cores", "date": time.strftime("%Y-%m-%d %H:%M"),
            "note": "round trip of one serial-explicit window, first participant's advance()"}
    (RESULTS / "coupling.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = ["| nodes | participants on | median us | p10 us | p90 us | p99 us |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['nodes']} | {r['cores']} | {r['median_us']:.0f} | {r['p10_us']:.0f} | "
              f"{r['p90_us']:.0f} | {r['p99_us']:.0f} |" for r in rows]
    (RESULTS / "coupling.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
