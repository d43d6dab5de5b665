"""Turbulence that never repeats: frozen flow plus an evolving ("boiling") part, von Karman.

The KAON 303 seven-layer profile or a single layer. Each layer's phase power is split:

- **Frozen flow** (``frozen_fraction`` f of the power in the controllable band, default 0, and
  all of it outside): the layer moves with its wind, unchanged.
- **Evolving** (1 - f of the power in the controllable band, the DM's Fourier square
  ``|f_x|, |f_y| <= 1 / (2 pitch)``): each spatial Fourier mode k is a first-order autoregressive
  process, ``c_k(t + dt) = a_k c_k(t) + sqrt(1 - a_k^2) n_k``, ``a_k = exp(-dt / tau_k)``
  (Srinath et al. 2015, Opt. Express 23, 33335). Three models (``atmosphere.evolution``):

  - ``"translating"`` (default): Srinath et al.'s model whole, each layer's modes also moving
    with its wind, ``a_k -> a_k exp(-2 pi i k.v dt)``: every layer translates and boils on top of
    it, on the time scale of turbulent eddies, ``tau_k = boiling_time_s (|k| / k_c)^(-2/3)``,
    ``k_c = 1 / (2 pitch)`` the DM's cutoff, the Kolmogorov scaling of an eddy's turnover time
    with its size (tau ~ l^(2/3) eps^(-1/3)); ``boiling_time_s`` (1 s at the cutoff) is a
    labelled choice with its range in docs/SOURCES.md, bounded below by the 1-10 ms over which
    frozen flow is accurate (Schoeck & Spillar 2000). Measured as Poyneer, van Dam & Veran (2009)
    measure Keck's telemetry (the power in each mode's wind peaks), the quickstart's sky holds
    0.26 (their 0.2-0.4; docs/SCIENCE.md). The site's coherence time is set by the translation,
    as a MASS sees it.
  - ``"slow"`` (the default before): the same boiling in place, not moving; only the frozen share
    translates (f = 0.3 then, which measures 0.12 their way: below Keck's range).
  - ``"wind_matched_ar1"`` (the model of earlier versions, kept to reproduce their results): in
    place, decorrelating over the site's coherence time tau0 (0.314 r0 / v_eff) exactly as much
    as the layer's frozen flow would, ``exp(-tau0 / tau_k) = J0(2 pi |k| v tau0)``, i.e.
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

**Frozen screens move exactly, or within 0.5 % in power, at every spatial frequency.** A layer's
frozen part is split in two at ``|f_x|, |f_y| = (k_c + 1/2) / (2 n)`` cycles per pixel, the cell
edge of the (2 n)-periodic grid nearest below 1/8 cycle per pixel (19.5/160: the DM's controllable
square exactly on the reference 80-px pupil):

- **low orders** (inside the square, tip/tilt included): the big screens above, stored as cubic
  B-spline coefficients (the screen's spectrum divided by ``B(f_y) B(f_x)``,
  ``B(f) = (2 + cos 2 pi f) / 3``, when it is drawn) and sampled with the 4-tap B-spline weights
  of the fractional offset (eight weighted array slices per screen): cardinal cubic-spline
  interpolation, exact at integer offsets, within 0.41 % in power at every offset up to the
  square's corner (0.21 % on its sides, 0.02 % at half its size); the Catmull-Rom kernel of
  earlier versions lost 3.0 % at that corner;
- **high orders** (outside the square, up to the pupil grid's Nyquist frequency): a chain of
  small periodic tiles of 2 n x 2 n px per layer, held as half spectra (Nyquist row and column
  zeroed, so every translate of a tile is real), translated exactly by a phase ramp
  ``exp(2 pi i f.s)``; every layer's one or two active tiles are summed in Fourier space and
  the frame costs ONE inverse real FFT of 2 n x 2 n (FFTW when installed). Tile k of layer l is
  drawn from its own seed (the atmosphere's seed, l, 1, k), chained and cross-faded like the big
  screens (cos/sin over the last quarter of its time), and travels n px along the wind's faster
  axis while in use, so the pupil never sees a tile's content twice; a tile lives for about one
  pupil crossing (0.19-0.82 s on the quickstart sky), so the high orders stay frozen flow over
  the 1-10 ms where frozen flow is accurate.

The two parts partition the spectrum (the square is a union of cells of the tiles' grid, which
is the evolving part's), so the sum keeps the von Karman statistics. The Catmull-Rom kernel
used before for the whole spectrum lost, on the diagonal at a half-pixel offset, 3 % of the
power at the DM's cutoff, 39 % at 20 lambda/D and 96 % at 32 lambda/D, and the loss changed
with the offset, so the power beyond the DM (which aliases into the pyramid WFS) flickered at
the rate the wind crosses pixels (tested: moved against unmoved screens, radial power spectra up
to Nyquist; docs/SOURCES.md). On the quickstart sky (7 layers, winds doubled, 80 px,
single-threaded, medians of 8 interleaved runs of 3000 frames on a shared 2-core machine) the
frozen part costs 0.40 ms per frame against 0.21 ms with the Catmull-Rom kernel alone, and
``Atmosphere.opd_m`` 0.56 ms against 0.33 ms; a big screen is drawn twice as fast as before (its
colouring is computed once per layer), a tile in ~1 ms (no transform: its half spectrum is drawn
directly).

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

from . import fft
from ._kernels import add_layers, add_tiles, frozen_geometry, pack_complex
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

SPLIT_CYCLES_PER_PX = 0.125
"""The big screens hold the frequencies below about this (cycles per px), the tiles those above:
the split is the cell edge of the tiles' grid nearest below it (module docstring)."""

