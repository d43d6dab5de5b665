"""``pwfc contrast`` and ``pwfc report``: the pipelines' subcommands of the ``pwfc`` command.

``e2e/cli.py`` imports this module and calls :func:`register`; each handler returns an exit
code. Bad inputs raise :class:`~pipelines.errors.PipelineInputError`, which ``pwfc`` prints on
one line before exiting with status 2. This module never imports the simulator (``e2e``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from typing import TYPE_CHECKING

from .errors import PipelineInputError
from pwfc_files.folders import CLI, OutputFolder

if TYPE_CHECKING:  # annotations only
    from . import contrast, process

# The processing modules (VIP, scipy.stats) are imported by the handlers only, so that `pwfc`
# answers quickly, e.g. when it only has a bad config to reject.


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``contrast`` and ``report`` subcommands to ``pwfc``'s subparsers."""
    _add_contrast(subparsers)
    _add_report(subparsers)
    _add_sky(subparsers)


def _add_sky(subparsers) -> None:
    p = subparsers.add_parser(
        "sky", help="the sky measured from POL telemetry: frozen-flow layers, their share, r0",
        description="Poyneer, van Dam & Veran 2009's wind peaks in the POL's spatial Fourier modes (the layers "
                    "and the frozen share), r0 from the modal variances (AOT files with their modes); writes "
                    "sky.json, an [atmosphere] section pwfc configs accept (atmosphere.toml) and a figure.")
    p.add_argument("--out", required=True, help="output directory: new, empty, or (with --overwrite) its own")
    add_pol_input_arguments(p)
    p.add_argument("--outer-scale-m", type=float, default=20.0, help="von Karman outer scale for r0 (m) [20]")
    _add_overwrite(p, "sky")
    p.set_defaults(func=run_sky)


def add_pol_input_arguments(p) -> None:
    """The telemetry and the options of a plain POL array (``pipelines.pol_input.read_pol``):
    ``pwfc predict``, ``pwfc sky``."""
    p.add_argument("telemetry", help="AOT FITS file, pwfc telemetry.fits, or a POL array (FITS or .npy, frames x "
                                     "actuators)")
    add_plain_pol_options(p)


def add_plain_pol_options(p) -> None:
    """The options of a plain POL array: ``pwfc sky-loop --telemetry`` has them too."""
    p.add_argument("--frame-rate-hz", type=float, default=None, help="frame rate of a plain POL array (Hz)")
    p.add_argument("--actuators", default=None, metavar="FILE",
                   help="actuator layout of a plain POL array: (actuators, 2) grid indices or a square 0/1 map "
                        "(.npy, .fits or text)")
    p.add_argument("--units", choices=("volts", "m"), default=None, help="unit of a plain POL array")


def run_sky(args) -> int:
    from .sky_estimate import measure_sky

    est = measure_sky(args.telemetry, args.out, args.frame_rate_hz, args.actuators, args.units, args.outer_scale_m,
                      overwrite=args.overwrite, labels=CLI)
    winds = "; ".join(f"{lay['speed_mps']:.1f} m/s to {lay['direction_deg']:.0f} deg ({lay['power_fraction']:.1%})"
                      for lay in est.layers) or "none above the noise"
    r0 = f"r0 = {est.r0_m * 100:.1f} cm at 500 nm" if est.r0_m is not None else f"r0 {est.r0_note}"
    print(f"Frozen flow: {winds}; frozen share {est.frozen_share:.3f}; {r0}. Wrote {args.out}/sky.json"
          f"{', atmosphere.toml' if est.layers else ''} and sky.png.")
    return 0


