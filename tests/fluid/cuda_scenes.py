"""Run small scenes on the CPU and on the CUDA path side by side, step for step, and print
how far apart they are (JSON). Run by tests/fluid/test_cuda.py in a subprocess with
NUMBA_ENABLE_CUDASIM=1 (Numba's CUDA simulator: every kernel runs as Python threads, so the
scenes are a few hundred particles and a few steps); on a GPU it runs the same way without
the simulator (python -m tests.fluid.cuda_scenes)."""
from __future__ import annotations

import json
import math
import sys
import time

import numpy as np

from fluid_node.sph import FluidDivergence, FluidSolver
from fluid_node.sph.geometry import ghost_offsets
from fluid_node.sph.section import normalise
from tests.fluid.cases import dam_break_2d, dam_break_3d
from tests.fluid.test_periodic import box
from tests.fluid.test_wavemaker import flume


def _by_id(s):
    snap = s.snapshot(fields=("velocity", "density"))
    order = np.argsort(s.ids[:s.n])
    return {k: snap[k][order] for k in ("position", "velocity", "density")}, s.ids[:s.n].copy()


def _gap(a, b):
    """Largest difference over the field's largest magnitude, column by column (0 if both
    are zero); NaN counts as equal only where both sides have it, else the gap is inf."""
    a = np.asarray(a, float).reshape(len(np.atleast_1d(a)), -1)
    b = np.asarray(b, float).reshape(a.shape)
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    if (nan_a != nan_b).any():
        return math.inf
    gap = 0.0
    for c in range(a.shape[1]):
        keep = ~nan_a[:, c]
        x, y = a[keep, c], b[keep, c]
        if x.size:
            scale = max(float(np.abs(x).max()), float(np.abs(y).max()), 1e-300)
            gap = max(gap, float(np.abs(x - y).max()) / scale)
    return gap


def compare(sec, steps, bodies=None, body_pressure="full", move=None, probes=False,
            point_forces=False, sample=None, mdbc_bodies=()):
    """Step a CPU and a CUDA solver of the same section with the CPU's dt; returns the
    largest relative gaps over the steps, per field, and whether the cell order matched."""
    kw = dict(bodies=bodies, body_pressure=body_pressure, mdbc_bodies=mdbc_bodies) \
        if bodies else {}
    if point_forces:
        kw["point_forces"] = True
    cpu = FluidSolver(dict(sec, threads=1), **kw)
    gpu = FluidSolver(dict(sec, threads=1, device="cuda"), **kw)
    gaps = {"position": 0.0, "velocity": 0.0, "density": 0.0, "acceleration": 0.0, "dt": 0.0}
    same_order = True
    probes_read_host = False
    downloads = []          # the CUDA step's copies of the particle arrays to the host
    download = gpu._gpu.download

    def counted_download(*args, **kw):
        downloads.append(1)
        return download(*args, **kw)
    gpu._gpu.download = counted_download
    for k in range(steps):
        if move is not None:
            for s in (cpu, gpu):
                move(s, k)
        dt, dt_g = cpu.stable_dt(), gpu.stable_dt()
        gaps["dt"] = max(gaps["dt"], abs(dt - dt_g) / dt)
        gpu._sync_host()   # its ids in the device's present order
        oc, og = np.argsort(cpu.ids[:cpu.n]), np.argsort(gpu.ids[:gpu.n])
        gaps["acceleration"] = max(gaps["acceleration"],
                                   _gap(cpu.A[:cpu.n][oc, :5], gpu._gpu.forces(gpu.n)[og, :5]))
        cpu.step(dt)
        gpu.step(dt)
        # after every step but the last, while the host mirror is behind the device (so a
        # probe that read the host would copy), and where the forces sampling makes current
        # are the next step's own (no extra interaction: the simulator pays dearly for them)
        if probes and k < steps - 1:
            copies = len(downloads)
            pc, pg = cpu.sample_probes(), gpu.sample_probes()
            # the fluid node records this beside the probes (fluid/extent_max)
            pc["extent"] = cpu.fluid_positions().max(axis=0)
            pg["extent"] = gpu.fluid_extent_max()
            # every probe is computed on the device: sampling copies no particle array back
            probes_read_host |= len(downloads) > copies
            gaps.setdefault("probes", 0.0)
            for name in pc:
                gaps["probes"] = max(gaps["probes"], _gap(np.atleast_1d(pc[name]),
                                                          np.atleast_1d(pg[name])))
        a, ida = _by_id(cpu)
        b, idb = _by_id(gpu)
        same_order &= bool(len(ida) == len(idb) and (ida == idb).all())
        for f in ("position", "velocity", "density"):
            gaps[f] = max(gaps[f], _gap(a[f], b[f]))
        # the last interaction's grad C and div r; the step's closing binning reordered the
        # particles but not sh, on both paths alike: same_order makes the rows correspond
        if cpu.features.shift:
            gaps.setdefault("shift_sums", 0.0)
            gaps["shift_sums"] = max(gaps["shift_sums"], _gap(
                cpu.sh[:cpu.n][np.argsort(cpu.ids[:cpu.n])],
                gpu._gpu.sh[:gpu.n].copy_to_host()[np.argsort(gpu.ids[:gpu.n])]))
        if bodies:
            for name in bodies:
                gaps.setdefault("body_force", 0.0)
                gaps["body_force"] = max(gaps["body_force"],
                                         _gap(cpu.body_forces(name), gpu.body_forces(name)))
        if cpu.wavemaker is not None:
            gaps.setdefault("piston_force", 0.0)
            gaps["piston_force"] = max(gaps["piston_force"],
                                       _gap(cpu.wavemaker_state()["force"],
                                            gpu.wavemaker_state()["force"]))
        if sample is not None:   # sample_velocity at these points, as a Morison body does
            (vc, fc), (vg, fg) = cpu.sample_velocity(sample), gpu.sample_velocity(sample)
            gaps.setdefault("sample_velocity", 0.0)
            gaps["sample_velocity"] = max(gaps["sample_velocity"], _gap(vc, vg), _gap(fc, fg))
            gaps.setdefault("dry_points", 0.0)
            gaps["dry_points"] = max(gaps["dry_points"],
                                     abs(cpu.point_forces_dry() - gpu.point_forces_dry()))
    return {"gaps": gaps, "same_order": same_order, "n": cpu.n,
            "probes_read_host": probes_read_host,
            "counts_equal": cpu.particle_counts() == gpu.particle_counts(),
            "time": cpu.time, "compile_seconds": gpu.compile_seconds}


