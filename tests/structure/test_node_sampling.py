"""The structure node's output_rate: which windows write rows under bodies/<body>/, run
through `cosim run` (real processes over Zenoh), and the tip_position dataset.

Expected rows, written out independently of structure_node.node: the first window, the
first window ending at or after each multiple k / output_rate, and the last window.
"""
from __future__ import annotations

import numpy as np
import pytest

from broker.results import open_results, read_status
from structure_node.node import OutputSchedule

from ..coupling.conftest import ROOT, cosim

CANTILEVER = ROOT / "cases" / "cantilever_elastica.toml"
OSCILLATOR = ROOT / "cases" / "oscillator.toml"


def expected_rows(window_ends: np.ndarray, rate: float) -> np.ndarray:
    """Indices of the windows that must write a row (tie tolerance 1e-9 s)."""
    keep = {0, window_ends.size - 1}
    k = 1
    while k / rate <= window_ends[-1] + 1e-9:
        keep.add(int(np.argmax(window_ends >= k / rate - 1e-9)))
        k += 1
    return np.array(sorted(keep))


def run(tmp_path, name, case, *sets):
    out = tmp_path / name
    args = ["run", case, "--out", out]
    for s in sets:
        args += ["--set", s]
    proc = cosim(*args, timeout=180)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    f = open_results(out / "results.h5")
    assert read_status(f) == "completed"
    return f


def test_schedule_moves_only_when_told():
    # A repeated (serial-implicit) window asks `due` once per iteration: the answer may not
    # change until advance() says the window converged and its row was kept.
    s = OutputSchedule(10.0, end_time=1.0)
    assert s.due(0.03, 0.03)                  # first window
    assert s.due(0.03, 0.03)                  # the same window again
    s.advance(0.03)
    assert not s.due(0.06, 0.03)
    assert not s.due(0.09, 0.03)
    assert s.due(0.12, 0.03) and s.due(0.12, 0.03)
    s.advance(0.12)
    assert not s.due(0.15, 0.03)
    assert s.due(1.0, 0.03)                   # the last window, whatever the grid
    assert OutputSchedule(0.0, 1.0).due(0.5, 0.01)   # rate 0: every window


@pytest.mark.slow
def test_output_rate_samples_the_cantilever(tmp_path):
    # 0.9 s of windows of 0.01 s at 7 Hz: grid points k/7 never fall within 1e-3 s of a
    # window end, so the expected rows are unambiguous (0.01, 0.15, 0.29, ..., 0.86, 0.9).
    rate = 7.0
    with run(tmp_path, "rate", CANTILEVER, "run.end_time=0.9",
             f"structure.output_rate={rate}") as f:
        windows = f["coupling/structure/time"][:]
        t = f["bodies/beam/time"][:]
        x = f["bodies/beam/node_position"][:]
        v = f["bodies/beam/node_velocity"][:]
        tip = f["bodies/beam/tip_position"][:]
        force = f["bodies/beam/force"][:]
        load_t, load = f["participants/load/time"][:], f["participants/load/force"][:]
    assert windows.size == 90
    rows = expected_rows(windows, rate)
    assert rows.size == 8
    np.testing.assert_allclose(t, windows[rows], rtol=0, atol=1e-12)
    assert t[0] == pytest.approx(0.01, abs=1e-12) and t[-1] == pytest.approx(0.9, abs=1e-12)
    gaps = np.diff(t[:-1])                    # the last row is extra, off the grid
    assert np.all(gaps > 1 / rate - 0.01 - 1e-9) and np.all(gaps < 1 / rate + 0.01 + 1e-9), gaps
    assert x.shape == (8, 21, 3) and v.shape == (8, 21, 3) and tip.shape == (8, 3)
    np.testing.assert_array_equal(tip, x[:, -1])
    assert np.all(tip[1:, 2] < -1e-3)         # the tip moved: not the base or a zero row
    # force is the total load received in the window: the load participant's, same windows.
    np.testing.assert_allclose(load_t[rows], t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(force, load[rows], rtol=1e-12, atol=0)


@pytest.mark.slow
def test_default_writes_every_window(tmp_path):
    with run(tmp_path, "all", CANTILEVER, "run.end_time=0.2") as f:
        windows = f["coupling/structure/time"][:]
        t = f["bodies/beam/time"][:]
        tip, x = f["bodies/beam/tip_position"][:], f["bodies/beam/node_position"][:]
    assert windows.size == 20
    np.testing.assert_allclose(t, windows, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(tip, x[:, -1])


@pytest.mark.slow
def test_implicit_keeps_one_converged_row_per_due_window(tmp_path):
    # The oscillator case is serial-implicit (IQN-ILS): windows repeat several times. Rows
    # must follow the schedule with no duplicates, and hold the converged state: the same
    # numbers as a run writing every window, at the same times.
    sets = ["run.end_time=0.5"]
    with run(tmp_path, "rate", OSCILLATOR, *sets, "mass2.output_rate=30") as f:
        windows = f["coupling/mass2/time"][:]
        iterations = f["coupling/mass2/iterations"][:]
        t = f["bodies/mass2/time"][:]
        x = f["bodies/mass2/node_position"][:]
        tip = f["bodies/mass2/tip_position"][:]
    with run(tmp_path, "all", OSCILLATOR, *sets) as f:
        t_all = f["bodies/mass2/time"][:]
        x_all = f["bodies/mass2/node_position"][:]
    assert iterations.min() > 1               # every window was repeated at least once
    rows = expected_rows(windows, 30.0)
    np.testing.assert_allclose(t, windows[rows], rtol=0, atol=1e-12)
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(t_all[rows], t, rtol=0, atol=1e-12)
    # Same arithmetic in both runs; only round-off in the IQN-ILS least squares may differ.
    np.testing.assert_allclose(x, x_all[rows], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(tip, x[:, -1])
