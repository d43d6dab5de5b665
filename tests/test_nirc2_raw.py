"""NIRC2 raw files read back by pyKLIP itself: its angles against ours, the star's centre, the
band, and a pyKLIP ADI reduction that finds an injected companion where it is on the sky."""
import json

import numpy as np
import pytest
import pyklip.instruments.NIRC2 as pyklip_nirc2
from astropy.io import fits

import e2e
from conftest import GEOMETRY_ONLY, tiny_observation
from e2e import sky
from e2e.config import ConfigError
from e2e.nirc2_raw import _hms, sampling

SEPARATION_LOD, POSITION_ANGLE_DEG = 6.0, 30.0


@pytest.fixture(scope="module")
def raw_sequence(tmp_path_factory):
    """A tiny sequence: 12 frames of 3 x 20 s per controller (61 s apart, 15 deg of rotation),
    a companion at 6 lambda/D, 1e-2, PA 30 deg, and NIRC2 reading only the simulated 128 px."""
    out = tmp_path_factory.mktemp("raw")
    cfg = tiny_observation(
        observation={"frames_per_controller": 12, "drop_frames": 0, "date_obs": "2021-07-28", "start_utc_h": 23.9975},
        science={"subarray_px": 128, "readout_px": 128, "itime_s": 20.0, "coadds": 3,
                 "ao_seconds_per_frame": 0.02, "snapshot_every": 5, "segments_per_frame": 2, "burn_in_frames": 2,
                 **GEOMETRY_ONLY},
        target={"dec_deg": 30.0, "hour_angle_start_h": -0.05, "mag_science": 5.0,
                "companions": [{"separation_lod": SEPARATION_LOD, "position_angle_deg": POSITION_ANGLE_DEG,
                                "contrast": 1e-2}]})
    e2e.observe(cfg, out, raw=True)  # the Python API, as `pwfc observe --raw`
    return out, cfg, sorted((out / "raw").glob("n*.fits"))


def _integrator_files(paths):
    return [str(p) for p in paths if fits.getval(p, "CONTROLR") == "integrator"]


def test_raw_files_are_keyed_as_nirc2_writes_them(raw_sequence):
    out, cfg, paths = raw_sequence
    assert [p.name for p in paths[:2]] == ["n0001.fits", "n0002.fits"] and len(paths) == 24
    listed = (out / "raw" / "frames.csv").read_text().splitlines()
    assert listed[1].startswith("n0001.fits,integrator,") and listed[13].startswith("n0013.fits,predictor,")
    h0, h1 = fits.getheader(paths[0]), fits.getheader(paths[1])
    for key in ("SLITNAME", "PMSNAME", "CURRINST", "SAMPMODE", "MULTISAM", "TELESCOP", "RA", "DEC", "RAOFF",
                "DECOFF", "EXPSTART", "EXPSTOP", "UTC", "ROTPOSN", "ROTPPOSN", "INSTANGL", "PARANG", "PARANTEL"):
        assert key in h0, key
    assert fits.getdata(paths[0]).ndim == 2
    # the exposure start, not mid-exposure: PARANG at T_START, angles.fits at mid-span
    t0 = fits.getdata(out / "integrator" / "cube.fits", "FRAMES")["T_START"][0]
    assert h0["PARANG"] == pytest.approx(sky.pointing(cfg.target.dec_deg, cfg.target.hour_angle_start_h, t0)[0])
    community = h0["PARANG"] + h0["ROTPPOSN"] - h0["EL"] - h0["INSTANGL"]
    assert community == pytest.approx(h0["PARANG"] + h0["ROTPOSN"] - h0["INSTANGL"], abs=1e-9)
    # 23:59:51 UT plus 61.4 s a frame: the second frame's date has rolled over past midnight
    assert (h0["DATE-OBS"], h0["UTC"]) == ("2021-07-28", "23:59:51.000")
    assert h1["DATE-OBS"] == "2021-07-29" and h1["UTC"].startswith("00:00:52.")
    assert h0["EXPSTOP"] == _hms(23.9975 + (t0 + cfg.science.exposure_span_s) / 3600)
    assert h0["HA"] == pytest.approx(15 * cfg.target.hour_angle_start_h, abs=1e-6)
    assert (h0["RA"] / 15 - sky.local_sidereal_time_h(sky.utc_at("2021-07-28", 23.9975, 0.0)) - 0.05) % 24 \
        == pytest.approx(0.0, abs=1e-6)


