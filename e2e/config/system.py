"""Config sections of the AO system: telescope, atmosphere, vibrations, PyWFS, DM, calibration,
controller and loop. Defaults are the Keck II PyWFS values of ``docs/SOURCES.md``; each
field's description says where its default comes from. Units are in the names.
"""
from __future__ import annotations

from typing import Annotated, Literal, Union

import numpy as np

from pydantic import Field, field_validator, model_validator

from .base import Section

POL_BUFFER_FRAMES = 120_000  # Keck RTC: up to 120 000 frames (2 min at 1 kHz) of POL commands (paper)
KAON303_DIRECTIONS_DEG = [0.0, 137.5, 275.0, 52.5, 190.0, 327.5, 105.0]
"""Default wind directions of the seven KAON 303 layers (deg): our choice, as KAON 303 tabulates
none. The golden-angle sequence (137.5 deg apart) spreads them evenly, so that no direction is
preferred (Poyneer et al. 2009 find 1-3 frozen layers, in different directions)."""


class TelescopeConfig(Section):
    """Keck II pupil."""

    pupil_pixels: int = Field(80, ge=16, le=512, description=(
        "simulation pixels across the 10.95 m pupil; 80 = 2 per PyWFS pixel (40 across, paper), "
        "so the pyramid images are binned 2x2 onto the detector"))
    segment_piston_rms_nm: float = Field(0.0, ge=0, le=2000, description=(
        "RMS of random static segment pistons (nm OPD); 0 = phased primary"))


def _check_series(value, name: str, low: float, high: float = float("inf")):
    """A scalar in (low, high], or a list of [time_s, value] pairs with increasing times."""
    if isinstance(value, list):
        if len(value) == 0:
            raise ValueError(f"a {name} time series needs at least one [time_s, {name}] pair")
        last = -float("inf")
        for pair in value:
            if not isinstance(pair, list) or len(pair) != 2:
                raise ValueError(f"each element of a {name} time series must be a [time_s, {name}] pair")
            t, v = pair
            if t < last:
                raise ValueError(f"the times of a {name} time series must increase")
            if not low < v <= high:
                raise ValueError(f"every {name} of the series must be in ({low:g}, {high:g}]")
            last = t
    elif not low < value <= high:
        raise ValueError(f"must be in ({low:g}, {high:g}]")
    return value


PROFILE_LAYERS = {"kaon303": 7, "single": 1}
"""Layers of each turbulence profile (e2e.atmosphere: KAON 303's seven, or one)."""

R0_RANGE_M = (0.01, 1000.0)
"""Physical range of r0 at 500 nm (m): 0.01 m is 10 arcsec of seeing, worse than any night an AO
system closes on; 1000 m is no turbulence at all, as a test that wants none sets it (choice,
docs/SOURCES.md)."""


class LayerConfig(Section):
    """One turbulent layer of the ``"custom"`` profile (what ``pwfc sky`` measures in telemetry)."""

    cn2_fraction: float = Field(gt=0, le=1, description="share of the Cn2 (the profile's shares are normalised to 1)")
    speed_mps: float = Field(ge=0, le=100, description="wind speed (m/s)")
    direction_deg: float = Field(0.0, ge=-360, le=360, description=(
        "direction the layer moves to (deg, counter-clockwise from +x)"))
    altitude_m: float = Field(0.0, ge=0, le=30000, description=(
        "altitude (m); on axis, one guide star: it changes nothing the loop sees (telemetry does not measure it)"))


