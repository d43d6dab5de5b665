"""Fast modulated pyramid wavefront sensor, with the optics of HCIPy's
``PyramidWavefrontSensorOptics`` + ``ModulatedPyramidWavefrontSensorOptics`` (fast method).

Optics (monochromatic, wavelength lambda): pupil field -> Fraunhofer to the focal plane ->
circular spatial filter of ``num_airy`` lambda/D -> four-sided pyramid, a phase
``-2 pi / lambda * separation / 2 * (|u_x| + |u_y|)`` (u in rad, averaged over 4 x 4 sub-pixels
as HCIPy does) -> Fraunhofer to the pupil plane, where the four pupil images sit
``separation`` apart. Modulation on a circle of radius ``modulation`` (rad) in ``num_steps``
points is done as HCIPy's fast method does: the pyramid is shifted instead of the beam, so each
step costs one mask product and one FFT.

Speed: the two Fraunhofer transforms are zero-padded FFTs of ``N = q * N_in`` points instead of
matrix Fourier transforms, all of them row passes over contiguous complex64 buffers (FFTW through
pyfftw, or ``scipy.fft``). The half-pixel-centred grids (no sample on the axis, as in HCIPy)
only add separable phase ramps, which are folded into the pass factors. The first transform
skips the zero rows of the padded pupil and leaves the focal field transposed; the pyramid
phase is separable, so the second transform is one pass along u_y per distinct m_y (7 for 12
steps) and one pass along u_x per step on the output rows that hold the pupil images.

The focal sampling q sets the period q D of the output plane, so it must leave a margin around
the four pupil images for the diffraction tails of the pyramid edges: q = 3 (config
``wfs.focal_sampling``), what HCIPy itself needs (``q >= ceil(output extent / pupil)``), keeps
the detector images within 3 % of the peak of the converged (q -> infinity) images and the
interaction-matrix columns correlated above 0.995.

Detector: the output intensity (power per pupil pixel, summed over the steps / num_steps) is
binned onto the PyWFS detector (``pixels_across_pupil``), photon noise (Poisson) and read noise
(Gaussian) are drawn, and normalised slopes are formed on the valid pixels.
"""
from __future__ import annotations

import numpy as np
import hcipy

from . import fft
from ._kernels import add_power_runs, apply_mask, multiply_rows, pupil_field
from .config.system import WFSConfig

H_BAND_PHOTONS_PER_S_M2 = 1.18e-9 * 0.29 * 1.63e-6 / (6.62607015e-34 * 2.99792458e8)
"""Photons s^-1 m^-2 of an H = 0 star over the MKO H band: F_lambda = 1.18e-9 W m^-2 um^-1
(Tokunaga & Vacca 2005), width 0.29 um, at 1.63 um."""


def fft_size(minimum: float, output_pixels: int) -> int:
    """Smallest even FFT size >= ``minimum`` and >= ``output_pixels`` made of the factors 2, 3 and 5
    (pocketfft's fastest lengths)."""
    n = max(int(np.ceil(minimum)), output_pixels)
    while True:
        m = n
        for f in (2, 3, 5):
            while m % f == 0:
                m //= f
        if m == 1 and n % 2 == 0:
            return n
        n += 1


def _zeros(shape) -> np.ndarray:
    """A zeroed complex64 FFT buffer."""
    buffer = fft.empty(shape)
    buffer[...] = 0
    return buffer


def _runs(keep: np.ndarray) -> tuple[np.ndarray, int]:
    """``keep`` as runs of consecutive indices of one length: (starts, length)."""
    breaks = np.flatnonzero(np.diff(keep) != 1) + 1
    runs = np.split(keep, breaks)
    if len({len(r) for r in runs}) != 1:
        raise ValueError("the kept rows and columns must be runs of one length (the pupil images)")
    return np.array([r[0] for r in runs], dtype=np.int64), len(runs[0])