def test_sampling_modes_and_clock_strings():
    """CDS and MCDS as NIRC2 names them; an odd number of reads (not as many at the end of a
    coadd as at its start) is refused at load."""
    assert sampling(2) == (2, 1) and sampling(16) == (3, 8)
    with pytest.raises(ConfigError, match=r"science.fowler_samples = 3 is invalid: input should be a multiple of 2"):
        tiny_observation(science={"fowler_samples": 3})
    assert _hms(23.9999999) == "00:00:00.000" and _hms(1.5) == "01:30:00.000"


def test_pyklip_reads_our_angles_centre_and_band(raw_sequence):
    """pyKLIP's position angle (its own mean over each exposure, from PARANG at the start, HA,
    SAMPMODE and NAXIS1) equals angles.fits (the mid-exposure angle) within 0.05 deg. Its mean
    starts 1 s late (its sampling), 0.02 deg at this 80 deg/h; a PARANG at mid-exposure is
    0.64 deg off (tried). The target passes north of the zenith: pyKLIP wraps at +-180 deg,
    angles.fits does not."""
    out, cfg, paths = raw_sequence
    n = cfg.science.subarray_px
    data = pyklip_nirc2.NIRC2Data(_integrator_files(paths), find_star=False, guess_star=[n // 2, n // 2])
    ours = fits.getdata(out / "integrator" / "angles.fits")
    np.testing.assert_allclose((data.PAs - ours + 180.0) % 360.0 - 180.0, 0.0, atol=0.05)  # ours unwrapped
    assert np.ptp(ours) > 5.0
    np.testing.assert_array_equal(data.centers, [[n // 2, n // 2]] * len(ours))
    band = fits.getval(paths[0], "FILTER").split("+")[0].strip()
    assert pyklip_nirc2.NIRC2Data.centralwave[band] * 1e-6 == pytest.approx(sky.BANDS[cfg.science.band].wavelength_m)
    assert data.input.shape == (12, n, n)


def test_a_pyklip_adi_reduction_finds_the_companion_where_it_is(raw_sequence, tmp_path):
    """pyKLIP's own ADI (KLIP, 1 mode, one annulus) rotates the frames north up, east left: the
    brightest pixel of the result in the ring of the companion's separation lies within 1
    lambda/D of its sky position (a sign error in the angles would put it at PA -30 deg,
    3.1 lambda/D away)."""
    import pyklip.parallelized

    out, cfg, paths = raw_sequence
    n = cfg.science.subarray_px
    data = pyklip_nirc2.NIRC2Data(_integrator_files(paths), find_star=False, guess_star=[n // 2, n // 2])
    pyklip.parallelized.klip_dataset(data, outputdir=str(tmp_path), fileprefix="sim", annuli=1, subsections=1,
                                     movement=1.0, numbasis=[1], mode="ADI", calibrate_flux=False, numthreads=1,
                                     verbose=False)
    image = fits.getdata(tmp_path / "sim-KLmodes-all.fits")[0]
    lod_px = json.loads((out / "summary.json").read_text())["lambda_over_d_px"]
    yy, xx = np.mgrid[:n, :n] - n // 2
    ring = np.abs(np.hypot(xx, yy) / lod_px - SEPARATION_LOD) < 1.0  # where a companion can be
    image = np.where(ring, np.nan_to_num(image, nan=-np.inf), -np.inf)
    y, x = np.unravel_index(np.argmax(image), image.shape)
    theta = np.radians(sky.companion_theta_deg(POSITION_ANGLE_DEG))
    expected = n // 2 + SEPARATION_LOD * lod_px * np.array([np.cos(theta), np.sin(theta)])
    assert np.hypot(x - expected[0], y - expected[1]) < lod_px
