"""3-D dam break (coarse): the surge front of the 3-D solver against the 2-D one."""
import numpy as np
import pytest

from fluid_node.sph import FluidSolver

from .cases import dam_break_2d, dam_break_3d, run_front

pytestmark = pytest.mark.slow   # a 3-D dam break, minutes

A = 0.25
T = np.array([1.0, 1.5, 2.0, 2.5, 3.0])


def test_3d_front_matches_2d():
    # 3-D: column 1.2 a across, periodic in y, dp = a/10 (2400 fluid particles, 3-D kernels
    # with h = sqrt(3) dp); 2-D at the same dp (h = sqrt(2) dp) and at dp = a/20.
    s3 = FluidSolver(dam_break_3d(a=A, res=10))
    z3 = run_front(s3, A, T)
    z2 = run_front(FluidSolver(dam_break_2d(a=A, res=10, length=4.5)), A, T)
    z2f = run_front(FluidSolver(dam_break_2d(a=A, res=20, length=4.5)), A, T)
    dev = np.max(np.abs(z3 - z2) / z2)
    # Tolerance: the 2-D front's own discretisation uncertainty at this dp, measured as its
    # largest relative change when dp is halved (about 8 %): 3-D and 2-D use different h/dp,
    # so they may differ by as much as one resolution step, no more.
    tol = np.max(np.abs(z2f - z2) / z2)
    print(f"3-D vs 2-D front: max rel. deviation {dev:.3f}, tolerance {tol:.3f}")
    assert dev <= tol
    assert s3.lost_fluid == 0
