"""Frozen-flow turbulence: the KAON 303 seven-layer profile or a single layer, von Karman spectrum.

Each layer is a periodic FFT phase screen (von Karman PSD, Eq. ``von_karman_psd``) sampled at the
pupil pixel pitch and translated past the pupil by its wind. Sub-pixel translations use a
separable cubic-convolution (Keys / Catmull-Rom) kernel: every pupil pixel shares the same
fractional offset, so a frame costs eight weighted array slices per layer. The cubic kernel
keeps the power at the DM's control radius (10 cycles per pupil, 1/8 cycle per pixel at 80 px)
within 2 % at the worst offset, where bilinear interpolation would lose 15 %.

The screen is long enough for the wind to carry it past the pupil for the whole run (capped at
``screen_max_pixels``; beyond that the turbulence repeats). Its short side spans at least three
outer scales so the low orders (tip/tilt) keep their von Karman variance.

All screens are drawn at r0 = 1 m at 500 nm and scaled by ``r0(t)**(-5/6)`` each frame, so the
seeing can follow a DIMM-like time series. OPD is achromatic: metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft
from numba.typed import List

from ._kernels import add_layers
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
    if cfg.profile == "single":
        table = ((0.0, 1.0, cfg.wind_speed_mps),)
    else:
        table = KAON303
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
                      rng: np.random.Generator) -> np.ndarray:
    """Periodic von Karman phase screen (rad at the r0 wavelength), shape (ny, nx), by the FFT
    method: white complex noise coloured by sqrt(PSD df_x df_y); the mean (f = 0) is removed."""
    ny, nx = shape
    fy = scipy.fft.fftfreq(ny, pixel_m)
    fx = scipy.fft.fftfreq(nx, pixel_m)
    f = np.hypot(fy[:, None], fx[None, :])
    amplitude = np.sqrt(von_karman_psd(np.where(f > 0, f, 1.0), r0_m, outer_scale_m) / (ny * nx * pixel_m ** 2))
    amplitude[0, 0] = 0.0
    noise = rng.standard_normal((ny, nx)) + 1j * rng.standard_normal((ny, nx))
    return scipy.fft.fft2(noise * amplitude).real


def cubic_weights(frac: float) -> np.ndarray:
    """Catmull-Rom (Keys, a = -1/2) weights of the samples at offsets -1, 0, 1, 2 for a point at
    fractional position ``frac`` in [0, 1)."""
    f2, f3 = frac * frac, frac * frac * frac
    return 0.5 * np.array([-f3 + 2 * f2 - frac, 3 * f3 - 5 * f2 + 2, -3 * f3 + 4 * f2 + frac, f3 - f2])


def _screen_side(path_m: float, n_pupil: int, pixel_m: float, outer_scale_m: float, max_px: int) -> int:
    need = int(np.ceil(path_m / pixel_m)) + n_pupil + 8
    floor = max(2 * n_pupil + 8, int(np.ceil(3 * outer_scale_m / pixel_m)))
    return int(min(scipy.fft.next_fast_len(max(need, floor), real=False), max_px))


class FrozenFlowLayer:
    """One frozen-flow layer: a periodic OPD screen (m, at r0 = 1 m) translated by its wind."""

    def __init__(self, spec: LayerSpec, n_pupil: int, pixel_m: float, duration_s: float,
                 outer_scale_m: float, max_px: int, rng: np.random.Generator):
        self.spec = spec
        self.n = n_pupil
        self.pixel_m = pixel_m
        vx, vy = spec.velocity_mps
        shape = (_screen_side(abs(vy) * duration_s, n_pupil, pixel_m, outer_scale_m, max_px),
                 _screen_side(abs(vx) * duration_s, n_pupil, pixel_m, outer_scale_m, max_px))
        phase = make_phase_screen(shape, pixel_m, 1.0, outer_scale_m, rng)
        self.screen = (phase * R0_WAVELENGTH_M / (2 * np.pi)).astype(np.float32)
        self.velocity_px_per_s = np.array([vy, vx]) / pixel_m  # (rows, cols)
        self.repeats_after_s = min(
            (s / abs(v) for s, v in zip(shape, self.velocity_px_per_s) if abs(v) > 0), default=np.inf)

    def _offset(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Integer start (row, col) and fractional part of the screen position at ``t_s``: the
        screen moves by velocity x t, so the pupil samples it at -velocity x t."""
        offset = -self.velocity_px_per_s * t_s
        start = np.floor(offset).astype(int)
        return start, offset - start

    def opd_m(self, t_s: float) -> np.ndarray:
        """OPD (m, r0 = 1 m) seen by the (n, n) pupil pixels at time ``t_s`` (cubic interpolation,
        plain numpy: the reference of the fused kernel of :meth:`Atmosphere.opd_m`)."""
        start, frac = self._offset(t_s)
        ny, nx = self.screen.shape
        rows = np.arange(start[0] - 1, start[0] + self.n + 2) % ny
        cols = np.arange(start[1] - 1, start[1] + self.n + 2) % nx
        block = self.screen[np.ix_(rows, cols)]
        wx, wy = cubic_weights(frac[1]), cubic_weights(frac[0])
        n = self.n
        along_x = wx[0] * block[:, 0:n] + wx[1] * block[:, 1:n + 1] + wx[2] * block[:, 2:n + 2] + wx[3] * block[:, 3:n + 3]
        return wy[0] * along_x[0:n] + wy[1] * along_x[1:n + 1] + wy[2] * along_x[2:n + 2] + wy[3] * along_x[3:n + 3]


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

    @property
    def reference_m(self) -> float:
        return float(self.values_m[0])


