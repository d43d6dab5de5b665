"""The telemetry streams the Keck RTC saves, plus the truths a simulation knows, and their FITS
file (format in docs/FORMATS.md)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from astropy.io import fits

from .io import atomic_write_hdul

SCALAR_STREAMS = {
    # name: (unit, dtype, description)
    "time_s": ("s", np.float64, "time of the frame (centre of the WFS integration)"),
    "cl_filt_nm": ("nm", np.float32, "RMS over actuators of CM x [S - S_ref] x 0.6"),
    "cl_full_nm": ("nm", np.float32, "RMS over actuators of CM_full x [S - S_ref] x 0.6"),
    "cl_ref_nm": ("nm", np.float32, "RMS over actuators of CM_ref x [S - S_ref] x 0.6 (one CM for the run)"),
    "dm_rms_v": ("V", np.float32, "RMS over actuators of the DM command"),
    "residual_nm": ("nm", np.float32, "true residual OPD RMS over the pupil, piston removed"),
    "strehl_h": ("", np.float32, "H-band Strehl of the true residual, exp(-sigma^2)"),
    "r0_m": ("m", np.float32, "r0 at 500 nm"),
    "seeing_arcsec": ("arcsec", np.float32, "seeing FWHM at 500 nm, 0.98 lambda / r0"),
    "predictor_on": ("", np.bool_, "the predictor drives the DM"),
    "saturated": ("", np.int16, "actuators at the stroke limit"),
}
VECTOR_STREAMS = ("CL_FILT", "POL", "DM")


@dataclass
class Telemetry:
    """Preallocated streams of ``n_frames`` frames; vectors kept every ``decimation`` frames."""

    n_frames: int
    n_actuators: int
    save_vectors: bool = True
    decimation: int = 1
    header: dict = field(default_factory=dict)
    actuator_ij: np.ndarray | None = None
    """Grid row and column of each controlled actuator (the vectors' column order), written as the
    table HDU ``ACTUATORS``."""
    slopes_width: int = 0
    """Slopes per frame to keep as the vector stream ``SLOPES`` (raw, before S_ref is removed), with
    the unbiased POL ``POL_FULL`` (every calibrated mode at unit gain, ``ClosedLoop.pol_full_v``),
    for an AOT file (``e2e.aot``); 0: none. Neither is written to ``telemetry.fits``."""

    def __post_init__(self):
        self.scalars = {k: np.zeros(self.n_frames, dtype=v[1]) for k, v in SCALAR_STREAMS.items()}
        n_vec = -(-self.n_frames // self.decimation) if self.save_vectors else 0
        self.vectors = {k: np.zeros((n_vec, self.n_actuators), dtype=np.float32) for k in VECTOR_STREAMS}
        if self.slopes_width and self.save_vectors:  # for an AOT file: the slopes and the unbiased POL
            self.vectors["SLOPES"] = np.zeros((n_vec, self.slopes_width), dtype=np.float32)
            self.vectors["POL_FULL"] = np.zeros((n_vec, self.n_actuators), dtype=np.float32)
        self.filled = 0

    def record(self, k: int, cl_filt_v: np.ndarray, pol_v: np.ndarray, dm_v: np.ndarray,
               slopes: np.ndarray | None = None, pol_full_v: np.ndarray | None = None, **scalars) -> None:
        for name, value in scalars.items():
            self.scalars[name][k] = value
        if self.save_vectors and k % self.decimation == 0:
            i = k // self.decimation
            self.vectors["CL_FILT"][i] = cl_filt_v
            self.vectors["POL"][i] = pol_v
            self.vectors["DM"][i] = dm_v
            if "SLOPES" in self.vectors:
                self.vectors["SLOPES"][i] = slopes
                self.vectors["POL_FULL"][i] = pol_full_v
        self.filled = k + 1

    def truncated(self, n: int) -> "Telemetry":
        """A view of the first ``n`` frames (e.g. a run stopped early)."""
        out = Telemetry.__new__(Telemetry)
        out.n_frames, out.n_actuators = n, self.n_actuators
        out.save_vectors, out.decimation, out.header = self.save_vectors, self.decimation, dict(self.header)
        out.slopes_width, out.actuator_ij = self.slopes_width, self.actuator_ij
        out.scalars = {k: v[:n] for k, v in self.scalars.items()}
        n_vec = -(-n // self.decimation) if self.save_vectors else 0
        out.vectors = {k: v[:n_vec] for k, v in self.vectors.items()}
        out.filled = min(n, self.filled)
        return out

    def to_hdul(self) -> fits.HDUList:
        n = self.filled
        primary = fits.PrimaryHDU()
        for key, value in self.header.items():
            primary.header[key] = value
        cols = [fits.Column(name=k, format=_fits_format(SCALAR_STREAMS[k][1]), unit=SCALAR_STREAMS[k][0] or None,
                            array=self.scalars[k][:n]) for k in SCALAR_STREAMS]
        table = fits.BinTableHDU.from_columns(cols, name="STREAMS")
        for i, k in enumerate(SCALAR_STREAMS, start=1):
            table.header[f"TCOMM{i}"] = SCALAR_STREAMS[k][2]
        hdus = [primary, table]
        if self.save_vectors:
            n_vec = -(-n // self.decimation)
            for name in VECTOR_STREAMS:
                hdu = fits.ImageHDU(self.vectors[name][:n_vec], name=name)
                hdu.header["BUNIT"] = "V"
                hdu.header["DECIMATE"] = (self.decimation, "frame step between rows")
                hdus.append(hdu)
        if self.actuator_ij is not None:
            hdus.append(actuator_table(self.actuator_ij, "ACTUATORS"))
        return fits.HDUList(hdus)

    def write(self, path) -> None:
        atomic_write_hdul(path, self.to_hdul())


def actuator_table(actuator_ij: np.ndarray, name: str, lit: np.ndarray | None = None) -> fits.BinTableHDU:
    """A binary table of the grid ``ROW`` and ``COL`` of each controlled actuator (the vectors'
    column order), and with ``lit`` a ``LIT`` column (docs/FORMATS.md)."""
    ij = np.asarray(actuator_ij, dtype=np.int16)
    cols = [fits.Column(name="ROW", format="I", array=ij[:, 0]), fits.Column(name="COL", format="I", array=ij[:, 1])]
    if lit is not None:
        cols.append(fits.Column(name="LIT", format="L", array=np.asarray(lit, bool)))
    return fits.BinTableHDU.from_columns(cols, name=name)


def _fits_format(dtype) -> str:
    return {np.float64: "D", np.float32: "E", np.bool_: "L", np.int16: "I"}[dtype]


def read_telemetry(path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], fits.Header]:
    """Scalar streams, vector streams and primary header of a telemetry file."""
    with fits.open(path) as hdul:
        table = hdul["STREAMS"].data
        scalars = {name: np.array(table[name]) for name in table.columns.names}
        vectors = {name: np.array(hdul[name].data) for name in VECTOR_STREAMS if name in hdul}
        return scalars, vectors, hdul[0].header.copy()
