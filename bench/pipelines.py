"""Benchmark: an integrator/predictor pair of 30-frame 256 x 256 cubes -> both contrast curves
and the gain (target: at most 60 s on the 2-core development machine).

Prints one JSON object: ``pair_seconds`` (the pipeline: rotation matching, crop to 10 lambda/D
plus the 2-FWHM margin VIP needs, median ADI, contrast curves, gain), the crop, the gain at
3 lambda/D, and, unless ``--skip-naive``, ``naive_pair_seconds``: the two VIP contrast curves on
the uncropped 256 x 256 frames. That is not a speed-up reference: it computes a different,
longer curve (out to the frame's edge, beyond the DM control radius); it shows what the crop to
the region that matters saves.

Usage: python bench/pipelines.py [--skip-naive] [--nproc N]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from pipelines import contrast, process, synthetic  # noqa: E402

N_FRAMES, SIZE = 30, 256
LOD_PX = 3.776e-6 / 10.95 * 206264.806 / 0.009971  # NIRC2 L' narrow camera: 7.13 px
FWHM_PX = synthetic.AIRY_FWHM_LOD * LOD_PX
ROTATION_DEG = 40.0


def make_pair(seed: int = 0):
    """Synthetic coronagraphic cubes (predictor: half the quasi-static aberration), angles, PSF."""
    cube_int, starphot = synthetic.coronagraphic_cube(N_FRAMES, SIZE, LOD_PX, quasi_rms_rad=0.08,
                                                      seed=seed)
    cube_pred, _ = synthetic.coronagraphic_cube(N_FRAMES, SIZE, LOD_PX, quasi_rms_rad=0.04,
                                                seed=seed + 1)
    ang_int = synthetic.parallactic_angles(N_FRAMES, ROTATION_DEG, -ROTATION_DEG)
    ang_pred = synthetic.parallactic_angles(N_FRAMES, ROTATION_DEG, 0.0)
    psf = synthetic.centred_crop(synthetic.perfect_psf(SIZE, LOD_PX), int(np.ceil(3 * LOD_PX)))
    psf *= starphot / contrast.starphot(psf, FWHM_PX)
    return cube_int, ang_int, cube_pred, ang_pred, psf, starphot


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-naive", action="store_true", help="skip the uncropped reference")
    parser.add_argument("--nproc", type=int, default=1)
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    cube_int, ang_int, cube_pred, ang_pred, psf, starphot = make_pair()
    settings = process.ContrastSettings(fwhm_px=FWHM_PX, pxscale_arcsec=0.009971,
                                        starphot=starphot, lod_px=LOD_PX, nproc=args.nproc)
    t0 = time.perf_counter()
    pair = process.process_pair(cube_int, ang_int, cube_pred, ang_pred, psf, settings)
    pair_s = time.perf_counter() - t0
    result = {"pair_seconds": round(pair_s, 2), "target_seconds": 60,
              "n_frames": N_FRAMES, "frame_px": SIZE,
              "cropped_frame_px": int(pair.integrator.final_frame.shape[-1]),
              "lambda_over_d_px": round(LOD_PX, 3), "fwhm_px": round(FWHM_PX, 3),
              "outer_lod": settings.outer_lod, "n_separations": int(pair.gain.size),
              "max_sep_lod": round(float(pair.integrator.sep_lod.max()), 2),
              "gain_at_3_lod": round(pair.gain_3lod, 3), "nproc": args.nproc,
              "imlib": settings.imlib}
    if not args.skip_naive:
        naive = process.ContrastSettings(**{**settings.as_dict(), "lod_px": None,
                                            "crop_radius_px": None})
        t0 = time.perf_counter()
        process.process_pair(cube_int, ang_int, cube_pred, ang_pred, psf, naive)
        result["naive_pair_seconds"] = round(time.perf_counter() - t0, 2)
        result["naive_frame_px"] = SIZE - 1  # largest odd crop centred on VIP's centre pixel
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