def _block(x0, x1, z0, z1, dp):
    xs = np.arange(x0 + dp / 2, x1, dp)
    zs = np.arange(z0 + dp / 2, z1, dp)
    X, Z = np.meshgrid(xs, zs)
    return np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1)


def scene_periodic_box():
    """2-D, periodic in x and z, laminar viscosity, Molteni diffusion, random motion; an
    energy_flux section beside the periodic x face (its bell wraps across it)."""
    sec = dict(box(2, "laminar", "molteni", n=10),
               probes={"flux": {"kind": "energy_flux", "point": [0.003]}})
    rng = np.random.default_rng(3)
    v = rng.normal(0.0, 0.1, (100, 3)) + np.array([1.0, 0.0, 0.5])
    v[:, 1] = 0.0

    def move(s, k):   # the same random start on both, through the public checkpoint
        if k == 0:
            tok = s.save_state()
            tok["S"][:, 3:6] = v[s.ids[:s.n]]
            # shifted so that the outermost particles lie 0.3 mm inside the x and z faces:
            # they cross within the first steps and are wrapped by the binning
            tok["S"][:, 0] += 0.0047
            tok["S"][:, 2] += 0.0047
            s.restore_state(tok)
    return compare(sec, 6, move=move, probes=True)


def scene_sps_box():
    """2-D periodic box, laminar viscosity with the SPS stress (its update, its lag of one
    evaluation, its reordering by the binning)."""
    sec = box(2, "laminar_sps", "fourtakas", n=10)
    rng = np.random.default_rng(5)
    v = rng.normal(0.0, 0.2, (100, 3))
    v[:, 1] = 0.0

    def move(s, k):
        if k == 0:
            tok = s.save_state()
            tok["S"][:, 3:6] = v[s.ids[:s.n]]
            s.restore_state(tok)
        elif k == 3:   # a checkpoint round trip mid-run: the SPS stress down and up again
            s.restore_state(s.save_state())
    return compare(sec, 6, move=move)


def scene_point_forces():
    """Point forces spread over the fluid (a Morison body's loads), one point dry, and the
    velocity sampled at points (what the body reads), in a DBC tank."""
    sec = dam_break_2d(res=6)
    pts = np.array([[0.1, 0.0, 0.2], [0.15, 0.0, 0.3], [0.2, 0.0, 0.45], [1.0, 0.0, 0.5]])

    def move(s, k):
        f = np.array([[2.0, 0.0, -1.0], [-1.0, 0.0, 3.0], [0.5, 0.0, 0.5], [1.0, 0.0, 1.0]])
        s.set_point_forces(pts, f * (1 + k))
    return compare(sec, 5, move=move, point_forces=True, sample=pts)


