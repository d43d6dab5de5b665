"""Turbulence that never repeats: frozen flow plus an evolving ("boiling") part, von Karman.

The KAON 303 seven-layer profile or a single layer. Each layer's phase power is split:

- **Frozen flow** (``frozen_fraction`` f of the power in the controllable band, all of it
  outside): the layer moves with its wind, unchanged. On Maunakea 20-40 % of the controllable
  phase power moves as frozen flow (Poyneer, van Dam & Veran 2009, from Keck and Altair
  telemetry; docs/SOURCES.md); the default f = 0.3 is the middle of that range.
- **Evolving** (1 - f of the power in the controllable band, the DM's Fourier square
  ``|f_x|, |f_y| <= 1 / (2 pitch)``): each spatial Fourier mode k is a first-order autoregressive
  process in place, ``c_k(t + dt) = a_k c_k(t) + sqrt(1 - a_k^2) n_k``, ``a_k = exp(-dt / tau_k)``
  (Srinath et al. 2015, Opt. Express 23, 33335, boiling without their translation term). Two
  models of its decorrelation time (``atmosphere.evolution``):

  - ``"slow"`` (default): slow evolution, the power no wind peak identifies (Poyneer, van Dam &
    Veran 2009 find 60-80 % of it) boiling in place on the time scale of turbulent eddies, not of
    the wind: ``tau_k = boiling_time_s (|k| / k_c)^(-2/3)``, ``k_c = 1 / (2 pitch)`` the DM's
    cutoff, the Kolmogorov scaling of an eddy's turnover time with its size (tau ~ l^(2/3)
    eps^(-1/3)); ``boiling_time_s`` (1 s at the cutoff) is a labelled choice with its range in
    docs/SOURCES.md, bounded below by the 1-10 ms over which frozen flow is accurate (Schoeck &
    Spillar 2000). The site's coherence time is then set by the translation of the frozen share,
    as a MASS sees it.
  - ``"wind_matched_ar1"`` (the model of earlier versions, kept to reproduce their results): the
    evolving part decorrelates over the site's coherence time tau0 (0.314 r0 / v_eff) exactly as
    much as the layer's frozen flow would, ``exp(-tau0 / tau_k) = J0(2 pi |k| v tau0)``, i.e.
    ``tau_k ~ 4 / (tau0 (2 pi |k| v)^2)``. It carries the wind's servo-lag error with white
    increments, so no predictor beats "hold the last value" on it: a sky that caps prediction by
    construction (docs/SCIENCE.md, "What the sky allows").

**Frozen screens never repeat.** Each layer's frozen part is a chain of independent periodic FFT
screens (each side at least three outer scales, so tip/tilt keeps its von Karman variance, and
long enough along the wind that a screen is never seen twice), cross-faded with weights
cos(pi u / 2), sin(pi u / 2) over the last quarter of each screen's time: two independent screens
so weighted have exactly the von Karman statistics at every instant, and both move with the
wind, so the field stays frozen flow on the scale of a crossing (a screen lives for several
pupil crossings). Screen j of layer l is drawn from its own seed (the atmosphere's seed, l, j),
so the frozen part is a pure function of time. The evolving part is drawn frame by frame, so
``opd_m`` must be called at non-decreasing times (as the loop does).

Sub-pixel translations use a separable cubic-convolution (Keys / Catmull-Rom) kernel: every pupil
pixel shares the same fractional offset, so a frame costs eight weighted array slices per screen;
at the DM's control radius (1/8 cycle per pixel at 80 px) it keeps the power within 2 %, where
bilinear interpolation would lose 15 %.

All screens are drawn at r0 = 1 m at 500 nm and scaled by ``r0(t)**(-5/6)`` each frame, so the
seeing can follow a DIMM-like time series. OPD is achromatic: metres.
"""
from __future__ import annotations

import copy

from dataclasses import dataclass

import numpy as np
import scipy.fft
import scipy.special
from numba.typed import List

from ._kernels import add_layers, frozen_geometry
from .config.system import AtmosphereConfig

R0_WAVELENGTH_M = 500e-9

# KAON 303 (as coded in hcipy.make_keck_atmospheric_layers): altitude (m), Cn2 fraction, wind (m/s)
KAON303 = (
    (0.0, 0.369, 6.7),
    (2100.0, 0.219, 13.9),
    (4100.0, 0.127, 20.8),
    (6500.0, 0.101, 29.0),
    (9000.0, 0.046, 29.0),
    (12000.0, 0.111, 29.0),
    (14800.0, 0.027, 29.0),
)

