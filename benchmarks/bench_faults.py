"""Faults measured: for each, how long the run takes to stop and what the results keep.

    python benchmarks/bench_faults.py [--repeat N]

Every fault is made with real processes on the partitioned oscillator (cases/oscillator.toml,
serial-explicit, 10 ms windows), as tests/coupling/test_reliability.py makes them; this
script times them. "stop" is the wall time from the fault (the signal sent, or the last
window recorded before a stall or a write failure) to the launcher's exit; "kept" is what
results.h5 holds afterwards, checked for consistency (every dataset as long as the windows,
windows 0..n-1, times increasing). Medians over --repeat runs (default 3) with the range;
the load average is printed beside them (the machine is shared). Writes
benchmarks/results/faults.md and .json.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.coupling.test_reliability import (EXPLICIT, SLEEPY, _assert_consistent,  # noqa: E402
                                             _children, _windows)

OSC = str(ROOT / "cases" / "oscillator.toml")
LONG = ["--set", "run.end_time=10000", "--set", "output.flush_interval=0.1", *EXPLICIT]


def launch(out: Path, *args, preexec_fn=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "broker.cli", "run", OSC, "--out", str(out),
                             *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=preexec_fn)


def wait_windows(out: Path, n: int, proc: subprocess.Popen, limit=120.0) -> None:
    end = time.monotonic() + limit
    while _windows(out) <= n:
        if proc.poll() is not None or time.monotonic() > end:
            raise RuntimeError(f"the run did not reach {n} windows: {proc.communicate()}")
        time.sleep(0.05)


def watch_until_exit(out: Path, proc: subprocess.Popen) -> tuple[float, float, str]:
    """(exit time, time the window count last grew, last stderr line), both monotonic."""
    last_n, last_change = -1, time.monotonic()
    while proc.poll() is None:
        n = _windows(out)
        if n != last_n:
            last_n, last_change = n, time.monotonic()
        time.sleep(0.05)
    ended = time.monotonic()
    err = proc.communicate()[1].strip().splitlines()
    return ended, last_change, err[-1] if err else ""


def kept(out: Path) -> str:
    from broker.results import open_results, read_status
    try:
        with open_results(out / "results.h5") as f:
            if "coupling" not in f:     # ended before the first window
                return f"no windows (start-up); status `{read_status(f)[:90]}`"
    except Exception as e:  # noqa: BLE001
        return f"UNREADABLE: {type(e).__name__}: {e}"
    try:
        got = _assert_consistent(out / "results.h5")
        return f"{got['mass1']} windows, consistent; status `{got['status'][:90]}`"
    except Exception as e:  # noqa: BLE001
        return f"INCONSISTENT: {type(e).__name__}: {e}"


def signal_child(out: Path, which: str, sig: int, limit_kib=None, extra=()):
    def fault(tmp: Path):
        proc = launch(tmp, *LONG, *extra)
        wait_windows(tmp, 50, proc)
        kids = _children(proc.pid)
        pid = proc.pid if which == "launcher" else next(
            p for p, c in kids.items() if ("broker.cli broker" in c if which == "broker"
                                           else f"--name {which} " in c))
        sent = time.monotonic()
        os.kill(pid, sig)
        if which == "launcher":
            proc.wait()
            while any(Path(f"/proc/{p}").exists() for p in kids):
                time.sleep(0.02)
            ended, line = time.monotonic(), ""
        else:
            ended, _, line = watch_until_exit(tmp, proc)
        return ended - sent, line
    return fault


def kill_in_start_up(tmp: Path):
    proc = launch(tmp, "--set", "run.end_time=300")
    while True:
        victim = [p for p, c in _children(proc.pid).items() if "--name mass2 " in c]
        if victim:
            break
        time.sleep(0.01)
    sent = time.monotonic()
    os.kill(victim[0], signal.SIGKILL)
    ended, _, line = watch_until_exit(tmp, proc)
    return ended - sent, line


def stall(tmp: Path):
    proc = launch(tmp, "--set", "run.end_time=100", "--set", "coupling.stall_timeout=3",
                  *EXPLICIT, *SLEEPY)
    ended, last, line = watch_until_exit(tmp, proc)
    return ended - last, line


def frozen_broker(tmp: Path):
    proc = launch(tmp, *LONG, "--set", "coupling.stall_timeout=4")
    wait_windows(tmp, 50, proc)
    broker = next(p for p, c in _children(proc.pid).items() if "broker.cli broker" in c)
    sent = time.monotonic()
    os.kill(broker, signal.SIGSTOP)
    ended, _, line = watch_until_exit(tmp, proc)
    return ended - sent, line


def file_size_limit(kib: int):
    def fault(tmp: Path):
        def limit():
            resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, kib * 1024))
        proc = launch(tmp, *LONG, preexec_fn=limit)
        ended, last, line = watch_until_exit(tmp, proc)
        return ended - last, line
    return fault


def refused_folder(tmp: Path):
    first = subprocess.run([sys.executable, "-m", "broker.cli", "run", OSC, "--out", str(tmp),
                            "--set", "run.end_time=0.1"], cwd=ROOT, capture_output=True)
    assert first.returncode == 0
    before = (tmp / "results.h5").read_bytes()
    t0 = time.monotonic()
    again = subprocess.run([sys.executable, "-m", "broker.cli", "run", OSC, "--out", str(tmp)],
                           cwd=ROOT, capture_output=True, text=True)
    took = time.monotonic() - t0
    assert again.returncode == 2 and (tmp / "results.h5").read_bytes() == before
    return took, again.stderr.strip().splitlines()[-1]


FAULTS = {
    "`--out` over a finished run (no --overwrite)": refused_folder,
    "kill -9 of the broker mid-run": signal_child(None, "broker", signal.SIGKILL),
    "kill -9 of mass1 (first participant) mid-run": signal_child(None, "mass1", signal.SIGKILL),
    "kill -9 of mass2 (structure) mid-run": signal_child(None, "mass2", signal.SIGKILL),
    "kill -9 of mass2 during start-up": kill_in_start_up,
    "kill -9 of the launcher (`cosim run`)": signal_child(None, "launcher", signal.SIGKILL),
    "Ctrl-C (SIGINT) to the launcher": signal_child(None, "launcher", signal.SIGINT),
    "user backend blocks in advance() (stall_timeout 3 s)": stall,
    "broker frozen by SIGSTOP (stall_timeout 4 s)": frozen_broker,
    "results.h5 reaches RLIMIT_FSIZE (256 KiB)": file_size_limit(256),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rows = []
    for name, fault in FAULTS.items():
        times, line, kept_text = [], "", ""
        for _ in range(args.repeat):
            with TemporaryDirectory() as d:
                tmp = Path(d) / "run"
                if name.startswith("`--out`"):
                    tmp.mkdir()
                took, line = fault(tmp)
                times.append(took)
                kept_text = kept(tmp) if not name.startswith("`--out`") else \
                    "earlier results untouched (byte for byte)"
        load = os.getloadavg()[0]
        rows.append({"fault": name, "stop_s_median": statistics.median(times),
                     "stop_s_min": min(times), "stop_s_max": max(times), "last_line": line,
                     "kept": kept_text, "load": load})
        print(f"{name}: {statistics.median(times):.2f} s ({min(times):.2f}-{max(times):.2f}), "
              f"load {load:.1f}; {line}; {kept_text}", flush=True)
    out = ROOT / "benchmarks" / "results"
    (out / "faults.json").write_text(json.dumps(rows, indent=2) + "\n")
    lines = ["# Faults measured (`python benchmarks/bench_faults.py`)", "",
             f"{args.repeat} runs each on {time.strftime('%Y-%m-%d')}, this shared 2-core VM; "
             "stop = fault to the launcher's exit (for a stall or a write failure: the last "
             "window recorded to the exit); median (range); load = 1-min load average after "
             "the runs.", "",
             "| fault | stop [s] | load | last line printed | results.h5 afterwards |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['fault']} | {r['stop_s_median']:.2f} ({r['stop_s_min']:.2f}-"
                     f"{r['stop_s_max']:.2f}) | {r['load']:.1f} | "
                     f"{r['last_line'].replace('|', '/')[:160]} | {r['kept']} |")
    (out / "faults.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'faults.md'}")


if __name__ == "__main__":
    main()
