"""The integrator's and the predictor's halo per separation from the true residual phase, on the
reference system (issue 18, items 2 and 5): the numbers of its closing note, reproducible.

Each case runs the closed loop as ``pwfc simulate --predictor`` does (the integrator while the
predictor trains on its POL, then the swap) and keeps the true residual OPD every
``--every`` frames over the last ``--eval-s`` seconds of each half (after ``loop.settle_s``).
The halo at theta lambda/D is the residual phase's spatial power spectrum summed over the ring
``[theta - 1/2, theta + 1/2)`` cycles per pupil (a speckle at theta lambda/D comes from the
spatial frequency theta / D; to first order in the phase, at any wavelength, so the ratio
integrator / predictor is the halo's, and > 1 means the predictor is better). The halves see
the same sky statistics, not the same sky (the paired protocol needs the science path); over
5 s each holds some 500 speckle lifetimes (9-13 ms at 3 lambda/D). The loop is e2e.halo's.

    python bench/halo_study.py CASE [--eval-s 5] [--every 10] [--integrator-only] [--set KEY=VALUE ...]

``--integrator-only`` keeps the integrator's halo alone (no training), e.g. to compare two
calibrations of the same loop.

CASE names the output (``bench/results/halo_CASE.json``); ``--set`` overrides the reference
config (configs/keck_pywfs.toml) as ``pwfc --set`` does.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from e2e.config import load_config  # noqa: E402
from e2e.halo import SEPARATIONS_LOD, halo_study  # noqa: E402


def run(overrides: list[str], eval_s: float, every: int, with_predictor: bool) -> dict:
    """One case: the halos of each half, their ratio (integrator / predictor)."""
    t0 = time.perf_counter()
    cfg = load_config(ROOT / "configs" / "keck_pywfs.toml", overrides)
    halo = halo_study(cfg, eval_s, every, with_predictor)
    out = {"overrides": overrides, "eval_s": eval_s, "every": every, "frames": halo["frames"],
           "separations_lod": SEPARATIONS_LOD.tolist(), "halo_integrator": halo["integrator"].tolist()}
    if with_predictor:
        out.update(halo_predictor=halo["predictor"].tolist(), ratio=(halo["integrator"] / halo["predictor"]).tolist())
    out["wall_s"] = time.perf_counter() - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case")
    ap.add_argument("--eval-s", type=float, default=5.0)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--integrator-only", action="store_true")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    result = run(args.overrides, args.eval_s, args.every, not args.integrator_only)
    out = ROOT / "bench" / "results" / f"halo_{args.case}.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: (np.round(v, 3).tolist() if k.startswith("ratio") else v) for k, v in result.items()
                      if not k.startswith("halo") or args.integrator_only}))


if __name__ == "__main__":
    main()
