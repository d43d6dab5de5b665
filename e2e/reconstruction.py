"""The RTC's reconstruction of one frame: the slopes S - S_ref to the three streams the loop needs,
``CM [S - S_ref]`` (the controller's, CL_filt), ``CM_full [S - S_ref]`` (CL_full) and the POL
reconstructor's (paper Sec. 3.2.1), all in volts.

Every one of these matrices is M2C-like times the modal reconstructor pinv(IM), truncated at
``rcond``: its rows lie in the row space of pinv(IM), a subspace of k <= n_modes dimensions of
the slope space. So the slopes are projected once onto an orthonormal basis Q (k, n_slopes) of
that subspace, q = Q [S - S_ref], and each stream is (CM Q^T) q: the same numbers (to float32
rounding) for k x 2224 + 3 x 349 x k multiply-adds per frame (k <= 350) instead of
3 x 349 x 2224, which matters at 1 kHz. A matrix outside the subspace (a user's own CM) is
applied directly instead.
"""
from __future__ import annotations

import numpy as np

SUBSPACE_TOLERANCE = 1e-4
"""Largest relative residual |CM - (CM Q^T) Q| / |CM| (Frobenius) for which a CM is applied
through the subspace; float32 rounding of the CMs themselves is 1e-7."""


def row_space_basis(reconstructor: np.ndarray, rtol: float = 1e-6) -> np.ndarray:
    """Orthonormal basis (k, n_slopes) of the row space of ``reconstructor`` (n_modes, n_slopes):
    its right singular vectors with singular values above ``rtol`` times the largest."""
    _, s, vt = np.linalg.svd(np.asarray(reconstructor, dtype=float), full_matrices=False)
    return vt[s > rtol * s[0]]


class StackedReconstruction:
    """Applies a list of matrices (each (m_i, n_slopes)) to one slope vector per frame, through
    the subspace ``basis`` when all of them lie in it (within :data:`SUBSPACE_TOLERANCE`)."""

    def __init__(self, basis: np.ndarray, matrices: list[np.ndarray]):
        self.basis = np.asarray(basis, dtype=float)
        ends = np.cumsum([m.shape[0] for m in matrices])
        self._slices = [slice(int(e - m.shape[0]), int(e)) for e, m in zip(ends, matrices)]
        stacked = np.vstack([np.asarray(m, dtype=float) for m in matrices])
        reduced = stacked @ self.basis.T
        residual = np.linalg.norm(stacked - reduced @ self.basis) / max(np.linalg.norm(stacked), 1e-300)
        self.through_subspace = bool(residual <= SUBSPACE_TOLERANCE)
        if self.through_subspace:
            self._project = np.ascontiguousarray(self.basis, dtype=np.float32)
            self._matrix = np.ascontiguousarray(reduced, dtype=np.float32)
        else:
            self._project = None
            self._matrix = np.ascontiguousarray(stacked, dtype=np.float32)

    @property
    def effective_matrix(self) -> np.ndarray:
        """The stacked matrix (sum m_i, n_slopes) that is applied, in float32."""
        if self._project is None:
            return self._matrix
        return self._matrix @ self._project

    def __call__(self, slopes: np.ndarray) -> list[np.ndarray]:
        """Each matrix times ``slopes`` (n_slopes,), float32, in the order given."""
        s = np.asarray(slopes, dtype=np.float32)
        out = self._matrix @ (self._project @ s if self._project is not None else s)
        return [out[part] for part in self._slices]