def _average_abs(coords: np.ndarray, pixel: float, supersampling: int = 4) -> np.ndarray:
    """Mean of |x| over each pixel of width ``pixel`` centred on ``coords`` (supersampled as
    ``hcipy.evaluate_supersampled(..., 4)``)."""
    offsets = ((np.arange(supersampling) + 0.5) / supersampling - 0.5) * pixel
    return np.mean(np.abs(coords[..., None] + offsets), axis=-1)


class FastModulatedPyramid:
    """Modulated PyWFS optics on a square, regular pupil grid.

    Parameters
    ----------
    input_grid : hcipy.Grid
        Square regular pupil grid, N_in pixels of ``delta`` m; the pupil diameter is its extent.
    wavelength_m : float
        Sensing wavelength (m).
    separation_m : float
        Distance between the pupil-image centres (m), as HCIPy's ``separation``.
    modulation_rad : float
        Modulation radius (rad), e.g. ``5 * wavelength / D``.
    num_steps : int
        Points on the modulation circle.
    fft_pixels : int, optional
        Size N of the FFTs (even); default ``3 * N_in`` (q = 3).
    output_pixels : int, optional
        Side of the centred output window in input pixels (even); default N.
    num_airy : float, optional
        Radius of the focal-plane spatial filter (lambda/D); default N_in / 2 as in HCIPy.
    workers : int
        FFT threads.
    keep : array of int, optional
        Rows and columns of the output window that are needed (e.g. those of the pupil images);
        the others are returned as zero and not computed. Default all.
    """

    def __init__(self, input_grid: hcipy.Grid, wavelength_m: float, separation_m: float,
                 modulation_rad: float, num_steps: int = 12, fft_pixels: int | None = None,
                 output_pixels: int | None = None, num_airy: float | None = None, workers: int = 1,
                 keep: np.ndarray | None = None):
        shape = tuple(int(s) for s in input_grid.shape)
        if not input_grid.is_regular or shape[0] != shape[1]:
            raise ValueError("the PyWFS needs a square regular pupil grid")
        self.n_in = shape[0]
        self.delta_m = float(input_grid.delta[0])
        self.diameter_m = self.n_in * self.delta_m
        self.wavelength_m = wavelength_m
        self.separation_m = separation_m
        self.workers = workers
        n = fft_pixels or 3 * self.n_in
        if n % 2 or (n - self.n_in) % 2:
            raise ValueError(f"FFT size {n} and pupil size {self.n_in} must both be even")
        self.n_fft = n
        self.n_out = output_pixels or n
        if self.n_out > n or (n - self.n_out) % 2:
            raise ValueError("the output window must be even and fit in the FFT plane")
        self.keep = np.arange(self.n_out) if keep is None else np.asarray(keep, dtype=np.int64)
        self.num_airy = self.n_in / 2 if num_airy is None else num_airy
        self.q = n / self.n_in
        theta = np.linspace(0, 2 * np.pi, num_steps, endpoint=False)
        self.modulation_points_rad = modulation_rad * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        self.output_grid = hcipy.make_pupil_grid(self.n_out, self.n_out * self.delta_m)
        self._build_masks()
        self._build_buffers()

    def _build_masks(self) -> None:
        """Precompute the separable factors of the focal-plane masks.

        The pyramid phase -slope (|u_x + m_x| + |u_y + m_y|) of step j is a product of a y factor
        and an x factor, so the second transform is done axis by axis: a first pass along u_y per
        distinct m_y (7 for 12 steps), then a second pass along u_x per step on the output rows
        that are kept.
        """
        n, lam = self.n_fft, self.wavelength_m
        c = (n - 1) / 2
        k = np.arange(n)
        du = lam / (n * self.delta_m)  # focal pixel (rad)
        u = (k - c) * du
        pad = (n - self.n_in) // 2
        p = np.arange(self.n_in) + pad
        ramp_in = np.exp(2j * np.pi * c * p / n)  # input pre-ramp of the first FFT
        self._ramp_in = (ramp_in[:, None] * ramp_in[None, :]).astype(np.complex64)
        self._pad = pad
        # the post-ramp of the first FFT x the pre-ramp of the second, ramp(u_x) ramp(u_y), is
        # separable: its factors go into the pass factors below, and the circular spatial filter
        # is applied once to the focal field
        ramp_f = np.exp(4j * np.pi * c * k / n)
        radius = self.num_airy * lam / self.diameter_m
        self._spatial_filter = ((u[:, None] ** 2 + u[None, :] ** 2) <= radius ** 2).astype(np.float32)
        slope = 2 * np.pi / lam * self.separation_m / 2
        my = np.round(self.modulation_points_rad[:, 1] / du, 9) * du
        self._my_values, self._step_my = np.unique(my, return_inverse=True)
        self._y_factors = (ramp_f[None, :] * np.exp(-1j * slope * _average_abs(
            u[None, :] + self._my_values[:, None], du))).astype(np.complex64)  # (distinct m_y, n): along u_y
        mx = self.modulation_points_rad[:, 0]
        x_factors = (ramp_f[None, :] * np.exp(-1j * slope * _average_abs(
            u[None, :] + mx[:, None], du))).astype(np.complex64)  # (steps, n): along u_x
        self._x_factors_by_my = [x_factors[self._step_my == a] for a in range(len(self._my_values))]
        self._norm = np.float32(1.0 / (float(n) ** 4 * len(mx)))
        starts, self._run = _runs(self.keep)
        self._starts_fft = (n - self.n_out) // 2 + starts  # kept runs in the FFT plane

    def _build_buffers(self) -> None:
        """The transforms, all along rows (contiguous): (1) the pupil rows -> A[y, u_x];
        (2) A transposed, zero-padded -> the focal field transposed, F[u_x, u_y]; (3) the first
        pass along u_y per distinct m_y -> G[u_x, y'], whose kept rows y' are transposed;
        (4) the second pass along u_x per step -> the output O[y', x'] on the kept rows."""
        n, n_in, nk = self.n_fft, self.n_in, len(self.keep)
        sl = slice(self._pad, self._pad + n_in)
        self._rows_in, self._rows_out = _zeros((n_in, n)), fft.empty((n_in, n))
        self._pupil_view = self._rows_in[:, sl]  # written each frame; zero outside the pupil
        self._focal_in, self._focal = _zeros((n, n)), fft.empty((n, n))
        # out-of-place transforms: in place, FFTW's estimated plans are much slower
        self._first_in, self._first_out = fft.empty((n, n)), fft.empty((n, n))
        self._g = np.empty((nk, n), dtype=np.complex64)  # the first pass's kept rows, transposed
        run = self._run
        self._kept_copies = [(self._g[k * run:(k + 1) * run], self._first_out[:, s:s + run].T)
                             for k, s in enumerate(self._starts_fft)]
        self._focal_copy = (self._focal_in[:, sl], self._rows_out.T)
        self._second_in, self._second_out = fft.empty((nk, n)), fft.empty((nk, n))
        self._second_out_pairs = self._second_out.view(np.float32)  # (re, im) pairs for add_power_runs
        self.plans = [fft.FFT(a, b, (1,), self.workers) for a, b in (
            (self._rows_in, self._rows_out), (self._focal_in, self._focal),
            (self._first_in, self._first_out), (self._second_in, self._second_out))]
        self._plan_rows, self._plan_focal, self._plan_first, self._plan_second = self.plans

    def _accumulate(self, binning: int, acc: np.ndarray) -> np.ndarray:
        """Add every modulation step's output intensity on the kept rows and columns, binned
        ``binning`` x ``binning``, to ``acc``, for the pupil field in ``_pupil_view``. The steps
        that share an m_y run right after their first pass, while its output is in cache."""
        self._plan_rows()
        np.copyto(*self._focal_copy)  # A[y, u_x] transposed, zero-padded
        focal = self._plan_focal()  # F[u_x, u_y]
        apply_mask(focal, self._spatial_filter)
        first, second = self._plan_first, self._plan_second
        for y_factor, x_factors in zip(self._y_factors, self._x_factors_by_my):
            multiply_rows(focal, y_factor, self._first_in)
            first()
            for copy in self._kept_copies:  # numpy's transposing copy beats a tiled loop here
                np.copyto(*copy)
            for x_factor in x_factors:
                multiply_rows(self._g, x_factor, self._second_in)
                second()
                add_power_runs(self._second_out_pairs, self._starts_fft, self._run, binning, acc)
        return acc

    def intensity(self, field: np.ndarray) -> np.ndarray:
        """Output intensity (power per pupil pixel, the sum equals the input power sum |E|^2 that
        passes the spatial filter), shape (n_out, n_out), for a pupil field (n_in, n_in)."""
        np.multiply(field, self._ramp_in, out=self._pupil_view)
        nk = len(self.keep)
        acc = self._accumulate(1, np.zeros((nk, nk), dtype=np.float32))  # (kept rows, kept columns)
        out = np.zeros((self.n_out, self.n_out), dtype=np.float32)
        out[np.ix_(self.keep, self.keep)] = acc * self._norm
        return out

    def binned_intensity(self, amplitude: np.ndarray, opd_m: np.ndarray, binning: int) -> np.ndarray:
        """Intensity on the kept rows and columns only, binned ``binning`` x ``binning``: the
        detector's view, (kept / b, kept / b), for the pupil field amplitude x exp(i k opd)."""
        if self._run % binning:
            raise ValueError(f"the kept runs of {self._run} pixels do not bin by {binning}")
        pupil_field(amplitude, opd_m, 2 * np.pi / self.wavelength_m, self._ramp_in, self._pupil_view)
        m = len(self.keep) // binning
        return self._accumulate(binning, np.zeros((m, m), dtype=np.float32)) * self._norm

    def forward(self, wavefront: hcipy.Wavefront) -> hcipy.Field:
        """Modulation-averaged output power (HCIPy's ``wf.power`` convention) on ``output_grid``."""
        e = np.asarray(wavefront.electric_field).reshape(self.n_in, self.n_in)
        power = self.intensity(e.astype(np.complex64)) * self.delta_m ** 2
        return hcipy.Field(power.ravel().astype(float), self.output_grid)


