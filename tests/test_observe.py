"""`pwfc observe`: one tiny dataset, checked against docs/FORMATS.md and for the sky geometry."""
import json

import numpy as np
import pytest
from astropy.io import fits

from conftest import GEOMETRY_ONLY, radius_lod, tiny_dict, tiny_observation
from e2e.config import ConfigError, config_from_dict
from e2e.observation import observe

NIRC2_KEYS = ("TARGNAME", "FILTER", "CAMNAME", "ITIME", "COADDS", "PARANG", "ROTPOSN", "INSTANGL", "EL", "AZ",
              "DATE-OBS", "PIXSCALE")


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
    return tiny_dataset


def test_dataset_files_follow_the_format(dataset):
    out, summary = dataset
    for half in ("integrator", "predictor"):
        with fits.open(out / half / "cube.fits") as hdul:
            cube, header = hdul[0].data, hdul[0].header
            assert cube.shape == (3, 128, 128) and np.all(np.isfinite(cube))
            for key in NIRC2_KEYS:
                assert key in header, key
            frames = hdul["FRAMES"].data
            angles = fits.getdata(out / half / "angles.fits")
            np.testing.assert_allclose(frames["PARANG"], angles)
            assert header["PARANG"] == pytest.approx(angles[0])
            assert header["PARANG"] + header["ROTPOSN"] - header["INSTANGL"] - 0.262 == pytest.approx(angles[0])
        with fits.open(out / half / "telemetry.fits") as tel:
            on = tel["STREAMS"].data["predictor_on"]
            assert on.all() if half == "predictor" else not on.any()
    psf = fits.getdata(out / "psf.fits")
    assert psf.shape[0] % 2 == 1
    yy, xx = np.mgrid[:psf.shape[0], :psf.shape[1]] - psf.shape[0] // 2
    assert abs((psf * xx).sum() / psf.sum()) < 1 and abs((psf * yy).sum() / psf.sum()) < 1  # star centred
    own = fits.getdata(out / "predictor" / "psf.fits")  # the predictor's residuals: another PSF, same geometry
    assert own.shape == psf.shape and not np.array_equal(own, psf)
    assert own.sum() == pytest.approx(psf.sum(), rel=0.05)
    for key in ("speckle_lifetime_3lod_s", "speckle"):
        assert set(summary[key]) == {"integrator", "predictor"}
    assert summary["frame_statistics"] == "exposure"
    for half in ("integrator", "predictor"):  # a tiny frame: 5 realisations simulated, hundreds in its 27 s
        sp = summary["speckle"][half]
        assert 0.001 < sp["lifetime_3lod_s"] < 1.0 and sp["realisations_frame_3lod"] < sp["realisations_exposure_3lod"]
    trans = fits.getdata(out / "transmission.fits")
    assert trans.shape[0] == 2 and np.all(np.diff(trans[0]) > 0) and 0 <= trans[1].min() < 0.2 < trans[1].max() <= 1.0
    saved = json.loads((out / "summary.json").read_text())
    for key in ("band", "pxscale_arcsec", "fwhm_px", "starphot", "lambda_over_d_px"):
        assert key in saved
    assert saved["lambda_over_d_px"] == pytest.approx(3.776e-6 / 10.95 / (9.971e-3 / 206265), rel=1e-3)
    assert not list(out.rglob(".*.tmp"))


def test_angles_follow_the_sky_and_the_swap_costs_the_dropped_frames(dataset):
    out, summary = dataset
    a_int = fits.getdata(out / "integrator" / "angles.fits")
    a_pred = fits.getdata(out / "predictor" / "angles.fits")
    steps = np.diff(np.concatenate([a_int, a_pred]))
    assert np.all(np.sign(steps) == np.sign(steps[0]))
    # one frame dropped between the halves: that step spans two frames
    assert steps[2] == pytest.approx(2 * np.mean(np.concatenate([steps[:2], steps[3:]])), rel=0.1)
    # and the AO clock jumps to every segment of it, as to each science frame's
    jumps = summary["ao_jumps"]
    assert jumps["predictor"] - jumps["integrator"] == summary["segments_per_science_frame"] > 1


