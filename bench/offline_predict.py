"""``pwfc predict`` measured: its time on Keck-sized telemetry against the Keck filter tool's way,
and its gains on simulated skies beside the closed loop's. Prints ONE JSON object.

    python bench/offline_predict.py timing [--frames 60000] [--repeats 3]
    python bench/offline_predict.py skies [--seconds 35] [--out DIR]
    python bench/offline_predict.py layers [--seconds 12]
    python bench/offline_predict.py resim [--seconds 35] [--keep DIR] [--runs NAME ...] [--boiling-time-s S]
        [--no-search]   (results: offline_predict_resim.json; with --boiling-time-s 0.3, _resim_03.json)
    python bench/offline_predict.py seeds [--seconds 35] [--seeds 3]

``timing``: a POL array of ``--frames`` frames x the 349 Keck actuators (two frozen-flow layers
plus noise, as ``bench/predictors.py``), EOF of order 10 trained on the first half. Ours: the API
``e2e.predict`` end to end (read the ``.npy``, fit, predict, per-band tables with their
jackknife, PSDs; no figure). Reference, warmed up and timed in the same run: the Keck team's
``k2ao_compute_filter.py`` way, the explicit history matrix D (frames x order 349), ``P D^T (D
D^T + alpha I)^-1`` solved once, the test frames' D times the filter, and the two RMS errors
(no bands, no intervals). Medians over ``--repeats``.

Also ``pwfc sky`` (``pipelines.measure_sky``) on the first 10 s of the same POL, and on 10 s of
the quickstart's own loop (an AOT file; its layers refined and fitted, the boiling and r0) (no
reference: the method is ours; ``e2e.frozen_share`` calls the same search).

``skies``: the quickstart system (``configs/quickstart.toml``), on its default sky and on pure
frozen flow (``atmosphere.frozen_fraction = 1``), ``--seconds`` s each, same seed: an integrator
run whose POL ``pwfc predict`` evaluates with the quickstart's ``[predictor]`` (order 5, lag 2,
17 500 training frames), and a ``--predictor`` run (integrator, then the EOF after its training)
whose closed-loop ratios stand beside it.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def keck_pol(frames: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(POL frames x 349 in m, actuator grid indices): bench/predictors.py's two frozen-flow
    layers plus 1 % noise, in volts, times 0.6 um/V."""
    sys.path.insert(0, str(ROOT / "bench"))
    from predictors import N_ACROSS, frozen_flow

    from e2e.actuators import controlled_actuators

    ij = controlled_actuators(N_ACROSS)
    w = frozen_flow(ij, frames, np.random.default_rng(seed))
    return (np.asarray(w) * 0.6e-6).astype(np.float32), ij


def keck_tool(pol_m: np.ndarray, n_train: int, order: int, lag: int, alpha: float) -> tuple[float, float]:
    """The filter tool's evaluation: explicit D and P, one solve, RMS without / with prediction."""
    from e2e.control import regressors as reg

    w = pol_m.astype(np.float64) / 0.6e-6
    d_t = reg.history_matrix(w[:n_train], order, lag)
    p_t = reg.target_matrix(w[:n_train], order, lag)
    gram = d_t.T @ d_t
    gram.flat[::gram.shape[0] + 1] += alpha * float(np.mean(w[:n_train] ** 2))
    filt = np.linalg.solve(gram, d_t.T @ p_t).T
    test = w[n_train:]
    d_test = reg.history_matrix(test, order, lag)
    p_test = reg.target_matrix(test, order, lag)
    hold = p_test - test[order - 1:order - 1 + len(p_test)]
    pred = p_test - d_test @ filt.T
    return float(np.sqrt(np.mean(hold ** 2))), float(np.sqrt(np.mean(pred ** 2)))