class AtmosphereConfig(Section):
    """Turbulence: KAON 303 seven layers (or one), frozen flow plus evolution, on sky or played on
    the DM (daytime tests); it never repeats."""

    mode: Literal["sky", "dm"] = Field("sky", description=(
        "'sky': full turbulence (all spatial frequencies, aliasing on the PyWFS); 'dm': turbulence "
        "fitted by the DM influence functions and played on the DM, as in the paper's daytime tests"))
    profile: Literal["kaon303", "single", "custom"] = Field("kaon303", description=(
        "'kaon303': the seven layers of KAON 303 (as in hcipy.make_keck_atmospheric_layers); "
        "'single': one ground layer at wind_speed_mps; 'custom': the [[atmosphere.layers]] given "
        "(e.g. by pwfc sky from telemetry)"))
    layers: list[LayerConfig] = Field(default_factory=list, description=(
        "the layers of the 'custom' profile, each {cn2_fraction, speed_mps, direction_deg, altitude_m}"))
    r0_m: float | list[list[float]] = Field(0.20, description=(
        "Fried parameter at 500 nm (m); 0.20 m is KAON 303's (hcipy default); or a seeing time "
        "series [[time_s, r0_m], ...] as a DIMM gives, linearly interpolated"))
    outer_scale_m: float = Field(20.0, gt=0, le=1e4, description="von Karman outer scale (m); 20 m: KAON 303 / hcipy")
    wind_speed_scale: float = Field(1.0, gt=0, le=10, description="multiplies every layer's wind speed")
    wind_speed_mps: float = Field(15.0, ge=0, le=100, description=(
        "wind speed of the 'single' profile (m/s); 15 m/s: the paper's May 24 daytime test"))
    wind_direction_deg: float | list[float] = Field(default_factory=lambda: list(KAON303_DIRECTIONS_DEG), description=(
        "direction the layers move to (deg, counter-clockwise from +x); one value for all layers or "
        "one per layer. Default: KAON 303 tabulates none, so its layers take the golden-angle sequence "
        "0, 137.5, 275, 52.5, 190, 327.5, 105 (our choice: no preferred direction); the single layer 0"))
    frozen_fraction: float = Field(0.0, ge=0, le=1, description=(
        "share of the controllable phase power (the DM's Fourier square) that moves as pure frozen flow "
        "with each layer's wind, never changing; the rest evolves as `evolution` says. Default 0: with "
        "the default 'translating' evolution every layer already moves with its wind, and its slow "
        "boiling leaves 0.26 of the power in the wind peaks as Poyneer, van Dam & Veran 2009 measure it "
        "(they find 20-40 % on Keck and Altair telemetry; docs/SCIENCE.md). 1 = pure frozen flow "
        "(turbulence played on a DM)"))
    evolution: Literal["translating", "slow", "wind_matched_ar1"] = Field("translating", description=(
        "how the share that is not pure frozen flow evolves, each Fourier mode an AR(1): 'translating' "
        "(default), each layer's share moving with its wind while it boils on the time scale of turbulent "
        "eddies, tau_k = boiling_time_s (|k| / k_cutoff)^(-2/3) (Srinath et al. 2015: every Fourier mode "
        "c_k(t + dt) = a_k exp(-2 pi i k.v dt) c_k(t) + noise), so every layer translates and only the "
        "boiling is unpredictable; 'slow' (the default of earlier versions), the same boiling in place, "
        "not moving; 'wind_matched_ar1' (older versions), in place and decorrelating over tau0 as fast "
        "as the wind would move it, a sky no predictor can predict beyond the frozen share"))
    boiling_time_s: float = Field(1.0, gt=0, le=1e4, description=(
        "decorrelation time of the 'translating' and 'slow' evolution at the DM's cutoff frequency (s), "
        "longer at larger scales (k^(-2/3)). Choice: frozen flow is accurate over 1-10 ms (Schoeck & "
        "Spillar 2000) and wind peaks persist over 10 s (Poyneer et al. 2009); 1 s lies between, "
        "configs/sky_sensitivity.toml sweeps 0.1-3 s"))
    remove_ptt: bool = Field(False, description=(
        "remove piston, tip and tilt from the turbulence (the paper's July 27 daytime test)"))

    @model_validator(mode="before")
    @classmethod
    def _default_directions(cls, data):
        if isinstance(data, dict) and "wind_direction_deg" not in data and data.get("profile") in ("single", "custom"):
            data = {**data, "wind_direction_deg": 0.0}
        return data

    @field_validator("r0_m")
    @classmethod
    def _r0(cls, v):
        return _check_series(v, "r0_m", R0_RANGE_M[0], R0_RANGE_M[1])

    @field_validator("wind_direction_deg")
    @classmethod
    def _dirs(cls, v):
        if isinstance(v, list) and not v:
            raise ValueError("give one direction, or one per layer")
        values = v if isinstance(v, list) else [] if v is None else [v]
        if not all(np.isfinite(values)):
            raise ValueError("every direction must be a finite number")
        return v

    @model_validator(mode="after")
    def _one_direction_per_layer(self):
        if self.profile == "custom" or self.layers:
            if self.profile != "custom":
                raise ValueError("atmosphere.layers is given but atmosphere.profile is not 'custom'")
            if not self.layers:
                raise ValueError("atmosphere.profile = 'custom' needs at least one [[atmosphere.layers]]")
            if self.wind_direction_deg != 0.0:
                raise ValueError("atmosphere.wind_direction_deg does not apply to the 'custom' profile: give each "
                                 "layer's direction_deg")
            return self
        dirs, layers = self.wind_direction_deg, PROFILE_LAYERS[self.profile]
        if isinstance(dirs, list) and len(dirs) not in (1, layers):
            raise ValueError(f"atmosphere.wind_direction_deg has {len(dirs)} values but the '{self.profile}' "
                             f"profile has {layers} layer{'s' if layers > 1 else ''}: give one value or one per layer")
        return self


