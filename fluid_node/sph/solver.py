"""FluidSolver: the solver API the fluid node drives (set up from the [fluid] section, stable
time step, one symplectic step, probes, diagnostics) and FluidDivergence.

Owns the particle arrays and the step sequence; the physics lives in physics.py, the
specialised kernels in scheme.py, particle generation in geometry.py.
"""
from __future__ import annotations

import math
import time as _time

import numba as nb
import numpy as np

from . import physics, scheme as sc, wave_cell
from .geometry import boundary_density, build, ghost_offsets, to3
from protocol.schema import CaseError

from .section import normalise

# fluid particles closer than this many dp to a body particle are not created
BODY_CLEARANCE = 0.99
# the piston wavemaker is a body of this name (not listed by body_names())
WAVEMAKER_BODY = "wavemaker"
# the particle kinds of a snapshot (results.h5 /particles/kind, docs/results.md)
SNAPSHOT_KINDS = {"fluid": 0, "wall": 1, "moving": 2, "body": 3}


class FluidDivergence(RuntimeError):
    """The fluid solution has gone bad; the message says what (and `reason` in one word:
    'nonfinite', 'density', 'speed', 'lost', 'dt'). Raised before the bad state is sampled."""

    def __init__(self, reason: str, message: str, time: float, step: int):
        super().__init__(f"fluid diverged at t = {time:.6g} s, step {step}: {message}")
        self.reason, self.time, self.step = reason, time, step


