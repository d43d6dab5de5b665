"""The sky measured from POL telemetry (``pwfc sky``): its frozen-flow layers, their share of the
controllable power, and r0.

- **Which POL**: the unbiased one (every calibrated mode at unit gain) where the file carries it
  (pwfc's AOT files: ``POL_FULL``), on the actuators the pupil lights where it says which, as
  ``e2e.frozen_share`` measures the loop's own; else the POL as recorded. A filtered POL (the
  paper's, the predictor's modal gains: HO gain 0 leaves the high orders out) hides the wind
  peaks of the modes it filters and biases their variances.
- **Layers and frozen share**: :func:`pipelines.frozen_flow.find_frozen_flow`, Poyneer, van Dam
  & Veran 2009's method (the temporal PSD of each spatial Fourier mode of the POL, peaks at
  ``f = -k.v`` lined up across the modes). Each layer's ``power_fraction`` is the share of the
  controllable power in its peaks; their sum, the frozen share, is what Poyneer et al. report
  (a lower bound on the translating share, docs/SCIENCE.md).
- **Winds and Cn2 shares**: against the forward model of :mod:`pipelines.layer_model` (what a
  translating layer puts in each tapered mode), on the modes' correlations ``R_m(tau) / R_m(0)``:
  each layer's wind refined at 0.1-0.3 s (the search finds them 0.3-3.5 m/s off: the taper
  mixes slower-turning spatial frequencies into each peak); the layers' shares of the power,
  non-negative least squares at 2-200 ms (from the loop's lag, where they make the integrator's
  error, to where they have turned apart), normalised over the layers found (``cn2_fraction``:
  the power of layers too weak to be found goes to the others).
- **Boiling**: the rate ``1 / tau_c`` of ``tau_k = tau_c (|k| / k_c)^(-2/3)`` from the term
  linear in the lag of the modes' structure functions at 1-8 ms (:mod:`pipelines.boiling`:
  translation is smooth in time, boiling is not), with a 68 % delete-a-block jackknife interval
  (sampling only); no layer model is needed, so it is measured whether or not a layer is found.
  It is the sky's rate where the POL is the phase at the actuators; through a pyramid's closed
  loop the POL looks less rough than the sky, and ``pwfc sky-loop`` (``e2e.sky_loop``) turns
  the reading into the sky's rate by running the measured sky through the recording system.
- **r0** (500 nm): from the variances of the POL's modal coefficients, ``a = pinv(M2C) w``, against
  von Karman's, ``var a_i = int |H_i(k)|^2 0.023 r0^(-5/3) (k^2 + L0^-2)^(-11/6) d^2k`` with
  ``H_i`` the Fourier transform of mode i's projection weights on the pupil
  (``M_i W / sum M_i^2 W``, piston removed); each mode gives ``r0_i = (var a_i / var_i(r0 = 1 m))^(-3/5)``, and r0
  is their median over ``R0_MODES`` (tip and tilt left out: the outer scale and vibrations
  dominate them; the low orders kept: a predictor's filtered POL drops the high orders' HO gain,
  and the PyWFS's aliasing adds to them), on the POL as recorded, not the unbiased one: a mode
  the loop does not control is measured in open loop, where the PyWFS's optical gain is below 1
  (on the tiny system, the uncontrolled modes' r0 come out 10-30 % high). It needs the modes' OPD maps and M2C, which an AOT
  file carries (``modes``, ``modes_to_commands``); without them r0 is not measured.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import PipelineInputError
from .frozen_flow import SEGMENT_FRAMES, find_frozen_flow
from .boiling import BLOCKS, boiling_rate, k_moment
from .layer_model import (FRACTION_LAGS_S, REFINE_LAGS_S, LayerModel, lags_in_frames, layer_shares, mode_coefficients,
                          mode_correlations, refine_winds)
from .pol_input import ModalBasis, check_basis

R0_MODES = (2, 50)
"""Modes (0-based, end excluded) whose variances give r0: after tip and tilt, the first 48 KL
modes, all below about 4 lambda/D, where every Keck configuration of the paper runs at LO gain 1
(choice; docs/SOURCES.md)."""

PAD = 8
"""Zero padding of the mode maps before their FFT: frequency steps of 1 / (8 D), fine enough for
the von Karman spectrum's turnover at 1 / L0 (L0 = 20 m: 0.05 cycles/m, 4 steps)."""

