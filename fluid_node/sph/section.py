"""The `[fluid]` case section: keys, units, defaults (FLUID_SECTION) and its normalisation.

Owns the schema only; `normalise()` fills the dimension-dependent defaults (gravity, domain)
that a static default cannot express. docs/fluid.md documents the same keys for users.
"""
from __future__ import annotations

import math

from protocol.schema import (CaseError, Table, TableMap, optional, required, positive,
                             non_negative, in_unit_interval)

FACES = ("x-", "x+", "y-", "y+", "z-", "z+")
BOUNDARIES = ("dbc", "mdbc")
AXES = ("x", "y", "z")

VISCOSITY = Table({
    "model": optional(str, "artificial", "artificial (Monaghan), laminar (Lo & Shao) or "
                      "laminar_sps (Lo & Shao + SPS Smagorinsky turbulence)",
                      choices=("artificial", "laminar", "laminar_sps")),
    "alpha": optional(float, 0.1, "Monaghan artificial viscosity coefficient", check=non_negative,
                      expect="non-negative"),
    "nu": optional(float, 1.0e-6, "kinematic viscosity for laminar models", unit="m^2/s",
                   check=non_negative, expect="non-negative"),
    "smagorinsky": optional(float, 0.12, "SPS Smagorinsky constant Cs", check=non_negative,
                            expect="non-negative"),
    "blin": optional(float, 0.00066, "SPS constant CI (isotropic part)", check=non_negative,
                     expect="non-negative"),
    "boundary_factor": optional(float, 1.0, "multiplies the viscosity of fluid-boundary pairs",
                                check=non_negative, expect="non-negative"),
}, doc="viscosity model")

DIFFUSION = Table({
    "model": optional(str, "fourtakas", "density diffusion term: fourtakas (Fourtakas et al. "
                      "2019), molteni (Molteni & Colagrossi 2009 delta-SPH) or none",
                      choices=("fourtakas", "molteni", "none")),
    "delta": optional(float, 0.1, "diffusion coefficient delta", check=in_unit_interval,
                      expect="in [0, 1]"),
}, doc="density diffusion")

DOMAIN = Table({
    "min": optional(list, [], "lower corner; empty = particle bounding box grown by margin",
                    unit="m", item=float),
    "max": optional(list, [], "upper corner; empty = particle bounding box grown by margin",
                    unit="m", item=float),
    "margin": optional(float, 0.1, "automatic bounds: grow the bounding box by this fraction "
                       "of its size on every side", check=non_negative, expect="non-negative"),
    "periodic": optional(list, [], "periodic axes, e.g. [\"x\", \"y\"]; their min/max must be "
                         "given", item=str, choices=AXES),
}, doc="simulation domain; fluid particles that leave it are removed and counted")

BOX = Table({
    "kind": optional(str, "tank", "tank: walls outside [min, max] (the inner faces); block: a "
                     "solid obstacle whose outer faces are [min, max]", choices=("tank", "block")),
    "min": required(list, "lower corner (tank: inner face)", unit="m", item=float),
    "max": required(list, "upper corner (tank: inner face)", unit="m", item=float),
    "layers": optional(int, 3, "boundary particle layers in each wall", check=positive,
                       expect="positive"),
    "open": optional(list, [], "tank faces left without wall, of x- x+ y- y+ z- z+",
                     item=str, choices=FACES),
    "boundary": optional(str, None, "this box's wall treatment, dbc or mdbc; default: "
                         "fluid.boundary", choices=BOUNDARIES),
}, doc="walls and obstacles made of dynamic boundary particles (DBC)")

FILL = Table({
    "min": required(list, "lower corner", unit="m", item=float),
    "max": required(list, "upper corner", unit="m", item=float),
    "velocity": optional(list, [], "initial velocity; empty = at rest", unit="m/s", item=float),
    "surface": optional(float, None, "free-surface level for the initial hydrostatic density; "
                        "default: the fill's top", unit="m"),
    "hydrostatic": optional(bool, True, "start with hydrostatic density (else rho0)"),
}, doc="fluid regions; particles overlapping boundary particles are dropped")

