"""cases/wave_flume_2d.toml through `cosim run`, coarsened to a wiring check: the case
validates, the fluid node builds the piston and the beach, notes the Ursell warning, and
writes every probe. The generated wave is checked against Madsen's transfer in
tests/fluid/test_wavemaker.py (a short flume) and against the paper in
benchmarks/bench_waves.py (benchmarks/results/waves.md)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from broker.results import open_results, read_status
from tests.cases.test_dam_break_cases import run_case
from tests.coupling.conftest import assert_documented

pytestmark = pytest.mark.slow   # a cosim run, about 10 s

DP = 0.03   # divides the 0.3 m depth (a fill is snapped to whole dp)


def test_wave_flume_case_runs(tmp_path):
    run_case("wave_flume_2d.toml", tmp_path, f"fluid.dp={DP}", "run.end_time=0.5")
    assert set(json.loads((tmp_path / "processes.json").read_text())) == {"broker", "fluid"}
    log = (tmp_path / "logs" / "fluid.log").read_text()
    assert "wavemaker: Ursell number H L^2/d^3 = 30.7" in log
    assert "kd = 0.5786, L = 3.2578 m, stroke S0 = 0.1351 m, A2 = 0.00755 m" in log
    with open_results(tmp_path / "results.h5") as f:
        assert read_status(f) == "completed"
        assert_documented(f)
        t = f["probes/time"][:]
        gauges = {k: f[f"probes/{k}"][:] for k in f["probes"] if k.startswith("gauge")}
        u = f["probes/u_blade"][:]
        lost = f["fluid/lost"][-1]
    assert set(gauges) == {"gauge_paddle", "gauge_r1", "gauge_r2", "gauge_r3", "gauge_blade"}
    assert u.shape == (t.size, 2) and lost == 0
    # still water 0.3 m deep at every gauge at t = 0 (the gauge resolves dp/4, as the
    # hydrostatic test's); by 0.5 s the ramp has moved the paddle 2.6 mm and the long-wave
    # front (sqrt(g d) = 1.7 m/s) has come 0.9 m, so the water 3.1 m away is still at rest:
    # below 1 % of the wave's 0.2 m/s (the hydrostatic tank's settling: 8e-4 m/s)
    for k, g in gauges.items():
        assert abs(g[0] - 0.3) < DP / 4, (k, g[0])
    assert np.abs(u[t > 0.2]).max() < 0.002
