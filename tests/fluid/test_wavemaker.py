"""Piston wavemaker and velocity damping zones of the SPH solver ([fluid.wavemaker],
[[fluid.damping]]): the piston's motion, its force at rest, the damping formula, the case
errors, that scenes without them compile and run none of it, and the generated wave's
amplitude against Madsen's transfer function (a coarse, short run)."""
import math

import numpy as np
import pytest

from fluid_node import waves
from fluid_node.sph import FluidSolver
from fluid_node.sph import scheme as sc
from fluid_node.sph.solver import WAVEMAKER_BODY
from protocol.schema import CaseError

G = 9.81


def flume(dp=0.03, length=1.5, depth=0.3, wavemaker=None, damping=(), probes=None, **kw):
    sec = {"dimensions": 2, "dp": dp, "coefsound": 10.0,
           "viscosity": {"model": "artificial", "alpha": 0.01},
           "boxes": [{"kind": "tank", "min": [-0.3, 0.0], "max": [length, 2 * depth],
                      "open": ["z+"]}],
           "fills": [{"min": [-0.3, 0.0], "max": [length, depth]}],
           "damping": list(damping), "probes": probes or {}}
    if wavemaker is not None:
        sec["wavemaker"] = dict({"height": 0.05, "period": 1.0, "x": 0.0}, **wavemaker)
    sec.update(kw)
    return sec


