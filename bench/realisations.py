"""Frames with the speckle statistics of a whole 27 s exposure, against the exact mode (issue 19,
item 2): the mean halo and the per-pixel frame-to-frame variance at 2-6 lambda/D, integrator and
predictor, of datasets observed with the same config.

The datasets come from ``pwfc observe`` on the quickstart's system (its config without the
``[[dataset]]`` entry, here ``QS``), paired, 4 frames per controller, no dropped frame:

    # exact: the whole 27 s of every frame simulated (about 45 min per run on one core)
    pwfc observe QS --set science.ao_seconds_per_frame=27 --set science.segments_per_frame=1 \\
        --set observation.frames_per_controller=4 --set observation.drop_frames=0 --out EXACT
    # the quickstart's 10 segments of 25 ms, rescaled to the exposure (the default) ...
    pwfc observe QS --set observation.frames_per_controller=4 --set observation.drop_frames=0 --out EXPO
    # ... and as they are
    ... --set science.frame_statistics=segments --out SEG

    python bench/realisations.py --exact EXACT [EXACT2 ...] --compare EXPO [EXPO2 ...] \\
        --compare SEG [...] --out bench/results/realisations_validation.json

Several folders after one flag are pooled (different seeds: the per-pixel variance is taken about
each folder's own mean, with its degrees of freedom). For each annulus (1 lambda/D wide at 2, 3,
4, 5, 6 lambda/D, and 2-6 whole) and controller it writes the halo (mean DN above the median at
14-17 lambda/D), the per-pixel variance, the detector's share of it (Poisson of the mean + read
noise, DN^2) and each compared set's ratios to the exact mode, with a standard error from the
spread of the ratio over 8 azimuthal sectors.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from astropy.io import fits

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RINGS_LOD = [2.0, 3.0, 4.0, 5.0, 6.0]
SECTORS = 8


def _frames(folder: Path, half: str) -> tuple[np.ndarray, dict]:
    cube = fits.getdata(folder / half / "cube.fits").astype(float)
    header = fits.getheader(folder / half / "cube.fits")
    return cube, {"summary": json.loads((folder / "summary.json").read_text()), "coadds": header["COADDS"]}


def statistics(folders: list[Path], half: str, gain_e_per_dn: float, read_noise_e: float) -> dict:
    """Per-pixel maps pooled over ``folders``: mean (DN), variance about each folder's mean
    (DN^2, its degrees of freedom summed) and the detector's variance; the geometry."""
    sums, mean_sum, n_frames, dof = 0.0, 0.0, 0, 0
    for folder in folders:
        cube, meta = _frames(folder, half)
        sums = sums + ((cube - cube.mean(axis=0)) ** 2).sum(axis=0)
        mean_sum = mean_sum + cube.sum(axis=0)
        n_frames += cube.shape[0]
        dof += cube.shape[0] - 1
        lod_px = meta["summary"]["lambda_over_d_px"]
        coadds = meta["coadds"]
    mean = mean_sum / n_frames
    var = sums / dof
    noise = np.clip(mean, 0, None) / gain_e_per_dn + read_noise_e ** 2 * coadds / gain_e_per_dn ** 2
    n = mean.shape[0]
    y, x = np.indices(mean.shape) - n // 2
    radius = np.hypot(x, y) / lod_px
    sector = ((np.arctan2(y, x) + np.pi) / (2 * np.pi) * SECTORS).astype(int) % SECTORS
    floor = np.median(mean[(radius >= 14) & (radius <= 17)])
    return {"mean": mean - floor, "var": var, "noise": noise, "radius": radius, "sector": sector,
            "frames": n_frames, "dof": dof}


def ring_values(stats: dict, lo: float, hi: float) -> dict:
    """Halo, variance and detector variance over the annulus [lo, hi) lambda/D, and per sector."""
    ring = (stats["radius"] >= lo) & (stats["radius"] < hi)
    out = {k: float(stats[k][ring].mean()) for k in ("mean", "var", "noise")}
    out["sectors"] = {k: [float(stats[k][ring & (stats["sector"] == s)].mean()) for s in range(SECTORS)]
                      for k in ("mean", "var", "noise")}
    return out


def ratio(a: dict, b: dict, key: str, minus_noise: bool = False) -> tuple[float, float]:
    """a / b of ``key`` over the annulus and its standard error from the 8 sectors' ratios."""
    def value(d, s=None):
        v = d[key] if s is None else d["sectors"][key][s]
        if minus_noise:
            v -= d["noise"] if s is None else d["sectors"]["noise"][s]
        return v
    r = value(a) / value(b)
    per_sector = [value(a, s) / value(b, s) for s in range(SECTORS)]
    return r, float(np.std(per_sector, ddof=1) / np.sqrt(SECTORS))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exact", nargs="+", type=Path, required=True)
    ap.add_argument("--compare", nargs="+", type=Path, action="append", required=True)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "realisations_validation.json")
    args = ap.parse_args()
    from e2e.config.science import ScienceConfig

    sc = ScienceConfig()
    gain, read = sc.gain_e_per_dn, sc.read_noise_e
    result = {"exact": [str(p) for p in args.exact], "compared": [], "rings_lod": RINGS_LOD}
    bands = [(r - 0.5, r + 0.5) for r in RINGS_LOD] + [(2.0, 6.0)]
    for half in ("integrator", "predictor"):
        ref = statistics(args.exact, half, gain, read)
        ref_rings = [ring_values(ref, lo, hi) for lo, hi in bands]
        result.setdefault("exact_rings", {})[half] = [{k: v for k, v in r.items() if k != "sectors"} for r in ref_rings]
        for folders in args.compare:
            st = statistics(folders, half, gain, read)
            summaries = [json.loads((f / "summary.json").read_text()) for f in folders]
            entry = {"folders": [str(f) for f in folders], "half": half, "frames": st["frames"],
                     "frames_exact": ref["frames"],
                     "frame_statistics": summaries[0].get("frame_statistics"),
                     "speckle": [s.get("speckle", {}).get(half) for s in summaries], "bands": []}
            for (lo, hi), r_ref in zip(bands, ref_rings):
                r = ring_values(st, lo, hi)
                entry["bands"].append({
                    "lod": [lo, hi],
                    "halo_ratio": ratio(r, r_ref, "mean"),
                    "variance_ratio": ratio(r, r_ref, "var"),
                    "variance_above_detector_ratio": ratio(r, r_ref, "var", minus_noise=True),
                    "detector_share_exact": r_ref["noise"] / r_ref["var"],
                })
            result["compared"].append(entry)
            whole = entry["bands"][-1]
            print(f"{half:10s} {entry['frame_statistics']:9s} 2-6 lambda/D: halo {whole['halo_ratio'][0]:.3f} "
                  f"+- {whole['halo_ratio'][1]:.3f}, variance {whole['variance_ratio'][0]:.3f} "
                  f"+- {whole['variance_ratio'][1]:.3f}, above the detector's "
                  f"{whole['variance_above_detector_ratio'][0]:.3f} +- {whole['variance_above_detector_ratio'][1]:.3f} "
                  f"(detector {whole['detector_share_exact']:.2f} of the exact variance)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
