"""The paper's figures, from plain arrays, written as PNG and PDF (atomically).

Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas: no pyplot state and no
global backend switch, so the same functions work headless (CLI, tests) and in notebooks (each
function also returns its ``Figure``). Every axis is labelled with its unit and every figure has
a title and legend, so it reads without a caption.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .io import atomic_path

FORMATS = ("png", "pdf")
COLORS = {"integrator": "tab:blue", "predictor": "tab:orange"}


def new_figure(width: float = 7.0, height: float = 4.5) -> Figure:
    """A Figure with an Agg canvas attached (no pyplot)."""
    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, stem: str | Path) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf`` atomically; return their paths."""
    paths = []
    for fmt in FORMATS:
        path = Path(f"{stem}.{fmt}")
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=fmt, bbox_inches="tight")
        paths.append(path)
    return paths


def _color(label: str, i: int) -> str:
    for key, color in COLORS.items():
        if key in label.lower():
            return color
    return f"C{i + 2}"


def _arcsec_axis(ax, arcsec_per_unit: float | None) -> None:
    if arcsec_per_unit:
        sec = ax.secondary_xaxis("top", functions=(lambda x: x * arcsec_per_unit,
                                                   lambda x: x / arcsec_per_unit))
        sec.set_xlabel("separation [arcsec]")


# --------------------------------------------------------------------------------------------
# contrast


def _log_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], stem: str | Path, style: str,
                xlabel: str, ylabel: str, title: str, arcsec_per_unit: float | None) -> Figure:
    """One line per label of a quantity against separation, log scale."""
    fig = new_figure()
    ax = fig.add_subplot()
    for i, (label, (sep, y)) in enumerate(curves.items()):
        ax.semilogy(sep, y, style, ms=3, color=_color(label, i), label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    _arcsec_axis(ax, arcsec_per_unit)
    save(fig, stem)
    return fig


def contrast_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], stem: str | Path, *,
                    xlabel: str = r"separation [$\lambda/D$]", arcsec_per_unit: float | None = None,
                    ylabel: str = r"5$\sigma$ contrast (student-t, throughput corrected)",
                    title: str = "ADI contrast curves (median ADI, VIP)") -> Figure:
    """Contrast against separation, log scale, one line per label."""
    return _log_curves(curves, stem, "o-", xlabel, ylabel, title, arcsec_per_unit)


def noise_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], stem: str | Path, *,
                 xlabel: str = r"separation [$\lambda/D$]", unit: str = "DN",
                 arcsec_per_unit: float | None = None,
                 title: str = "Noise curves (std of FWHM-aperture sums)") -> Figure:
    """Noise (aperture-sum std, image units) against separation, log scale."""
    return _log_curves(curves, stem, "-", xlabel, f"noise [{unit} per FWHM aperture]", title, arcsec_per_unit)