VON_KARMAN_CONSTANT = 0.023
"""The phase PSD's constant, ``0.023 r0^(-5/3) (f^2 + L0^-2)^(-11/6)`` (Noll 1976; as
``e2e.atmosphere.von_karman_psd``)."""

WAVELENGTH_R0_M = 500e-9

NO_BOILING_RATE_HZ = 0.01
"""A boiling rate below 1 / (100 s) is reported as none: the roughness fit reads pure frozen flow
as a rate of about 1 / (200 s) on the simulator's skies (:mod:`pipelines.boiling`)."""


@dataclass
class SkyEstimate:
    layers: list[dict] = field(default_factory=list)
    frozen_share: float = 0.0
    r0_m: float | None = None
    r0_per_mode_m: list[float] = field(default_factory=list)
    r0_note: str = ""
    detection_threshold: float = 0.0
    resolution_hz: float = 0.0
    boiling_time_s: float | None = None
    boiling_time_68_s: list = field(default_factory=list)
    boiling_rate_hz: float | None = None
    boiling_rate_sd_hz: float | None = None
    boiling_note: str = ""


def von_karman_mode_variances(basis: ModalBasis, modes: np.ndarray, outer_scale_m: float,
                              r0_m: float = 1.0) -> np.ndarray:
    """Variance (m^2 of OPD) of the projection of von Karman turbulence (r0 at 500 nm) on each of
    ``modes`` (module docstring)."""
    n = basis.maps.shape[1]
    size = PAD * n
    k = np.fft.fftfreq(size, basis.pixel_m)
    k2 = k[:, None] ** 2 + k[None, :] ** 2
    psd = VON_KARMAN_CONSTANT * r0_m ** (-5 / 3) * (k2 + outer_scale_m ** -2) ** (-11 / 6)  # rad^2 m^2
    dk2 = (1.0 / (size * basis.pixel_m)) ** 2
    w = np.asarray(basis.pupil, dtype=float)
    out = []
    for i in modes:
        m = np.asarray(basis.maps[i], dtype=float)
        weights = m * w / np.sum(m * m * w)
        weights -= w * (weights.sum() / w.sum())  # piston removed: no sensor sees it (and it is infinite for L0 -> inf)
        h = np.fft.fft2(weights, s=(size, size))
        out.append(np.sum(np.abs(h) ** 2 * psd) * dk2)
    return np.array(out) * (WAVELENGTH_R0_M / (2 * np.pi)) ** 2


def modal_r0(pol_m: np.ndarray, basis: ModalBasis, outer_scale_m: float,
             modes: tuple[int, int] = R0_MODES) -> tuple[float, np.ndarray]:
    """(r0 in m at 500 nm, each mode's r0) from the POL's modal variances (module docstring)."""
    lo, hi = modes[0], min(modes[1], basis.m2c.shape[1])
    if hi <= lo:
        raise PipelineInputError(f"the modal basis has {basis.m2c.shape[1]} modes: r0 needs modes {lo} and on.")
    coeffs = np.linalg.lstsq(basis.m2c.astype(np.float64), (pol_m - pol_m.mean(axis=0)).T.astype(np.float64),
                             rcond=None)[0]  # (modes, frames), m of mode amplitude
    measured = np.var(coeffs[lo:hi], axis=1)
    theory = von_karman_mode_variances(basis, np.arange(lo, hi), outer_scale_m)
    r0_each = (measured / theory) ** (-3 / 5)
    # a mode the POL does not hold (beyond the controlled ones, or at HO gain 0 in a filtered POL)
    # has almost no variance, so an r0 orders of magnitude too large: left out of the median
    held = r0_each < 3 * np.percentile(r0_each, 25)
    return float(np.median(r0_each[held])), r0_each


