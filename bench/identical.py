"""Are two output folders of pwfc the same, bit for bit? (A refactor changes no output.)

    python bench/identical.py BEFORE AFTER

Every FITS file's arrays are compared as bytes and its header cards by value (the cards that
record when or how fast a run went, ``DATE*`` and any with ``TIME`` or ``WALL`` in the key,
excepted), every JSON file by value with keys that hold wall-clock times excepted and the two
folders' own paths read as one, every other text file (CSV, TOML) line for line, and every other
file (PNG figures) as bytes; logs and PDFs (which carry the time they were written; each PDF has
a PNG twin) are listed, not compared. Prints one line per file that differs and exits 1 if any
does, 0 if every file is identical and both folders hold the same files.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from astropy.io import fits

#: JSON keys and FITS cards that record wall-clock time, not a result
CLOCK_WORDS = ("wall", "elapsed", "timing", "created", "date", "fit_seconds", "stages_s")
TEXT_SUFFIXES = {".csv", ".toml", ".txt", ".md"}
NOT_COMPARED = {".log", ".pdf"}


def _is_clock(key: str) -> bool:
    key = key.lower()
    return any(word in key for word in CLOCK_WORDS)


def _json_diff(a, b, where: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            if _is_clock(key):
                continue
            if key not in a or key not in b:
                out.append(f"{where}/{key}: only in one")
            else:
                out += _json_diff(a[key], b[key], f"{where}/{key}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: lengths {len(a)} and {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _json_diff(x, y, f"{where}[{i}]")]
    same = (a == b) or (isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b))
    return [] if same else [f"{where}: {a!r} != {b!r}"]


def _fits_diff(a: Path, b: Path) -> list[str]:
    with fits.open(a) as ha, fits.open(b) as hb:
        if len(ha) != len(hb):
            return [f"{len(ha)} and {len(hb)} HDUs"]
        out = []
        for i, (x, y) in enumerate(zip(ha, hb)):
            cards_x = {k: v for k, v in x.header.items() if not _is_clock(k) and k not in ("CHECKSUM", "DATASUM")}
            cards_y = {k: v for k, v in y.header.items() if not _is_clock(k) and k not in ("CHECKSUM", "DATASUM")}
            if cards_x != cards_y:
                keys = sorted(k for k in set(cards_x) | set(cards_y) if cards_x.get(k) != cards_y.get(k))
                out.append(f"HDU {i} header cards {keys[:5]}")
            dx, dy = x.data, y.data
            if isinstance(x, (fits.BinTableHDU, fits.TableHDU)):
                dx, dy = (None if d is None else np.asarray(d).tobytes() for d in (dx, dy))
            else:
                dx, dy = (None if d is None else np.ascontiguousarray(d).tobytes() for d in (dx, dy))
            if dx != dy:
                out.append(f"HDU {i} data differs")
        return out


def file_diff(a: Path, b: Path, roots: tuple[str, str] = ("", "")) -> list[str]:
    """The differences between two files of the same name (an empty list when identical);
    ``roots``, the two folders, are read as one in JSON strings."""
    suffix = a.suffix.lower()
    if suffix in (".fits", ".fit"):
        return _fits_diff(a, b)
    if suffix == ".json":
        text_a, text_b = a.read_text(), b.read_text()
        if roots[0] and roots[1]:
            text_a, text_b = text_a.replace(roots[0], "<DIR>"), text_b.replace(roots[1], "<DIR>")
        return _json_diff(json.loads(text_a), json.loads(text_b))
    if suffix in TEXT_SUFFIXES:
        return [] if a.read_text() == b.read_text() else ["text differs"]
    return [] if a.read_bytes() == b.read_bytes() else ["bytes differ"]


def folder_diff(before: Path, after: Path) -> list[str]:
    """One line per file that differs, is missing on one side, or holds a different value."""
    names_a = {p.relative_to(before) for p in before.rglob("*") if p.is_file()}
    names_b = {p.relative_to(after) for p in after.rglob("*") if p.is_file()}
    out = [f"{n}: only in {before}" for n in sorted(names_a - names_b)]
    out += [f"{n}: only in {after}" for n in sorted(names_b - names_a)]
    roots = (str(before.resolve()), str(after.resolve()))
    for name in sorted(names_a & names_b):
        if name.suffix.lower() not in NOT_COMPARED:
            out += [f"{name}: {d}" for d in file_diff(before / name, after / name, roots)]
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__)
        return 2
    before, after = (Path(p) for p in argv)
    diffs = folder_diff(before, after)
    for line in diffs:
        print(line)
    files = [p for p in before.rglob("*") if p.is_file()]
    skipped = sum(1 for p in files if p.suffix.lower() in NOT_COMPARED)
    print(f"{len(files) - skipped} files compared ({skipped} logs and PDFs not): "
          f"{'identical' if not diffs else f'{len(diffs)} difference(s)'}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
