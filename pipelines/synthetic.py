"""Synthetic inputs with known properties, for tests, benchmarks and notebooks.

Nothing here comes from the simulator (``e2e``): these are simple Fourier-optics stand-ins
written in the file layout of ``docs/FORMATS.md``, so that the pipelines can be checked alone.

* :func:`perfect_psf`: PSF of an unobstructed circular pupil sampled at ``lod_px`` px per
  lambda/D, star on VIP's centre pixel ``size // 2``;
* :func:`coronagraphic_cube`: frames behind a *perfect* coronagraph (the pupil's mean field
  removed), with static and AR(1) quasi-static phase aberrations and white detector noise;
* :func:`exact_sample`: samples with an exactly prescribed median and standard deviation;
* :func:`write_telemetry` and :func:`write_dataset`: files exactly as FORMATS.md lays them out.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from astropy.io import fits

from . import contrast, io

#: FWHM of an Airy pattern in lambda/D
AIRY_FWHM_LOD = 1.029


def circular_pupil(size: int, diameter_px: float) -> np.ndarray:
    """Boolean disc of ``diameter_px`` centred on ``size // 2`` in a ``size``-px grid."""
    y, x = np.indices((size, size)) - size // 2
    return np.hypot(x, y) <= diameter_px / 2.0


def _focal_field(pupil_field: np.ndarray) -> np.ndarray:
    """Focal-plane field of a pupil-plane field (zero frequency on pixel ``size // 2``)."""
    return np.fft.fftshift(np.fft.fft2(np.fft.ifftshift(pupil_field)))


def perfect_psf(size: int, lod_px: float) -> np.ndarray:
    """Diffraction-limited PSF (peak 1) of a circular pupil, ``lod_px`` px per lambda/D."""
    pupil = circular_pupil(size, size / lod_px)
    psf = np.abs(_focal_field(pupil.astype(complex))) ** 2
    return psf / psf.max()


def phase_screen(size: int, pupil: np.ndarray, rms_rad: float, rng: np.random.Generator,
                 exponent: float = -2.0) -> np.ndarray:
    """Random phase (rad) with power spectrum ~ f^exponent, piston-free, ``rms_rad`` on the pupil."""
    fy, fx = np.meshgrid(np.fft.fftfreq(size), np.fft.fftfreq(size), indexing="ij")
    f = np.hypot(fx, fy)
    f[0, 0] = np.inf
    noise = rng.normal(size=(size, size)) + 1j * rng.normal(size=(size, size))
    screen = np.real(np.fft.ifft2(noise * f ** (exponent / 2.0)))
    screen -= screen[pupil].mean()
    return screen * (rms_rad / screen[pupil].std()) * pupil


