"""cases/dam_break_2d.toml and dam_break_3d.toml through `cosim run`, coarsened to fit the
test budget. A scene without bodies starts the broker and the fluid only. The physics (the
surge front against the experiments, at finer dp and with a convergence study) is
validated in tests/fluid; here the case files, the fluid node and the results file."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from broker.results import open_results, read_status
from tests.coupling.conftest import assert_documented
from tests.fluid.cases import DATA

pytestmark = pytest.mark.slow   # cosim runs, 9-15 s each

ROOT = Path(__file__).resolve().parents[2]


def run_case(name: str, out: Path, *sets: str) -> None:
    args = [sys.executable, "-m", "broker.cli", "run", str(ROOT / "cases" / name), "--out",
            str(out)]
    for s in sets:
        args += ["--set", s]
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr


def martin_moyce(T):
    """Z = x/a of the surge front against T = t sqrt(2g/a), both columns of Martin & Moyce."""
    import csv
    data = DATA / "martin_moyce_1952_pysph.csv"
    rows = [r for r in csv.DictReader(l for l in open(data) if not l.startswith("#"))]
    pts = sorted((float(r["T"]), float(r["Z"])) for r in rows)
    return np.interp(T, [p[0] for p in pts], [p[1] for p in pts])


def test_dam_break_2d_runs_without_a_structure_process(tmp_path):
    run_case("dam_break_2d.toml", tmp_path, "fluid.dp=0.05", "run.end_time=0.3")
    table = json.loads((tmp_path / "processes.json").read_text())
    assert set(table) == {"broker", "fluid"}
    with open_results(tmp_path / "results.h5") as f:
        assert read_status(f) == "completed"
        t = f["fluid/time"][:]
        front = (f["fluid/extent_max"][:, 0] + 0.5 * 0.05) / 1.0   # Z = x/a, a = 1 m
        assert f["probes/time"].shape == f["probes/wall_pressure"].shape == t.shape
        lost = f["fluid/lost"][:]
        assert_documented(f)
    # 50 Hz sampling over 0.3 s, plus the final window's sample.
    assert 15 <= t.size <= 17 and abs(t[-1] - 0.3) < 1e-12
    assert np.all(np.diff(front) >= -1e-9)            # the surge only advances
    assert lost[-1] == 0
    T = t[-1] * np.sqrt(2 * 9.81 / 1.0)
    # At dp = a/20 the front leads the experiment by about 8 %; 15 % is the bound for this
    # coarse wiring check (the fine-resolution comparison lives in tests/fluid).
    assert abs(front[-1] - martin_moyce(T)) / martin_moyce(T) < 0.15


def test_dam_break_3d_runs_through_cosim_run(tmp_path):
    run_case("dam_break_3d.toml", tmp_path, "fluid.dp=0.04", "run.end_time=0.05")
    with open_results(tmp_path / "results.h5") as f:
        assert read_status(f) == "completed"
        particles = f["fluid/particles"][:]
        extent = f["fluid/extent_max"][:]
        p = f["probes/column_front"][:]
    assert extent.shape[1] == 3 and particles[-1] > 1000
    # Within 0.05 s the column has only begun to slump: no water at the obstacle yet.
    assert extent[-1, 0] < 0.6
    assert np.isnan(p).all()
