"""``build_report(dir)``: every table and figure of an observed dataset, rebuilt from its files.

The dataset is laid out as in ``docs/FORMATS.md`` (``integrator/`` and ``predictor/`` halves,
``psf.fits``, ``summary.json``, optional ``transmission.fits``, ``psf_perfect.fits`` and
``<half>/noncoro.fits``). Outputs go to ``DIR/report/`` (or ``out``):

* ``contrast.csv`` (``sep_px, sep_lod, sep_arcsec, noise_integrator, noise_predictor,
  contrast_integrator, contrast_predictor, gain``, then throughputs and Gaussian contrasts);
* ``table1.csv`` and ``table1.json``: the paper's Table-1 ratios and the gain at 3 lambda/D;
* ``report.json``: headline numbers, frames kept, rotation, settings, Strehl ratios;
* ``final_frame_integrator.fits``, ``final_frame_predictor.fits``;
* ``figures/*.png|pdf``: contrast curves, gain, noise curves, images, RMS histograms and time
  series, PSDs, seeing against CL_filt, Strehl histograms (those whose inputs exist);
* ``manifest.json``: the files written (``pwfc_files.folders``).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from . import adi, contrast, figures, io, process, telemetry, uncertainty
from .errors import PipelineInputError
from pwfc_files.folders import API, OutputFolder

log = logging.getLogger(__name__)

HALVES = ("integrator", "predictor")
#: blocks of a telemetry stream for the interval of a ratio of medians, when the number of
#: science frames (whose AO segments are the natural blocks) is unknown (choice)
DEFAULT_BLOCKS = 10


def settings_from_summary(summary: dict, psf: np.ndarray, **overrides) -> process.ContrastSettings:
    """Contrast settings from ``summary.json`` (pixel scale, starphot, FWHM, lambda/D)."""
    for key in ("pxscale_arcsec", "starphot"):
        if key not in summary:
            raise PipelineInputError(f"summary.json lacks {key!r}, needed for the contrast curve.")
    lod = summary.get("lambda_over_d_px")
    if not lod and summary.get("wavelength_m") and summary.get("diameter_m"):
        lod = contrast.lambda_over_d_px(summary["wavelength_m"], summary["diameter_m"],
                                        summary["pxscale_arcsec"])
    fwhm = summary.get("fwhm_px") or contrast.measure_fwhm(psf)
    try:
        return process.ContrastSettings(fwhm_px=float(fwhm), pxscale_arcsec=float(summary["pxscale_arcsec"]),
                                        starphot=float(summary["starphot"]), lod_px=float(lod) if lod else None,
                                        **overrides)
    except PipelineInputError as exc:  # a value of summary.json's out of range: name the file
        if getattr(exc, "setting", None) in overrides:  # the user's option, not the file's
            raise
        raise PipelineInputError(f"summary.json: {exc}") from None


def build_report(directory: str | Path, out: str | Path | None = None, *, overwrite: bool = False,
                 _labels: dict | None = None, **overrides) -> dict:
    """Rebuild every table and figure of the dataset in ``directory``; return the headlines.

    ``out`` (default ``directory/report``) must be new, empty, or an earlier report with
    ``overwrite`` (whose listed files are removed first, no other file: ``pwfc_files.folders``);
    ``overrides`` are :class:`~pipelines.process.ContrastSettings` fields (e.g. ``nbranch``).
    The headlines returned name the dataset and the report's folder as given; ``report.json``
    names them relative to the report's folder.
    """
    root, psf, summary, settings = _read_dataset(directory, overrides)
    halves, tele, strehl_inputs = _read_halves(root), _read_telemetry(root), _read_strehl_inputs(root)
    out = Path(out) if out else root / "report"  # every input read and checked: now the folder
    folder = OutputFolder(out, "report", overwrite=overwrite, labels=_labels or API)
    with folder.writing():
        figdir = out / "figures"
        result = {"dataset": str(root), "outputs": str(out)}
        pair = _contrast(halves, out, figdir, psf, settings)
        result.update(process.pair_summary(pair, settings))
        if tele:
            frames = summary.get("n_frames") or {}
            blocks = min(frames.values()) if frames else DEFAULT_BLOCKS
            result["table1"] = _telemetry(tele, out, figdir, pair.gain_3lod, int(blocks))
        result["strehl"] = _strehl(strehl_inputs, psf, figdir, tele)
        # the file names the dataset from where it lies, so it stays true when both move (a campaign's)
        io.write_json(out / "report.json", {**result, "dataset": os.path.relpath(root, out), "outputs": "."})
    return result


# --------------------------------------------------------------------------------------------
# contrast part


def contrast_gain(directory: str | Path, **overrides) -> process.PairResult:
    """Contrast curves of both halves of an observed dataset, the gain and its intervals.

    Parameters
    ----------
    directory : str or Path
        A dataset written by ``pwfc observe`` (docs/FORMATS.md).
    **overrides
        :class:`~pipelines.process.ContrastSettings` fields (``nbranch``, ``fc_snr``, ...).

    Returns
    -------
    PairResult
        ``.gain`` per separation (``.integrator.sep_px``), ``.gain_3lod_estimate`` and
        ``.log_gain_range`` (mean ln gain over 3-7 lambda/D), each an
        :class:`~pipelines.uncertainty.Estimate` of ln gain (``.interval(0.68)``), the curves.
    """
    root, psf, _, settings = _read_dataset(directory, overrides)
    return _pair(psf, settings, _read_halves(root))


def _read_dataset(directory: str | Path, overrides: dict) -> tuple[Path, np.ndarray, dict, process.ContrastSettings]:
    """The dataset's folder, off-axis PSF, summary and contrast settings (with ``overrides``)."""
    root = Path(directory)
    if not root.is_dir():
        raise PipelineInputError(f"The dataset directory {root} does not exist.")
    psf = io.read_psf(root / "psf.fits")
    summary = io.read_summary(root / "summary.json")
    return root, psf, summary, settings_from_summary(summary, psf, **overrides)


