"""A campaign's tables and figures, rebuilt from its files alone (``e2e.campaign`` schedules the
datasets; this module only reads what they wrote).

Layout: ``DIR/NAME/`` per dataset, or per replica ``DIR/NAME/rNN/``, each with ``dataset.json``
(its summary row), ``contrast.csv`` and the halves' telemetry. Outputs:

* ``DIR/summary.csv``: one row per dataset (:data:`SUMMARY_COLUMNS`); a dataset of several
  replicas is combined (:func:`combine_rows`);
* ``DIR/NAME/contrast.csv`` (:data:`CONTRAST_COLUMNS`) of a replicated dataset: the replicas
  combined per separation;
* the campaign figures: contrast curves, contrast gains with their 68 % bands, CL_filt/CL_full
  histograms and time series, PSDs (of replica 0 of a replicated dataset).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import figures, io, telemetry, uncertainty

SUMMARY_COLUMNS = ("dataset", "protocol", "replicas",
                   "filt_median_ratio", "filt_median_ratio_lo", "filt_median_ratio_hi", "filt_std_ratio",
                   "full_median_ratio", "full_std_ratio", "ref_median_ratio", "ref_std_ratio",
                   "contrast_gain_3lod", "contrast_gain_3lod_lo", "contrast_gain_3lod_hi",
                   "log_gain_3_7lod", "log_gain_3_7lod_lo", "log_gain_3_7lod_hi",
                   "frames_int", "frames_pred", "rotation_int_deg", "rotation_pred_deg",
                   "gain", "mixing", "ho_gain", "cutoff_lod", "order", "integrator_ho_gain", "integrator_cutoff_lod",
                   "sweep_key", "sweep_value")
CONTRAST_COLUMNS = ("sep_lod", "sep_arcsec", "noise_integrator", "noise_predictor", "contrast_integrator",
                    "contrast_predictor", "gain", "gain_lo", "gain_hi", "gain_raw", "flag_rotation", "flag_throughput",
                    "frames_int", "frames_pred", "rotation_int_deg", "rotation_pred_deg")
#: ratios of a replicated dataset reported as the geometric mean of the replicas, without interval
_MEAN_RATIOS = ("filt_std_ratio", "full_median_ratio", "full_std_ratio", "ref_median_ratio", "ref_std_ratio")
#: columns of a row with an interval: (column, how its value is stored: ratio or natural log)
_WITH_INTERVALS = (("filt_median_ratio", "ratio"), ("contrast_gain_3lod", "ratio"), ("log_gain_3_7lod", "log"))


def _estimate(row: dict, key: str, kind: str) -> uncertainty.Estimate:
    """A row's value and 68 % interval back as an Estimate in natural log."""
    value, lo, hi = (row.get(k) for k in (key, f"{key}_lo", f"{key}_hi"))
    if any(v is None or not np.isfinite(v) for v in (value, lo, hi)):
        return uncertainty.Estimate(float("nan"), float("nan"))
    if kind == "ratio":
        value, lo, hi = np.log(value), np.log(lo), np.log(hi)
    return uncertainty.Estimate.from_interval(value, lo, hi, 0.68)


def combine_rows(name: str, rows: list[dict]) -> dict:
    """The summary row of a dataset run as replicas: each value with an interval combined by
    :func:`pipelines.uncertainty.combine` (68 %), the other ratios as geometric means, the
    settings from replica 0."""
    out = dict(rows[0], dataset=name, replicas=len(rows))
    for key, kind in _WITH_INTERVALS:
        est = uncertainty.combine([_estimate(r, key, kind) for r in rows])
        values = np.array([est.log, *est.interval(0.68)])
        out[key], out[f"{key}_lo"], out[f"{key}_hi"] = (float(v) for v in (np.exp(values) if kind == "ratio" else values))
    for key in _MEAN_RATIOS:
        vals = np.array([r.get(key) if r.get(key) is not None else np.nan for r in rows], dtype=float)
        out[key] = float(np.exp(np.mean(np.log(vals)))) if np.all(np.isfinite(vals)) else None
    return out


