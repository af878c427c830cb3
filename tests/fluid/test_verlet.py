"""The Verlet integrator (fluid.integrator = "verlet"): one force evaluation per step, the
same validations as the symplectic scheme, and checkpoints that repeat a step exactly."""
import numpy as np
import pytest

from fluid_node.sph import FluidSolver
from fluid_node.sph import scheme as sc
from protocol.schema import CaseError

from .cases import dam_break_2d, experiment_band, nearest_experiment_error, run_front

A = 0.25


class _Counting:
    """The interaction kernel with a call counter (the rest of Kernels unchanged)."""
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args):
        self.calls += 1
        return self.fn(*args)


def test_one_force_evaluation_per_step_against_two():
    calls = {}
    for integrator in ("symplectic", "verlet"):
        s = FluidSolver(dam_break_2d(a=A, res=8, integrator=integrator))
        s.step(s.stable_dt())            # the first step also evaluates the start state
        counter = _Counting(s.k.interact)
        s.k = sc.Kernels(counter, s.k.bin_sort, s.k.predictor, s.k.corrector, s.k.sps_update)
        for _ in range(10):
            s.step(s.stable_dt())
        calls[integrator] = counter.calls
    # symplectic: the forces at t^n (for dt and the predictor) and at t^{n+1/2}
    assert calls == {"symplectic": 20, "verlet": 10}


def test_a_restored_checkpoint_repeats_the_steps_exactly():
    """An implicit coupling window is stepped again from a checkpoint: with Verlet the
    checkpoint must carry t^{n-1} and the corrective-step count, or the repeat differs."""
    s = FluidSolver(dam_break_2d(a=A, res=8, integrator="verlet", verlet_steps=3))
    for _ in range(5):
        s.step(s.stable_dt())
    token = s.save_state()
    runs = []
    for _ in range(2):
        s.restore_state(token)
        for _ in range(4):               # crosses a corrective step (every 3)
            s.step(s.stable_dt())
        order = np.argsort(s.ids[:s.n])
        runs.append(s.S[:s.n][order].copy())
    assert np.array_equal(runs[0], runs[1])


def test_verlet_and_symplectic_agree_on_a_short_dam_break():
    """Both integrators approximate one solution: after T = 1.5 (dimensionless), at a/10,
    the fronts differ by less than one particle spacing (a/10 = 0.1 column widths)."""
    fronts = {}
    for integrator in ("symplectic", "verlet"):
        s = FluidSolver(dam_break_2d(a=A, res=10, integrator=integrator))
        fronts[integrator] = run_front(s, A, [1.0, 1.5])
    print(f"fronts: {fronts}")
    assert np.max(np.abs(fronts["verlet"] - fronts["symplectic"])) < 0.1


@pytest.mark.slow
def test_verlet_front_within_experimental_scatter():
    """The symplectic scheme's validation (test_dam_break_2d), run with Verlet: the front at
    dp = a/20 no farther from the nearest experiment than the experiments are from each
    other (about 11 %) at every time from T = 0.9 to 4."""
    T = np.round(np.arange(0.9, 4.01, 0.1), 2)
    s = FluidSolver(dam_break_2d(a=A, res=20, integrator="verlet"))
    Z = run_front(s, A, T)
    assert s.lost_fluid == 0
    _, _, _, spread = experiment_band(T)
    err = nearest_experiment_error(T, Z)
    print(f"verlet, dp=a/20: max rel. error to nearest experiment {np.nanmax(err):.3f}, "
          f"tol {np.nanmax(spread):.3f}, {s.steps} steps")
    assert np.nanmax(err) <= np.nanmax(spread)


@pytest.mark.slow
def test_verlet_keeps_a_tank_at_rest_with_hydrostatic_pressure():
    """test_hydrostatic's tank with Verlet: pressure within 2 % of rho g d at four depths
    (time average over 1-1.5 s, as there) and no motion above 1 % of sqrt(g H)."""
    H, dp, depths = 0.5, 0.02, (0.1, 0.2, 0.3, 0.4)
    sec = dict(dimensions=2, dp=dp, coefsound=20.0, probe_rate=100.0, integrator="verlet",
               boxes=[dict(min=[0, 0], max=[0.5, 0.7], layers=3, open=["z+"])],
               fills=[dict(min=[0, 0], max=[0.5, H])],
               probes={f"p{d}": dict(kind="pressure", point=[0.25, H - d]) for d in depths})
    s = FluidSolver(sec)
    late, vmax = [], 0.0
    while s.time < 1.5:
        s.step(s.stable_dt())
        if s.probes_due():
            x = s.sample_probes()
            if s.time >= 1.0:
                late.append(x)
                v = s.fluid_velocities()
                vmax = max(vmax, float(np.sqrt((v ** 2).sum(axis=1)).max()))
    for d in depths:
        p = np.mean([float(x[f"p{d}"]) for x in late])
        print(f"depth {d} m: p / (rho g d) - 1 = {p / (1000 * 9.81 * d) - 1:+.4f}")
        assert abs(p / (1000 * 9.81 * d) - 1.0) < 0.02
    print(f"max speed over 1-1.5 s: {vmax:.4f} m/s (bound {0.01 * np.sqrt(9.81 * H):.4f})")
    assert vmax < 0.01 * np.sqrt(9.81 * H)


def test_an_unknown_integrator_is_refused_by_name():
    with pytest.raises(CaseError, match="integrator"):
        FluidSolver(dam_break_2d(a=A, res=8, integrator="rk4"))
    with pytest.raises(CaseError, match="verlet_steps"):
        FluidSolver(dam_break_2d(a=A, res=8, integrator="verlet", verlet_steps=0))
