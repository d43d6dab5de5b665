"""Forward FFTs over fixed buffers: FFTW (pyfftw, planned once) when installed, scipy.fft
otherwise. The PyWFS repeats the same transforms every frame: FFTW is 2.5-3x faster than pocketfft
on these sizes here. Plans use FFTW_ESTIMATE, not FFTW_MEASURE: measured plans differ from run to
run, and so would the rounding, which a closed loop amplifies until two runs of the same config
differ; estimated out-of-place plans are within 15 % of measured ones on the PyWFS's 240-point
row passes (in place they are 1.7x slower), so the PyWFS keeps separate input and output
buffers."""
from __future__ import annotations

import numpy as np
import scipy.fft

try:  # pragma: no cover - depends on the environment
    import pyfftw

    HAVE_FFTW = True
except ImportError:  # pragma: no cover
    HAVE_FFTW = False


def empty(shape, dtype=np.complex64) -> np.ndarray:
    """A buffer aligned for SIMD (FFTW's preference)."""
    if HAVE_FFTW:
        return pyfftw.empty_aligned(shape, dtype=dtype)
    return np.empty(shape, dtype=dtype)


class FFT:
    """Forward FFT of ``source`` along ``axes`` into ``target`` (may be the same array);
    ``self()`` runs it and returns ``target``."""

    def __init__(self, source: np.ndarray, target: np.ndarray, axes: tuple[int, ...], threads: int = 1,
                 use_fftw: bool | None = None):
        self.source, self.target = source, target
        self.axes = tuple(axes)
        self.threads = int(threads)
        self.fftw = HAVE_FFTW if use_fftw is None else (use_fftw and HAVE_FFTW)
        if self.fftw:
            self._plan = pyfftw.FFTW(source, target, axes=self.axes, direction="FFTW_FORWARD",
                                     flags=("FFTW_ESTIMATE",), threads=self.threads)

    def __call__(self) -> np.ndarray:
        if self.fftw:
            self._plan.execute()  # on the planned buffers, without pyfftw's per-call checks
        else:
            self.target[...] = scipy.fft.fftn(self.source, axes=self.axes, workers=self.threads)
        return self.target