def _add_contrast(subparsers) -> None:
    p = subparsers.add_parser(
        "contrast", help="median-ADI 5-sigma contrast curve of an ADI cube (or a pair)",
        description="Median ADI (VIP), noise curve and 5-sigma student-t, throughput-corrected "
                    "contrast curve of one ADI cube, or of an integrator/predictor pair processed "
                    "with identical settings (then also the contrast gain C_int/C_pred).")
    one = p.add_argument_group("one cube")
    one.add_argument("--cube", help="ADI cube FITS (frames, y, x)")
    one.add_argument("--angles", help="parallactic angles FITS (deg, VIP convention)")
    two = p.add_argument_group("integrator/predictor pair")
    two.add_argument("--cube-int", help="integrator ADI cube FITS")
    two.add_argument("--angles-int", help="integrator parallactic angles FITS")
    two.add_argument("--cube-pred", help="predictor ADI cube FITS")
    two.add_argument("--angles-pred", help="predictor parallactic angles FITS")
    two.add_argument("--no-match-rotation", action="store_true",
                     help="do not trim the pair to the same total parallactic rotation")
    two.add_argument("--psf-pred", help="the predictor half's own off-axis PSF FITS (default: --psf for both); "
                     "its fake companions are injected with it and its contrast normalised by its flux")
    p.add_argument("--psf", required=True, help="off-axis PSF FITS, odd-sized, star centred")
    p.add_argument("--pxscale", type=float, required=True, help="pixel scale [arcsec/px]")
    p.add_argument("--starphot", type=float, required=True,
                   help="star flux in a 1-FWHM-diameter aperture, in the cube's units")
    p.add_argument("--fwhm", type=float, help="PSF FWHM [px] (default: Gaussian fit of the PSF)")
    p.add_argument("--transmission", help="vortex transmission FITS (2, n): sep [px], T")
    p.add_argument("--wavelength", type=float, help="wavelength [m] (gives lambda/D)")
    p.add_argument("--diameter", type=float, help="telescope diameter [m] (gives lambda/D)")
    p.add_argument("--out", default="contrast",
                   help="output directory: new, empty, or (with --overwrite) its own (default: ./contrast)")
    _add_overwrite(p, "contrast")
    p.add_argument("--sigma", type=float, default=5.0, help="threshold in Gaussian sigma [5]")
    p.add_argument("--nbranch", type=int, default=4, help="fake-companion branches (azimuths) [4]")
    p.add_argument("--fc-snr", type=float, default=10.0,
                   help="fake companion flux of the first pass, in units of the noise [10]")
    p.add_argument("--fc-iterations", type=int, default=2,
                   help="throughput passes; each after the first injects the limit flux [2]")
    p.add_argument("--noise-step", type=float, default=1.0,
                   help="noise sampled every this many px (VIP's resolution) [1]")
    p.add_argument("--outer-lod", type=float, default=10.0,
                   help="crop so the curve reaches this separation [lambda/D] (10: DM control "
                        "radius); used when lambda/D is known")
    p.add_argument("--crop", type=int, help="crop radius around the star [px] (overrides)")
    p.add_argument("--nproc", type=int, default=1, help="processes for VIP [1]")
    p.set_defaults(func=run_contrast)


def _add_report(subparsers) -> None:
    p = subparsers.add_parser(
        "report", help="rebuild every table and figure of an observed dataset directory",
        description="Contrast curves and gain, Table-1 ratios, histograms, time series, PSDs, "
                    "seeing vs CL_filt and Strehl of a dataset laid out as in docs/FORMATS.md.")
    p.add_argument("dir", help="dataset directory (integrator/, predictor/, psf.fits, ...)")
    p.add_argument("--out", help="output directory: new, empty, or (with --overwrite) its own (default: DIR/report)")
    _add_overwrite(p, "report")
    p.add_argument("--nbranch", type=int, default=4, help="fake-companion branches (azimuths) [4]")
    p.add_argument("--nproc", type=int, default=1, help="processes for VIP [1]")
    p.set_defaults(func=run_report)


def _add_overwrite(p, command: str) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help=f"replace the output of an earlier pwfc {command} in --out: only the files its "
                        "manifest.json lists are removed, any other file stays")


# --------------------------------------------------------------------------------------------
# handlers


def _mode(args) -> str:
    single = [args.cube, args.angles]
    pair = [args.cube_int, args.angles_int, args.cube_pred, args.angles_pred]
    if all(single) and not any(pair):
        if args.psf_pred:
            raise PipelineInputError("--psf-pred is the predictor half's PSF: give it with the four files of a pair, "
                                     "not with --cube and --angles.")
        return "single"
    if all(pair) and not any(single):
        return "pair"
    raise PipelineInputError("Give either --cube and --angles, or all four of --cube-int, "
                             "--angles-int, --cube-pred and --angles-pred.")


def _lod_px(args) -> float | None:
    from . import contrast
    if (args.wavelength is None) != (args.diameter is None):
        raise PipelineInputError("Give both --wavelength and --diameter (metres) for lambda/D, "
                                 "or neither.")
    if args.wavelength is None:
        return None
    for name, option, value in (("wavelength", "--wavelength", args.wavelength),
                                ("diameter", "--diameter", args.diameter), ("pxscale_arcsec", "--pxscale", args.pxscale)):
        if not (np.isfinite(value) and value > 0):
            raise PipelineInputError(f"{name} ({option}) = {value!r} is invalid: it must be a finite number above 0.")
    return contrast.lambda_over_d_px(args.wavelength, args.diameter, args.pxscale)


def _settings(args, psf) -> process.ContrastSettings:
    from . import contrast, process
    fwhm = args.fwhm if args.fwhm is not None else contrast.measure_fwhm(psf)
    return process.ContrastSettings(
        fwhm_px=fwhm, pxscale_arcsec=args.pxscale, starphot=args.starphot, sigma=args.sigma,
        nbranch=args.nbranch, fc_snr=args.fc_snr, fc_iterations=args.fc_iterations,
        noise_step_px=args.noise_step, lod_px=_lod_px(args),
        outer_lod=args.outer_lod, crop_radius_px=args.crop, nproc=args.nproc)


def _sep_axis(curve: contrast.ContrastCurve):
    if curve.sep_lod is not None:
        return curve.sep_lod, r"separation [$\lambda/D$]", curve.lod_px * curve.pxscale_arcsec
    return curve.sep_arcsec, "separation [arcsec]", None