FADE_FRACTION = 0.25
"""Fraction of each frozen screen's main period over which it cross-fades into the next."""


@dataclass(frozen=True)
class LayerSpec:
    """One turbulent layer: altitude (m), fraction of the total Cn2, wind speed (m/s) and direction
    (deg, counter-clockwise from +x, the direction the layer moves to)."""

    altitude_m: float
    cn2_fraction: float
    speed_mps: float
    direction_deg: float

    @property
    def velocity_mps(self) -> np.ndarray:
        a = np.deg2rad(self.direction_deg)
        return self.speed_mps * np.array([np.cos(a), np.sin(a)])


def layer_specs(cfg: AtmosphereConfig) -> list[LayerSpec]:
    """The layers of ``cfg``: KAON 303 or one ground layer, speeds scaled by ``wind_speed_scale``."""
    table = ((0.0, 1.0, cfg.wind_speed_mps),) if cfg.profile == "single" else KAON303
    dirs = cfg.wind_direction_deg
    if isinstance(dirs, list):
        if len(dirs) == 1:
            dirs = dirs * len(table)
        elif len(dirs) != len(table):
            from .config.base import ConfigError

            raise ConfigError(
                f"atmosphere.wind_direction_deg has {len(dirs)} values but the '{cfg.profile}' profile "
                f"has {len(table)} layers: give one value or one per layer.")
    else:
        dirs = [dirs] * len(table)
    total = sum(row[1] for row in table)
    return [LayerSpec(h, f / total, v * cfg.wind_speed_scale, d) for (h, f, v), d in zip(table, dirs)]


def von_karman_psd(f_per_m: np.ndarray, r0_m: float, outer_scale_m: float) -> np.ndarray:
    """Phase PSD of von Karman turbulence, rad^2 m^2 at the wavelength where r0 is given:
    ``0.023 r0^(-5/3) (f^2 + 1/L0^2)^(-11/6)`` (f in cycles per m)."""
    return 0.023 * r0_m ** (-5.0 / 3.0) * (f_per_m ** 2 + outer_scale_m ** -2.0) ** (-11.0 / 6.0)


def von_karman_structure_function(r_m: np.ndarray, r0_m: float, outer_scale_m: float) -> np.ndarray:
    """Phase structure function D(r) (rad^2) of :func:`von_karman_psd`, in closed form:
    ``D(r) = c (L0/r0)^(5/3) [1 - 2 pi^(5/6) / Gamma(5/6) (r/L0)^(5/6) K_5/6(2 pi r / L0)]`` with
    ``c = 4 pi 0.023 x 3/5`` (twice the phase variance), the integral
    ``4 pi int f PSD(f) [1 - J0(2 pi f r)] df`` of the PSD."""
    from scipy.special import gamma, kv

    r = np.asarray(r_m, dtype=float)
    x = 2 * np.pi * r / outer_scale_m
    shape = 1.0 - 2 * np.pi ** (5 / 6) / gamma(5 / 6) * (r / outer_scale_m) ** (5 / 6) * kv(5 / 6, x)
    return 4 * np.pi * 0.023 * 0.6 * (outer_scale_m / r0_m) ** (5 / 3) * shape


def make_phase_screen(shape: tuple[int, int], pixel_m: float, r0_m: float, outer_scale_m: float,
                      rng: np.random.Generator, power_scale=None) -> np.ndarray:
    """Periodic von Karman phase screen (rad at the r0 wavelength), shape (ny, nx), by the FFT
    method: white complex noise coloured by sqrt(PSD df_x df_y); the mean (f = 0) is removed.
    ``power_scale(fy, fx)`` (cycles per m, broadcast) multiplies the PSD (e.g. the frozen share)."""
    ny, nx = shape
    fy = scipy.fft.fftfreq(ny, pixel_m)[:, None]
    fx = scipy.fft.fftfreq(nx, pixel_m)[None, :]
    f = np.hypot(fy, fx)
    psd = von_karman_psd(np.where(f > 0, f, 1.0), r0_m, outer_scale_m)
    if power_scale is not None:
        psd = psd * power_scale(fy, fx)
    amplitude = np.sqrt(psd / (ny * nx * pixel_m ** 2))
    amplitude[0, 0] = 0.0
    noise = rng.standard_normal((ny, nx)) + 1j * rng.standard_normal((ny, nx))
    return scipy.fft.fft2(noise * amplitude).real