def combine_contrast(tables: list[dict]) -> dict[str, np.ndarray]:
    """``contrast.csv`` of a dataset run as replicas: per separation, the replicas' gains combined
    (:func:`pipelines.uncertainty.combine`, 68 % band), noises, contrasts and raw-noise gains as
    geometric means, a flag where any replica is flagged."""
    n = min(len(t["gain"]) for t in tables)
    out = {c: tables[0][c][:n] for c in ("sep_lod", "sep_arcsec")}
    with np.errstate(divide="ignore", invalid="ignore"):
        for c in ("noise_integrator", "noise_predictor", "contrast_integrator", "contrast_predictor", "gain_raw"):
            out[c] = np.exp(np.mean([np.log(t[c][:n]) for t in tables], axis=0))
        for c in ("flag_rotation", "flag_throughput"):
            out[c] = np.max([t[c][:n] for t in tables], axis=0)
        for c in ("frames_int", "frames_pred", "rotation_int_deg", "rotation_pred_deg"):  # replica 0's
            out[c] = tables[0][c][:n] if c in tables[0] else np.full(n, np.nan)
        gain, lo, hi = (np.full(n, np.nan) for _ in range(3))
        for k in range(n):
            ests = [_estimate({"g": t["gain"][k], "g_lo": t["gain_lo"][k], "g_hi": t["gain_hi"][k]}, "g", "ratio")
                    for t in tables]
            est = uncertainty.combine(ests)
            a, b = est.interval(0.68)
            gain[k], lo[k], hi[k] = np.exp(est.log), np.exp(a), np.exp(b)
    out.update(gain=gain, gain_lo=lo, gain_hi=hi)
    return out


def dataset_dirs(out: Path, name: str, replicas: int) -> list[Path]:
    """The directories of a dataset's runs."""
    return [out / name] if replicas == 1 else [out / name / f"r{r:02d}" for r in range(replicas)]


def build_campaign_products(out: Path, datasets: list[tuple[str, int]],
                            sweeps: dict[str, tuple[str, object]] | None = None) -> list[dict]:
    """summary.csv and the campaign figures from the files of the complete ``datasets``
    (``(name, replicas)``, each of whose runs holds ``dataset.json``); ``sweeps`` names the
    swept setting and value of the datasets of a ``[sweep]`` (columns ``sweep_key``,
    ``sweep_value`` and one figure per setting, :func:`sweep_figures`); returns the rows."""
    out = Path(out)
    sweeps = sweeps or {}
    rows, tables, tele = [], {}, {}
    for name, replicas in datasets:
        dirs = dataset_dirs(out, name, replicas)
        task_rows = [json.loads((d / "dataset.json").read_text())["row"] for d in dirs]
        if replicas == 1:
            rows.append(dict(task_rows[0], dataset=name, replicas=1))
            tables[name] = io.read_csv(out / name / "contrast.csv")
        else:
            rows.append(combine_rows(name, task_rows))
            tables[name] = combine_contrast([io.read_csv(d / "contrast.csv") for d in dirs])
            io.write_csv(out / name / "contrast.csv", tables[name])
        tele[name] = {h: io.read_telemetry(dirs[0] / h / "telemetry.fits") for h in ("integrator", "predictor")}
        if name in sweeps:
            rows[-1]["sweep_key"], rows[-1]["sweep_value"] = sweeps[name]
    write_summary_csv(out / "summary.csv", rows)
    if rows:
        _figures(out, tables, tele)
        sweep_figures(out, rows)
    return rows


def sweep_series(rows: list[dict]) -> dict[str, dict[str, np.ndarray]]:
    """Per swept setting, the numeric values of its points in increasing order with the gain at
    3 lambda/D and the mean gain over 3-7 lambda/D (exp of the mean log gain), each with its 68 %
    interval (``lo``, ``hi``)."""
    out = {}
    for key in dict.fromkeys(r["sweep_key"] for r in rows if r.get("sweep_key")):
        points = [r for r in rows if r.get("sweep_key") == key and isinstance(r.get("sweep_value"), (int, float))
                  and not isinstance(r.get("sweep_value"), bool)]
        if not points:
            continue
        points.sort(key=lambda r: r["sweep_value"])
        col = lambda c, f=float: np.array([f(r[c]) if r.get(c) is not None else np.nan for r in points], dtype=float)
        series = {"value": col("sweep_value"), "dataset": [r["dataset"] for r in points]}
        for name in ("contrast_gain_3lod", "contrast_gain_3lod_lo", "contrast_gain_3lod_hi"):
            series[name] = col(name)
        for name in ("log_gain_3_7lod", "log_gain_3_7lod_lo", "log_gain_3_7lod_hi"):
            series[name.replace("log_gain", "gain")] = np.exp(col(name))
        out[key] = series
    return out


def sweep_figures(out: Path, rows: list[dict]) -> None:
    """``sweep_SECTION.KEY.png``: the contrast gain at 3 lambda/D and over 3-7 lambda/D against each
    swept setting, with their 68 % bands."""
    for key, series in sweep_series(rows).items():
        figures.sweep(series, key, out / f"sweep_{key}")