def scene_dam_break_2d():
    """DBC tank, artificial viscosity, Fourtakas diffusion, symplectic; every probe kind."""
    sec = dam_break_2d(res=6, probes={"p": {"kind": "pressure", "point": [0.1, 0.05]},
                                      "u": {"kind": "velocity", "point": [0.15, 0.1]},
                                      "eta": {"kind": "elevation", "point": [0.1]},
                                      "wall": {"kind": "wall_pressure", "point": [0.0, 0.05]},
                                      "flux": {"kind": "energy_flux", "point": [0.2]}})
    return compare(sec, 6, probes=True)


def scene_flume_verlet():
    """Piston wavemaker (moving boundary particles), damping zone, Verlet with its
    corrective step, laminar viscosity, no diffusion."""
    sec = flume(dp=0.03, length=0.6, wavemaker={"ramp_periods": 0.01},
                damping=[{"start": 0.4, "end": 0.6}], integrator="verlet", verlet_steps=3,
                viscosity={"model": "laminar"}, density_diffusion={"model": "none"})

    def move(s, k):   # a checkpoint round trip mid-run: Verlet's t^{n-1} down and up again
        if k == 4:
            s.restore_state(s.save_state())
    return compare(sec, 7, move=move)


def scene_body_dynamic():
    """A body envelope moved from outside, its forces from the dynamic pressure."""
    dp = 0.02
    sec = {"dimensions": 2, "dp": dp,
           "boxes": [{"kind": "tank", "min": [0, 0], "max": [0.4, 0.4], "open": ["z+"]}],
           "fills": [{"min": [0, 0], "max": [0.4, 0.25]}]}
    body = _block(0.16, 0.24, 0.06, 0.14, dp)

    def move(s, k):
        vel = np.tile([0.2, 0.0, 0.05 * (k % 2)], (len(body), 1))
        s.set_body_motion("b", body + vel * s.time, vel)
    return compare(sec, 5, bodies={"b": body}, body_pressure="dynamic", move=move)


def scene_dam_break_3d():
    """3-D, periodic in y, DBC walls, Verlet, a wall_pressure probe (one wall layer, a short tank and one force
    evaluation per step: the simulator's time goes with the pairs evaluated)."""
    a, w, length = 0.25, 4.6, 3.0
    sec = dam_break_3d(a=a, res=2, width=w, length=length, integrator="verlet", boxes=[
        dict(min=[0.0, 0.0, 0.0], max=[length * a, w * a, 2.5 * a], layers=1,
             open=["y-", "y+", "z+"])],
        probes={"wall": {"kind": "wall_pressure", "point": [0.0, 0.5 * w * a, 0.06]},
                "p": {"kind": "pressure", "point": [0.05, 0.5 * w * a, 0.05]}})
    return compare(sec, 2, probes=True)


def scene_loss_and_nonfinite():
    """A particle moved out of the domain is dropped and counted on both; a non-finite one
    stops both with reason 'nonfinite'."""
    out = {}
    sec = dam_break_2d(res=4)
    solvers = [FluidSolver(dict(sec, threads=1)), FluidSolver(dict(sec, threads=1,
                                                                   device="cuda"))]
    for s in solvers:
        s.stable_dt()
        tok = s.save_state()
        fluid = np.nonzero(tok["kind"] == 0)[0]
        tok["S"][fluid[:1], 2] = s.dmax[2] + 1.0
        s.restore_state(tok)
        s.step(s.stable_dt())
    out["lost"] = [s.particle_counts()["lost"] for s in solvers]
    reasons = []
    for s in solvers:
        tok = s.save_state()
        tok["S"][0, 0] = np.nan
        s.restore_state(tok)
        try:
            s.step(1e-5)
            reasons.append(None)
        except FluidDivergence as e:
            reasons.append(e.reason)
    out["reasons"] = reasons
    return out


def _without(sec, off, steps, field):
    """Step the section and its variant `off` (a feature turned off) side by side on the CPU
    with the first one's dt; the largest difference of `field` by particle id, and the
    variant's largest magnitude of it."""
    on, off = FluidSolver(dict(sec, threads=1)), FluidSolver(dict(off, threads=1))
    for _ in range(steps):
        dt = on.stable_dt()
        off.stable_dt()
        on.step(dt)
        off.step(dt)
    a, b = _by_id(on)[0][field], _by_id(off)[0][field]
    return float(np.abs(a - b).max()), float(np.abs(b).max())


