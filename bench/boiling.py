"""The boiling time read back from POL (``pipelines.boiling``: the modes' roughness at 1-8 ms),
at the actuators and through the quickstart's loop. Prints ONE JSON object.

    python bench/boiling.py [--seconds 35] [--keep DIR]

- **At the actuators**: the quickstart's sky (KAON 303, winds doubled) sampled on the 21 x 21
  actuator grid (tests/test_frozen_flow.py's), 12 s, boiling at 0.3, 1 and 3 s and pure frozen
  flow.
- **Through the loop**: the same skies run through the quickstart's system (its first replica,
  ``--seconds`` s each, the same seed) as AOT files (kept in ``--keep`` and reused from there);
  the POL's reading of each, and the line ``reading = a + b rate`` through them.
- **Calibrated**: the 1 s sky's reading put through ``pwfc sky-loop``'s line, measured on the
  sky that ``pwfc sky`` wrote from the same telemetry (the runs ``copy_frozen`` and
  ``copy_probe``, the probe at the reading's own rate).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

SKIES = {"boiling_0.3s": {"boiling_time_s": 0.3}, "boiling_1s": {"boiling_time_s": 1.0},
         "boiling_3s": {"boiling_time_s": 3.0}, "frozen": {"frozen_fraction": 1.0}}
FILES = {"boiling_0.3s": "b03", "boiling_1s": "b1", "boiling_3s": "b3", "frozen": "fz"}


def at_actuators() -> dict:
    from e2e.config import AtmosphereConfig
    from pipelines import boiling
    from pipelines import layer_model as lm
    from test_frozen_flow import N, PITCH, RATE, actuators, sampled_sky

    ij = actuators()[1]
    model = lm.LayerModel(ij, N, PITCH, 20.0)
    moment = boiling.k_moment(model.weights, model.kx_fine, model.ky_fine, PITCH)
    out = {}
    for name, atm in SKIES.items():
        c = lm.mode_coefficients(sampled_sky(AtmosphereConfig(wind_speed_scale=2.0, **atm), 12.0), ij, N, PITCH)
        rate, sd = boiling.boiling_rate(c, RATE, moment)
        out[name] = {"rate_hz": rate, "sd_hz": sd, "boiling_time_s": 1 / rate}
    return out


def loop_run(path: Path, cfg, seconds: float) -> Path:
    import e2e

    if not path.exists():
        e2e.simulate(cfg, seconds, slopes=True).write_aot(path)
    return path


def through_loop(keep: Path, seconds: float) -> dict:
    from e2e.config.campaign import load_campaign
    from e2e.sky_loop import copy_config, line_through
    from pipelines.sky_estimate import given_layers, measure_sky

    def pol_boiling_rate(path):
        r = given_layers(path, [])
        return r["boiling_rate_hz"], r["boiling_rate_sd_hz"]

    cfg = load_campaign(ROOT / "configs" / "quickstart.toml").datasets[0].config
    out = {}
    for name, atm in SKIES.items():
        run = cfg.model_copy(update={"atmosphere": cfg.atmosphere.model_copy(update=atm)})
        rate, sd = pol_boiling_rate(loop_run(keep / f"{FILES[name]}.fits", run, seconds))
        out[name] = {"true_rate_hz": 0.0 if name == "frozen" else 1 / atm["boiling_time_s"], "rate_hz": rate, "sd_hz": sd}
    true = np.array([v["true_rate_hz"] for v in out.values()])
    read = np.array([v["rate_hz"] for v in out.values()])
    b, a = np.polyfit(true, read, 1)
    out["line"] = {"offset_hz": a, "slope": b, "max_residual_hz": float(np.max(np.abs(read - (a + b * true))))}
    sky = measure_sky(keep / "b1.fits")
    measured = {"profile": "custom", "r0_m": sky.r0_m,
                "layers": [{k: lay[k] for k in ("cn2_fraction", "speed_mps", "direction_deg")} for lay in sky.layers]}
    m = (sky.boiling_rate_hz, sky.boiling_rate_sd_hz)
    frozen = pol_boiling_rate(loop_run(keep / "cfz.fits", copy_config(cfg, measured, frozen_fraction=1.0), seconds))
    probe = pol_boiling_rate(loop_run(keep / "c18.fits", copy_config(cfg, measured, boiling_time_s=1 / m[0]), seconds))
    rate, sd = line_through(m, frozen, probe, m[0])
    out["calibrated_1s"] = {"layers": measured["layers"], "measured_hz": m, "copy_frozen_hz": frozen, "copy_probe_hz": probe,
                            "probe_boiling_rate_hz": m[0], "rate_hz": rate, "sd_hz": sd,
                            "boiling_time_s": 1 / rate, "boiling_time_68_s": [1 / (rate + sd), 1 / (rate - sd)]}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=35.0)
    parser.add_argument("--keep", type=Path, required=True, help="folder of the loop runs' AOT files (made if absent)")
    args = parser.parse_args()
    args.keep.mkdir(parents=True, exist_ok=True)
    print(json.dumps({"seconds": args.seconds, "at_actuators": at_actuators(),
                      "through_loop": through_loop(args.keep, args.seconds)}, indent=1))


if __name__ == "__main__":
    main()