def estimate_sky(pol, outer_scale_m: float = 20.0, segment_frames: int = SEGMENT_FRAMES, seed: int = 0) -> SkyEstimate:
    """The sky of ``pol`` (:class:`pipelines.pol_input.PolTelemetry`, every loop frame): layers,
    frozen share, and r0 where it carries its modal basis (module docstring)."""
    basis = pol.basis
    series, ij = sky_series(pol)
    found = find_frozen_flow(series, ij, pol.actuators_across, pol.pitch_m, pol.frame_rate_hz, segment_frames, seed=seed)
    est = SkyEstimate([], round(found.share, 4), detection_threshold=found.null_score,
                      resolution_hz=found.resolution_hz)
    model = LayerModel(ij, pol.actuators_across, pol.pitch_m, outer_scale_m)
    coefficients = mode_coefficients(series, ij, pol.actuators_across, pol.pitch_m)
    if found.layers:
        est.layers = _model_layers(coefficients, model, pol.frame_rate_hz, found.layers)
    _measure_boiling(est, coefficients, model, pol)
    if basis is None:
        est.r0_note = "not measured: the telemetry carries no modal basis (an AOT file's modes and modes_to_commands)"
    else:
        check_basis(basis, pol.path)
        r0, each = modal_r0(pol.pol_m, basis, outer_scale_m)  # the controlled modes' POL (module docstring)
        est.r0_m, est.r0_per_mode_m = round(r0, 4), [round(float(x), 4) for x in each]
        est.r0_note = (f"median over modes {R0_MODES[0]}-{min(R0_MODES[1], basis.m2c.shape[1]) - 1} of the POL's "
                       f"modal variances against von Karman's (L0 = {outer_scale_m:g} m)")
    return est


def sky_series(pol) -> tuple[np.ndarray, np.ndarray]:
    """(POL frames x actuators, their grid indices) that the sky is measured on: the unbiased POL
    where the file carries it, on the actuators the pupil lights where it says which (module
    docstring); a POL that keeps one loop frame in several is refused (the wind peaks, the
    roughness and the correlations' lags need every frame)."""
    if pol.decimation != 1:
        raise PipelineInputError(f"The POL of {pol.path} keeps one frame in {pol.decimation}: the wind peaks need "
                                 "every loop frame.")
    series = pol.pol_full_m if pol.pol_full_m is not None else pol.pol_m
    lit = pol.lit if pol.lit is not None and pol.lit.sum() >= 4 else np.ones(len(pol.actuator_ij), bool)
    return series[:, lit], pol.actuator_ij[lit]


def given_layers(telemetry, winds_mps, outer_scale_m: float = 20.0) -> dict:
    """What :func:`estimate_sky` reads from ``telemetry`` (an AOT file or pwfc's
    ``telemetry.fits``, or a :class:`pipelines.pol_input.PolTelemetry` read) when the layers'
    winds are given (m/s, (vx, vy) each), no search run: ``boiling_rate_hz`` and
    ``boiling_rate_sd_hz``, the layers' ``cn2_fractions`` (normalised over them) and ``r0_m``
    (None without a modal basis). ``pwfc sky-loop`` reads its calibration runs so."""
    from .pol_input import PolTelemetry, read_pol

    pol = telemetry if isinstance(telemetry, PolTelemetry) else read_pol(telemetry, min_frames=4 * 2048)
    series, ij = sky_series(pol)
    model = LayerModel(ij, pol.actuators_across, pol.pitch_m, outer_scale_m)
    coefficients = mode_coefficients(series, ij, pol.actuators_across, pol.pitch_m)
    rate, sd = _boiling_of(coefficients, model, pol)
    lags = lags_in_frames(FRACTION_LAGS_S, pol.frame_rate_hz)
    shares = layer_shares(model, mode_correlations(coefficients, lags), lags / pol.frame_rate_hz,
                          [np.asarray(v, dtype=float) for v in winds_mps]) if len(winds_mps) else np.zeros(0)
    r0 = modal_r0(pol.pol_m, pol.basis, outer_scale_m)[0] if pol.basis is not None else None
    return {"boiling_rate_hz": rate, "boiling_rate_sd_hz": sd,
            "cn2_fractions": (shares / (shares.sum() or 1.0)).tolist(), "r0_m": r0}


def _boiling_of(coefficients: np.ndarray, model: LayerModel, pol) -> tuple[float, float]:
    """(rate 1/s, its jackknife sd) of :func:`pipelines.boiling.boiling_rate`, over blocks of a
    second (2 to ``BLOCKS``)."""
    moment = k_moment(model.weights, model.kx_fine, model.ky_fine, pol.pitch_m)
    blocks = int(np.clip(len(coefficients) / pol.frame_rate_hz, 2, BLOCKS))
    return boiling_rate(coefficients, pol.frame_rate_hz, moment, blocks)