class VibrationConfig(Section):
    """Tip/tilt vibration lines (e.g. the ~60 Hz peak of the paper's closed-loop PSDs); none by default.
    Each key is a number or a list of numbers, one per line; all lists have the same length."""

    frequency_hz: float | list[float] = Field(default_factory=list, description="line frequencies (Hz)")
    amplitude_mas: float | list[float] = Field(default_factory=list, description=(
        "peak amplitude of each line's pointing oscillation on sky (mas)"))
    axis_deg: float | list[float] = Field(default_factory=list, description=(
        "axis of each line (deg, counter-clockwise from +x); default 0"))

    def _columns(self) -> tuple[list, list, list]:
        as_list = lambda v: v if isinstance(v, list) else [v]
        return as_list(self.frequency_hz), as_list(self.amplitude_mas), as_list(self.axis_deg)

    def lines(self) -> list[tuple[float, float, float]]:
        """(frequency_hz, amplitude_mas, axis_deg) of every line."""
        f, a, ax = self._columns()
        if not ax:
            ax = [0.0] * len(f)
        return list(zip(f, a, ax))

    @model_validator(mode="after")
    def _lengths(self):
        f, a, ax = self._columns()
        if len(f) != len(a) or (ax and len(ax) != len(f)):
            raise ValueError("frequency_hz, amplitude_mas and axis_deg must have one value per line")
        if any(x <= 0 for x in f):
            raise ValueError("every vibration frequency_hz must be > 0")
        if any(x < 0 for x in a):
            raise ValueError("every vibration amplitude_mas must be >= 0")
        return self


class WFSConfig(Section):
    """Near-infrared modulated pyramid WFS of Keck II (Bond et al. 2020; paper)."""

    wavelength_m: float = Field(1.63e-6, gt=0.5e-6, lt=2.5e-6, description=(
        "sensing wavelength (m), monochromatic; 1.63 um = centre of the MKO H band"))
    pixels_across_pupil: int = Field(40, ge=4, le=256, description="PyWFS pixels across each pupil image (paper: 40)")
    modulation_lod: float = Field(5.0, ge=0, le=50, description="modulation radius (lambda/D at wavelength_m; paper: 5)")
    modulation_steps: int = Field(32, ge=1, le=256, description=(
        "points on the modulation circle, the first at 0 deg. 32 = ceil(2 pi x 5), 1 lambda/D apart, "
        "converge to the continuous modulation (tests/test_pywfs.py); SPECULA refuses fewer than 2 pi r, "
        "OOPAO uses 4 ceil(2 pi r / 4) = 32. hcipy's default 12 (2.6 lambda/D apart) senses tip/tilt "
        "2.3x too strongly: allowed for tests and benchmarks, pwfc validate warns"))
    frame_rate_hz: float = Field(1000.0, gt=0, le=20000, description="loop frame rate (Hz; paper: 1 kHz)")
    guide_star_mag_h: float = Field(5.0, ge=-2, le=20, description=(
        "guide star H magnitude (paper: Strehl > 65 % at H = 5; on sky H = 4.24, 6.1, 6.77)"))
    throughput: float = Field(0.2, gt=0, le=1, description=(
        "sky-to-detector throughput of the PyWFS arm incl. QE (second-hand estimate; not in the paper)"))
    read_noise_e: float = Field(0.5, ge=0, le=100, description=(
        "SAPHIRA read noise (e- RMS per pixel per frame; 'well below 1 e-', second-hand)"))
    photon_noise: bool = Field(True, description="draw photon (Poisson) noise")
    pupil_separation: float = Field(1.1, ge=1.0, le=2.0, description=(
        "distance between pupil-image centres in pupil diameters (pupils 0.1 D apart; our choice)"))
    focal_sampling: float = Field(3.0, ge=2.0, le=16, description=(
        "pixels per lambda/D in the pyramid focal plane (FFT size = focal_sampling x pupil_pixels); "
        "3 is what HCIPy itself needs for this geometry; detector images are then within 3 % of the "
        "peak of a converged (8.8) computation and interaction columns correlate above 0.995 with it "
        "(tests/test_pywfs.py)"))
    slopes_normalisation: Literal["global", "local"] = Field("global", description=(
        "'global': differences over the mean flux per valid pixel; 'local': over each pixel's sum"))
    fft_workers: int = Field(1, ge=1, le=64, description=(
        "threads of each PyWFS FFT (FFTW or scipy.fft); 1: on 2 cores, 2 threads made the 80-px loop slower "
        "(the transforms are short, ~30 us, and the threads wake up for each)"))


