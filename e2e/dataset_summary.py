"""``summary.json`` of an observed dataset (docs/FORMATS.md): the science camera's numbers the
pipelines need (pixel scale, FWHM, lambda/D, the star's photometry through the off-axis PSF),
each half's frames, rotation and RMS streams with their ratios, the frame schedule, the speckle
statistics, the predictor's fit and stability, the integrator's stability, the sky's
predictability bound and its frozen share measured back."""
from __future__ import annotations

import numpy as np

from pipelines.contrast import starphot

from . import __version__
from .config import Config
from .dataset_files import Half
from .frames import FrameMaker, SkyState
from .predictability import bound_summary
from .science import ScienceCamera
from .simulation import part_ratios, settled, stream_statistics
from .stability import integrator_stability
from .system import AOSystem
from .telescope import KECK_DIAMETER_M


def half_statistics(halves: dict[str, Half], settle_frames: int) -> dict[str, dict]:
    """Each half's RMS streams (medians, standard deviations) over its settled frames."""
    out = {}
    for name, half in halves.items():
        n = half.telemetry.filled
        out[name] = stream_statistics(half.telemetry.scalars, settled(np.ones(n, bool), settle_frames))
    return out


def dataset_summary(cfg: Config, system: AOSystem, camera: ScienceCamera, halves: dict[str, Half],
                    psf: np.ndarray, perfect: np.ndarray, frames: FrameMaker, state: SkyState, *,
                    settle_frames: int, training_frames_run: int, predictor_radius: float | None,
                    frozen_flow: dict, ao_jumps: dict[str, int], wall_seconds: float) -> dict:
    """The summary of a dataset whose halves are written: ``psf`` and ``perfect`` its off-axis
    and perfect PSFs (DN per frame), ``frames`` what made its frames, ``state`` the sky's state at
    its end (the predictor's state), ``ao_jumps`` each half's jumps of the AO clock (its dropped
    frames' included)."""
    stats = half_statistics(halves, settle_frames)
    sched = frames.schedule
    return {
        "band": cfg.science.band,
        "wavelength_m": camera.band.wavelength_m,
        "diameter_m": KECK_DIAMETER_M,
        "pxscale_arcsec": camera.pxscale_arcsec,
        "fwhm_px": camera.fwhm_px,
        "lambda_over_d_px": camera.lambda_over_d_px,
        "starphot": starphot(psf, camera.fwhm_px),
        "coronagraph": bool(camera.coronagraph),
        "n_frames": {k: h.n_frames for k, h in halves.items()},
        "rotation_deg": {k: float(np.ptp(h.angles)) if h.angles else 0.0 for k, h in halves.items()},
        "integrator": stats.get("integrator"),
        "predictor": stats.get("predictor"),
        "ratios": part_ratios(stats["integrator"], stats["predictor"]),
        "ao_frames_per_science_frame": sched.ao_frames,
        "snapshots_per_science_frame": sched.snapshots,
        "segments_per_science_frame": sched.n_segments,
        "burn_in_frames": sched.burn_in_frames,
        "ao_jumps": ao_jumps,
        "frame_statistics": "exposure" if frames.exposure else ("exact" if cfg.science.exact else "segments"),
        # e2e.science.exposure, measured on each half's probe (empty unless frame_statistics = exposure)
        "speckle_lifetime_3lod_s": {k: v["lifetime_3lod_s"] for k, v in frames.speckle.items()},
        "speckle": frames.speckle,
        "frame_period_s": sched.period_s,
        "exposure_span_s": sched.span_s,
        "training_ao_frames_outside_science": training_frames_run,
        "predictor_fit_seconds": getattr(state.predictor, "fit_seconds", []),
        "predictor_loop_spectral_radius": predictor_radius,
        # the integrator half, as in pwfc simulate's summary (e2e.stability.integrator_stability)
        **integrator_stability(system.calibration, cfg.controller, cfg.loop.delay_frames),
        "strehl_offaxis_psf": camera.strehl(psf, perfect),
        "turbulence_repeats_after_s": state.loop.atmosphere.repeats_after_s,
        "frozen_fraction": cfg.atmosphere.frozen_fraction,
        "protocol": cfg.observation.protocol,
        "seed": cfg.seed,
        "evolution": cfg.atmosphere.evolution,
        "perfect_predictor_bound": bound_summary(cfg, KECK_DIAMETER_M),
        **frozen_flow,  # e2e.frozen_share, on the training stretch's POL
        "wall_seconds": wall_seconds,
        "pwfc_version": __version__,
    }
