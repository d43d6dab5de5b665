"""The vortex coronagraph's focal-plane mask, as the pupil-plane convolution it performs.

NIRC2's charge-2 vortex is modelled by HCIPy's multi-scale ``VortexCoronagraph``, precomputed
once as one FFT convolution of the pupil field; the Lyot stop that follows it is in
``e2e.lyot`` (applied by :class:`e2e.science.pupil.SciencePupil`).
"""
from __future__ import annotations

import numpy as np
import hcipy
import scipy.fft as sfft


class VortexFilter:
    """HCIPy's ``VortexCoronagraph`` (without Lyot stop) as one FFT convolution.

    A focal-plane mask is a convolution in the pupil plane, and every level of HCIPy's
    multi-scale vortex (the q = 2 ``FourierFilter`` on a 2x zero-padded grid and the matrix
    Fourier transforms of the finer levels) depends only on the difference of pupil positions.
    Its whole action on an n x n pupil is therefore ``K * E`` for a kernel K on the (2n-1)^2
    differences, which fits without wrap-around in a 2n x 2n FFT. We read K off HCIPy by
    propagating four corner deltas, once; a snapshot then costs two 2n x 2n FFTs whatever q is,
    and equals HCIPy's result to rounding (tests/test_science_optics.py).

    Parameters
    ----------
    grid : hcipy.CartesianGrid
        Square pupil grid (n x n).
    charge : int
        Topological charge.
    q : int
        HCIPy's sampling of the finest level (pixels per lambda/D).
    """

    def __init__(self, grid: hcipy.CartesianGrid, charge: int = 2, q: int = 1024):
        self.n = grid.shape[0]
        self.reference = hcipy.VortexCoronagraph(grid, charge, q=q)
        kernel = np.zeros((2 * self.n, 2 * self.n), dtype=complex)
        last = self.n - 1
        for r0, c0 in ((0, 0), (0, last), (last, 0), (last, last)):
            delta = np.zeros(grid.size)
            delta[r0 * self.n + c0] = 1.0
            out = self.reference.forward(hcipy.Wavefront(hcipy.Field(delta, grid), 1.0))
            rows = (np.arange(self.n) - r0) % (2 * self.n)
            cols = (np.arange(self.n) - c0) % (2 * self.n)
            kernel[np.ix_(rows, cols)] = out.electric_field.shaped
        self.transfer = sfft.fft2(kernel)

    def forward(self, field: np.ndarray) -> np.ndarray:
        """Lyot-plane field of a pupil field.

        Parameters
        ----------
        field : ndarray, complex (n, n)
            Pupil-plane electric field (any unit, e.g. sqrt(photons s^-1 m^-2)).

        Returns
        -------
        ndarray, complex (n, n)
            The field just before the Lyot stop, in the same unit.
        """
        pad = np.zeros(self.transfer.shape, dtype=complex)
        pad[: self.n, : self.n] = field
        return sfft.ifft2(self.transfer * sfft.fft2(pad))[: self.n, : self.n]