def headline(row: dict) -> str:
    """One line per dataset: the contrast gain at 3 lambda/D and the mean over 3-7 lambda/D,
    each with its 68 % interval, and CL_filt's median ratio."""
    f = lambda v: "nan" if v is None or not np.isfinite(v) else f"{v:.3g}"
    e = lambda v: None if v is None or not np.isfinite(v) else float(np.exp(v))
    return (f"  {row['dataset']} ({row.get('protocol')}, {row.get('replicas', 1)} replica(s)): gain at 3 lambda/D "
            f"{f(row.get('contrast_gain_3lod'))} [{f(row.get('contrast_gain_3lod_lo'))}, "
            f"{f(row.get('contrast_gain_3lod_hi'))}], mean over 3-7 lambda/D {f(e(row.get('log_gain_3_7lod')))} "
            f"[{f(e(row.get('log_gain_3_7lod_lo')))}, {f(e(row.get('log_gain_3_7lod_hi')))}] (68 %); CL_filt "
            f"median ratio {f(row.get('filt_median_ratio'))} [{f(row.get('filt_median_ratio_lo'))}, "
            f"{f(row.get('filt_median_ratio_hi'))}]")


def write_summary_csv(path: Path, rows: list[dict]) -> None:
    """``summary.csv``: :data:`SUMMARY_COLUMNS`, one row per dataset, NaN for missing numbers."""
    def fmt(v):
        if v is None or (isinstance(v, float) and not np.isfinite(v)):
            return "nan"
        return repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)

    io.write_rows(path, SUMMARY_COLUMNS, [[fmt(r.get(c)) for c in SUMMARY_COLUMNS] for r in rows])


def _figures(out: Path, tables: dict, tele: dict) -> None:
    curves, gains, bands, filt, full, psd, series = {}, {}, {}, {}, {}, {}, []
    for name, table in tables.items():
        sep = table["sep_lod"]
        curves[f"{name} integrator"] = (sep, table["contrast_integrator"])
        curves[f"{name} predictor"] = (sep, table["contrast_predictor"])
        gains[name] = (sep, table["gain"])
        bands[name] = (sep, table["gain_lo"], table["gain_hi"])
        for h, t in tele[name].items():
            series.append((name, h, t))
        for stream, store in (("cl_filt_nm", filt), ("cl_full_nm", full)):
            a, b = tele[name]["integrator"].streams[stream], tele[name]["predictor"].streams[stream]
            bins = telemetry.shared_bins(a, b)
            store[f"{name} integrator"] = telemetry.normalized_histogram(a, bins)
            store[f"{name} predictor"] = telemetry.normalized_histogram(b, bins)
        for h, t in tele[name].items():
            if "CL_FILT" in t.vectors and t.vectors["CL_FILT"].shape[0] >= 8:
                psd[f"CL {name} {h}"] = telemetry.vector_psd_nm(t.vectors["CL_FILT"], t.frame_rate_hz,
                                                                t.v2opd_um_per_volt, t.decimate["CL_FILT"])
    xlabel = r"separation [$\lambda/D$]"
    figures.contrast_curves(curves, out / "contrast_curves", xlabel=xlabel)
    grid = np.unique(np.concatenate([s for s, _ in gains.values()]))
    on_grid = lambda s, g: np.interp(grid, s, g, left=np.nan, right=np.nan)
    figures.contrast_gain(grid, {k: on_grid(s, g) for k, (s, g) in gains.items()}, out / "contrast_gains",
                          xlabel=xlabel, mark_at=3.0,
                          bands={k: (on_grid(s, lo), on_grid(s, hi)) for k, (s, lo, hi) in bands.items()})
    figures.rms_histograms(filt, full, out / "rms_histograms")
    _timeseries(series, out / "rms_timeseries")
    if psd:
        figures.psds(psd, out / "psd")


def _timeseries(series: list, stem: Path) -> None:
    """All datasets' CL_filt and CL_full one after the other, predictor halves shaded."""
    times, filt, full, on = [], [], [], []
    offset = 0.0
    for _, half, t in series:
        s = t.streams
        ts = s["time_s"] - s["time_s"][0] + offset
        times.append(ts)
        filt.append(s["cl_filt_nm"])
        full.append(s["cl_full_nm"])
        on.append(np.full(ts.size, half == "predictor"))
        offset = ts[-1] + 1.0 / t.frame_rate_hz
    time_s = np.concatenate(times)
    mask = np.concatenate(on)
    figures.rms_timeseries(time_s, np.concatenate(filt), np.concatenate(full), telemetry.true_intervals(time_s, mask),
                           stem)
