"""The parallel (prange) kernels give bit-identical results to the serial ones: the pair
loop's colouring has no races (no two slabs of one colour write to one particle), and its
slabs depend on the particles, not on the thread count, so each particle adds its terms in
the same order whatever thread runs it."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow   # subprocess runs, 5-90 s each

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = """
import json, sys, numpy as np
sys.path.insert(0, {root!r})
from fluid_node.sph import FluidSolver
from tests.fluid.cases import dam_break_2d
from tests.fluid.test_periodic import box
if {case!r} == "dam_break_2d":
    s = FluidSolver(dam_break_2d(res=48, threads={threads}))
else:  # 3-D, all axes periodic, laminar + SPS, Molteni diffusion, random motion
    sec = box(3, "laminar_sps", "molteni", n=16)
    sec["threads"] = {threads}
    s = FluidSolver(sec)
    rng = np.random.default_rng(1)
    s.S[:s.n, 3:6] = rng.normal(0.0, 0.1, (s.n, 3))
assert s.features.parallel == ({threads} > 1)
for _ in range(60):
    s.step(s.stable_dt())
import numba
try:
    layer = numba.threading_layer()  # raises unless a parallel region really ran
except ValueError:
    layer = None
print(json.dumps({{"x": s.fluid_positions().tolist(), "rho": s.fluid_density().tolist(),
                  "t": s.time, "layer": layer, "slabs": int(s._slabs[1])}}))
"""


def run(threads, case):
    env = dict(os.environ, NUMBA_NUM_THREADS=str(max(threads, 2)))
    r = subprocess.run([sys.executable, "-c", SCRIPT.format(root=str(ROOT), threads=threads, case=case)],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("case", ["dam_break_2d", "periodic_sps_3d"])
def test_two_threads_bit_identical_to_serial(case):
    serial, parallel = run(1, case), run(2, case)
    # the 2-thread run really ran parallel regions (a cached serial build would not; the
    # scenes are above scheme.PARALLEL_MIN_WORK, below which the pair loop runs serially)
    assert serial["layer"] is None and parallel["layer"] is not None
    # and the pair loop was coloured (two slabs or more; in the periodic box the last slab
    # writes across the wrap into the first)
    assert serial["slabs"] == parallel["slabs"] >= 2
    # exact equality, not a tolerance: any race or order dependence would show here
    assert serial["t"] == parallel["t"]
    assert np.array_equal(serial["x"], parallel["x"])
    assert np.array_equal(serial["rho"], parallel["rho"])
