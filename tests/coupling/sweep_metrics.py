"""Metrics the sweep tests name by Python path (tests.coupling.sweep_metrics:front)."""
from pathlib import Path

import h5py


def front(run_dir: Path) -> float:
    """The fluid's largest x at the run's end (m)."""
    with h5py.File(Path(run_dir) / "results.h5", "r") as f:
        return float(f["fluid/extent_max"][-1, 0])


def front_error(run_dir: Path) -> float:
    """How far the front moved from the column's face at x = 1 m, a stand-in error."""
    return abs(front(run_dir) - 1.0)
