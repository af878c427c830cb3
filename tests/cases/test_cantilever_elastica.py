"""cases/cantilever_elastica.toml through `cosim run`: the native beam driven over Zenoh by a
load-only participant; the tip path comes out of results.h5 and is checked against the
elastica (Bisshopp & Drucker 1945, alpha = 2: w/L = 0.49346, u/L = 0.16064)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from broker.results import open_results, read_status

pytestmark = pytest.mark.slow   # a ramped cosim run, over a minute

ROOT = Path(__file__).resolve().parents[2]


def test_ramped_tip_load_settles_on_the_elastica(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "broker.cli", "run",
                           str(ROOT / "cases" / "cantilever_elastica.toml"), "--out",
                           str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    with open_results(tmp_path / "results.h5") as f:
        assert read_status(f) == "completed"
        t = f["bodies/beam/time"][:]
        x = f["bodies/beam/node_position"][:]
        load = f["participants/load/force"][:]
    assert x.shape == (t.size, 21, 3)
    assert abs(t[-1] - 8.0) < 1e-12
    tip = x[-1, -1]
    w, u = -tip[2], 1.0 - tip[0]
    # 20 elements reach the static elastica within 0.5 % (the beam's own static test);
    # the 3 s hold at damping ratio 0.7 leaves a dynamic residue below 1e-6 of that.
    assert abs(w - 0.49346) / 0.49346 < 5e-3, w
    assert abs(u - 0.16064) / 0.16064 < 5e-3, u
    # The ramp reached the full load and the tip moved monotonically down while it rose.
    assert np.allclose(load[-1], [0, 0, -20.0])
    ramp = t <= 5.0
    assert np.all(np.diff(x[ramp, -1, 2]) < 1e-4)