class DMConfig(Section):
    """Xinetics DM of Keck II: 21 x 21 actuators, 349 used (paper)."""

    actuators_across: int = Field(21, ge=3, le=101, description="actuators across (paper: 21)")
    pitch_m: float = Field(0.56, gt=0, le=5, description="actuator pitch projected on the primary (m; second-hand)")
    volts_to_opd_um: float = Field(0.6, gt=0, le=10, description="OPD per volt of command (um/V; paper)")
    stroke_um: float = Field(10.0, gt=0, le=100, description=(
        "largest OPD an actuator reaches, either sign (um). Keck offloads tip/tilt to its TTM; we fold "
        "tip/tilt into the DM, so the default stroke is set not to saturate on it"))


class CalibrationConfig(Section):
    """Push-pull interaction matrix on a modal basis: KL modes of the Keck pupil (default) or the
    Zernike modes on the circle that the Keck RTC calibrates (e2e/calibration.py)."""

    basis: Literal["kl", "zernike"] = Field("kl", description=(
        "'kl': Karhunen-Loeve modes of von Karman turbulence made by the DM on the real Keck pupil "
        "(segmented, obscured), orthonormal on it, piston removed, tip and tilt first, then by "
        "decreasing turbulence variance = increasing spatial frequency, built as OOPAO's "
        "compute_KL_basis; well conditioned (IM condition number 15). 'zernike': Zernike modes on the "
        "circular 10.95 m aperture fitted by the DM, the calibration of earlier versions (IM condition "
        "number 1.1e4, truncated by rcond)"))
    calibrated_modes: int = Field(350, ge=3, le=2000, description=(
        "modes calibrated, tip first (paper: up to 350 Zernikes). KL: at most the modes the DM makes on "
        "the pupil, actuators - 1 minus those below kl_threshold (301 on the reference system); more are "
        "clamped to what exists (logged, and summary.json reports calibrated_modes)"))
    poke_nm: float = Field(10.0, gt=0, le=1000, description="RMS OPD of each push and pull (nm)")
    rcond: float | None = Field(None, gt=0, lt=1, description=(
        "singular values below rcond x the largest are dropped when inverting the interaction matrix; "
        "unset: the basis's own, 1e-3 for 'kl' (its interaction matrix is well conditioned: nothing is "
        "truncated) and 0.05 for 'zernike' (ill-conditioned on the Keck pupil), each chosen by scans on "
        "the reference system (docs/AO.md, docs/SOURCES.md). "
        "Our choice, not Keck's"))
    kl_outer_scale_m: float = Field(20.0, gt=0, le=1e4, description=(
        "von Karman outer scale (m) of the turbulence whose covariance the KL modes diagonalise; 20 m: "
        "KAON 303 / hcipy, as atmosphere.outer_scale_m (the basis is calibrated once, not per night)"))
    kl_threshold: float = Field(1e-3, gt=0, lt=1, description=(
        "KL seed basis: DM shapes whose pupil energy (eigenvalue of the influence functions' cross "
        "products over the pupil) is below kl_threshold x the largest are modes the DM cannot make and "
        "are left out. 1e-3: OOPAO's default lim (compute_KL_basis); it keeps 301 of the 348 on the "
        "reference system (61 of the 349 actuators have less than 10 % of their influence in the pupil)"))
    cache: bool = Field(True, description="cache the calibration on disk, keyed by the config that made it")

    @property
    def effective_rcond(self) -> float:
        """``rcond``, or the basis's own default when unset."""
        if self.rcond is not None:
            return self.rcond
        return DEFAULT_RCOND[self.basis]