def timing(args) -> dict:
    import e2e

    pol_m, ij = keck_pol(args.frames)
    n_train = args.frames // 2
    with tempfile.TemporaryDirectory() as tmp:
        np.save(Path(tmp) / "pol.npy", pol_m)
        np.save(Path(tmp) / "ij.npy", ij)
        sets = [f"predictor.training_frames={n_train}", "predictor.order=10"]

        def ours():
            return e2e.predict(Path(tmp) / "pol.npy", None, None, sets, 1000.0, Path(tmp) / "ij.npy", "m").summary

        def reference():
            return keck_tool(pol_m, n_train, 10, 2, 1.0)

        ours(), reference()  # warm up
        t_ours, t_ref = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            s = ours()
            t_ours.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            hold, pred = reference()
            t_ref.append(time.perf_counter() - t0)
        sky_pol = pol_m[:10000]
        np.save(Path(tmp) / "sky.npy", sky_pol)
        from pipelines.sky_estimate import measure_sky

        def sky():
            return measure_sky(Path(tmp) / "sky.npy", None, 1000.0, Path(tmp) / "ij.npy", "m")

        sky()
        t_sky = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            est = sky()
            t_sky.append(time.perf_counter() - t0)
        loop_sky = loop_sky_timing(Path(tmp), args.repeats)
    return {"sky_10s_s": {"min": min(t_sky), "median": float(np.median(t_sky)), "max": max(t_sky)},
            "sky_10s_loop_pol": loop_sky,
            "sky_layers_found": len(est.layers),  # its layers move 0.2-0.4 actuators a frame, 120-240 m/s at
            # 1 kHz, beyond the search's 80 m/s: a timing, not a test (tests/test_sky_estimate.py tests)
            "frames": args.frames, "actuators": len(ij), "order": 10, "train_frames": n_train,
            "ours_s": {"min": min(t_ours), "median": float(np.median(t_ours)), "max": max(t_ours)},
            "reference_s": {"min": min(t_ref), "median": float(np.median(t_ref)), "max": max(t_ref)},
            "ratio_median": float(np.median(t_ref) / np.median(t_ours)),
            "ours_gain": s["gain"], "ours_rms_hold_nm": s["rms_hold_nm"], "ours_rms_pred_nm": s["rms_pred_nm"],
            "reference_gain": hold / pred, "reference_rms_hold_nm": hold * 600, "reference_rms_pred_nm": pred * 600,
            "load_avg": os.getloadavg()}


def loop_sky_timing(tmp: Path, repeats: int) -> dict:
    """``pwfc sky`` on 10 s of the quickstart's own loop (its first replica's sky, an AOT file):
    the layers found, refined and fitted, the boiling and r0."""
    import e2e
    from e2e.config.campaign import load_campaign
    from pipelines.sky_estimate import measure_sky

    cfg = load_campaign(ROOT / "configs" / "quickstart.toml").datasets[0].config
    e2e.simulate(cfg, 10.0, slopes=True).write_aot(tmp / "loop.fits")
    measure_sky(tmp / "loop.fits")  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        est = measure_sky(tmp / "loop.fits")
        times.append(time.perf_counter() - t0)
    return {"min": min(times), "median": float(np.median(times)), "max": max(times),
            "layers_found": len(est.layers), "boiling_time_s": est.boiling_time_s}


def skies(args) -> dict:
    import e2e

    out = Path(args.out or tempfile.mkdtemp(prefix="offline_skies_"))
    result = {}
    for name, sets in (("default", []), ("frozen_flow", ["atmosphere.frozen_fraction=1.0"])):
        from e2e.config.campaign import load_campaign

        cfg = load_campaign(ROOT / "configs" / "quickstart.toml", sets).datasets[0].config  # its first replica's sky
        t0 = time.perf_counter()
        closed = e2e.simulate(cfg, args.seconds, predictor=True).summary
        integ = e2e.simulate(cfg, args.seconds)
        sim_s = time.perf_counter() - t0
        path = out / f"{name}_telemetry.fits"
        if path.exists():
            path.unlink()
        integ.telemetry.write(path)
        t0 = time.perf_counter()
        offline = e2e.predict(path, out / f"{name}_predict", ROOT / "configs" / "quickstart.toml", sets,
                              overwrite=True).summary
        result[name] = {"offline": {k: offline[k] for k in ("gain", "gain_lo", "gain_hi", "rms_hold_nm", "rms_pred_nm",
                                                            "train_frames", "test_frames")},
                        "offline_spatial": [(r["lo_lod"], r["gain"], r["gain_lo"], r["gain_hi"])
                                            for r in offline["spatial_bands"]],
                        "offline_temporal": [(r["lo_hz"], r["gain"], r["gain_lo"], r["gain_hi"])
                                             for r in offline["temporal_bands"]],
                        "closed_loop_ratios": closed["ratios"], "switch_frame": closed["switch_frame"],
                        "frozen_share_measured": closed.get("frozen_share_measured"),
                        "perfect_predictor_bound": closed["perfect_predictor_bound"],
                        "simulate_s": sim_s, "predict_s": time.perf_counter() - t0}
    result["seconds"] = args.seconds
    return result


def true_layers(cfg) -> list[dict]:
    """The layers ``cfg``'s atmosphere simulates: wind (m/s, deg) and Cn2 share."""
    from e2e.atmosphere import layer_specs

    return [{"speed_mps": lay.speed_mps, "direction_deg": lay.direction_deg, "cn2_fraction": lay.cn2_fraction}
            for lay in layer_specs(cfg.atmosphere)]


