"""Config sections of the science path: ``[observation]``, ``[science]`` and ``[target]``.

Every default says where it comes from: "paper" (van Kooten et al. 2022), "SOURCES" (the
project's sourced numbers, ``docs/SOURCES.md``), or "choice" (a modelling choice of ours,
argued in ``docs/SCIENCE.md``).
"""
from __future__ import annotations

import datetime
from typing import Literal

from pydantic import Field, field_validator, model_validator

from .base import Section


MAX_FRAMES_PER_CONTROLLER = 10000
"""Ceiling on NIRC2 frames per controller: a night's ADI sequence holds some 100-300 frames, and
10000 frames of the largest subarray (1024 px, float32) are 40 GB (choice)."""

DATE_OBS_YEARS = (1996, 2100)
"""Years a DATE-OBS may take: Keck II's first light (1996) to 2100, within the sky clock's and
FITS's range (choice)."""

MAX_ITIME_S, MAX_COADDS = 3600.0, 10000
"""Ceilings on one coadd's integration (s) and the coadds per frame: NIRC2 integrates for seconds
to minutes; beyond an hour and 10000 coadds a frame's sky time overflows nothing but means nothing
(choice)."""


MAX_ABERRATION_NM = 10_000.0
"""Ceiling on the science path's static and quasi-static aberrations (nm RMS): 10 um is beyond
any optics an AO system serves (choice)."""

MAX_POINTING_MAS = 10_000.0
"""Ceiling on a pointing offset or jitter (mas): 10 arcsec, beyond NIRC2's narrow field (choice)."""


class ObservationConfig(Section):
    """``[observation]``: one ADI dataset, integrator half then predictor half."""

    frames_per_controller: int = Field(
        20, ge=1, le=MAX_FRAMES_PER_CONTROLLER, description="NIRC2 frames written per controller (choice: "
        "~10 min of ADI each)."
    )
    drop_frames: int = Field(
        1, ge=0, le=MAX_FRAMES_PER_CONTROLLER, description="Frames dropped after the controller swap, contaminated by the "
        "transient (choice: one 27 s frame covers the swap).",
    )
    protocol: Literal["sequential", "paired"] = Field(
        "sequential", description="sequential: as on sky, the integrator's frames, the swap, the "
        "predictor's frames (different turbulence, quasi-statics, rotation and noise); paired: the "
        "predictor is trained first, then both controllers run on the same stretch of sky (the "
        "same turbulence, quasi-statics and parallactic angles; the photon and read noise draws fall out "
        "of step once the halves' rates differ, so they are independent), an A/B "
        "comparison no telescope can make (choice of the user; docs/STATISTICS.md).")
    field_rotation: bool = Field(True, description="The sky rotates (pupil tracking on sky); false: an "
                                 "internal source (daytime tests), constant angles, so the pipelines use "
                                 "the paper's raw noise curves instead of ADI.")
    date_obs: str = Field("2021-07-28", min_length=8, description="DATE-OBS of the first frame (UT date; "
                          "choice: the night of the paper's July 27 data, HST).")
    start_utc_h: float = Field(8.0, ge=0, lt=24, description="UT hour of the first frame (choice).")

    def pointing_time_s(self, sky_time_s: float) -> float:
        """Clock time (s) at which the pointing is taken: ``sky_time_s``, or 0 for an internal
        source (``field_rotation = false``), which stays where it started."""
        return sky_time_s if self.field_rotation else 0.0

    @field_validator("date_obs")
    @classmethod
    def _iso_date(cls, value: str) -> str:
        try:
            date = datetime.datetime.strptime(value, "%Y-%m-%d")
        except ValueError:
            raise ValueError(f"{value!r} is not a UT date YYYY-MM-DD") from None
        if not DATE_OBS_YEARS[0] <= date.year <= DATE_OBS_YEARS[1]:
            raise ValueError(f"{value!r} is outside the years {DATE_OBS_YEARS[0]}-{DATE_OBS_YEARS[1]} "
                             "(Keck II's first light to a century on)")
        return value


#: NIRC2 timing (Keck, "NIRC2 Readout Efficiency", 2007, from A. Bouchez's 2005 measurements):
#: a full-frame read 0.181 s per read pair, 1.24 s per frame and 6.68e-6 s per pixel of overhead
NIRC2_FULL_READ_S, NIRC2_FRAME_OVERHEAD_S, NIRC2_PIXEL_OVERHEAD_S = 0.181, 1.24, 6.68e-6
#: at most this many AO segments per frame when segments_per_frame is not given (choice: each
#: jump draws new frozen-flow screens for every layer, so 25 segments cost 2.4x the AO time of one)
MAX_AUTO_SEGMENTS = 10


