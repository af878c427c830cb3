"""Light-structure stress test of the FSI coupling: the elastic gate made ten times lighter
than its rubber (density 110 kg/m^3, a structure-to-fluid density ratio of 0.11), coarse
(dp = 2.5 mm), through `cosim run`.

Serial-explicit coupling is unstable there (the added-mass effect: the lagged fluid force
on a light body overshoots every window); the run must stop with a message that names the
cause and the remedies, not write garbage. The serial-implicit scheme (fluid checkpoints,
IQN-ILS) keeps the same gate stable. The density scan is in benchmarks/bench_fsi.py."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from broker.results import open_results, read_status

ROOT = Path(__file__).resolve().parents[2]
GATE = ROOT / "cases" / "elastic_gate_2d.toml"
LIGHT = ["fluid.dp=0.0025", "fluid.bodies.gate.layers=2", "fluid.probe_rate=2000",
         "structure.bodies.gate.density=110", "run.end_time=0.01"]


def cosim_run(out, *sets, timeout=600):
    args = [sys.executable, "-m", "broker.cli", "run", str(GATE), "--out", str(out)]
    for s in (*LIGHT, *sets):
        args += ["--set", s]
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_explicit_coupling_of_a_light_gate_is_stopped_with_its_cause(tmp_path):
    proc = cosim_run(tmp_path)
    assert proc.returncode == 1, proc.stdout[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert "coupling unstable" in last and "added-mass" in last and "serial-implicit" in last, last
    assert "Traceback" not in proc.stderr
    with open_results(tmp_path / "results.h5") as f:
        assert read_status(f).startswith("failed: ")
        e = f["fluid/bodies/gate/interface_energy"][:]
    # what was written before the stop is the honest record of the growth: the created
    # share of the exchanged energy is far above the stable gate's (0.2-3 %)
    assert e[-1, 0] / e[-1, 1] > 0.15


@pytest.mark.slow
def test_implicit_coupling_keeps_the_light_gate_stable(tmp_path):
    """Same gate, serial-implicit: converged windows leave almost no created energy (below
    1 % of the exchanged; measured < 1e-5) and the free end moves no faster than the water
    can (sqrt(2 g H) = 1.7 m/s for the 0.14 m column; measured 0.65 m/s at most)."""
    proc = cosim_run(tmp_path, "coupling.scheme=serial-implicit",
                     "coupling.relative_tolerance=1e-4", timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open_results(tmp_path / "results.h5") as f:
        assert read_status(f) == "completed"
        e = f["fluid/bodies/gate/interface_energy"][:]
        v = f["bodies/gate/node_velocity"][:]
        it = f["coupling/structure/iterations"][:]
        assert f["coupling/structure/converged"][:].all()
    assert abs(e[-1, 0]) < 0.01 * e[-1, 1]
    assert np.isfinite(v).all() and np.abs(v).max() < np.sqrt(2 * 9.81 * 0.14)
    assert it.mean() > 1.5      # the scheme really iterated