def test_starphot_is_the_flux_in_a_fwhm_aperture(dataset):
    out, summary = dataset
    psf = fits.getdata(out / "psf.fits").astype(float)
    yy, xx = np.mgrid[:psf.shape[0], :psf.shape[1]] - psf.shape[0] // 2
    rough = psf[np.hypot(xx, yy) <= summary["fwhm_px"] / 2].sum()
    assert summary["starphot"] == pytest.approx(rough, rel=0.1)


def test_angles_stay_continuous_through_a_zenith_transit(tmp_path):
    """Near the zenith the parallactic angle crosses +-180 deg: the angles written stay continuous
    (no 360 deg jump), so the total rotation is the real one. The swap at transit (hour angle
    -0.0563 h at the first frame), where the crossing is, so that the halves rotate alike."""
    cfg = tiny_observation(target={"dec_deg": 22.0, "hour_angle_start_h": -0.0563},
                           observation={"frames_per_controller": 4, "drop_frames": 0}, science=GEOMETRY_ONLY)
    observe(cfg, tmp_path)
    angles = np.concatenate([fits.getdata(tmp_path / h / "angles.fits") for h in ("integrator", "predictor")])
    assert np.max(np.abs(np.diff(angles))) < 90
    assert np.ptp(angles) > 15  # the crossing at -180 deg is in the sequence


def test_same_config_same_cube(tmp_path, dataset):
    out, _ = dataset
    observe(tiny_observation(), tmp_path)
    np.testing.assert_array_equal(fits.getdata(tmp_path / "predictor" / "cube.fits"),
                                  fits.getdata(out / "predictor" / "cube.fits"))


def test_companion_returns_to_its_position_after_vip_derotation(tmp_path):
    """End to end: a bright companion placed on the sky sits, after VIP derotation of the ADI cube
    with angles.fits, where VIP's convention puts it."""
    import vip_hci as vip

    pa, sep_lod = 30.0, 4.0
    cfg = tiny_observation(target={"companions": [{"separation_lod": sep_lod, "position_angle_deg": pa,
                                                   "contrast": 0.05}], "dec_deg": 21.0},
                           science={"ncpa_rms_nm": 0.0, "quasistatic_rms_nm": 0.0, **GEOMETRY_ONLY})
    summary = observe(cfg, tmp_path)
    cube = fits.getdata(tmp_path / "integrator" / "cube.fits").astype(float)
    angles = fits.getdata(tmp_path / "integrator" / "angles.fits").astype(float)
    assert np.ptp(angles) > 5  # the field rotates near transit
    cube -= np.median(cube, axis=(1, 2), keepdims=True)
    derot = vip.preproc.cube_derotate(cube, angles, imlib="vip-fft")
    image = np.median(derot, axis=0)
    theta = np.deg2rad(pa + 90.0)  # VIP's angle: counter-clockwise from +x, PA from north (+y)
    r = sep_lod * summary["lambda_over_d_px"]
    c = 64
    expected = (c + r * np.sin(theta), c + r * np.cos(theta))  # (y, x)
    yy, xx = np.mgrid[:128, :128]
    far = np.hypot(yy - c, xx - c) > 2 * summary["lambda_over_d_px"]
    peak = np.unravel_index(np.argmax(np.where(far, image, -np.inf)), image.shape)
    assert np.hypot(peak[0] - expected[0], peak[1] - expected[1]) < 2.0


def test_observe_needs_a_predictor_and_an_integrator_first(tmp_path):
    with pytest.raises(ConfigError, match="predictor"):
        observe(config_from_dict(tiny_dict()), tmp_path)
    cfg = tiny_observation(controller={"kind": "eof"})
    with pytest.raises(ConfigError, match="integrator"):
        observe(cfg, tmp_path)


def test_internal_source_gives_raw_noise_curves(tmp_path):
    """Daytime: no field rotation, so the pipelines report the raw noise curves (no ADI)."""
    from pipelines.report import build_report

    cfg = tiny_observation(observation={"field_rotation": False}, atmosphere={"mode": "dm"}, science=GEOMETRY_ONLY)
    observe(cfg, tmp_path)
    assert np.ptp(fits.getdata(tmp_path / "integrator" / "angles.fits")) == 0
    report = build_report(tmp_path)
    csv = (tmp_path / "report" / "contrast.csv").read_text().splitlines()
    assert len(csv) > 3
    assert report["rotation_deg"] == [0.0, 0.0]


