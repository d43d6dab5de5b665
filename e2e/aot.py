"""A closed-loop run as an ESO Adaptive Optics Telemetry (AOT) FITS file, through ``aotpy``.

What goes where (docs/FORMATS.md, "AOT files"), every length in metres of OPD (AOT's unit for
commands), the slopes in the PyWFS's own normalised units:

- ``AOSystem``: SCAO, Keck II, one natural guide star;
- ``Pyramid`` wavefront sensor: ``measurements`` (frames x 2 x subapertures: the x then the y
  slope of each valid PyWFS pixel, :meth:`e2e.pywfs.PyramidWFS._slopes`), ``ref_measurements``
  (the NCPA reference slopes S_ref), its wavelength;
- ``DeformableMirror``: the controlled actuators, their coordinates on the primary (m, from the
  grid centre, x along the grid's columns), the stroke;
- ``ControlLoop``: ``commands`` (the DM commands applied), ``residual_commands`` (the command
  error ``-CM [S - S_ref]`` the integrator adds, so that ``commands(t) = leak commands(t - 1) +
  gain residual_commands(t)``, the AOT time filter ``[gain] / [1, -leak]``: the integrator's; after
  a ``--predictor`` swap the commands follow the predictor's law, Eq. 8), the frame rate, the
  delay (frames), the control matrix (m per slope unit), the zonal interaction matrix (slope
  units per m of each actuator) and the modal matrices (modes to commands, measurements to
  modes: the calibration's M2C and reconstructor), with the modes' OPD maps on the pupil grid;
- ``AtmosphericParameters``: r0 and seeing at 500 nm over time, each layer's Cn2 weight, height,
  outer scale, wind speed and direction (AOT: deg from North, increasing eastward; we put North
  along +y and East along -x of the pupil grid, the sky seen from below);
- two binary tables outside the standard (AOT readers keep them as extra HDUs): ``PWFC_POL``,
  the pseudo-open-loop commands the predictors learn from (``e2e.control.pol``), for which AOT
  has no field, and ``PWFC_ACTUATORS``, the actuators' DM-grid indices; a reader of a file
  without them rebuilds the POL from ``commands`` and ``residual_commands``
  (:func:`pipelines.pol_input.pol_from_commands`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import atomic_path
from .telescope import KECK_DIAMETER_M

POL_HDU = "PWFC_POL"
"""Name of the POL table HDU (the same name :mod:`pipelines.pol_input` reads)."""
ACTUATORS_HDU = "PWFC_ACTUATORS"


def _image(aotpy, name: str, data, unit: str | None = None, time=None):
    return aotpy.Image(name, np.ascontiguousarray(data, dtype=np.float32), unit=unit, time=time)


def _wind_north_east_deg(direction_deg: float) -> float:
    """AOT's wind direction (deg from North, increasing eastward) of a direction counter-clockwise
    from +x (the config's ``wind_direction_deg``), with North along +y and East along -x."""
    return float((90.0 + direction_deg) % 360.0)


def _atmosphere(aotpy, cfg, time_s: np.ndarray, r0_m: np.ndarray, time):
    from .atmosphere import layer_specs

    layers = layer_specs(cfg.atmosphere)
    row = lambda values: np.asarray([values], dtype=np.float32)  # noqa: E731 (one time instant)
    return aotpy.AtmosphericParameters(
        "atmosphere", wavelength=500e-9, time=time, r0=[float(r) for r in r0_m],
        seeing=[float(np.degrees(0.98 * 500e-9 / r) * 3600) for r in r0_m],
        layers_relative_weight=_image(aotpy, "layers weight", row([lay.cn2_fraction for lay in layers])),
        layers_height=_image(aotpy, "layers height", row([lay.altitude_m for lay in layers]), "m"),
        layers_l0=_image(aotpy, "layers outer scale", row([cfg.atmosphere.outer_scale_m] * len(layers)), "m"),
        layers_wind_speed=_image(aotpy, "layers wind speed", row([lay.speed_mps for lay in layers]), "m/s"),
        layers_wind_direction=_image(aotpy, "layers wind direction",
                                     row([_wind_north_east_deg(lay.direction_deg) for lay in layers]), "deg"))


def _mode_maps(system) -> np.ndarray:
    """(modes, n, n): the OPD the DM makes for a unit amplitude of each calibrated mode (m per m,
    unit RMS over the pupil for the KL basis), on the pupil grid of ``KECK_DIAMETER_M / n`` per
    pixel: what the modal coefficients of the POL (``modes_to_commands``) multiply."""
    n = system.n
    maps = system.dm.opd_m(system.calibration.m2c) * 1e9  # (pixels, modes): m2c is V per nm
    return maps.T.reshape(-1, n, n)


def aot_system(telemetry, system, cfg, summary: dict):
    """The ``aotpy.AOSystem`` of a run (module docstring). ``telemetry`` must hold its vector
    streams and slopes (``Telemetry(slopes_width=n_slopes)``)."""
    import aotpy

    n = telemetry.filled
    step = telemetry.decimation
    rows = np.arange(0, n, step)
    if not telemetry.save_vectors or not telemetry.slopes_width:
        raise ValueError("an AOT file needs the run's vector streams and slopes (loop.save_vectors = true)")
    m_per_v = cfg.dm.volts_to_opd_um * 1e-6
    time_s = telemetry.scalars["time_s"][:n]
    time = aotpy.Time("loop frames", timestamps=[float(t) for t in time_s[rows]],
                      frame_numbers=[int(k) for k in rows])
    telescope = aotpy.MainTelescope(
        "Keck II", enclosing_diameter=KECK_DIAMETER_M,
        pupil_mask=aotpy.Image("pupil", (system.aperture.reshape(system.n, system.n) > 0.5).astype(np.int32)))
    star = aotpy.NaturalGuideStar("guide star")
    slopes = telemetry.vectors["SLOPES"][:len(rows)]
    n_sub = slopes.shape[1] // 2
    wfs = aotpy.Pyramid(
        "PyWFS", source=star, n_sides=4, dimensions=2, n_valid_subapertures=n_sub,
        wavelength=cfg.wfs.wavelength_m,
        measurements=_image(aotpy, "slopes", slopes.reshape(len(rows), 2, n_sub), time=time),
        ref_measurements=_image(aotpy, "reference slopes", system.s_ref.reshape(2, n_sub)))
    ij = system.dm.actuator_ij
    centre = (cfg.dm.actuators_across - 1) / 2
    dm = aotpy.DeformableMirror(
        "DM", telescope=telescope, n_valid_actuators=len(ij), stroke=cfg.dm.stroke_um * 1e-6,
        actuator_coordinates=[aotpy.Coordinates(float((j - centre) * cfg.dm.pitch_m), float((i - centre) * cfg.dm.pitch_m))
                              for i, j in ij])
    cal = system.calibration
    loop = aotpy.ControlLoop(
        "high-order loop", input_sensor=wfs, commanded_corrector=dm, time=time, closed=True,
        framerate=cfg.wfs.frame_rate_hz, delay=cfg.loop.delay_frames,
        commands=_image(aotpy, "DM commands", telemetry.vectors["DM"] * m_per_v, "m", time),
        residual_commands=_image(aotpy, "residual commands", -telemetry.vectors["CL_FILT"] * m_per_v, "m", time),
        time_filter_num=_image(aotpy, "time filter num", [[cfg.controller.gain]]),
        time_filter_den=_image(aotpy, "time filter den", [[1.0, -cfg.controller.leak]]),
        control_matrix=_image(aotpy, "control matrix", (system.cm * m_per_v).reshape(len(ij), 2, n_sub)),
        interaction_matrix=_image(aotpy, "interaction matrix", (system.zonal_im / m_per_v).reshape(2, n_sub, len(ij))
                                  .transpose(1, 0, 2)),
        modes=_image(aotpy, "modes", _mode_maps(system)),
        modes_to_commands=_image(aotpy, "modes to commands", cal.m2c * m_per_v * 1e9, "m per m"),
        measurements_to_modes=_image(aotpy, "measurements to modes",
                                     (cal.reconstructor * 1e-9).reshape(cal.num_modes, 2, n_sub), "m"))
    aos = aotpy.AOSystem(  # no date: the same run writes the same file, byte for byte
        ao_mode="SCAO", name="pwfc Keck II PyWFS simulation",
        strehl_ratio=float(summary.get("strehl_h_median", np.nan)), strehl_wavelength=1.63e-6,
        config=f"pwfc {summary.get('pwfc_version', '')}; controller {summary.get('controller')}; seed {cfg.seed}",
        main_telescope=telescope, sources=[star], wavefront_sensors=[wfs], wavefront_correctors=[dm], loops=[loop],
        atmosphere_params=[_atmosphere(aotpy, cfg, time_s[rows], telemetry.scalars["r0_m"][:n][rows], time)])
    return aos


def pol_hdu(telemetry, cfg, pol_lag_frames: float):
    """The ``PWFC_POL`` binary table: one row per saved frame, its column ``POL`` the actuators'
    pseudo-open-loop commands (m of OPD) as the predictor learns from them, ``POL_FULL`` the
    unbiased POL (every calibrated mode at unit gain: the turbulence as the WFS sees it); the header gives the frame rate, the decimation, the
    DM grid (``ACTACROS``, ``PITCHM``) and the POL's lag, so that a reader needs nothing else.

    A table, not an image: ``aotpy`` 3.2.1's reader fails on an image HDU that no AOT field
    references (it appends its own image object to an ``HDUList``), and keeps a table it does
    not know as an extra HDU, with a warning."""
    from astropy.io import fits

    m_per_v = cfg.dm.volts_to_opd_um * 1e-6
    columns = [fits.Column(name=name, format=f"{telemetry.n_actuators}E", unit="m",
                           array=(telemetry.vectors[stream] * m_per_v).astype(np.float32))
               for name, stream in (("POL", "POL"), ("POL_FULL", "POL_FULL")) if stream in telemetry.vectors]
    hdu = fits.BinTableHDU.from_columns(columns, name=POL_HDU)
    hdu.header["DECIMATE"] = (telemetry.decimation, "frame step between rows")
    hdu.header["FRAMERAT"] = (cfg.wfs.frame_rate_hz, "loop frame rate (Hz)")
    hdu.header["ACTACROS"] = (cfg.dm.actuators_across, "actuators across the DM grid")
    hdu.header["PITCHM"] = (cfg.dm.pitch_m, "actuator pitch on the primary (m)")
    hdu.header["POLLAG"] = (float(pol_lag_frames), "lag of V(t - lag) in the POL (frames)")
    return hdu


def write_aot(path: str | Path, telemetry, system, cfg, summary: dict, pol_lag_frames: float) -> Path:
    """Write the run as an AOT FITS file at ``path`` (atomically), with the ``PWFC_POL`` and
    ``PWFC_ACTUATORS`` extensions (module docstring)."""
    from aotpy.io.fits.writer import AOTFITSWriter

    from .frozen_share import illuminated_actuators
    from .telemetry import actuator_table

    hdul = AOTFITSWriter(aot_system(telemetry, system, cfg, summary)).get_hdulist()
    hdul.append(pol_hdu(telemetry, cfg, pol_lag_frames))
    # LIT: the pupil lights at least half of the actuator's influence function (elsewhere its POL is
    # the reconstruction's extrapolation)
    hdul.append(actuator_table(system.dm.actuator_ij, ACTUATORS_HDU,
                               illuminated_actuators(system.dm.influence, system.aperture)))
    with atomic_path(path) as tmp:
        hdul.writeto(tmp, overwrite=True)
    return Path(path)