TILE_STREAM = 1
"""Tile k of a layer is drawn from the seed (the layer's seed, TILE_STREAM, k), its screen j from
(the layer's seed, j)."""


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
    """The layers of ``cfg``: KAON 303, one ground layer or the custom ``layers``, speeds scaled by
    ``wind_speed_scale``, Cn2 shares normalised to 1."""
    if cfg.profile == "custom":
        total = sum(lay.cn2_fraction for lay in cfg.layers)
        return [LayerSpec(lay.altitude_m, lay.cn2_fraction / total, lay.speed_mps * cfg.wind_speed_scale,
                          lay.direction_deg) for lay in cfg.layers]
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
    ``power_scale(fy, fx)`` (cycles per m, broadcast) multiplies the PSD (e.g. the frozen share,
    a band of frequencies, or the square of a real even filter such as the B-spline prefilter)."""
    return coloured_screen(phase_screen_amplitude(shape, pixel_m, r0_m, outer_scale_m, power_scale), rng)


def coloured_screen(amplitude: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The screen of :func:`make_phase_screen` for its colouring ``amplitude``
    (:func:`phase_screen_amplitude`): Re fft2(a z), z complex white noise."""
    noise = rng.standard_normal(amplitude.shape) + 1j * rng.standard_normal(amplitude.shape)
    return scipy.fft.fft2(noise * amplitude).real


def phase_screen_amplitude(shape: tuple[int, int], pixel_m: float, r0_m: float, outer_scale_m: float,
                           power_scale=None) -> np.ndarray:
    """The colouring of :func:`make_phase_screen`'s noise, sqrt(PSD df_x df_y), 0 at f = 0."""
    ny, nx = shape
    fy = scipy.fft.fftfreq(ny, pixel_m)[:, None]
    fx = scipy.fft.fftfreq(nx, pixel_m)[None, :]
    f = np.hypot(fy, fx)
    psd = von_karman_psd(np.where(f > 0, f, 1.0), r0_m, outer_scale_m)
    if power_scale is not None:
        psd = psd * power_scale(fy, fx)
    amplitude = np.sqrt(psd / (ny * nx * pixel_m ** 2))
    amplitude[0, 0] = 0.0
    return amplitude


