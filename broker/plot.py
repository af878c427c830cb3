"""`cosim plot RUN_DIR [--out DIR]`: PNG figures of a run's results.h5.

For every body under /bodies/: <body>_tip.png (the tip path, x against z, and the tip
displacement from the first row against time) and <body>_force.png (Fx, Fy, Fz against
time). If /probes/ exist: probes.png (one panel per probe). The file may be one whose
broker was killed (read with broker.results.open_results), or one still being written.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

PROBE_UNITS = {"pressure": "Pa", "velocity": "m/s", "elevation": "m"}


class PlotError(Exception):
    """The run directory or its results cannot be plotted; the message says why."""


def open_run(run_dir):
    """RUN_DIR/results.h5 opened for reading in any state (broker.results.open_results);
    PlotError says why not (no such folder, no results.h5 in it, not HDF5)."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise PlotError(f"run directory {str(run_dir)!r} does not exist")
    if not run_dir.is_dir():
        raise PlotError(f"{str(run_dir)!r} is not a directory (give the run's output "
                        f"directory, the one holding results.h5)")
    path = run_dir / "results.h5"
    if not path.is_file():
        raise PlotError(f"no results.h5 in {str(run_dir)!r} (is it the --out directory of a "
                        f"cosim run?)")
    from .results import open_results
    try:
        return open_results(path)
    except OSError as e:
        raise PlotError(f"{path}: cannot be read as HDF5 ({e})") from None


def plot_run(run_dir, out_dir=None) -> list[Path]:
    """Write the figures of RUN_DIR/results.h5 into out_dir (default RUN_DIR/plots);
    return the paths written."""
    run_dir = Path(run_dir)
    path = run_dir / "results.h5"
    from .results import read_status

    with open_run(run_dir) as f:
        bodies = sorted(f["bodies"]) if isinstance(f.get("bodies"), _group()) else []
        probes = _probe_names(f)
        if not bodies and not probes:
            raise PlotError(f"{path} has no /bodies/ or /probes/ to plot; it holds "
                            f"{_contents(f)} (status: {_status(f, read_status)})")
        out = Path(out_dir) if out_dir is not None else run_dir / "plots"
        out.mkdir(parents=True, exist_ok=True)
        plt = _pyplot()
        title = str(f.attrs.get("case_name", run_dir.name))
        written, empty = [], []
        for body in bodies:
            files = _plot_body(plt, f[f"bodies/{body}"], body, title, out)
            if files:
                written += files
            else:
                empty.append(f"body {body!r}")
        if probes:
            if f["probes/time"].shape[0]:
                written.append(_plot_probes(plt, f, probes, _probe_kinds(f), title, out))
            else:
                empty.append("probes")
        if not written:
            raise PlotError(f"{path}: {', '.join(empty)} have no rows yet (status: "
                            f"{_status(f, read_status)})")
    return written


def _group():
    import h5py
    return h5py.Group


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")   # files only, no display needed
    import matplotlib.pyplot as plt
    return plt


def _status(f, read_status) -> str:
    try:
        return read_status(f)
    except Exception:  # noqa: BLE001 - a file not written by cosim
        return "unknown"


def _contents(f) -> str:
    names = []
    for k in sorted(f):
        item = f[k]
        if isinstance(item, _group()) and len(item):
            names.append(f"/{k}/ ({', '.join(sorted(item))})")
        else:
            names.append(f"/{k}")
    return ", ".join(names) if names else "nothing"


def _probe_names(f) -> list[str]:
    g = f.get("probes")
    if not isinstance(g, _group()) or "time" not in g:
        return []
    return sorted(k for k in g if k != "time")


def _probe_kinds(f) -> dict[str, str]:
    """Probe name -> kind (pressure, velocity, elevation), from the case in the manifest."""
    try:
        case = json.loads(f["manifest"].attrs["case"])
    except Exception:  # noqa: BLE001 - no manifest: plot without units
        return {}
    kinds = {}
    for section in case.values():
        if isinstance(section, dict) and isinstance(section.get("probes"), dict):
            for name, probe in section["probes"].items():
                if isinstance(probe, dict) and "kind" in probe:
                    kinds[name] = probe["kind"]
    return kinds


def _rows(g, name):
    n = min(g["time"].shape[0], g[name].shape[0])   # a live file may be mid-flush
    return g["time"][:n], g[name][:n]


def _plot_body(plt, g, body, title, out) -> list[Path]:
    if "time" not in g or g["time"].shape[0] == 0:
        return []
    written = []
    if "tip_position" in g:
        t, tip = _rows(g, "tip_position")
    elif "node_position" in g:           # files written before tip_position existed
        t, x = _rows(g, "node_position")
        tip = x[:, -1]
    else:
        t, tip = None, None
    if tip is not None and len(t):
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
        ax1.plot(tip[:, 0], tip[:, 2], "-", lw=1)
        ax1.plot(tip[0, 0], tip[0, 2], "o", label=f"t = {t[0]:.4g} s")
        ax1.plot(tip[-1, 0], tip[-1, 2], "s", label=f"t = {t[-1]:.4g} s")
        ax1.set_xlabel("tip x [m]")
        ax1.set_ylabel("tip z [m]")
        ax1.set_aspect("equal", adjustable="datalim")
        ax1.set_title("tip path")
        ax1.legend(fontsize=8)
        d = tip - tip[0]
        for i, c in enumerate("xyz"):
            ax2.plot(t, d[:, i], label=f"d{c}")
        ax2.set_xlabel("time [s]")
        ax2.set_ylabel("tip displacement [m]")
        ax2.set_title(f"from the first row (t = {t[0]:.4g} s)")
        ax2.legend(fontsize=8)
        written.append(_save(plt, fig, f"{title}: body {body}", out / f"{body}_tip.png"))
    if "force" in g:
        t, force = _rows(g, "force")
        if len(t):
            fig, ax = plt.subplots(figsize=(8, 4.5))
            for i, c in enumerate("xyz"):
                ax.plot(t, force[:, i], label=f"F{c}")
            ax.set_xlabel("time [s]")
            ax.set_ylabel("total load on the body [N]")
            ax.legend(fontsize=8)
            written.append(_save(plt, fig, f"{title}: body {body}, force",
                                 out / f"{body}_force.png"))
    return written


def _plot_probes(plt, f, names, kinds, title, out) -> Path:
    g = f["probes"]
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.6 * len(names) + 0.6),
                             sharex=True, squeeze=False)
    for ax, name in zip(axes[:, 0], names):
        t, v = _rows(g, name)
        kind = kinds.get(name, "")
        if v.ndim == 1:
            ax.plot(t, v)
        else:
            for i in range(v.shape[1]):
                ax.plot(t, v[:, i], label="xyz"[i] if v.shape[1] <= 3 else str(i))
            ax.legend(fontsize=8)
        unit = f" [{PROBE_UNITS[kind]}]" if kind in PROBE_UNITS else ""
        ax.set_ylabel(f"{name}{unit}")
        if kind:
            ax.set_title(kind, fontsize=9, loc="right")
    axes[-1, 0].set_xlabel("time [s]")
    return _save(plt, fig, f"{title}: probes", out / "probes.png")


def _save(plt, fig, title, path: Path) -> Path:
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(args) -> int:
    import sys
    try:
        paths = plot_run(args.run_dir, args.out)
    except PlotError as e:
        print(f"cosim: error: plot: {e}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0
