"""Periodic box without walls: total momentum conserved to round-off."""
import numpy as np
import pytest

from fluid_node.sph import FluidSolver


def box(dim, visc, ddt, n=12, dp=0.01):
    L = n * dp
    lo, hi = [0.0] * dim, [L] * dim
    return dict(dimensions=dim, dp=dp, coefsound=10.0, h_swl=0.1, gravity=[0.0] * dim,
                viscosity=dict(model=visc), density_diffusion=dict(model=ddt),
                fills=[dict(min=lo, max=hi, hydrostatic=False)],
                domain=dict(min=lo, max=hi, periodic=["x", "y", "z"][:dim] if dim == 3
                            else ["x", "z"]))


@pytest.mark.parametrize("dim,visc,ddt", [(2, "artificial", "fourtakas"),
                                          (2, "laminar_sps", "molteni"),
                                          pytest.param(3, "artificial", "fourtakas",
                                                       marks=pytest.mark.slow),
                                          pytest.param(3, "laminar_sps", "none",
                                                       marks=pytest.mark.slow)])
def test_momentum_conserved(dim, visc, ddt):
    s = FluidSolver(box(dim, visc, ddt, n=20 if dim == 2 else 12))
    rng = np.random.default_rng(1)
    # random velocities of 0.1 m/s (Mach 0.1) and density noise of 0.5 %: vigorous pairwise
    # forces in every direction, through the periodic images on every axis
    n = s.n
    # plus a mean flow of (1, 0.3, 0.5) m/s so particles cross the periodic faces
    s.S[:n, 3:6] = rng.normal(0.0, 0.1, (n, 3)) + np.array([1.0, 0.3, 0.5])
    if dim == 2:
        s.S[:n, 4] = 0.0
    s.S[:n, 6] *= 1.0 + 0.005 * rng.standard_normal(n)
    p0 = s.total_momentum()
    scale = s.mass * np.abs(s.fluid_velocities()).sum()
    for _ in range(200):
        s.step(s.stable_dt())
    p1 = s.total_momentum()
    assert s.particle_counts()["fluid"] == n and s.lost_fluid == 0
    # Round-off: every pair force is evaluated exactly antisymmetrically (fl(a-b) = -fl(b-a)),
    # so only the summation order differs; the drift after 200 steps must stay below 1e-12 of
    # the sum of |momentum| (double precision eps 1.1e-16 times ~ 200 steps x a few terms).
    drift = np.abs(p1 - p0).max() / scale
    print(f"{dim}D {visc} {ddt}: relative momentum drift {drift:.2e}")
    assert drift < 1e-12
    # the particles crossed the periodic faces (the mean flow carried them ~1/4 of the box)
    # and were wrapped back into it
    x = s.fluid_positions()
    L = s.dmax[0] - s.dmin[0]
    assert (x >= -1e-12).all() and (x < L + 1e-12).all()
    assert s.time * 1.0 > 0.2 * L
