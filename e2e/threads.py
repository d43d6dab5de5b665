"""Thread pools: the loop's matrix-vector products are small, and BLAS threads spinning beside
the FFTs slow them down 10-30x on a loaded 2-core machine, so the loop runs BLAS on one thread.
The whole simulation does (the calibration, ``simulate`` and ``observe``), for a second reason: a
multi-threaded BLAS sums in another order and LAPACK returns other eigenvector signs, so the
same config gave other numbers under another ``OPENBLAS_NUM_THREADS`` (measured: KL modes of the
tiny system with flipped signs, the Keck IM 3e-6 off). FFTW's own (OpenMP) threads are left to
``wfs.fft_workers``."""
from __future__ import annotations

from contextlib import contextmanager


@contextmanager
def single_threaded_blas():
    """Limit the BLAS pools to one thread for the duration of the block."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
