"""`pwfc simulate`: one closed-loop run of a config, its telemetry and its summary."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import __version__
from .atmosphere import Atmosphere
from .config import Config, ControllerConfig, require_observable
from .control import LeakyIntegrator
from .control.predictive import make_controller
from .frozen_share import PolRecorder, measured_frozen_share
from .loop import ClosedLoop
from .predictability import bound_summary
from .rng import rng_for
from .stability import integrator_stability, predictor_loop_radius
from .system import AOSystem, build_system
from .telemetry import Telemetry
from .telescope import KECK_DIAMETER_M
from .threads import single_threaded_blas
from .vibration import Vibrations

log = logging.getLogger(__name__)


def make_loop(cfg: Config, system: AOSystem | None = None, controller=None,
              pol_controller: ControllerConfig | None = None) -> ClosedLoop:
    """A ready closed loop for ``cfg``: system (built if not given), atmosphere (it never repeats,
    so a loop runs as long as wanted), vibrations, noise, and the leaky integrator unless another
    controller is given. The POL is
    reconstructed for ``pol_controller`` (default ``[controller]``): its lag, its number of modes
    and, if its ``pol_modal_gains``, its modal gains. CL_ref, the residual through one CM for
    the whole run, uses ``[controller]``'s modes at unit modal gains."""
    system = system or build_system(cfg)
    pol_controller = pol_controller or cfg.controller
    pol_cm = system.calibration.command_matrix(pol_controller, modal_gains=pol_controller.pol_modal_gains)
    atmosphere = Atmosphere(cfg.atmosphere, system.n, KECK_DIAMETER_M, rng_for(cfg.seed, "atmosphere"),
                            control_limit_per_m=0.5 / cfg.dm.pitch_m)
    vibrations = Vibrations(cfg.vibration, np.asarray(system.grid.x), np.asarray(system.grid.y),
                            rng_for(cfg.seed, "vibration"))
    controller = controller or LeakyIntegrator(cfg.controller.gain, cfg.controller.leak)
    noisy = cfg.wfs.photon_noise or cfg.wfs.read_noise_e > 0
    reference_cm = system.calibration.command_matrix(cfg.controller, modal_gains=False)
    return ClosedLoop(system, atmosphere, vibrations, controller,
                      rng_for(cfg.seed, "wfs_noise") if noisy else None, pol_controller.lag, pol_cm, reference_cm)


def settle_frames(cfg: Config) -> int:
    """Frames of the loop's closing transient (``loop.settle_s``): left out of the statistics and
    of a predictor's training."""
    return int(round(cfg.loop.settle_s * cfg.wfs.frame_rate_hz))


def telemetry_header(cfg: Config, system: AOSystem, controller_name: str, pol_lag_frames: float) -> dict:
    """The primary header of ``telemetry.fits`` (docs/FORMATS.md)."""
    return {
        "FRAMERAT": (cfg.wfs.frame_rate_hz, "AO frame rate (Hz)"),
        "V2OPD": (cfg.dm.volts_to_opd_um, "um of OPD per volt"),
        "NACT": (system.dm.num_actuators, "controlled actuators"),
        "NMODES": (min(cfg.controller.num_modes, system.calibration.num_modes), "controlled modes"),
        "CALBASIS": (system.calibration.basis, "modal basis of the calibration"),
        "DELAY": (cfg.loop.delay_frames, "true loop delay (frames)"),
        "POLLAG": (float(pol_lag_frames), "lag of V(t - lag) in the POL (frames)"),
        "ACTACROS": (cfg.dm.actuators_across, "actuators across the DM grid (HDU ACTUATORS)"),
        "PITCHM": (cfg.dm.pitch_m, "actuator pitch on the primary (m)"),
        "FROZFRAC": (cfg.atmosphere.frozen_fraction, "share of controllable power in frozen flow"),
        "TURBREP": ("never", "turbulence_repeats_after_s: it never repeats"),
        "CTRLNAME": (controller_name, "controller of the run"),
        "SEED": (cfg.seed, "random seed"),
        "PWFCVER": (__version__, "pwfc version"),
    }


def stream_statistics(scalars: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, float]:
    """Medians and standard deviations of the RMS streams over the frames of ``mask``."""
    out = {"n_frames": int(mask.sum())}
    for name in ("cl_filt_nm", "cl_full_nm", "cl_ref_nm", "residual_nm", "strehl_h", "dm_rms_v"):
        values = scalars[name][mask]
        out[f"{name}_median"] = float(np.median(values)) if values.size else None
        out[f"{name}_std"] = float(np.std(values)) if values.size else None
    return out


def settled(mask: np.ndarray, settle_frames: int) -> np.ndarray:
    """``mask`` without the first ``settle_frames`` frames of each of its runs of True."""
    out = mask.copy()
    starts = np.flatnonzero(mask & ~np.concatenate([[False], mask[:-1]]))
    for start in starts:
        out[start:start + settle_frames] = False
    return out


def part_ratios(integrator: dict, predictor: dict) -> dict[str, float | None]:
    """Integrator over predictor: medians and standard deviations of CL_filt and CL_full (the
    columns of the paper's Table 1), of CL_ref (one CM for both) and of the true residual."""
    out = {}
    for name, key in (("filt", "cl_filt_nm"), ("full", "cl_full_nm"), ("ref", "cl_ref_nm"),
                      ("residual", "residual_nm")):
        for stat in ("median", "std"):
            a, b = integrator.get(f"{key}_{stat}"), predictor.get(f"{key}_{stat}")
            out[f"{name}_{stat}_ratio"] = (a / b) if a is not None and b else None
    return out


