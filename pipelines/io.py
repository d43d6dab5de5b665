"""Reading the files of ``docs/FORMATS.md`` with validation; the atomic writers are
:mod:`pwfc_files.atomic`'s (re-exported here for the pipelines' modules).

Every reader checks what the pipelines rely on (file exists, dimensions, finite values, odd PSF)
and raises :class:`~pipelines.errors.PipelineInputError` with one sentence naming the input.
"""
from __future__ import annotations

import contextlib
import csv
import json
import numbers
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from astropy.io import fits

from pwfc_files.atomic import atomic_path, write_csv, write_fits, write_json, write_rows  # noqa: F401 (the writers)

from .errors import PipelineInputError


def read_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a CSV written by :func:`write_csv` back into ``{column: float array}``."""
    path = _existing(path, "CSV table")
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    names, values = rows[0], np.array(rows[1:], dtype=float).reshape(-1, len(rows[0]))
    return {n: values[:, i] for i, n in enumerate(names)}


# --------------------------------------------------------------------------------------------
# reading images


def _existing(path: str | os.PathLike, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise PipelineInputError(f"The {what} file {path} does not exist.")
    return path


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """astropy's warnings about a damaged file stay inside: the error says it in one sentence."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


#: what astropy and numpy raise on a damaged FITS file (truncated data or header, bad cards)
FITS_DAMAGE = (OSError, KeyError, IndexError, ValueError, TypeError, EOFError)


def _read_hdu(path: str | os.PathLike, what: str, hdu: int | str = 0
              ) -> tuple[np.ndarray, fits.Header]:
    path = _existing(path, what)
    try:
        with _quiet(), fits.open(path, memmap=False) as hdul:
            header = hdul[hdu].header.copy()
            data = hdul[hdu].data
            data = None if data is None else np.array(data)  # read now: truncated data fail here
    except FITS_DAMAGE as exc:
        raise PipelineInputError(f"The {what} file {path} is not a readable FITS file "
                                 f"with HDU {hdu!r} ({exc}).") from None
    if data is None or data.size == 0:
        raise PipelineInputError(f"The {what} file {path} has no data in HDU {hdu!r}.")
    return data, header


def _require_finite(array: np.ndarray, what: str, path: object) -> None:
    bad = int(np.count_nonzero(~np.isfinite(array)))
    if bad:
        raise PipelineInputError(f"The {what} ({path}) contains {bad} NaN or infinite values; "
                                 "mask or interpolate them before processing.")


def _native_float(data: np.ndarray) -> np.ndarray:
    """Native-endian float32/float64 copy (FITS data are big-endian)."""
    dtype = np.float64 if data.dtype == np.float64 else np.float32
    return data.astype(dtype)


def read_cube(path: str | os.PathLike) -> np.ndarray:
    """Read an ADI cube ``(n_frames, ny, nx)`` (any flux unit, e.g. DN per frame) and validate it."""
    data, _ = _read_hdu(path, "cube")
    if data.ndim != 3:
        raise PipelineInputError(f"The cube {path} must be 3-D (frames, y, x), not {data.ndim}-D.")
    _require_finite(data, "cube", path)
    return _native_float(data)


def read_angles(path: str | os.PathLike) -> np.ndarray:
    """Read parallactic angles (degrees, one per frame, VIP's sign convention) as float64."""
    data, _ = _read_hdu(path, "angles")
    data = np.squeeze(data)
    if data.ndim != 1:
        raise PipelineInputError(f"The angles {path} must be a 1-D list of degrees, "
                                 f"not an array of shape {data.shape}.")
    _require_finite(data, "angles", path)
    return data.astype(np.float64)


def read_psf(path: str | os.PathLike) -> np.ndarray:
    """Read the off-axis PSF (2-D, odd-sized, star centred, cube units) and validate it."""
    data, _ = _read_hdu(path, "PSF")
    data = np.squeeze(data)
    check_psf(data, str(path))
    return data.astype(np.float64)