def cubic_weights(frac: float) -> np.ndarray:
    """Catmull-Rom (Keys, a = -1/2) weights of the samples at offsets -1, 0, 1, 2 for a point at
    fractional position ``frac`` in [0, 1)."""
    f2, f3 = frac * frac, frac * frac * frac
    return 0.5 * np.array([-f3 + 2 * f2 - frac, 3 * f3 - 5 * f2 + 2, -3 * f3 + 4 * f2 + frac, f3 - f2])


def coherence_time_s(specs: list[LayerSpec], r0_m: float) -> float:
    """The site's coherence time tau0 = 0.314 r0 / v_eff (s, at 500 nm), v_eff the Cn2-weighted
    5/3-moment of the wind speeds (Roddier 1981); infinite without wind."""
    v = np.array([s.speed_mps for s in specs])
    w = np.array([s.cn2_fraction for s in specs])
    v_eff = float(np.sum(w * v ** (5 / 3)) ** (3 / 5))
    return 0.314 * r0_m / v_eff if v_eff > 0 else np.inf


class ControllableBand:
    """The spatial frequencies where the phase power is split between frozen flow and evolution:
    the DM's Fourier square ``|f_x|, |f_y| <= limit`` (cycles per m), sampled on the grid of
    pitch ``step`` (cycles per m) of the evolving part, without its f = 0 cell."""

    def __init__(self, limit_per_m: float, step_per_m: float):
        self.limit, self.step = float(limit_per_m), float(step_per_m)
        k = int(np.floor(self.limit / self.step))
        self.frequencies = np.arange(-k, k + 1) * self.step  # along one axis

    def contains(self, fy, fx):
        """True where the frequency (cycles per m, arrays that broadcast) falls in a cell of the
        band: the same cells as the evolving part's grid, so the two parts partition the spectrum."""
        edge = (len(self.frequencies) // 2 + 0.5) * self.step
        centre = (np.abs(fy) < 0.5 * self.step) & (np.abs(fx) < 0.5 * self.step)
        return (np.abs(fy) < edge) & (np.abs(fx) < edge) & ~centre


class FrozenLayer:
    """One layer's frozen flow: a chain of independent periodic OPD screens (m, r0 = 1 m), each
    moved by the wind and cross-faded into the next, so the pupil never sees a screen twice.

    Screen j is the main one during [j P, (j + 1) P) and fades in over the last FADE_FRACTION of
    the period before it; it is sampled at the offset ``-v (t - b_j)`` (pixels) from its birth
    ``b_j = (j - FADE_FRACTION) P``. ``P`` makes a screen's travel twice its short side along the
    faster axis of the wind; its sides hold that travel plus the pupil."""

    def __init__(self, spec: LayerSpec, n_pupil: int, pixel_m: float, outer_scale_m: float,
                 power_scale, seed: tuple[int, ...]):
        self.spec, self.n, self.pixel_m = spec, n_pupil, pixel_m
        self.outer_scale_m, self.power_scale, self.seed = outer_scale_m, power_scale, seed
        vx, vy = spec.velocity_mps
        self.velocity_px_per_s = np.array([vy, vx]) / pixel_m  # (rows, cols)
        short = max(2 * n_pupil + 8, int(np.ceil(3 * outer_scale_m / pixel_m)))
        fastest = float(np.abs(self.velocity_px_per_s).max())
        self.period_s = 2 * short / ((1 + FADE_FRACTION) * fastest) if fastest > 0 else np.inf
        travel = np.abs(self.velocity_px_per_s) * (1 + FADE_FRACTION) * (self.period_s if fastest > 0 else 0.0)
        self.shape = tuple(int(scipy.fft.next_fast_len(max(short, int(np.ceil(t)) + n_pupil + 8), real=False))
                           for t in travel)
        self._screens: dict[int, np.ndarray] = {}

    def screen(self, j: int) -> np.ndarray:
        """Screen j (float32 OPD, m at r0 = 1 m), drawn from its own seed."""
        if j not in self._screens:
            for old in [i for i in self._screens if i < j - 1]:
                del self._screens[old]
            rng = np.random.default_rng(np.random.SeedSequence(self.seed + (j,)))
            phase = make_phase_screen(self.shape, self.pixel_m, 1.0, self.outer_scale_m, rng, self.power_scale)
            self._screens[j] = (phase * R0_WAVELENGTH_M / (2 * np.pi)).astype(np.float32)
        return self._screens[j]

    def active(self, t_s: float) -> list[tuple[int, float, np.ndarray]]:
        """The screens seen at ``t_s``: (index j, weight, sampling offset (rows, cols) in px)."""
        if not np.isfinite(self.period_s):
            return [(0, 1.0, np.zeros(2))]
        p = self.period_s
        j = int(np.floor(t_s / p))
        u = (t_s - (j + 1 - FADE_FRACTION) * p) / (FADE_FRACTION * p)
        pairs = [(j, 1.0)] if u < 0 else [(j, np.cos(0.5 * np.pi * u)), (j + 1, np.sin(0.5 * np.pi * u))]
        return [(i, w, -self.velocity_px_per_s * (t_s - (i - FADE_FRACTION) * p)) for i, w in pairs]

    def opd_m(self, t_s: float) -> np.ndarray:
        """OPD (m, r0 = 1 m) on the (n, n) pupil pixels at ``t_s`` (cubic interpolation, plain
        numpy: the reference of the fused kernel of :meth:`Atmosphere.opd_m`)."""
        total = np.zeros((self.n, self.n))
        for j, weight, offset in self.active(t_s):
            total += weight * shifted(self.screen(j), offset, self.n)
        return total


def shifted(screen: np.ndarray, offset_px: np.ndarray, n: int) -> np.ndarray:
    """The (n, n) block of the periodic ``screen`` starting at the sub-pixel ``offset_px`` (rows,
    cols), cubic convolution."""
    start = np.floor(offset_px).astype(int)
    frac = offset_px - start
    ny, nx = screen.shape
    block = screen[np.ix_(np.arange(start[0] - 1, start[0] + n + 2) % ny, np.arange(start[1] - 1, start[1] + n + 2) % nx)]
    wx, wy = cubic_weights(frac[1]), cubic_weights(frac[0])
    along_x = sum(wx[i] * block[:, i:i + n] for i in range(4))
    return sum(wy[i] * along_x[i:i + n] for i in range(4))


def wind_matched_times_s(specs: list[LayerSpec], tau0_s: float):
    """The ``"wind_matched_ar1"`` decorrelation times: a function of the modes' spatial frequency
    ``kr`` (cycles per m) giving (Cn2 weight (groups, 1), tau_k (groups, modes) in s), one group
    per wind speed, ``tau_k = -tau0 / ln J0(2 pi |k| v tau0)`` (module docstring). Bit for bit the
    evolving part of earlier versions."""
    speeds = sorted({s.speed_mps for s in specs})
    cn2 = np.array([sum(s.cn2_fraction for s in specs if s.speed_mps == v) for v in speeds])[:, None]

    def times(kr: np.ndarray):
        speed_tau0 = np.array(speeds)[:, None] * tau0_s if np.isfinite(tau0_s) else np.zeros((len(speeds), 1))
        x = np.minimum(2 * np.pi * kr[None, :] * speed_tau0, 2.4)  # J0 > 0 up to 2.405
        with np.errstate(divide="ignore"):
            return cn2, np.where(x > 0, -tau0_s / np.log(scipy.special.j0(x)), np.inf)
    return times


BOILING_EXPONENT = -2.0 / 3.0
"""tau_k ~ |k|^(-2/3): the Kolmogorov turnover time of an eddy of size l, l^(2/3) eps^(-1/3)."""


def slow_boiling_times_s(boiling_time_s: float, cutoff_per_m: float):
    """The ``"slow"`` decorrelation times: one group holding all the Cn2 (every layer boils
    alike), ``tau_k = boiling_time_s (|k| / cutoff)^(-2/3)`` (s), ``cutoff`` the DM's Nyquist
    frequency (cycles per m)."""
    def times(kr: np.ndarray):
        return np.ones((1, 1)), (boiling_time_s * (kr / cutoff_per_m) ** BOILING_EXPONENT)[None, :]
    return times


def decorrelation_times(cfg: AtmosphereConfig, specs: list[LayerSpec], tau0_s: float, cutoff_per_m: float):
    """The evolving part's decorrelation times of ``cfg.evolution`` (a function of |k|, cycles
    per m, giving (Cn2 weight (groups, 1), tau_k (groups, modes)))."""
    if cfg.evolution == "slow":
        return slow_boiling_times_s(cfg.boiling_time_s, cutoff_per_m)
    return wind_matched_times_s(specs, tau0_s)


class EvolvingTurbulence:
    """The evolving share (1 - f) of every layer's power in the controllable band: per Fourier
    mode k of a grid of period twice the pupil, an AR(1) in place with decorrelation time tau_k
    given by ``decorrelation`` (:func:`slow_boiling_times_s` or :func:`wind_matched_times_s`);
    OPD in m at r0 = 1 m (500 nm).

    The field is real, so one mode of each pair (k, -k) is kept (``2 Re sum c_k exp(2 pi i k.x)``);
    layers of the same decorrelation times form one group, whose AR(1) processes add up to one
    (the variances add), which saves random draws."""

    def __init__(self, n_pupil: int, pixel_m: float, band: ControllableBand, frozen_fraction: float,
                 outer_scale_m: float, rng: np.random.Generator, decorrelation):
        self.n, self.rng, self.t_s = n_pupil, rng, None
        k = band.frequencies
        ky, kx = np.meshgrid(k, k, indexing="ij")
        half = (ky > 0) | ((ky == 0) & (kx > 0))  # one of each pair (k, -k), not k = 0
        self.ky, self.kx = ky[half], kx[half]
        kr = np.hypot(self.ky, self.kx)
        variance = (1.0 - frozen_fraction) * von_karman_psd(kr, 1.0, outer_scale_m) * band.step ** 2  # rad^2
        cn2, self.tau_s = decorrelation(kr)  # (groups, 1), (groups, modes)
        # c = sigma (z1 + i z2) / sqrt(2), z standard normal: the pair (k, -k) then has 2 var(k)
        self.sigma = (np.sqrt(variance * cn2 / 2) * R0_WAVELENGTH_M / (2 * np.pi)).astype(np.float32)
        self.state = self._normal() * self.sigma  # stationary start
        y = np.arange(n_pupil) * pixel_m
        rows, cols = np.unique(self.ky), np.unique(self.kx)
        self._ey = (2 * np.exp(2j * np.pi * np.outer(y, rows))).astype(np.complex64)
        self._ex = np.exp(2j * np.pi * np.outer(y, cols)).astype(np.complex64).T.copy()
        self._row, self._col = np.searchsorted(rows, self.ky), np.searchsorted(cols, self.kx)
        self._coeffs = np.zeros((rows.size, cols.size), dtype=np.complex64)
        self._decay_dt, self._decay, self._kick = None, None, None

    def _normal(self) -> np.ndarray:
        """Complex normal deviates z1 + i z2 (z standard normal, float32), one per state entry."""
        z = self.rng.standard_normal((2,) + self.sigma.shape, dtype=np.float32)
        return z[0] + 1j * z[1]

    def advance(self, t_s: float) -> None:
        """Evolve every mode from the last time to ``t_s`` (exact AR(1) over any step)."""
        if self.t_s is not None:
            dt = t_s - self.t_s
            if dt < 0:
                raise ValueError("the evolving turbulence only moves forward in time")
            if dt > 0:
                if dt != self._decay_dt:
                    a = np.exp(-dt / self.tau_s)
                    self._decay_dt = dt
                    self._decay, self._kick = a.astype(np.float32), (np.sqrt(1 - a * a) * self.sigma).astype(np.float32)
                self.state = self._decay * self.state + self._kick * self._normal()
        self.t_s = t_s

    def opd_m(self, t_s: float) -> np.ndarray:
        """The evolving OPD (m, r0 = 1 m) on the (n, n) pupil pixels at ``t_s``."""
        self.advance(t_s)
        self._coeffs[self._row, self._col] = self.state.sum(axis=0)
        return (self._ey @ self._coeffs @ self._ex).real.astype(np.float64)


class SeeingSeries:
    """r0 at 500 nm (m) against time: a constant, or a DIMM-like series linearly interpolated
    (held constant before the first and after the last sample)."""

    def __init__(self, r0_m: float | list[list[float]]):
        if isinstance(r0_m, list):
            arr = np.asarray(r0_m, dtype=float)
            self.times_s, self.values_m = arr[:, 0], arr[:, 1]
        else:
            self.times_s, self.values_m = np.array([0.0]), np.array([float(r0_m)])

    def __call__(self, t_s: float) -> float:
        return float(np.interp(t_s, self.times_s, self.values_m))


def seeing_arcsec(r0_m: float) -> float:
    """Seeing FWHM at 500 nm (arcsec): 0.98 lambda / r0."""
    return float(np.rad2deg(0.98 * R0_WAVELENGTH_M / r0_m) * 3600)


class Atmosphere:
    """The turbulence above the telescope: frozen flow plus evolution of every layer, OPD in
    metres on the (n, n) pupil grid, scaled to r0(t) at each time. ``control_limit_per_m`` is the
    DM's Nyquist frequency 1 / (2 pitch) (cycles per m), the edge of the controllable band."""

    repeats_after_s = None
    """The turbulence never repeats (recorded as null in summary.json)."""

    def __init__(self, cfg: AtmosphereConfig, n_pupil: int, pupil_diameter_m: float, rng: np.random.Generator,
                 control_limit_per_m: float):
        self.cfg = cfg
        self.n = n_pupil
        self.seeing = SeeingSeries(cfg.r0_m)
        pixel_m = pupil_diameter_m / n_pupil
        self.specs = layer_specs(cfg)
        f = cfg.frozen_fraction
        band = ControllableBand(control_limit_per_m, 1.0 / (2 * n_pupil * pixel_m))
        frozen_share = None if f == 1.0 else (lambda fy, fx: np.where(band.contains(fy, fx), f, 1.0))
        root = tuple(int(x) for x in rng.integers(0, 2 ** 63, size=2))
        self.layers = [FrozenLayer(s, n_pupil, pixel_m, cfg.outer_scale_m, frozen_share, root + (i,))
                       for i, s in enumerate(self.specs)]
        self.tau0_s = coherence_time_s(self.specs, float(self.seeing.values_m[0]))
        decorrelation = decorrelation_times(cfg, self.specs, self.tau0_s, control_limit_per_m)
        self.evolving = None if f == 1.0 else EvolvingTurbulence(
            n_pupil, pixel_m, band, f, cfg.outer_scale_m, np.random.default_rng(root + (99,)), decorrelation)
        self._weights = np.array([np.sqrt(s.cn2_fraction) for s in self.specs])
        self._period = np.array([layer.period_s for layer in self.layers])
        m = 2 * len(self.layers)
        self._geometry = (np.zeros(m, np.int64), np.zeros(m, np.int64), np.zeros(m), np.zeros(m), np.zeros(m),
                          np.zeros(len(self.layers), np.int64))  # row0, col0, frac_row, frac_col, weight, j
        self._velocity = np.array([layer.velocity_px_per_s for layer in self.layers])  # (layers, 2)
        self._slot_of = np.zeros(len(self.layers), dtype=np.int64)  # screen index held in each slot 0
        self._slots = List([layer.screen(j) for layer in self.layers for j in (0, 1)])  # for the kernel
        self._shapes = np.array([layer.shape for layer in self.layers for _ in (0, 1)])

    def __deepcopy__(self, memo):
        """A copy with the same future (the paired protocol forks the sky): the evolving part's
        state and random stream are copied; the frozen screens, never written, are shared."""
        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        for layer in self.layers:
            for screen in layer._screens.values():
                memo[id(screen)] = screen
        for key, value in self.__dict__.items():
            if key != "_slots":
                setattr(new, key, copy.deepcopy(value, memo))
        new._slots = List([screen for screen in self._slots])
        return new

    def frozen_opd_m(self, t_s: float) -> np.ndarray:
        """The frozen-flow OPD (m, r0 = 1 m) at ``t_s``, every screen in one kernel call (the
        weights and offsets of :meth:`FrozenLayer.active`, for all layers at once)."""
        g = self._geometry
        frozen_geometry(t_s, self._period, self._velocity, self._weights, self._shapes, FADE_FRACTION, *g)
        j = g[-1]
        if not np.array_equal(j, self._slot_of):  # a layer moved on to its next screen
            for i in np.flatnonzero(j != self._slot_of):
                layer = self.layers[i]
                self._slots[2 * i], self._slots[2 * i + 1] = layer.screen(int(j[i])), layer.screen(int(j[i]) + 1)
                self._slot_of[i] = j[i]
        total = np.zeros((self.n, self.n))
        add_layers(self._slots, *g[:-1], total)
        return total

    def opd_m(self, t_s: float) -> np.ndarray:
        """Turbulent OPD (m), shape (n, n), at time ``t_s`` (s; non-decreasing from call to call)."""
        total = self.frozen_opd_m(t_s)
        if self.evolving is not None:
            total += self.evolving.opd_m(t_s)
        return total * self.seeing(t_s) ** (-5.0 / 6.0)
