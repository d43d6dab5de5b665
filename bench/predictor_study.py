"""The predictor study of issue 3, with `pwfc simulate` on the reference system: the numbers of its
closing note, reproducible. Each case is one `pwfc simulate` run (train on the integrator's POL,
switch, predict); the script prints one JSON object with the summaries' ratios and, for the
vibration cases, the residual power of the 60 Hz line in the closed-loop PSD.

    python bench/predictor_study.py [--quick] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SERVO = ["atmosphere.wind_speed_scale=2.0", "wfs.guide_star_mag_h=5.0", "target.mag_h=5.0",
         "loop.save_vectors=false"]
# the integrator is [controller] at Keck's settings (the reference config); the predictor's law as
# the paper's dataset 2 but HO gain as the integrator's, so CL_filt compares like with like
PRED = ["predictor.gain=0.3", "predictor.mixing=0.5", "predictor.lag=2.0",
        "predictor.ho_gain=0.4"]


def cases(quick: bool) -> dict[str, tuple[list[str], int]]:
    t_eof, t_rl, n_pred = (10000, 3000, 3000) if quick else (30000, 5000, 10000)
    eof = PRED + ["predictor.kind=eof", "predictor.alpha=1.0", "predictor.order=10", f"predictor.training_frames={t_eof}"]
    eof5 = PRED + ["predictor.kind=eof", "predictor.alpha=1.0", "predictor.order=5", f"predictor.training_frames={t_eof}"]
    rl = PRED + ["predictor.kind=rlmmse", "predictor.delta=1.0", f"predictor.training_frames={t_rl}"]
    vib = ["vibration.frequency_hz=60.0", "vibration.amplitude_mas=3.0", "vibration.axis_deg=30.0",
           "loop.save_vectors=true", "loop.vector_decimation=1"]
    return {
        "servo_eof_s0t10": (SERVO + eof, t_eof + n_pred),
        "servo_rlmmse_s3t5": (SERVO + rl + ["predictor.order=5", "predictor.spatial_order=3"], t_rl + n_pred),
        "servo_rlmmse_s1t10": (SERVO + rl + ["predictor.order=10", "predictor.spatial_order=1"], t_rl + n_pred),
        "lag1_delay1.7": (SERVO + eof5 + ["predictor.lag=1.0"], t_eof + n_pred),
        "lag2_delay1.7": (SERVO + eof5 + ["predictor.lag=2.0"], t_eof + n_pred),
        "lag1.7_delay1.7": (SERVO + eof5 + ["predictor.lag=1.7"], t_eof + n_pred),
        "vib_eof_pol": (SERVO[:-1] + vib + eof5, t_eof + n_pred),
        "vib_eof_closed_loop": (SERVO[:-1] + vib + eof5 + ["predictor.train_on=closed_loop"], t_eof + n_pred),
    }


def line_power(telemetry: Path, f0: float, frame_rate: float, predictor: bool) -> float:
    """Residual power (nm^2) of the line at ``f0`` in the Welch PSD of CL_FILT (mean over
    actuators), in the frames where the predictor is on (or all, for the integrator)."""
    from astropy.io import fits
    from scipy.signal import welch

    with fits.open(telemetry) as hdul:
        v = np.asarray(hdul["CL_FILT"].data, dtype=float) * 600.0  # nm
        on = np.asarray(hdul["STREAMS"].data["predictor_on"], dtype=bool)
    rows = on if predictor else ~on
    f, p = welch(v[rows][100:], fs=frame_rate, nperseg=1000, axis=0)
    p = p.mean(axis=1)
    band = (f > f0 - 3) & (f < f0 + 3)
    side = ((f > f0 - 15) & (f < f0 - 6)) | ((f > f0 + 6) & (f < f0 + 15))
    return float((p[band] - np.median(p[side])).sum() * (f[1] - f[0]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter training and runs")
    parser.add_argument("--out", default="/tmp/pwfc-predictor-study")
    parser.add_argument("--only", nargs="*", default=None)
    args = parser.parse_args()
    out = Path(args.out)
    results = {}
    for name, (overrides, frames) in cases(args.quick).items():
        if args.only and name not in args.only:
            continue
        run = out / name
        cmd = [sys.executable, "-m", "e2e.cli", "simulate", str(ROOT / "configs" / "keck_pywfs.toml"), "--out", str(run),
               "--overwrite", "--seconds", str(frames / 1000), "--predictor"]
        for o in overrides:
            cmd += ["--set", o]
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PWFC_PROGRESS": ""})
        if proc.returncode != 0:
            results[name] = {"error": proc.stderr.strip()[-500:]}
            continue
        s = json.loads((run / "summary.json").read_text())
        entry = {k: s.get(k) for k in ("ratios", "switch_frame", "frames_per_second", "predictor_fit_seconds")}
        entry["integrator"] = {k: s["integrator"][k] for k in ("cl_filt_nm_median", "cl_full_nm_median",
                                                               "residual_nm_median", "strehl_h_median")} \
            if s.get("integrator") else None
        entry["predictor"] = {k: s["predictor"][k] for k in ("cl_filt_nm_median", "cl_full_nm_median",
                                                             "residual_nm_median", "strehl_h_median")} \
            if s.get("predictor") and s["predictor"]["n_frames"] else None
        if name.startswith("vib"):
            entry["line_60hz_power_nm2"] = {
                "integrator": line_power(run / "telemetry.fits", 60.0, 1000.0, predictor=False),
                "predictor": line_power(run / "telemetry.fits", 60.0, 1000.0, predictor=True)}
        results[name] = entry
        print(name, json.dumps(entry), file=sys.stderr, flush=True)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
