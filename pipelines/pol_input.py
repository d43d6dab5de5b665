"""Pseudo-open-loop (POL) telemetry read from the files users have: an AOT FITS file (ESO's
Adaptive Optics Telemetry standard, through ``aotpy``), pwfc's ``telemetry.fits``, or a plain
array of POL frames (FITS primary image or ``.npy``, frames x actuators).

Every reader returns a :class:`PolTelemetry`: the POL in metres of OPD, the frame rate of its
rows, and where each actuator sits on the DM grid (what a spatial-frequency analysis needs).
Every problem is one sentence (:class:`PipelineInputError`) naming the file and what to supply.

Where the POL comes from (docs/FORMATS.md, "POL telemetry in"):

- AOT: the ``PWFC_POL`` table pwfc writes (``e2e.aot``) if present; else rebuilt from the first
  control loop's ``commands`` and ``residual_commands`` (:func:`pol_from_commands`, with the
  loop's ``delay``); the layout from ``PWFC_ACTUATORS`` or from the DM's actuator coordinates;
- ``telemetry.fits``: the ``POL`` image (volts, times ``V2OPD``), ``FRAMERAT``, the ``ACTUATORS``
  table;
- a plain array: the frame rate, the layout and the unit are the caller's (``volts`` times
  ``volts_to_opd_um``, or ``m``).
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from astropy.io import fits

from .errors import PipelineInputError

KECK_VOLTS_TO_OPD_UM = 0.6
"""Keck's DM: 0.6 um of OPD per volt (van Kooten et al. 2022; docs/SOURCES.md)."""

KECK_PITCH_M = 0.56
"""Keck's DM actuator pitch projected on the primary (m; docs/SOURCES.md, second-hand)."""


@dataclass
class ModalBasis:
    """What r0 needs from a telemetry file (``pipelines.sky_estimate``): the commands of each mode
    (actuators x modes, m of command per m of mode amplitude), each mode's OPD map (modes x n x n,
    per unit amplitude), the pupil (n x n, 0-1) and the maps' pixel (m)."""

    m2c: np.ndarray
    maps: np.ndarray
    pupil: np.ndarray
    pixel_m: float


@dataclass
class PolTelemetry:
    """POL frames and what is needed to read them.

    Attributes
    ----------
    pol_m : (frames, actuators) float32, m of OPD
    frame_rate_hz : float
        Rate of the rows (the loop's rate over the decimation).
    decimation : int
        Loop frames between rows (1: every frame).
    actuator_ij : (actuators, 2) int
        DM-grid row and column of each column of ``pol_m``.
    actuators_across : int
        Size of the DM grid.
    pitch_m : float
        Actuator pitch on the primary (m).
    lag_frames : float or None
        The lag of ``V(t - lag)`` in the POL (pwfc's files), or the loop delay it was rebuilt
        with; None if the file does not say.
    kind : str
        ``"aot"``, ``"telemetry"`` or ``"array"``.
    """

    pol_m: np.ndarray
    frame_rate_hz: float
    decimation: int
    actuator_ij: np.ndarray
    actuators_across: int
    pitch_m: float
    lag_frames: float | None
    kind: str
    path: str
    pol_full_m: np.ndarray | None = None
    """The unbiased POL (every calibrated mode at unit gain), where the file has it (pwfc's AOT)."""
    lit: np.ndarray | None = None
    """Mask of the actuators the pupil lights, where the file says (pwfc's AOT)."""
    basis: ModalBasis | None = None
    """The modal basis, where the file carries it (an AOT file's modes and modes_to_commands)."""

    @property
    def n_frames(self) -> int:
        return int(self.pol_m.shape[0])


# --------------------------------------------------------------------------------------------
# checks


def _reason(exc: Exception) -> str:
    """The first sentence of a library's error message (our messages are one sentence)."""
    return str(exc).strip().split(". ")[0].rstrip(".").replace("\n", " ")