PROBE = Table({
    "kind": required(str, "pressure (Pa, Shepard average of the fluid around the point), "
                     "wall_pressure (Pa, a sensor on a wall face: the fluid's pressure fitted "
                     "to first order and read at the point), velocity (m/s), elevation "
                     "(free-surface gauge, m) or energy_flux (2-D only, W/m: the flux of "
                     "mechanical energy through the vertical section at x, "
                     "sum of (p + rho |u|^2 / 2 + rho g (z - z_s)) u V over the fluid, "
                     "weighted along x by a smooth bell of half-width 2h; z_s the still-water "
                     "level: the tallest fill's surface, or the wave cell's depth)",
                     choices=("pressure", "wall_pressure", "velocity", "elevation",
                              "energy_flux")),
    "point": required(list, "where; elevation gauges and energy_flux sections give the "
                      "horizontal position only (x in 2-D, x y in 3-D)", unit="m", item=float),
}, doc="one probe")

LIMITS = Table({
    "rho_min": optional(float, 0.7, "fluid density below rho_min*rho0 is divergence",
                        check=positive, expect="positive"),
    "rho_max": optional(float, 1.3, "fluid density above rho_max*rho0 is divergence",
                        check=positive, expect="positive"),
    "max_lost_fraction": optional(float, 0.05, "losing more than this fraction of the fluid "
                                  "particles is divergence", check=in_unit_interval,
                                  expect="in [0, 1]"),
    "dt_min_ratio": optional(float, 1e-3, "a stable dt below this fraction of the first one "
                             "is a collapsing time step", check=positive, expect="positive"),
    "mach_max": optional(float, 1.0, "a fluid speed above mach_max * speed of sound is "
                         "divergence", check=positive, expect="positive"),
}, doc="divergence detection (FluidDivergence)")

WAVEMAKER = Table({
    "order": optional(int, 2, "wave generation theory: 1 (linear) or 2 (Madsen 1971 "
                      "second order)", check=lambda o: o in (1, 2), expect="1 or 2"),
    "height": required(float, "target wave height H (crest to trough)", unit="m",
                       check=positive, expect="positive"),
    "period": required(float, "wave period T", unit="s", check=positive, expect="positive"),
    "depth": optional(float, 0.0, "still-water depth d for the theory; 0 = the fills' depth "
                      "(highest fill top as generated, snapped to whole dp, or its surface, minus the "
                      "lowest fill bottom)", unit="m",
                      check=non_negative, expect="non-negative"),
    "ramp_periods": optional(float, 2.0, "start-up ramp (half cosine) over this many periods; "
                             "0 = none", check=non_negative, expect="non-negative"),
    "x": required(float, "rest position of the piston's wet face; the piston's particles "
                  "lie behind it (x below), fluid behind the face is removed", unit="m"),
    "layers": optional(int, 3, "piston thickness in particle layers", check=positive,
                       expect="positive"),
    "freeboard": optional(float, 0.0, "piston height above the still-water level; 0 = 2 H",
                          unit="m", check=non_negative, expect="non-negative"),
}, doc="piston wavemaker (moving boundary particles, Madsen 1971 motion)")

WAVE_CELL = Table({
    "height": required(float, "wave height H (crest to trough)", unit="m", check=positive,
                       expect="positive"),
    "period": required(float, "wave period T", unit="s", check=positive, expect="positive"),
    "depth": required(float, "mean water depth d; the bed's face lies at z = 0", unit="m",
                      check=positive, expect="positive"),
    "wavelengths": optional(int, 1, "the cell's length along x, in wavelengths of the solved "
                            "wave (x from 0 to wavelengths * L, periodic)", check=positive,
                            expect="a positive integer"),
    "width": optional(float, 0.0, "3-D: the cell's width along y (y from 0 to width, "
                      "periodic); not used in 2-D", unit="m", check=non_negative,
                      expect="non-negative"),
    "current": optional(str, "stokes", "mean flow of the wave: stokes (no net mass transport, "
                        "as in a closed flume: the cell's fluid has no net momentum) or "
                        "eulerian (no mean current at a fixed point)",
                        choices=("stokes", "eulerian")),
    "terms": optional(int, 20, "Fourier terms of the stream-function solution",
                      check=lambda n: 2 <= n <= 64, expect="from 2 to 64"),
    "height_steps": optional(int, 4, "the stream-function solution reaches the height in "
                             "this many steps from a low wave (more for steep waves)",
                             check=positive, expect="positive"),
    "crest_x": optional(float, 0.0, "where the crest stands at t = 0", unit="m"),
    "layers": optional(int, 3, "boundary particle layers in the bed", check=positive,
                       expect="positive"),
    "relax_length": optional(float, 0.0, "length along x of a zone, centred on relax_x, "
                             "where the fluid's velocity is relaxed towards the theory's "
                             "at the present time, so that the wave keeps its height and "
                             "its mean flow against the scheme's dissipation; 0 = none "
                             "(the wave then decays freely)", unit="m", check=non_negative,
                             expect="non-negative"),
    "relax_x": optional(float, 0.0, "centre of the relaxation zone (periodic: x = 0 is the "
                        "cell's seam)", unit="m"),
    "relax_rate": optional(float, 20.0, "relaxation rate at the zone's centre; it falls as "
                           "cos^2 to 0 at its ends (5 1/s held the flume's wave at 85 % of "
                           "its height, 20 at 96 %: docs/fluid.md)", unit="1/s",
                           check=positive, expect="positive"),
}, doc="periodic wave cell: a steady stream-function wave (Rienecker & Fenton 1981) filling "
   "a cell periodic along x (and y in 3-D) over a flat bed, with no wavemaker and no beach")