@pytest.mark.parametrize("ho_gain", [0.4, 0.0])
def test_the_reference_slopes_encode_the_controlled_part_of_the_ncpa(ho_gain):
    """The WFS-path reference is minus the NCPA's projection on the controlled modes of the
    reference system: no larger than the NCPA (measured 98 um for 50 nm with the old pinv(M2C)
    projection), and it leaves less NCPA in the science path than there was (measured: of 49.5 nm,
    30.6 nm stay with the 300 modes of HO gain 0.4, 37.7 nm with the 64 LO modes of HO gain 0;
    the power-law NCPA has power beyond the DM's reach)."""
    from e2e.observation import reference_opd
    from e2e.rng import rng_for
    from e2e.science import ScienceCamera
    from e2e.system import build_system

    cfg = config_from_dict({"controller": {"ho_gain": ho_gain}})
    system = build_system(cfg)
    camera = ScienceCamera.from_config(cfg.science, cfg.target, system.grid, system.aperture, rng_for(cfg.seed, "science"))
    ref = reference_opd(cfg, system, camera)
    sup, w = system.support, system.weights
    rms = lambda opd: np.sqrt(w @ (opd[sup] - w @ opd[sup]) ** 2)
    ncpa = np.asarray(camera.ncpa_opd).ravel()
    assert rms(ncpa) == pytest.approx(cfg.science.ncpa_rms_nm * 1e-9, rel=0.3)
    assert rms(ref) <= rms(ncpa)
    assert rms(ncpa + ref) < (0.7 if ho_gain > 0 else 0.85) * rms(ncpa)


def _science_frames(obs, n_frames):
    """The next ``n_frames`` integrator science frames of an Observation, as written (one half:
    with ``frame_statistics = "exposure"`` its probe first, the frames composed at its end), and
    their parallactic angles."""
    from e2e.dataset_files import Half
    from e2e.telemetry import Telemetry

    frames = []

    class Cube:
        def write(self, frame):
            frames.append(np.array(frame, dtype=float))

    n_ao = obs.frames.schedule.ao_frames
    half = obs.frames.start_half(obs.state, Half("integrator", n_frames, Cube(),
                                                 Telemetry(n_frames * n_ao, obs.system.dm.num_actuators, False, 1, {})))
    for _ in range(n_frames):
        obs.frames.science_frame(obs.state, half)
    for frame in obs.frames.held_frames(obs.state, half):
        half.cube.write(frame)
    return np.array(frames), half.angles


def test_a_fork_holds_every_random_state_of_the_sky(tmp_path):
    """The paired protocol forks the state after training: the frame made from the fork must be
    the frame made without it, bit for bit (turbulence, loop, WFS photon noise, quasi-statics,
    detector noise, sky clock); the frame after it differs (the sky moves on)."""
    from e2e.observation import Observation

    cfg = tiny_observation(observation={"protocol": "paired"}, science={"frame_statistics": "segments"})
    obs = Observation(cfg, tmp_path)
    obs.train()
    fork = obs.fork()
    (first, second), (pa, _) = _science_frames(obs, 2)
    obs.state = fork
    (again,), (pa_again,) = _science_frames(obs, 1)
    np.testing.assert_array_equal(again, first)
    assert pa_again == pa
    assert not np.array_equal(second, first)


def test_a_fork_holds_every_random_state_of_the_exposure_frames(tmp_path):
    """The same with frames composed at the half's end (frame_statistics = exposure, the
    default): the probe, the held snapshots and the noise of two frames made from the fork are
    those made without it, bit for bit."""
    from e2e.observation import Observation

    # the shortest probe the config allows: what is forked, not what the probe measures, is tested
    obs = Observation(tiny_observation(observation={"protocol": "paired"}, science={"speckle_probe_frames": 64}),
                      tmp_path)
    assert obs.frames.exposure
    obs.train()
    fork = obs.fork()
    frames, angles = _science_frames(obs, 2)
    obs.state = fork
    again, angles_again = _science_frames(obs, 2)
    np.testing.assert_array_equal(again, frames)
    assert angles_again == angles
    assert not np.array_equal(frames[0], frames[1])


@pytest.fixture(scope="module")
def paired(tiny_paired_dataset):
    return tiny_paired_dataset


