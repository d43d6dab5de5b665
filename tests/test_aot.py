"""AOT files out and in (issue 21, item 1): aotpy reads what we write, we read what aotpy writes,
and every bad POL file is one sentence.

Known answers: the AOT file's POL equals telemetry.fits' (volts x 0.6 um/V); the POL rebuilt
from the AOT commands and residual commands equals the loop's own POL when the loop's CM is the
POL's (an integrator run, lag 2: exact up to float32 rounding); a synthetic integrator loop's
POL rebuilt from its commands is its turbulence."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from astropy.io import fits

from conftest import tiny_dict, to_toml
from pipelines.errors import PipelineInputError
from pipelines.pol_input import pol_from_commands, read_pol


@pytest.fixture(scope="module")
def aot_run(tmp_path_factory):
    import e2e
    from e2e.config import config_from_dict

    cfg = config_from_dict(tiny_dict())
    run = e2e.simulate(cfg, seconds=0.3, slopes=True)
    folder = tmp_path_factory.mktemp("aot")
    run.write_aot(folder / "run.fits")
    run.telemetry.write(folder / "telemetry.fits")
    return run, folder


def _read_aotpy(path):
    import aotpy

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return aotpy.AOSystem.read_from_file(str(path))


def test_aotpy_reads_and_checks_what_we_write(aot_run):
    from aotpy.io.fits._file import AOTFITSErrorLevel, AOTFITSFile

    run, folder = aot_run
    # aotpy's own verification: nothing at the SERIOUS level or above (it raises then)
    AOTFITSFile.from_file(folder / "run.fits", exception_level=AOTFITSErrorLevel.SERIOUS)
    system = _read_aotpy(folder / "run.fits")
    loop = system.loops[0]
    n, m = run.telemetry.filled, run.system.dm.num_actuators
    assert loop.framerate == 1000.0 and loop.delay == pytest.approx(run.config.loop.delay_frames)
    m_per_v = run.config.dm.volts_to_opd_um * 1e-6
    np.testing.assert_allclose(loop.commands.data, run.telemetry.vectors["DM"] * m_per_v, rtol=1e-6)
    np.testing.assert_allclose(loop.residual_commands.data, -run.telemetry.vectors["CL_FILT"] * m_per_v, rtol=1e-6)
    slopes = system.wavefront_sensors[0].measurements.data
    assert slopes.shape == (n, 2, run.telemetry.vectors["SLOPES"].shape[1] // 2)
    np.testing.assert_array_equal(slopes.reshape(n, -1), run.telemetry.vectors["SLOPES"])
    # the control matrix maps the slopes (less their reference) to the residual commands
    s = slopes.reshape(n, -1) - system.wavefront_sensors[0].ref_measurements.data.ravel()
    cm = loop.control_matrix.data.reshape(m, -1)
    np.testing.assert_allclose(-(s @ cm.T), loop.residual_commands.data, rtol=2e-3, atol=2e-3 * np.abs(
        loop.residual_commands.data).max())
    assert np.asarray(loop.time.frame_numbers).tolist() == list(range(n))
    atm = system.atmosphere_params[0]
    assert len(atm.r0) == n and atm.r0[0] == pytest.approx(run.config.atmosphere.r0_m)
    assert atm.layers_relative_weight.data.sum() == pytest.approx(1.0, rel=1e-6)


def test_the_same_run_writes_the_same_file(aot_run, tmp_path):
    run, folder = aot_run
    run.write_aot(tmp_path / "again.fits")
    assert (tmp_path / "again.fits").read_bytes() == (folder / "run.fits").read_bytes()
    from e2e.errors import FolderError

    with pytest.raises(FolderError, match="exists"):
        run.write_aot(tmp_path / "again.fits")  # never over a file


def test_the_aot_pol_is_telemetry_fits_pol_and_rebuilds_from_the_commands(aot_run):
    run, folder = aot_run
    a, b = read_pol(folder / "run.fits"), read_pol(folder / "telemetry.fits")
    assert (a.kind, b.kind) == ("aot", "telemetry")
    np.testing.assert_array_equal(a.actuator_ij, run.system.dm.actuator_ij)
    np.testing.assert_array_equal(b.actuator_ij, run.system.dm.actuator_ij)
    np.testing.assert_allclose(a.pol_m, b.pol_m, rtol=1e-6, atol=1e-15)
    np.testing.assert_allclose(b.pol_m, run.telemetry.vectors["POL"] * 0.6e-6, rtol=1e-6)
    assert a.lag_frames == b.lag_frames == run.pol_lag_frames
    assert (a.actuators_across, a.pitch_m) == (run.config.dm.actuators_across, run.config.dm.pitch_m)
    np.testing.assert_allclose(a.pol_full_m, run.telemetry.vectors["POL_FULL"] * 0.6e-6, rtol=1e-6)
    assert a.lit is not None and 0 < a.lit.sum() < len(a.lit)  # the pupil lights some, not all
    assert b.pol_full_m is None and b.lit is None
    system = _read_aotpy(folder / "run.fits")
    rebuilt = pol_from_commands(system.loops[0].commands.data, system.loops[0].residual_commands.data, a.lag_frames)
    np.testing.assert_allclose(rebuilt, a.pol_m[len(a.pol_m) - len(rebuilt):], atol=1e-6 * np.abs(a.pol_m).max())


def test_pol_from_commands_of_a_synthetic_integrator_is_its_turbulence():
    rng = np.random.default_rng(0)
    n, m, gain, leak = 400, 5, 0.5, 0.99
    for delay in (1.0, 2.0, 1.7):
        w = np.cumsum(rng.normal(size=(n, m)), axis=0)  # the command that cancels the turbulence
        c, e = np.zeros((n, m)), np.zeros((n, m))
        k, f = int(delay), delay - int(delay)
        for t in range(n):
            past = lambda j: c[t - j] if t - j >= 0 else 0.0  # noqa: E731
            applied = (1 - f) * past(k) + f * past(k + 1)
            e[t] = w[t] - applied  # AOT's residual commands: minus the residual (e2e.control.pol)
            c[t] = leak * (c[t - 1] if t else 0.0) + gain * e[t]
        rebuilt = pol_from_commands(c, e, delay)
        first = n - len(rebuilt)
        assert first == int(np.ceil(delay))
        np.testing.assert_allclose(rebuilt, w[first:], rtol=1e-5, atol=1e-4)


def _foreign_aot(path, pol, delay=2.0, layout=None, rate=1000.0):
    """An AOT file as another system's aotpy writes it: no pwfc tables, commands and residual
    commands whose POL is ``pol``, actuators on a 0.5-m grid."""
    import aotpy

    n, m = pol.shape
    ij = layout if layout is not None else np.argwhere(np.ones((3, 4), bool))[:m]
    commands = np.zeros_like(pol)
    commands[1:] = 0.3 * pol[:-1]  # any commands: the POL fixes the residual commands
    lag = int(delay)
    errors = pol.copy()
    errors[lag:] -= commands[:-lag]
    tel = aotpy.MainTelescope("T", enclosing_diameter=2.0)
    wfs = aotpy.ShackHartmann("W", source=aotpy.NaturalGuideStar("S"), n_valid_subapertures=1)
    dm = aotpy.DeformableMirror("DM", telescope=tel, n_valid_actuators=m,
                                actuator_coordinates=[aotpy.Coordinates(0.5 * j - 3.0, 0.5 * i + 1.0) for i, j in ij])
    loop = aotpy.ControlLoop("L", input_sensor=wfs, commanded_corrector=dm, framerate=rate, delay=delay,
                             commands=aotpy.Image("C", commands.astype(np.float32), unit="m"),
                             residual_commands=aotpy.Image("E", errors.astype(np.float32), unit="m"))
    aotpy.AOSystem(ao_mode="SCAO", main_telescope=tel, sources=[wfs.source], wavefront_sensors=[wfs],
                   wavefront_correctors=[dm], loops=[loop]).write_to_file(str(path))
    return ij


def test_we_read_what_aotpy_writes(tmp_path):
    rng = np.random.default_rng(1)
    pol = rng.normal(size=(50, 12)).astype(np.float32) * 1e-7
    ij = _foreign_aot(tmp_path / "other.fits", pol)
    got = read_pol(tmp_path / "other.fits")
    np.testing.assert_array_equal(got.actuator_ij, ij)
    assert got.pitch_m == pytest.approx(0.5) and got.actuators_across == 4 and got.lag_frames == 2.0
    np.testing.assert_allclose(got.pol_m, pol[2:], rtol=1e-5, atol=1e-13)


@pytest.mark.parametrize("case, message", [
    ("missing", "does not exist"),
    ("not_fits", "not a readable FITS"),
    ("npy_no_rate", "no frame rate"),
    ("npy_no_layout", "no actuator layout"),
    ("npy_no_units", "needs its unit"),
    ("npy_wrong_shape", "must be frames x 12 actuators"),
    ("npy_nan_frame", "1 frames with NaN"),
    ("npy_too_few", "at least 100 are needed"),
    ("aot_no_rate", "no usable loop frame rate"),
    ("aot_no_delay", "no loop delay"),
    ("telemetry_no_pol", "holds no POL"),
    ("telemetry_segments", "not one stretch of the loop"),
])
def test_a_bad_pol_file_is_one_sentence(case, message, tmp_path):
    rng = np.random.default_rng(2)
    pol = rng.normal(size=(200, 12))
    layout = np.argwhere(np.ones((3, 4), bool))
    path = tmp_path / "pol.npy"
    kwargs = dict(frame_rate_hz=1000.0, actuators=layout, units="m", min_frames=100)
    if case == "missing":
        path = tmp_path / "none.npy"
    elif case == "not_fits":
        path = tmp_path / "junk.fits"
        path.write_text("not a FITS file")
    elif case.startswith("npy"):
        data = {"npy_wrong_shape": pol[:, :11], "npy_too_few": pol[:50]}.get(case, pol.copy())
        if case == "npy_nan_frame":
            data[7, 3] = np.nan
        np.save(path, data)
        kwargs.update({"npy_no_rate": {"frame_rate_hz": None}, "npy_no_layout": {"actuators": None},
                       "npy_no_units": {"units": None}}.get(case, {}))
    elif case.startswith("aot"):
        path = tmp_path / "a.fits"
        _foreign_aot(path, pol * 1e-7)
        with fits.open(path, mode="update") as hdul:
            table = hdul["AOT_LOOPS"].data
            if case == "aot_no_rate":
                table["FRAMERATE"][0] = np.nan
            else:
                table["DELAY"][0] = np.nan
    elif case == "telemetry_no_pol":
        path = tmp_path / "telemetry.fits"
        fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns(
            [fits.Column(name="time_s", format="D", array=np.arange(3.0))], name="STREAMS")]).writeto(path)
    elif case == "telemetry_segments":  # as pwfc observe writes it: 100-frame segments, 27 s apart
        path = tmp_path / "telemetry.fits"
        time_s = np.concatenate([np.arange(100) / 1000, 27 + np.arange(100) / 1000])
        primary = fits.PrimaryHDU()
        primary.header["FRAMERAT"] = 1000.0
        fits.HDUList([primary, fits.BinTableHDU.from_columns(
            [fits.Column(name="time_s", format="D", array=time_s)], name="STREAMS"),
            fits.ImageHDU(np.zeros((200, 12), np.float32), name="POL"),
            fits.BinTableHDU.from_columns([fits.Column(name="ROW", format="I", array=layout[:, 0]),
                                           fits.Column(name="COL", format="I", array=layout[:, 1])],
                                          name="ACTUATORS")]).writeto(path)
    with pytest.raises(PipelineInputError, match=message) as info:
        read_pol(path, **kwargs)
    text = str(info.value)
    assert "\n" not in text and text.count(". ") == 0, text  # one sentence


def test_plain_arrays_in_volts_and_metres_and_a_layout_map(tmp_path):
    rng = np.random.default_rng(3)
    pol_v = rng.normal(size=(120, 12))
    mask = np.zeros((5, 5), int)
    mask[1:4, :4] = 1
    np.save(tmp_path / "map.npy", mask)
    fits.PrimaryHDU(pol_v.astype(np.float32)).writeto(tmp_path / "pol.fits")
    a = read_pol(tmp_path / "pol.fits", 500.0, tmp_path / "map.npy", "volts", volts_to_opd_um=0.6)
    np.testing.assert_allclose(a.pol_m, pol_v * 0.6e-6, rtol=1e-6)
    np.testing.assert_array_equal(a.actuator_ij, np.argwhere(mask))
    assert a.actuators_across == 5 and a.frame_rate_hz == 500.0
    np.save(tmp_path / "pol.npy", pol_v * 0.6e-6)
    b = read_pol(tmp_path / "pol.npy", 500.0, np.argwhere(mask), "m")
    np.testing.assert_allclose(b.pol_m, a.pol_m, rtol=1e-6)


def test_simulate_aot_cli_writes_the_file_into_out_and_refuses_a_bad_name(tmp_path, capsys):
    from e2e.cli import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(to_toml(tiny_dict(loop={"seconds": 0.1, "settle_s": 0.02})))
    assert main(["simulate", str(cfg), "--out", str(tmp_path / "a"), "--aot", "../escape.fits"]) == 2
    assert "--aot" in capsys.readouterr().err and not (tmp_path / "a").exists()
    assert main(["simulate", str(cfg), "--out", str(tmp_path / "a"), "--aot", "run.aot.fits"]) == 0
    import json

    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert "run.aot.fits" in str(manifest)
    assert read_pol(tmp_path / "a" / "run.aot.fits").n_frames == 100

