"""Hydrostatic tank at rest: pressure profile and absence of spurious motion."""
import numpy as np
import pytest

from fluid_node.sph import FluidSolver

pytestmark = pytest.mark.slow   # the tank's module fixture settles for 20-40 s

H = 0.5        # water depth [m]
DP = 0.02      # 25 particle layers over the depth: coarse, fits the test budget
DEPTHS = [0.1, 0.2, 0.3, 0.4]
RHO_G = 1000.0 * 9.81


@pytest.fixture(scope="module")
def tank_run():
    sec = dict(dimensions=2, dp=DP, coefsound=20.0, probe_rate=100.0,
               boxes=[dict(min=[0, 0], max=[0.5, 0.7], layers=3, open=["z+"])],
               fills=[dict(min=[0, 0], max=[0.5, H])],
               probes={**{f"p{d}": dict(kind="pressure", point=[0.25, H - d]) for d in DEPTHS},
                       "eta": dict(kind="elevation", point=[0.25]),
                       "v": dict(kind="velocity", point=[0.25, 0.5 * H])})
    s = FluidSolver(sec)
    samples, ke, vmax, t = [], [], [], []
    while s.time < 1.5:
        s.step(s.stable_dt())
        if s.probes_due():
            samples.append(s.sample_probes())
            v = s.fluid_velocities()
            ke.append(0.5 * s.mass * float((v ** 2).sum()))
            vmax.append(float(np.sqrt((v ** 2).sum(axis=1)).max()))
            t.append(s.time)
    return s, samples, np.array(ke), np.array(vmax), np.array(t)


def test_pressure_profile_within_2_percent(tank_run):
    s, samples, _, _, t = tank_run
    late = [x for x, tt in zip(samples, t) if tt >= 1.0]
    # Settled state = time average over 0.5 s (about 20 acoustic periods 4H/cs) after 1 s of
    # settling: the weakly compressible fluid keeps a small acoustic breathing of ~1 % that a
    # pressure gauge averages out. The issue asks for 2 % of rho g (H - z) at every depth.
    for d in DEPTHS:
        p = np.mean([float(x[f"p{d}"]) for x in late])
        print(f"depth {d} m: p / (rho g d) - 1 = {p / (RHO_G * d) - 1.0:+.4f} (tolerance 0.02)")
        assert abs(p / (RHO_G * d) - 1.0) < 0.02, (d, p, RHO_G * d)
    # the free surface stays where it was filled (within a quarter of a particle spacing)
    eta = np.mean([float(x["eta"]) for x in late])
    print(f"surface {eta:.5f} m (filled to {H} m, tolerance {0.25 * DP} m)")
    assert abs(eta - H) < 0.25 * DP


def test_probe_layout_and_velocity_probe(tank_run):
    s, samples, _, _, t = tank_run
    layout = s.probe_layout()
    assert layout["v"] == (2,) and layout["eta"] == () and layout[f"p{DEPTHS[0]}"] == ()
    for x in samples:
        assert {k: np.shape(v) for k, v in x.items()} == layout
    # sampled at the case's 100 Hz from t = 0 (one sample per 0.01 s, first at the first step)
    assert abs(len(samples) - 1.5 * 100) <= 2
    # the probe sees the tank at rest (same 1 % of sqrt(g H) bound as below)
    late = np.array([x["v"] for x, tt in zip(samples, t) if tt >= 0.5])
    assert np.abs(late).max() < 0.01 * np.sqrt(9.81 * H)


def test_no_spurious_growing_motion(tank_run):
    s, _, ke, vmax, t = tank_run
    # "At rest": the largest particle speed after settling is under 1 % of the
    # gravity-wave speed sqrt(g H) = 2.2 m/s (the DBC start-up transient is ~1e-3 m/s).
    print(f"max speed after 0.5 s: {vmax[t >= 0.5].max():.2e} m/s (bound "
          f"{0.01 * np.sqrt(9.81 * H):.3f}); KE peak last/middle third "
          f"{ke[t >= 1.0].max() / ke[(t >= 0.5) & (t < 1.0)].max():.2f} (bound 2)")
    assert vmax[t >= 0.5].max() < 0.01 * np.sqrt(9.81 * H)
    # Not growing: the kinetic energy of the last third is no larger than twice the peak of the
    # middle third (an instability grows by orders of magnitude, the settling decays).
    mid, last = ke[(t >= 0.5) & (t < 1.0)], ke[t >= 1.0]
    assert last.max() <= 2.0 * mid.max()
    assert s.lost_fluid == 0
