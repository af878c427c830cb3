"""The CUDA path (fluid.device = "cuda", fluid_node/sph/cuda.py) against the CPU path.

Without a GPU the kernels run under Numba's CUDA simulator, in subprocesses (the simulator
is chosen when numba.cuda is first imported): small scenes, a few steps, every kernel and
feature branch of the CUDA path at least once, compared step for step with the CPU solver
given the same dt. Separately, every kernel is compiled to PTX for an H100 (sm_90) with
numba-cuda's real compiler, which the simulator does not exercise.

Tolerance, for every field: 1e-11 of the field's largest magnitude. Both paths are float64
and evaluate the same pair terms (physics.py's functions, compiled for each target); the
GPU gathers each particle's sums from its neighbours while the CPU adds each pair to both
sides, so the sums differ in the order of addition only: about 1e-16 relative per
evaluation for sums of at most a few hundred terms (measured: at most 3e-14 over these
scenes). A wrong or missing term shows at 1e-3 or more. The cell order must match exactly
(the GPU's counting sort is made stable, as the CPU's)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fluid_node.sph import FluidSolver
from fluid_node.sph import cuda as gpu
from protocol.schema import CaseError
from tests.fluid.cases import dam_break_2d

ROOT = Path(__file__).resolve().parents[2]
TOL = 1e-11

needs_numba_cuda = pytest.mark.skipif(gpu.cuda is None, reason="numba-cuda is not installed "
                                      "(pip install -e '.[test]')")


# The scenes run in two subprocesses side by side, one per core of a two-core machine: the
# 3-D scene alone takes about as long under the simulator as all the others together (302 s
# against 233 s in one process here). Measured back to back, warm cache, this 2-core VM:
# the fixture took 186 s split so against 422 s as one process.
FIRST_GROUP = ["dam_break_3d"]


@pytest.fixture(scope="module")
def scenes():
    from tests.fluid.cuda_scenes import SCENES
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1", NUMBA_NUM_THREADS="1")
    groups = [FIRST_GROUP, [name for name in SCENES if name not in FIRST_GROUP]]
    procs = [subprocess.Popen([sys.executable, "-m", "tests.fluid.cuda_scenes", *names],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for names in groups]
    done = [proc.communicate() for proc in procs]   # both finished before any assert
    out = {}
    for names, proc, (stdout, stderr) in zip(groups, procs, done):
        assert proc.returncode == 0, f"scenes {names}:\n{stderr[-3000:]}"
        out.update(json.loads(stdout.strip().splitlines()[-1]))
    assert set(out) == set(SCENES), sorted(out)
    return out


SIDE_BY_SIDE = ["periodic_box", "sps_box", "point_forces", "dam_break_2d", "flume_verlet",
                "body_dynamic", "dam_break_3d", "shifting", "relaxation"]


@needs_numba_cuda
@pytest.mark.slow
@pytest.mark.parametrize("name", SIDE_BY_SIDE)
def test_cuda_steps_match_the_cpu(scenes, name):
    res = scenes[name]
    assert res["same_order"], "the cell order differs from the CPU's"
    assert res["counts_equal"]
    assert not res["probes_read_host"], "sampling the probes copied the particles to the host"
    for field, gap in res["gaps"].items():
        assert gap <= TOL, f"{name}: {field} differs by {gap:.3g} of its magnitude"


@needs_numba_cuda
@pytest.mark.slow
def test_the_shifting_scene_shifts(scenes):
    """The shifting scene's comparison covers a shift that happened: over its 5 steps the
    particles moved at least 1e-6 dp against the same steps without shifting (the
    comparison's gaps are 1e-11 of the positions' magnitude, about 1e-10 dp)."""
    res = scenes["shifting"]
    assert res["shift_dp"] > 1e-6, res["shift_dp"]
    assert "shift_sums" in res["gaps"]


@needs_numba_cuda
@pytest.mark.slow
@pytest.mark.parametrize("variant", ["free_slip", "no_slip", "wall"])
def test_cuda_mdbc_walls_and_bodies_match_the_cpu(scenes, variant):
    """mDBC on the device: free-slip walls with a moving mDBC body whose ghosts come with
    its motion, no-slip walls with a wall_pressure probe, walls keeping their own velocity;
    the same tolerance."""
    res = scenes["mdbc"][variant]
    assert res["same_order"] and res["counts_equal"]
    assert not res["probes_read_host"]
    for field, gap in res["gaps"].items():
        assert gap <= TOL, f"mdbc {variant}: {field} differs by {gap:.3g} of its magnitude"


@needs_numba_cuda
@pytest.mark.slow
def test_cuda_drops_lost_particles_and_stops_on_non_finite(scenes):
    res = scenes["loss_and_nonfinite"]
    assert res["lost"] == [1, 1]
    assert res["reasons"] == ["nonfinite", "nonfinite"]


@needs_numba_cuda
@pytest.mark.slow
def test_device_memory_is_what_cosim_check_counts(scenes):
    """CudaStep's device arrays against fluid_node.section.estimate_device_memory, which
    `cosim check` reports for a cuda case, given the same capacity, cells and body
    particles (artificial viscosity; laminar + SPS; mDBC walls with shifting and a body of
    100 particles): equal up to the fixed few hundred bytes of counters and parameters
    (bound 4 KiB). An array per particle left out of the figures, even of 1 B, adds at
    least the capacity (over 5 KiB here)."""
    from fluid_node.section import DEVICE_SCAN_CHUNKS, estimate_device_memory
    assert DEVICE_SCAN_CHUNKS == gpu.SCAN_CHUNKS
    mem = {k: v for k, v in scenes["device_memory"].items() if k != "seconds"}
    assert set(mem) == {"artificial", "sps", "mdbc_shifting_body"}
    for name, m in mem.items():
        assert m["capacity"] > 5 * 1024
        sec = {"device": "cuda", "viscosity": {"model": "artificial"}, "boxes": [],
               "shifting": None, **m["section"]}
        counted = estimate_device_memory(sec, {"total": m["capacity"], "cells": m["cells"],
                                               "bodies": m["bodies"]})
        assert 0 <= m["bytes"] - counted <= 4096, (name, m, counted)


@needs_numba_cuda
@pytest.mark.slow
def test_results_do_not_depend_on_the_block_size():
    """Blocks of 3 threads (the default is 16 under the simulator, 128 on a GPU): a kernel
    that assumed a block covers its small arrays would show here (one did: the binning's
    three counters were cleared by a one-block launch)."""
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1", COSIM_CUDA_THREADS="3")
    r = subprocess.run([sys.executable, "-m", "tests.fluid.cuda_scenes", "periodic_box",
                        "loss_and_nonfinite"], cwd=ROOT, env=env, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    box = res["periodic_box"]
    assert box["same_order"] and box["counts_equal"]
    assert max(box["gaps"].values()) <= TOL
    assert res["loss_and_nonfinite"]["lost"] == [1, 1]


@needs_numba_cuda
@pytest.mark.slow
def test_every_kernel_compiles_to_ptx_for_sm90():
    """numba-cuda's compiler (not the simulator) accepts every kernel, for each branch set
    the solver can ask for: 2-D and 3-D, each viscosity model (laminar + SPS included) and
    diffusion model, periodic axes, bodies with full or dynamic pressure, shifting."""
    pytest.importorskip("nvidia.cuda_nvcc", reason="nvidia-cuda-nvcc-cu12 (NVVM) not installed")
    code = r"""