def check_pol(pol: np.ndarray, n_actuators: int, path, min_frames: int = 2) -> np.ndarray:
    """``pol`` as float32 (frames, n_actuators), finite, at least ``min_frames`` frames."""
    pol = np.asarray(pol)
    if pol.ndim != 2 or pol.shape[1] != n_actuators:
        raise PipelineInputError(f"The POL of {path} has shape {pol.shape}: it must be frames x {n_actuators} "
                                 "actuators.")
    if pol.dtype.kind not in "fiu":
        raise PipelineInputError(f"The POL of {path} is not numeric ({pol.dtype}).")
    bad = ~np.isfinite(pol).all(axis=1)
    if bad.any():
        raise PipelineInputError(f"The POL of {path} has {int(bad.sum())} frames with NaN or infinite values "
                                 f"(the first at row {int(np.argmax(bad))}): give complete frames.")
    if pol.shape[0] < min_frames:
        raise PipelineInputError(f"The POL of {path} has {pol.shape[0]} frames: at least {min_frames} are needed.")
    return pol.astype(np.float32, copy=False)


def _rate(value, path, what: str = "frame rate") -> float:
    try:
        rate = float(value)
    except (TypeError, ValueError):
        rate = float("nan")
    if not (np.isfinite(rate) and rate > 0):
        raise PipelineInputError(f"{path} gives no usable {what} ({value!r}): give the loop's frame rate in Hz.")
    return rate


def layout_from_ij(ij, path) -> tuple[np.ndarray, int]:
    """(actuator_ij, actuators_across) from an (m, 2) array of non-negative grid indices, each
    actuator once."""
    ij = np.asarray(ij)
    if ij.ndim != 2 or ij.shape[1] != 2 or ij.shape[0] < 1 or ij.dtype.kind not in "iuf":
        raise PipelineInputError(f"The actuator layout of {path} must be (actuators, 2) grid indices, "
                                 f"not an array of shape {ij.shape}.")
    if not np.all(np.isfinite(ij)) or np.any(ij < 0) or np.any(ij != np.round(ij)):
        raise PipelineInputError(f"The actuator layout of {path} must hold non-negative integer grid indices.")
    ij = ij.astype(int)
    if len(np.unique(ij, axis=0)) != len(ij):
        raise PipelineInputError(f"The actuator layout of {path} lists an actuator twice.")
    return ij, int(ij.max()) + 1


def layout_from_mask(mask, path) -> tuple[np.ndarray, int]:
    """(actuator_ij, actuators_across) from a square 0/1 map of the DM grid: the actuators are its
    nonzero cells in row-major order (numpy's ``nonzero``)."""
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.shape[0] != mask.shape[1] or not np.any(mask):
        raise PipelineInputError(f"The actuator map {path} must be a square 2-D map with the actuators nonzero.")
    return np.argwhere(mask != 0), int(mask.shape[0])


def read_layout(path) -> tuple[np.ndarray, int]:
    """An actuator layout file (``.npy``, ``.fits`` or text): (m, 2) grid indices or a square map."""
    path = Path(path)
    if not path.is_file():
        raise PipelineInputError(f"The actuator layout {path} does not exist.")
    try:
        if path.suffix.lower() == ".npy":
            data = np.load(path, allow_pickle=False)
        elif path.suffix.lower() in (".fits", ".fit", ".fts"):
            with fits.open(path, memmap=False) as hdul:
                data = np.asarray(hdul[0].data)
        else:
            data = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError, TypeError) as exc:
        raise PipelineInputError(f"The actuator layout {path} cannot be read ({_reason(exc)}).") from None
    if data.ndim == 2 and data.shape[1] == 2 and data.shape[0] != 2:
        return layout_from_ij(data, path)
    return layout_from_mask(data, path)


def check_contiguous(time_s: np.ndarray, frame_rate_hz: float, path) -> None:
    """Refuse telemetry whose frames are not one stretch of the loop: ``pwfc observe`` keeps only
    the AO segments of each science frame, seconds apart, and a predictor's history across a jump
    would mix two skies."""
    steps = np.diff(time_s) * frame_rate_hz
    if len(steps) and np.any(np.abs(steps - 1.0) > 0.5):
        first = int(np.argmax(np.abs(steps - 1.0) > 0.5))
        raise PipelineInputError(f"The telemetry {path} is not one stretch of the loop: its frames jump by "
                                 f"{steps[first]:.1f} frames after frame {first} (pwfc observe keeps only each "
                                 "science frame's AO segments); use the telemetry of pwfc simulate.")


# --------------------------------------------------------------------------------------------
# POL rebuilt from commands