class FluidSolver:
    """Weakly compressible SPH (DualSPHysics-style) on one section of the case.

    solver = FluidSolver(section)      # raw or validated [fluid] table
    while solver.time < t_end:
        solver.step(solver.stable_dt())
        if solver.probes_due(): write(solver.sample_probes())
    """

    def __init__(self, section: dict, origin: str = "fluid section",
                 bodies: dict[str, np.ndarray] | None = None, body_pressure: str = "full",
                 point_forces: bool = False, mdbc_bodies=()):
        """`bodies`: {name: rest positions [n, 3]} (internal coordinates, y = 0 in 2-D) of
        groups of moving boundary particles (body envelopes). Fluid particles closer than
        BODY_CLEARANCE x dp to one are not created. Their motion is set with
        set_body_motion(); the fluid force on them is body_forces() after each step.
        `body_pressure`: "full", or "dynamic" (body forces from the pressure less the
        still-water hydrostatic pressure below the tallest fill's surface: dummy envelopes of
        thin blades, whose thickness would otherwise load them with still-water forces).
        `point_forces`: the scene applies forces at points with set_point_forces() (bodies
        that are not resolved by particles, fluid_node.morison); compiled only then.
        `mdbc_bodies`: names of bodies whose particles are modified DBC: their ghost offsets
        come with set_body_motion(); the others stay DBC."""
        s = self.section = normalise(section, origin)
        self.dim = d = s["dimensions"]
        self.dp = dp = s["dp"]
        self.h = h = s["coefh"] * math.sqrt(d) * dp
        self.rho0 = rho0 = s["rho0"]
        self.gravity = to3(s["gravity"], d)
        self._g_mag = g_mag = float(np.linalg.norm(self.gravity))
        self.cfl = s["cfl"]
        self.integrator = s["integrator"]
        self._verlet = self.integrator == "verlet"
        self._verlet_steps = s["verlet_steps"]
        # steps to the next Verlet corrective step; 0 = the next one is (no t^{n-1} yet)
        self._verlet_left = 0
        self.wave = None
        cell = None
        if s["wave_cell"] is not None:
            from .wave_cell import layout, solve_wave
            self.wave = solve_wave(s, origin)
            cell = (self.wave, layout(s, self.wave, origin))
        h_swl = s["h_swl"]
        if h_swl == 0.0 and cell is not None:
            h_swl = s["wave_cell"]["depth"]
        elif h_swl == 0.0:
            tops = [f["max"][-1] for f in s["fills"]]
            bots = [f["min"][-1] for f in s["fills"]]
            h_swl = max(tops) - min(bots)
        self.h_swl = h_swl
        self.cs = s["coefsound"] * math.sqrt((g_mag if g_mag > 0 else 9.81) * h_swl)
        self.b_tait = self.cs ** 2 * rho0 / 7.0
        self.mass = rho0 * dp ** d

        visc = s["viscosity"]
        ddt = s["density_diffusion"]
        threads = s["threads"] or nb.config.NUMBA_NUM_THREADS
        self.threads = min(threads, nb.config.NUMBA_NUM_THREADS)
        dom = s["domain"]
        periodic = [False, False, False]
        for k in dom["periodic_index"]:
            periodic[k if d == 3 else (0, 2)[k]] = True
        if s["wavemaker"] is not None and WAVEMAKER_BODY in (bodies or {}):
            raise CaseError(f"{origin}: body name {WAVEMAKER_BODY!r} is taken by the wavemaker")
        self.features = sc.Features(
            dim=d,
            visc={"artificial": 0, "laminar": 1, "laminar_sps": 2}[visc["model"]],
            ddt={"none": 0, "molteni": 1, "fourtakas": 2}[ddt["model"]],
            periodic=tuple(periodic), parallel=self.threads > 1,
            bodies=bool(bodies) or s["wavemaker"] is not None,
            body_dynamic=bool(bodies) and body_pressure == "dynamic",
            shift=s["shifting"] is not None)
        if body_pressure not in ("full", "dynamic"):
            raise CaseError(f"{origin}: body pressure must be 'full' or 'dynamic', got "
                            f"{body_pressure!r}")

        # ---- particles
        geo = build(s, rho0, self.b_tait, g_mag, cell)
        self.notes = list(geo.notes)
        if cell is not None:
            self.notes.append(f"wave cell: {self.wave.summary()}; {cell[1]['nx']} particles "
                              f"along x at {cell[1]['dx']:.6g} m")
        pos = geo.pos
        self.wavemaker = None
        bodies = dict(bodies or {})
        if s["wavemaker"] is not None:
            piston, reach = self._make_wavemaker(s, origin)
            bodies[WAVEMAKER_BODY] = piston
        if cell is not None:
            dmin, dmax = cell[1]["dmin"].copy(), cell[1]["dmax"].copy()
        elif dom["min"] and dom["max"]:
            dmin, dmax = to3(dom["min"], d), to3(dom["max"], d)
        else:
            ext = pos if self.wavemaker is None else np.concatenate([pos, reach])
            lo, hi = ext.min(axis=0), ext.max(axis=0)
            grow = dom["margin"] * (hi - lo) + 2 * h
            dmin = to3(dom["min"], d) if dom["min"] else lo - grow
            dmax = to3(dom["max"], d) if dom["max"] else hi + grow
        if d == 2:
            dmin[1], dmax[1] = -0.5 * dp, 0.5 * dp
        self.dmin, self.dmax = dmin, dmax
        inside = np.all((pos >= dmin) & (pos <= dmax), axis=1)
        if not inside.all():
            self.notes.append(f"{int((~inside).sum())} generated particles outside the domain "
                              "were not created")
        pos, vel, rho, kind = pos[inside], geo.vel[inside], geo.rho[inside], geo.kind[inside]
        if self.wavemaker is not None:
            pos, vel, rho, kind = self._clear_behind_piston(pos, vel, rho, kind, reach, origin)
        pos, vel, rho, kind = self._add_bodies(bodies, pos, vel, rho, kind, origin)

        # ---- grid: cells of at least 2h/REACH (exactly L/n on periodic axes)
        cmin = 2 * h / sc.REACH
        ng = np.ones(3, np.int64)
        csize = np.empty(3)
        length = dmax - dmin
        for k in range(3):
            if d == 2 and k == 1:
                ng[k], csize[k] = 1, length[k]
                continue
            if periodic[k]:
                ng[k] = int(length[k] // cmin)
                if ng[k] < 2 * sc.REACH + 1:
                    lmin = (2 * sc.REACH + 1) * cmin
                    key = ("fluid.domain.periodic: axis " + "xyz"[k] if cell is None else
                           ("fluid.wave_cell.wavelengths", "fluid.wave_cell.width")[k])
                    raise CaseError(f"{origin}: {key}: the periodic length {length[k]:g} m "
                                    f"must be at least {lmin:g} m ({2 * sc.REACH + 1} cells "
                                    f"of 2h / {sc.REACH} = {cmin:g} m at this dp)")
                csize[k] = length[k] / ng[k]
            else:
                ng[k] = max(1, int(math.ceil(length[k] / cmin)))
                csize[k] = cmin
        self._ng, self._lg, self._icell, self._csize = ng, length.copy(), 1.0 / csize, csize
        ncells = int(ng.prod())
        if ncells > 2 ** 31:
            raise CaseError(f"{origin}: fluid.domain: {ncells} cells, the domain is too large "
                            f"for dp = {dp}")

        # ---- arrays (capacity = initial count: particles are only ever removed)
        n = len(pos)
        self.n = n
        self.n_initial_fluid = int((kind == sc.FLUID).sum())
        self.n_boundary = n - self.n_initial_fluid
        if self.n_initial_fluid == 0:
            raise CaseError(f"{origin}: fluid.{'fills' if cell is None else 'wave_cell'}: no "
                            f"fluid particles were generated (check "
                            "the fills, the boxes and dp)")
        self.S = np.zeros((n, 8))
        self.S[:, 0:3], self.S[:, 3:6], self.S[:, 6] = pos, vel, rho
        self.S0 = np.zeros((n, 7))
        self.A = np.zeros((n, 5))
        self.kind = kind.astype(np.int8)
        self.ids = np.arange(n, dtype=np.int64)
        unknown = sorted(set(mdbc_bodies) - set(self.body_names()))
        if unknown:
            raise CaseError(f"{origin}: mdbc bodies {unknown} are not bodies of this scene "
                            f"({self.body_names()})")
        self._setup_mdbc(s, cell, pos, frozenset(mdbc_bodies))
        self._setup_shifting(s)
        self.sh = np.zeros((n if self.features.shift else 1, 4))
        sps = self.features.visc == sc.VISC_LAMINAR_SPS
        self.tau = np.zeros((n if sps else 1, 6))
        self.gv = np.zeros((n if sps else 1, 6))
        self._cell = np.empty(n, np.int64)
        self._perm = np.empty(n, np.int64)
        self._cellid = np.empty(n, np.int64)
        self._scratch = np.empty((n, 9))
        # the pair loop's structure-of-arrays copy of S lives in the same buffer (the
        # binning uses it only while it sorts)
        self._soa = self._scratch.reshape(9, n)
        self._iscratch = np.empty(n, np.int64)
        self._counts = np.empty(ncells + 1, np.int64)
        self._cstart = np.empty(ncells + 2, np.int64)
        # the pair loop's colouring: [axis, count, cuts...] and each slab's estimated work
        self._slabs = np.zeros(sc.N_SLABS + 3, np.int64)
        self._slab_work = np.zeros(sc.N_SLABS)
        self._per = np.array(periodic, np.int64)

        par = np.zeros(sc.N_PAR)
        walpha = 7.0 / (4 * math.pi * h * h) if d == 2 else 21.0 / (16 * math.pi * h ** 3)
        par[sc.P_H], par[sc.P_INV_H], par[sc.P_FOUR_H2] = h, 1.0 / h, 4 * h * h
        par[sc.P_CGRAD] = -5.0 * walpha / (h * h)
        par[sc.P_WALPHA] = walpha
        par[sc.P_ETA2] = 0.01 * h * h
        par[sc.P_MASS], par[sc.P_RHO0], par[sc.P_B] = self.mass, rho0, self.b_tait
        par[sc.P_ALPHA_H_CS] = visc["alpha"] * h * self.cs
        par[sc.P_FOUR_NU] = 4.0 * visc["nu"]
        par[sc.P_KH_CS] = 2.0 * ddt["delta"] * h * self.cs
        par[sc.P_HYD] = rho0 / self.cs ** 2
        par[sc.P_BFAC] = visc["boundary_factor"]
        par[sc.P_SMAG] = (visc["smagorinsky"] * dp) ** 2
        par[sc.P_BLIN] = (2.0 / 3.0) * visc["blin"] * dp * dp
        par[sc.P_GX], par[sc.P_GY], par[sc.P_GZ] = self.gravity
        # still-water surface for body_pressure = "dynamic": the tallest fill's top
        z_surface = s["wave_cell"]["depth"] if cell is not None else max(
            f["surface"] if f["surface"] is not None else f["max"][-1] for f in s["fills"])
        par[sc.P_HCONST] = rho0 * self.gravity[2] * z_surface
        self._z_surface = z_surface
        self._par = par
        self._nu = visc["nu"] if self.features.visc != sc.VISC_ARTIFICIAL else 0.0

        lim = s["limits"]
        self._rho_lo, self._rho_hi = lim["rho_min"] * rho0, lim["rho_max"] * rho0
        self._max_lost = lim["max_lost_fraction"]
        self._dt_min_ratio = lim["dt_min_ratio"]
        self._v_max = lim["mach_max"] * self.cs

        # ---- state
        self.time = 0.0
        self.steps = 0
        self.lost_fluid = 0
        self.lost_boundary = 0
        self._dt_first = None
        self._forces_valid = False
        self._binned = False    # cell list current for the present positions
        self._pending_dt = None  # a step begun and not finished (begin_step/finish_step)
        self._diverged = None  # the FluidDivergence raised, if any: later calls re-raise it
        self._last = {"rho_min": float(rho[kind == 0].min()), "rho_max": float(rho[kind == 0].max()),
                      "v_max": float(np.sqrt((vel ** 2).sum(axis=1)).max())}
        self._setup_probes(s)
        self._setup_damping(s)
        self._setup_relaxation(s, cell, origin)
        # (points, forces) once point forces are used; an empty set until the first one
        self._point_forces = (np.zeros((0, 3)), np.zeros((0, 3))) if point_forces else None
        self._point_dry = 0

        t0 = _time.perf_counter()
        self.k = sc.kernels_for(self.features)
        self._gpu = self._setup_cuda(s, origin) if s["device"] == "cuda" else None
        self._host_stale = False   # the host arrays behind the device's (CUDA path)
        self._warm_up()
        if self._gpu is not None:
            self._gpu.upload(self.S, self.S0, self.kind, self.ids, self.n)
        self.compile_seconds = _time.perf_counter() - t0

    # ------------------------------------------------------------------ CUDA path
    def _setup_cuda(self, s, origin):
        """The device twin of this solver's step (fluid_node.sph.cuda), or a CaseError naming
        fluid.device and what stands in the way."""
        from . import cuda as gpu
        why = gpu.available()
        if why is not None:
            raise CaseError(f"{origin}: fluid.device = 'cuda': {why}")
        return gpu.CudaStep(self.features, len(self.S), int(self._ng.prod()), self._par,
                            self.dmin, self.dmax, self._icell, self._ng, self._lg, self._per,
                            len(self._body_pos), self._damping,
                            ghosts=self._gnor if self.mdbc else None, slip=self._slip,
                            wave=self._wave_series if self._relax is not None else None)

    def _sync_host(self):
        """Bring the host arrays up to the device's state (CUDA path; a no-op on the CPU)."""
        if self._gpu is not None and self._host_stale:
            self._gpu.download(self.S, self.S0, self.kind, self.ids, self._cstart, self.n,
                               self.tau)
            self._host_stale = False

    def _place_bodies(self) -> int:
        """Body particles to self._body_pos / _body_vel; returns how many were found."""
        if self._gpu is not None:
            self._host_stale = True
            return self._gpu.set_body_motion(self.n, self._body_id0, self._body_pos,
                                             self._body_vel)
        return sc.set_body_motion(self.S, self.kind, self.ids, self.n, self._body_id0,
                                  self._body_pos, self._body_vel)

    def _sum_body_forces(self):
        if self._gpu is not None:
            self._gpu.body_forces(self.n, self._body_id0, self._body_force)
        else:
            sc.body_forces(self.A, self.kind, self.ids, self.n, self._body_id0, self.mass,
                           self._body_force)

    # ------------------------------------------------------------------ bodies
    def _add_bodies(self, bodies, pos, vel, rho, kind, origin):
        """Append each body's particles (kind BODY, at rest, density rho0) after the fluid and
        walls, so their ids are one contiguous range; remove the fluid they displace."""
        self._body_slices = {}
        self._body_id0 = len(pos)
        if not bodies:
            self._body_pos = self._body_vel = self._body_force = np.zeros((0, 3))
            return pos, vel, rho, kind
        arrays = []
        for name, p in bodies.items():
            p = np.ascontiguousarray(p, dtype=float)
            if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.isfinite(p).all():
                raise CaseError(f"{origin}: body {name!r}: particle positions must be a "
                                f"non-empty finite [n, 3] array, got shape {p.shape}")
            if self.dim == 2 and np.abs(p[:, 1]).max() > 1e-12:
                raise CaseError(f"{origin}: body {name!r}: a 2-D scene's body particles must "
                                "lie in the x-z plane (y = 0)")
            out = ~np.all((p >= self.dmin) & (p <= self.dmax), axis=1)
            if out.any():
                raise CaseError(f"{origin}: body {name!r}: {int(out.sum())} particles lie "
                                f"outside the fluid domain {self.dmin.tolist()} .. "
                                f"{self.dmax.tolist()}")
            start = sum(len(a) for a in arrays)
            self._body_slices[name] = slice(start, start + len(p))
            arrays.append(p)
        bpos = np.concatenate(arrays)
        from scipy.spatial import cKDTree
        d, _ = cKDTree(bpos).query(pos, distance_upper_bound=BODY_CLEARANCE * self.dp)
        displaced = np.isfinite(d) & (kind == sc.FLUID)
        if displaced.any():
            self.notes.append(f"{int(displaced.sum())} fluid particles inside body envelopes "
                              "were not created")
        keep = ~displaced
        pos, vel, rho, kind = pos[keep], vel[keep], rho[keep], kind[keep]
        self._body_id0 = len(pos)
        nb_ = len(bpos)
        self._body_pos = bpos.copy()
        self._body_vel = np.zeros((nb_, 3))
        self._body_force = np.zeros((nb_, 3))
        if self.wave is not None:   # in a wave cell: the theory's pressure where they stand
            from .wave_cell import theory_density
            brho = theory_density(self.wave, bpos, self.rho0, self.b_tait)
        else:
            brho = boundary_density(self.section, bpos, self.rho0, self.b_tait, self._g_mag)
        return (np.concatenate([pos, bpos]), np.concatenate([vel, np.zeros((nb_, 3))]),
                np.concatenate([rho, brho]),
                np.concatenate([kind, np.full(nb_, sc.BODY, np.int8)]))

    def body_names(self) -> list[str]:
        """The bodies given to the constructor (the wavemaker's piston is not one of them)."""
        return [n for n in self._body_slices if not (self.wavemaker is not None
                                                     and n == WAVEMAKER_BODY)]

    def set_body_motion(self, name: str, positions: np.ndarray, velocities: np.ndarray,
                        ghosts: np.ndarray | None = None) -> None:
        """Place body `name`'s particles (internal coordinates [n, 3], same order as given to
        the constructor) with velocities [n, 3] (m/s, used by the boundary condition). During
        a step they move on with these velocities. `ghosts` [n, 3]: with mdbc walls
        (`mdbc_bodies`), each particle's offset to its ghost node (Envelope.ghost_offsets;
        zero rows stay DBC), held until the next call; ignored for other bodies."""
        self._check_alive()
        sl = self._body_slices[name]
        n = sl.stop - sl.start
        if ghosts is not None and name in self.mdbc_bodies:
            ghosts = np.asarray(ghosts, float)
            if ghosts.shape != (n, 3) or not np.isfinite(ghosts).all():
                raise ValueError(f"body {name!r}: ghosts must be a finite [{n}, 3] array, got "
                                 f"shape {ghosts.shape}")
        else:
            ghosts = None
        positions = np.asarray(positions, float)
        velocities = np.asarray(velocities, float)
        if positions.shape != (n, 3) or velocities.shape != (n, 3):
            raise ValueError(f"body {name!r}: positions and velocities must be [{n}, 3], got "
                             f"{positions.shape} and {velocities.shape}")
        if not (np.isfinite(positions).all() and np.isfinite(velocities).all()):
            self._fail("nonfinite", f"body {name!r}: non-finite positions or velocities set")
        out = ~np.all((positions >= self.dmin) & (positions <= self.dmax), axis=1)
        if out.any():
            self._fail("lost", f"body {name!r}: {int(out.sum())} envelope particles were "
                               f"moved outside the fluid domain")
        self._body_pos[sl] = positions
        self._body_vel[sl] = velocities
        if ghosts is not None:
            self._gnor[self._body_id0 + sl.start:self._body_id0 + sl.stop] = ghosts
            if self._gpu is not None:
                self._gpu.set_ghosts(self._body_id0 + sl.start, ghosts)
        found = self._place_bodies()
        if found != len(self._body_pos):
            self._fail("lost", f"{len(self._body_pos) - found} body particles left the domain")
        self._forces_valid = False
        self._binned = False

    def evaluate_body_forces(self) -> None:
        """Fluid forces on the bodies at the present state (for the loads at the start time);
        body_forces() then returns them until the next step."""
        self._ensure_forces()
        self._sum_body_forces()

    def body_forces(self, name: str) -> np.ndarray:
        """Fluid force on each particle of body `name` [n, 3] (N in 3-D, N per metre of depth
        in 2-D; internal coordinates) from the last step's second (mid-step) evaluation."""
        return self._body_force[self._body_slices[name]].copy()

    def body_positions(self, name: str) -> np.ndarray:
        return self._body_pos[self._body_slices[name]].copy()

    # ------------------------------------------------------------------ point forces
    def set_point_forces(self, points: np.ndarray, forces: np.ndarray) -> None:
        """Forces on the fluid [m, 3] (N in 3-D, N per metre of depth in 2-D) at points
        [m, 3] (internal coordinates, y = 0 in 2-D), each spread over the fluid within the
        kernel's reach (Shepard weights); held for the following steps until set again. The
        fluid's momentum then changes by exactly sum(forces) per second, less the forces of
        points with no fluid in reach (point_forces_dry())."""
        self._check_alive()
        if self._point_forces is None:
            raise RuntimeError("set_point_forces() needs FluidSolver(..., point_forces=True)")
        pts = np.ascontiguousarray(points, dtype=float)
        f = np.ascontiguousarray(forces, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or f.shape != pts.shape:
            raise ValueError(f"points and forces must be [m, 3] of one shape, got {pts.shape} "
                             f"and {f.shape}")
        if not (np.isfinite(pts).all() and np.isfinite(f).all()):
            self._fail("nonfinite", "non-finite point forces set")
        self._point_forces = (pts, f)
        self._forces_valid = False

    def point_forces_dry(self) -> int:
        """How many of the points set had no fluid in reach at the last force evaluation."""
        return int(self._point_dry)

    def sample_velocity(self, points: np.ndarray):
        """Fluid velocity at points [m, 3] (Shepard kernel average, m/s, [m, 3]) and the fluid
        volume fraction there (sum W V, [m]: about 1 inside the fluid, 0 where dry, where
        the velocity is NaN). Needs only the cell list, not the forces."""
        self._check_alive()
        if not self._binned:
            self._bin(with_s0=False)
            self._binned = True
        res = self._interpolate(np.ascontiguousarray(points, dtype=float))
        return res[:, 2:5].copy(), res[:, 0].copy()

    def _wall_pressure(self, pts: np.ndarray) -> np.ndarray:
        if self._gpu is not None:
            return self._gpu.wall_pressure(pts)
        out = np.empty(len(pts))
        sc.wall_pressure(pts, self.S, self.kind, self._cstart, self._ng, self._lg, self.dmin,
                         self.dmax, self._icell, self._per, self._par, self.dim == 2, out)
        return out

    def _interpolate(self, pts: np.ndarray) -> np.ndarray:
        """[m, 5] (fluid fraction, P, vx, vy, vz) at points [m, 3]; the cell list must be
        current."""
        if self._gpu is not None:
            return self._gpu.interpolate(pts)
        res = np.empty((len(pts), 5))
        sc.interpolate(pts, self.S, self.kind, self._cstart, self._ng, self._lg, self.dmin,
                       self.dmax, self._icell, self._per, self._par, res)
        return res

    # ------------------------------------------------------------------ walls and shifting
    def _setup_mdbc(self, s, cell, pos, mdbc_bodies):
        """Ghost offsets of the mdbc walls (geometry.ghost_offsets), by particle id: ids
        keep a particle's identity through the re-sorts, so the offsets are never moved.
        The piston's ghosts mirror it through its wet face (it only translates)."""
        kind = self.kind
        gnor = np.zeros((len(pos), 3))
        walls = kind == sc.BOUND
        gnor[walls] = ghost_offsets(s, pos[walls], cell)
        if self.wavemaker is not None and s["boundary"] == "mdbc":
            sl = self._body_slices[WAVEMAKER_BODY]
            rows = np.arange(self._body_id0 + sl.start, self._body_id0 + sl.stop)
            gnor[rows, 0] = 2.0 * (self._wm_face - pos[rows, 0])
        # body envelopes choose for themselves; their ghosts come with their motion
        self.mdbc_bodies = mdbc_bodies
        self.mdbc = bool(np.any(gnor != 0.0)) or bool(mdbc_bodies)
        # a scene without mdbc walls keeps no offsets and compiles no update (loaded from
        # Numba's cache after the first)
        self._gnor = gnor if self.mdbc else np.zeros((1, 3))
        self._mdbc_update = sc.mdbc_kernel(self.features.parallel) if self.mdbc else None
        self._slip = {"wall": sc.SLIP_WALL, "no_slip": sc.SLIP_NO_SLIP,
                      "free_slip": sc.SLIP_FREE}[s["mdbc_slip"]]

    def _setup_shifting(self, s):
        """(A h, surface threshold, dimension, cap 0.1 dp) for apply_shifting, or None."""
        sh = s["shifting"]
        self._shift = None if sh is None else (sh["coefficient"] * self.h,
                                               sh["surface_threshold"], float(self.dim),
                                               0.1 * self.dp)

    def _shift_particles(self, dt):
        """Particle shifting after the step's update, on the CPU or the GPU."""
        coef_h, tfs, dim, max_step = self._shift
        if self._gpu is not None:
            self._gpu.shifting(self.n, coef_h * dt, tfs, dim, max_step)
        else:
            sc.apply_shifting(self.S, self.kind, self.sh, self.n, coef_h * dt, tfs, dim,
                              max_step)

    def _update_walls(self):
        """mdbc walls' densities (and slip velocities) from their ghost nodes; before every
        pair interaction, on the binned particles."""
        if self._mdbc_update is None:
            return
        self._mdbc_update(self.n, self.threads, self.S, self.kind, self.ids, self._gnor,
                    self._cstart, self._ng, self._lg, self.dmin, self.dmax, self._icell,
                    self._per, self._par, self.dim == 2, self._slip)

    # ------------------------------------------------------------------ wavemaker
    def _make_wavemaker(self, s, origin):
        """Piston particles at rest (internal coordinates) and the corners of the volume it
        sweeps (for the automatic domain). Sets self.wavemaker (fluid_node.waves)."""
        from fluid_node.waves import PistonWavemaker
        wm, d, dp = s["wavemaker"], self.dim, self.dp
        bed = min(f["min"][-1] for f in s["fills"])
        # the water's top as generated (fills are snapped to whole dp) unless a surface is given
        top = max(f["surface"] if f["surface"] is not None
                  else f["min"][-1] + max(1, round((f["max"][-1] - f["min"][-1]) / dp)) * dp
                  for f in s["fills"])
        depth = wm["depth"] or (top - bed)
        try:
            self.wavemaker = PistonWavemaker(wm["height"], wm["period"], depth,
                                             order=wm["order"], ramp_periods=wm["ramp_periods"])
        except ValueError as e:
            raise CaseError(f"{origin}: fluid.wavemaker: {e}") from None
        for w in self.wavemaker.warnings:
            self.notes.append(f"wavemaker: {w}")
        freeboard = wm["freeboard"] or 2.0 * wm["height"]
        nz = max(1, int(round((depth + freeboard) / dp)))
        zs = bed + (np.arange(nz) + 0.5) * dp
        xs = wm["x"] - (np.arange(wm["layers"]) + 0.5) * dp
        if d == 3:
            dom = s["domain"]
            if 1 in dom["periodic_index"]:
                y0, y1 = dom["min"][1], dom["max"][1]
            else:
                y0 = min(f["min"][1] for f in s["fills"])
                y1 = max(f["max"][1] for f in s["fills"])
            ys = y0 + (np.arange(max(1, int(round((y1 - y0) / dp)))) + 0.5) * dp
        else:
            ys = np.zeros(1)
        X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
        piston = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
        self._wm_rest = piston.copy()
        self._wm_face = wm["x"]
        # the sweep: the largest excursions either way (bounded by S0/2 + |A2|)
        amp = 0.5 * self.wavemaker.stroke + abs(self.wavemaker.a2)
        lo, hi = piston.min(axis=0), piston.max(axis=0)
        reach = np.array([[lo[0] - amp, lo[1], lo[2]], [hi[0] + amp, hi[1], hi[2]]])
        self._wm_amp = amp
        self.notes.append(
            f"wavemaker: order {wm['order']}, H = {wm['height']:g} m, T = {wm['period']:g} s, "
            f"d = {depth:g} m: kd = {self.wavemaker.kd:.4f}, L = {self.wavemaker.wavelength:.4f}"
            f" m, stroke S0 = {self.wavemaker.stroke:.4f} m, A2 = {self.wavemaker.a2:.5f} m, "
            f"{len(piston)} piston particles")
        return piston, reach

    def _clear_behind_piston(self, pos, vel, rho, kind, reach, origin):
        """Remove the fluid behind the piston's wet face (within its y-z span) and check the
        piston's sweep stays inside the domain."""
        if reach[0, 0] < self.dmin[0] or reach[1, 0] > self.dmax[0]:
            raise CaseError(f"{origin}: fluid.wavemaker.x: the piston sweeps x = "
                            f"{reach[0, 0]:.4g} .. {reach[1, 0]:.4g} m (rest position and "
                            f"amplitude {self._wm_amp:.4g} m), outside the domain "
                            f"{self.dmin[0]:.4g} .. {self.dmax[0]:.4g} m")
        behind = (kind == sc.FLUID) & (pos[:, 0] < self._wm_face)
        behind &= (pos[:, 2] >= reach[0, 2] - 0.5 * self.dp)
        behind &= (pos[:, 2] <= reach[1, 2] + 0.5 * self.dp)
        if behind.any():
            self.notes.append(f"wavemaker: {int(behind.sum())} fluid particles behind the "
                              f"piston face were not created")
        keep = ~behind
        return pos[keep], vel[keep], rho[keep], kind[keep]

    def _drive_wavemaker(self, dt):
        """Place the piston at X(t) and give it the velocity (X(t + dt) - X(t)) / dt, so the
        step's integration brings it exactly to X(t + dt) (DualSPHysics moves its boundaries
        the same way). The forces of the state at t were computed with the piston at X(t)
        and last step's velocity, the same up to O(dt X''); they are not recomputed."""
        sl = self._body_slices[WAVEMAKER_BODY]
        x0 = self.wavemaker.position(self.time)
        x1 = self.wavemaker.position(self.time + dt)
        self._body_pos[sl] = self._wm_rest
        self._body_pos[sl, 0] += x0
        self._body_vel[sl] = 0.0
        self._body_vel[sl, 0] = (x1 - x0) / dt
        self._place_bodies()

    def wavemaker_state(self) -> dict:
        """{'position': X(t) [m] (piston displacement from rest), 'velocity' [m/s], 'force':
        fluid force on the piston [dim] (public coordinates; N in 3-D, N per metre of width
        in 2-D), from the last step's mid-step evaluation}. ValueError without a wavemaker."""
        if self.wavemaker is None:
            raise ValueError("this scene has no wavemaker ([fluid.wavemaker] is absent)")
        f = self._body_force[self._body_slices[WAVEMAKER_BODY]].sum(axis=0)
        return {"position": float(self.wavemaker.position(self.time)),
                "velocity": float(self.wavemaker.velocity(self.time)),
                "force": f[[0, 2]] if self.dim == 2 else f}

    # ------------------------------------------------------------------ wave-cell relaxation
    def _setup_relaxation(self, s, cell, origin):
        """(centre, half length, rate, cell length) of the wave cell's zone, or None."""
        self._relax = None
        if cell is None or s["wave_cell"]["relax_length"] <= 0.0:
            return
        c, length = s["wave_cell"], cell[1]["length"]
        if c["relax_length"] > length:
            raise CaseError(f"{origin}: fluid.wave_cell.relax_length: {c['relax_length']:g} m "
                            f"is longer than the cell ({length:g} m)")
        self._relax = (c["relax_x"], 0.5 * c["relax_length"], c["relax_rate"], length)
        self._wave_series = self.wave.series()

    def _relax_to_wave(self, dt, t):
        """Fluid velocities in the zone move towards the theory's at time t by the fraction
        1 - exp(-rate dt f), f = cos^2 of the distance from the centre over the zone (1 at
        the centre, 0 at its ends: no jump where the zone starts). Heights above the
        theory's surface take its value at the surface (the series is continued no
        further). After the corrector and the damping, as DualSPHysics' relaxation zones.
        wave_cell.relax_weight / relax_apply, on the CPU or the GPU."""
        x0, half, rate, length = self._relax
        if self._gpu is not None:
            self._gpu.relax(self.n, x0, half, rate * dt, length, t)
            return
        wave_cell.relax(self.S, self.kind, self.n, x0, half, rate * dt, length, t,
                        *(self._wave_series[key] for key in wave_cell.SERIES_ARGS))

    # ------------------------------------------------------------------ damping
    def _setup_damping(self, s):
        """Zones as rows (axis index, start, end, redumax); None when there are none."""
        zones = s["damping"]
        if not zones:
            self._damping = None
            return
        axes = ("x", "y", "z") if self.dim == 3 else ("x", None, "z")
        self._damping = np.array([[axes.index(z["axis"]), z["start"], z["end"], z["redumax"]]
                                  for z in zones], dtype=float)

    # ------------------------------------------------------------------ checkpoints
    def save_state(self) -> dict:
        """Copies of everything a step changes, for coupling schemes that repeat a window."""
        self._sync_host()
        n = self.n
        return {"n": n, "S": self.S[:n].copy(), "kind": self.kind[:n].copy(),
                "ids": self.ids[:n].copy(), "tau": self.tau[:n].copy() if len(self.tau) > 1
                else None, "time": self.time, "steps": self.steps,
                "lost": (self.lost_fluid, self.lost_boundary), "dt_first": self._dt_first,
                "last": dict(self._last), "next_probe": self._next_probe,
                "body": (self._body_pos.copy(), self._body_vel.copy(),
                         self._body_force.copy()),
                # Verlet's t^{n-1}, so that a repeated window steps exactly as the first
                "verlet": (self.S0[:n].copy(), self._verlet_left) if self._verlet else None}

    def restore_state(self, token: dict) -> None:
        self._check_alive()
        n = self.n = token["n"]
        self.S[:n], self.kind[:n], self.ids[:n] = token["S"], token["kind"], token["ids"]
        if token["tau"] is not None:
            self.tau[:n] = token["tau"]
        self.time, self.steps = token["time"], token["steps"]
        self.lost_fluid, self.lost_boundary = token["lost"]
        self._dt_first, self._last = token["dt_first"], dict(token["last"])
        self._next_probe = token["next_probe"]
        bp, bv, bf = token["body"]
        self._body_pos[:], self._body_vel[:], self._body_force[:] = bp, bv, bf
        if token["verlet"] is not None:
            self.S0[:n], self._verlet_left = token["verlet"]
        self._forces_valid = False
        self._binned = False
        if self._gpu is not None:
            self._gpu.upload(self.S, self.S0, self.kind, self.ids, n, self.tau)
            self._host_stale = False

    # ------------------------------------------------------------------ kernels
    def _warm_up(self):
        """Compile (or load from the Numba cache) every kernel this scene uses, on zero
        particles, so the cost is reported apart from the run time."""
        n = self.n
        self.n = 0
        try:
            if self._gpu is not None:
                self._warm_up_cuda()
                return
            self._bin(with_s0=True)
            self._interact()
            k = self.k
            k.predictor(self.S, self.S0, self.A, self.kind, 0, 0.0, self.rho0)
            k.corrector(self.S, self.S0, self.A, self.kind, 0, 0.0, self.rho0)
            if self._verlet:
                sc.verlet(self.S, self.S0, self.A, self.kind, 0, 0.0, self.rho0, True)
            sc.dt_inputs(self.A, self.kind, 0)
            if self.features.bodies:
                sc.set_body_motion(self.S, self.kind, self.ids, 0, 0, self._body_pos,
                                   self._body_vel)
                sc.body_forces(self.A, self.kind, self.ids, 0, 0, self.mass, self._body_force)
            if self.features.visc == sc.VISC_LAMINAR_SPS:
                k.sps_update(self.tau, self.gv, self.S, self.kind, 0, 0.0, 0.0)
            if self._damping is not None:
                sc.apply_damping(self.S, self.kind, 0, 0.0, self._damping)
            self._warm_up_either()
            if self._point_forces is not None:
                sc.spread_point_forces(np.zeros((1, 3)), np.zeros((1, 3)), self.S, self.kind,
                                       self._cstart, self._ng, self._lg, self.dmin, self.dmax,
                                       self._icell, self._per, self._par, self.A)
            self._interpolate(np.zeros((1, 3)))
        finally:
            self.n = n

    def _warm_up_cuda(self):
        """The CUDA path's kernels on zero particles."""
        g = self._gpu
        self._bin(with_s0=True)
        g.interact(0)
        g.predictor(0, 0.0)
        g.corrector(0, 0.0)
        g.verlet(0, 0.0, True)
        g.dt_inputs(0)
        if self.features.bodies:
            g.set_body_motion(0, self._body_id0, self._body_pos, self._body_vel)
            g.body_forces(0, self._body_id0, self._body_force)
        if self._damping is not None:
            g.damping(0, 0.0)
        if self._point_forces is not None:
            g.spread_point_forces(np.zeros((1, 3)), np.zeros((1, 3)))
        g.interpolate(np.zeros((1, 3)))
        g.download(self.S, self.S0, self.kind, self.ids, self._cstart, 0)   # the cell starts
        self._host_stale = False
        self._warm_up_either()

    def _warm_up_either(self):
        """The kernels whose calls choose the CPU or the GPU themselves, on zero particles."""
        if self._shift is not None:
            self._shift_particles(0.0)
        if any(kind == "wall_pressure" for _, kind, _ in self._probes):
            self._wall_pressure(np.zeros((1, 3)))
        if any(kind == "energy_flux" for _, kind, _ in self._probes):
            self._energy_flux(0.0)
        self.fluid_extent_max()
        if self._relax is not None:
            self._relax_to_wave(0.0, 0.0)

    def _bin(self, with_s0: bool):
        # Verlet keeps t^{n-1} in S0 from step to step: it moves with its particles
        with_s0 = with_s0 or self._verlet
        if self._gpu is not None:
            kept, fl_rm, bd_rm, bad = self._gpu.bin(self.n, with_s0)
            self._host_stale = True
        else:
            kept, fl_rm, bd_rm, bad = self._cpu_bin(with_s0)
        if bad:
            self._fail("nonfinite", f"{bad} particles have non-finite positions")
        self.n = kept
        self.lost_fluid += fl_rm
        self.lost_boundary += bd_rm
        if self.lost_fluid > self._max_lost * self.n_initial_fluid:
            self._fail("lost", f"{self.lost_fluid} of {self.n_initial_fluid} fluid particles left the "
                f"domain (limit {self._max_lost:.1%})")

    def _cpu_bin(self, with_s0):
        return self.k.bin_sort(
            self.n, self.S, self.S0, with_s0, self.kind, self.ids, self.tau,
            self.features.visc == sc.VISC_LAMINAR_SPS, self._cell, self._perm, self._counts,
            self._cstart, self._cellid, self._scratch, self._iscratch, self.dmin, self.dmax,
            self._icell, self._ng, self._lg, self._par, self._slabs, self._slab_work)

    def _interact(self):
        if self._gpu is not None:
            self._gpu.interact(self.n)   # and the SPS stress update
            self._host_stale = True
            if self._point_forces is not None:
                pts, f = self._point_forces
                self._point_dry = self._gpu.spread_point_forces(pts, f) if len(pts) else 0
            return
        self._update_walls()
        self.k.interact(self.n, self.threads, self.S, self.kind, self._cstart, self._ng,
                        self._lg, self.dmin, self._csize, self._par, self._slabs,
                        self._slab_work, self.A, self.tau, self.gv, self._soa, self.sh)
        if self._point_forces is not None:
            pts, f = self._point_forces
            self._point_dry = sc.spread_point_forces(
                pts, f, self.S, self.kind, self._cstart, self._ng, self._lg, self.dmin,
                self.dmax, self._icell, self._per, self._par, self.A)
        if self.features.visc == sc.VISC_LAMINAR_SPS:
            self.k.sps_update(self.tau, self.gv, self.S, self.kind, self.n,
                              self._par[sc.P_SMAG], self._par[sc.P_BLIN])

    def _fail(self, reason, message):
        self._diverged = FluidDivergence(reason, message, self.time, self.steps)
        raise self._diverged

    def _check_alive(self):
        if self._diverged is not None:
            raise FluidDivergence(self._diverged.reason, "solver already diverged: "
                                  + str(self._diverged), self.time, self.steps)

    def _ensure_forces(self):
        self._check_alive()
        if not self._forces_valid:
            if not self._binned:
                self._bin(with_s0=False)
            self._interact()
            self._forces_valid = True

    # ------------------------------------------------------------------ public API
    def stable_dt(self) -> float:
        """CFL * min(sqrt(h/|a|max), h/(cs + h max|v_ab.r_ab|/(r^2+eta^2))), and 0.125 h^2/nu
        with laminar viscosity. Computes the forces at the current state (reused by step())."""
        self._ensure_forces()
        a2, vd = (self._gpu.dt_inputs(self.n) if self._gpu is not None
                  else sc.dt_inputs(self.A, self.kind, self.n))
        h = self.h
        if not (math.isfinite(a2) and math.isfinite(vd)):
            self._fail("nonfinite", "non-finite accelerations")
        dt_f = math.sqrt(h / math.sqrt(a2)) if a2 > 0 else math.inf
        dt_cv = h / (self.cs + h * vd)
        dt = self.cfl * min(dt_f, dt_cv)
        if self._nu > 0:
            dt = min(dt, 0.125 * h * h / self._nu)
        if self._dt_first is None:
            self._dt_first = dt
        elif dt < self._dt_min_ratio * self._dt_first:
            self._fail("dt", f"stable time step {dt:.3g} s collapsed below "
                                  f"{self._dt_min_ratio:g} x the first one "
                                  f"({self._dt_first:.3g} s)")
        return dt

    def step(self, dt: float) -> None:
        """Advance one step of size dt (symplectic: two force evaluations; Verlet: one).
        Raises FluidDivergence (after which the solver must not be sampled or stepped
        again)."""
        self.begin_step(dt)
        self.finish_step()

    def begin_step(self, dt: float) -> None:
        """The first part of step(dt): up to the mid-step force evaluation, after which
        body_forces() holds the step's forces. finish_step() completes it (corrector, checks,
        binning); its kernels release the GIL, so a caller may run it in a thread while it
        sends those forces and waits for the structure. Nothing else may touch the solver
        until finish_step() has returned."""
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be positive and finite, got {dt!r}")
        if self._pending_dt is not None:
            raise RuntimeError("begin_step() called twice without finish_step()")
        self._ensure_forces()
        if self.wavemaker is not None:
            self._drive_wavemaker(dt)
        if self._verlet:
            # the step's forces are those at t^n, computed already (stable_dt, or above)
            if self.features.bodies:
                self._sum_body_forces()
            self._pending_dt = dt
            return
        if self._gpu is not None:
            self._gpu.predictor(self.n, dt)
            self._host_stale = True
        else:
            self.k.predictor(self.S, self.S0, self.A, self.kind, self.n, dt, self.rho0)
        self._bin(with_s0=True)
        self._interact()
        if self.features.bodies:   # before the binning below reorders the particles
            self._sum_body_forces()
        self._pending_dt = dt

    def finish_step(self) -> None:
        """The rest of the step begun by begin_step(): corrector, divergence checks, binning."""
        dt, self._pending_dt = self._pending_dt, None
        if dt is None:
            raise RuntimeError("finish_step() without begin_step()")
        k = self.k
        if self._gpu is not None:   # the device's state moves on below
            self._host_stale = True
        if self._verlet:
            corrective = self._verlet_left == 0
            self._verlet_left = self._verlet_steps - 1 if corrective else self._verlet_left - 1
            if self._gpu is not None:
                rmin, rmax, v2max, bad = self._gpu.verlet(self.n, dt, corrective)
            else:
                rmin, rmax, v2max, bad = sc.verlet(self.S, self.S0, self.A, self.kind, self.n,
                                                   dt, self.rho0, corrective)
        elif self._gpu is not None:
            rmin, rmax, v2max, bad = self._gpu.corrector(self.n, dt)
        else:
            rmin, rmax, v2max, bad = k.corrector(self.S, self.S0, self.A, self.kind, self.n,
                                                 dt, self.rho0)
        if self._shift is not None:   # with the grad C of the step's (last) interaction
            self._shift_particles(dt)
        if self.features.bodies:   # where the bodies moved to over the step
            self._body_pos += dt * self._body_vel
        if self._damping is not None:
            if self._gpu is not None:
                self._gpu.damping(self.n, dt)
            else:
                sc.apply_damping(self.S, self.kind, self.n, dt, self._damping)
        if self._relax is not None:
            self._relax_to_wave(dt, self.time + dt)
        self._forces_valid = False
        self._binned = False
        self.time += dt
        self.steps += 1
        vmax = math.sqrt(v2max)
        self._last = {"rho_min": rmin, "rho_max": rmax, "v_max": vmax}
        if bad:
            self._fail("nonfinite", f"{bad} particles have non-finite values")
        if rmin < self._rho_lo or rmax > self._rho_hi:
            self._fail("density", f"fluid density {rmin:.1f}..{rmax:.1f} kg/m^3 outside "
                f"[{self._rho_lo:.0f}, {self._rho_hi:.0f}]")
        if vmax > self._v_max:
            self._fail("speed", f"fluid speed {vmax:.3g} m/s exceeds "
                                  f"{self._v_max:.3g} m/s (mach_max x cs)")
        # bin now (the next step's first binning, not extra work): particles that left the
        # domain are removed and counted before anyone reads this state, periodic positions
        # are wrapped, and the cell list is ready for probes
        self._bin(with_s0=False)
        self._binned = True

    def run_until(self, t_end: float, max_steps: int | None = None) -> int:
        """Step with the stable dt until `time` reaches t_end (the last step is shortened).
        Returns the number of steps taken. Convenience for tests and scripts."""
        n = 0
        while self.time < t_end * (1 - 1e-12) and (max_steps is None or n < max_steps):
            self.step(min(self.stable_dt(), t_end - self.time))
            n += 1
        return n

    def particle_counts(self) -> dict:
        self._sync_host()
        nf = int((self.kind[:self.n] == sc.FLUID).sum())
        return {"fluid": nf, "boundary": self.n - nf - len(self._body_pos),
                "body": len(self._body_pos), "lost": self.lost_fluid,
                "lost_boundary": self.lost_boundary, "initial_fluid": self.n_initial_fluid}

    def diagnostics(self) -> dict:
        """Particles lost, fluid density range, max fluid speed, time, steps, speed of sound."""
        return {"time": self.time, "steps": self.steps, "lost": self.lost_fluid,
                "rho_min": self._last["rho_min"], "rho_max": self._last["rho_max"],
                "v_max": self._last["v_max"], "cs": self.cs, "h": self.h,
                "particles": self.n}

    # fluid fields, public coordinates ((x, z) in 2-D), in the solver's current order
    def _pub(self, cols):
        self._sync_host()
        sel = self.kind[:self.n] == sc.FLUID
        a = self.S[:self.n][sel][:, cols]
        return a[:, [0, 2]] if self.dim == 2 and a.ndim == 2 and a.shape[1] == 3 else a

    def wall_positions(self) -> np.ndarray:
        """Positions [n, 3] (internal coordinates) of the fixed boundary particles."""
        self._sync_host()
        return self.S[:self.n][self.kind[:self.n] == sc.BOUND][:, :3].copy()

    def fluid_positions(self) -> np.ndarray:
        return self._pub([0, 1, 2])

    def fluid_extent_max(self) -> np.ndarray:
        """The largest coordinates of the fluid particles, public ((x, z) in 2-D); NaN with
        no fluid. Computed where the particles are (no copy from the GPU)."""
        if self._gpu is not None:
            out = self._gpu.fluid_extent(self.n)
        else:
            out = np.empty(3)
            sc.fluid_extent(self.S, self.kind, self.n, out)
        out[~np.isfinite(out)] = np.nan
        return out[[0, 2]] if self.dim == 2 else out

    def fluid_velocities(self) -> np.ndarray:
        return self._pub([3, 4, 5])

    def fluid_density(self) -> np.ndarray:
        return self._pub(6)

    def fluid_pressure(self) -> np.ndarray:
        """Tait pressure (from the density at the last binning)."""
        self._sync_host()
        sel = self.kind[:self.n] == sc.FLUID
        return self._tait(self.S[:self.n, 6][sel])

    def _tait(self, rho: np.ndarray) -> np.ndarray:
        """Pressure (Pa) of the equation of state at densities rho."""
        return self.b_tait * ((rho / self.rho0) ** 7 - 1.0)

    def snapshot(self, fields=("velocity", "pressure", "density")) -> dict:
        """Every particle now, in the solver's current order: `position` [n, 3] (internal
        coordinates, m; y = 0 in 2-D), `kind` [n] (SNAPSHOT_KINDS: 0 fluid, 1 fixed wall,
        2 moving wall (the wavemaker's piston), 3 body envelope) and the fields asked for:
        `velocity` [n, 3] (m/s), `pressure` [n] (Pa, Tait, from the density), `density`
        [n] (kg/m^3)."""
        self._sync_host()
        n = self.n
        S, kind = self.S[:n], self.kind[:n]
        code = np.full(n, SNAPSHOT_KINDS["body"], np.int8)
        code[kind == sc.FLUID] = SNAPSHOT_KINDS["fluid"]
        code[kind == sc.BOUND] = SNAPSHOT_KINDS["wall"]
        if self.wavemaker is not None:
            sl = self._body_slices[WAVEMAKER_BODY]
            local = self.ids[:n] - self._body_id0
            code[(kind == sc.BODY) & (local >= sl.start) & (local < sl.stop)] = \
                SNAPSHOT_KINDS["moving"]
        out = {"position": S[:, 0:3].copy(), "kind": code}
        for f in fields:
            if f == "velocity":
                out[f] = S[:, 3:6].copy()
            elif f == "density":
                out[f] = S[:, 6].copy()
            elif f == "pressure":
                out[f] = self._tait(S[:, 6])
            else:
                raise ValueError(f"snapshot field {f!r}: expected velocity, pressure or density")
        return out

    def total_momentum(self) -> np.ndarray:
        v = self.fluid_velocities()
        return self.mass * v.sum(axis=0)

    def energy(self) -> dict:
        """The scheme's energy budget [J, per metre of width in 2-D]: the fluid's kinetic
        energy, its potential energy -m g . x (zero at the origin), and the elastic energy of
        every particle's compression (walls and bodies too: a dynamic boundary stores energy
        in its density). The continuity and momentum forms the scheme uses are not an exactly
        energy-conserving pair, so even without viscosity and diffusion the sum drifts a
        little (1-2 % of the wave's energy a period in the wave cell, docs/fluid.md); what a
        run loses beyond that is the scheme's dissipation (bench_wave_cell.py)."""
        self._sync_host()
        n = self.n
        fluid = self.kind[:n] == sc.FLUID
        v = self.S[:n][fluid, 3:6]
        x = self.S[:n][fluid, 0:3]
        e = physics.tait_elastic_energy(self.S[:n, 6], self.rho0, self.b_tait)
        return {"kinetic": 0.5 * self.mass * float((v * v).sum()),
                "potential": -self.mass * float((x @ self.gravity).sum()),
                "elastic": self.mass * float(e.sum())}

    def device_memory_bytes(self) -> int:
        """Bytes of GPU memory the particle and cell arrays hold (0 with fluid.device =
        "cpu"); fluid_node.section.estimate_device_memory predicts it from the case."""
        return 0 if self._gpu is None else self._gpu.memory_bytes()

    def memory_bytes(self) -> int:
        """Bytes of host memory the particle and cell arrays hold (with fluid.device =
        "cuda" the host mirror, device_memory_bytes apart)."""
        arrs = [self.S, self.S0, self.A, self.kind, self.ids, self.tau, self.gv, self._gnor,
                self.sh, self._cell,
                self._perm, self._cellid, self._scratch, self._iscratch, self._counts,
                self._cstart]
        return int(sum(a.nbytes for a in arrs))

    # ------------------------------------------------------------------ probes
    def _setup_probes(self, s):
        self.probe_interval = 1.0 / s["probe_rate"]
        self._next_probe = 0.0
        self._probes = []
        d = self.dim
        for name, p in s["probes"].items():
            if p["kind"] == "energy_flux":
                pts = np.array([[p["point"][0], 0.0, self._z_surface]])
            elif p["kind"] == "elevation":
                xy = p["point"]
                z = np.arange(self.dmin[2], self.dmax[2], 0.5 * self.dp)
                pts = np.zeros((len(z), 3))
                if d == 2:
                    pts[:, 0] = xy[0]
                else:
                    pts[:, 0], pts[:, 1] = xy
                pts[:, 2] = z
            else:
                pts = to3(p["point"], d)[None, :]
            self._probes.append((name, p["kind"], np.ascontiguousarray(pts)))

    def _energy_flux(self, x0: float) -> float:
        """Energy flux [W/m] through the vertical section at x0 (2-D): the section's integral
        of (p + rho |u|^2 / 2 + rho g (z - z_s)) u, as the fluid particles' sum weighted along
        x by the bell w(s) = 15 / (16 R) (1 - (s / R)^2)^2, |s| < R = 2h, whose integral is 1.
        The potential from the still-water level z_s keeps the large oscillating term
        rho g z_s u, whose mean vanishes with the mean mass flux, out of each sample's noise."""
        length = self.dmax[0] - self.dmin[0] if self._per[0] else 0.0
        args = (x0, 2.0 * self.h, length, self.mass, self.gravity[0], self.gravity[2],
                self._z_surface)
        if self._gpu is not None:
            return self._gpu.energy_flux(self.n, *args)
        return float(sc.energy_flux(self.S, self.kind, self.n, *args))

    def probe_layout(self) -> dict:
        """Name -> shape of one sample: () for pressure and elevation, (dim,) for velocity."""
        return {name: ((self.dim,) if kind == "velocity" else ())
                for name, kind, _ in self._probes}

    def probes_due_at(self, t: float) -> bool:
        """Whether probes_due() will be True once time reaches t (the schedule is not moved)."""
        return t + 1e-12 >= self._next_probe

    def probes_due(self) -> bool:
        """True once per probe interval (starting at t = 0); advances the schedule."""
        if self.time + 1e-12 >= self._next_probe:
            while self._next_probe <= self.time + 1e-12:
                self._next_probe += self.probe_interval
            return True
        return False

    def sample_probes(self) -> dict:
        """Probe values now: pressure [Pa] (Shepard kernel average over fluid), velocity [m/s],
        elevation [m] (highest point of the gauge line where the kernel fluid fraction is
        >= 0.5, linearly interpolated; NaN if dry). NaN pressure/velocity: no fluid there."""
        self._ensure_forces()  # makes the cell list current for the present positions
        out = {}
        for name, kind, pts in self._probes:
            if kind == "wall_pressure":
                out[name] = np.array(self._wall_pressure(pts)[0])
                continue
            if kind == "energy_flux":
                out[name] = np.array(self._energy_flux(pts[0, 0]))
                continue
            res = self._interpolate(pts)
            if kind == "pressure":
                out[name] = np.array(res[0, 1])
            elif kind == "velocity":
                v = res[0, 2:5]
                out[name] = v[[0, 2]].copy() if self.dim == 2 else v.copy()
            else:
                frac = res[:, 0]
                wet = np.nonzero(frac >= 0.5)[0]
                if len(wet) == 0:
                    out[name] = np.array(np.nan)
                else:
                    j = wet[-1]
                    z = pts[:, 2]
                    if j + 1 < len(z):
                        f0, f1 = frac[j], frac[j + 1]
                        zz = z[j] + (f0 - 0.5) / (f0 - f1) * (z[j + 1] - z[j]) if f0 != f1 else z[j]
                    else:
                        zz = z[j]
                    out[name] = np.array(zz)
        return out