import json
from fluid_node.sph import scheme as sc, cuda as g
sets = [(2, 0, 2, (0, 0, 0), True, True, True), (2, 1, 1, (1, 0, 1), False, False, False),
        (3, 0, 0, (0, 1, 0), True, False, False), (3, 1, 2, (1, 1, 1), False, False, True),
        (3, 2, 2, (1, 1, 0), True, True, False)]
out = []
for dim, visc, ddt, per, bodies, dyn, shift in sets:
    f = sc.Features(dim=dim, visc=visc, ddt=ddt, periodic=tuple(bool(p) for p in per),
                    parallel=False, bodies=bodies, body_dynamic=dyn, shift=shift)
    out.append(g.compile_ptx(f, per))
print(json.dumps(out))
"""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_ENABLE_CUDASIM"}
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    sizes = json.loads(r.stdout.strip().splitlines()[-1])
    assert len(sizes) == 5
    for s in sizes:
        assert set(s) >= {"interact", "cells", "reorder", "corrector", "verlet", "damping",
                          "sps_update", "interpolate", "spread", "wall_fit", "mdbc",
                          "energy_flux", "shifting", "extent", "relax"}
        assert all(v > 1000 for v in s.values())


def test_device_key_is_checked():
    with pytest.raises(CaseError, match="fluid.device must be one of 'cpu', 'cuda'"):
        FluidSolver(dam_break_2d(res=4, device="gpu"))


@needs_numba_cuda
def test_cuda_without_a_gpu_or_the_simulator_names_the_way_out():
    if gpu.simulated() or gpu.available() is None:
        pytest.skip("a GPU (or the simulator) is here")
    with pytest.raises(CaseError, match=r"fluid.device = 'cuda': no CUDA GPU.*"
                                        "NUMBA_ENABLE_CUDASIM=1"):
        FluidSolver(dam_break_2d(res=4, device="cuda"))


@needs_numba_cuda
@pytest.mark.slow
def test_the_relaxation_scene_relaxes(scenes):
    """The relaxation scene's comparison covers a zone that acts: over its 4 steps the zone
    moved the velocities by at least 1e-5 of the largest speed against the same steps
    without it (the comparison's gaps are 1e-11 of it)."""
    assert scenes["relaxation"]["relax_change"] > 1e-5, scenes["relaxation"]