SHIFTING = Table({
    "coefficient": optional(float, 2.0, "A in the shift dr = -A h |v| dt grad C (Skillen et "
                            "al. 2013; DualSPHysics' ShiftCoef is -A)", check=positive,
                            expect="positive"),
    "surface_threshold": optional(float, None, "free-surface detection: particles whose "
                                  "div r is below this are not shifted, and the shift grows "
                                  "linearly from it to the dimension (DualSPHysics' "
                                  "ShiftTFS); absent = 1.5 in 2-D, 2.75 in 3-D; 0 = no "
                                  "surface treatment (every particle shifted in full)"),
}, doc="particle shifting (Lind et al. 2012), on when the table is present")

DAMPING = Table({
    "axis": optional(str, "x", "axis along which the zone runs", choices=AXES),
    "start": required(float, "where damping starts (no reduction)", unit="m"),
    "end": required(float, "where the full reduction is reached; it holds beyond; end < start "
                    "makes a zone that runs towards lower coordinates", unit="m"),
    "redumax": optional(float, 10.0, "full reduction rate (DualSPHysics' redumax): each step "
                        "v *= max(0, 1 - dt redumax f^2), f = distance into the zone / its "
                        "length, clipped to 1", unit="1/s", check=positive, expect="positive"),
}, doc="velocity damping zone (DualSPHysics-style absorbing beach)")