def scene_shifting():
    """Particle shifting (with its free-surface treatment) on a collapsing column; and how
    far shifting moved the particles on the CPU (the same steps without it), in dp, so that
    the comparison is seen to cover a shift that happened."""
    sec = dam_break_2d(res=6, shifting={})
    out = compare(sec, 5)
    out["shift_dp"] = _without(sec, dict(sec, shifting=None), 5, "position")[0] / sec["dp"]
    return out


def scene_relaxation():
    """The periodic wave cell with its relaxation zone (the stream-function wave evaluated on
    the device); and how far the zone moved the velocities on the CPU against the same
    steps without it, over the largest speed, so the comparison is seen to cover it."""
    from tests.fluid.test_wave_cell import WAVE, section
    sec = section(n=30, relax_length=0.75 * WAVE.wavelength, relax_x=0.0)
    out = compare(sec, 4)
    change, speed = _without(sec, dict(sec, wave_cell=dict(sec["wave_cell"], relax_length=0.0)),
                             4, "velocity")
    out["relax_change"] = change / speed
    return out


def scene_mdbc():
    """mDBC: free-slip tank walls and a moving mDBC body inside a collapsing column, its
    ghosts set with its motion (as the fluid node does for an envelope); then no-slip walls
    and a wall_pressure probe; then the walls' own velocity kept (slip "wall")."""
    dp = 0.02
    sec = dict(dimensions=2, dp=dp, boundary="mdbc", mdbc_slip="free_slip",
               boxes=[dict(min=[0.0, 0.0], max=[0.4, 0.3], layers=3, open=["z+"])],
               fills=[dict(min=[0.0, 0.0], max=[0.16, 0.2])])
    x0, z0 = 0.06, 0.06                                       # a 3 x 2 particle block
    X, Z = np.meshgrid(x0 + dp * (np.arange(3) + 0.5), z0 + dp * (np.arange(2) + 0.5),
                       indexing="ij")
    body = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1)
    ghosts = ghost_offsets(normalise({**sec, "boxes": [dict(
        kind="block", min=[x0, z0], max=[x0 + 3 * dp, z0 + 2 * dp], layers=3)]}), body)
    vel = np.tile([0.2, 0.0, 0.0], (len(body), 1))

    def move(s, k):
        s.set_body_motion("b", body + vel * 1e-3 * k, vel, ghosts)
    out = {"free_slip": compare(sec, 4, bodies={"b": body}, move=move, mdbc_bodies=["b"])}
    sec = dict(sec, mdbc_slip="no_slip",
               probes={"wall": {"kind": "wall_pressure", "point": [0.0, 0.05]}})
    out["no_slip"] = compare(sec, 3, probes=True)
    out["wall"] = compare(dict(sec, mdbc_slip="wall"), 2)
    return out


def scene_device_memory():
    """Device bytes held by the CUDA step of two scenes (artificial viscosity, and laminar +
    SPS, whose stresses live on the device too), with their particle capacity and cells."""
    out = {}
    a, res = 0.25, 48
    dp = a / res
    X, Z = np.meshgrid(0.6 + dp * (np.arange(10) + 0.5), 0.02 + dp * (np.arange(10) + 0.5))
    body = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1)    # 100 particles
    for name, extra, bodies in (
            ("artificial", {}, None), ("sps", dict(viscosity=dict(model="laminar_sps")), None),
            ("mdbc_shifting_body", dict(boundary="mdbc", shifting={}), {"b": body})):
        sec = dam_break_2d(a=a, res=res, threads=1, device="cuda", **extra)
        s = FluidSolver(sec, bodies=bodies) if bodies else FluidSolver(sec)
        out[name] = {"bytes": s.device_memory_bytes(), "capacity": len(s.S),
                     "cells": int(s._ng.prod()), "host_bytes": s.memory_bytes(),
                     "bodies": 0 if bodies is None else len(body), "section": extra}
    return out


SCENES = {"periodic_box": scene_periodic_box, "sps_box": scene_sps_box,
          "point_forces": scene_point_forces, "dam_break_2d": scene_dam_break_2d,
          "flume_verlet": scene_flume_verlet, "body_dynamic": scene_body_dynamic,
          "dam_break_3d": scene_dam_break_3d, "loss_and_nonfinite": scene_loss_and_nonfinite,
          "shifting": scene_shifting, "relaxation": scene_relaxation, "mdbc": scene_mdbc, "device_memory": scene_device_memory}


def main(names):
    out = {}
    for name in names or SCENES:
        t0 = time.perf_counter()
        out[name] = SCENES[name]()
        out[name]["seconds"] = time.perf_counter() - t0
        print(name, json.dumps(out[name]), file=sys.stderr, flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1:])