def run_contrast(args) -> int:
    """Handler of ``pwfc contrast``: writes contrast.csv, final frame(s) and figures."""
    from . import figures, io, process
    mode = _mode(args)
    folder = OutputFolder(args.out, "contrast", overwrite=args.overwrite)
    folder.check()  # before the work, so a folder pwfc may not write into does not waste it
    psf = io.read_psf(args.psf)
    trans = io.read_transmission(args.transmission) if args.transmission else None
    settings = _settings(args, psf)
    out = folder.root
    if mode == "single":
        cube, angles = io.read_cube(args.cube), io.read_angles(args.angles)
        curve = process.process_single(cube, angles, psf, settings, trans)
        with folder.writing():
            io.write_csv(out / "contrast.csv", process.single_columns(curve))
            io.write_fits(out / "final_frame.fits", curve.final_frame, {"PIXSCALE": args.pxscale})
            sep, xlabel, per_unit = _sep_axis(curve)
            figures.contrast_curves({Path(args.cube).stem: (sep, curve.contrast_student)},
                                    out / "contrast", xlabel=xlabel, arcsec_per_unit=per_unit)
        print(f"pwfc contrast: wrote {out / 'contrast.csv'}, final_frame.fits, contrast.png")
        return 0
    cubes = [io.read_cube(args.cube_int), io.read_cube(args.cube_pred)]
    angles = [io.read_angles(args.angles_int), io.read_angles(args.angles_pred)]
    psf_pred = io.read_psf(args.psf_pred) if args.psf_pred else None
    pair = process.process_pair(cubes[0], angles[0], cubes[1], angles[1], psf, settings, trans,
                                match=not args.no_match_rotation, psf_pred=psf_pred)
    with folder.writing():
        _write_pair(folder.root, pair, settings, args.pxscale)
    print(f"pwfc contrast: wrote {out / 'contrast.csv'}, final frames, contrast.png, contrast_gain.png")
    print(gain_lines(process.gain_summary(pair)))
    return 0


def _write_pair(out: Path, pair: process.PairResult, settings: process.ContrastSettings, pxscale: float) -> None:
    from . import figures, io, process
    io.write_csv(out / "contrast.csv", process.pair_columns(pair))
    for name, curve in (("integrator", pair.integrator), ("predictor", pair.predictor)):
        io.write_fits(out / f"final_frame_{name}.fits", curve.final_frame, {"PIXSCALE": pxscale})
    io.write_json(out / "gain.json", process.pair_summary(pair, settings))
    sep, xlabel, per_unit = _sep_axis(pair.integrator)
    figures.contrast_curves({"integrator": (sep, pair.integrator.contrast_student),
                             "predictor": (sep, pair.predictor.contrast_student)},
                            out / "contrast", xlabel=xlabel, arcsec_per_unit=per_unit)
    label = r"$C_{int}/C_{pred}$"
    figures.contrast_gain(sep, {label: pair.gain}, out / "contrast_gain",
                          xlabel=xlabel, mark_at=3.0 if settings.lod_px else None,
                          arcsec_per_unit=per_unit, bands={label: pair.gain_band(0.68)})


def gain_lines(g: dict) -> str:
    """The headline gains with their intervals, for a terminal."""
    if not np.isfinite(g.get("contrast_gain_3lod", np.nan)):
        return "  gain at 3 lambda/D: not sampled (lambda/D unknown or outside the curve)"
    lines = [f"  gain at 3 lambda/D: {g['contrast_gain_3lod']:.3g}  68 %: [{g['contrast_gain_3lod_lo']:.3g}, "
             f"{g['contrast_gain_3lod_hi']:.3g}]  95 %: [{g['contrast_gain_3lod_lo95']:.3g}, "
             f"{g['contrast_gain_3lod_hi95']:.3g}]"]
    if np.isfinite(g.get("log_gain_3_7lod", np.nan)):
        e = np.exp
        lines.append(f"  mean gain over 3-7 lambda/D: {e(g['log_gain_3_7lod']):.3g}  68 %: "
                     f"[{e(g['log_gain_3_7lod_lo']):.3g}, {e(g['log_gain_3_7lod_hi']):.3g}]  95 %: "
                     f"[{e(g['log_gain_3_7lod_lo95']):.3g}, {e(g['log_gain_3_7lod_hi95']):.3g}]")
    if g.get("raw_gain_inside_4lod") is not None:
        lines.append(f"  inside 4 lambda/D: ADI gain {g['adi_gain_inside_4lod']:.3g}, raw-noise gain (no ADI) "
                     f"{g['raw_gain_inside_4lod']:.3g}")
    return "\n".join(lines)


def run_report(args) -> int:
    """Handler of ``pwfc report DIR``."""
    from .report import build_report

    result = build_report(args.dir, args.out, overwrite=args.overwrite, _labels=CLI, nbranch=args.nbranch,
                          nproc=args.nproc)
    print(f"pwfc report: wrote {result['outputs']}")
    print(gain_lines(result))
    return 0
