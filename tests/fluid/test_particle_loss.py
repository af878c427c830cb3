"""Particles that leave the domain are removed, counted and reported, never silently lost."""
import numpy as np
import pytest

from fluid_node.sph import FluidDivergence, FluidSolver

A = 0.25


def outflow(max_lost_fraction):
    # dam break in a tank without a right wall: the surge runs out of the domain at x = 2a
    dp = A / 10
    return dict(dimensions=2, dp=dp, coefsound=20.0,
                boxes=[dict(min=[0.0, 0.0], max=[2 * A, 2.5 * A], layers=3,
                            open=["x+", "z+"])],
                fills=[dict(min=[0.0, 0.0], max=[A, 2 * A])],
                domain=dict(min=[-4 * dp, -4 * dp], max=[2 * A, 3 * A]),
                limits=dict(max_lost_fraction=max_lost_fraction))


@pytest.mark.slow
def test_lost_particles_are_counted():
    s = FluidSolver(outflow(1.0))
    n0 = s.particle_counts()["fluid"]
    lost_prev = 0
    while s.time < 0.6:
        s.step(s.stable_dt())
        c = s.particle_counts()
        # exact accounting at every step: kept + lost = initial, lost never decreases
        assert c["fluid"] + c["lost"] == n0 == c["initial_fluid"]
        assert c["lost"] >= lost_prev
        lost_prev = c["lost"]
        # the removed particles really left: every kept particle is inside the domain
        assert s.fluid_positions()[:, 0].max() <= 2 * A
    assert s.diagnostics()["lost"] == lost_prev > 0.3 * n0
    assert s.lost_boundary == 0


def test_too_many_lost_is_divergence():
    s = FluidSolver(outflow(0.05))
    n0 = s.n_initial_fluid
    with pytest.raises(FluidDivergence) as err:
        while s.time < 0.6:
            s.step(s.stable_dt())
    assert err.value.reason == "lost"
    # raised at the binning where the count first passed 5 % (a step removes at most one
    # column of particles, 20 here, so the count is just past the limit)
    assert 0.05 * n0 < s.lost_fluid <= 0.05 * n0 + 25
