"""The boiling time through the loop (``pwfc sky-loop``): what the POL's roughness reads for a
known boiling, found by running the sky that ``pwfc sky`` measured through the user's system.

``pwfc sky`` reads the boiling rate from the term linear in the lag of the POL modes' structure
functions (:mod:`pipelines.boiling`). At the actuators that is the sky's own rate; through a
pyramid's closed loop it is not: on the quickstart's system the POL reads ``a + b r`` for a sky
boiling at rate ``r``, a line (a = 0.085/s, b = 0.485, measured at r = 0, 0.33, 1 and 3.3/s:
docs/SCIENCE.md, "What telemetry says"). The POL passes the turbulence's increments at the
pyramid's optical gain, below 1 in closed loop, and the rest of it is the DM's own smooth past,
so it looks less rough than the sky; ``a`` is what the loop's own errors add. Neither number
belongs to the sky, and neither can be read from the telemetry alone.

So the measured sky is simulated through the system twice, ``seconds`` each, with the system's
seed: as pure frozen flow (its reading is ``a``) and boiling at ``PROBE_FACTOR`` times the
POL's reading (the second point of the line). The sky's rate is then ``(measured - a) / b``,
with a first-order 68 % interval from the three readings' jackknife sds (sampling only).
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from .config.base import ConfigError

PROBE_FACTOR = 2.0
"""The second calibration run boils at this many times the POL's reading: near where the sky's
rate lies when the loop's slope is about 1/2 (0.485 on the quickstart's system), so that the
line is measured where it is used (choice; the line is straight from 0 to 3.3/s, measured)."""


def _read_sky(sky: Path) -> tuple[dict, dict]:
    """(sky.json, atmosphere.toml's ``[atmosphere]``) of a ``pwfc sky`` folder, checked."""
    from .config.base import read_toml

    record = sky / "sky.json"
    try:
        data = json.loads(record.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{record} cannot be read as pwfc sky's record ({exc.__class__.__name__}): give the folder "
                          "pwfc sky wrote.") from None
    if not isinstance(data, dict) or "boiling_rate_hz" not in data or "frame_rate_hz" not in data:
        raise ConfigError(f"{record} has no boiling_rate_hz: it was not written by this version of pwfc sky "
                          "(run pwfc sky again).")
    if data["boiling_rate_hz"] is None:
        raise ConfigError(f"{record} holds no boiling rate ({data.get('boiling_note', '')}): there is nothing to "
                          "calibrate.")
    if not (sky / "atmosphere.toml").is_file():
        raise ConfigError(f"{sky / 'atmosphere.toml'} does not exist: pwfc sky found no layer to simulate.")
    return data, read_toml(sky / "atmosphere.toml")["atmosphere"]


def system_config(config: str | Path):
    """The system of ``config``: a pwfc config, or a campaign's first dataset (its seed too)."""
    from .config import load_config
    from .config.base import read_toml
    from .config.campaign import load_campaign

    return load_campaign(config).datasets[0].config if "dataset" in read_toml(config) else load_config(config)


def _copy_config(system, measured: dict, **atmosphere):
    """The system's config with the measured ``[atmosphere]`` (the system's own evolution
    settings kept) and ``atmosphere`` on top, validated."""
    from .config import config_from_dict

    data = system.model_dump(exclude_none=True)
    kept = {k: v for k, v in data["atmosphere"].items()
            if k not in ("profile", "wind_direction_deg", "r0_m", "layers", "wind_speed_scale", "outer_scale_m",
                         "boiling_time_s", "frozen_fraction")}
    measured = {k: v for k, v in measured.items() if k not in ("boiling_time_s", "frozen_fraction")}
    return config_from_dict({**data, "atmosphere": {**kept, **measured, **atmosphere}}, "the measured sky")


def calibrated_toml(measured: dict, result: dict, source: Path, config) -> str:
    """The measured ``[atmosphere]`` with the boiling time calibrated through the loop (pure
    frozen flow where the sky's rate is below pwfc sky's floor), as TOML."""
    lo, hi = result["boiling_time_68_s"]
    lines = [f"# {source}, the boiling time calibrated through the loop of {config} by pwfc sky-loop",
             f"# (68 %: {lo if lo is not None else 'inf'} s to {hi if hi is not None else 'none'})", "[atmosphere]"]
    atmosphere = {k: v for k, v in measured.items() if k not in ("boiling_time_s", "frozen_fraction", "layers")}
    if result["boiling_time_s"] is None:
        atmosphere["frozen_fraction"] = 1.0
    else:
        atmosphere["boiling_time_s"] = result["boiling_time_s"]
    lines += [f"{key} = {json.dumps(value)}" for key, value in atmosphere.items()]
    for layer in measured.get("layers", []):
        lines += ["[[atmosphere.layers]]"] + [f"{key} = {json.dumps(value)}" for key, value in layer.items()]
    return "\n".join(lines) + "\n"


def line_through(measured: tuple[float, float], frozen: tuple[float, float], probe: tuple[float, float],
                 probe_rate_hz: float) -> tuple[float, float]:
    """(the sky's rate 1/s, its sd) from the POL's reading ``measured`` (rate, sd), the frozen
    run's ``frozen`` and the probe's ``probe``, the probe boiling at ``probe_rate_hz``: the line
    ``reading = a + b rate`` through the two runs, inverted; the sd to first order."""
    (m, sm), (a, sa), (p, sp) = measured, frozen, probe
    if p - a <= 0:
        raise ConfigError(f"the loop's POL reads the same roughness ({p:.3g}/s) boiling at {probe_rate_hz:.3g}/s as "
                          f"frozen ({a:.3g}/s): this system's telemetry does not measure boiling.")
    slope = (p - a) / probe_rate_hz
    rate = (m - a) / slope
    d_m, d_a, d_p = 1 / slope, (m - p) / (slope * (p - a)), -(m - a) / (slope * (p - a))
    return rate, float(np.sqrt((d_m * sm) ** 2 + (d_a * sa) ** 2 + (d_p * sp) ** 2))


def calibrate_boiling(sky: str | Path, config: str | Path, out: str | Path, seconds: float | None = None,
                      overwrite: bool = False, _labels: dict | None = None) -> dict:
    """The sky's boiling time through ``config``'s loop, as ``pwfc sky-loop`` (module docstring).

    Parameters
    ----------
    sky : str or Path
        A folder ``pwfc sky`` wrote (``sky.json``, ``atmosphere.toml``).
    config : str or Path
        The system that recorded the telemetry (a pwfc TOML config): its PyWFS, loop, controller,
        star and seed.
    out : str or Path
        Output folder (new, empty, or with ``overwrite`` its own): ``atmosphere.toml`` with the
        calibrated boiling time, and ``boiling_loop.json``.
    seconds : float, optional
        Each calibration run's length (s); default the telemetry's own (the same sampling noise).

    Returns
    -------
    dict
        ``boiling_loop.json``: the three readings (rate, sd in 1/s), the line's ``offset_hz`` and
        ``slope``, and ``boiling_time_s`` with ``boiling_time_68_s``.
    """
    from pipelines.io import atomic_path, write_json
    from pipelines.sky_estimate import NO_BOILING_RATE_HZ, pol_boiling_rate
    from pwfc_files.folders import API

    from .api import simulate
    from .io import OutputFolder

    sky = Path(sky)
    record, measured = _read_sky(sky)
    system = system_config(config)
    seconds = float(seconds if seconds is not None else record["frames"] / record["frame_rate_hz"])
    if not (np.isfinite(seconds) and seconds * system.wfs.frame_rate_hz >= 4 * 2048):
        raise ConfigError(f"--seconds {seconds:g} is too short: the boiling fit reads at least {4 * 2048} frames "
                          f"({4 * 2048 / system.wfs.frame_rate_hz:g} s at {system.wfs.frame_rate_hz:g} Hz).")
    rate_m = (record["boiling_rate_hz"], record["boiling_rate_sd_hz"])
    probe_rate = PROBE_FACTOR * max(rate_m[0], NO_BOILING_RATE_HZ)
    runs = {"frozen": _copy_config(system, measured, frozen_fraction=1.0),
            "probe": _copy_config(system, measured, boiling_time_s=1.0 / probe_rate)}
    folder = OutputFolder(out, "sky-loop", overwrite=overwrite, labels=_labels or API)
    folder.check()
    readings = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg in runs.items():
            simulate(cfg, seconds, slopes=True).write_aot(Path(tmp) / f"{name}.fits")
            readings[name] = pol_boiling_rate(Path(tmp) / f"{name}.fits")
    rate, sd = line_through(rate_m, readings["frozen"], readings["probe"], probe_rate)
    to_time = lambda r: None if r < NO_BOILING_RATE_HZ else round(1.0 / r, 3)
    result = {"sky": str(sky), "config": str(config), "seconds": seconds,
              "measured_rate_hz": rate_m, "frozen_rate_hz": list(readings["frozen"]),
              "probe_boiling_rate_hz": probe_rate, "probe_rate_hz": list(readings["probe"]),
              "offset_hz": readings["frozen"][0], "slope": (readings["probe"][0] - readings["frozen"][0]) / probe_rate,
              "boiling_rate_hz": rate, "boiling_rate_sd_hz": sd,
              "boiling_time_s": to_time(rate), "boiling_time_68_s": [to_time(rate + sd), to_time(rate - sd)]}
    with folder.writing():
        write_json(folder.root / "boiling_loop.json", result)
        with atomic_path(folder.root / "atmosphere.toml") as tmp:
            Path(tmp).write_text(calibrated_toml(measured, result, sky / "atmosphere.toml", config))
    return result
