"""Benchmark of the predictor core on the Keck II layout; prints ONE JSON object.

References, each warmed up and repeated as ours: EOF (Eq. 4) by the explicit D D^T product
(``direct``) and by one GEMM per lag with the same block assembly (``gemm_per_lag``, the natural
naive implementation); RLMMSE (Eqs. 5-7) by a Python loop over the actuators (``naive``) and by
the literal equations batched with einsum (``batched_einsum``).

    python bench/predictors.py [--frames 60000] [--repeats 3] [--seed 1]

Data: two frozen-flow layers (periodic random phase screens with a -11/3 power spectrum,
translating by sub-pixel amounts per frame, bilinearly sampled at the actuators) plus 1 % white
noise, on the 349 actuators of the 21 x 21 Xinetics DM inside a circle. Timings use
``time.perf_counter``; each figure is the median over repeats (the machine is shared: the 1-min
load averages before and after are reported).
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

from e2e.actuators import controlled_actuators  # noqa: E402
from e2e.control import eof, regressors as reg  # noqa: E402

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # optional: only for the single-thread figures
    threadpool_limits = None
from e2e.control.rlmmse import RLMMSEPredictor  # noqa: E402

N_ACROSS = 21  # the Keck layout: 349 actuators (e2e.actuators)


def phase_screen(rng, size: int = 512) -> np.ndarray:
    """Periodic random screen with a Kolmogorov-like -11/3 spectrum (unit RMS)."""
    f = np.fft.fftfreq(size)
    f2 = f[:, None] ** 2 + f[None, :] ** 2
    f2[0, 0] = np.inf
    screen = np.fft.ifft2((f2 + (1 / 64) ** 2) ** (-11 / 12) * (rng.standard_normal((size, size))
                                                             + 1j * rng.standard_normal((size, size)))).real
    return screen / screen.std()


def frozen_flow(ij, n_frames, rng, layers=((0.37, 0.21, 1.0), (-0.15, 0.28, 0.6)), noise=0.01) -> np.ndarray:
    """POL-like series (n_frames, m): translating screens sampled bilinearly at the actuators."""
    out = np.zeros((n_frames, len(ij)))
    t = np.arange(n_frames)[:, None]
    for vx, vy, amp in layers:
        screen = phase_screen(rng)
        size = len(screen)
        x = ij[None, :, 0] * 1.0 + vx * t
        y = ij[None, :, 1] * 1.0 + vy * t
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        x0 = x0.astype(np.int64) % size
        y0 = y0.astype(np.int64) % size
        x1, y1 = (x0 + 1) % size, (y0 + 1) % size
        out += amp * ((1 - fx) * (1 - fy) * screen[x0, y0] + fx * (1 - fy) * screen[x1, y0]
                      + (1 - fx) * fy * screen[x0, y1] + fx * fy * screen[x1, y1])
    out += noise * out.std() * rng.standard_normal(out.shape)
    return 0.05 * out / out.std()  # ~50 mV RMS, as POL DM commands


TIMES: dict[str, list[float]] = {}  # every repeat, reported as *_all_s


def timed(fn, repeats: int, name: str | None = None):
    """(median seconds, last result) over ``repeats`` calls; all times kept under ``name``."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    if name:
        TIMES[name] = [round(t, 3) for t in times]
    return float(np.median(times)), result


def per_call_ms(fn, calls: int) -> tuple[float, float, float]:
    """(median, mean, 90th percentile) milliseconds per call."""
    times = np.empty(calls)
    for i in range(calls):
        start = time.perf_counter()
        fn(i)
        times[i] = time.perf_counter() - start
    return float(np.median(times) * 1e3), float(times.mean() * 1e3), float(np.percentile(times, 90) * 1e3)


class BatchedRLMMSE:
    """Reference: Eqs. 5-7 literally for all actuators at once, batched with einsum (what a careful
    user would write), same regressors."""

    def __init__(self, fast: RLMMSEPredictor):
        m, p = fast.n_actuators, fast.n_regressors
        self.lam = fast.forgetting
        self.inv = np.tile(np.eye(p) / fast.delta, (m, 1, 1))
        self.cross = np.zeros((m, p))
        self.filters = np.zeros((m, p))

    def update(self, h: np.ndarray, y: np.ndarray) -> None:
        k = np.einsum("mij,mj->mi", self.inv, h)
        self.inv = (self.inv - np.einsum("mi,mj->mij", k, k) / (self.lam + np.einsum("mi,mi->m", h, k))[:, None, None]
                    ) / self.lam  # Eq. 6
        self.cross = self.lam * self.cross + y[:, None] * h  # Eq. 7
        self.filters = np.einsum("mij,mj->mi", self.inv, self.cross)  # Eq. 5