class ScienceConfig(Section):
    """``[science]``: NIRC2 optics, detector and frame synthesis (see ``docs/SCIENCE.md``)."""

    band: Literal["Lp", "K", "BrGamma"] = Field(
        "Lp", description="Filter: L' vortex (paper, on sky), K vortex (paper, daytime), "
        "Br gamma for Strehl images (paper, June 20)."
    )
    coronagraph: bool = Field(True, description="Charge-2 vortex in (paper); false: Strehl images.")
    vortex_charge: int = Field(2, ge=2, le=8, description="Vortex topological charge (paper: 2).")
    n_wavelengths: int = Field(
        1, ge=1, le=21, description="Wavelengths across the filter width (choice: 1, monochromatic)."
    )
    lyot_stop: Literal["auto", "lband_2018", "kband", "open"] = Field(
        "auto", description="auto: the 2018 L-band stop in L' (SOURCES.md), our circular K-band stop "
        "in K / Br gamma (e2e/lyot.py), none without the coronagraph."
    )
    pupil_pixels: int | None = Field(
        None, ge=32, le=1024, description="Science pupil grid across 10.95 m; None: the loop's "
        "grid (choice; raise it for full 1024 px frames in K, see docs/SCIENCE.md)."
    )
    ncpa_rms_nm: float = Field(
        50.0, ge=0, le=MAX_ABERRATION_NM, description="Static non-common-path aberrations, RMS over the pupil, tip/tilt "
        "removed (choice: order of magnitude of NIRC2's, not measured in the paper)."
    )
    ncpa_calibrated: bool = Field(
        True, description="The WFS reference slopes S_ref encode the NCPA's projection on the "
        "controlled modes, so the loop pre-compensates it (paper: S_ref encodes NIRC2's NCPA); "
        "the rest of the NCPA stays in the science path."
    )
    ncpa_power_law: float = Field(
        2.0, ge=0, le=6, description="NCPA PSD ~ f^-index (choice: 2, polished optics)."
    )
    quasistatic_rms_nm: float = Field(
        20.0, ge=0, le=MAX_ABERRATION_NM, description="Quasi-static aberrations, stationary RMS (choice)."
    )
    quasistatic_power_law: float = Field(
        2.0, ge=0, le=6, description="Quasi-static PSD ~ f^-index (choice)."
    )
    quasistatic_timescale_s: float = Field(
        600.0, gt=0, le=1e6, description="Correlation time of the quasi-static aberrations, an "
        "Ornstein-Uhlenbeck process (choice: minutes, as the issue asks)."
    )
    pointing_offset_x_mas: float = Field(
        0.0, ge=-MAX_POINTING_MAS, le=MAX_POINTING_MAS, description="Static offset of the star from the vortex centre along x (mas); "
        "QACITS keeps it near 0 (paper)."
    )
    pointing_offset_y_mas: float = Field(0.0, ge=-MAX_POINTING_MAS, le=MAX_POINTING_MAS, description="The same along y (mas).")
    jitter_mas: float = Field(
        0.0, ge=0, le=MAX_POINTING_MAS, description="Residual pointing jitter on the vortex, RMS per axis, drawn per "
        "snapshot (mas; choice: 0, perfect centring)."
    )
    subarray_px: int = Field(
        256, ge=16, le=1024, description="Detector sub-array side (px). The paper read the full "
        "1024; 256 (2.55 arcsec) covers the 3-7 lambda/D of the contrast curves at a fraction of "
        "the cost (choice)."
    )
    pxscale_mas: float = Field(
        9.971, gt=0, le=1000, description="NIRC2 narrow camera after 2015-04-13 (SOURCES.md, Service et al. 2016)."
    )
    itime_s: float = Field(0.3, gt=0, le=MAX_ITIME_S, description="Integration per coadd (s; paper).")
    coadds: int = Field(90, ge=1, le=MAX_COADDS, description="Coadds per frame (paper).")
    ao_seconds_per_frame: float = Field(
        0.5, gt=0, description="Simulated AO segment per frame (s); itime_s x coadds is the exact "
        "mode (choice: 0.5 s, see docs/SCIENCE.md)."
    )
    snapshot_every: int = Field(
        10, ge=1, le=100_000, description="AO frames between coronagraphic snapshots (choice: 10 ms at 1 kHz)."
    )
    segments_per_frame: int | None = Field(
        None, ge=1, le=1000, description="The frame's ao_seconds_per_frame of AO is simulated as this "
        "many equal segments spread evenly over its exposure, each after a jump of the AO clock to "
        "the segment's sky time (new turbulence) and burn_in_frames, so that a frame averages this "
        "many independent speckle realisations instead of one. None: one segment per snapshot, at "
        "most 10 (choice: 10 segments of a 27 s frame are 4-5 s apart, many speckle lifetimes, and "
        "each jump costs new screens; docs/AO.md, \"The NIRC2 frames\"). 1 with ao_seconds_per_frame = itime_s x "
        "coadds is the exact mode."
    )
    burn_in_frames: int = Field(
        10, ge=0, le=10_000, description="AO frames run after each jump, outside the snapshots and the "
        "telemetry, at least: the integrator re-converges ((1 - g)^k: 6e-3 after 10 frames at g = 0.4; "
        "choice: 10 ms at 1 kHz). With a predictor the burn-in is raised to its order + lag + 10 frames, "
        "so its history refills after the jump (summary.json: burn_in_frames)."
    )
    frame_statistics: Literal["exposure", "segments"] = Field(
        "exposure", description="exposure: each frame carries the AO-speckle fluctuation of its whole "
        "exposure, its star image rescaled about the mean over a pool of the controller's residuals by "
        "sqrt(V_exp / V_own), the realisations measured on a probe of each controller "
        "(e2e/science/exposure.py; docs/SCIENCE.md, \"Frames\"); segments: the mean of the simulated "
        "snapshots as they are (about segments_per_frame realisations). The exact mode is never rescaled."
    )
    speckle_probe_frames: int = Field(
        2000, ge=64, le=100_000, description="Contiguous AO frames of each controller with a snapshot "
        "every frame, on which the speckles' autocorrelation is measured (choice: 2 s at 1 kHz, some "
        "150 lifetimes at 3 lambda/D on the quickstart's system; six 1 s probes of the tiny system "
        "scattered by +-20 %, 2 s ones by +-9 %; "
        "frame_statistics = exposure only)."
    )
    pool_snapshots: int = Field(
        100, ge=1, le=10_000, description="Residuals of the half, evenly spread, averaged into each frame's "
        "expected star image (choice: its error, sigma / 10 per pixel, is static on the pupil and "
        "removed by ADI; frame_statistics = exposure only)."
    )
    fowler_samples: int = Field(
        2, ge=2, le=64, multiple_of=2, description="Detector reads per coadd, as many at its start as at "
        "its end (NIRC2 SAMPMODE 2, CDS: 2; SAMPMODE 3, MCDS: 2 x MULTISAM; choice: CDS, as for L' in a high "
        "background). Sets the read time of the sky clock."
    )
    readout_px: int = Field(
        1024, ge=16, le=1024, description="Side of the area NIRC2 reads (px), for the sky clock only "
        "(paper: the full 1024 x 1024, even though subarray_px are simulated)."
    )
    read_noise_e: float = Field(
        50.0, ge=0, le=10_000, description="Read noise per coadd (e-; SOURCES.md: ~45-50 e- CDS, second-hand)."
    )
    gain_e_per_dn: float = Field(4.0, gt=0, le=1000, description="e-/DN (SOURCES.md, before Nov 2023).")
    dark_e_per_s: float = Field(0.1, ge=0, le=1e6, description="Dark current (e-/s; SOURCES.md: < 0.1).")
    throughput: float = Field(
        0.3, gt=0, le=1, description="Atmosphere + telescope + AO + NIRC2 + QE, excluding the Lyot "
        "stop, which the optics apply (choice, second-hand order of magnitude)."
    )
    emissivity: float = Field(
        0.3, ge=0, le=1, description="Warm telescope + AO emissivity (SOURCES.md: ~30 %, second-hand)."
    )
    warm_optics_temperature_k: float = Field(
        275.0, gt=0, le=400, description="Temperature of the warm optics (K; choice: Maunakea night, 2 C)."
    )
    sky_mag_arcsec2: float | None = Field(
        None, ge=-5, le=50, description="Sky surface brightness (mag/arcsec^2; 50: no sky, as the tests set 40); None: the band's (L' 2.91, "
        "SOURCES.md; K and Br gamma 13.5, second-hand)."
    )
    vortex_q: int = Field(
        1024, ge=16, le=8192, description="HCIPy multi-scale vortex sampling q: precomputed once, so the "
        "accurate default costs nothing per snapshot (hcipy default)."
    )

    @model_validator(mode="after")
    def _segment_fits_the_frame(self) -> "ScienceConfig":
        total = self.itime_s * self.coadds
        if self.ao_seconds_per_frame > total * (1 + 1e-9):
            raise ValueError(
                f"ao_seconds_per_frame = {self.ao_seconds_per_frame} s exceeds a frame's integration "
                f"itime_s x coadds = {total:g} s (use {total:g} for the exact mode)"
            )
        return self

    def ao_frames(self, frame_rate_hz: float) -> int:
        """AO frames simulated per NIRC2 frame: ao_seconds_per_frame at ``frame_rate_hz``, at least 1."""
        return max(1, int(round(self.ao_seconds_per_frame * frame_rate_hz)))

    def segments(self, frame_rate_hz: float) -> int:
        """AO segments per frame: ``segments_per_frame``, or one per snapshot, at most
        :data:`MAX_AUTO_SEGMENTS`."""
        if self.segments_per_frame is not None:
            return self.segments_per_frame
        return int(min(max(self.ao_frames(frame_rate_hz) // self.snapshot_every, 1), MAX_AUTO_SEGMENTS))

    def check_segments(self, frame_rate_hz: float) -> None:
        """Each of several segments must hold at least one snapshot (raises ValueError)."""
        n_ao = self.ao_frames(frame_rate_hz)
        segments = self.segments(frame_rate_hz)
        if segments > 1 and n_ao // segments < self.snapshot_every:
            raise ValueError(
                f"segments_per_frame = {segments} leaves {n_ao // segments} AO frames "
                f"per segment, fewer than snapshot_every = {self.snapshot_every}: lower segments_per_frame or "
                "raise ao_seconds_per_frame")

    @property
    def frame_integration_s(self) -> float:
        """Total integration of one frame: itime_s x coadds (s)."""
        return self.itime_s * self.coadds

    @property
    def read_s(self) -> float:
        """NIRC2 read time per coadd (s): 0.5 x reads x 0.181 s x (readout_px / 1024)^2 (Keck's NIRC2
        readout-efficiency page, from A. Bouchez's 2005 timings; docs/SOURCES.md)."""
        return 0.5 * self.fowler_samples * NIRC2_FULL_READ_S * (self.readout_px / 1024) ** 2

    @property
    def exposure_span_s(self) -> float:
        """Sky time from the start of a frame's first coadd to the end of its last: coadds x
        (itime_s + read_s) (s)."""
        return self.coadds * (self.itime_s + self.read_s)

    @property
    def frame_period_s(self) -> float:
        """Sky time from one frame to the next: the exposure span plus the per-frame overhead of
        the FITS header and file, 1.24 s + 6.68e-6 s x readout_px^2 (same source)."""
        return self.exposure_span_s + NIRC2_FRAME_OVERHEAD_S + NIRC2_PIXEL_OVERHEAD_S * self.readout_px ** 2

    @property
    def exact(self) -> bool:
        """True when the simulated AO segment covers the whole integration of a frame."""
        return abs(self.ao_seconds_per_frame - self.frame_integration_s) <= 1e-9 * self.frame_integration_s


class CompanionConfig(Section):
    """A companion: give its separation in mas or in lambda/D (one of the two)."""

    separation_mas: float | None = Field(None, gt=0, description="Separation (mas).")
    separation_lod: float | None = Field(
        None, gt=0, description="Separation in lambda/D of the science band (D = 10.95 m)."
    )
    position_angle_deg: float = Field(
        0.0, description="Astronomical position angle, east of north (deg); VIP's theta = PA + 90."
    )
    contrast: float = Field(1e-4, gt=0, le=1, description="Flux ratio to the star in the band.")

    @model_validator(mode="after")
    def _one_separation(self) -> "CompanionConfig":
        if (self.separation_mas is None) == (self.separation_lod is None):
            raise ValueError("give exactly one of separation_mas and separation_lod")
        return self


class TargetConfig(Section):
    """``[target]``: the star, where it is in the sky, and its companions."""

    name: str = Field("SIM-STAR", min_length=1, max_length=68, description=(
        "TARGNAME (choice): printable ASCII, as a FITS header value takes (at most 68 characters)."))
    mag_h: float = Field(
        5.0, ge=-2, le=20, description="H magnitude, for the pyramid WFS (paper: 5, the Strehl "
        "> 65 % regime)."
    )
    mag_science: float = Field(
        5.0, ge=-2, le=30, description="Magnitude in the science band (choice: an early-type "
        "star, H - L' ~ 0)."
    )
    dec_deg: float = Field(
        10.0, ge=-90, le=90, description="Declination (deg; choice: transits at 80 deg elevation)."
    )
    hour_angle_start_h: float = Field(
        -0.3, ge=-12, le=12, description="Hour angle at the first frame (h; choice: the sequence "
        "straddles the transit, where the field rotates fastest)."
    )
    companions: list[CompanionConfig] = Field(
        default_factory=list, description="Companions to inject in the optics (none by default)."
    )

    @field_validator("name")
    @classmethod
    def _fits_text(cls, value: str) -> str:
        bad = sorted({c for c in value if not " " <= c <= "~"})
        if bad:
            raise ValueError(f"{value!r} holds {''.join(bad)!r}: a FITS header (TARGNAME) takes printable ASCII only")
        return value
