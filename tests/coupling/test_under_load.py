"""The fault tests on a loaded machine: four busy processes beside them on this 2-core VM.

Start-up, the watchdog and every wait must end on events, not on the machine being idle:
the fault tests used to fail under load (participants gave up connecting after a fixed
10 s while the broker was still validating the case). CI runs tests/coupling/test_faults.py
this way (about 3 x its idle time); the whole of tests/coupling under the same load is

    python tests/coupling/test_under_load.py [pytest args, default tests/coupling]
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BUSY = 4


def run_beside_busy_processes(pytest_args: list[str]) -> tuple[subprocess.CompletedProcess, float]:
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(BUSY)]
    t0 = time.monotonic()
    try:
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                               *pytest_args], cwd=ROOT, capture_output=True, text=True,
                              env=dict(os.environ, COSIM_UNDER_LOAD="1"))
    finally:
        for b in busy:
            b.kill()
            b.wait()
    return proc, time.monotonic() - t0


@pytest.mark.slow
@pytest.mark.skipif(bool(os.environ.get("COSIM_UNDER_LOAD")), reason="already under load")
def test_the_fault_tests_pass_beside_four_busy_processes():
    proc, took = run_beside_busy_processes(["tests/coupling/test_faults.py"])
    print(f"tests/coupling/test_faults.py beside {BUSY} busy processes: {took:.0f} s, "
          f"load {os.getloadavg()[0]:.1f}")
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]


if __name__ == "__main__":
    args = sys.argv[1:] or ["tests/coupling", "--deselect",
                            "tests/coupling/test_under_load.py"]
    proc, took = run_beside_busy_processes(args)
    print(proc.stdout[-3000:], proc.stderr[-2000:])
    print(f"{' '.join(args)} beside {BUSY} busy processes: exit {proc.returncode} in "
          f"{took:.0f} s (load {os.getloadavg()[0]:.1f})")
    sys.exit(proc.returncode)