@dataclass
class SimulationResult:
    telemetry: Telemetry
    summary: dict
    system: AOSystem | None = None  # the system it ran (its matrices, for an AOT file)
    pol_lag_frames: float | None = None  # the lag of V(t - lag) in the POL (e2e.control.pol)


def simulate(cfg: Config, seconds: float | None = None, progress: Callable[[int], None] | None = None,
             with_predictor: bool = False, keep_slopes: bool = False) -> SimulationResult:
    """Run ``[controller]`` for ``seconds`` (default ``cfg.loop.seconds``) and summarise it. A
    predictor (kind "eof" or "rlmmse") first runs its integrator on the training frames, then
    switches. With ``with_predictor``, ``[controller]`` (the integrator) runs while ``[predictor]``
    trains on its POL telemetry, then ``[predictor]`` takes over with its own CM, the paper's
    protocol on sky. The summary then reports both parts and their ratios. ``keep_slopes`` also
    keeps the WFS slopes of each saved frame (``telemetry.vectors["SLOPES"]``, for an AOT file)."""
    with single_threaded_blas():  # the numbers whatever the machine's thread settings (e2e.threads)
        return _simulate(cfg, seconds, progress, with_predictor, keep_slopes)


def _simulate(cfg: Config, seconds: float | None, progress, with_predictor: bool, keep_slopes: bool) -> SimulationResult:
    seconds = cfg.loop.seconds if seconds is None else seconds
    n_frames = max(int(round(seconds * cfg.wfs.frame_rate_hz)), 1)
    if with_predictor:
        require_observable(cfg, "--predictor")
    t0 = time.perf_counter()
    system = build_system(cfg)
    ij, rate = system.dm.actuator_ij, cfg.wfs.frame_rate_hz
    settle = settle_frames(cfg)
    controller = make_controller(cfg.controller, ij, rate, n_frames, skip_frames=settle)
    predicting = cfg.predictor if with_predictor else (cfg.controller if cfg.controller.kind != "integrator" else None)
    controller_name = predicting.kind if predicting else "integrator"
    loop = make_loop(cfg, system, controller, pol_controller=predicting)
    swap = None
    if with_predictor:
        trainee = make_controller(cfg.predictor, ij, rate, n_frames, skip_frames=settle)
        loop.listen(trainee)
        swap = (trainee, system.calibration.command_matrix(cfg.predictor))
    telemetry = Telemetry(n_frames, system.dm.num_actuators, cfg.loop.save_vectors, cfg.loop.vector_decimation,
                          telemetry_header(cfg, system, controller_name, loop.pol_lag_frames),
                          actuator_ij=system.dm.actuator_ij, slopes_width=len(system.s_ref) if keep_slopes else 0)
    predictor_object = swap[0] if swap else controller

    recorder = PolRecorder(system.dm.num_actuators)  # the frozen share, measured back (e2e.frozen_share)
    loop.listen(recorder)
    t1 = time.perf_counter()
    loop.run(n_frames, telemetry, on_frame=(lambda lp: lp.swap_when_trained(*swap)) if swap else None,
             progress=progress)
    t2 = time.perf_counter()
    on = telemetry.scalars["predictor_on"].astype(bool)
    summary = {
        **stream_statistics(telemetry.scalars, settled(np.ones(n_frames, bool), settle)),
        "n_frames": n_frames,
        "seconds": seconds,
        "frames_per_second": n_frames / (t2 - t1),
        "setup_seconds": t1 - t0,
        "controller": controller_name,
        "settle_frames": settle,
        "seed": cfg.seed,
        "guide_star_mag_h": cfg.wfs.guide_star_mag_h,
        "turbulence_repeats_after_s": loop.atmosphere.repeats_after_s,  # null: never
        "frozen_fraction": cfg.atmosphere.frozen_fraction,
        "evolution": cfg.atmosphere.evolution,
        "perfect_predictor_bound": bound_summary(cfg, KECK_DIAMETER_M),
        # [controller]'s integrator on its controlled modes: the loop gain each runs at, the slowest
        # one's decay and the gain margin (e2e.stability.integrator_stability)
        **integrator_stability(system.calibration, cfg.controller, cfg.loop.delay_frames),
        "pwfc_version": __version__,
    }
    summary.update(measured_frozen_share(recorder, n_frames - settle, system, cfg))
    if summary["gain_margin"] is not None and summary["gain_margin"] < 1.0:
        log.warning("the integrator (gain %g) is unstable on its controlled modes: gain margin %.2f, spectral "
                    "radius %.3f", cfg.controller.gain, summary["gain_margin"], summary["controlled_loop_spectral_radius"])
    if predicting is not None:
        integ = stream_statistics(telemetry.scalars, settled(~on, settle))
        pred = stream_statistics(telemetry.scalars, settled(on, settle))
        summary.update(integrator=integ, predictor=pred, ratios=part_ratios(integ, pred),
                       switch_frame=int(np.argmax(on)) if on.any() else None,
                       predictor_fit_seconds=getattr(predictor_object, "fit_seconds", []),
                       predictor_loop_spectral_radius=predictor_loop_radius(
                           predictor_object, loop, swap[1] if swap else system.cm) if on.any() else None)
        if not on.any():
            log.warning("the predictor was not trained within the run (%d frames, %d training frames): "
                        "only the integrator ran", n_frames, predicting.training_frames)
    return SimulationResult(telemetry, summary, system, loop.pol_lag_frames)