class NaiveRLMMSE:
    """Reference: Eqs. 5-7 literally, one actuator at a time (Python loop), same regressors."""

    def __init__(self, fast: RLMMSEPredictor):
        m, p = fast.n_actuators, fast.n_regressors
        self.lam = fast.forgetting
        self.inv = [np.eye(p) / fast.delta for _ in range(m)]
        self.cross = [np.zeros(p) for _ in range(m)]
        self.filters = np.zeros((m, p))

    def update(self, h: np.ndarray, y: np.ndarray) -> None:
        for i in range(len(self.inv)):
            c, hi = self.inv[i], h[i]
            k = c @ hi
            c = (c - np.outer(k, k) / (self.lam + hi @ k)) / self.lam  # Eq. 6
            self.inv[i] = c
            self.cross[i] = self.lam * self.cross[i] + y[i] * hi  # Eq. 7
            self.filters[i] = c @ self.cross[i]  # Eq. 5


def gemm_per_lag_filter(w, order, lag, alpha):
    """The natural naive baseline of Eq. 4: one GEMM per lag for the lagged covariances, the same
    block assembly and Cholesky solve as the fast path (which replaces the GEMMs by a block DFT)."""
    original = eof.lagged_covariances
    eof.lagged_covariances = lambda series, n_lags, fft_length=None: eof._lagged_covariances_direct(series, n_lags)
    try:
        return eof.EOFPredictor(order, alpha, lag).fit(w).filters
    finally:
        eof.lagged_covariances = original


def bench_eof(w, repeats):
    alpha = 1e-3 * float((w ** 2).sum(1).mean())  # ridge ~ one frame of regressor power
    # Warm-up, untimed: BLAS threads, and the first touch of fresh guest memory in this VM (about
    # 1 s per 400 MB the very first time), as in a long-running simulation that retrains.
    eof.EOFPredictor(20, alpha, 1.0).fit(w)
    fast_s, fast = timed(lambda: eof.EOFPredictor(10, alpha, 1.0).fit(w), repeats, "eof_train")
    eof.direct_filter(w, 10, 1.0, alpha)  # warm-up: the first touch of its 1.7 GB D matrix
    direct_s, direct = timed(lambda: eof.direct_filter(w, 10, 1.0, alpha), repeats, "eof_train_direct")
    gemm_s, gemm = timed(lambda: gemm_per_lag_filter(w, 10, 1.0, alpha), repeats, "eof_train_gemm_per_lag")
    order20_s, _ = timed(lambda: eof.EOFPredictor(20, alpha, 1.0).fit(w), repeats, "eof_train_order20")
    single = {}
    if threadpool_limits is not None:  # the machine is shared: one BLAS thread is the stable figure
        with threadpool_limits(1):
            single["eof_train_s_1thread"], _ = timed(
                lambda: eof.EOFPredictor(10, alpha, 1.0).fit(w), repeats, "eof_train_1thread")
            single["eof_train_order20_s_1thread"], _ = timed(
                lambda: eof.EOFPredictor(20, alpha, 1.0).fit(w), max(1, repeats - 2), "eof_train_order20_1thread")
    history = w[-10:]
    apply_ms, _, apply_p90 = per_call_ms(lambda i: fast.predict(history), 2000)
    h = reg.history_vector(history)
    blas_ms, _, blas_p90 = per_call_ms(lambda i: fast.filters @ h, 2000)  # BLAS gemv, for comparison
    test = w[-5000:]
    target = reg.targets(test, 1.0)
    mse = np.nanmean((fast.predict_series(test) - target) ** 2) / np.nanmean((test - target) ** 2)
    return {
        "eof_train_s": fast_s,
        "eof_train_direct_s": direct_s,
        "eof_train_order20_s": order20_s,
        "eof_fast_vs_direct_max_rel_err": float(np.abs(fast.filters - direct).max() / np.abs(direct).max()),
        "eof_direct_over_fast": direct_s / fast_s,
        "eof_train_gemm_per_lag_s": gemm_s,
        "eof_gemm_per_lag_over_fast": gemm_s / fast_s,
        "eof_fast_vs_gemm_per_lag_max_rel_err": float(np.abs(fast.filters - gemm).max() / np.abs(gemm).max()),
        "predict_apply_ms": apply_ms,
        "predict_apply_ms_p90": apply_p90,
        "predict_apply_blas_gemv_ms": blas_ms,
        "predict_apply_blas_gemv_ms_p90": blas_p90,
        "eof_mse_over_persistence_in_sample": float(mse),
        "eof_alpha_V2": alpha,
        **single,
    }


