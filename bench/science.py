"""Benchmark of the science path: one coronagraphic snapshot, ours against the straightforward
HCIPy pipeline (``VortexCoronagraph`` with the same Lyot stop, ``FraunhoferPropagator`` onto the
same detector pixels) at its default q = 1024 and at q = 32 (enough for charge 2: the fair
reference), measured in the same run. Prints ONE JSON object.

    python bench/science.py [--repeats N]

Default sampling: the loop's 80-pixel Keck pupil, L', 256 x 256 sub-array, monochromatic.
Ours and HCIPy's are timed alternately (same load on a shared machine), median and minimum of
``--repeats`` calls each, with BLAS limited to ``--threads`` threads (threadpoolctl, if installed).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from e2e.config.science import CompanionConfig, ScienceConfig, TargetConfig  # noqa: E402
from e2e.science import HcipyReference, ScienceCamera  # noqa: E402
from e2e.telescope import keck_aperture, make_pupil_grid  # noqa: E402


def _once_ms(func) -> float:
    t0 = time.perf_counter()
    func()
    return (time.perf_counter() - t0) * 1e3


def best_ms(func, repeats: int) -> float:
    """Median wall time of ``func()`` in ms over ``repeats`` calls, after one warm-up."""
    func()
    return float(np.median([_once_ms(func) for _ in range(repeats)]))


def interleaved_ms(funcs, repeats: int) -> list[tuple[float, float]]:
    """(median, min) wall time in ms of each function, called in turn ``repeats`` times."""
    for f in funcs:
        f()
    times = np.array([[_once_ms(f) for f in funcs] for _ in range(repeats)])
    return [(float(np.median(t)), float(t.min())) for t in times.T]


def limit_blas(threads: int):
    """Context limiting BLAS threads (a no-op without threadpoolctl)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        import contextlib
        return contextlib.nullcontext()
    return threadpool_limits(limits=threads, user_api="blas")


def residual(grid, rng, rms_m=150e-9):
    """A random residual-like OPD (PSD ~ f^-2) on the pupil grid (m)."""
    n = grid.shape[0]
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n)))
    amp = np.where(f > 0, f, np.inf) ** -1.0
    s = np.real(np.fft.ifft2(amp * (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n)))))
    return (s / s.std() * rms_m).ravel()


def leakage(cam, grid):
    img = cam.to_dn_per_frame(cam.forward(np.zeros(grid.size)))
    return float(img.max() / cam.perfect_psf().max())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1)")
    args = parser.parse_args(argv)
    with limit_blas(args.threads):
        print(json.dumps(run(args)))


def run(args) -> dict:
    """All the measurements, as a dict."""

    rng = np.random.default_rng(0)
    grid = make_pupil_grid(80)
    aperture = keck_aperture(grid)
    target = TargetConfig()
    t0 = time.perf_counter()
    cam = ScienceCamera.from_config(ScienceConfig(), target, grid, aperture, np.random.default_rng(1))
    build_s = time.perf_counter() - t0
    ref = HcipyReference(cam)
    ref32 = HcipyReference(cam, q=32)  # charge 2: q = 32 agrees with q = 1024 to 1e-4 (HCIPy's docstring; tested)
    opd = residual(grid, rng)

    (ours_ms, ours_min), (hcipy_ms, hcipy_min), (hcipy32_ms, hcipy32_min) = interleaved_ms(
        [lambda: cam.forward(opd), lambda: ref.forward(opd), lambda: ref32.forward(opd)], args.repeats)
    a, b, c = cam.forward(opd), ref.forward(opd), ref32.forward(opd)

    with_companion = ScienceCamera.from_config(
        ScienceConfig(), TargetConfig(companions=[CompanionConfig(separation_lod=4.0, contrast=1e-3)]),
        grid, aperture, np.random.default_rng(1))
    full = ScienceCamera.from_config(ScienceConfig(subarray_px=1024, pupil_pixels=160), target, grid,
                                     aperture, np.random.default_rng(1))
    poly = ScienceCamera.from_config(ScienceConfig(n_wavelengths=5), target, grid, aperture,
                                     np.random.default_rng(1))
    k_band = ScienceCamera.from_config(ScienceConfig(band="K"), target, grid, aperture, np.random.default_rng(1))
    clean = dict(ncpa_rms_nm=0.0, quasistatic_rms_nm=0.0)
    leak_l = ScienceCamera.from_config(ScienceConfig(**clean), target, grid, aperture, np.random.default_rng(1))
    leak_k = ScienceCamera.from_config(ScienceConfig(band="K", **clean), target, grid, aperture,
                                       np.random.default_rng(1))

    out = {
        "snapshot_ms": round(ours_ms, 3),
        "hcipy_snapshot_ms": round(hcipy_ms, 3),
        "speedup": round(hcipy_ms / ours_ms, 2),
        "hcipy_q32_snapshot_ms": round(hcipy32_ms, 3),
        "speedup_over_hcipy_q32": round(hcipy32_ms / ours_ms, 2),
        "hcipy_q32_vs_q1024_max_abs_diff_over_max": float(np.abs(c - b).max() / b.max()),
        "snapshot_ms_min": round(ours_min, 3),
        "hcipy_snapshot_ms_min": round(hcipy_min, 3),
        "max_abs_diff_over_max": float(np.abs(a - b).max() / b.max()),
        "snapshot_ms_with_1_companion": round(best_ms(lambda: with_companion.forward(opd, 10.0), args.repeats), 3),
        "snapshot_ms_K": round(best_ms(lambda: k_band.forward(opd), args.repeats), 3),
        "snapshot_ms_5_wavelengths": round(best_ms(lambda: poly.forward(opd), max(5, args.repeats // 3)), 3),
        "snapshot_ms_1024px_pupil160": round(best_ms(lambda: full.forward(opd), max(3, args.repeats // 10)), 3),
        "camera_build_s": round(build_s, 3),
        "transmission_curve_s": round(best_ms(cam.transmission_curve, 1) / 1e3, 3),
        "peak_leakage_keck_Lp_lband_2018": leakage(leak_l, grid),
        "peak_leakage_keck_K_kband": leakage(leak_k, grid),
        "setup": {"pupil_pixels": 80, "band": "Lp", "subarray_px": 256, "n_wavelengths": 1,
                  "vortex_q": 1024, "residual_rms_nm": 150, "repeats": args.repeats,
                  "blas_threads": args.threads},
        "machine": {"python": platform.python_version(), "cpu_count": os.cpu_count(),
                    "load_average_1min": os.getloadavg()[0], "numpy": np.__version__},
    }
    return out


if __name__ == "__main__":
    main()
