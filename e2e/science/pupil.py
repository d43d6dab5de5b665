"""The science path's pupil plane: its sampling, the telescope aperture and NIRC2's Lyot stop.

The science grid is the loop's pupil grid or, with ``science.pupil_pixels``, a finer one of the
same extent onto which the residual OPD and the aperture are resampled bilinearly. The Lyot stop
(``e2e.lyot``) follows the vortex; the field after it is kept on the stop's bounding box only,
where the detector transform reads it. Coordinates in metres on the primary.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import hcipy
from scipy import ndimage

from .. import lyot
from ..telescope import PUPIL_SUPERSAMPLING, keck_aperture, make_pupil_grid


class _Resampler:
    """Bilinear resampling of an OPD from the loop's pupil grid to the science grid.

    Parameters
    ----------
    src, dst : hcipy.CartesianGrid
        The loop's grid and the science grid (same extent).
    """

    def __init__(self, src: hcipy.CartesianGrid, dst: hcipy.CartesianGrid):
        self.same = tuple(src.shape) == tuple(dst.shape) and np.allclose(src.x, dst.x) and np.allclose(src.y, dst.y)
        self.src_shape = tuple(src.shape)
        if not self.same:
            xs, ys = src.separated_coords
            xd, yd = dst.separated_coords
            cols = (xd - xs[0]) / (xs[1] - xs[0])
            rows = (yd - ys[0]) / (ys[1] - ys[0])
            rr, cc = np.meshgrid(rows, cols, indexing="ij")
            self.coords = np.stack([rr.ravel(), cc.ravel()])
            self.dst_shape = tuple(dst.shape)

    def __call__(self, values: np.ndarray) -> np.ndarray:
        """Values (e.g. OPD in m, ``src.size`` of them) on the science grid, same unit, (n, n)."""
        field = np.asarray(values, dtype=float).reshape(self.src_shape)
        if self.same:
            return field
        out = ndimage.map_coordinates(field, self.coords, order=1, mode="nearest")
        return out.reshape(self.dst_shape)


def _bounding_slices(mask: np.ndarray) -> tuple[slice, slice]:
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


class SciencePupil:
    """The science grid with the telescope aperture and the Lyot stop on it.

    Parameters
    ----------
    science_cfg : e2e.config.science.ScienceConfig
        ``pupil_pixels``, ``lyot_stop``, ``band`` and ``coronagraph``.
    pupil_grid : hcipy.CartesianGrid
        The loop's pupil grid.
    aperture : hcipy.Field, callable or None
        Telescope pupil transmission on ``pupil_grid`` (resampled bilinearly if the science grid
        differs), or a field generator (evaluated supersampled on the science grid); None: the
        Keck aperture.
    lyot_stop : hcipy.Field, callable or None
        Overrides the config's stop, as ``aperture``.

    Attributes
    ----------
    grid : hcipy.CartesianGrid
        The science grid (n x n, m).
    resample : callable
        Loop grid -> science grid (bilinear), returns (n, n).
    aperture, stop : ndarray, (n, n)
        Transmissions (0 to 1) of the telescope pupil and of the Lyot stop.
    lyot_stop_name : str
        The stop's name in ``e2e.lyot``, or ``"custom"``.
    pixel_area_m2 : float
        Area of one pupil pixel (m^2).
    xx, yy : ndarray, (n, n)
        Pupil coordinates (m).
    x_crop, y_crop : ndarray
        Pupil coordinates (m) of the columns and rows of the stop's bounding box.
    """

    def __init__(self, science_cfg, pupil_grid, aperture, lyot_stop=None):
        cfg = science_cfg
        n = cfg.pupil_pixels or pupil_grid.shape[0]
        extent = pupil_grid.shape[0] * pupil_grid.delta[0]
        self.grid = pupil_grid if n == pupil_grid.shape[0] else make_pupil_grid(n, extent)
        self.resample = _Resampler(pupil_grid, self.grid)
        self.aperture = self._on_grid(aperture, keck_aperture)
        if lyot_stop is None:
            self.lyot_stop_name = lyot.stop_name(cfg)
            self.stop = np.asarray(lyot.lyot_stop(self.lyot_stop_name, self.grid)).reshape(self.grid.shape)
        else:
            self.lyot_stop_name = "custom"
            self.stop = self._on_grid(lyot_stop, None)
        self.rows, self.cols = _bounding_slices(self.stop > 0)
        self.stop_crop = self.stop[self.rows, self.cols]
        xs, ys = self.grid.separated_coords
        self.x_crop, self.y_crop = xs[self.cols], ys[self.rows]
        self.xx, self.yy = np.meshgrid(xs, ys)
        self.pixel_area_m2 = self.grid.delta[0] * self.grid.delta[1]

    def _on_grid(self, thing, default: Callable | None) -> np.ndarray:
        if thing is None:
            return np.asarray(default(self.grid)).reshape(self.grid.shape)
        if callable(thing) and not isinstance(thing, np.ndarray):
            return np.asarray(hcipy.evaluate_supersampled(thing, self.grid, PUPIL_SUPERSAMPLING)).reshape(self.grid.shape)
        return np.clip(self.resample(np.asarray(thing)), 0, 1)

    def crop(self, field: np.ndarray) -> np.ndarray:
        """A field (n, n) through the Lyot stop, on the stop's bounding box (same unit)."""
        return field[self.rows, self.cols] * self.stop_crop

    def tilt_opd(self, ax_rad: float, ay_rad: float) -> np.ndarray:
        """OPD (m, (n, n)) that moves a source by (``ax_rad``, ``ay_rad``) on the sky (rad)."""
        return ax_rad * self.xx + ay_rad * self.yy