def bench_rlmmse(w, ij, n_updates=500, n_naive=20):
    fast = RLMMSEPredictor(5, 3, 1.0, ij, forgetting=0.999, delta=1e-3)
    for frame in w[:200]:  # warm up (buffer full, some flushes done)
        fast.update(frame)
    frames = w[200:200 + n_updates]
    median_ms, mean_ms, p90_ms = per_call_ms(lambda i: fast.update(frames[i]), n_updates)
    predict_ms, _, _ = per_call_ms(lambda i: fast.predict(), 1000)
    # naive reference on the same regressors / targets, and agreement of the two recursions
    check = RLMMSEPredictor(5, 3, 1.0, ij, forgetting=0.999, delta=1e-3)
    naive = NaiveRLMMSE(check)
    for frame in w[:5 + n_naive]:
        check.update(frame)
    # training pairs of lag 1: h(t-1) from frames t-1..t-5 (newest first), target w(t)
    pairs = [(reg.local_histories(w[t - 5:t][::-1], check.neighbours), w[t]) for t in range(5, 5 + n_naive)]
    naive_ms, _, _ = per_call_ms(lambda i: naive.update(*pairs[i]), len(pairs))
    err = np.abs(naive.filters - check.filters).max() / np.abs(naive.filters).max()
    batched = BatchedRLMMSE(RLMMSEPredictor(5, 3, 1.0, ij, forgetting=0.999, delta=1e-3))
    batched.update(*pairs[0])  # warm-up
    batched_ms, _, _ = per_call_ms(lambda i: batched.update(*pairs[i % len(pairs)]), 200)
    replay = BatchedRLMMSE(RLMMSEPredictor(5, 3, 1.0, ij, forgetting=0.999, delta=1e-3))
    for pair in pairs:
        replay.update(*pair)
    err_batched = np.abs(replay.filters - check.filters).max() / np.abs(replay.filters).max()
    return {
        "rlmmse_update_ms": median_ms,
        "rlmmse_update_ms_mean": mean_ms,
        "rlmmse_update_ms_p90": p90_ms,
        "rlmmse_update_ms_naive": naive_ms,
        "rlmmse_naive_over_vectorised": naive_ms / median_ms,
        "rlmmse_update_ms_batched_einsum": batched_ms,
        "rlmmse_batched_einsum_over_vectorised": batched_ms / median_ms,
        "rlmmse_vs_batched_einsum_max_rel_err": float(err_batched),
        "rlmmse_vs_naive_max_rel_err": float(err),
        "rlmmse_predict_ms": predict_ms,
        "rlmmse_regressors_per_actuator": fast.n_regressors,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    load_start = os.getloadavg()[0]
    ij, radius = controlled_actuators(N_ACROSS), N_ACROSS / 2
    w = frozen_flow(ij, args.frames, rng)
    result = {
        "n_actuators": len(ij),
        "actuator_radius_pitches": radius,
        "n_frames": args.frames,
        "cpu_count": os.cpu_count(),
        **bench_eof(w, args.repeats),
        **bench_rlmmse(w, ij),
    }
    result["targets_met"] = {
        "eof_train_s<=1": result["eof_train_s"] <= 1.0,
        "eof_train_order20_s<=3": result["eof_train_order20_s"] <= 3.0,
        "eof_fast_vs_direct<=1e-6": result["eof_fast_vs_direct_max_rel_err"] <= 1e-6,
        "rlmmse_update_ms<=1": result["rlmmse_update_ms"] <= 1.0,
        "predict_apply_ms<1": result["predict_apply_ms"] < 1.0,
    }
    result.update({f"{name}_all_s": times for name, times in TIMES.items()})
    result["load_avg_1min_start_end"] = [load_start, os.getloadavg()[0]]
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
