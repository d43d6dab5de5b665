"""The Keck II Xinetics DM: 21 x 21 actuators, 349 controlled, commands in volts.

Influence functions are HCIPy's Xinetics shape (``hcipy.make_xinetics_influence_functions``),
normalised to a peak of 1. The OPD of a command vector V (volts) is
``IF @ V * volts_to_opd_um`` (the paper's 0.6 um/V is command to OPD; HCIPy's DeformableMirror
would double a surface, which we do not use). The 349 controlled actuators are the grid points
within 10.5 pitches of the centre (the Keck layout: exactly 349 of the 21 x 21); commands are
clipped at +-stroke.
"""
from __future__ import annotations

import numpy as np
import hcipy

from ._kernels import ell_matvec
from .actuators import controlled_actuators
from .config.system import DMConfig


class SparseInfluence:
    """The influence functions on some pixels, each pixel with the few actuators that reach it:
    HCIPy's Xinetics functions have a finite support (about 9 pitches across), so a pixel sees
    at most ~80 of the 349 actuators. The OPD of a command then costs 5x fewer multiply-adds
    than the dense (n_pix, m) product, with the same numbers to float32 rounding."""

    def __init__(self, influence: np.ndarray):
        nonzero = influence != 0
        width = max(int(nonzero.sum(axis=1).max()), 1)
        self.index = np.zeros((influence.shape[0], width), dtype=np.int32)
        self.value = np.zeros((influence.shape[0], width), dtype=np.float32)
        for i, row in enumerate(nonzero):
            actuators = np.flatnonzero(row)
            self.index[i, :actuators.size] = actuators
            self.value[i, :actuators.size] = influence[i, actuators]

    def opd(self, volts: np.ndarray, scale: float, out: np.ndarray | None = None) -> np.ndarray:
        """scale x (influence @ volts) on the pixels, float32 (into ``out`` if given)."""
        out = np.empty(self.index.shape[0], dtype=np.float32) if out is None else out
        ell_matvec(np.asarray(volts, dtype=np.float32), np.float32(scale), self.index, self.value, out)
        return out


class DeformableMirror:
    """Xinetics DM on the pupil grid; ``opd_m(volts)`` gives the OPD (m) on the pupil pixels."""

    def __init__(self, cfg: DMConfig, pupil_grid: hcipy.Grid, aperture: np.ndarray):
        self.cfg = cfg
        self.actuator_ij = controlled_actuators(cfg.actuators_across)
        n = cfg.actuators_across
        basis = hcipy.make_xinetics_influence_functions(pupil_grid, n, cfg.pitch_m)
        dense = np.asarray(basis.transformation_matrix.todense() if hasattr(basis.transformation_matrix, "todense")
                           else basis.transformation_matrix)
        flat_index = self.actuator_ij[:, 0] * n + self.actuator_ij[:, 1]  # row = y, column = x
        ifs = dense[:, flat_index]
        ifs /= ifs.max(axis=0, keepdims=True)
        self.influence = ifs.astype(np.float32)  # (n_pix, m), peak 1
        self.volts_to_opd_m = cfg.volts_to_opd_um * 1e-6
        self.max_volts = cfg.stroke_um / cfg.volts_to_opd_um
        weights = np.asarray(aperture, dtype=float)
        self.fitting_matrix = self._fitting_matrix(weights)  # (m, n_pix): OPD (m) -> volts

    @property
    def num_actuators(self) -> int:
        return self.influence.shape[1]

    def _fitting_matrix(self, weights: np.ndarray, rcond: float = 1e-3) -> np.ndarray:
        """Weighted least-squares fit OPD -> volts over the illuminated pupil, shape (m, n_pix)."""
        w = np.sqrt(weights)[:, None]
        pinv = np.linalg.pinv(self.influence.astype(float) * w, rcond=rcond)
        return (pinv * w.T / self.volts_to_opd_m).astype(np.float32)

    def opd_m(self, volts: np.ndarray) -> np.ndarray:
        """OPD (m) on the pupil pixels of a command vector ``volts`` (m,) or batch (m, k)."""
        return (self.influence @ np.asarray(volts, dtype=np.float32)) * self.volts_to_opd_m

    def fit_volts(self, opd_m: np.ndarray) -> np.ndarray:
        """Commands (V) whose OPD best fits ``opd_m`` over the pupil (weighted least squares)."""
        return self.fitting_matrix @ np.asarray(opd_m, dtype=np.float32).ravel()

    def clip(self, volts: np.ndarray) -> tuple[np.ndarray, int]:
        """Commands clipped at the stroke, and the number of saturated actuators."""
        saturated = int(np.count_nonzero(np.abs(volts) >= self.max_volts))
        if saturated:
            volts = np.clip(volts, -self.max_volts, self.max_volts)
        return volts, saturated