def test_paired_halves_see_the_same_sky(paired):
    """Same parallactic angles and sky times, same seeing, different controllers (the
    predictor's residual differs); the summary says which protocol ran."""
    out, summary = paired
    assert summary["protocol"] == "paired"
    ang = [fits.getdata(out / h / "angles.fits") for h in ("integrator", "predictor")]
    np.testing.assert_array_equal(ang[0], ang[1])
    streams = [fits.getdata(out / h / "telemetry.fits", "STREAMS") for h in ("integrator", "predictor")]
    np.testing.assert_array_equal(streams[0]["time_s"], streams[1]["time_s"])
    np.testing.assert_array_equal(streams[0]["seeing_arcsec"], streams[1]["seeing_arcsec"])
    assert not np.array_equal(streams[0]["cl_full_nm"], streams[1]["cl_full_nm"])
    assert not streams[0]["predictor_on"].any() and streams[1]["predictor_on"].all()
    # each half's AO clock jumps to the same segments, the dropped frame's included
    segments = (3 + 1) * summary["segments_per_science_frame"]
    assert summary["ao_jumps"] == {"integrator": segments, "predictor": segments}


def _integrator_frames(tmp_path, n_frames, evolution="slow", **science):
    """``n_frames`` integrator science frames of a tiny coronagraphic system, as written."""
    from e2e.observation import Observation

    cfg = tiny_observation(science={"itime_s": 0.2, "coadds": 10, "readout_px": 16, "subarray_px": 64,
                                    "snapshot_every": 10, **science},
                           atmosphere={"wind_speed_scale": 1.0, "evolution": evolution})
    obs = Observation(cfg, tmp_path)
    obs.frames.run_ao(obs.state, obs.settle_frames)
    return _science_frames(obs, n_frames)[0], obs


def _annulus_stats(frames, obs, lo_lod=2.0, hi_lod=6.0):
    r, _ = radius_lod(obs.state.camera)
    ring = (r >= lo_lod) & (r <= hi_lod)
    return frames.var(axis=0, ddof=1)[ring].mean(), frames.mean(axis=0)[ring].mean()


@pytest.mark.slow
def test_segmented_frames_have_the_statistics_of_the_exact_mode_on_the_wind_matched_sky(tmp_path):
    """2 s frames (10 x 0.2 s coadds) of the tiny system at 2-6 lambda/D: simulated exactly
    (2000 AO frames each) and as 10 segments of 20 frames 0.2 s apart (200 AO frames and 10
    burn-ins each). The mean halo agrees within 10 % (measured 0.1 %) and the frame-to-frame
    variance per pixel within 10 % (measured -1.6 % +- 4.8 %, the error a jackknife over four
    blocks of the 72 frames; 24 frames gave -0.5 % +- 17 %, too few to test 10 %). An exact
    2 s frame averages ~13 speckle realisations (they decorrelate in ~0.15 s here), the 10
    segments 10, which 72 frames cannot tell apart. One contiguous segment of 200 frames, the old
    way at the same cost, averages 1-2: its variance is 2.5x the exact mode's (asserted > 1.5x,
    on 24 frames), so the test tells the two apart.

    Measured on the sky of earlier versions (the wind-matched AR(1)), on which the segmentation was
    validated; on the default slow sky the segmented frames' variance is 1.26x the exact mode's
    (1.27x with the Zernike calibration): there the integrator removes the slowly boiling share,
    so more of the frame's speckle variance comes from the fast speckles (frozen flow and the
    turbulence beyond the DM) that 10 segments of 20 frames under-average. Issue 19 (frames with
    the speckle statistics of their whole exposure) removes that bias. On the wind-matched sky it
    passes with the KL calibration and the exact screen shifts too."""
    sky, seg_only = "wind_matched_ar1", {"frame_statistics": "segments"}
    exact, obs = _integrator_frames(tmp_path / "exact", 72, sky, ao_seconds_per_frame=2.0, segments_per_frame=1)
    seg, _ = _integrator_frames(tmp_path / "seg", 72, sky, ao_seconds_per_frame=0.2, segments_per_frame=10,
                                burn_in_frames=10, **seg_only)
    one, _ = _integrator_frames(tmp_path / "one", 24, sky, ao_seconds_per_frame=0.2, segments_per_frame=1,
                                **seg_only)
    var_exact, halo_exact = _annulus_stats(exact, obs)
    var_seg, halo_seg = _annulus_stats(seg, obs)
    var_one, _ = _annulus_stats(one, obs)
    assert halo_seg / halo_exact == pytest.approx(1.0, abs=0.10)
    assert var_seg / var_exact == pytest.approx(1.0, abs=0.10)
    assert var_one / var_exact > 1.5