def seeing_arcsec(r0_m: float) -> float:
    """Seeing FWHM at 500 nm (arcsec): 0.98 lambda / r0."""
    return float(np.rad2deg(0.98 * R0_WAVELENGTH_M / r0_m) * 3600)


class Atmosphere:
    """The turbulence above the telescope: the sum of the frozen-flow layers, OPD in metres on the
    (n, n) pupil grid, scaled to r0(t) at each time."""

    def __init__(self, cfg: AtmosphereConfig, n_pupil: int, pupil_diameter_m: float, duration_s: float,
                 rng: np.random.Generator):
        self.cfg = cfg
        self.seeing = SeeingSeries(cfg.r0_m)
        pixel_m = pupil_diameter_m / n_pupil
        self.specs = layer_specs(cfg)
        self.layers = [FrozenFlowLayer(s, n_pupil, pixel_m, duration_s, cfg.outer_scale_m,
                                       cfg.screen_max_pixels, rng) for s in self.specs]
        self._weights = np.array([np.sqrt(s.cn2_fraction) for s in self.specs])
        self._screens = List([layer.screen for layer in self.layers])  # for the one-call kernel
        self._velocities = np.array([layer.velocity_px_per_s for layer in self.layers])  # (layers, 2)
        self._shapes = np.array([layer.screen.shape for layer in self.layers])

    @property
    def repeats_after_s(self) -> float:
        """Time after which the fastest-repeating layer starts over (s)."""
        return min(layer.repeats_after_s for layer in self.layers)

    def opd_m(self, t_s: float) -> np.ndarray:
        """Turbulent OPD (m), shape (n, n), at time ``t_s`` (s)."""
        scale = self.seeing(t_s) ** (-5.0 / 6.0)
        total = np.zeros((self.layers[0].n, self.layers[0].n))
        offset = -self._velocities * t_s  # as FrozenFlowLayer._offset, for all layers at once
        start = np.floor(offset)
        frac = offset - start
        start = start.astype(np.int64) % self._shapes  # periodic screens: start inside them
        add_layers(self._screens, start[:, 0], start[:, 1], frac[:, 0], frac[:, 1], self._weights * scale, total)
        return total

    def coherence_time_s(self, t_s: float = 0.0) -> float:
        """Greenwood-style coherence time tau0 = 0.314 r0 / v_eff (s), v_eff the 5/3-moment of the winds."""
        v = np.array([s.speed_mps for s in self.specs])
        f = np.array([s.cn2_fraction for s in self.specs])
        v_eff = (np.sum(f * v ** (5 / 3))) ** (3 / 5)
        return 0.314 * self.seeing(t_s) / v_eff if v_eff > 0 else np.inf