def test_piston_follows_the_madsen_motion_and_feels_the_hydrostatic_force():
    """Over 300 steps (the first 0.1 s of the ramp) every piston particle sits at its rest
    position + X(t) after each step (1e-12 m: the step adds dt (X(t+dt) - X(t))/dt to X(t),
    round-off only). At rest the fluid pushes the piston back with rho g d^2 / 2 per metre:
    3 %, the tolerance of the submerged-body test (tests/fluid/test_bodies.py) for the same
    DBC force sum. The water behind the piston's face is removed; the piston is no body of
    body_names() and its particles span the depth plus 2 H of freeboard."""
    s = FluidSolver(flume(wavemaker={"ramp_periods": 1.0}))
    assert s.body_names() == []
    assert any("behind the piston face" in n for n in s.notes)
    assert s.fluid_positions()[:, 0].min() > 0.0
    wm = s.wavemaker
    sl = s._body_slices[WAVEMAKER_BODY]
    rest = s._wm_rest
    assert len(rest) == 3 * round((0.3 + 2 * 0.05) / 0.03)
    force0 = []
    for i in range(300):
        s.step(s.stable_dt())
        x = wm.position(s.time)
        np.testing.assert_allclose(s._body_pos[sl, 0], rest[:, 0] + x, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(s._body_pos[sl, 2], rest[:, 2])
        if 100 <= i < 110:
            force0.append(s.wavemaker_state()["force"])
    assert s.wavemaker_state()["position"] == pytest.approx(wm.position(s.time), abs=0)
    assert s.wavemaker_state()["position"] > 0      # the ramp has started moving it
    # the particles as the kernels see them (the cell-sorted state) agree
    pos = s.S[:s.n][s.kind[:s.n] == sc.BODY]
    ids = s.ids[:s.n][s.kind[:s.n] == sc.BODY] - s._body_id0
    np.testing.assert_allclose(pos[:, 0], s._body_pos[ids, 0], atol=1e-12)
    # the ramp is still near zero over steps 100-110 (t < 0.035 s, X < 0.2 mm)
    fx = np.mean([f[0] for f in force0])
    assert fx == pytest.approx(-1000 * G * 0.3 ** 2 / 2, rel=0.03)


def test_validity_warnings_reach_the_notes():
    """The paper's wave (Ursell 30.7) is noted; a mild wave is not."""
    paper = FluidSolver(flume(length=4.0, wavemaker={"height": 0.078, "period": 2.0}))
    assert any(n.startswith("wavemaker: Ursell number") for n in paper.notes)
    mild = FluidSolver(flume(wavemaker={"height": 0.02, "period": 1.0}))
    assert not any("Ursell" in n or "breaking" in n for n in mild.notes)
    assert any(n.startswith("wavemaker: order 2") for n in mild.notes)


def test_scene_without_wavemaker_or_damping_pays_nothing():
    s = FluidSolver(flume())
    assert s.features.bodies is False and s._damping is None and s.wavemaker is None
    with pytest.raises(ValueError, match="wavemaker"):
        s.wavemaker_state()


def test_damping_formula():
    """v *= max(0, 1 - dt redumax f^2), f = (x - start) / (end - start) clipped to [0, 1];
    fluid only. Exact (the kernel computes the same expression; 1e-15)."""
    s = FluidSolver(flume(length=1.5, damping=[{"start": 0.5, "end": 1.0, "redumax": 8.0}]))
    n = s.n
    s.S[:n, 3:6] = [1.0, 0.0, -2.0]
    S = s.S[:n].copy()
    dt = 0.01
    sc.apply_damping(s.S, s.kind, n, dt, s._damping)
    x = S[:, 0]
    f = np.clip((x - 0.5) / 0.5, 0, 1)
    r = np.where(s.kind[:n] == sc.FLUID, np.maximum(0.0, 1 - dt * 8.0 * f * f), 1.0)
    np.testing.assert_allclose(s.S[:n, 3], r, rtol=0, atol=1e-15)
    np.testing.assert_allclose(s.S[:n, 5], -2 * r, rtol=0, atol=1e-15)
    assert (r < 1).sum() > 100 and (r == 1).sum() > 100
    # a large dt clips the factor at 0; a zone running towards -x damps the low side
    z = np.array([[0.0, 0.5, 0.2, 10.0]])
    s.S[:n, 3] = 1.0
    sc.apply_damping(s.S, s.kind, n, 1.0, z)
    fluid = s.kind[:n] == sc.FLUID
    assert np.all(s.S[:n, 3][fluid & (x < 0.2)] == 0.0)
    assert np.all(s.S[:n, 3][fluid & (x >= 0.5)] == 1.0)


@pytest.mark.parametrize("change, key", [
    ({"wavemaker": {"height": 0.05, "period": 1.0, "x": -0.26}}, "wavemaker.x"),
    ({"wavemaker": {"height": 0.05, "period": 1.0, "x": 0.0, "order": 3}}, "wavemaker.order"),
    ({"wavemaker": {"height": -0.05, "period": 1.0, "x": 0.0}}, "wavemaker.height"),
    ({"wavemaker": {"period": 1.0, "x": 0.0}}, "wavemaker.height"),
    ({"damping": [{"start": 1.0, "end": 1.0}]}, r"damping\[0\]"),
    ({"damping": [{"start": 1.0, "end": 1.2, "axis": "y"}]}, r"damping\[0\].axis"),
    ({"damping": [{"start": 1.0, "end": 1.2, "redumax": 0.0}]}, r"damping\[0\].redumax"),
])
def test_case_errors_name_the_key(change, key):
    sec = flume(domain={"min": [-0.35, -0.1], "max": [1.6, 0.7]})
    sec.update(change)
    with pytest.raises(CaseError, match=key):
        FluidSolver(sec)


@pytest.mark.slow
def test_generated_wave_amplitude_matches_madsen_transfer():
    """Coarse, short run: T = 1 s, H = 0.05 m, d = 0.3 m (kd = 1.37, L = 1.37 m, group
    velocity 0.93 m/s), first order (m1 = 1.30, stroke 38 mm), dp = 0.02 m (H = 2.5 dp),
    ramp 1 period, beach (damping) from 1.4 m to the end wall at 2.6 m. The incident
    first-harmonic amplitude from a Mansard & Funke fit of gauges 0.5 / 0.7 / 0.9 m from
    the paddle (past the evanescent modes: exp(-k1 x) < 1 % at 0.5 m, k1 d > pi/2) over the
    period t = 2-3 s (the wave's front passed 0.9 m at 1 s), against H/2 = m1 S0 / 2.
    Measured: 0.89 H/2 at this dp (the coarse DBC piston and gauge; benchmarks/bench_waves.py
    has the finer runs). Tolerance: within 0.80-1.05 of H/2, so the test catches a wrong
    stroke or transfer (S0 for S0/2, H for H/2: a factor 2; a piston that leaks or stalls),
    not the coarse run's deficit; m1 against its shallow-water form kd (5 % apart here) is
    below what 15 particles per depth can resolve and is left to tests/fluid/test_waves_theory.py."""
    T, H, d = 1.0, 0.05, 0.3
    xs = [0.5, 0.7, 0.9]
    sec = flume(dp=0.02, length=2.6, wavemaker={"height": H, "period": T, "order": 1,
                                                 "ramp_periods": 1.0},
                damping=[{"start": 1.4, "end": 2.6}],
                probes={f"g{i}": {"kind": "elevation", "point": [x]} for i, x in enumerate(xs)},
                probe_rate=40.0)
    s = FluidSolver(sec)
    t, eta = [], []
    while s.time < 3.0:
        s.step(min(s.stable_dt(), 3.0 - s.time))
        if s.probes_due() and s.time >= 2.0 - 1e-9:
            p = s.sample_probes()
            t.append(s.time)
            eta.append([float(p[f"g{i}"]) - d for i in range(3)])
    t, eta = np.array(t), np.array(eta).T
    r = waves.reflection_analysis(eta, t, xs, d, T)[0]
    ratio = r.incident_amplitude / (H / 2)
    assert 0.80 < ratio < 1.05, (ratio, r)
    assert s.particle_counts()["lost"] == 0


def test_piston_in_3d_spans_the_periodic_width():
    """3-D flume periodic in y (as the paper's tank; 0.27 m wide here, the least five cells
    of h at dp = 0.03 m allow): the piston covers the
    whole width on the fluid's y lattice (layers x ny x nz particles) and moves as in 2-D
    (1e-12 m after 20 steps)."""
    dp = 0.03
    sec = {"dimensions": 3, "dp": dp, "coefsound": 10.0,
           "domain": {"min": [-0.45, 0.0, -0.15], "max": [1.2, 0.27, 0.7],
                      "periodic": ["y"]},
           "boxes": [{"kind": "tank", "min": [-0.3, -1.0, 0.0], "max": [1.0, 2.0, 0.6],
                      "open": ["z+", "y-", "y+"]}],
           "fills": [{"min": [-0.3, 0.0, 0.0], "max": [1.0, 0.27, 0.3]}],
           "wavemaker": {"height": 0.05, "period": 1.0, "x": 0.0}}
    s = FluidSolver(sec)
    rest = s._wm_rest
    ny, nz = 9, round((0.3 + 0.1) / dp)
    assert len(rest) == 3 * ny * nz
    np.testing.assert_allclose(np.unique(rest[:, 1]), (np.arange(ny) + 0.5) * dp)
    for _ in range(20):
        s.step(s.stable_dt())
    sl = s._body_slices[WAVEMAKER_BODY]
    np.testing.assert_allclose(s._body_pos[sl, 0], rest[:, 0] + s.wavemaker.position(s.time),
                               rtol=0, atol=1e-12)
    assert s.wavemaker_state()["force"].shape == (3,)