@pytest.mark.slow
def test_exposure_frames_have_the_statistics_of_the_exact_mode(tmp_path):
    """The default sky (translating, boiling), 2 s frames of the tiny integrator at 2-6 lambda/D,
    72 each: exact (2000 AO frames a frame) against 10 segments of 20 frames composed with the
    fluctuation of the whole exposure (frame_statistics = exposure, the realisations measured on
    the 2 s probe: lifetime 32 ms at 3 lambda/D, 11 realisations simulated, 32 in the exposure).
    Mean halo within 10 % (measured 1.000) and per-pixel frame-to-frame variance within 15 %
    (measured 0.893 +- 0.026, jackknife over 4 interleaved quarters; an 8 s probe gives 0.918 +-
    0.036: the probe misses a weak tail of correlation beyond ~0.2 s, which a 2 s exposure of
    60 lifetimes feels; on the quickstart's 27 s frames the same comparison gives 0.95-0.96,
    bench/realisations.py). The same segments taken as they are (frame_statistics = segments)
    hold 1.9x the exact variance; the test asserts them outside 20 %, so it tells the two apart."""
    schedule = dict(ao_seconds_per_frame=0.2, segments_per_frame=10, burn_in_frames=10)
    exact, obs = _integrator_frames(tmp_path / "exact", 72, "translating", ao_seconds_per_frame=2.0,
                                    segments_per_frame=1)
    expo, obs_e = _integrator_frames(tmp_path / "expo", 72, "translating", **schedule)
    seg, _ = _integrator_frames(tmp_path / "seg", 72, "translating", frame_statistics="segments", **schedule)
    var_exact, halo_exact = _annulus_stats(exact, obs)
    var_expo, halo_expo = _annulus_stats(expo, obs)
    var_seg, _ = _annulus_stats(seg, obs)
    assert obs_e.frames.speckle["integrator"]["realisations_frame_3lod"] < obs_e.frames.speckle["integrator"]["realisations_exposure_3lod"]
    assert halo_expo / halo_exact == pytest.approx(1.0, abs=0.10)
    assert var_expo / var_exact == pytest.approx(1.0, abs=0.15)
    assert abs(var_seg / var_exact - 1.0) > 0.2


@pytest.mark.parametrize("calibrated", [True, False])
def test_an_observation_passes_the_ncpa_reference_to_its_loop_in_a_new_system(tmp_path, calibrated):
    """The NCPA reference is passed (AOSystem.with_reference), not patched into a shared
    calibration: with ``ncpa_calibrated`` the loop's system has S_ref = the slopes of minus the
    NCPA's controlled part and the calibration keeps the flat one; without, S_ref is flat."""
    from e2e.observation import Observation, reference_opd

    obs = Observation(tiny_observation(science={"ncpa_calibrated": calibrated}), tmp_path)
    system, flat = obs.system, obs.system.calibration.s_ref
    assert obs.state.loop.system is system
    expected = system.wfs.measure(reference_opd(obs.cfg, system, obs.state.camera).reshape(system.n, system.n))
    assert np.array_equal(system.s_ref, expected)
    assert (np.abs(system.s_ref - flat).max() > 1e-3) == calibrated


@pytest.mark.parametrize("protocol, statistics", [("paired", "exposure"), ("sequential", "exposure"),
                                                  ("sequential", "segments")])
def test_the_progress_total_is_every_ao_frame_the_dataset_runs(tmp_path, protocol, statistics, tiny_dataset,
                                                               tiny_paired_dataset):
    """One total for ``pwfc observe`` and ``pwfc run`` (``total_ao_frames``): the AO frames a
    dataset runs, counted by its progress calls (training, probes, drop frames once per half in
    the paired protocol and once in the sequential one, burn-ins). The session's datasets are the
    first two cases (exposure frames, the default)."""
    from conftest import PROGRESS_FRAMES
    from e2e.observation import total_ao_frames

    cfg = tiny_observation(observation={"protocol": protocol}, science={"frame_statistics": statistics})
    if statistics == "exposure":
        counted = PROGRESS_FRAMES["tiny_paired" if protocol == "paired" else "tiny_sequential"]
    else:
        calls = []
        observe(cfg, tmp_path, progress=calls.append)
        counted = sum(calls)
    assert counted == total_ao_frames(cfg)
