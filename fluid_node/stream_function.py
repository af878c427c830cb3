"""Steady nonlinear water waves by the Fourier (stream-function) method: the wave a periodic
wave cell starts from.

Owns :class:`StreamFunctionWave`, the solution of the steady-wave problem of Rienecker &
Fenton (1981) in the form Fenton (1988) gives it: in a frame moving with the wave the flow is
steady, the stream function is a truncated Fourier series that satisfies Laplace's equation
and the bed condition exactly, and the two free-surface conditions are imposed at N + 1
points over half a wavelength. The 2N + 6 equations are solved with scipy's MINPACK hybrid
Newton method, stepping the height up from a linear wave as Fenton's program does.

Conventions as in :mod:`fluid_node.waves`: SI units, x along the direction of travel, heights
z measured above the bed (0 <= z <= eta), still water (the mean level) at z = d. Inside, all
quantities are scaled by the depth d and sqrt(g d).

The mean flow must be chosen; it is what separates one steady wave from another of the same
height and period:
- ``current = "stokes"`` (default): zero mean mass transport, c_S = c - Q/d = 0. A closed
  flume, or a periodic wave cell whose fluid started at rest as a whole, carries no net flux,
  so this is the wave such a cell can hold; the fluid then has zero net momentum.
- ``current = "eulerian"``: zero mean velocity at a fixed point below the troughs, c_E = 0
  (the open sea far from any wall; it carries the Stokes drift's mass flux).
``current_value`` gives either criterion another value than 0.
The two phase speeds differ by that flux over the depth, g a^2 / (2 c d) at small heights.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

G = 9.81

#: current criteria: mean mass transport zero, or mean Eulerian velocity zero
CURRENTS = ("stokes", "eulerian")


def highest_wave(length_over_depth: float) -> float:
    """Height / depth of the highest steady wave of a given length / depth: the fit of
    Fenton (1990, eq. 32) to the computations of Williams (1981), within 0.1 % of them.
    Its limits are H/L = 0.1411 in deep water and H/d = 0.833 for solitary waves."""
    x = float(length_over_depth)
    return (0.141063 * x + 0.0095721 * x * x + 0.0077829 * x ** 3) / (
        1.0 + 0.078834 * x + 0.0317567 * x * x + 0.0093407 * x ** 3)


@nb.njit(cache=True)
def series_at(kx, z, kd, b, den, ubar):
    """psi, U, W of the moving frame at one phase kx and height z (scaled by d, sqrt(g d));
    den[j] = 1 + e^(-2 (j+1) kd) (series_denominators). One point, so that the CPU loop
    (_series) and the CUDA relaxation kernel evaluate the same code.

    The harmonics by recurrences rather than a transcendental call per term: the relaxation
    zone evaluates this for thousands of particles every step.
    sinh(j kd z) / cosh(j kd) = (p^j - q^j) / (1 + e^(-2 j kd)), p = e^(kd (z - 1)),
    q = e^(-kd (z + 1)): finite at any j; cos and sin of j kx by the angle-sum recurrence."""
    p1 = math.exp(kd * (z - 1.0))
    q1 = math.exp(-kd * (z + 1.0))
    c1 = math.cos(kx)
    s1 = math.sin(kx)
    p = p1
    q = q1
    c = c1
    s = s1
    sp = 0.0
    su = 0.0
    sw = 0.0
    for j in range(b.shape[0]):
        sh = (p - q) / den[j]
        chh = (p + q) / den[j]
        jb = (j + 1) * kd * b[j]
        sp += b[j] * sh * c
        su += jb * chh * c
        sw += jb * sh * s
        p *= p1
        q *= q1
        c, s = c * c1 - s * s1, s * c1 + c * s1
    return -ubar * z + sp, -ubar + su, sw


def series_denominators(kd: float, terms: int) -> np.ndarray:
    """1 + e^(-2 j kd), j = 1..terms (series_at's den)."""
    return 1.0 + np.exp(-2.0 * np.arange(1, terms + 1) * kd)


@nb.njit(cache=True, parallel=True)
def _series(kx, z, kd, b, ubar):
    """psi, U, W of the moving frame at phases kx and heights z (series_at at each)."""
    n = kx.shape[0]
    m = b.shape[0]
    psi = np.empty(n)
    u = np.empty(n)
    w = np.empty(n)
    den = np.empty(m)
    for j in range(m):
        den[j] = 1.0 + math.exp(-2.0 * (j + 1) * kd)
    for i in nb.prange(n):
        psi[i], u[i], w[i] = series_at(kx[i], z[i], kd, b, den, ubar)
    return psi, u, w


@nb.njit(cache=True)
def cosine_at(kx, e):
    """sum_j e_j cos(j kx), j = 0..len(e)-1, by the angle-sum recurrence (one point)."""
    c1 = math.cos(kx)
    s1 = math.sin(kx)
    c = c1
    s = s1
    acc = e[0]
    for j in range(1, e.shape[0]):
        acc += e[j] * c
        c, s = c * c1 - s * s1, s * c1 + c * s1
    return acc


@nb.njit(cache=True, parallel=True)
def _cosine_sum(kx, e):
    """sum_j e_j cos(j kx), j = 0..len(e)-1, at each phase (cosine_at)."""
    out = np.empty(kx.shape[0])
    for i in nb.prange(kx.shape[0]):
        out[i] = cosine_at(kx[i], e)
    return out


class StreamFunctionWave:
    """A steady periodic wave of height H and period T in water of mean depth d.

    wave = StreamFunctionWave(height=0.078, period=2.0, depth=0.3)
    wave.wavelength, wave.celerity                 # m, m/s
    wave.elevation(x, t)                           # free surface above the bed [m]
    wave.velocity(x, z, t)                         # (u, w) [m/s], z above the bed
    wave.pressure(x, z, t)                         # gauge pressure / rho [m^2/s^2]

    ``current_value`` [m/s]: the value the chosen mean current takes (default 0, the two
    criteria above; a wave on a current, or Fenton's program's test wave, sets it).
    The crest is at x = crest_x at t = 0 and travels towards +x. ``terms``: the number N of
    Fourier terms (Fenton advises 10-20 for waves well below breaking; the residual of the
    surface conditions between the collocation points, ``residual``, says whether N was
    enough). ``height_steps``: the height is reached in this many steps from a low wave.
    Raises ValueError, naming the argument, for bad input, for a wave higher than the
    highest one of its length (Williams 1981), or when Newton's method does not converge.
    """

    def __init__(self, height: float, period: float, depth: float, current: str = "stokes",
                 terms: int = 20, height_steps: int = 4, crest_x: float = 0.0,
                 g: float = G, current_value: float = 0.0):
        for name, v, unit in (("height", height, "m"), ("period", period, "s"),
                              ("depth", depth, "m"), ("g", g, "m/s^2")):
            try:
                ok = math.isfinite(float(v)) and float(v) > 0.0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"{name} must be a positive finite number [{unit}], got {v!r}")
        if current not in CURRENTS:
            raise ValueError(f"current must be one of {', '.join(CURRENTS)}, got {current!r}")
        try:
            current_value = float(current_value)
            ok = math.isfinite(current_value)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"current_value must be a finite number [m/s], "
                             f"got {current_value!r}")
        if isinstance(terms, bool) or not isinstance(terms, int) or not 2 <= terms <= 64:
            raise ValueError(f"terms must be an integer from 2 to 64, got {terms!r}")
        if isinstance(height_steps, bool) or not isinstance(height_steps, int) \
                or height_steps < 1:
            raise ValueError(f"height_steps must be a positive integer, got {height_steps!r}")
        self.height, self.period, self.depth, self.g = (float(height), float(period),
                                                        float(depth), float(g))
        self.current, self.terms, self.crest_x = current, terms, float(crest_x)
        self.current_value = current_value
        self._solve(height_steps)

    # ------------------------------------------------------------------ the equations
    # unknowns z: [kd, eta_0..eta_N, B_1..B_N, ubar, c, q, r] (scaled by d and sqrt(g d));
    # eta_m at k X_m = m pi / N, from the crest (m = 0) to the trough (m = N)
    def _split(self, z):
        n = self.terms
        kd = z[0]
        eta = z[1:n + 2]
        b = z[n + 2:2 * n + 2]
        ubar, c, q, r = z[2 * n + 2:2 * n + 6]
        return kd, eta, b, ubar, c, q, r

    def _fields(self, kd, b, ubar, kx, z):
        """Moving-frame stream function, U and W at phase kx and height z (arrays, scaled)."""
        kx, z = np.broadcast_arrays(np.asarray(kx, float), np.asarray(z, float))
        shape = kx.shape
        psi, u, w = _series(np.ascontiguousarray(kx.ravel()), np.ascontiguousarray(z.ravel()),
                            float(kd), np.ascontiguousarray(b, dtype=float), float(ubar))
        return psi.reshape(shape), u.reshape(shape), w.reshape(shape)

    def _residual(self, z, h_over_d):
        n = self.terms
        kd, eta, b, ubar, c, q, r = self._split(z)
        kx = np.arange(n + 1) * math.pi / n
        psi, u, w = self._fields(kd, b, ubar, kx, eta)
        kin = psi + q
        dyn = 0.5 * (u * u + w * w) + eta - r
        mean = (0.5 * (eta[0] + eta[-1]) + eta[1:-1].sum()) / n - 1.0
        height = eta[0] - eta[-1] - h_over_d
        period = kd * c * self._t_scaled - 2.0 * math.pi
        cur = (c - q if self.current == "stokes" else c - ubar) - self._current_scaled
        return np.concatenate([kin, dyn, [mean, height, period, cur]])

    def _jacobian(self, z, h_over_d):
        """Forward differences with an absolute step: MINPACK's own steps are relative to each
        unknown, and the high harmonics' B_j, near 1e-17, would get steps too small to move
        the residual (a zero column, and the Newton step then never leaves its start)."""
        f0 = self._residual(z, h_over_d)
        jac = np.empty((len(f0), len(z)))
        step = 1e-7
        for i in range(len(z)):
            zi = z.copy()
            zi[i] += step
            jac[:, i] = (self._residual(zi, h_over_d) - f0) / step
        return jac

    def _linear_guess(self, h_over_d):
        from .waves import wavenumber
        n = self.terms
        kd = wavenumber(self.period, self.depth, self.g) * self.depth
        omega = 2.0 * math.pi / self._t_scaled
        c = omega / kd
        z = np.zeros(2 * n + 6)
        z[0] = kd
        z[1:n + 2] = 1.0 + 0.5 * h_over_d * np.cos(np.arange(n + 1) * math.pi / n)
        z[n + 2] = 0.5 * h_over_d * omega / (kd * math.tanh(kd))
        z[2 * n + 2:] = [c, c, c, 1.0 + 0.5 * c * c]
        return z

    def _solve(self, steps):
        from scipy.optimize import root
        d, g = self.depth, self.g
        self._t_scaled = self.period * math.sqrt(g / d)
        self._current_scaled = self.current_value / math.sqrt(g * d)
        h_over_d = self.height / d
        guess = self._linear_guess(h_over_d / steps)
        l_lin = 2.0 * math.pi / guess[0]
        limit = highest_wave(l_lin)
        if h_over_d >= limit:
            raise ValueError(
                f"height {self.height:g} m is at or above the highest steady wave of this "
                f"period and depth, estimated at the linear wavelength ({limit * d:.4g} m: "
                f"H/d = {limit:.4f} at L/d = {l_lin:.3f}, Williams 1981 as fitted by Fenton "
                f"1990; the nonlinear wave is a little longer, its limit a little higher)")
        prev = None
        z = guess
        for i in range(1, steps + 1):
            target = h_over_d * i / steps
            sol = root(self._residual, z, args=(target,), method="hybr",
                       jac=self._jacobian, options={"xtol": 1e-13})
            res = np.abs(self._residual(sol.x, target)).max()
            if not (np.all(np.isfinite(sol.x)) and res < 1e-9):
                raise ValueError(
                    f"the stream-function solution did not converge at H = {target * d:.4g} m "
                    f"(step {i} of {steps}; largest residual {res:.2e}): try more height_steps, "
                    f"more terms, or a lower wave")
            # the next step starts from the linear extrapolation of the last two
            z = sol.x if prev is None else 2.0 * sol.x - prev
            prev = sol.x
        z = prev
        self._z = z
        kd, eta, b, ubar, c, q, r = self._split(z)
        n = self.terms
        self._kd, self._b, self._ubar, self._r = kd, b, ubar, r
        # cosine series of the surface from its N + 1 values (trapezoidal rule)
        m = np.arange(n + 1)
        wgt = np.where((m == 0) | (m == n), 0.5, 1.0)
        j = np.arange(n + 1)
        self._e = (2.0 / n) * (wgt * eta * np.cos(np.outer(j, m) * math.pi / n)).sum(axis=1)
        self._e[0] *= 0.5
        self._e[n] *= 0.5
        sq = math.sqrt(g * d)
        self.k = kd / d
        self.wavelength = 2.0 * math.pi / self.k
        self.celerity = c * sq
        self.eulerian_current = (c - ubar) * sq
        self.stokes_current = (c - q) * sq
        self.volume_flux = q * d * sq            # in the frame of the wave
        self.bernoulli = r * g * d
        self.crest = float(self.elevation(self.crest_x, 0.0))
        self.trough = float(self.elevation(self.crest_x + 0.5 * self.wavelength, 0.0))
        self.residual = self._check_between()

    def _check_between(self) -> float:
        """Largest error of the two surface conditions halfway between collocation points,
        scaled by g d (dynamic) and d sqrt(g d) (kinematic)."""
        n = self.terms
        kx = (np.arange(n) + 0.5) * math.pi / n
        eta = self._eta_scaled(kx)
        psi, u, w = self._fields(self._kd, self._b, self._ubar, kx, eta)
        q = self.volume_flux / (self.depth * math.sqrt(self.g * self.depth))
        kin = np.abs(psi + q).max()
        dyn = np.abs(0.5 * (u * u + w * w) + eta - self._r).max()
        return float(max(kin, dyn))

    # ------------------------------------------------------------------ the wave field
    def series(self) -> dict:
        """What evaluating the wave at a point needs, for compiled callers (the relaxation
        zone's kernels): the surface's cosine coefficients e (cosine_at, scaled by d), the
        stream function's b, den (series_at), kd, ubar, and k [1/m], crest_x [m], celerity
        [m/s], depth [m], sqrt(g d) [m/s]: at (x, z above the bed, t) the phase is
        k (x - crest_x - celerity t), the surface d cosine_at(phase, e), the velocity
        (U sqrt(g d) + celerity, W sqrt(g d)) from series_at(phase, z / d, ...)."""
        return {"e": np.ascontiguousarray(self._e, float),
                "b": np.ascontiguousarray(self._b, float),
                "den": series_denominators(self._kd, len(self._b)), "kd": float(self._kd),
                "ubar": float(self._ubar), "k": float(self.k), "crest_x": float(self.crest_x),
                "celerity": float(self.celerity), "depth": float(self.depth),
                "sqrt_gd": math.sqrt(self.g * self.depth)}

    def _phase(self, x, t):
        return self.k * (np.asarray(x, float) - self.crest_x - self.celerity * t)

    def _eta_scaled(self, kx):
        kx = np.asarray(kx, float)
        return _cosine_sum(np.ascontiguousarray(kx.ravel()), self._e).reshape(kx.shape)

    def elevation(self, x, t=0.0):
        """Free surface above the bed [m] at x [m], time t [s]."""
        return self._eta_scaled(self._phase(x, t)) * self.depth

    def velocity(self, x, z, t=0.0):
        """Fluid velocity (u, w) [m/s] at x, height z above the bed [m], time t (arrays
        broadcast; meaningful below the surface)."""
        kx, zs = np.broadcast_arrays(self._phase(x, t), np.asarray(z, float) / self.depth)
        _, u, w = self._fields(self._kd, self._b, self._ubar, kx, zs)
        sq = math.sqrt(self.g * self.depth)
        return (u * sq + self.celerity, w * sq)

    def pressure(self, x, z, t=0.0):
        """Gauge pressure over density [m^2/s^2] (Bernoulli in the frame of the wave, where
        the flow is steady); zero on the free surface."""
        kx, zs = np.broadcast_arrays(self._phase(x, t), np.asarray(z, float) / self.depth)
        _, u, w = self._fields(self._kd, self._b, self._ubar, kx, zs)
        return (self._r - zs - 0.5 * (u * u + w * w)) * self.g * self.depth

    def mean_energy(self, rho: float = 1000.0, phases: int = 256, heights: int = 48) -> dict:
        """The wave's mean energies and energy flux per metre of crest, in the fixed frame:
        ``kinetic`` and ``potential`` [J/m^2] (the potential from the mean level,
        rho g <(eta - d)^2> / 2) and ``flux`` [W/m], the mean over a period of
        int_0^eta (p + rho |u|^2 / 2 + rho g (z - d)) u dz: what rho g H^2 c_g / 8 is to a
        linear wave. The mean is taken over one wavelength at a fixed time (the same as over a
        period at a fixed place, the wave being steady in its own frame), with ``phases``
        equal steps (the trapezoidal rule, exact for the truncated series up to that many
        harmonics) and Gauss-Legendre in z with ``heights`` points under the surface."""
        kx = (np.arange(phases) + 0.5) * 2.0 * math.pi / phases
        x = self.crest_x + kx / self.k
        eta = self.elevation(x)
        s, wz = np.polynomial.legendre.leggauss(heights)
        z = 0.5 * (s[None, :] + 1.0) * eta[:, None]              # [phases, heights]
        jac = 0.5 * eta[:, None] * wz[None, :]
        xx = np.broadcast_to(x[:, None], z.shape)
        u, w = self.velocity(xx, z)
        p = rho * self.pressure(xx, z)
        g, d = self.g, self.depth
        kinetic = float((0.5 * rho * (u * u + w * w) * jac).sum(axis=1).mean())
        potential = float((0.5 * rho * g * (eta - d) ** 2).mean())
        flux = float(((p + 0.5 * rho * (u * u + w * w) + rho * g * (z - d)) * u
                      * jac).sum(axis=1).mean())
        return {"kinetic": kinetic, "potential": potential, "flux": flux}

    def summary(self) -> str:
        return (f"stream-function wave (N = {self.terms}, current = {self.current}): "
                f"H = {self.height:g} m, T = {self.period:g} s, d = {self.depth:g} m: "
                f"L = {self.wavelength:.4f} m, c = {self.celerity:.4f} m/s, crest "
                f"{self.crest - self.depth:+.4f} m, trough {self.trough - self.depth:+.4f} m, "
                f"c_E = {self.eulerian_current:+.4f} m/s, residual {self.residual:.1e}")
