"""Subcommands of ``pwfc`` that run the simulator (``validate``, ``simulate``, ``observe``, ``run``,
``predict``), each a thin wrapper over its function of the Python API (``e2e/api.py``)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .config import distinct_warnings, load_config


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="TOML config file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override one config value (repeatable), e.g. --set atmosphere.r0_m=0.15")


def progress_bar(total: int, desc: str, position: int = 0, leave: bool = True):
    """A tqdm bar on stderr (silent when stderr is not a terminal and PWFC_PROGRESS is unset)."""
    import os

    from tqdm import tqdm

    disable = not (sys.stderr.isatty() or os.environ.get("PWFC_PROGRESS"))
    return tqdm(total=total, desc=desc, unit="frame", position=position, leave=leave, disable=disable,
                dynamic_ncols=True, mininterval=0.5)


def say_warning(text: str) -> None:
    """Print one config warning (an allowed setting not fit for science) on stderr."""
    print(f"pwfc: warning: {text}", file=sys.stderr)


def warn(configs) -> None:
    """Print each distinct warning of the configs on stderr."""
    for text in distinct_warnings(configs):
        say_warning(text)


def load_system(args):
    """The config of ``args.config`` with its overrides, its warnings printed."""
    cfg = load_config(args.config, args.overrides)
    warn([cfg])
    return cfg


def cmd_validate(args) -> int:
    from .api import validate

    checked = validate(args.config, args.overrides)
    warn(checked.configs)
    print(checked.describe())
    return 0


def cmd_simulate(args) -> int:
    from pwfc_files.folders import CLI

    from .api import check_simulation, simulate

    cfg = load_system(args)
    seconds = cfg.loop.seconds if args.seconds is None else args.seconds
    check_simulation(cfg, seconds, args.predictor,  # before the progress bar shows (simulate checks it too)
                     f"--seconds {seconds}" if args.seconds is not None else f"loop.seconds = {seconds}")
    with progress_bar(int(round(seconds * cfg.wfs.frame_rate_hz)), "simulate") as bar:
        run = simulate(cfg, args.seconds, predictor=args.predictor, progress=bar.update, out=args.out, aot=args.aot,
                       overwrite=args.overwrite, _labels=CLI)
    s, out, aot = run.summary, args.out, args.aot
    print(f"{s['n_frames']} frames ({s['seconds']:g} s) at {s['frames_per_second']:.0f} frames/s; "
          f"median CL_filt {s['cl_filt_nm_median']:.1f} nm, CL_full {s['cl_full_nm_median']:.1f} nm, "
          f"true residual {s['residual_nm_median']:.1f} nm, H Strehl {s['strehl_h_median']:.3f}. "
          f"Wrote {out}/telemetry.fits{f', {aot}' if aot else ''} and summary.json.")
    if "ratios" in s:
        r = s["ratios"]
        if s["switch_frame"] is None:
            print(f"The {s['controller']} predictor was not trained within the run: only its integrator ran.")
        else:
            print(f"{s['controller']} on from frame {s['switch_frame']}: integrator / predictor median "
                  f"CL_filt {r['filt_median_ratio']:.3f}, CL_full {r['full_median_ratio']:.3f}, CL_ref "
                  f"{r['ref_median_ratio']:.3f}, true residual {r['residual_median_ratio']:.3f}.")
    return 0


def cmd_observe(args) -> int:
    from pwfc_files.folders import CLI

    from .api import observe
    from .observation import total_ao_frames

    cfg = load_system(args)
    out = Path(args.out)
    with progress_bar(total_ao_frames(cfg), "observe") as bar:
        s = observe(cfg, out, raw=args.raw, progress=bar.update, overwrite=args.overwrite, _labels=CLI)
    r = s["ratios"]
    print(f"{s['n_frames']['integrator']} + {s['n_frames']['predictor']} frames in {s['band']} "
          f"({s['rotation_deg']['integrator']:.1f} + {s['rotation_deg']['predictor']:.1f} deg of rotation) in "
          f"{s['wall_seconds']:.0f} s; integrator / predictor median CL_filt {r['filt_median_ratio']:.3f}, "
          f"CL_full {r['full_median_ratio']:.3f}, CL_ref {r['ref_median_ratio']:.3f}. Wrote {out}"
          f"{' (and the NIRC2 raw files in raw/)' if args.raw else ''}.")
    return 0


def cmd_predict(args) -> int:
    from pwfc_files.folders import CLI

    from .api import predict

    result = predict(args.telemetry, args.out, args.config, args.overrides, args.frame_rate_hz, args.actuators,
                     args.units, overwrite=args.overwrite, _labels=CLI)
    s = result.summary
    print(f"{s['predictor'].upper()} (order {s['order']}, lag {s['lag_frames']:g} frames) trained on {s['train_frames']} "
          f"frames, tested on {s['test_frames']}: RMS error {s['rms_hold_nm']:.1f} nm holding the last value, "
          f"{s['rms_pred_nm']:.1f} nm predicted; gain {s['gain']:.3f} [{s['gain_lo']:.3f}, {s['gain_hi']:.3f}] (68 %). "
          f"Wrote {args.out}/predict.json and predict_psd.png.")
    return 0


def cmd_sky_loop(args) -> int:
    from pwfc_files.folders import CLI

    from .sky_loop import calibrate_sky

    r = calibrate_sky(args.sky, args.config, args.out, args.seconds, overwrite=args.overwrite,
                      telemetry=args.telemetry, frame_rate_hz=args.frame_rate_hz, actuators=args.actuators,
                      units=args.units, _labels=CLI)
    lo, hi = r["boiling_time_68_s"]
    span = f"[{lo if lo is not None else 'inf'}, {hi if hi is not None else 'none'}] s"
    shares = ", ".join(f"{x:.3f}" for x in r["cn2_fractions"]["corrected"])
    r0 = f"; r0 {r['r0_m']['corrected'] * 100:.1f} cm" if "corrected" in r["r0_m"] else ""
    added = "".join(f"; added a layer missed by pwfc sky: {x['speed_mps']:.1f} m/s to {x['direction_deg']:.0f} deg "
                    f"(score {x['score']:.1f} over {x['threshold']:.1f})" for x in r["added_layers"])
    searched = (" Searched the telemetry for layers pwfc sky missed against the runs" + (added or ": none") + "."
                if r["rounds"][0]["search"] is not None else "")
    print(f"The POL reads {r['measured_rate_hz'][0]:.3f}/s; through this loop a sky reads {r['offset_hz']:.3f}/s + "
          f"{r['slope']:.3f} x its rate; so the sky boils at {r['boiling_time_s'] or 'none'} s {span} (68 %). "
          f"Cn2 shares less their bias through the loop: {shares}{r0}. "
          f"{searched} Wrote {args.out}/atmosphere.toml and sky_loop.json.")
    return 0


class CampaignBars:
    """An overall bar (runs: datasets and replicas) and one bar per run (AO frames), fed by the
    progress files the tasks write; ``tasks`` is ``[(name, config)]``."""

    def __init__(self, tasks):
        from .observation import total_ao_frames

        self.overall = progress_bar(len(tasks), "campaign", position=0)
        self.overall.unit = "run"
        self.bars = {name: progress_bar(total_ao_frames(cfg),
                                        name, position=i + 1, leave=False)
                     for i, (name, cfg) in enumerate(tasks)}

    def poll(self, out: Path) -> None:
        for name, bar in self.bars.items():
            path = out / ".work" / f"{name.replace('/', '.')}.progress"
            try:
                done = int(path.read_text() or 0)
            except (OSError, ValueError):
                continue
            bar.update(max(0, min(done, bar.total) - bar.n))

    def finish(self, name: str, status: str) -> None:
        bar = self.bars.pop(name)
        bar.close()
        self.overall.set_postfix_str(f"last: {name} {status}")
        self.overall.update(1)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.overall.close()


def cmd_run(args) -> int:
    from pwfc_files.folders import CLI

    from pipelines.campaign import headline

    from .api import run_campaign

    out = Path(args.out or Path("runs") / Path(args.config).stem)
    t0 = time.perf_counter()
    manifest = run_campaign(args.config, out, args.workers, args.resume, args.overrides, args.overwrite,
                            args.scheduler, _labels=CLI, _bars=CampaignBars, _warn=say_warning)
    wall = time.perf_counter() - t0
    failed = [n for n, d in manifest["datasets"].items() if d["status"] != "complete"]
    print(f"{len(manifest['datasets']) - len(failed)} of {len(manifest['datasets'])} runs complete in "
          f"{wall:.0f} s. Wrote {out}/summary.csv, the figures and manifest.json.")
    for row in manifest.get("summary", []):
        print(headline(row))
    if failed:
        print(f"pwfc: failed runs: {', '.join(failed)} (see {out}/pwfc.log); rerun with --resume.",
              file=sys.stderr)
        return 1
    return 0


def add_overwrite_argument(parser, command: str) -> None:
    """``--overwrite``: the one way (with ``run --resume``) into a folder pwfc already wrote."""
    parser.add_argument("--overwrite", action="store_true",
                        help=f"replace the output of an earlier pwfc {command} in --out: only the files its "
                             "manifest.json lists are removed, any other file stays")


def register(sub) -> None:
    from pipelines.cli import add_plain_pol_options, add_pol_input_arguments

    p = sub.add_parser("validate", help="check a config; exit 0 if valid, 2 if not")
    add_config_arguments(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("simulate", help="run the closed loop and write its telemetry")
    add_config_arguments(p)
    p.add_argument("--out", required=True, help="output folder: new, empty, or (with --overwrite) its own")
    p.add_argument("--seconds", type=float, default=None, help="simulated time (s), default loop.seconds")
    p.add_argument("--predictor", action="store_true",
                   help="run [controller] while [predictor] trains on its POL, then swap to [predictor]")
    p.add_argument("--aot", default=None, metavar="FILE",
                   help="also write the run as an AOT FITS file (ESO's telemetry standard, read by aotpy) "
                        "named FILE in --out: slopes, DM commands, POL, matrices, timing, atmosphere")
    add_overwrite_argument(p, "simulate")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("predict", help="a predictor evaluated offline on recorded POL telemetry (AOT, "
                                       "telemetry.fits or a plain array)")
    add_pol_input_arguments(p)
    p.add_argument("--out", required=True, help="output folder: new, empty, or (with --overwrite) its own")
    p.add_argument("--config", default=None, help="TOML config whose [predictor] is evaluated (default: EOF defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config value (repeatable), e.g. --set predictor.order=20")
    add_overwrite_argument(p, "predict")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("sky-loop", help="the sky pwfc sky measured (boiling time, Cn2 shares, r0), calibrated through "
                                        "the loop that recorded the telemetry (rounds of two simulations of the measured sky)")
    p.add_argument("sky", help="a folder pwfc sky wrote (sky.json, atmosphere.toml)")
    p.add_argument("--config", required=True, help="TOML config of the system that recorded the telemetry")
    p.add_argument("--out", required=True, help="output folder: new, empty, or (with --overwrite) its own")
    p.add_argument("--seconds", type=float, default=None, help="each calibration run's length (s), default the "
                                                                 "telemetry's")
    p.add_argument("--telemetry", default=None, help="the telemetry pwfc sky measured: searched for the layers pwfc "
                                                     "sky missed against the runs, which are run again with them")
    add_plain_pol_options(p)
    add_overwrite_argument(p, "sky-loop")
    p.set_defaults(func=cmd_sky_loop)

    p = sub.add_parser("run", help="an observing campaign: every [[dataset]], then tables and figures")
    add_config_arguments(p)
    p.add_argument("--out", default=None, help="output folder: new, empty, or (with --resume or --overwrite) "
                   "its own (default runs/CONFIG_NAME)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--workers", type=int, default=None, help="local Dask worker processes (default: cores)")
    group.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="an existing Dask scheduler, e.g. tcp://host:8786")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue a campaign, skipping completed datasets")
    add_overwrite_argument(again, "run")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("observe", help="one ADI dataset: integrator half, swap, predictor half (NIRC2 cubes)")
    add_config_arguments(p)
    p.add_argument("--out", required=True, help="output folder: new, empty, or (with --overwrite) its own")
    p.add_argument("--raw", action="store_true",
                   help="also write one NIRC2 raw file per frame, raw/n0001.fits... (pyKLIP reads them)")
    add_overwrite_argument(p, "observe")
    p.set_defaults(func=cmd_observe)
