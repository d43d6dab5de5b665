"""Atomic file writing: write to a temporary name in the same folder, then rename, so an
interrupted run never leaves a half-written file; every file is listed by the output folder
being written first (``pwfc_files.folders``: pwfc never overwrites a file it did not write)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from pwfc_files import folders
from pwfc_files.atomic import atomic_path
from pwfc_files.atomic import write_json as atomic_write_json  # one JSON writer for both packages
from pwfc_files.folders import claim

from .errors import FolderError

__all__ = ["atomic_path", "atomic_write_json", "atomic_write_npz", "atomic_write_hdul", "StreamingCube", "OutputFolder"]


class OutputFolder(folders.OutputFolder):
    """The output folder of a command (``pwfc_files.folders``), its errors UserErrors."""

    Error = FolderError


def atomic_write_npz(path: str | Path, **arrays: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def atomic_write_hdul(path: str | Path, hdul) -> None:
    """Write an ``astropy.io.fits.HDUList`` atomically."""
    with atomic_path(path) as tmp:
        hdul.writeto(tmp, overwrite=True)


class StreamingCube:
    """A FITS cube (n_frames, ny, nx) written plane by plane, so a long sequence never has to fit in
    memory; it becomes visible under its final name only when complete (``close``), with the
    extensions given then. On failure the temporary file is removed."""

    def __init__(self, path: str | Path, n_frames: int, shape: tuple[int, int], header: dict):
        from astropy.io import fits

        self.path = Path(path)
        claim(self.path)  # listed by the output folder before its temporary file exists
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        os.close(fd)
        self.tmp = Path(tmp)
        hdr = fits.Header()
        hdr["SIMPLE"] = True
        hdr["BITPIX"] = -32
        hdr["NAXIS"] = 3
        hdr["NAXIS1"], hdr["NAXIS2"], hdr["NAXIS3"] = shape[1], shape[0], n_frames
        for key, value in header.items():
            hdr[key] = value
        self._stream = fits.StreamingHDU(str(self.tmp), hdr)
        self.n_frames, self.written = n_frames, 0

    def write(self, plane: np.ndarray) -> None:
        if self.written >= self.n_frames:
            raise ValueError("all planes of the cube are already written")
        self._stream.write(np.asarray(plane, dtype=">f4"))
        self.written += 1

    def close(self, extensions=()) -> None:
        from astropy.io import fits

        self._stream.close()
        if self.written != self.n_frames:
            self.abort()
            raise ValueError(f"cube {self.path} got {self.written} of {self.n_frames} planes")
        for hdu in extensions:
            fits.append(str(self.tmp), hdu.data, hdu.header)
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self._stream.close()
        except Exception:  # noqa: BLE001 - best effort on the way out
            pass
        self.tmp.unlink(missing_ok=True)
