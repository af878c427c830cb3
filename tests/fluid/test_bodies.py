"""Moving boundary particles (body envelopes) in the SPH solver: the fluid force on a body,
its exchange with the fluid's momentum, motion, and checkpoints."""
import numpy as np
import pytest

from fluid_node.sph import FluidSolver, FluidDivergence
from protocol.schema import CaseError

DP = 0.01


def _block(x0, x1, z0, z1, dp=DP):
    xs = np.arange(x0 + dp / 2, x1, dp)
    zs = np.arange(z0 + dp / 2, z1, dp)
    X, Z = np.meshgrid(xs, zs)
    return np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1)


@pytest.mark.slow
def test_submerged_body_feels_buoyancy():
    """A fixed block in a tank at rest: the fluid force is rho g A per metre of depth.
    Tolerance 3 %: the solver's hydrostatic pressure is within 2 % of rho g (H - z)
    (tests/fluid/test_hydrostatic.py) and the force on a DBC shell oscillates with the
    column's acoustic ringing; measured 0.3-1.3 % over 0.4-1.0 s."""
    sec = {"dimensions": 2, "dp": DP,
           "boxes": [{"kind": "tank", "min": [0, 0], "max": [0.6, 0.5], "open": ["z+"]}],
           "fills": [{"min": [0, 0], "max": [0.6, 0.4]}]}
    body = _block(0.25, 0.35, 0.15, 0.20)
    s = FluidSolver(sec, bodies={"b": body})
    assert s.particle_counts()["body"] == len(body)
    assert any("inside body envelopes" in n for n in s.notes)
    buoyancy = 1000.0 * 9.81 * len(body) * DP * DP
    forces = []
    for t in (0.4, 0.6, 0.8):
        s.run_until(t)
        forces.append(s.body_forces("b").sum(axis=0))
    forces = np.array(forces)
    assert np.abs(forces[:, 2] / buoyancy - 1).max() < 0.03, forces[:, 2] / buoyancy
    # symmetric scene: no net horizontal force beyond round-off of the pair sums
    assert np.abs(forces[:, 0]).max() < 1e-6 * buoyancy


def test_force_on_body_is_minus_the_force_on_the_fluid():
    """Periodic box without walls or gravity, body moving through fluid at rest: over one
    step the fluid's momentum changes by -dt x (force on the body), since the pair terms are
    antisymmetric and the fluid's velocity update and body_forces() use the same (mid-step)
    evaluation. Round-off tolerance: 1e-9 of the force x dt (sums of ~1e4 terms)."""
    sec = {"dimensions": 2, "dp": DP, "gravity": [0.0, 0.0], "h_swl": 0.3,
           "domain": {"min": [0, 0], "max": [0.4, 0.4], "periodic": ["x", "z"]},
           "fills": [{"min": [0, 0], "max": [0.4, 0.4], "hydrostatic": False}]}
    body = _block(0.15, 0.25, 0.17, 0.23)
    s = FluidSolver(sec, bodies={"b": body})
    vel = np.tile([0.3, 0.0, 0.1], (len(body), 1))
    s.set_body_motion("b", body, vel)
    for _ in range(20):   # let a flow develop around the body
        s.step(s.stable_dt())
    p0 = s.total_momentum()
    dt = s.stable_dt()
    s.step(dt)
    f = s.body_forces("b").sum(axis=0)[[0, 2]]
    dp_fluid = s.total_momentum() - p0
    assert np.abs(f).max() > 1e-3  # the body does push the fluid
    np.testing.assert_allclose(dp_fluid, -dt * f, rtol=0, atol=1e-9 * np.abs(f).max() * dt)
    # the body moved on with its velocity over the steps
    np.testing.assert_allclose(s.body_positions("b"), body + vel * s.time, atol=1e-12)


def test_checkpoint_restores_a_step_bit_for_bit():
    sec = {"dimensions": 2, "dp": DP,
           "boxes": [{"kind": "tank", "min": [0, 0], "max": [0.4, 0.4], "open": ["z+"]}],
           "fills": [{"min": [0, 0], "max": [0.2, 0.3]}]}
    body = _block(0.25, 0.28, 0.0, 0.1)
    s = FluidSolver(sec, bodies={"b": body})
    s.run_until(0.02)
    token = s.save_state()
    s.set_body_motion("b", body, np.tile([0.1, 0, 0], (len(body), 1)))
    dt = s.stable_dt()
    s.step(dt)
    f1, x1, t1 = s.body_forces("b"), s.fluid_positions().copy(), s.time
    order1 = np.argsort(s.ids[:s.n])
    s.restore_state(token)
    assert s.time == pytest.approx(0.02)
    s.set_body_motion("b", body, np.tile([0.1, 0, 0], (len(body), 1)))
    s.step(s.stable_dt())
    assert s.time == t1
    np.testing.assert_array_equal(s.body_forces("b"), f1)
    np.testing.assert_array_equal(s.fluid_positions(), x1)
    np.testing.assert_array_equal(np.argsort(s.ids[:s.n]), order1)


def test_bad_bodies_are_refused():
    sec = {"dimensions": 2, "dp": DP,
           "boxes": [{"kind": "tank", "min": [0, 0], "max": [0.4, 0.4]}],
           "fills": [{"min": [0, 0], "max": [0.2, 0.3]}]}
    with pytest.raises(CaseError, match="outside the fluid domain"):
        FluidSolver(sec, bodies={"b": np.array([[5.0, 0, 0.1]])})
    with pytest.raises(CaseError, match="x-z plane"):
        FluidSolver(sec, bodies={"b": np.array([[0.1, 0.2, 0.1]])})
    s = FluidSolver(sec, bodies={"b": _block(0.25, 0.28, 0.0, 0.1)})
    n = s.particle_counts()["body"]
    with pytest.raises(ValueError, match="must be"):
        s.set_body_motion("b", np.zeros((n + 1, 3)), np.zeros((n + 1, 3)))
    far = _block(0.25, 0.28, 0.0, 0.1) + [10.0, 0, 0]
    with pytest.raises(FluidDivergence, match="outside the fluid domain"):
        s.set_body_motion("b", far, np.zeros_like(far))


@pytest.mark.slow
def test_dynamic_pressure_leaves_no_force_in_still_water():
    """body_pressure = "dynamic": the body's force comes from the pressure less the still
    water's rho0 g (surface - z), so the submerged block of the buoyancy test feels almost
    nothing: below 3 % of its buoyancy (the fluid's hydrostatic error, 2 %, remains)."""
    sec = {"dimensions": 2, "dp": DP,
           "boxes": [{"kind": "tank", "min": [0, 0], "max": [0.6, 0.5], "open": ["z+"]}],
           "fills": [{"min": [0, 0], "max": [0.6, 0.4]}]}
    body = _block(0.25, 0.35, 0.15, 0.20)
    s = FluidSolver(sec, bodies={"b": body}, body_pressure="dynamic")
    buoyancy = 1000.0 * 9.81 * len(body) * DP * DP
    s.run_until(0.4)
    f = s.body_forces("b").sum(axis=0)
    assert np.abs(f).max() < 0.03 * buoyancy, f / buoyancy
    with pytest.raises(CaseError, match="full.*dynamic"):
        FluidSolver(sec, bodies={"b": body}, body_pressure="static")