def pol_from_commands(commands: np.ndarray, residual_commands: np.ndarray, delay_frames: float) -> np.ndarray:
    """POL ``c(t - d) + e(t)`` (rows ``ceil(d)`` on; the earlier rows have no past command) of a
    loop whose commands obey ``c(t) = leak c(t - 1) + gain e(t)`` (AOT's time filter, ``e`` its
    ``residual_commands``: minus the residual measured in command space), with the loop delay
    ``d`` (frames, fractional: linear between ``c(t - floor d)`` and ``c(t - floor d - 1)``).
    It is the command that would have cancelled the turbulence at ``t`` (``e2e.control.pol``)."""
    c = np.asarray(commands, dtype=np.float64)
    e = np.asarray(residual_commands, dtype=np.float64)
    n = int(np.floor(delay_frames))
    f = float(delay_frames) - n
    if n < 1:
        raise PipelineInputError(f"a loop delay of {delay_frames} frames is below 1: the POL needs a past command.")
    first = n + (1 if f > 0 else 0)
    past = c[first - n:len(c) - n] if f == 0 else (1 - f) * c[first - n:len(c) - n] + f * c[first - n - 1:len(c) - n - 1]
    return (past + e[first:]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# readers


def _table_layout(table, path) -> tuple[np.ndarray, int]:
    """(actuator_ij, actuators_across) of a ``ROW``, ``COL`` table (``ACTUATORS``, ``PWFC_ACTUATORS``)."""
    return layout_from_ij(np.stack([table["ROW"], table["COL"]], axis=1), path)


def _aot_layout(hdul, loop, path) -> tuple[np.ndarray, int, float]:
    if "PWFC_ACTUATORS" in hdul:
        ij, across = _table_layout(hdul["PWFC_ACTUATORS"].data, path)
        pol = hdul["PWFC_POL"].header if "PWFC_POL" in hdul else {}
        return ij, int(pol.get("ACTACROS", across)), float(pol.get("PITCHM", KECK_PITCH_M))
    coords = getattr(loop.commanded_corrector, "actuator_coordinates", None) or []
    if not coords:
        raise PipelineInputError(f"The AOT file {path} gives no actuator coordinates: give the actuator layout.")
    xy = np.array([[c.x, c.y] for c in coords], dtype=float)
    steps = np.abs(np.diff(np.sort(np.concatenate([xy[:, 0], xy[:, 1]]))))
    steps = steps[steps > 1e-6 * max(np.ptp(xy), 1e-12)]
    if not len(steps):
        raise PipelineInputError(f"The AOT file {path} has actuator coordinates that are not on a grid.")
    pitch = float(steps.min())
    ij = np.rint((xy[:, ::-1] - xy[:, ::-1].min(axis=0)) / pitch)  # row = y, column = x
    if np.max(np.abs(ij * pitch - (xy[:, ::-1] - xy[:, ::-1].min(axis=0)))) > 0.05 * pitch:
        raise PipelineInputError(f"The AOT file {path} has actuator coordinates that are not on a square grid.")
    ij, across = layout_from_ij(ij, path)
    return ij, across, pitch


def read_aot(path, min_frames: int = 2) -> PolTelemetry:
    """The POL of an AOT file (module docstring)."""
    import aotpy

    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            system = aotpy.AOSystem.read_from_file(str(path), file_type="fits")
        hdul = fits.open(path, memmap=False)
    except Exception as exc:  # aotpy raises its own exceptions, ValueError, KeyError... on a bad file
        raise PipelineInputError(f"The AOT file {path} cannot be read ({type(exc).__name__}: {_reason(exc)}).") from None
    with hdul:
        loops = [lp for lp in system.loops if isinstance(lp, aotpy.ControlLoop)]
        if not loops:
            raise PipelineInputError(f"The AOT file {path} has no control loop.")
        loop = loops[0]
        rate = _rate(loop.framerate, path, "loop frame rate (AOT_LOOPS FRAMERATE)")
        ij, across, pitch = _aot_layout(hdul, loop, path)
        pol_full, lit = None, None
        if "PWFC_ACTUATORS" in hdul and "LIT" in hdul["PWFC_ACTUATORS"].columns.names:
            lit = np.asarray(hdul["PWFC_ACTUATORS"].data["LIT"], dtype=bool)
        if "PWFC_POL" in hdul:
            table = hdul["PWFC_POL"]
            pol = np.asarray(table.data["POL"]) if table.data is not None else np.zeros((0, len(ij)))
            if table.data is not None and "POL_FULL" in table.columns.names:
                pol_full = check_pol(np.asarray(table.data["POL_FULL"]), len(ij), path, min_frames)
            decimation = int(table.header.get("DECIMATE", 1))
            lag = float(table.header["POLLAG"]) if "POLLAG" in table.header else None
        else:
            if loop.commands is None or loop.residual_commands is None:
                raise PipelineInputError(f"The AOT file {path} has neither a PWFC_POL table nor both the loop's "
                                         "commands and residual commands to rebuild the POL from.")
            if loop.delay is None:
                raise PipelineInputError(f"The AOT file {path} gives no loop delay to rebuild the POL with.")
            commands, errors = np.asarray(loop.commands.data), np.asarray(loop.residual_commands.data)
            if commands.shape != errors.shape or commands.ndim != 2:
                raise PipelineInputError(f"The AOT file {path} has commands {commands.shape} and residual commands "
                                         f"{errors.shape}: they must be the same frames x actuators.")
            pol, decimation, lag = pol_from_commands(commands, errors, float(loop.delay)), 1, float(loop.delay)
    pol = check_pol(pol, len(ij), path, min_frames)
    return PolTelemetry(pol, rate / decimation, decimation, ij, across, pitch, lag, "aot", str(path), pol_full, lit,
                        _modal_basis(system, loop, path))


def _modal_basis(system, loop, path) -> ModalBasis | None:
    """The modal basis of an AOT file's control loop (``modes_to_commands``, the ``modes`` maps,
    the telescope's pupil and its pixel), or None where the file lacks any of them."""
    tel = system.main_telescope
    if loop.modes is None or loop.modes_to_commands is None or tel is None or tel.pupil_mask is None \
            or not tel.enclosing_diameter:
        return None
    maps, m2c = np.asarray(loop.modes.data, dtype=float), np.asarray(loop.modes_to_commands.data, dtype=float)
    pupil = np.asarray(tel.pupil_mask.data, dtype=float)
    return ModalBasis(m2c, maps, pupil, float(tel.enclosing_diameter) / max(pupil.shape[0], 1))


def check_basis(basis: ModalBasis, path) -> None:
    """Refuse a modal basis whose parts do not fit together (one sentence naming the file)."""
    maps, m2c, pupil = basis.maps, basis.m2c, basis.pupil
    if maps.ndim != 3 or m2c.ndim != 2 or maps.shape[0] != m2c.shape[1] or maps.shape[1:] != pupil.shape \
            or not (np.all(np.isfinite(maps)) and np.all(np.isfinite(m2c))):
        raise PipelineInputError(f"The AOT file {path} has modes {maps.shape}, modes_to_commands {m2c.shape} and a "
                                 f"pupil {pupil.shape} that do not fit together.")


def read_pwfc_telemetry(path, hdul, min_frames: int = 2, actuators=None) -> PolTelemetry:
    """The POL of pwfc's ``telemetry.fits`` (docs/FORMATS.md), ``hdul`` open."""
    header = hdul[0].header
    if "POL" not in hdul or hdul["POL"].data is None:
        raise PipelineInputError(f"The telemetry {path} holds no POL image (loop.save_vectors = false?).")
    rate = _rate(header.get("FRAMERAT"), path, "frame rate (FRAMERAT)")
    decimation = int(hdul["POL"].header.get("DECIMATE", 1))
    if actuators is not None:
        ij, across = actuators
    elif "ACTUATORS" in hdul:
        ij, across = _table_layout(hdul["ACTUATORS"].data, path)
        across = int(header.get("ACTACROS", across))
    else:
        raise PipelineInputError(f"The telemetry {path} has no ACTUATORS table (an older pwfc wrote it): give the "
                                 "actuator layout.")
    if "STREAMS" in hdul and "time_s" in hdul["STREAMS"].columns.names:
        check_contiguous(np.asarray(hdul["STREAMS"].data["time_s"], dtype=float), rate, path)
    v2m = float(header.get("V2OPD", KECK_VOLTS_TO_OPD_UM)) * 1e-6
    pol = check_pol(np.asarray(hdul["POL"].data), len(ij), path, min_frames) * np.float32(v2m)
    lag = float(header["POLLAG"]) if "POLLAG" in header else None
    return PolTelemetry(pol, rate / decimation, decimation, ij, across, float(header.get("PITCHM", KECK_PITCH_M)),
                        lag, "telemetry", str(path))


def read_pol(path, frame_rate_hz: float | None = None, actuators=None, units: str | None = None,
             volts_to_opd_um: float = KECK_VOLTS_TO_OPD_UM, pitch_m: float = KECK_PITCH_M,
             min_frames: int = 2) -> PolTelemetry:
    """Read POL telemetry from ``path`` (module docstring), whatever the file.

    Parameters
    ----------
    path : str or Path
        An AOT FITS file, a pwfc ``telemetry.fits``, or a plain array (FITS primary image or
        ``.npy``) of POL frames, frames x actuators.
    frame_rate_hz : float, optional
        The loop's frame rate (Hz): required for a plain array, else it overrides nothing.
    actuators : str, Path, or array, optional
        The actuator layout (a file or an array: (m, 2) grid indices or a square 0/1 map):
        required for a plain array and for a ``telemetry.fits`` without its ``ACTUATORS`` table.
    units : {"volts", "m"}
        The unit of a plain array (required for it); volts are multiplied by ``volts_to_opd_um``.
    volts_to_opd_um, pitch_m : float
        For a plain array: OPD per volt (um/V; Keck's 0.6) and the actuator pitch on the
        primary (m; Keck's 0.56).
    min_frames : int
        Fewer frames are an error.
    """
    path = Path(path)
    if not path.is_file():
        raise PipelineInputError(f"The telemetry {path} does not exist.")
    layout = None
    if actuators is not None:
        layout = read_layout(actuators) if isinstance(actuators, (str, os.PathLike)) else (
            layout_from_ij(actuators, "the given layout") if np.asarray(actuators).shape[-1:] == (2,)
            and np.asarray(actuators).shape[0] != 2 else layout_from_mask(actuators, "the given layout"))
    if path.suffix.lower() == ".npy":
        try:
            data = np.load(path, allow_pickle=False, mmap_mode="r")
        except (OSError, ValueError) as exc:
            raise PipelineInputError(f"The POL array {path} cannot be read ({_reason(exc)}).") from None
        return _plain(np.asarray(data), path, frame_rate_hz, layout, units, volts_to_opd_um, pitch_m, min_frames)
    try:
        hdul = fits.open(path, memmap=False)
    except (OSError, ValueError, TypeError) as exc:
        raise PipelineInputError(f"The telemetry {path} is not a readable FITS or .npy file ({_reason(exc)}).") from None
    with hdul:
        names = {h.name for h in hdul}
        if "AOT_LOOPS" in names:
            hdul.close()
            return read_aot(path, min_frames)
        if "STREAMS" in names:
            return read_pwfc_telemetry(path, hdul, min_frames, layout)
        data = hdul[0].data
        if data is None:
            raise PipelineInputError(f"The telemetry {path} is neither an AOT file nor pwfc's telemetry.fits, "
                                     "and its primary HDU holds no POL array.")
        return _plain(np.asarray(data), path, frame_rate_hz, layout, units, volts_to_opd_um, pitch_m, min_frames)


def _plain(data, path, frame_rate_hz, layout, units, volts_to_opd_um, pitch_m, min_frames) -> PolTelemetry:
    if frame_rate_hz is None:
        raise PipelineInputError(f"The POL array {path} carries no frame rate: give it (Hz).")
    rate = _rate(frame_rate_hz, path)
    if layout is None:
        raise PipelineInputError(f"The POL array {path} carries no actuator layout: give it (an (actuators, 2) "
                                 "grid-index file or a square 0/1 map of the DM grid).")
    if units not in ("volts", "m"):
        raise PipelineInputError(f"The POL array {path} needs its unit: 'volts' or 'm' (not {units!r}).")
    if not (np.isfinite(volts_to_opd_um) and volts_to_opd_um > 0 and np.isfinite(pitch_m) and pitch_m > 0):
        raise PipelineInputError("volts_to_opd_um and pitch_m must be positive numbers.")
    ij, across = layout
    pol = check_pol(data, len(ij), path, min_frames)
    if units == "volts":
        pol = pol * np.float32(volts_to_opd_um * 1e-6)
    return PolTelemetry(pol, rate, 1, ij, across, float(pitch_m), None, "array", str(path))
