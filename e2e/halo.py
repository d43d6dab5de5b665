"""The AO halo per separation from the true residual phase, without the science path: what each
controller leaves at theta lambda/D, to compare controllers on the loop alone.

A speckle at theta lambda/D comes from the residual phase's spatial frequency theta / D (at any
wavelength, to first order in the phase), so the halo at theta is the residual OPD's spatial power
spectrum summed over the ring ``[theta - 1/2, theta + 1/2)`` cycles per pupil diameter (2x
zero-padded pupil, piston removed; a normalisation common to every frame, so ratios are the
halo's). :func:`halo_study` runs the loop as ``pwfc simulate --predictor`` does (the integrator
while the predictor trains on its POL, then the swap) and keeps the residual of the last
``eval_s`` of each half (after ``loop.settle_s``): the halves see the same sky statistics, not the
same sky. ``bench/halo_study.py`` runs it on the reference system.
"""
from __future__ import annotations

import numpy as np

from .control.predictive import make_controller
from .simulation import make_loop, settle_frames
from .system import build_system

SEPARATIONS_LOD = np.arange(1, 10)
"""Separations (lambda/D) at which the halo is summed."""


def ring_halo(opds_m: np.ndarray, aperture: np.ndarray, n: int, separations_lod=SEPARATIONS_LOD) -> np.ndarray:
    """Mean power (m^2 x pixels^2, a normalisation common to all) of the residual OPDs ``opds_m``
    (frames, n*n) in the rings ``[theta - 1/2, theta + 1/2)`` cycles per pupil of each separation."""
    pad = 2 * n
    k = np.fft.fftfreq(pad, 1.0 / pad) / 2.0  # cycles per pupil diameter (n px)
    kr = np.hypot(*np.meshgrid(k, k, indexing="ij"))
    rings = [(kr >= s - 0.5) & (kr < s + 0.5) for s in separations_lod]
    w = np.asarray(aperture, dtype=float).reshape(n, n)
    opds = np.asarray(opds_m, dtype=float).reshape(-1, n, n)
    total = np.zeros(len(rings))
    for start in range(0, len(opds), 50):  # 50 frames at a time: bounded memory
        x = opds[start:start + 50] * w
        field = np.zeros((len(x), pad, pad))
        field[:, :n, :n] = x - (x.sum(axis=(1, 2)) / w.sum())[:, None, None] * w  # piston removed
        power = np.abs(np.fft.fft2(field)) ** 2
        total += [power[:, ring].sum() for ring in rings]
    return total / len(opds)


def halo_study(cfg, eval_s: float, every: int = 10, with_predictor: bool = True, system=None) -> dict:
    """The ring halo of ``[controller]`` and (``with_predictor``) of ``[predictor]`` after it has
    trained, each over the last ``eval_s`` seconds of its half, residuals kept every ``every``
    frames: ``{"integrator": (separations,), "predictor": ..., "frames": {...}}``."""
    system = system or build_system(cfg)
    rate = cfg.wfs.frame_rate_hz
    settle, keep = settle_frames(cfg), max(int(round(eval_s * rate)) // every, 1)
    loop = make_loop(cfg, system, pol_controller=cfg.predictor if with_predictor else None)
    halves = {"integrator": []}
    if with_predictor:
        trainee = make_controller(cfg.predictor, system.dm.actuator_ij, rate, skip_frames=settle)
        loop.listen(trainee)
        cm = system.calibration.command_matrix(cfg.predictor)
        while not loop.swap_when_trained(trainee, cm):  # the integrator's half: its last eval_s before the swap
            _step_keep(loop, halves["integrator"], every, keep, settle)
        halves["predictor"] = []
    for _ in range(settle):
        loop.step()
    current = halves["predictor"] if with_predictor else halves["integrator"]
    while len(current) < keep:
        _step_keep(loop, current, every, keep, 0)
    out = {name: ring_halo(np.array(v), system.aperture, system.n) for name, v in halves.items()}
    out["frames"] = {name: len(v) for name, v in halves.items()}
    return out


def _step_keep(loop, kept: list, every: int, keep: int, after: int) -> None:
    """One loop step; every ``every`` frames from frame ``after`` on, the residual OPD is kept, the
    latest ``keep`` of them."""
    loop.step()
    if loop.k % every == 0 and loop.k > after:
        kept.append(loop.residual_opd_m.copy())
        del kept[:-keep]