def layers(args) -> dict:
    """``pwfc sky`` on simulated AOT files of known skies (full-size system, 12 modulation points):
    two pure frozen-flow layers (tests/test_sky_estimate.py's), and KAON 303's seven on the
    default sky; true against estimated."""
    import e2e
    from e2e.config import config_from_dict
    from pipelines.sky_estimate import measure_sky

    two = [{"cn2_fraction": 0.6, "speed_mps": 12.0, "direction_deg": 40.0},
           {"cn2_fraction": 0.4, "speed_mps": 25.0, "direction_deg": 200.0}]
    skies_ = {"two_frozen_layers": {"profile": "custom", "layers": two, "frozen_fraction": 1.0, "r0_m": 0.16},
              "kaon303_default": {"r0_m": 0.16}}
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, atm in skies_.items():
            cfg = config_from_dict({"seed": 5, "atmosphere": atm, "wfs": {"modulation_steps": 12},
                                    "controller": {"ho_gain": 1.0}})
            run = e2e.simulate(cfg, args.seconds, slopes=True)
            path = Path(tmp) / f"{name}.fits"
            run.write_aot(path)
            t0 = time.perf_counter()
            est = measure_sky(path)
            out[name] = {"true_layers": true_layers(cfg),
                         "true_r0_m": 0.16, "frozen_share_configured": cfg.atmosphere.frozen_fraction,
                         "estimated_layers": est.layers, "estimated_frozen_share": est.frozen_share,
                         "estimated_r0_m": est.r0_m, "sky_seconds": time.perf_counter() - t0,
                         "true_boiling_time_s": cfg.atmosphere.boiling_time_s,
                         "estimated_boiling_time_s": est.boiling_time_s,
                         "estimated_boiling_time_68_s": est.boiling_time_68_s,
                         "loop_frozen_share_measured": run.summary.get("frozen_share_measured")}
    out["seconds"] = args.seconds
    return out


RESIM_RUNS = ("calibrated", "boiling_68_lo", "boiling_68_hi", "pol_reading", "true_boiling")
COPY_SEED_OFFSET = 2
"""The copies are re-run with the original's seed plus this: a realisation independent of the
original's and of pwfc sky-loop's runs (``e2e.sky_loop.SEED_OFFSET``), as a night's copy is."""


def resim(args) -> dict:
    """The loop from telemetry to a simulated sky, closed: the quickstart's sky (its first replica)
    run for ``--seconds`` s as an AOT file (kept in, and reused from, ``--keep``; its boiling
    ``--boiling-time-s``); ``pwfc sky`` on
    it, and ``pwfc sky-loop`` through the quickstart's system (two runs a round; given the
    telemetry, so searching it for missed layers, unless ``--no-search``); the quickstart
    re-run (``COPY_SEED_OFFSET``: a sky of its own) with ``--runs`` of these skies: the calibrated ``[atmosphere]``
    (``calibrated``), the same at each end of its boiling time's 68 % interval (``boiling_68_lo``,
    ``boiling_68_hi``: what the estimate's sampling noise does to the gain), ``pwfc sky``'s own
    (``pol_reading``), and the calibrated one at the original's boiling (``true_boiling``); ``pwfc
    predict`` on each and on the original, with the quickstart's predictor."""
    import e2e
    from e2e.config import config_from_dict
    from e2e.config.base import read_toml
    from e2e.config.campaign import load_campaign
    from e2e.sky_loop import MEASURED_KEYS
    from pipelines.sky_estimate import measure_sky

    qs = ROOT / "configs" / "quickstart.toml"
    out = {}
    keep = Path(args.keep) if args.keep else Path(tempfile.mkdtemp())
    keep.mkdir(parents=True, exist_ok=True)
    cfg = load_campaign(qs).datasets[0].config
    if args.boiling_time_s is not None:
        cfg = cfg.model_copy(update={"atmosphere": cfg.atmosphere.model_copy(
            update={"boiling_time_s": args.boiling_time_s})})
    original = keep / f"b{cfg.atmosphere.boiling_time_s:g}".replace(".", "")  # bench/boiling.py's names: b1, b03
    original = original.with_name(original.name + ".fits")
    if not original.exists():
        e2e.simulate(cfg, args.seconds, slopes=True).write_aot(original)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        sky = measure_sky(original, tmp / "sky")
        out["sky_seconds"] = time.perf_counter() - t0
        measured = read_toml(tmp / "sky" / "atmosphere.toml")["atmosphere"]
        data = cfg.model_dump(exclude_none=True)
        kept = {k: v for k, v in data["atmosphere"].items() if k not in MEASURED_KEYS}
        out["sky_loop"] = e2e.calibrate_sky(tmp / "sky", qs, tmp / "sky_loop", args.seconds,
                                            telemetry=None if args.no_search else original)
        calibrated = read_toml(tmp / "sky_loop" / "atmosphere.toml")["atmosphere"]
        lo, hi = out["sky_loop"]["boiling_time_68_s"]
        skies = {"calibrated": calibrated, "boiling_68_lo": {**calibrated, "boiling_time_s": lo},
                 "boiling_68_hi": {**calibrated, "boiling_time_s": hi}, "pol_reading": measured,
                 "true_boiling": {**calibrated, "boiling_time_s": cfg.atmosphere.boiling_time_s}}
        out["original"] = _offline_gain(original, qs)
        for name in args.runs:
            path = tmp / f"{name}.fits"
            atmosphere = {**kept, **skies[name]}
            copy = {**data, "seed": data["seed"] + COPY_SEED_OFFSET, "atmosphere": atmosphere}
            e2e.simulate(config_from_dict(copy), args.seconds).telemetry.write(path)
            out[name] = {"atmosphere": atmosphere, **_offline_gain(path, qs)}
        out["true_atmosphere"] = {"layers": true_layers(cfg),
                                  "r0_m": cfg.atmosphere.r0_m, "boiling_time_s": cfg.atmosphere.boiling_time_s,
                                  "frozen_fraction": cfg.atmosphere.frozen_fraction}
        out["measured_atmosphere"] = measured
        out["sky"] = {"layers": sky.layers, "frozen_share": sky.frozen_share, "r0_m": sky.r0_m,
                      "boiling_time_s": sky.boiling_time_s, "boiling_time_68_s": sky.boiling_time_68_s}
    out["seconds"] = args.seconds
    return out