def _predictor_psf(root: Path) -> np.ndarray | None:
    """The predictor half's own off-axis PSF, ``predictor/psf.fits``, if the dataset has one
    (``psf.fits`` is the integrator's, and both halves' when it has not)."""
    path = root / "predictor" / "psf.fits"
    return io.read_psf(path) if path.is_file() else None


def _read_halves(root: Path) -> dict:
    """Both halves' cubes and angles and the vortex transmission (None when absent), checked."""
    halves = {"cubes": {h: io.read_cube(root / h / "cube.fits") for h in HALVES},
              "angles": {h: io.read_angles(root / h / "angles.fits") for h in HALVES}}
    for h in HALVES:
        adi.check_cube_angles(halves["cubes"][h], halves["angles"][h], f"{h} cube")
    trans_path = root / "transmission.fits"
    halves["transmission"] = io.read_transmission(trans_path) if trans_path.is_file() else None
    halves["psf_predictor"] = _predictor_psf(root)
    return halves


def _pair(psf: np.ndarray, settings: process.ContrastSettings, halves: dict) -> process.PairResult:
    cubes, angles = halves["cubes"], halves["angles"]
    return process.process_pair(cubes["integrator"], angles["integrator"], cubes["predictor"],
                                angles["predictor"], psf, settings, transmission=halves["transmission"],
                                psf_pred=halves["psf_predictor"])


def _contrast(halves: dict, out: Path, figdir: Path, psf: np.ndarray,
              settings: process.ContrastSettings) -> process.PairResult:
    pair = _pair(psf, settings, halves)
    io.write_csv(out / "contrast.csv", process.pair_columns(pair))
    for half, curve in zip(HALVES, (pair.integrator, pair.predictor)):
        io.write_fits(out / f"final_frame_{half}.fits", curve.final_frame,
                      {"BUNIT": "DN", "PIXSCALE": settings.pxscale_arcsec})
    _contrast_figures(pair, settings, figdir)
    return pair