FLUX_FLOOR = 0.1
"""The smallest frame flux the global normalisation divides by, as a fraction of the expected
(noise-free) flux (choice): a frame of a faint star whose total falls below it holds a few
photons, noise whatever the divisor; before, a total of ~0 (read noise) gave slopes of 1e30 and
an inf in the outputs. A bright star's frames never come near it."""


class PyramidWFS:
    """The Keck PyWFS: fast optics, detector binning, photon and read noise, normalised slopes.

    ``measure(opd_m, rng)`` returns the slope vector [Sx, Sy] on the valid pixels for a pupil OPD
    (m, shape (n, n)); the reference (flat wavefront) defines the valid pixels and the flux.
    """

    def __init__(self, cfg: WFSConfig, pupil_grid: hcipy.Grid, aperture: np.ndarray):
        self.cfg = cfg
        n_in = int(pupil_grid.shape[0])
        if n_in % cfg.pixels_across_pupil:
            from .config.base import ConfigError

            raise ConfigError(
                f"telescope.pupil_pixels = {n_in} must be a multiple of wfs.pixels_across_pupil = "
                f"{cfg.pixels_across_pupil} (the pyramid images are binned onto the detector).")
        self.binning = n_in // cfg.pixels_across_pupil
        delta = float(pupil_grid.delta[0])
        diameter = n_in * delta
        # the gap between pupil images, (separation - pupil), is a whole number of detector pixels
        # on each side, so the pupils fall on the binning grid
        step = 2 * self.binning
        sep_px = n_in + step * int(round((cfg.pupil_separation - 1.0) * n_in / step))
        first = (sep_px - n_in) // 2  # first row / column of the lower pupil image in the window
        keep = np.concatenate([np.arange(first, first + n_in), np.arange(first + sep_px, first + sep_px + n_in)])
        self.optics = FastModulatedPyramid(
            pupil_grid, cfg.wavelength_m, sep_px * delta, cfg.modulation_lod * cfg.wavelength_m / diameter,
            cfg.modulation_steps, fft_pixels=fft_size(cfg.focal_sampling * n_in, 2 * sep_px),
            output_pixels=2 * sep_px, workers=cfg.fft_workers, keep=keep)
        self.amplitude = np.sqrt(np.asarray(aperture, dtype=float)).reshape(n_in, n_in)
        area_m2 = float(np.sum(aperture)) * delta ** 2
        self.photons_per_frame = (H_BAND_PHOTONS_PER_S_M2 * 10 ** (-0.4 * cfg.guide_star_mag_h) * area_m2
                                  * cfg.throughput / cfg.frame_rate_hz)
        #: pupil field amplitude (sqrt of photons per pixel per frame)
        self.field_amplitude = (self.amplitude * np.sqrt(self.photons_per_frame / np.sum(self.amplitude ** 2))
                                ).astype(np.float32)
        self._k = 2 * np.pi / cfg.wavelength_m
        self._define_valid_pixels()

    # -- geometry -----------------------------------------------------------------------------
    def detector_image(self, opd_m: np.ndarray) -> np.ndarray:
        """Noise-free detector image (photo-electrons per frame) of the four pupil images, binned
        onto the PyWFS pixels: (2 p, 2 p) with p = pixels_across_pupil, quadrants in the order
        (row, column) = 00, 01, 10, 11."""
        return self.optics.binned_intensity(self.field_amplitude, np.asarray(opd_m, dtype=np.float32),
                                            self.binning)

    def _define_valid_pixels(self) -> None:
        ref = self.detector_image(np.zeros_like(self.amplitude))
        p = self.cfg.pixels_across_pupil
        quads = [ref[r * p:(r + 1) * p, c * p:(c + 1) * p] for r in (0, 1) for c in (0, 1)]
        total = sum(quads)
        valid = total > 0.3 * np.median(total[total > 0.05 * total.max()])
        iy, ix = np.nonzero(valid)
        self.valid_mask = valid
        self.num_valid = len(iy)
        self._idx = np.array([(iy + r * p) * 2 * p + (ix + c * p) for r in (0, 1) for c in (0, 1)])
        self.mean_flux = float(total[valid].mean())

    @property
    def num_slopes(self) -> int:
        return 2 * self.num_valid

    # -- measurement --------------------------------------------------------------------------
    def slopes_from_image(self, image: np.ndarray) -> np.ndarray:
        """Normalised slopes [Sx, Sy] from a detector image (4 pupil images: 00, 01, 10, 11)."""
        return self._slopes(image.ravel()[self._idx])

    def _slopes(self, quads: np.ndarray) -> np.ndarray:
        i00, i01, i10, i11 = quads
        sx = (i01 + i11) - (i00 + i10)
        sy = (i10 + i11) - (i00 + i01)
        total = i00 + i01 + i10 + i11
        if self.cfg.slopes_normalisation == "local":
            norm = np.where(total > 0, total, 1.0)
        else:  # a frame with (almost) no light: the expected flux's tenth, never a division by ~0
            norm = max(float(np.mean(total)), FLUX_FLOOR * self.mean_flux)
        return np.concatenate([sx / norm, sy / norm])

    def add_noise(self, counts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Photon noise (Poisson) and read noise (Gaussian, e-) on detector counts (e-)."""
        out = rng.poisson(np.maximum(counts, 0)).astype(float) if self.cfg.photon_noise else counts.astype(float)
        if self.cfg.read_noise_e > 0:
            out += rng.normal(0.0, self.cfg.read_noise_e, size=out.shape)
        return out

    def measure(self, opd_m: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Slopes of the pupil OPD (m, (n, n)); noisy if ``rng`` is given, else noise-free. The
        noise is drawn on the valid pixels only: the others never enter the slopes."""
        quads = self.detector_image(opd_m).ravel()[self._idx]
        if rng is not None:
            quads = self.add_noise(quads, rng)
        return self._slopes(quads)