def contrast_gain(sep: np.ndarray, gains: Mapping[str, np.ndarray], stem: str | Path, *,
                  xlabel: str = r"separation [$\lambda/D$]", mark_at: float | None = 3.0,
                  arcsec_per_unit: float | None = None,
                  bands: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None) -> Figure:
    """Contrast gain C_int / C_pred against separation, each with its 68 % band when given in
    ``bands`` (same labels: (lo, hi)); 1 (no gain) as a dashed line."""
    fig = new_figure()
    ax = fig.add_subplot()
    for i, (label, g) in enumerate(gains.items()):
        ax.plot(sep, g, "-", lw=1.5, color=f"C{i}", label=label)
        if bands and label in bands:
            lo, hi = bands[label]
            ax.fill_between(sep, lo, hi, color=f"C{i}", alpha=0.25, lw=0, label="68 % interval")
    ax.axhline(1.0, color="k", ls="--", lw=1, label="no gain")
    if mark_at is not None:
        ax.axvline(mark_at, color="grey", ls=":", lw=1,
                   label=rf"{mark_at:g} $\lambda/D$ (Table 1)")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(r"contrast gain $C_{int}/C_{pred}$ [ratio]")
    ax.set_title("Contrast gain of the predictor over the integrator (> 1: predictor better)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    _arcsec_axis(ax, arcsec_per_unit)
    save(fig, stem)
    return fig


def sweep(series: Mapping[str, np.ndarray], setting: str, stem: str | Path) -> Figure:
    """The contrast gain at 3 lambda/D and over 3-7 lambda/D against the values of one swept
    ``setting`` (``pipelines.campaign.sweep_series``), each with its 68 % band; 1 dashed."""
    fig = new_figure()
    ax = fig.add_subplot()
    x = series["value"]
    for i, (name, label) in enumerate((("contrast_gain_3lod", r"at 3 $\lambda/D$"),
                                       ("gain_3_7lod", r"mean over 3-7 $\lambda/D$"))):
        ax.plot(x, series[name], "o-", color=f"C{i}", label=label)
        ax.fill_between(x, series[f"{name}_lo"], series[f"{name}_hi"], color=f"C{i}", alpha=0.25, lw=0,
                        label="68 % interval")
    ax.axhline(1.0, color="k", ls="--", lw=1, label="no gain")
    if np.all(x > 0) and x.max() / x.min() > 20:
        ax.set_xscale("log")
    ax.set_xlabel(setting)
    ax.set_ylabel(r"contrast gain $C_{int}/C_{pred}$ [ratio]")
    ax.set_title(f"Contrast gain against {setting} (> 1: predictor better)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    save(fig, stem)
    return fig


def images(frames: Mapping[str, np.ndarray], stem: str | Path, *, pxscale_arcsec: float,
           unit: str = "DN", percentile: float = 99.5) -> Figure:
    """Post-processed images side by side, same (symmetric) colour scale, axes in arcsec."""
    n = len(frames)
    fig = new_figure(4.2 * n + 1.0, 4.2)
    stack = np.concatenate([np.ravel(f) for f in frames.values()])
    vmax = float(np.nanpercentile(np.abs(stack), percentile)) or 1.0
    axes = fig.subplots(1, n, squeeze=False, sharey=True)[0]
    im = None
    for ax, (label, frame) in zip(axes, frames.items()):
        half = frame.shape[-1] / 2.0 * pxscale_arcsec
        im = ax.imshow(frame, origin="lower", cmap="RdBu_r", vmin=-vmax, vmax=vmax,
                       extent=(-half, half, -half, half))
        ax.set_title(label)
        ax.set_xlabel(r"$\Delta x$ [arcsec]")
    axes[0].set_ylabel(r"$\Delta y$ [arcsec]")
    fig.colorbar(im, ax=list(axes), label=f"residual intensity [{unit}]", shrink=0.85)
    fig.suptitle("Median-ADI post-processed images (same colour scale)")
    save(fig, stem)
    return fig


# --------------------------------------------------------------------------------------------
# telemetry


def rms_histograms(filt: Mapping[str, tuple[np.ndarray, np.ndarray]],
                   full: Mapping[str, tuple[np.ndarray, np.ndarray]], stem: str | Path) -> Figure:
    """Normalised histograms (bins sum to 1) of CL_filt and CL_full RMS, per controller.

    ``filt`` and ``full`` map label -> ``(probability, edges)``.
    """
    fig = new_figure(10.0, 4.0)
    axes = fig.subplots(1, 2)
    for ax, (name, hists) in zip(axes, ((r"$CL_{filt}$", filt), (r"$CL_{full}$", full))):
        for i, (label, (prob, edges)) in enumerate(hists.items()):
            ax.stairs(prob, edges, color=_color(label, i), label=label, lw=1.5)
        ax.set_xlabel(f"{name} RMS wavefront error [nm]")
        ax.set_ylabel("probability (counts / total)")
        ax.set_title(f"{name} residual RMS")
        ax.grid(True, alpha=0.3)
        ax.legend()
    save(fig, stem)
    return fig


def rms_timeseries(time_s: np.ndarray, filt_nm: np.ndarray, full_nm: np.ndarray,
                   intervals: Sequence[tuple[float, float]], stem: str | Path, *,
                   seeing_arcsec: np.ndarray | None = None) -> Figure:
    """CL_full (top) and CL_filt (bottom) RMS against time, predictor intervals shaded."""
    fig = new_figure(10.0, 6.0)
    axes = fig.subplots(2, 1, sharex=True)
    for ax, (name, y) in zip(axes, ((r"$CL_{full}$", full_nm), (r"$CL_{filt}$", filt_nm))):
        ax.plot(time_s, y, lw=0.5, color="k", label=f"{name} RMS")
        for j, (t0, t1) in enumerate(intervals):
            ax.axvspan(t0, t1, color="tab:orange", alpha=0.25,
                       label="predictor on" if j == 0 else None)
        ax.set_ylabel(f"{name} RMS [nm]")
        ax.grid(True, alpha=0.3)
        if seeing_arcsec is not None:
            twin = ax.twinx()
            twin.plot(time_s, seeing_arcsec, lw=1.0, color="tab:green", alpha=0.6)
            twin.set_ylabel("seeing at 500 nm [arcsec]", color="tab:green")
            ax.set_zorder(twin.get_zorder() + 1)  # RMS drawn over the seeing
            ax.patch.set_visible(False)
        ax.legend(loc="upper left")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle("Residual wavefront error (shaded: predictor driving the DM)")
    save(fig, stem)
    return fig


def psds(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], stem: str | Path,
         title: str = "Welch PSDs of closed-loop (CL) and pseudo-open-loop (POL) telemetry") -> Figure:
    """Welch PSDs (nm^2/Hz, mean over actuators) of CL and POL telemetry, log-log."""
    fig = new_figure()
    ax = fig.add_subplot()
    for i, (label, (f, p)) in enumerate(curves.items()):
        ls = "--" if "pol" in label.lower() else "-"
        ax.loglog(f[1:], p[1:], ls, color=_color(label, i), label=label)
    ax.set_xlabel("temporal frequency [Hz]")
    ax.set_ylabel(r"PSD [nm$^2$/Hz] (mean over actuators)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    save(fig, stem)
    return fig


def _kde(ax, values: np.ndarray, grid: np.ndarray, color: str, vertical: bool) -> None:
    from scipy.stats import gaussian_kde

    values = np.asarray(values, dtype=float)
    if values.size < 2 or np.ptp(values) == 0:
        return
    dens = gaussian_kde(values)(grid)
    dens = dens / dens.max()
    if vertical:
        ax.plot(dens, grid, color=color)
    else:
        ax.plot(grid, dens, color=color)


def seeing_vs_rms(points: Mapping[str, tuple[np.ndarray, np.ndarray]], stem: str | Path,
                  *, bin_s: float = 10.0) -> Figure:
    """Seeing against CL_filt RMS (``points``: label -> (rms_nm, seeing_arcsec)) with
    normalised kernel-density marginals: CL_filt on top, seeing on the right."""
    fig = new_figure(7.0, 6.0)
    gs = fig.add_gridspec(2, 2, width_ratios=(4, 1), height_ratios=(1, 4), hspace=0.05,
                          wspace=0.05)
    ax = fig.add_subplot(gs[1, 0])
    top = fig.add_subplot(gs[0, 0], sharex=ax)
    right = fig.add_subplot(gs[1, 1], sharey=ax)
    allx = np.concatenate([np.asarray(p[0], float) for p in points.values()])
    ally = np.concatenate([np.asarray(p[1], float) for p in points.values()])
    pad = lambda v: (v.min() - 0.1 * np.ptp(v) - 1e-9, v.max() + 0.1 * np.ptp(v) + 1e-9)
    gx, gy = np.linspace(*pad(allx), 200), np.linspace(*pad(ally), 200)
    for i, (label, (rms, seeing)) in enumerate(points.items()):
        color = _color(label, i)
        ax.scatter(rms, seeing, s=12, color=color, alpha=0.7, label=label)
        _kde(top, rms, gx, color, vertical=False)
        _kde(right, seeing, gy, color, vertical=True)
    ax.set_xlabel(rf"$CL_{{filt}}$ RMS [nm] ({bin_s:.3g}-s means)")
    ax.set_ylabel("seeing at 500 nm [arcsec]")
    ax.grid(True, alpha=0.3)
    ax.legend()
    top.set_ylabel("density\n[normalised]")
    right.set_xlabel("density\n[normalised]")
    top.tick_params(labelbottom=False)
    right.tick_params(labelleft=False)
    top.set_title("Seeing against filtered residual, with kernel densities")
    save(fig, stem)
    return fig


def strehl_histograms(values: Mapping[str, np.ndarray], stem: str | Path, *,
                      band: str = "", n_bins: int = 20) -> Figure:
    """Normalised histograms of the Strehl ratio per controller."""
    fig = new_figure()
    ax = fig.add_subplot()
    allv = np.concatenate([np.asarray(v, float) for v in values.values()])
    edges = np.linspace(allv.min(), allv.max() + 1e-9, n_bins + 1)
    for i, (label, v) in enumerate(values.items()):
        counts, _ = np.histogram(v, bins=edges)
        ax.stairs(counts / max(counts.sum(), 1), edges, color=_color(label, i), label=label)
    ax.set_xlabel(f"Strehl ratio {band} [fraction]".replace("  ", " "))
    ax.set_ylabel("probability (counts / total)")
    ax.set_title("Strehl ratio per controller")
    ax.grid(True, alpha=0.3)
    ax.legend()
    save(fig, stem)
    return fig
