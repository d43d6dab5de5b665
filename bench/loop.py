"""Closed-loop rate: our loop against the same loop built from HCIPy's own parts, in one run.

Both loops run the reference configuration (configs/keck_pywfs.toml: 80-px Keck pupil, KAON 303
seven layers, 349-actuator Xinetics DM, modulated PyWFS at 5 lambda/D, 40 px, 1 kHz, leaky
integrator on the same command matrix, photon and read noise), at each of ``--steps``
modulation points (default 32, the reference, then 12, HCIPy's default), in the same run:

- ours: `e2e.loop.ClosedLoop` (fast PyWFS, chained frozen-flow screens plus the evolving part);
- hcipy: `hcipy.make_keck_atmospheric_layers` (InfiniteAtmosphericLayer, t += 1 ms; frozen flow
  only, so it does less than ours), `hcipy.DeformableMirror` on the same influence functions as
  a sparse matrix (its own efficient path), and
  `hcipy.ModulatedPyramidWavefrontSensorOptics(fast_modulation_method=True)` (its default q = 3)
  with the same number of steps, with the same detector binning, noise, slopes, reconstruction
  and integrator.

Frames are timed one by one (time.perf_counter); medians are reported, since the machine is
shared. Prints one JSON object with, per number of steps: ours_fps, hcipy_fps, ratio (the whole
loop), pywfs_ratio (the PyWFS stage alone) and the per-stage times.

    python bench/loop.py [--frames 600] [--hcipy-frames 120] [--steps 32,12]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hcipy  # noqa: E402

from e2e.config import load_config  # noqa: E402
from e2e.rng import rng_for  # noqa: E402
from e2e.simulation import make_loop  # noqa: E402
from e2e.system import build_system  # noqa: E402
from e2e.telescope import KECK_DIAMETER_M  # noqa: E402
from e2e.threads import single_threaded_blas  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def time_ours(cfg, system, n_frames: int) -> dict:
    loop = make_loop(cfg, system)
    for _ in range(20):
        loop.step()
    times = []
    for _ in range(n_frames):
        t = time.perf_counter()
        loop.step()
        times.append(time.perf_counter() - t)
    return {"median_ms": 1e3 * float(np.median(times)), "p90_ms": 1e3 * float(np.percentile(times, 90)),
            "strehl_h": loop.last["strehl_h"]}


class HcipyLoop:
    """The reference loop from HCIPy's components, sharing our detector, slopes and CM."""

    def __init__(self, cfg, system):
        self.cfg, self.system = cfg, system
        grid = system.grid
        wl = cfg.wfs.wavelength_m
        self.layers = hcipy.make_keck_atmospheric_layers(grid, outer_scale=cfg.atmosphere.outer_scale_m)
        for layer in self.layers:  # KAON 303 at r0 = 0.2 m (hcipy's default), as ours
            layer.reset()
        wfs_ours = system.wfs
        out_px = wfs_ours.optics.n_out
        delta = float(grid.delta[0])
        output_grid = hcipy.make_pupil_grid(out_px, out_px * delta)
        pyramid = hcipy.PyramidWavefrontSensorOptics(grid, output_grid, separation=wfs_ours.optics.separation_m,
                                                     pupil_diameter=KECK_DIAMETER_M, wavelength_0=wl)
        self.pwfs = hcipy.ModulatedPyramidWavefrontSensorOptics(
            pyramid, cfg.wfs.modulation_lod * wl / KECK_DIAMETER_M, cfg.wfs.modulation_steps,
            fast_modulation_method=True)
        # the same influence functions, as an hcipy DeformableMirror (surface = OPD / 2), sparse
        # (HCIPy's own Xinetics functions are sparse; a dense basis would flatter us)
        import scipy.sparse

        self.dm = hcipy.DeformableMirror(hcipy.ModeBasis(scipy.sparse.csr_matrix(system.dm.influence.astype(float)),
                                                         grid))
        self.aperture = hcipy.Field(system.aperture, grid)
        self.wavelength = wl
        self.rng = rng_for(cfg.seed, "wfs_noise")
        self.command = np.zeros(system.dm.num_actuators)
        self.history = [self.command.copy() for _ in range(4)]
        self.t = 0.0

    def step(self) -> None:
        cfg, system = self.cfg, self.system
        self.t += 1.0 / cfg.wfs.frame_rate_hz
        wf = hcipy.Wavefront(self.aperture, self.wavelength)
        for layer in self.layers:
            layer.t = self.t
            wf = layer.forward(wf)
        d = cfg.loop.delay_frames
        n, f = int(np.floor(d)), d - np.floor(d)
        mean_v = (1 - f) * self.history[-n] + f * self.history[-n - 1]
        self.dm.actuators = mean_v * system.dm.volts_to_opd_m / 2
        wf = self.dm.forward(wf)
        power = sum(w.power for w in self.pwfs.forward(wf)) / cfg.wfs.modulation_steps
        b = system.wfs.binning
        m = power.shaped.shape[0] // b
        image = np.asarray(power.shaped).reshape(m, b, m, b).sum(axis=(1, 3))
        image *= system.wfs.photons_per_frame / max(image.sum(), 1e-30)  # the same photon budget as ours
        slopes = system.wfs.slopes_from_image(system.wfs.add_noise(image, self.rng))
        r = system.cm @ (slopes - system.s_ref).astype(np.float32)
        self.command = cfg.controller.leak * self.command - cfg.controller.gain * r
        self.history = self.history[1:] + [self.command.copy()]


