"""Blade cases (cases/blade_waves_*.toml): every case validates; the thick envelope's
still-water load is what hydrostatics says with the full pressure and gone with the
thin-blade settings the cases use (block_axial, pressure = "dynamic"); the l = 20 cm blade
sways with the first waves (interface_damping keeps the explicit coupling stable); a blade
bent into its box stops the run; the 5 cm blade's uprightness is expected to fail (it is
too short for the resolution, docs/blades.md "Comparison"). The Morison cases (the blade
as a line load, not resolved): the 5 cm blade stays upright through the first wave, the
20 cm one sways with it, force sent = force received, and the reaction reaches the fluid.

CI-sized: the still-water runs are 2 ms of simulated time (about 10 s each here); the sway
run is the default dp = 0.02 m to 5 s (about 3 min here); the Morison runs are at
dp = 0.04 m (the blade's load does not depend on resolving it), 5-6 s, under a minute each."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from broker.results import open_results, read_status

ROOT = Path(__file__).resolve().parents[2]
CASES = sorted((ROOT / "cases").glob("blade_waves_*.toml"))
RHO, G = 1000.0, 9.81


def cosim(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "broker.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def run(case: str, out: Path, *sets: str):
    args = ["run", str(ROOT / "cases" / case), "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    return cosim(*args)


def test_there_are_seven_blade_cases():
    assert [c.name for c in CASES] == [
        "blade_waves_2d_l05.toml", "blade_waves_2d_l10.toml", "blade_waves_2d_l20.toml",
        "blade_waves_2d_morison_l05.toml", "blade_waves_2d_morison_l10.toml",
        "blade_waves_2d_morison_l20.toml", "blade_waves_3d_l20.toml"]


@pytest.mark.parametrize("case", CASES, ids=lambda p: p.stem)
def test_case_checks(case):
    proc = cosim("check", str(case), timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def still_run(out, *sets):
    proc = run("blade_waves_2d_l20.toml", out, "run.end_time=0.002",
               "structure.output_rate=0", "fluid.probe_rate=1e6", *sets)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-2000:]
    with open_results(out / "results.h5") as f:
        assert read_status(f) == "completed"
        return {k: f[k][:] for k in ("fluid/time", "fluid/bodies/blade/force",
                                     "bodies/blade/time", "bodies/blade/force",
                                     "bodies/blade/tip_position")}


@pytest.fixture(scope="module")
def still_full(tmp_path_factory):
    """l = 20 cm at its default dp (0.02 m) for 2 ms with the full pressure on the whole
    envelope (the waves have not started: the ramp's first 2 ms move the paddle 1e-8 m)."""
    return still_run(tmp_path_factory.mktemp("full"), "fluid.bodies.blade.pressure=full",
                     "fluid.bodies.blade.block_axial=false")


@pytest.fixture(scope="module")
def still(tmp_path_factory):
    """The same with the case's thin-blade settings."""
    return still_run(tmp_path_factory.mktemp("still"))


@pytest.mark.slow
def test_structure_receives_the_force_the_fluid_sends(still_full):
    """The same numbers summed in a different order: equal to 1e-12 of the force."""
    tf, ff = still_full["fluid/time"], still_full["fluid/bodies/blade/force"]
    ts, fs = still_full["bodies/blade/time"], still_full["bodies/blade/force"]
    assert len(tf) == len(ts) > 5
    np.testing.assert_array_equal(tf, ts)
    scale = np.abs(fs).max()
    assert scale > 0.1
    np.testing.assert_allclose(ff, fs, rtol=0, atol=1e-12 * scale)


TOP_LOAD = -RHO * G * (0.3 - 0.24) * 3 * 0.02 * 0.02   # N, the envelope's top face


@pytest.mark.slow
def test_full_pressure_loads_the_envelope_top(still_full):
    """At t0 the envelope (3 dp = 0.06 m thick, 0.2 m long, on the measurement box) gets
    the still water's pressure on its top face only: Fz = -rho g (d - z_top) 3 dp x width
    with z_top = 0.04 + 0.20 m, d = 0.3 m: -0.706 N (measured -0.698, -1.1 %; tolerance
    3 %: the hydrostatic test's pressure error near the surface is 1 %, plus the kernel's
    truncation at the face), 110 x the 20 cm blade's buckling load. Horizontally the blade
    sits on the fluid lattice, so the fluid removed round the envelope leaves equal gaps
    and Fx is round-off (measured 1e-16 N): tolerance 1e-9 of |Fz|."""
    f0 = still_full["bodies/blade/force"][0]
    assert abs(f0[2] / TOP_LOAD - 1) < 0.03, (f0, TOP_LOAD)
    assert abs(f0[0]) < 1e-9 * abs(f0[2]), f0


@pytest.mark.slow
def test_thin_blade_settings_remove_the_still_water_load(still):
    """block_axial and pressure = "dynamic" leave the still blade with less than 1 % of
    that top-face load (the fluid's own hydrostatic error, 1-2 %, acts on the envelope's
    faces in opposite directions and along the axis, which block_axial drops)."""
    f = still["bodies/blade/force"]
    assert np.abs(f).max() < 0.01 * abs(TOP_LOAD), f


@pytest.mark.slow
def test_still_blade_does_not_move_in_the_first_ms(still):
    """initial = "static" starts the blade in equilibrium in still water; in 2 ms its tip
    moves by less than 1e-6 m (0.005 % of dp)."""
    tip = still["bodies/blade/tip_position"]
    assert np.abs(tip - tip[0]).max() < 1e-6


def sway_run(tmp_path, case, dp, end_time):
    x = (np.floor(3.25 / dp - 0.5 + 0.5) + 0.5) * dp     # on the fluid lattice
    proc = run(case, tmp_path / "sway", f"fluid.dp={dp}", f"run.end_time={end_time}",
               f"structure.bodies.blade.base=[{x},0.0,0.04]", "fluid.probe_rate=40")
    assert proc.returncode == 0, proc.stderr[-2000:]
    with open_results(tmp_path / "sway" / "results.h5") as f:
        return {k: f[k][:] for k in ("bodies/blade/time", "bodies/blade/tip_position",
                                     "bodies/blade/node_position", "probes/time",
                                     "probes/u_blade", "fluid/bodies/blade/interface_energy")}


@pytest.mark.slow
def test_l20_tip_follows_the_near_bed_velocity(tmp_path):
    """l = 20 cm at the default dp to 5 s: the first wave reaches the blade at about 3.5 s.
    Over 3.5-5 s the tip's x velocity has the sign of the velocity probe's u 15 cm upstream
    more often than not (> 60 % of the rows where |u| > 0.03 m/s: the blade lags the flow
    by a fraction of a period), it sways by more than 2 cm (measured 9 cm; the paper's 3-D
    blade 17.4 cm over a full cycle), and the exchange created less than 1 % of the energy
    it moved (measured 0.04 %): the coupling is stable."""
    assert_sways_with_the_flow(sway_run(tmp_path, "blade_waves_2d_l20.toml", 0.02, 5.0))


def assert_sways_with_the_flow(r):
    """Over 3.5 s to the end the tip's x velocity has the sign of u 15 cm upstream in > 60 %
    of the rows where |u| > 0.03 m/s, the tip sways by more than 2 cm, and the exchange
    created less than 1 % of the energy it moved."""
    t, tip = r["bodies/blade/time"], r["bodies/blade/tip_position"]
    w = t >= 3.5
    vx = np.gradient(tip[w, 0], t[w])
    u = np.interp(t[w], r["probes/time"], r["probes/u_blade"][:, 0])
    m = np.abs(u) > 0.03
    assert m.sum() > 10
    assert np.mean(np.sign(vx[m]) == np.sign(u[m])) > 0.6
    assert np.ptp(tip[w, 0]) > 0.02
    created, exchanged = r["fluid/bodies/blade/interface_energy"][-1]
    assert exchanged > 0 and abs(created) < 0.01 * exchanged


@pytest.mark.xfail(strict=True, reason="the 5 cm blade is 1-2 envelope particles long at "
                   "dp = 0.04-0.02 m and is pushed over before the first wave (docs/blades.md "
                   "'Comparison'); the paper's blade stays upright")
@pytest.mark.slow
def test_l05_stays_upright(tmp_path):
    """The 5 cm blade (Cauchy number 1) stays upright: its tip keeps 95 % of its height
    above the base (tilt below 18 deg) through the first wave at the blade."""
    r = sway_run(tmp_path, "blade_waves_2d_l05.toml", 0.04, 6.0)
    nodes = r["bodies/blade/node_position"]
    height = (nodes[:, -1, 2] - nodes[:, 0, 2]) / 0.05
    assert height.min() > 0.95


@pytest.mark.slow
def test_a_blade_bent_into_the_box_stops_the_run(tmp_path):
    """The beam has no contact: at dp = 0.04 m the 20 cm blade's 12 cm envelope is pressed
    flat within a second and its nodes reach the box it stands on; the fluid node stops the
    run there with a message, instead of letting the blade pass through the box (the
    25 s runs made before this check did: docs/blades.md)."""
    proc = run("blade_waves_2d_l20.toml", tmp_path / "wall", "fluid.dp=0.04",
               "structure.bodies.blade.base=[3.26,0.0,0.04]", "run.end_time=3")
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert "runs into a fixed wall" in last and "no contact" in last, last


def morison_run(tmp_path, case, end_time, *sets):
    """A Morison case at dp = 0.04 m (7.5 particles per depth: a coarse wave, but the line
    load needs no resolution of the blade), the blade moved onto that lattice as the
    resolved cases are (it makes no difference to a Morison blade)."""
    out = tmp_path / "m"
    proc = run(case, out, "fluid.dp=0.04", "structure.bodies.blade.base=[3.26,0.0,0.04]",
               f"run.end_time={end_time}", "fluid.probe_rate=40", *sets)
    assert proc.returncode == 0, proc.stderr[-2000:]
    with open_results(out / "results.h5") as f:
        return {k: f[k][:] for k in ("bodies/blade/time", "bodies/blade/tip_position",
                                     "bodies/blade/node_position", "bodies/blade/force",
                                     "fluid/time", "fluid/bodies/blade/force", "probes/time",
                                     "probes/u_blade", "fluid/bodies/blade/interface_energy")}


@pytest.fixture(scope="module")
def morison_l20(tmp_path_factory):
    return morison_run(tmp_path_factory.mktemp("m20"), "blade_waves_2d_morison_l20.toml", 5.0)


@pytest.mark.slow
def test_morison_l20_sways_with_the_first_wave(morison_l20):
    """As the resolved blade's test: over 3.5-5 s the tip's x velocity has the sign of u
    15 cm upstream in > 60 % of the rows where |u| > 0.03 m/s, it sways by more than 2 cm
    (the paper's blade 17.4 cm over a full cycle), and the exchange created less than 1 %
    of the energy it moved."""
    assert_sways_with_the_flow(morison_l20)


@pytest.mark.slow
def test_morison_structure_receives_the_force_the_fluid_sends(morison_l20):
    """Every window's line load arrives as sent (1e-12 of the largest force), and the
    blade is loaded (more than 1 mN: the wave reaches it)."""
    tf, ff = morison_l20["fluid/time"], morison_l20["fluid/bodies/blade/force"]
    ts, fs = morison_l20["bodies/blade/time"], morison_l20["bodies/blade/force"]
    np.testing.assert_array_equal(tf, ts)
    scale = np.abs(fs).max()
    assert scale > 1e-3
    np.testing.assert_allclose(ff, fs, rtol=0, atol=1e-12 * scale)


@pytest.mark.slow
def test_morison_reaction_reaches_the_fluid(morison_l20, tmp_path):
    """The same run with spacing = 0 (no reaction on the fluid) has a different velocity
    15 cm upstream (the blade's wake and reflection), but only slightly: one 2 cm blade per
    0.12 m takes a small share of the wave's momentum (less than 10 % of the probe's peak
    speed: an upper bound for "small", not a fit; measured 5.1 % at dp = 0.04 m, 5 s, with
    the cases' coefh 1.5 and water's viscosity; 0.7 % with the old coefh 1, alpha 0.01)."""
    free = morison_run(tmp_path, "blade_waves_2d_morison_l20.toml", 5.0,
                       "fluid.bodies.blade.spacing=0")
    u1 = morison_l20["probes/u_blade"][:, 0]
    u0 = free["probes/u_blade"][:, 0]
    assert len(u1) == len(u0)
    diff = np.abs(u1 - u0).max()
    assert diff > 1e-6, diff
    assert diff < 0.1 * np.abs(u0).max(), (diff, np.abs(u0).max())


@pytest.mark.slow
def test_morison_l05_stays_upright(tmp_path):
    """The 5 cm blade (Cauchy number 1) stays upright through the first wave, as the
    paper's and the experiment's: its tip keeps 95 % of its height above the base (the
    criterion of the resolved case's xfail above; measured 98.7 % at this dp, 95.7 % in the
    case's own 25 s at dp = 0.02)."""
    r = morison_run(tmp_path, "blade_waves_2d_morison_l05.toml", 6.0)
    nodes = r["bodies/blade/node_position"]
    height = (nodes[:, -1, 2] - nodes[:, 0, 2]) / 0.05
    assert height.min() > 0.95
    assert np.abs(r["bodies/blade/force"][:, 0]).max() > 1e-3   # the wave did load it