def _contrast_figures(pair: process.PairResult, s: process.ContrastSettings, figdir: Path) -> None:
    ci, cp = pair.integrator, pair.predictor
    if s.lod_px:
        sep, xlabel, per_unit = ci.sep_lod, r"separation [$\lambda/D$]", s.lod_px * s.pxscale_arcsec
    else:
        sep, xlabel, per_unit = ci.sep_arcsec, "separation [arcsec]", None
    scale = (1.0 / s.lod_px) if s.lod_px else s.pxscale_arcsec
    figures.contrast_curves({"integrator": (sep, ci.contrast_student),
                             "predictor": (sep, cp.contrast_student)}, figdir / "contrast",
                            xlabel=xlabel, arcsec_per_unit=per_unit)
    label = r"$C_{int}/C_{pred}$"
    figures.contrast_gain(sep, {label: pair.gain}, figdir / "contrast_gain",
                          xlabel=xlabel, mark_at=3.0 if s.lod_px else None,
                          arcsec_per_unit=per_unit, bands={label: pair.gain_band(0.68)})
    noise = {}
    for half, curve in (("integrator", ci), ("predictor", cp)):
        r, n, _ = contrast.noise_curve(curve.final_frame, s.fwhm_px)
        noise[half] = (r * scale, n)
    figures.noise_curves(noise, figdir / "noise_curves", xlabel=xlabel, arcsec_per_unit=per_unit,
                         title="Noise curves of the ADI images (std of FWHM-aperture sums)")
    figures.images({"integrator": ci.final_frame, "predictor": cp.final_frame},
                   figdir / "images", pxscale_arcsec=s.pxscale_arcsec)


# --------------------------------------------------------------------------------------------
# telemetry part


def _read_telemetry(root: Path) -> dict[str, io.Telemetry]:
    found = {h: root / h / "telemetry.fits" for h in HALVES}
    present = {h: p for h, p in found.items() if p.is_file()}
    if len(present) == 1:
        log.warning("only %s telemetry found; Table 1 needs both halves", list(present))
    return {h: io.read_telemetry(p) for h, p in present.items()} if len(present) == 2 else {}


def controller_rows(tel: io.Telemetry, half: str) -> np.ndarray:
    """Rows of a half's telemetry where its controller drove the DM (``predictor_on``)."""
    on = tel.streams.get("predictor_on")
    n = tel.streams["time_s"].size
    if on is None:
        return np.ones(n, dtype=bool)
    rows = on if half == "predictor" else ~on
    return rows if rows.any() else np.ones(n, dtype=bool)


def _telemetry(tele: dict[str, io.Telemetry], out: Path, figdir: Path, gain_3lod: float,
               n_blocks: int = DEFAULT_BLOCKS) -> dict:
    rows = {h: controller_rows(t, h) for h, t in tele.items()}
    col = lambda h, name: tele[h].streams[name][rows[h]]
    has_ref = all("cl_ref_nm" in t.streams for t in tele.values())  # simulated telemetry has CL_ref
    ref = (col("integrator", "cl_ref_nm"), col("predictor", "cl_ref_nm")) if has_ref else (None, None)
    ratios = telemetry.table1_ratios(col("integrator", "cl_filt_nm"), col("predictor", "cl_filt_nm"),
                                     col("integrator", "cl_full_nm"), col("predictor", "cl_full_nm"), *ref)
    times = [col(h, "time_s") for h in HALVES]  # the paired protocol: the same sky times, sample for sample
    paired = times[0].shape == times[1].shape and np.array_equal(times[0], times[1])
    ratios["telemetry_paired"] = bool(paired)
    for name in ("filt", "full") + (("ref",) if has_ref else ()):
        est = uncertainty.log_ratio_of_medians(col("integrator", f"cl_{name}_nm"), col("predictor", f"cl_{name}_nm"),
                                               n_blocks, paired=paired)
        lo, hi = est.interval(0.68)
        ratios[f"{name}_median_ratio_lo"], ratios[f"{name}_median_ratio_hi"] = float(np.exp(lo)), float(np.exp(hi))
    ratios["contrast_gain_3lod"] = gain_3lod
    io.write_json(out / "table1.json", ratios)
    io.write_csv(out / "table1.csv", {k: [v] for k, v in ratios.items()})
    hists = {}
    for name in ("cl_filt_nm", "cl_full_nm"):
        bins = telemetry.shared_bins(col("integrator", name), col("predictor", name))
        hists[name] = {h: telemetry.normalized_histogram(col(h, name), bins) for h in HALVES}
    figures.rms_histograms(hists["cl_filt_nm"], hists["cl_full_nm"], figdir / "rms_histograms")
    _timeseries(tele, figdir)
    _psds(tele, figdir)
    if all("seeing_arcsec" in t.streams for t in tele.values()):
        _seeing(tele, rows, figdir)
    return ratios