DEFAULT_RCOND = {"kl": 1e-3, "zernike": 0.05}
"""rcond of each basis when ``calibration.rcond`` is unset (docs/SOURCES.md): Zernike 0.05, the
optimum of a scan; KL 1e-3, no truncation (its IM's smallest singular value is 0.068 of the
largest on the reference system)."""


class _ControllerKeys(Section):
    """The keys every controller has: its gain and leak, its modes and their LO/HO gains, the lag
    of its POL."""

    kind: str = Field("integrator", description="controller")  # each kind's own Literal below
    gain: float = Field(0.4, ge=0, le=10, description="integrator gain g (paper: 0.4)")
    leak: float = Field(0.99, ge=0, le=1, description="integrator leak k (paper: 0.99)")
    num_modes: int = Field(300, ge=1, le=2000, description=(
        "controlled modes, the first of the calibration's basis (paper: 300 Zernikes in July); clamped to "
        "the modes calibrated"))
    lo_gain: float = Field(1.0, ge=0, le=5, description="modal gain below cutoff_lod (paper: 1)")
    ho_gain: float = Field(0.4, ge=0, le=5, description="modal gain above cutoff_lod (paper: 0.4)")
    cutoff_lod: float = Field(5.0, ge=0, le=50, description=(
        "LO/HO split in Fourier space (lambda/D; paper: 5 = the modulation radius)"))
    lag: float = Field(2.0, ge=1.0, le=20, description=(
        "POL lag and a predictor's horizon (frames, may be fractional, >= 1 since the POL needs a past "
        "command; paper: 2 beats 1 when the true delay is 1.7)"))
    pol_modal_gains: bool = Field(True, description=(
        "reconstruct the POL residual with the CM's LO/HO modal gains, as the paper does (\"the filtered "
        "POL DM commands\", Sec. 3.2.1): with HO gain 0 the HO modes are then neither controlled nor "
        "predicted, and the full ratios are 1.0 as in Table 1. false: the controlled modes at unit gain, "
        "an unbiased estimate of the turbulence, which lets a predictor control modes the integrator "
        "leaves alone"))


class IntegratorConfig(_ControllerKeys):
    """The leaky integrator (Eq. 1)."""

    kind: Literal["integrator"] = Field("integrator", description="controller")


class _PredictorKeys(_ControllerKeys):
    """The keys every predictor has: its control law, its history, its training."""

    law: Literal["mix", "integral", "open"] = Field("mix", description=(
        "'mix': Eq. 8 semi-open-loop mixing; 'integral': Eq. 11 closed loop with integral action; "
        "'open': pure prediction (m = 1)"))
    mixing: float = Field(0.5, ge=0, le=1, description="mixing m of Eq. 8 (paper: stable 0.1-0.75, best near 0.5)")
    order: int = Field(10, ge=1, le=100, description="temporal order n of the history vector (paper: 10)")
    spatial_order: int = Field(0, ge=0, le=21, description=(
        "s x s actuator neighbourhood as regressors (odd); 0 = all actuators, as EOF at Keck"))
    training_frames: int = Field(60_000, ge=10, le=POL_BUFFER_FRAMES, description=(
        "POL frames used to train the predictor (paper: 60 000 = 1 min for EOF, a few 1000 for RLMMSE)"))
    train_on: Literal["pol", "closed_loop"] = Field("pol", description=(
        "train on POL commands (paper) or on closed-loop residuals (its proposed cure for the 60 Hz peak)"))

    @field_validator("spatial_order")
    @classmethod
    def _odd(cls, v):
        if v != 0 and v % 2 == 0:
            raise ValueError("must be 0 (all actuators) or odd (1, 3, 5, ...)")
        return v