def boiling_time(rate_hz: float) -> float | None:
    """The boiling time (s, to 1 ms) of a rate (1/s); None below ``NO_BOILING_RATE_HZ``."""
    return None if rate_hz < NO_BOILING_RATE_HZ else round(1.0 / rate_hz, 3)


def _model_layers(coefficients: np.ndarray, model: LayerModel, rate_hz: float, found: list[dict]) -> list[dict]:
    """The layers found, with their winds refined and their Cn2 shares, from the modes'
    correlations against :class:`pipelines.layer_model.LayerModel`'s (module docstring)."""
    sets = {name: lags_in_frames(lags, rate_hz) for name, lags in (("refine", REFINE_LAGS_S), ("shares", FRACTION_LAGS_S))}
    every = np.unique(np.concatenate(list(sets.values())))
    corr = mode_correlations(coefficients, every)
    rows = {name: np.searchsorted(every, lags) for name, lags in sets.items()}
    seconds = {name: lags / rate_hz for name, lags in sets.items()}
    winds = refine_winds(model, corr[rows["refine"]], seconds["refine"], [(x["vx_mps"], x["vy_mps"]) for x in found])
    shares = layer_shares(model, corr[rows["shares"]], seconds["shares"], winds)
    total = float(shares.sum()) or 1.0
    layers = []
    for lay, v, share in zip(found, winds, shares):
        layers.append({"speed_mps": round(float(np.hypot(*v)), 2),
                       "direction_deg": round(float(np.degrees(np.arctan2(v[1], v[0])) % 360), 1),
                       "vx_mps": round(float(v[0]), 2), "vy_mps": round(float(v[1]), 2),
                       "power_fraction": round(lay["power_fraction"], 4),
                       "cn2_fraction": round(float(share) / total, 4),
                       "found_speed_mps": round(lay["speed_mps"], 2),
                       "found_direction_deg": round(lay["direction_deg"], 1)})
    return layers


def _measure_boiling(est: SkyEstimate, coefficients: np.ndarray, model: LayerModel, pol) -> None:
    """The boiling time and its 68 % interval (:func:`_boiling_of`: the rate and its jackknife sd);
    a rate below ``NO_BOILING_RATE_HZ`` (or an interval reaching it) leaves the time (or the
    interval's end) unbounded: None."""
    try:
        rate_hz, sd_hz = _boiling_of(coefficients, model, pol)
    except ValueError as err:
        est.boiling_note = f"not measured: {err}"
        return
    est.boiling_rate_hz, est.boiling_rate_sd_hz = round(rate_hz, 5), round(sd_hz, 5)
    est.boiling_time_s = boiling_time(rate_hz)
    est.boiling_time_68_s = [boiling_time(rate_hz + sd_hz), boiling_time(rate_hz - sd_hz)]
    est.boiling_note = ("decorrelation time at the DM's cutoff, tau_k = tau_c (|k| / k_c)^(-2/3), from the term linear "
                        "in the lag of the modes' structure functions at 1-8 ms (translation is smooth in time, "
                        "boiling is not); None: no boiling measured. Through a pyramid's loop it is the POL's "
                        "roughness, which the optical gain lowers (docs/SCIENCE.md)")


def atmosphere_toml(est: SkyEstimate, outer_scale_m: float, source: str) -> str:
    """An ``[atmosphere]`` section pwfc configs accept: the ``"custom"`` profile of the layers
    found, with their refined winds and Cn2 shares (the power the search did not resolve into a
    layer goes to them in proportion), the boiling time measured (pure frozen flow where none is),
    and r0."""
    if not est.layers:
        raise PipelineInputError(f"no frozen-flow layer stands above the noise in {source}: there is no "
                                 "[atmosphere] section to write (record longer, or the sky boils too fast).")
    lines = [f"# written by pwfc sky from {source}",
             f"# frozen share measured: {est.frozen_share:.3f} of the controllable power in {len(est.layers)} "
             "wind peak(s)", "[atmosphere]", 'profile = "custom"']
    if est.r0_m is not None:
        lines.append(f"r0_m = {est.r0_m:.4f}                  # {est.r0_note}")
    else:
        lines.append(f"# r0_m {est.r0_note}")
    lines.append(f"outer_scale_m = {outer_scale_m:g}")
    lo, hi = (est.boiling_time_68_s + [None, None])[:2]
    span = (f"68 %: {f'{lo:g} s' if lo is not None else f'{1 / NO_BOILING_RATE_HZ:g} s or more'} to "
            f"{f'{hi:g} s' if hi is not None else 'none'}")
    if est.boiling_time_s is None:
        lines.append(f"frozen_fraction = 1.0            # no boiling measured ({span})")
    else:
        lines.append(f"boiling_time_s = {min(est.boiling_time_s, 1e4):.3f}          # measured ({span})")
    for lay in est.layers:
        lines += ["[[atmosphere.layers]]", f"cn2_fraction = {max(lay['cn2_fraction'], 1e-4):.4f}",
                  f"speed_mps = {lay['speed_mps']:.2f}", f"direction_deg = {lay['direction_deg']:.1f}"]
    return "\n".join(lines) + "\n"