def _offline_gain(path: Path, qs: Path) -> dict:
    """``pwfc predict``'s headline on ``path`` with the quickstart's predictor."""
    import e2e

    s = e2e.predict(path, None, qs).summary
    return {k: s[k] for k in ("gain", "gain_lo", "gain_hi", "rms_hold_nm", "rms_pred_nm")}


def seeds(args) -> dict:
    """What the original's interval does not cover: the quickstart's sky (as in ``resim``) under
    ``--seeds`` other seeds, each run for ``--seconds`` s and evaluated by ``pwfc predict`` with
    the quickstart's predictor. The spread of their gains is the sky's realisation noise, against
    which a resimulated sky (a new realisation) is to be judged; the interval of one run's gain
    covers the sampling noise of its own test frames only."""
    import e2e
    from e2e.config.campaign import load_campaign

    qs = ROOT / "configs" / "quickstart.toml"
    cfg = load_campaign(qs).datasets[0].config
    out = {"seconds": args.seconds, "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(1, args.seeds + 1):
            path = Path(tmp) / f"seed{k}.fits"
            e2e.simulate(cfg.model_copy(update={"seed": cfg.seed + k}), args.seconds).telemetry.write(path)
            s = e2e.predict(path, None, qs).summary
            out["runs"].append({"seed": cfg.seed + k, **{key: s[key] for key in ("gain", "gain_lo", "gain_hi",
                                                                                  "rms_hold_nm", "rms_pred_nm")}})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("timing")
    p.add_argument("--frames", type=int, default=60000)
    p.add_argument("--repeats", type=int, default=3)
    p = sub.add_parser("layers")
    p.add_argument("--seconds", type=float, default=12.0)
    p = sub.add_parser("resim")
    p.add_argument("--seconds", type=float, default=35.0)
    p.add_argument("--keep", default=None, help="folder of the original's AOT file (made if absent)")
    p.add_argument("--runs", nargs="+", choices=RESIM_RUNS, default=list(RESIM_RUNS))
    p.add_argument("--boiling-time-s", type=float, default=None, help="the original's boiling (default the quickstart's)")
    p.add_argument("--no-search", action="store_true", help="sky-loop without the search for missed layers")
    p = sub.add_parser("seeds")
    p.add_argument("--seconds", type=float, default=35.0)
    p.add_argument("--seeds", type=int, default=3)
    p = sub.add_parser("skies")
    p.add_argument("--seconds", type=float, default=35.0)
    p.add_argument("--out", default=None)
    args = parser.parse_args()
    os.environ.setdefault("MPLBACKEND", "Agg")
    print(json.dumps({"timing": timing, "skies": skies, "layers": layers, "resim": resim,
                      "seeds": seeds}[args.what](args), indent=1, default=float))


if __name__ == "__main__":
    main()
