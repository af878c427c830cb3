"""Shared set-up for the beam tests: a cantilever table, loads, tip read-out."""
from __future__ import annotations

import numpy as np

from protocol.data import NodalLoads
from structure_node.beam import BeamBackend

# A steel strip 1 m long: thin enough (t/L = 1e-3) that axial and shear strains are
# negligible against the inextensible Euler-Bernoulli references (axial strain ~ P/EA is
# 1e-7 of the bending rotation at alpha = 1).
STRIP = dict(length=1.0, direction=[1.0, 0.0, 0.0], width_axis=[0.0, 1.0, 0.0],
             width=0.02, thickness=0.001, youngs_modulus=2.0e11, poisson_ratio=0.3,
             density=7850.0)


def strip_ei(table=STRIP):
    """Bending stiffness for deflection along the thickness axis (global z for STRIP)."""
    return table["youngs_modulus"] * table["width"] * table["thickness"] ** 3 / 12.0


def backend(gravity=(0.0, 0.0, 0.0), **overrides):
    table = dict(STRIP)
    table.update(overrides)
    return BeamBackend({"beam": table}, gravity)


def tip_loads(be, force=(0.0, 0.0, 0.0), moment=(0.0, 0.0, 0.0), name="beam"):
    n = be.node_counts()[name]
    f = np.zeros((n, 3))
    m = np.zeros((n, 3))
    f[-1] = force
    m[-1] = moment
    return {name: NodalLoads(f, m)}


def tip(be, name="beam"):
    """(tip displacement from the undeformed tip, tip quaternion)."""
    st = be.state()[name]
    body = be.bodies[name]
    x0 = body.base + body.length * body.frame[:, 0]
    return st.position[-1] - x0, st.orientation[-1]


def rotation_vector(q):
    w, v = q[0], np.asarray(q[1:])
    s = np.linalg.norm(v)
    if s < 1e-300:
        return np.zeros(3)
    return 2.0 * np.arctan2(s, w) * v / s