FLUID_SECTION = Table({
    "dimensions": required(int, "2 (x-z plane, z up) or 3", check=lambda d: d in (2, 3),
                           expect="2 or 3"),
    "dp": required(float, "initial particle spacing", unit="m", check=positive,
                   expect="positive"),
    "coefh": optional(float, 1.0, "smoothing length h = coefh * sqrt(dimensions) * dp "
                      "(DualSPHysics convention)", check=positive, expect="positive"),
    "coefsound": optional(float, 20.0, "speed of sound cs = coefsound * sqrt(|g| h_swl)",
                          check=positive, expect="positive"),
    "h_swl": optional(float, 0.0, "still-water height for cs; 0 = tallest fill", unit="m",
                      check=non_negative, expect="non-negative"),
    "cfl": optional(float, 0.2, "CFL number of the variable time step", check=positive,
                    expect="positive"),
    "integrator": optional(str, "symplectic", "time integration: 'symplectic' (two force "
                           "evaluations per step, second order) or 'verlet' (DualSPHysics' "
                           "Verlet: one force evaluation per step, a corrective step every "
                           "verlet_steps)", choices=("symplectic", "verlet")),
    "verlet_steps": optional(int, 40, "Verlet: a corrective (Euler) step every this many "
                             "steps (DualSPHysics' VerletSteps)", check=positive,
                             expect="positive"),
    "rho0": optional(float, 1000.0, "reference density (Tait EOS, gamma = 7)", unit="kg/m^3",
                     check=positive, expect="positive"),
    "gravity": optional(list, [], "gravity vector; empty = -9.81 m/s^2 along the last axis",
                        unit="m/s^2", item=float),
    "viscosity": optional(VISCOSITY, {}, "viscosity model"),
    "density_diffusion": optional(DIFFUSION, {}, "density diffusion"),
    "boundary": optional(str, "dbc", "wall treatment of boundary particles (tanks, blocks, a "
                         "wave cell's bed, the piston): dbc (dynamic boundary, densities from "
                         "the continuity equation) or mdbc (modified DBC, English et al. 2022: "
                         "densities fitted from the fluid at a ghost node mirrored through the "
                         "wall face); body envelopes have their own key (bodies.<name>."
                         "boundary)", choices=BOUNDARIES),
    "mdbc_slip": optional(str, "wall", "mdbc walls' velocity in the pair terms: wall (the "
                          "wall's own, as dbc), no_slip (minus the fluid's at the ghost node) "
                          "or free_slip (the fluid's at the ghost node with its normal part "
                          "reversed); moving walls keep their own", choices=("wall", "no_slip", "free_slip")),
    "shifting": optional(SHIFTING, None, "particle shifting; absent = none"),
    "domain": optional(DOMAIN, {}, "domain bounds and periodic axes"),
    "boxes": optional(list, [], "tanks and obstacles of boundary particles", item=BOX),
    "fills": optional(list, [], "fluid regions", item=FILL),
    "probes": optional(TableMap(PROBE), {}, "named probes"),
    "wavemaker": optional(WAVEMAKER, None, "piston wavemaker; absent = none"),
    "wave_cell": optional(WAVE_CELL, None, "periodic wave cell started from a steady "
                          "nonlinear wave; it makes the fluid, the bed and the domain (no "
                          "fills, no domain bounds, no wavemaker); absent = none"),
    "damping": optional(list, [], "velocity damping zones", item=DAMPING),
    "probe_rate": optional(float, 100.0, "probe sampling rate", unit="Hz", check=positive,
                           expect="positive"),
    "limits": optional(LIMITS, {}, "divergence detection"),
    "threads": optional(int, 0, "Numba threads; 0 = Numba's default (NUMBA_NUM_THREADS)",
                        check=non_negative, expect="non-negative"),
    "device": optional(str, "cpu", "where the step runs: cpu, or cuda (an NVIDIA GPU through "
                       "numba-cuda, pip install -e '.[gpu]'; NUMBA_ENABLE_CUDASIM=1 runs it "
                       "under Numba's simulator; docs/fluid.md, GPU, lists what it supports)",
                       choices=("cpu", "cuda")),
}, doc="weakly compressible SPH fluid (fluid_node.sph)")


