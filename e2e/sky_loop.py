"""The sky through the loop (``pwfc sky-loop``): what the telemetry of the recording system reads
for a known sky, found by running the sky that ``pwfc sky`` measured through that system.

``pwfc sky`` reads the boiling rate from the term linear in the lag of the POL modes' structure
functions (:mod:`pipelines.boiling`). At the actuators that is the sky's own rate; through a
pyramid's closed loop it is not: on the quickstart's system the POL reads ``a + b r`` for a sky
boiling at rate ``r``, a line (a = 0.071/s, b = 0.487, measured at r = 0, 0.33, 1 and 3.3/s:
docs/SCIENCE.md, "What telemetry says"): it looks less rough than the sky, likely because it
passes the turbulence's increments at the pyramid's optical gain, below 1 in closed loop, the
rest of it the DM's own smooth past (not isolated); ``a`` is what the loop's own errors add. Neither number
belongs to the sky, and neither can be read from the telemetry alone. The layers' Cn2 shares and
r0 are read through the same loop, with biases of their own (the ground layer's share 0.32 for
0.40; docs/SCIENCE.md).

So the measured sky is simulated through the system in rounds of two runs, ``seconds`` each,
with a seed of its own (``SEED_OFFSET``): as pure frozen flow (its boiling reading is ``a``) and boiling at ``PROBE_FACTOR`` times
the POL's reading (the second point of the line). Each run is read as the telemetry was, its
winds given (:func:`pipelines.sky_estimate.given_layers`). The sky's boiling rate is then
``(measured - a) / b``, with a first-order 68 % interval from the three readings' jackknife sds
(sampling only); each share, and r0, is the measured one less its bias, the runs' mean reading
less what they were given (the bootstrap's bias correction, Efron & Tibshirani 1993, ch. 10: it
holds where the bias changes little between the sky the runs are given and the truth). So the
last round gives the runs the shares the round before corrected, nearer the truth than the
measured ones, and the result is read from it: where the runs held a layer at twice its share
(the 58 m/s layers the search adds, on the quickstart's sky), their frozen flow read rougher, and
the boiling time came out 29 % long.

Given the telemetry itself, the runs serve once more: they hold exactly the layers ``pwfc sky``
found, so what their spectra show beyond those layers' modelled peaks is the model's mismatch
through this loop, and what the telemetry shows beyond it is a layer ``pwfc sky`` missed
(:mod:`pipelines.missed_layers`). A round that finds one is run again with it, so that its share
and the others' are calibrated by runs that hold it (``MAX_ROUNDS``).
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from .config.base import ConfigError

PROBE_FACTOR = 2.0
"""The second calibration run boils at this many times the POL's reading: near where the sky's
rate lies when the loop's slope is about 1/2 (0.49 on the quickstart's system), so that the
line is measured where it is used (choice; the line is straight from 0 to 3.3/s, measured)."""

SEED_OFFSET = 1
"""The calibration runs draw their sky with the system's seed plus this: a realisation
independent of the telemetry's where the telemetry is the simulator's own (same seed, the same
screens), so that the bias removed is the estimator's, not one realisation's (choice)."""


MEASURED_KEYS = ("profile", "wind_direction_deg", "r0_m", "layers", "wind_speed_scale", "outer_scale_m",
                 "boiling_time_s", "frozen_fraction")
"""The ``[atmosphere]`` keys that describe the sky, which the measured sky replaces; the system's
others (its evolution model, ...) are kept."""


def _read_sky(sky: Path) -> tuple[dict, dict]:
    """(sky.json, atmosphere.toml's ``[atmosphere]``) of a ``pwfc sky`` folder, checked."""
    from .config.base import read_toml

    record = sky / "sky.json"
    try:
        data = json.loads(record.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{record} cannot be read as pwfc sky's record ({exc.__class__.__name__}): give the folder "
                          "pwfc sky wrote.") from None
    needed = ("boiling_rate_hz", "boiling_rate_sd_hz", "frame_rate_hz", "frames", "layers", "outer_scale_m")
    if not isinstance(data, dict) or any(key not in data for key in needed):
        raise ConfigError(f"{record} has no boiling_rate_hz (or another of {', '.join(needed)}): it was not written "
                          "by this version of pwfc sky (run pwfc sky again).")
    if not (isinstance(data["layers"], list) and all(isinstance(x, (int, float)) and x > 0 for x in
                                                     (data["frames"], data["frame_rate_hz"], data["outer_scale_m"]))):
        raise ConfigError(f"{record} is damaged: its layers, frames, frame_rate_hz or outer_scale_m are not what pwfc "
                          "sky writes (run pwfc sky again).")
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


def copy_config(system, measured: dict, seed: int | None = None, **atmosphere):
    """The system's config with the measured ``[atmosphere]`` (the system's own evolution
    settings kept) and ``atmosphere`` on top, and ``seed`` (default the system's), validated."""
    from .config import config_from_dict

    data = system.model_dump(exclude_none=True)
    kept = {k: v for k, v in data["atmosphere"].items() if k not in MEASURED_KEYS}
    measured = {k: v for k, v in measured.items() if k not in ("boiling_time_s", "frozen_fraction")}
    if seed is not None:
        data["seed"] = seed
    return config_from_dict({**data, "atmosphere": {**kept, **measured, **atmosphere}}, "the measured sky")


def calibrated_toml(measured: dict, result: dict, source: Path, config) -> str:
    """The measured ``[atmosphere]`` calibrated through the loop (``result``, ``sky_loop.json``):
    its boiling time (pure frozen flow where the sky's rate is below pwfc sky's floor), its
    layers' Cn2 shares and its r0, as TOML."""
    lo, hi = result["boiling_time_68_s"]
    lines = [f"# {source}, calibrated through the loop of {config} by pwfc sky-loop",
             f"# boiling time 68 %: {lo if lo is not None else 'inf'} s to {hi if hi is not None else 'none'}",
             "[atmosphere]"]
    atmosphere = {k: v for k, v in measured.items() if k not in ("boiling_time_s", "frozen_fraction", "layers")}
    if "corrected" in result["r0_m"]:
        atmosphere["r0_m"] = result["r0_m"]["corrected"]
    if result["boiling_time_s"] is None:
        atmosphere["frozen_fraction"] = 1.0
    else:
        atmosphere["boiling_time_s"] = result["boiling_time_s"]
    lines += [f"{key} = {json.dumps(value)}" for key, value in atmosphere.items()]
    for layer, share in zip(measured.get("layers", []), result["cn2_fractions"]["corrected"]):
        layer = {**layer, "cn2_fraction": round(share, 4)}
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


def corrected_shares(measured: list[float], given: list[float], read: list[list[float]]) -> list[float]:
    """Each layer's Cn2 share less its bias through the loop: the runs were ``given`` the shares
    and ``read`` back (one list per run); the bias is the mean of read less given (the bootstrap's
    bias correction, Efron & Tibshirani 1993, ch. 10), the result kept at 1e-4 or more and
    normalised."""
    bias = np.mean(np.asarray(read, dtype=float), axis=0) - np.asarray(given, dtype=float)
    shares = np.maximum(np.asarray(measured, dtype=float) - bias, 1e-4)
    return (shares / shares.sum()).tolist()


MAX_ROUNDS = 3
"""Rounds of calibration runs at most (choice): a round whose search against the runs finds a
missed layer is run again with it, at its measured share; once a round adds none (or has no
telemetry to search), one last round is run at the shares it corrected, and searches no more. On
the quickstart's sky the first round adds two layers, the second none, and the third is at the
corrected shares."""


def calibrate_sky(sky: str | Path, config: str | Path, out: str | Path, seconds: float | None = None,
                  overwrite: bool = False, telemetry: str | Path | None = None, frame_rate_hz: float | None = None,
                  actuators=None, units: str | None = None, _labels: dict | None = None) -> dict:
    """The sky ``pwfc sky`` measured, calibrated through ``config``'s loop, as ``pwfc sky-loop``
    (module docstring).

    Parameters
    ----------
    sky : str or Path
        A folder ``pwfc sky`` wrote (``sky.json``, ``atmosphere.toml``).
    config : str or Path
        The system that recorded the telemetry (a pwfc TOML config, or a campaign: its first
        dataset): its PyWFS, loop, controller, star and seed.
    out : str or Path
        Output folder (new, empty, or with ``overwrite`` its own): ``atmosphere.toml`` calibrated,
        and ``sky_loop.json``.
    seconds : float, optional
        Each calibration run's length (s); default the telemetry's own (the same sampling noise).
    telemetry : str or Path, optional
        The telemetry ``pwfc sky`` measured (with ``frame_rate_hz``, ``actuators`` and ``units``
        for a plain array, as :func:`pipelines.pol_input.read_pol`): with it, each round's runs
        also serve to search it for the layers ``pwfc sky`` missed
        (:mod:`pipelines.missed_layers`), and a round that finds one is run again with it
        (``MAX_ROUNDS``). ``seconds`` is then the telemetry's own.

    Returns
    -------
    dict
        ``sky_loop.json``: the last round's ``runs`` and readings; the boiling line's ``offset_hz``
        and ``slope``; ``boiling_time_s`` with ``boiling_time_68_s``; the layers' shares as
        measured, given to the runs, read back and corrected (``cn2_fractions``); r0 likewise
        (``r0_m``); each round's layers, readings and search (``rounds``), and the layers added
        (``added_layers``).
    """
    from pipelines.io import atomic_path, write_json
    from pipelines.sky_estimate import NO_BOILING_RATE_HZ
    from pwfc_files.folders import API

    from .io import OutputFolder

    sky = Path(sky)
    record, measured = _read_sky(sky)
    system = system_config(config)
    original = _read_original(telemetry, record, frame_rate_hz, actuators, units) if telemetry is not None else None
    if original is not None and system.wfs.frame_rate_hz != record["frame_rate_hz"]:
        raise ConfigError(f"the system of {config} runs at {system.wfs.frame_rate_hz:g} Hz and the telemetry at "
                          f"{record['frame_rate_hz']:g} Hz: give the config of the system that recorded it.")
    if original is not None and seconds is not None and round(seconds * record["frame_rate_hz"]) != record["frames"]:
        raise ConfigError(f"--seconds {seconds:g} is not the telemetry's length ({record['frames']} frames): the "
                          "search for missed layers compares runs as long as the telemetry.")
    seconds = float(seconds if seconds is not None else record["frames"] / record["frame_rate_hz"])
    if not (np.isfinite(seconds) and seconds * system.wfs.frame_rate_hz >= 4 * 2048):
        raise ConfigError(f"--seconds {seconds:g} is too short: the boiling fit reads at least {4 * 2048} frames "
                          f"({4 * 2048 / system.wfs.frame_rate_hz:g} s at {system.wfs.frame_rate_hz:g} Hz).")
    rate_m = (record["boiling_rate_hz"], record["boiling_rate_sd_hz"])
    probe_rate = PROBE_FACTOR * max(rate_m[0], NO_BOILING_RATE_HZ)
    seed = (system.seed + SEED_OFFSET) % 2 ** 63
    layers = measured.get("layers", [])
    if len(layers) != len(record["layers"]):
        raise ConfigError(f"{sky / 'atmosphere.toml'} has {len(layers)} layers and sky.json {len(record['layers'])}: "
                          "give the folder as pwfc sky wrote it.")
    folder = OutputFolder(out, "sky-loop", overwrite=overwrite, labels=_labels or API)
    folder.check()
    shares = [lay["cn2_fraction"] for lay in record["layers"]]
    rounds = _rounds(system, measured, shares, seed, probe_rate, seconds, original, record["outer_scale_m"])
    last = rounds[-1]
    result = {"sky": str(sky), "config": str(config), "seconds": seconds, "seed": seed,
              "probe_boiling_rate_hz": probe_rate, "runs": last["runs"], **_boiling(rate_m, last["runs"], probe_rate)}
    given = [lay["cn2_fraction"] for lay in last["layers"]]
    result["cn2_fractions"] = {"measured": last["measured_shares"], "given": given,
                               "corrected": corrected_shares(last["measured_shares"], given,
                                                             [r["cn2_fractions"] for r in last["runs"].values()])}
    r0_read = [r["r0_m"] for r in last["runs"].values()]
    result["r0_m"] = {"measured": record.get("r0_m"), "given": measured.get("r0_m")}
    if None not in (record.get("r0_m"), measured.get("r0_m"), *r0_read) and not isinstance(measured["r0_m"], list):
        result["r0_m"]["corrected"] = round(record["r0_m"] - (float(np.mean(r0_read)) - measured["r0_m"]), 4)
    result["rounds"] = rounds
    result["added_layers"] = [lay for r in rounds for lay in (r["search"] or {}).get("layers", [])]
    with folder.writing():
        write_json(folder.root / "sky_loop.json", result)
        with atomic_path(folder.root / "atmosphere.toml") as tmp:
            Path(tmp).write_text(calibrated_toml({**measured, "layers": last["layers"]}, result,
                                                 sky / "atmosphere.toml", config))
    return result


def _read_original(telemetry, record: dict, frame_rate_hz, actuators, units):
    """The telemetry ``pwfc sky`` measured, read and checked against its record (frames, rate)."""
    from pipelines.pol_input import read_pol

    pol = read_pol(telemetry, frame_rate_hz, actuators, units, min_frames=4 * 2048)
    if pol.n_frames != record["frames"] or pol.frame_rate_hz != record["frame_rate_hz"]:
        raise ConfigError(f"{telemetry} has {pol.n_frames} frames at {pol.frame_rate_hz:g} Hz, and the sky was measured "
                          f"on {record['frames']} at {record['frame_rate_hz']:g} Hz: give the telemetry pwfc sky read.")
    return pol


def _winds(layers: list[dict]) -> list[np.ndarray]:
    """(vx, vy) m/s of each layer (``speed_mps``, ``direction_deg``)."""
    return [lay["speed_mps"] * np.array([np.cos(np.radians(lay["direction_deg"])),
                                         np.sin(np.radians(lay["direction_deg"]))]) for lay in layers]


def _rounds(system, measured: dict, shares: list[float], seed: int, probe_rate_hz: float, seconds: float, original,
            outer_scale_m: float) -> list[dict]:
    """Each round: the layers given to the runs, their shares as measured on the telemetry, each
    run's reading, and the search against the runs (None where there is none). The first rounds
    give the runs the layers as measured (and those a search added: ``pwfc sky`` found them, or
    the search did); the last gives them the shares the round before corrected, so that the
    biases, and the boiling line, are read on a sky near the truth (the iterated bootstrap: a
    bias that changes with the shares is removed where it is read). ``MAX_ROUNDS`` in all; where
    the search still adds a layer in the round before the last, the last holds it as measured."""
    from pipelines.missed_layers import find_missed_layers, residual_of

    layers, rounds = [dict(lay) for lay in measured.get("layers", [])], []
    residual = residual_of(original, outer_scale_m) if original is not None else None
    at_corrected = False
    for k in range(MAX_ROUNDS):
        winds = _winds(layers)
        last = at_corrected or k == MAX_ROUNDS - 1
        search = residual is not None and not last
        readings, runs = _calibration_runs(system, {**measured, "layers": layers}, seed, probe_rate_hz, seconds,
                                           winds, outer_scale_m, search)
        rounds.append({"layers": layers, "measured_shares": shares, "runs": readings, "search": None,
                       "at_corrected_shares": at_corrected})
        if last:
            break
        missed = find_missed_layers(residual, runs, winds, seed=seed) if search else None
        if missed is not None:
            rounds[-1]["search"] = {"threshold": missed.threshold, "best_remaining": missed.best_remaining,
                                    "layers": missed.layers}
        if missed is None or not missed.layers:  # the layers are complete: once more at the corrected shares
            given = [lay["cn2_fraction"] for lay in layers]
            corrected = corrected_shares(shares, given, [r["cn2_fractions"] for r in readings.values()])
            layers = [{**lay, "cn2_fraction": round(x, 4)} for lay, x in zip(layers, corrected)]
            at_corrected = True
            continue
        fitted = residual.shares(winds + [np.array([x["vx_mps"], x["vy_mps"]]) for x in missed.layers])
        shares = (fitted / (fitted.sum() or 1.0)).tolist()
        layers = [{**lay, "cn2_fraction": round(x, 4)} for lay, x in zip(layers, shares)] + [
            {"cn2_fraction": round(x, 4), "speed_mps": round(lay["speed_mps"], 2),
             "direction_deg": round(lay["direction_deg"], 1)} for lay, x in zip(missed.layers, shares[len(layers):])]
    return rounds


def _calibration_runs(system, atmosphere: dict, seed: int, probe_rate_hz: float, seconds: float, winds,
                      outer_scale_m: float, search: bool) -> tuple[dict, list]:
    """The frozen run and the probe of ``atmosphere``: each one's reading with ``winds`` given
    (:func:`pipelines.sky_estimate.given_layers`), and, with ``search``, its
    :class:`pipelines.missed_layers.Residual`."""
    from pipelines.missed_layers import residual_of
    from pipelines.pol_input import read_pol
    from pipelines.sky_estimate import given_layers

    from .api import simulate

    configs = {"frozen": copy_config(system, atmosphere, seed, frozen_fraction=1.0),
               "probe": copy_config(system, atmosphere, seed, boiling_time_s=1.0 / probe_rate_hz)}
    readings, residuals = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg in configs.items():
            simulate(cfg, seconds, slopes=True).write_aot(Path(tmp) / f"{name}.fits")
            pol = read_pol(Path(tmp) / f"{name}.fits", min_frames=4 * 2048)
            readings[name] = given_layers(pol, winds, outer_scale_m)
            if search:
                residuals.append(residual_of(pol, outer_scale_m))
    return readings, residuals


def _boiling(measured: tuple[float, float], readings: dict, probe_rate_hz: float) -> dict:
    """The boiling part of ``sky_loop.json``: the line through the two runs' readings, inverted."""
    from pipelines.sky_estimate import boiling_time

    frozen = (readings["frozen"]["boiling_rate_hz"], readings["frozen"]["boiling_rate_sd_hz"])
    probe = (readings["probe"]["boiling_rate_hz"], readings["probe"]["boiling_rate_sd_hz"])
    rate, sd = line_through(measured, frozen, probe, probe_rate_hz)
    return {"measured_rate_hz": list(measured), "offset_hz": frozen[0], "slope": (probe[0] - frozen[0]) / probe_rate_hz,
            "boiling_rate_hz": rate, "boiling_rate_sd_hz": sd,
            "boiling_time_s": boiling_time(rate),
            "boiling_time_68_s": [boiling_time(rate + sd), boiling_time(rate - sd)]}
