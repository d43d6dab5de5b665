"""NIRC2 Lyot stops on an HCIPy pupil grid, as seen projected onto the Keck primary (metres).

L band: the 2018 L-band Lyot stop (drawings of the mask, second-hand, see
``docs/SOURCES.md``). The pupil image is 24.10 mm for the 10.95 m primary; the mask is the
outline of 36 + 1 hexagonal segments of 3.37 mm corner to corner (1.531 m on the primary instead
of Keck's 1.8 m, i.e. the Keck outline scaled by 0.851: ~9.31 m outer, 7.66 m inscribed), without
gaps, a circular central obscuration of 6.98 mm (3.17 m) and six half-spiders of 0.5 mm
(0.227 m) at Keck's spider angles (0, 60, ..., 300 deg, as ``hcipy.make_keck_aperture``).

K band: no drawing of the K-band vortex's stop is in SOURCES.md, so ``kband`` is our choice: a
circular outer edge of 8.72 m (inside the 9.00 m incircle of the Keck outline, 0.14 m to spare
on the radius, about the "inscribed circle" kind of pupil mask NIRC2 offers, second-hand) with
the same 3.17 m central obscuration and 0.227 m spiders as the 2018 stop. Why: an ideal vortex
is scale-free (its Lyot-plane field does not depend on the wavelength), and on the Keck pupil
the charge-2 leakage is set by the central obscuration, whose diffracted field ~ (a/r)^2 fills
the whole Lyot pupil; the outer edge barely matters (measured: the same peak leakage within
1 % for the hexagonal 2018 stop and circles of 8.0-8.72 m, see ``docs/SCIENCE.md``). The circle
keeps more light (66.5 % of the pupil's area against 62.6 %) and has no hexagon corners. The
2018 hexagonal stop is also available in K (``lyot_stop = "lband_2018"``).

``open``: no stop (all ones), for non-coronagraphic Strehl images of the full pupil.
"""
from __future__ import annotations

import numpy as np
import hcipy

from .telescope import PUPIL_SUPERSAMPLING

# 2018 L-band stop, projected on the primary (SOURCES.md: drawings of the 2018 mask, second-hand)
LBAND_SEGMENT_CORNER_M = 1.531  # 3.37 mm corner-to-corner on a 24.10 mm pupil image
LBAND_OBSCURATION_M = 3.17  # 6.98 mm
LBAND_SPIDER_WIDTH_M = 0.227  # 0.5 mm
KECK_NUM_RINGS = 3  # rings of segments around the central one (hcipy.make_keck_aperture)
SPIDER_ANGLES_DEG = (0, 60, 120, 180, 240, 300)  # half-spiders, as hcipy.make_keck_aperture

# K-band stop: our choice (see the module docstring)
KBAND_OUTER_DIAMETER_M = 8.72
KBAND_OBSCURATION_M = LBAND_OBSCURATION_M
KBAND_SPIDER_WIDTH_M = LBAND_SPIDER_WIDTH_M

LYOT_STOPS = ("lband_2018", "kband", "open")


def _spiders(width_m: float):
    spiders = [hcipy.make_spider_infinite([0, 0], angle, width_m) for angle in SPIDER_ANGLES_DEG]

    def func(grid):
        out = np.ones(grid.size)
        for spider in spiders:
            out = out * spider(grid)
        return hcipy.Field(out, grid)

    return func


def make_lband_2018_stop():
    """Field generator (grid in m -> 0/1) of the 2018 L-band Lyot stop (module docstring)."""
    flat_m = LBAND_SEGMENT_CORNER_M * np.sqrt(3) / 2
    outline = hcipy.make_hexagonal_segmented_aperture(KECK_NUM_RINGS, flat_m, 0.0)
    obscuration = hcipy.make_circular_aperture(LBAND_OBSCURATION_M)
    spiders = _spiders(LBAND_SPIDER_WIDTH_M)
    return lambda grid: hcipy.Field(outline(grid) * (1 - obscuration(grid)) * spiders(grid), grid)


def make_kband_stop():
    """Field generator of our K-band Lyot stop: circular, 8.72 m, 3.17 m obscuration, spiders."""
    outer = hcipy.make_circular_aperture(KBAND_OUTER_DIAMETER_M)
    obscuration = hcipy.make_circular_aperture(KBAND_OBSCURATION_M)
    spiders = _spiders(KBAND_SPIDER_WIDTH_M)
    return lambda grid: hcipy.Field((outer(grid) - obscuration(grid)) * spiders(grid), grid)


def lyot_stop(name: str, grid: hcipy.Grid) -> hcipy.Field:
    """The Lyot stop ``name`` (one of :data:`LYOT_STOPS`) on ``grid`` (m), supersampled 8x8 like
    the Keck aperture, transmission 0..1."""
    if name == "open":
        return hcipy.Field(np.ones(grid.size), grid)
    makers = {"lband_2018": make_lband_2018_stop, "kband": make_kband_stop}
    if name not in makers:
        raise ValueError(f"unknown Lyot stop {name!r}; allowed: {', '.join(LYOT_STOPS)}")
    return hcipy.evaluate_supersampled(makers[name](), grid, PUPIL_SUPERSAMPLING)


def stop_name(science_cfg) -> str:
    """The stop a ``[science]`` config asks for; ``auto``: the 2018 stop in L', ours in K and Br
    gamma, and no stop without the coronagraph (Strehl images of the full pupil)."""
    if science_cfg.lyot_stop != "auto":
        return science_cfg.lyot_stop
    if not science_cfg.coronagraph:
        return "open"
    return "lband_2018" if science_cfg.band == "Lp" else "kband"