def normalise(section: dict, origin: str = "fluid section", where: str = "fluid") -> dict:
    """Validate a raw or already validated section and resolve dimension-dependent defaults.

    Returns a new dict (the input is not modified). Errors are CaseError naming the key.
    """
    from protocol.schema import validate
    # accept a section that was validated already (the broker's copy): validation fills
    # absent optional keys with None defaults, which a second validation would reject
    s = validate(FLUID_SECTION, _without_derived(section), where, origin)
    d = s["dimensions"]
    p = f"{where}." if where else ""

    def vec(value, key, n=d):
        if len(value) != n:
            raise CaseError(f"{origin}: {p}{key} must have {n} components in {d}-D, got "
                            f"{len(value)}")
        return [float(v) for v in value]

    s["gravity"] = vec(s["gravity"], "gravity") if s["gravity"] else [0.0] * (d - 1) + [-9.81]
    dom = s["domain"]
    for k in ("min", "max"):
        if dom[k]:
            dom[k] = vec(dom[k], f"domain.{k}")
    cell = s["wave_cell"]
    if cell is not None:   # before the periodic axes: their own checks would mislead
        clash = [k for k, there in (("fills", s["fills"]), ("wavemaker", s["wavemaker"]),
                                     ("domain.min", dom["min"]), ("domain.max", dom["max"]),
                                     ("domain.periodic", dom["periodic"])) if there]
        if clash:
            raise CaseError(f"{origin}: {p}wave_cell makes the fluid, the bed and the periodic "
                            f"domain itself: leave out {', '.join(p + k for k in clash)}")
        g = s["gravity"]
        if any(v != 0.0 for v in g[:-1]) or not g[-1] < 0.0:
            raise CaseError(f"{origin}: {p}gravity: a wave cell needs gravity straight down "
                            f"(0, ..., -g) with g > 0, got {g}")
        if d == 3 and cell["width"] <= 0.0:
            raise CaseError(f"{origin}: {p}wave_cell.width: a 3-D cell needs its width along "
                            f"y (m, positive)")
        if d == 2 and cell["width"] != 0.0:
            raise CaseError(f"{origin}: {p}wave_cell.width: a 2-D cell has no width (got "
                            f"{cell['width']:g})")
    axes = AXES[:d] if d == 3 else ("x", "z")
    per = []
    for a in dom["periodic"]:
        if a not in axes:
            raise CaseError(f"{origin}: {p}domain.periodic: axis {a!r} does not exist in {d}-D "
                            f"(axes {', '.join(axes)})")
        if not (dom["min"] and dom["max"]):
            raise CaseError(f"{origin}: {p}domain.periodic needs domain.min and domain.max")
        per.append(axes.index(a))
    dom["periodic_index"] = sorted(set(per))
    faces = FACES[:2] + FACES[4:] if d == 2 else FACES
    for i, b in enumerate(s["boxes"]):
        b["min"], b["max"] = vec(b["min"], f"boxes[{i}].min"), vec(b["max"], f"boxes[{i}].max")
        b["boundary"] = b["boundary"] or s["boundary"]
        for f in b["open"]:
            if f not in faces:
                raise CaseError(f"{origin}: {p}boxes[{i}].open: face {f!r} does not exist in "
                                f"{d}-D (faces {', '.join(faces)})")
        if any(hi <= lo for lo, hi in zip(b["min"], b["max"])):
            raise CaseError(f"{origin}: {p}boxes[{i}]: max must exceed min on every axis")
    for i, f in enumerate(s["fills"]):
        f["min"], f["max"] = vec(f["min"], f"fills[{i}].min"), vec(f["max"], f"fills[{i}].max")
        f["velocity"] = vec(f["velocity"], f"fills[{i}].velocity") if f["velocity"] else [0.0] * d
        if any(hi <= lo for lo, hi in zip(f["min"], f["max"])):
            raise CaseError(f"{origin}: {p}fills[{i}]: max must exceed min on every axis")
    if s["wave_cell"] is not None:
        dom["periodic_index"] = [0, 1] if d == 3 else [0]
    elif not s["fills"]:
        raise CaseError(f"{origin}: {p}fills: at least one fluid region is needed")
    for name, pr in s["probes"].items():
        if pr["kind"] == "energy_flux" and d != 2:
            raise CaseError(f"{origin}: {p}probes.{name}.kind: energy_flux sections are 2-D "
                            f"only (a flux per metre of crest); this case is {d}-D")
        n = d - 1 if pr["kind"] in ("elevation", "energy_flux") else d
        pr["point"] = vec(pr["point"], f"probes.{name}.point", n)
    for i, z in enumerate(s["damping"]):
        if z["start"] == z["end"]:
            raise CaseError(f"{origin}: {p}damping[{i}]: start and end must differ (the zone's "
                            f"length), both are {z['start']}")
        if z["axis"] not in axes:
            raise CaseError(f"{origin}: {p}damping[{i}].axis: axis {z['axis']!r} does not exist "
                            f"in {d}-D (axes {', '.join(axes)})")
    sh = s["shifting"]
    if sh is not None:
        if sh["surface_threshold"] is None:
            sh["surface_threshold"] = 1.5 if d == 2 else 2.75
        if not 0.0 <= sh["surface_threshold"] < d:
            raise CaseError(f"{origin}: {p}shifting.surface_threshold: div r of a particle "
                            f"inside the fluid is the dimension ({d}); the threshold must lie "
                            f"in [0, {d}), got {sh['surface_threshold']:g}")
    lim = s["limits"]
    if lim["rho_min"] >= 1.0 or lim["rho_max"] <= 1.0:
        raise CaseError(f"{origin}: {p}limits: need rho_min < 1 < rho_max (fractions of rho0)")
    if math.sqrt(sum(g * g for g in s["gravity"])) == 0.0 and s["h_swl"] == 0.0:
        # cs = coefsound sqrt(|g| h) would be zero: make the user say what the scale is
        raise CaseError(f"{origin}: {p}h_swl: without gravity give the speed-of-sound scale "
                        f"as h_swl (cs = coefsound * sqrt(9.81 * h_swl))")
    return s


def _without_derived(value):
    """Drop None values (unset optional keys) and keys normalise() itself adds."""
    if isinstance(value, dict):
        return {k: _without_derived(v) for k, v in value.items()
                if v is not None and k != "periodic_index"}
    if isinstance(value, list):
        return [_without_derived(v) for v in value]
    return value