class EOFConfig(_PredictorKeys):
    """EOF, the batch least-squares predictor of Eq. 4."""

    kind: Literal["eof"] = Field("eof", description="controller")
    alpha: float = Field(1.0, ge=0, le=1e6, description=(
        "regulariser alpha of Eq. 4, relative to the data: alpha x the mean square of the training POL "
        "(one frame's mean regressor power, V^2) is added to the diagonal of D D^T, so alpha = 1 weighs "
        "like one frame against the training_frames frames whatever the seeing (paper: alpha = 1 on "
        "Keck's POL in volts, of the order of 1 V RMS, about the same)"))
    retrain_every_s: float = Field(0.0, ge=0, le=3600, description="retrain on the latest frames every so many s; 0 = never")


class RLMMSEConfig(_PredictorKeys):
    """RLMMSE, the recursive predictor of Eqs. 5-7."""

    kind: Literal["rlmmse"] = Field("rlmmse", description="controller")
    delta: float = Field(1.0, ge=0, le=1e6, description=(
        "initial ridge delta of the recursion, absolute (V^2; the inverse covariance starts at I / delta)"))
    forgetting: float = Field(1.0, gt=0, le=1, description="forgetting factor (1 = none)")


#: the config of each controller ``kind``
CONTROLLER_KINDS = {"integrator": IntegratorConfig, "eof": EOFConfig, "rlmmse": RLMMSEConfig}
ControllerConfig = Annotated[Union[IntegratorConfig, EOFConfig, RLMMSEConfig], Field(discriminator="kind")]
"""A ``[controller]`` or ``[predictor]`` section: one of :data:`CONTROLLER_KINDS`, each with its own keys."""
PredictorConfig = Annotated[Union[EOFConfig, RLMMSEConfig], Field(discriminator="kind")]
"""A ``[predictor]`` section: EOF or RLMMSE."""


def foreign_key_problem(section: str, data: dict, kinds: tuple[str, ...]) -> str | None:
    """The sentence for a controller section ``data`` (a dict, as read) with no kind, a kind not
    among ``kinds``, or a key its kind does not have; None when it is sound."""
    kind = data.get("kind", "integrator" if "integrator" in kinds else None)
    allowed = " or ".join(f'"{k}"' for k in kinds)
    if kind is None:
        return f"{section}.kind is missing: it must be {allowed}"
    if kind not in kinds:
        return f"{section}.kind = {kind!r} is invalid: it must be {allowed}"
    own = CONTROLLER_KINDS[kind].model_fields
    for key in data:
        owners = [k for k, model in CONTROLLER_KINDS.items() if key in model.model_fields]
        if key not in own and owners:
            hint = (f"; RLMMSE's initial ridge is {section}.delta (absolute)" if key == "alpha" and kind == "rlmmse"
                    else f"; EOF's ridge is {section}.alpha (relative)" if key == "delta" and kind == "eof" else "")
            return (f"{section}.{key} is a key of {' and '.join(owners)}, not of {section}.kind = \"{kind}\"{hint}")
    return None


class LoopConfig(Section):
    """Time loop."""

    delay_frames: float = Field(1.7, ge=1.0, le=10, description=(
        "total loop delay (frames; paper / Cetre et al. 2018: 1.7, including half the WFS integration, "
        "read-out, compute and DM). Modelled with sub-frame timing: the WFS image of frame k sees the "
        "DM commands of the history interpolated at k - delay_frames, i.e. a command reaches the DM "
        "delay_frames - 1 frames after the end of its WFS integration"))
    seconds: float = Field(1.0, gt=0, le=3600, description="simulated time of `pwfc simulate` (s)")
    settle_s: float = Field(0.05, ge=0, le=60, description=(
        "time after the loop closes (and after a controller swap) left out of the summary statistics (s)"))
    save_vectors: bool = Field(True, description="save the per-actuator CL_FILT, POL and DM streams")
    vector_decimation: int = Field(1, ge=1, le=10000, description="keep every n-th frame of the vector streams")
    divergence_frames: int = Field(200, ge=10, le=100000, description=(
        "the loop is declared unstable when the residual exceeds three times the open-loop turbulence for this many frames"))