def sky_figure(est: SkyEstimate, stem) -> None:
    """The layers found: each wind vector (m/s) in the plane of the DM grid, its marker's area in
    proportion to its share of the controllable power."""
    from . import figures

    fig = figures.new_figure(5.5, 5.0)
    ax = fig.add_subplot()
    top = max([20.0] + [1.2 * lay["speed_mps"] for lay in est.layers])
    for i, lay in enumerate(est.layers):
        ax.annotate("", (lay["vx_mps"], lay["vy_mps"]), (0, 0), arrowprops=dict(arrowstyle="->", color=f"C{i}"))
        ax.scatter([lay["vx_mps"]], [lay["vy_mps"]], s=4000 * lay["power_fraction"], color=f"C{i}", alpha=0.5,
                   label=f"{lay['speed_mps']:.1f} m/s, {lay['direction_deg']:.0f} deg: {lay['power_fraction']:.1%}")
    ax.set_xlim(-top, top)
    ax.set_ylim(-top, top)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.8", lw=0.5)
    ax.axvline(0, color="0.8", lw=0.5)
    ax.set_xlabel("v_x [m/s] (along the DM grid's columns)")
    ax.set_ylabel("v_y [m/s] (along its rows)")
    ax.set_title(f"Frozen-flow layers in the POL: {est.frozen_share:.1%} of the power"
                 + (f", r0 = {est.r0_m * 100:.1f} cm" if est.r0_m else ""))
    if est.layers:
        ax.legend(fontsize="small", loc="upper left")
    figures.save(fig, stem)


def measure_sky(telemetry, out=None, frame_rate_hz: float | None = None, actuators=None, units: str | None = None,
                outer_scale_m: float = 20.0, overwrite: bool = False, labels: dict | None = None) -> SkyEstimate:
    """The sky of recorded POL telemetry, as ``pwfc sky``: frozen-flow layers, frozen share, r0
    (module docstring). ``telemetry`` and the reader's options as :func:`pipelines.pol_input.read_pol`;
    with ``out`` (a folder: new, empty, or with ``overwrite`` its own) also ``sky.json``,
    ``atmosphere.toml`` (where a layer is found) and the figure ``sky.png``/``.pdf``."""
    from .io import write_json
    from pwfc_files.folders import API, OutputFolder
    from .pol_input import read_pol

    if not (np.isfinite(outer_scale_m) and 0 < outer_scale_m <= 1e4):
        raise PipelineInputError(f"the outer scale must be in (0, 10000] m, not {outer_scale_m!r}.")
    pol = read_pol(telemetry, frame_rate_hz, actuators, units, min_frames=4 * 2048)
    folder = OutputFolder(out, "sky", overwrite=overwrite, labels=labels or API) if out is not None else None
    if folder is not None:
        folder.check()
    est = estimate_sky(pol, outer_scale_m)
    if folder is not None:
        from dataclasses import asdict
        from pathlib import Path

        from .io import atomic_path

        with folder.writing():
            write_json(folder.root / "sky.json", {**asdict(est), "telemetry": str(telemetry),
                                                  "frames": pol.n_frames, "frame_rate_hz": pol.frame_rate_hz,
                                                  "outer_scale_m": outer_scale_m})
            if est.layers:
                with atomic_path(folder.root / "atmosphere.toml") as tmp:
                    Path(tmp).write_text(atmosphere_toml(est, outer_scale_m, str(telemetry)))
            sky_figure(est, folder.root / "sky")
    return est