def phase_screen_half_spectrum(amplitude: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``rfft2`` of the screen :func:`make_phase_screen` draws with this ``amplitude`` (even:
    a(-k) = a(k)) from this ``rng``, without a transform: the screen is Re(Y), Y = fft2(a z),
    so its spectrum is ``(N / 2) a_k (z_{-k} + conj z_k)``, N the number of pixels."""
    ny, nx = amplitude.shape
    noise = rng.standard_normal((ny, nx)) + 1j * rng.standard_normal((ny, nx))
    half = nx // 2 + 1
    mirrored = noise[(-np.arange(ny)) % ny][:, (-np.arange(half)) % nx]  # z_{-k} on the half plane
    return 0.5 * ny * nx * amplitude[:, :half] * (mirrored + np.conj(noise[:, :half]))


def cubic_weights(frac: float) -> np.ndarray:
    """Catmull-Rom (Keys, a = -1/2) weights of the samples at offsets -1, 0, 1, 2 for a point at
    fractional position ``frac`` in [0, 1): the kernel earlier versions moved whole screens with
    (kept for the tests that show what it lost)."""
    f2, f3 = frac * frac, frac * frac * frac
    return 0.5 * np.array([-f3 + 2 * f2 - frac, 3 * f3 - 5 * f2 + 2, -3 * f3 + 4 * f2 + frac, f3 - f2])


def bspline_weights(frac: float) -> np.ndarray:
    """Cubic B-spline weights of the coefficients at offsets -1, 0, 1, 2 for a point at fractional
    position ``frac`` in [0, 1) (the samples must be B-spline coefficients: :func:`bspline_prefilter`)."""
    g, f2, f3 = 1.0 - frac, frac * frac, frac * frac * frac
    return np.array([g * g * g, 3 * f3 - 6 * f2 + 4, -3 * f3 + 3 * f2 + 3 * frac + 1, f3]) / 6.0


def bspline_prefilter(fy_px, fx_px):
    """The cubic B-spline prefilter ``1 / (B(f_y) B(f_x))``, ``B(f) = (2 + cos 2 pi f) / 3`` (f in
    cycles per px): a periodic screen whose spectrum is multiplied by it holds the coefficients
    whose B-spline passes through the screen's samples (cardinal cubic-spline interpolation)."""
    b = lambda f: (2.0 + np.cos(2 * np.pi * f)) / 3.0
    return 1.0 / (b(fy_px) * b(fx_px))


def split_edge_per_px(tile_size: int) -> float:
    """The edge (cycles per px) of the square that the big screens hold: the edge
    ``(k + 1/2) / tile_size`` of the tiles' frequency cells nearest below SPLIT_CYCLES_PER_PX."""
    return (np.floor(tile_size * SPLIT_CYCLES_PER_PX - 0.5) + 0.5) / tile_size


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
    """One layer's frozen flow: a chain of independent periodic OPD screens (m, r0 = 1 m) holding
    the low orders and a chain of small periodic tiles holding the high orders (module
    docstring), each moved by the wind and cross-faded into the next, so the pupil never sees a
    screen or a tile twice.

    Screen j is the main one during [j P, (j + 1) P) and fades in over the last FADE_FRACTION of
    the period before it; it is sampled at the offset ``-v (t - b_j)`` (pixels) from its birth
    ``b_j = (j - FADE_FRACTION) P``. ``P`` makes a screen's travel twice its short side along the
    faster axis of the wind; its sides hold that travel plus the pupil. The tiles (2 n px a side)
    follow the same rule with their own period, which makes a tile's travel while in use
    (1 + FADE_FRACTION of it) its side minus the pupil along the faster axis."""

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
        self.tile_size = 2 * n_pupil
        self.tile_period_s = (self.tile_size - n_pupil) / ((1 + FADE_FRACTION) * fastest) if fastest > 0 else np.inf
        self.split_per_px = split_edge_per_px(self.tile_size)
        self._screens: dict[int, np.ndarray] = {}
        self._tiles: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._screen_amplitude, self._tile_amplitude = None, None  # the same for every screen, tile: computed once

    def _low(self, fy, fx):
        """True inside the square the big screens hold (fy, fx in cycles per m)."""
        edge = self.split_per_px / self.pixel_m
        return (np.abs(fy) < edge) & (np.abs(fx) < edge)

    def _scaled(self, fy, fx, band):
        return band if self.power_scale is None else band * self.power_scale(fy, fx)

    def _screen_power(self, fy, fx):
        """The big screens' PSD factor: the low square, the frozen share, the B-spline prefilter."""
        prefilter = bspline_prefilter(fy * self.pixel_m, fx * self.pixel_m)
        return self._scaled(fy, fx, np.where(self._low(fy, fx), prefilter ** 2, 0.0))

    def _tile_power(self, fy, fx):
        """The tiles' PSD factor: outside the low square, the frozen share, no Nyquist row or column."""
        nyquist = 0.5 / self.pixel_m
        keep = ~self._low(fy, fx) & ~np.isclose(np.abs(fy), nyquist) & ~np.isclose(np.abs(fx), nyquist)
        return self._scaled(fy, fx, keep.astype(float))

    def screen(self, j: int) -> np.ndarray:
        """Screen j (float32 B-spline coefficients of the low-order OPD, m at r0 = 1 m), drawn
        from its own seed."""
        if j not in self._screens:
            for old in [i for i in self._screens if i < j - 1]:
                del self._screens[old]
            if self._screen_amplitude is None:
                self._screen_amplitude = phase_screen_amplitude(self.shape, self.pixel_m, 1.0, self.outer_scale_m,
                                                                self._screen_power).astype(np.float32)
            rng = np.random.default_rng(np.random.SeedSequence(self.seed + (j,)))
            phase = coloured_screen(self._screen_amplitude, rng)
            self._screens[j] = (phase * R0_WAVELENGTH_M / (2 * np.pi)).astype(np.float32)
        return self._screens[j]

    def tile(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Tile k: the real and imaginary parts (float32, (2 n, n + 1), ``rfft2`` layout) of the
        half spectrum of its high-order OPD (m at r0 = 1 m), drawn from its own seed."""
        if k not in self._tiles:
            for old in [i for i in self._tiles if i < k - 1]:
                del self._tiles[old]
            if self._tile_amplitude is None:
                self._tile_amplitude = phase_screen_amplitude((self.tile_size, self.tile_size), self.pixel_m, 1.0,
                                                              self.outer_scale_m, self._tile_power)
            rng = np.random.default_rng(np.random.SeedSequence(self.seed + (TILE_STREAM, k)))
            # the rfft2 of make_phase_screen's draw from that seed, Nyquist row and column 0
            spectrum = phase_screen_half_spectrum(self._tile_amplitude, rng) * (R0_WAVELENGTH_M / (2 * np.pi))
            self._tiles[k] = (np.ascontiguousarray(spectrum.real, dtype=np.float32),
                              np.ascontiguousarray(spectrum.imag, dtype=np.float32))
        return self._tiles[k]

    def _chain(self, t_s: float, period_s: float) -> list[tuple[int, float, np.ndarray]]:
        if not np.isfinite(period_s):
            return [(0, 1.0, np.zeros(2))]
        p = period_s
        j = int(np.floor(t_s / p))
        u = (t_s - (j + 1 - FADE_FRACTION) * p) / (FADE_FRACTION * p)
        pairs = [(j, 1.0)] if u < 0 else [(j, np.cos(0.5 * np.pi * u)), (j + 1, np.sin(0.5 * np.pi * u))]
        return [(i, w, -self.velocity_px_per_s * (t_s - (i - FADE_FRACTION) * p)) for i, w in pairs]

    def active(self, t_s: float) -> list[tuple[int, float, np.ndarray]]:
        """The screens seen at ``t_s``: (index j, weight, sampling offset (rows, cols) in px)."""
        return self._chain(t_s, self.period_s)

    def active_tiles(self, t_s: float) -> list[tuple[int, float, np.ndarray]]:
        """The tiles seen at ``t_s``: (index k, weight, sampling offset (rows, cols) in px)."""
        return self._chain(t_s, self.tile_period_s)

    def moved(self, j: int, k: int, offset_px: np.ndarray) -> np.ndarray:
        """Screen j plus tile k (the whole spectrum), the (n, n) block at the sub-pixel offset."""
        return shifted(self.screen(j), offset_px, self.n) + fourier_shifted(self.tile(k), offset_px, self.n)

    def opd_m(self, t_s: float) -> np.ndarray:
        """OPD (m, r0 = 1 m) on the (n, n) pupil pixels at ``t_s`` (plain numpy, screen by screen
        and tile by tile: the reference of the fused kernels of :meth:`Atmosphere.opd_m`)."""
        total = np.zeros((self.n, self.n))
        for j, weight, offset in self.active(t_s):
            total += weight * shifted(self.screen(j), offset, self.n)
        for k, weight, offset in self.active_tiles(t_s):
            total += weight * fourier_shifted(self.tile(k), offset, self.n)
        return total


def shifted(screen: np.ndarray, offset_px: np.ndarray, n: int, weights=bspline_weights) -> np.ndarray:
    """The (n, n) block of the periodic ``screen`` starting at the sub-pixel ``offset_px`` (rows,
    cols), separable 4-tap convolution with ``weights`` (:func:`bspline_weights`: ``screen``
    holds B-spline coefficients; :func:`cubic_weights`: the Catmull-Rom kernel of earlier
    versions, on the samples themselves)."""
    start = np.floor(offset_px).astype(int)
    frac = offset_px - start
    ny, nx = screen.shape
    block = screen[np.ix_(np.arange(start[0] - 1, start[0] + n + 2) % ny, np.arange(start[1] - 1, start[1] + n + 2) % nx)]
    wx, wy = weights(frac[1]), weights(frac[0])
    along_x = sum(wx[i] * block[:, i:i + n] for i in range(4))
    return sum(wy[i] * along_x[i:i + n] for i in range(4))


def fourier_shifted(tile: tuple[np.ndarray, np.ndarray], offset_px: np.ndarray, n: int) -> np.ndarray:
    """The (n, n) block starting at the sub-pixel ``offset_px`` (rows, cols) of the periodic tile
    whose half spectrum is ``tile`` (real part, imaginary part): translated exactly, by the
    phase ramp ``exp(2 pi i f.s)`` (plain numpy, the reference of ``add_tiles``)."""
    re, im = tile
    size = re.shape[0]
    fy, fx = scipy.fft.fftfreq(size)[:, None], scipy.fft.rfftfreq(size)[None, :]
    ramp = np.exp(2j * np.pi * (fy * offset_px[0] + fx * offset_px[1]))
    return scipy.fft.irfft2((re + 1j * im.astype(float)) * ramp, s=(size, size))[:n, :n]


class TileTransform:
    """The frame's sum of translated tile spectra and its one inverse real FFT (FFTW when
    installed, planned once with FFTW_ESTIMATE as :mod:`e2e.fft` plans, scipy.fft otherwise).
    It holds nothing from one frame to the next, so a copy is a new one."""

    def __init__(self, size: int):
        self.size = size
        half = (size, size // 2 + 1)
        self.re, self.im = np.zeros(half, np.float32), np.zeros(half, np.float32)
        self.spectrum = fft.empty(half, np.complex64)
        self.field = fft.empty((size, size), np.float32)
        self._plan = None
        if fft.HAVE_FFTW:  # pragma: no cover - depends on the environment
            self._plan = fft.pyfftw.FFTW(self.spectrum, self.field, axes=(0, 1), direction="FFTW_BACKWARD",
                                         flags=("FFTW_ESTIMATE",), threads=1)

    def __deepcopy__(self, memo):
        new = TileTransform(self.size)
        memo[id(self)] = new
        return new

    def __call__(self, tiles_re, tiles_im, row0, col0, frac_row, frac_col, weight) -> np.ndarray:
        """The (size, size) field: the sum of the weighted tiles at their offsets."""
        self.re.fill(0.0)
        self.im.fill(0.0)
        add_tiles(tiles_re, tiles_im, row0, col0, frac_row, frac_col, weight, self.re, self.im)
        if self._plan is not None:  # pragma: no cover - depends on the environment
            pack_complex(self.re, self.im, 1.0 / self.size ** 2, self.spectrum)  # FFTW does not normalise
            self._plan.execute()
        else:
            pack_complex(self.re, self.im, 1.0, self.spectrum)
            self.field[...] = scipy.fft.irfft2(self.spectrum, s=(self.size, self.size))
        return self.field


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


def translating_boiling_times_s(specs: list[LayerSpec], boiling_time_s: float, cutoff_per_m: float):
    """The ``"translating"`` decorrelation times: one group per layer (its Cn2 share), each
    boiling as ``"slow"`` does; the layers' winds move them (:func:`group_velocities_mps`)."""
    cn2 = np.array([s.cn2_fraction for s in specs])[:, None]

    def times(kr: np.ndarray):
        tau = boiling_time_s * (kr / cutoff_per_m) ** BOILING_EXPONENT
        return cn2, np.repeat(tau[None, :], len(specs), axis=0)
    return times


def decorrelation_times(cfg: AtmosphereConfig, specs: list[LayerSpec], tau0_s: float, cutoff_per_m: float):
    """The evolving part's decorrelation times of ``cfg.evolution`` (a function of |k|, cycles
    per m, giving (Cn2 weight (groups, 1), tau_k (groups, modes)))."""
    if cfg.evolution == "slow":
        return slow_boiling_times_s(cfg.boiling_time_s, cutoff_per_m)
    if cfg.evolution == "translating":
        return translating_boiling_times_s(specs, cfg.boiling_time_s, cutoff_per_m)
    return wind_matched_times_s(specs, tau0_s)


def group_velocities_mps(cfg: AtmosphereConfig, specs: list[LayerSpec]) -> np.ndarray | None:
    """Velocity (vx, vy) in m/s of each group of :func:`decorrelation_times` (the layers' winds
    for ``"translating"``), or None where the evolving part stays in place."""
    return np.array([s.velocity_mps for s in specs]) if cfg.evolution == "translating" else None


class EvolvingTurbulence:
    """The evolving share (1 - f) of every layer's power in the controllable band: per Fourier
    mode k of a grid of period twice the pupil, an AR(1) with decorrelation time tau_k
    given by ``decorrelation`` (:func:`translating_boiling_times_s`, :func:`slow_boiling_times_s`
    or :func:`wind_matched_times_s`), moving with ``velocity_mps`` where it is given;
    OPD in m at r0 = 1 m (500 nm).

    The field is real, so one mode of each pair (k, -k) is kept (``2 Re sum c_k exp(2 pi i k.x)``);
    layers of the same decorrelation times form one group, whose AR(1) processes add up to one
    (the variances add), which saves random draws."""

    def __init__(self, n_pupil: int, pixel_m: float, band: ControllableBand, frozen_fraction: float,
                 outer_scale_m: float, rng: np.random.Generator, decorrelation, velocity_mps=None):
        self.n, self.rng, self.t_s = n_pupil, rng, None
        self.velocity_mps = None if velocity_mps is None else np.asarray(velocity_mps, dtype=float)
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
                    if self.velocity_mps is not None:  # each group moves with its wind: exp(-2 pi i k.v dt)
                        shift = np.outer(self.velocity_mps[:, 0], self.kx) + np.outer(self.velocity_mps[:, 1], self.ky)
                        self._decay = (a * np.exp(-2j * np.pi * shift * dt)).astype(np.complex64)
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
            n_pupil, pixel_m, band, f, cfg.outer_scale_m, np.random.default_rng(root + (99,)), decorrelation,
            group_velocities_mps(cfg, self.specs))
        self._weights = np.array([np.sqrt(s.cn2_fraction) for s in self.specs])
        self._period = np.array([layer.period_s for layer in self.layers])
        m = 2 * len(self.layers)
        self._geometry = (np.zeros(m, np.int64), np.zeros(m, np.int64), np.zeros(m), np.zeros(m), np.zeros(m),
                          np.zeros(len(self.layers), np.int64))  # row0, col0, frac_row, frac_col, weight, j
        self._velocity = np.array([layer.velocity_px_per_s for layer in self.layers])  # (layers, 2)
        self._slot_of = np.zeros(len(self.layers), dtype=np.int64)  # screen index held in each slot 0
        self._slots = List([layer.screen(j) for layer in self.layers for j in (0, 1)])  # for the kernel
        self._shapes = np.array([layer.shape for layer in self.layers for _ in (0, 1)])
        self._tile_period = np.array([layer.tile_period_s for layer in self.layers])
        self._tile_geometry = tuple(np.zeros_like(a) for a in self._geometry)
        self._tile_of = np.zeros(len(self.layers), dtype=np.int64)  # tile index held in each slot 0
        tiles = [layer.tile(k) for layer in self.layers for k in (0, 1)]
        self._tiles_re, self._tiles_im = List([t[0] for t in tiles]), List([t[1] for t in tiles])
        self._tile_shapes = np.full((m, 2), 2 * n_pupil, dtype=np.int64)
        self._tile_transform = TileTransform(2 * n_pupil)

    def __deepcopy__(self, memo):
        """A copy with the same future (the paired protocol forks the sky): the evolving part's
        state and random stream are copied; the frozen screens, never written, are shared."""
        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        for layer in self.layers:
            shared = [*layer._screens.values(), *(a for tile in layer._tiles.values() for a in tile),
                      layer._screen_amplitude, layer._tile_amplitude]  # never written
            for array in shared:
                memo[id(array)] = array
            for tile in layer._tiles.values():
                memo[id(tile)] = tile
        typed = ("_slots", "_tiles_re", "_tiles_im")  # numba lists of shared screens: rebuilt
        for key, value in self.__dict__.items():
            if key not in typed:
                setattr(new, key, copy.deepcopy(value, memo))
        for key in typed:
            setattr(new, key, List([array for array in getattr(self, key)]))
        return new

    @staticmethod
    def _refill(held: np.ndarray, wanted: np.ndarray, fetch, *slots) -> None:
        """Slots 2i and 2i + 1 of each list in ``slots`` hold items ``held[i]`` and ``held[i] + 1``
        of layer i (``fetch(i, j)``: one array per list); refill those of the layers that moved
        on to ``wanted`` (a screen or tile index per layer)."""
        if np.array_equal(wanted, held):
            return
        for i in np.flatnonzero(wanted != held):
            for s in (0, 1):
                for lst, array in zip(slots, fetch(i, int(wanted[i]) + s)):
                    lst[2 * i + s] = array
            held[i] = wanted[i]

    def frozen_opd_m(self, t_s: float) -> np.ndarray:
        """The frozen-flow OPD (m, r0 = 1 m) at ``t_s``: every screen in one kernel call, every
        tile in one sum of spectra and one inverse FFT (the weights and offsets of
        :meth:`FrozenLayer.active` and :meth:`FrozenLayer.active_tiles`, for all layers at once)."""
        g = self._geometry
        frozen_geometry(t_s, self._period, self._velocity, self._weights, self._shapes, FADE_FRACTION, *g)
        self._refill(self._slot_of, g[-1], lambda i, j: (self.layers[i].screen(j),), self._slots)
        h = self._tile_geometry
        frozen_geometry(t_s, self._tile_period, self._velocity, self._weights, self._tile_shapes, FADE_FRACTION, *h)
        self._refill(self._tile_of, h[-1], lambda i, j: self.layers[i].tile(j), self._tiles_re, self._tiles_im)
        total = np.zeros((self.n, self.n))
        add_layers(self._slots, *g[:-1], total)
        total += self._tile_transform(self._tiles_re, self._tiles_im, *h[:-1])[:self.n, :self.n]
        return total

    def opd_m(self, t_s: float) -> np.ndarray:
        """Turbulent OPD (m), shape (n, n), at time ``t_s`` (s; non-decreasing from call to call)."""
        total = self.frozen_opd_m(t_s)
        if self.evolving is not None:
            total += self.evolving.opd_m(t_s)
        return total * self.seeing(t_s) ** (-5.0 / 6.0)
