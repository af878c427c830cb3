"""Metrics for `cosim sweep` (examples/sweep_dam_break.toml): functions of a run's folder.

A metric is any function `f(run_dir: pathlib.Path) -> float` (or a dict of floats),
named in a sweep file as "module:function"; run `cosim sweep` from the folder that holds
the module's package (here the repository root, for `examples.sweep_metrics`).
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import h5py
import numpy as np

DATA = Path(__file__).resolve().parents[1] / "cases" / "data"
G = 9.81


def _curves():
    """The dam-break surge front Z(T) of Martin & Moyce (1952, two column sizes) and
    Koshizuka & Oka (1996): T = t sqrt(2 g / a), Z = x / a (cases/data/README.md)."""
    def rows(name):
        with open(DATA / name) as f:
            return list(csv.DictReader(line for line in f if not line.startswith("#")))
    mm = rows("martin_moyce_1952_pysph.csv")
    curves = [np.array([(float(r["T"]), float(r["Z"])) for r in mm if r["case"] == c]).T
              for c in ("a1.125in", "a2.25in")]
    curves.append(np.array([(float(r["T"]), float(r["Z"]))
                            for r in rows("koshizuka_oka_1996_surge_pysph.csv")]).T)
    return curves


def dam_break_front_error(run_dir: Path) -> float:
    """Largest relative distance of the run's surge front to the nearest experiment, over
    T = 0.9..3 (where at least two experiments cover T and the front has not reached the
    far wall of cases/dam_break_2d.toml, Z = 4). The front is the leading fluid particle's
    centre plus dp/2 (/fluid/extent_max); the column width a is the first fill's."""
    with h5py.File(Path(run_dir) / "results.h5", "r") as f:
        case = json.loads(f["manifest"].attrs["case"])
        t = f["fluid/time"][:]
        x = f["fluid/extent_max"][:, 0]
    fluid = case["fluid"]
    fill = fluid["fills"][0]
    a = fill["max"][0] - fill["min"][0]
    T = t * np.sqrt(2 * G / a)
    Z = (x - fill["min"][0] + 0.5 * fluid["dp"]) / a
    keep = (T >= 0.9) & (T <= 3.0)
    if not keep.any():
        raise ValueError(f"the run ends at T = {T[-1]:.2f}, before T = 0.9 (run.end_time "
                         f"too short for the front)")
    T, Z = T[keep], Z[keep]
    rel = []
    for ct, cz in _curves():
        z = np.interp(T, ct, cz, left=np.nan, right=np.nan)
        rel.append(np.abs(Z - z) / z)
    return float(np.nanmax(np.nanmin(np.array(rel), axis=0)))