def coronagraphic_frame(pupil: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Intensity behind a perfect coronagraph: the field minus its pupil mean (peak units of the
    off-axis PSF of the same pupil)."""
    field = pupil * np.exp(1j * phase)
    field = field - pupil * field[pupil].mean()
    norm = np.abs(_focal_field(pupil.astype(complex))).max() ** 2
    return np.abs(_focal_field(field)) ** 2 / norm


def coronagraphic_cube(n_frames: int, size: int, lod_px: float, *, static_rms_rad: float = 0.05,
                       quasi_rms_rad: float = 0.05, correlation: float = 0.9,
                       starphot: float = 1e6, read_noise: float = 1.0, seed: int = 0
                       ) -> tuple[np.ndarray, float]:
    """Coronagraphic cube ``(n_frames, size, size)`` in DN, and the star's ``starphot`` scale.

    The PSF is scaled so that the *off-axis* PSF has ``starphot`` DN in a FWHM aperture. Static
    aberrations are fixed; quasi-static ones follow an AR(1) process with frame-to-frame
    ``correlation``; ``read_noise`` DN of white Gaussian noise is added.
    """
    rng = np.random.default_rng(seed)
    pupil = circular_pupil(size, size / lod_px)
    scale = starphot / contrast.starphot(perfect_psf(size, lod_px), AIRY_FWHM_LOD * lod_px)
    static = phase_screen(size, pupil, static_rms_rad, rng)
    quasi = phase_screen(size, pupil, quasi_rms_rad, rng)
    cube = np.empty((n_frames, size, size), dtype=np.float32)
    innov = np.sqrt(1.0 - correlation ** 2)
    for i in range(n_frames):
        if i:
            quasi = correlation * quasi + innov * phase_screen(size, pupil, quasi_rms_rad, rng)
        frame = scale * coronagraphic_frame(pupil, static + quasi)
        cube[i] = frame + rng.normal(0.0, read_noise, size=frame.shape)
    return cube, float(starphot)


def parallactic_angles(n_frames: int, rotation_deg: float, start_deg: float = 0.0) -> np.ndarray:
    """Evenly spaced parallactic angles (deg) covering ``rotation_deg``."""
    return start_deg + np.linspace(0.0, rotation_deg, n_frames)


def centred_crop(frame: np.ndarray, half_px: int) -> np.ndarray:
    """Odd ``2 half + 1`` crop around VIP's centre pixel."""
    c = frame.shape[-1] // 2
    return np.array(frame[..., c - half_px:c + half_px + 1, c - half_px:c + half_px + 1])


def vortex_transmission(sep_px: np.ndarray, lod_px: float) -> np.ndarray:
    """Illustrative charge-2 vortex off-axis transmission: 50 % at 0.9 lambda/D, -> 1 outside."""
    r = np.asarray(sep_px, dtype=float) / (0.9 * lod_px)
    return 1.0 - np.exp(-np.log(2.0) * r ** 2)


# --------------------------------------------------------------------------------------------
# telemetry


def exact_sample(n: int, median: float, std: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` (odd) shuffled values whose median and std (ddof=1) are exactly ``median``, ``std``."""
    if n % 2 == 0:
        raise ValueError("n must be odd for an exact median")
    from scipy import stats

    z = stats.norm.ppf((np.arange(n) + 0.5) / n)
    z = z - z[n // 2]
    z = z / z.std(ddof=1)
    return rng.permutation(median + std * z)


STREAM_UNITS = {"time_s": "s", "cl_filt_nm": "nm", "cl_full_nm": "nm", "residual_nm": "nm",
                "strehl_h": "1", "r0_m": "m", "seeing_arcsec": "arcsec", "predictor_on": "bool",
                "saturated": "1"}


def write_telemetry(path: str | Path, streams: dict[str, np.ndarray], *, frame_rate_hz: float,
                    controller: str, vectors: dict[str, np.ndarray] | None = None,
                    decimate: int = 1, v2opd: float = 0.6, seed: int = 0) -> Path:
    """Write a ``telemetry.fits`` laid out as FORMATS.md (primary header, STREAMS, vectors)."""
    primary = fits.PrimaryHDU()
    n_act = next(iter(vectors.values())).shape[1] if vectors else 0
    for key, value in (("FRAMERAT", frame_rate_hz), ("V2OPD", v2opd), ("NACT", n_act),
                       ("NMODES", n_act), ("DELAY", 1.7), ("CTRLNAME", controller),
                       ("SEED", seed)):
        primary.header[key] = value
    cols = []
    for name, values in streams.items():
        values = np.asarray(values)
        fmt = "L" if values.dtype.kind == "b" else "D"
        cols.append(fits.Column(name=name, format=fmt, array=values,
                                unit=STREAM_UNITS.get(name, "")))
    hdus = [primary, fits.BinTableHDU.from_columns(cols, name="STREAMS")]
    for name, data in (vectors or {}).items():
        hdu = fits.ImageHDU(np.asarray(data, dtype=np.float32), name=name)
        hdu.header["DECIMATE"] = decimate
        hdus.append(hdu)
    with io.atomic_path(path) as tmp:
        fits.HDUList(hdus).writeto(tmp, overwrite=True)
    return Path(path)


def synthetic_streams(n_frames: int, frame_rate_hz: float, *, filt_median_nm: float,
                      filt_std_nm: float, full_median_nm: float, full_std_nm: float,
                      predictor_on: bool, t0_s: float = 0.0, seeing_arcsec: float = 0.5,
                      seed: int = 0) -> dict[str, np.ndarray]:
    """STREAMS columns with exactly the given medians and stds of CL_filt and CL_full (nm)."""
    rng = np.random.default_rng(seed)
    time_s = t0_s + np.arange(n_frames) / frame_rate_hz
    seeing = seeing_arcsec * (1.0 + 0.05 * rng.standard_normal(n_frames))
    return {"time_s": time_s,
            "cl_filt_nm": exact_sample(n_frames, filt_median_nm, filt_std_nm, rng),
            "cl_full_nm": exact_sample(n_frames, full_median_nm, full_std_nm, rng),
            "seeing_arcsec": seeing, "r0_m": 0.98 * 0.5e-6 / np.deg2rad(seeing / 3600.0),
            "predictor_on": np.full(n_frames, bool(predictor_on))}


def ar1_vectors(n_frames: int, n_act: int, rms_volts: float, correlation: float,
                rng: np.random.Generator) -> np.ndarray:
    """``(n_frames, n_act)`` AR(1) volt streams (a red spectrum, like POL telemetry)."""
    out = np.empty((n_frames, n_act))
    out[0] = rng.normal(0.0, rms_volts, n_act)
    innov = rms_volts * np.sqrt(1.0 - correlation ** 2)
    for i in range(1, n_frames):
        out[i] = correlation * out[i - 1] + rng.normal(0.0, innov, n_act)
    return out


# --------------------------------------------------------------------------------------------
# a whole observed dataset


def write_dataset(root: str | Path, *, n_frames: int = 12, size: int = 64, lod_px: float = 4.0,
                  wavelength_m: float = 3.776e-6,
                  diameter_m: float = 10.95, rotation_deg: float = 60.0,
                  quasi_rms_rad: tuple[float, float] = (0.08, 0.04),
                  n_ao_frames: int = 2001, frame_rate_hz: float = 1000.0, n_act: int = 16,
                  noncoro_frames: int = 5, seed: int = 0) -> Path:
    """Write a small synthetic ``pwfc observe``-style dataset (FORMATS.md) under ``root``.

    The predictor half has the smaller quasi-static aberration and telemetry residuals. The pixel
    scale follows from ``lod_px``, ``wavelength_m`` and ``diameter_m``.
    """
    root = Path(root)
    pxscale_arcsec = wavelength_m / diameter_m * 180.0 / np.pi * 3600.0 / lod_px
    rng = np.random.default_rng(seed)
    fwhm = AIRY_FWHM_LOD * lod_px
    half_psf = int(np.ceil(3 * lod_px))
    starphot = 1e6
    halves = {"integrator": (quasi_rms_rad[0], 120.0, 12.0, 0.0),
              "predictor": (quasi_rms_rad[1], 100.0, 8.0, 1.0)}
    t0 = 0.0
    for k, (name, (quasi, filt_med, filt_std, start)) in enumerate(halves.items()):
        cube, _ = coronagraphic_cube(n_frames, size, lod_px, quasi_rms_rad=quasi,
                                     starphot=starphot, seed=seed + 1 + k)
        angles = parallactic_angles(n_frames, rotation_deg, start_deg=k * rotation_deg)
        io.write_fits(root / name / "cube.fits", cube, {"TARGNAME": "SYNTH", "FILTER": "Lp",
                                                        "PIXSCALE": pxscale_arcsec})
        io.write_fits(root / name / "angles.fits", angles.astype(np.float64))
        streams = synthetic_streams(n_ao_frames, frame_rate_hz, filt_median_nm=filt_med,
                                    filt_std_nm=filt_std, full_median_nm=1.5 * filt_med,
                                    full_std_nm=1.5 * filt_std, predictor_on=bool(start),
                                    t0_s=t0, seed=seed + 10 + k)
        t0 = streams["time_s"][-1] + 1.0 / frame_rate_hz
        vectors = {"CL_FILT": ar1_vectors(n_ao_frames, n_act, 0.05 * (1 + quasi), 0.5, rng),
                   "POL": ar1_vectors(n_ao_frames, n_act, 0.5, 0.99, rng)}
        write_telemetry(root / name / "telemetry.fits", streams, frame_rate_hz=frame_rate_hz,
                        controller="integrator" if k == 0 else "eof", vectors=vectors)
        if noncoro_frames:
            pupil = circular_pupil(size, size / lod_px)
            frames = [np.abs(_focal_field(pupil * np.exp(1j * phase_screen(
                size, pupil, 2 * quasi + 0.1, rng)))) ** 2 for _ in range(noncoro_frames)]
            io.write_fits(root / name / "noncoro.fits", centred_crop(np.array(frames), half_psf))
    perfect = perfect_psf(size, lod_px)
    scale = starphot / contrast.starphot(perfect, fwhm)
    io.write_fits(root / "psf.fits", centred_crop(scale * perfect, half_psf))
    io.write_fits(root / "psf_perfect.fits", centred_crop(perfect, half_psf))
    sep = np.linspace(0.0, size / 2.0, 33)
    io.write_fits(root / "transmission.fits", np.vstack([sep, vortex_transmission(sep, lod_px)]))
    summary = {"band": "Lp", "wavelength_m": wavelength_m, "diameter_m": diameter_m,
               "pxscale_arcsec": pxscale_arcsec, "fwhm_px": fwhm, "starphot": starphot,
               "lambda_over_d_px": lod_px, "n_frames": {"integrator": n_frames,
                                                        "predictor": n_frames},
               "synthetic": True}
    io.write_json(root / "summary.json", summary)
    return root
