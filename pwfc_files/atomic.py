"""Atomic writers: each writes to a temporary name in the destination folder and then
``os.replace``-s it, so a reader never sees a half-written file, and each first has the output
folders being written list the file (:func:`pwfc_files.folders.claim`), so even a killed run's
manifest names it. The one JSON, CSV and FITS writers of the project."""
from __future__ import annotations

import contextlib
import csv
import json
import os
import uuid
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np

from .folders import claim


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it to ``path`` (atomic). The
    output folder being written lists ``path`` first (:func:`pwfc_files.folders.claim`)."""
    path = Path(path)
    claim(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_fits(path: str | os.PathLike, data: np.ndarray,
               header: Mapping[str, object] | None = None) -> Path:
    """Write ``data`` (float32 unless integer/bool) as the primary HDU of ``path``, atomically."""
    from astropy.io import fits

    data = np.asarray(data)
    if data.dtype.kind == "f":
        data = data.astype(np.float32)
    hdu = fits.PrimaryHDU(data)
    for key, value in (header or {}).items():
        hdu.header[key] = value
    with atomic_path(path) as tmp:
        hdu.writeto(tmp, overwrite=True, output_verify="exception")
    return Path(path)


def write_json(path: str | os.PathLike, obj: object) -> Path:
    """Write ``obj`` as indented JSON, atomically: valid JSON always (NaN and infinities written as
    null, numpy scalars and arrays as numbers and lists, paths as strings). The one JSON writer
    of the project (``e2e.io.atomic_write_json`` is this function)."""
    text = json.dumps(json_clean(obj), indent=2, sort_keys=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_rows(path: str | os.PathLike, header: Sequence[str], rows: Sequence[Sequence[str]]) -> Path:
    """Write a CSV of text cells (a header row, then ``rows``) atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            csv.writer(fh, lineterminator="\n").writerows([list(header), *rows])
    return Path(path)


def write_csv(path: str | os.PathLike, columns: Mapping[str, Sequence[float]]) -> Path:
    """Write equal-length ``columns`` (name -> values) as a CSV with a header row, atomically."""
    names = list(columns)
    arrays = [np.asarray(columns[n], dtype=float) for n in names]
    lengths = {a.shape[0] for a in arrays}
    if len(lengths) > 1:
        raise ValueError(f"CSV columns have different lengths {sorted(lengths)}")
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(names)
            for row in zip(*arrays):
                writer.writerow(["nan" if not np.isfinite(v) else f"{v:.10g}" for v in row])
    return Path(path)


def json_clean(obj: object) -> object:
    """``obj`` as JSON can hold it: NaN and infinities as None, numpy numbers and arrays as numbers
    and lists, paths as strings."""
    if isinstance(obj, Mapping):
        return {str(k): json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [json_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, os.PathLike):
        return str(obj)
    return obj
