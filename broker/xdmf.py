"""results.xdmf: the run's particle snapshots and body lines as a time series for ParaView.

XDMF is a small XML file that points into results.h5 (docs/results.md): one temporal
collection with a grid per particle snapshot, holding the particles (a poly-vertex grid
with `kind` and the snapshot's fields as point data) and each body's node line (a
poly-line from `/bodies/<body>/node_position`, the row at or just before the snapshot's
time). The snapshots' rows follow one another in the datasets, so every grid reads its
rows as a hyperslab. XDMF 2 is written: the version ParaView's and VTK's `vtkXdmfReader`
read.
"""
from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import numpy as np

XDMF_NAME = "results.xdmf"


def _hdf(results_name: str, path: str, shape, precision: int = 4, number="Float") -> str:
    dims = " ".join(map(str, shape))
    return (f'<DataItem Dimensions="{dims}" NumberType="{number}" Precision="{precision}" '
            f'Format="HDF">{escape(results_name)}:{escape(path)}</DataItem>')


def _slab(start, count, full_shape, inner: str) -> str:
    """The rows start..start+count of a dataset of full_shape (the other axes whole)."""
    rank = len(full_shape)
    starts = [start] + [0] * (rank - 1)
    counts = [count] + list(full_shape[1:])
    out_dims = " ".join(map(str, counts))
    spec = " ".join(map(str, starts + [1] * rank + counts))
    return (f'<DataItem ItemType="HyperSlab" Dimensions="{out_dims}" Type="HyperSlab">'
            f'<DataItem Dimensions="3 {rank}" Format="XML">{spec}</DataItem>{inner}</DataItem>')


def snapshot_index(g) -> list[tuple[float, int, int]]:
    """(time, first row, row count) of each snapshot in the /particles group g whose rows
    are all in the file (a run cut short keeps the others). A count that is not a whole
    number of rows ends the list (a file not written by this broker, or a damaged one):
    the rows after it could not be placed."""
    raw = g["count"][:]
    bad = np.nonzero(~np.isfinite(raw) | (raw < 0) | (raw != np.round(raw)))[0]
    raw = raw[:bad[0]] if len(bad) else raw
    times = g["time"][:len(raw)]
    counts = raw[:len(times)].astype(np.int64)
    total = min(int(g[k].shape[0]) for k in g if k not in ("time", "count"))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    return [(float(t), int(a), int(c)) for t, a, c in zip(times, starts, counts)
            if a + c <= total]


def body_lines(f) -> dict:
    """{body: (row times, node_position dataset)} of the bodies with rows in results.h5."""
    out = {}
    for body in (f["bodies"] if "bodies" in f else {}):
        b = f["bodies"][body]
        if "node_position" in b and "time" in b and b["time"].shape[0]:
            rows = min(b["time"].shape[0], b["node_position"].shape[0])
            out[body] = (b["time"][:rows], b["node_position"])
    return out


def row_at(times: np.ndarray, t: float) -> int:
    """The row at or just before time t (the first row before the first time)."""
    return max(0, int(np.searchsorted(times, t + 1e-9 * max(1.0, abs(t)), side="right")) - 1)


def write_xdmf(results_path, out_path=None) -> Path | None:
    """Write results.xdmf beside results.h5 (or at out_path) for a run that holds particle
    snapshots; return its path, or None when the run has none. The file is written to a
    temporary name and renamed, so a reader never sees half of it. Only the snapshots whose
    rows are all in the file are listed (a run cut short keeps the others)."""
    from .results import open_results
    results_path = Path(results_path)
    out_path = Path(out_path) if out_path else results_path.with_name(XDMF_NAME)
    name = os.path.relpath(results_path, out_path.parent)
    with open_results(results_path) as f:
        if "particles" not in f or "count" not in f["particles"]:
            return None
        g = f["particles"]
        fields = [k for k in g if k not in ("time", "count", "position")]
        index = snapshot_index(g)
        shapes = {k: g[k].shape for k in ["position", *fields]}
        bodies = {body: (times, nodes.shape) for body, (times, nodes) in body_lines(f).items()}
    lines = ['<?xml version="1.0" ?>', '<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>',
             '<Xdmf Version="2.0">', ' <Domain>',
             '  <Grid Name="run" GridType="Collection" CollectionType="Temporal">']
    for k, (t, start, count) in enumerate(index):
        lines.append(f'   <Grid Name="snapshot {k}" GridType="Collection" '
                     f'CollectionType="Spatial">')
        lines.append(f'    <Time Value="{t!r}"/>')
        lines.append('    <Grid Name="particles" GridType="Uniform">')
        lines.append(f'     <Topology TopologyType="Polyvertex" NumberOfElements="{count}" '
                     f'NodesPerElement="1"/>')
        lines.append('     <Geometry GeometryType="XYZ">' + _slab(
            start, count, shapes["position"],
            _hdf(name, "/particles/position", shapes["position"])) + '</Geometry>')
        for field in fields:
            kind = "Vector" if len(shapes[field]) == 2 else "Scalar"
            lines.append(f'     <Attribute Name={quoteattr(field)} AttributeType="{kind}" '
                         f'Center="Node">' + _slab(
                             start, count, shapes[field],
                             _hdf(name, f"/particles/{field}", shapes[field])) + '</Attribute>')
        lines.append('    </Grid>')
        for body, (btimes, shape) in bodies.items():
            row = row_at(btimes, t)
            nodes = shape[1]
            slab = (f'<DataItem ItemType="HyperSlab" Dimensions="{nodes} 3" Type="HyperSlab">'
                    f'<DataItem Dimensions="3 3" Format="XML">{row} 0 0 1 1 1 1 {nodes} 3'
                    f'</DataItem>' + _hdf(name, f"/bodies/{body}/node_position", shape,
                                          precision=8) + '</DataItem>')
            lines.append(f'    <Grid Name={quoteattr(body)} GridType="Uniform">')
            lines.append(f'     <Topology TopologyType="Polyline" NumberOfElements="1" '
                         f'NodesPerElement="{nodes}"><DataItem Dimensions="1 {nodes}" '
                         f'NumberType="Int" Format="XML">{" ".join(map(str, range(nodes)))}'
                         f'</DataItem></Topology>')
            lines.append(f'     <Geometry GeometryType="XYZ">{slab}</Geometry>')
            lines.append('    </Grid>')
        lines.append('   </Grid>')
    lines += ['  </Grid>', ' </Domain>', '</Xdmf>', '']
    tmp = out_path.with_name(out_path.name + ".tmp")
    tmp.write_text("\n".join(lines))
    tmp.replace(out_path)
    return out_path


def write_xdmf_after_run(results_path) -> Path | None:
    """write_xdmf at the end of a run: a failure is a warning (results.h5 is the record;
    `cosim xdmf RUN_DIR` writes the file again), never the run's cause."""
    import sys
    try:
        return write_xdmf(results_path)
    except Exception as e:  # noqa: BLE001 - the run's own end must still be reported
        print(f"cosim: warning: could not write {Path(results_path).with_name(XDMF_NAME)}: "
              f"{e}", file=sys.stderr, flush=True)
        return None