def time_hcipy(cfg, system, n_frames: int) -> dict:
    loop = HcipyLoop(cfg, system)
    for _ in range(5):
        loop.step()
    stages = {"atmosphere": [], "pywfs": [], "total": []}
    for _ in range(n_frames):
        t0 = time.perf_counter()
        loop.step()
        stages["total"].append(time.perf_counter() - t0)
    # per-stage costs, measured separately on the same objects
    wf = hcipy.Wavefront(loop.aperture, loop.wavelength)
    for _ in range(max(n_frames // 4, 10)):
        t0 = time.perf_counter()
        w = wf
        for layer in loop.layers:
            layer.t += 1e-3
            w = layer.forward(w)
        t1 = time.perf_counter()
        loop.pwfs.forward(w)
        t2 = time.perf_counter()
        stages["atmosphere"].append(t1 - t0)
        stages["pywfs"].append(t2 - t1)
    return {f"{k}_median_ms": 1e3 * float(np.median(v)) for k, v in stages.items()}


def time_our_stages(cfg, system, n: int) -> dict:
    loop = make_loop(cfg, system)
    wfs = system.wfs
    opd = np.zeros((system.n, system.n), dtype=np.float32)
    out = {}
    slopes = np.zeros(wfs.num_slopes, dtype=np.float32)
    volts = np.ones(system.dm.num_actuators, dtype=np.float32)
    clock = iter(0.5 + 1e-3 * np.arange(10 * n + 1))  # the turbulence evolves frame by frame
    for name, fn in (("atmosphere", lambda: loop.atmosphere.opd_m(next(clock))),
                     ("pywfs", lambda: wfs.measure(opd, loop.noise_rng)),
                     ("pywfs_noise_free", lambda: wfs.measure(opd)),
                     ("reconstruction", lambda: loop.reconstruction(slopes)),
                     ("dm", lambda: loop._dm_opd_m(volts))):
        ts = []
        for _ in range(n):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        out[f"{name}_median_ms"] = 1e3 * float(np.median(ts))
    return out


def time_ours_all(cfg, system, args) -> dict:
    """Our loop and its stages, single-threaded BLAS (what the loop runs with)."""
    with single_threaded_blas():
        return {"frame": time_ours(cfg, system, args.frames), "stages": time_our_stages(cfg, system, 100)}


def time_hcipy_all(cfg, system, args) -> dict:
    """HCIPy's loop at its best of default and single-threaded BLAS."""
    default_threads = time_hcipy(cfg, system, args.hcipy_frames)
    with single_threaded_blas():
        one_thread = time_hcipy(cfg, system, max(args.hcipy_frames // 2, 20))
    best = min((default_threads, one_thread), key=lambda h: h["total_median_ms"])
    return {"default": default_threads, "one": one_thread, "best": best}


def summarise(cfg, system, ours_all: dict, hcipy_all: dict) -> dict:
    """The figures for one number of modulation steps."""
    ours, ours_stages, hcipy_best = ours_all["frame"], ours_all["stages"], hcipy_all["best"]
    return {
        "ours_fps": 1e3 / ours["median_ms"],
        "hcipy_fps": 1e3 / hcipy_best["total_median_ms"],
        "ratio": hcipy_best["total_median_ms"] / ours["median_ms"],
        "pywfs_ratio": hcipy_best["pywfs_median_ms"] / ours_stages["pywfs_median_ms"],
        "ours_frame_ms_median": ours["median_ms"],
        "ours_frame_ms_p90": ours["p90_ms"],
        "ours_strehl_h_last_frame": ours["strehl_h"],
        "ours_stages_ms": ours_stages,
        "hcipy_frame_ms_median_default_blas_threads": hcipy_all["default"]["total_median_ms"],
        "hcipy_frame_ms_median_one_blas_thread": hcipy_all["one"]["total_median_ms"],
        "hcipy_stages_ms": {k: v for k, v in hcipy_best.items() if k != "total_median_ms"},
        "our_fft_size": system.wfs.optics.n_fft,
        "rcond": cfg.calibration.effective_rcond,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--hcipy-frames", type=int, default=120)
    parser.add_argument("--steps", default="32,12", help="modulation steps to compare, comma-separated")
    parser.add_argument("--config", default=str(ROOT / "configs" / "keck_pywfs.toml"))
    args = parser.parse_args()
    os.environ.setdefault("PWFC_CACHE", str(ROOT / ".cache"))
    base = load_config(args.config)
    setups = {}
    for steps in (int(s) for s in args.steps.split(",")):
        # 12 points: the Zernike reconstructor's truncation that is best for them (calibration.rcond);
        # the KL basis needs none at either
        rcond = base.calibration.rcond if steps >= 32 or base.calibration.basis == "kl" else 0.1
        cfg = base.model_copy(update={"wfs": base.wfs.model_copy(update={"modulation_steps": steps}),
                                      "calibration": base.calibration.model_copy(update={"rcond": rcond})})
        setups[steps] = (cfg, build_system(cfg))
    # all of ours first, then all of HCIPy's: multi-threaded BLAS keeps its threads spinning for
    # a while after a call, which would slow whatever is timed next
    ours = {steps: time_ours_all(cfg, system, args) for steps, (cfg, system) in setups.items()}
    theirs = {steps: time_hcipy_all(cfg, system, args) for steps, (cfg, system) in setups.items()}
    result = {f"steps_{steps}": summarise(cfg, system, ours[steps], theirs[steps])
              for steps, (cfg, system) in setups.items()}
    result.update(frames_timed={"ours": args.frames, "hcipy": args.hcipy_frames},
                  pupil_pixels=base.telescope.pupil_pixels, cpu_count=os.cpu_count(),
                  load_average_1min=os.getloadavg()[0])
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