def summary_bin_s(durations_s: list[float], paper_bin_s: float = 10.0, min_bins: int = 5) -> float:
    """The paper's 10-s bins, shortened for short runs so each half has ``min_bins`` points."""
    return min(paper_bin_s, min(durations_s) / min_bins)


def _seeing(tele: dict[str, io.Telemetry], rows: dict[str, np.ndarray], figdir: Path) -> None:
    times = {h: tele[h].streams["time_s"][rows[h]] for h in HALVES}
    bin_s = summary_bin_s([float(np.ptp(t)) + 1.0 / tele[h].frame_rate_hz
                           for h, t in times.items()])
    points = {}
    for h in HALVES:
        s = tele[h].streams
        seeing, rms = telemetry.seeing_vs_rms(times[h], s["seeing_arcsec"][rows[h]],
                                              s["cl_filt_nm"][rows[h]], bin_s)
        points[h] = (rms, seeing)
    figures.seeing_vs_rms(points, figdir / "seeing_vs_cl_filt", bin_s=bin_s)


def _timeseries(tele: dict[str, io.Telemetry], figdir: Path) -> None:
    si, sp = tele["integrator"].streams, tele["predictor"].streams
    offset = 0.0
    if sp["time_s"][0] <= si["time_s"][-1]:  # halves timed from their own start
        offset = si["time_s"][-1] - sp["time_s"][0] + 1.0 / tele["predictor"].frame_rate_hz
    time = np.concatenate([si["time_s"], sp["time_s"] + offset])
    cat = lambda name: np.concatenate([si[name], sp[name]])
    if "predictor_on" in si and "predictor_on" in sp:
        on = cat("predictor_on").astype(bool)
    else:
        on = np.r_[np.zeros(si["time_s"].size, bool), np.ones(sp["time_s"].size, bool)]
    seeing = cat("seeing_arcsec") if "seeing_arcsec" in si and "seeing_arcsec" in sp else None
    figures.rms_timeseries(time, cat("cl_filt_nm"), cat("cl_full_nm"),
                           telemetry.true_intervals(time, on), figdir / "rms_timeseries",
                           seeing_arcsec=seeing)


def _psds(tele: dict[str, io.Telemetry], figdir: Path) -> None:
    curves = {}
    for h, t in tele.items():
        for hdu, label in (("CL_FILT", "CL"), ("POL", "POL")):
            if hdu in t.vectors and t.vectors[hdu].shape[0] >= 8:
                curves[f"{label} {h}"] = telemetry.vector_psd_nm(
                    t.vectors[hdu], t.frame_rate_hz, t.v2opd_um_per_volt, t.decimate[hdu])
    if curves:
        figures.psds(curves, figdir / "psd")


# --------------------------------------------------------------------------------------------
# Strehl part


def _read_strehl_inputs(root: Path) -> dict:
    """The perfect PSF and each half's non-coronagraphic cutouts, where present, checked."""
    perfect_path = root / "psf_perfect.fits"
    if not perfect_path.is_file():
        return {}
    found = {h: root / h / "noncoro.fits" for h in HALVES}
    return {"perfect": io.read_psf(perfect_path),
            "noncoro": {h: io.read_cube(p) for h, p in found.items() if p.is_file()}}


def _strehl(inputs: dict, psf: np.ndarray, figdir: Path, tele: dict[str, io.Telemetry]) -> dict:
    result: dict = {}
    values = {}
    if inputs:
        perfect = inputs["perfect"]
        result["psf"] = telemetry.strehl_ratio(psf, perfect)
        for h, cube in inputs["noncoro"].items():
            values[h] = telemetry.strehl_series(cube, perfect)
            result[f"{h}_median"] = float(np.median(values[h]))
    if values:
        figures.strehl_histograms(values, figdir / "strehl_histograms")
    elif tele and all("strehl_h" in t.streams for t in tele.values()):
        values = {f"{h} (Marechal, simulation)": t.streams["strehl_h"] for h, t in tele.items()}
        figures.strehl_histograms(values, figdir / "strehl_histograms", band="H")
    return result
