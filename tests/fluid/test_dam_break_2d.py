"""2-D dam break: surge front against Martin & Moyce (1952) and Koshizuka & Oka (1996), and
convergence with dp."""
import numpy as np
import pytest

from fluid_node.sph import FluidSolver

from .cases import dam_break_2d, experiment_band, nearest_experiment_error, run_front

pytestmark = pytest.mark.slow   # three resolutions of the dam break, minutes

A = 0.25
# Published range both experiments cover with our 5.5 a tank (the front hits the far wall
# at Z = 5.5, T ~ 4.2): T from the first Martin & Moyce point to 4.
T_CMP = np.round(np.arange(0.9, 4.01, 0.1), 2)
T_CONV = np.round(np.arange(1.0, 3.01, 0.5), 2)


@pytest.fixture(scope="module")
def fronts():
    out = {}
    for res in (10, 20, 40):
        s = FluidSolver(dam_break_2d(a=A, res=res))
        T = T_CMP if res == 20 else T_CONV
        out[res] = (T, run_front(s, A, T))
        assert s.lost_fluid == 0
    return out


def test_front_within_experimental_scatter(fronts):
    T, Z = fronts[20]
    # Tolerance = the experiments' own scatter over this range: the largest relative spread
    # between the three data sets (Martin & Moyce a = 1.125 in and 2.25 in, Koshizuka & Oka),
    # about 11 %, from the data files. The simulation must be no farther than that from the
    # nearest experimental curve at every time (the experiments differ by gate release and
    # reading uncertainty; a model is "within scatter" if it is as close as they are to
    # each other).
    _, _, _, spread = experiment_band(T)
    tol = np.nanmax(spread)
    err = nearest_experiment_error(T, Z)
    print(f"dp=a/20: max rel. error to nearest experiment {np.nanmax(err):.3f}, tol {tol:.3f}")
    assert np.nanmax(err) <= tol


def test_front_converges_with_dp(fronts):
    z10, z20, z40 = fronts[10][1], fronts[20][1][np.isin(fronts[20][0], T_CONV)], fronts[40][1]
    d1 = np.max(np.abs(z20 - z10))
    d2 = np.max(np.abs(z40 - z20))
    print(f"front change a/10->a/20: {d1:.3f}, a/20->a/40: {d2:.3f} (in column widths)")
    # Convergence: halving dp must shrink the change in the front at least by a factor 1.5
    # (a first-order method gives 2; 1.5 leaves room for the particle-scale noise of the
    # front, which is one particle = 1/40 of a column width at the finest level).
    assert d2 < d1 / 1.5
    # and the finest front is still within the experiments' scatter (see above)
    _, _, _, spread = experiment_band(T_CMP)
    assert np.nanmax(nearest_experiment_error(T_CONV, z40)) <= np.nanmax(spread)