def check_psf(psf: np.ndarray, name: str = "PSF") -> None:
    """Raise unless ``psf`` is a finite, odd-sized, 2-D frame with a positive peak."""
    if psf.ndim != 2:
        raise PipelineInputError(f"The PSF {name} must be a 2-D frame, not shape {psf.shape}.")
    if psf.shape[0] % 2 == 0 or psf.shape[1] % 2 == 0:
        raise PipelineInputError(f"The PSF {name} is {psf.shape[0]} x {psf.shape[1]} px; it must "
                                 "be odd-sized with the star on the central pixel (VIP needs it).")
    _require_finite(psf, "PSF", name)
    if not np.max(psf) > 0:
        raise PipelineInputError(f"The PSF {name} has no positive pixel.")
    peak = tuple(int(i) for i in np.unravel_index(int(np.argmax(psf)), psf.shape))
    centre = (psf.shape[0] // 2, psf.shape[1] // 2)
    if max(abs(peak[0] - centre[0]), abs(peak[1] - centre[1])) > 1:
        raise PipelineInputError(f"The PSF {name} peaks at pixel (y, x) = {peak}, not on its centre {centre} "
                                 "(within 1 px): VIP injects and normalises it as centred.")


def read_transmission(path: str | os.PathLike) -> np.ndarray:
    """Read the vortex transmission ``(2, n)``: separation in px, off-axis transmission in [0, 1]."""
    data, _ = _read_hdu(path, "transmission")
    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 2 or data.shape[0] != 2 or data.shape[1] < 2:
        raise PipelineInputError(f"The transmission {path} must have shape (2, n): separation in "
                                 f"px and transmission, not {data.shape}.")
    _require_finite(data, "transmission", path)
    if np.any(np.diff(data[0]) <= 0):
        raise PipelineInputError(f"The transmission {path} separations must increase strictly.")
    if np.any(data[1] < 0) or np.any(data[1] > 1.0 + 1e-6):
        raise PipelineInputError(f"The transmission {path} values must lie between 0 and 1.")
    return data


#: the numbers of a ``summary.json`` the pipelines read, each positive and finite when present
SUMMARY_NUMBERS = ("pxscale_arcsec", "starphot", "fwhm_px", "lambda_over_d_px", "wavelength_m", "diameter_m")


def read_summary(path: str | os.PathLike) -> dict:
    """Read a ``summary.json`` (see FORMATS.md) into a dict: a JSON object whose
    :data:`SUMMARY_NUMBERS`, where present, are positive finite numbers and whose ``n_frames``,
    where present, maps the halves to counts."""
    path = _existing(path, "summary")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PipelineInputError(f"The summary {path} is not valid JSON ({exc}).") from None
    if not isinstance(data, dict):
        raise PipelineInputError(f"The summary {path} must hold a JSON object, not a {type(data).__name__}.")
    for key in SUMMARY_NUMBERS:
        value = data.get(key)
        if value is not None and not (isinstance(value, numbers.Real) and not isinstance(value, bool)
                                      and np.isfinite(value) and value > 0):
            raise PipelineInputError(f"The summary {path} has {key} = {value!r}: it must be a positive number.")
    frames = data.get("n_frames")
    if frames is not None and not (isinstance(frames, dict) and all(
            isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in frames.values())):
        raise PipelineInputError(f"The summary {path} has n_frames = {frames!r}: it must map each half to a "
                                 "positive count.")
    return data


# --------------------------------------------------------------------------------------------
# telemetry

REQUIRED_STREAMS = ("time_s", "cl_filt_nm", "cl_full_nm")
VECTOR_HDUS = ("CL_FILT", "POL", "DM")


@dataclass
class Telemetry:
    """The content of one ``telemetry.fits`` (FORMATS.md), units as there.

    ``streams`` maps column name to a 1-D array (one value per AO frame); ``vectors`` maps the
    image HDU name (``CL_FILT``, ``POL``, ``DM``) to ``(n_samples, n_act)`` volts, sampled every
    ``decimate[name]`` AO frames.
    """

    frame_rate_hz: float
    v2opd_um_per_volt: float
    controller: str
    streams: dict[str, np.ndarray]
    vectors: dict[str, np.ndarray] = field(default_factory=dict)
    decimate: dict[str, int] = field(default_factory=dict)
    header: dict = field(default_factory=dict)


def read_telemetry(path: str | os.PathLike) -> Telemetry:
    """Read and validate a ``telemetry.fits`` file (FORMATS.md)."""
    path = _existing(path, "telemetry")
    try:
        with _quiet(), fits.open(path, memmap=False) as hdul:
            header = dict(hdul[0].header)
            if "STREAMS" not in hdul:
                raise PipelineInputError(f"The telemetry {path} has no STREAMS table HDU.")
            table = hdul["STREAMS"].data
            streams = {name: np.asarray(table[name]) for name in table.columns.names}
            vectors, decimate = {}, {}
            for name in VECTOR_HDUS:
                if name in hdul and hdul[name].data is not None:
                    vectors[name] = _native_float(np.asarray(hdul[name].data))
                    decimate[name] = int(hdul[name].header.get("DECIMATE", 1))
    except PipelineInputError:
        raise
    except FITS_DAMAGE as exc:
        raise PipelineInputError(f"The telemetry {path} is not a readable FITS file ({exc})."
                                 ) from None
    missing = [c for c in REQUIRED_STREAMS if c not in streams]
    if missing:
        raise PipelineInputError(f"The telemetry {path} lacks the STREAMS columns {missing}.")
    if "FRAMERAT" not in header:
        raise PipelineInputError(f"The telemetry {path} has no FRAMERAT (Hz) in its header.")
    for name in REQUIRED_STREAMS:
        _require_finite(np.asarray(streams[name], dtype=float), f"telemetry column {name}", path)
    streams = {k: (v.astype(bool) if v.dtype.kind == "b" else v.astype(np.float64))
               for k, v in streams.items()}
    rate = header["FRAMERAT"]
    if not (isinstance(rate, numbers.Real) and np.isfinite(rate) and rate > 0):
        raise PipelineInputError(f"The telemetry {path} has FRAMERAT = {rate!r}: it must be a positive rate (Hz).")
    return Telemetry(frame_rate_hz=float(header["FRAMERAT"]),
                     v2opd_um_per_volt=float(header.get("V2OPD", 0.6)),
                     controller=str(header.get("CTRLNAME", "unknown")),
                     streams=streams, vectors=vectors, decimate=decimate, header=header)
