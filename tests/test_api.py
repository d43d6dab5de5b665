"""The Python API (e2e.load_config, e2e.simulate, e2e.observe, pipelines.contrast_gain): the same
answers as the CLI's paths, and the same one-sentence errors."""
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import welch

import e2e
import pipelines
from conftest import GEOMETRY_ONLY, TINY, tiny_observation
from e2e.config import ConfigError, config_from_dict

ROOT = Path(__file__).resolve().parents[1]


def test_load_config_takes_dotted_settings_as_set_does():
    path = ROOT / "configs" / "keck_pywfs.toml"
    by_setting = e2e.load_config(path, **{"atmosphere.r0_m": 0.15, "controller.gain": 0.4})
    by_text = e2e.load_config(path, ["atmosphere.r0_m=0.15", "controller.gain=0.4"])
    assert by_setting == by_text and by_setting.atmosphere.r0_m == 0.15
    with pytest.raises(ConfigError, match=r"atmosphere.r0_m = nan is invalid"):
        e2e.load_config(path, **{"atmosphere.r0_m": float("nan")})
    with pytest.raises(ConfigError, match=r"setting 'seed.x' is invalid: 'seed' is not a section"):
        e2e.load_config(path, **{"seed.x": 1})


@pytest.fixture(scope="module")
def run():
    cfg = config_from_dict({**TINY, "predictor": {"kind": "eof", "order": 2, "training_frames": 200,
                                                  "num_modes": 30}})
    return e2e.simulate(cfg, seconds=0.6, predictor=True)


def test_simulate_returns_telemetry_summary_and_psds(run):
    """The PSD of CL_FILT is scipy's Welch PSD of the settled integrator frames in nm of OPD
    (0.6 um/V), the mean over actuators; the parts split the settled frames."""
    assert run.summary["switch_frame"] is not None and "ratios" in run.summary
    with pytest.raises(ConfigError, match="part must be"):
        run.part("both")
    keep = run.part("integrator")
    f, psd = run.psd("CL_FILT", part="integrator", nperseg=64)
    assert f[-1] == pytest.approx(run.frame_rate_hz / 2) and np.all(psd >= 0)
    nm = run.telemetry.vectors["CL_FILT"][keep] * run.volts_to_opd_um * 1e3
    _, expected = welch(nm, fs=1000.0, nperseg=64, axis=0)
    np.testing.assert_allclose(psd, expected.mean(axis=1), rtol=1e-5)
    # each part drops its own first settle_frames, as the summary's statistics do
    assert run.part("predictor").sum() + keep.sum() + 2 * run.summary["settle_frames"] == len(run.scalars["time_s"])
    assert run.part("integrator").sum() + run.summary["settle_frames"] == run.summary["switch_frame"]
    with pytest.raises(ConfigError, match="stream must be one of"):
        run.psd("WFS")
    with pytest.raises(ConfigError, match="seconds = nan is invalid"):
        e2e.simulate(config_from_dict(TINY), seconds=float("nan"))


def test_contrast_gain_of_a_dataset_is_the_report_s(tmp_path):
    """``pipelines.contrast_gain`` gives the report's gain, and that gain is the curves' own."""
    out = tmp_path / "obs"
    # near the zenith (17 deg of rotation per half): at the tiny config's 4.5 deg the companions at
    # 3 lambda/D are all self-subtracted (throughput 0 to 1e-3) and the gain there can be NaN
    e2e.observe(tiny_observation(target={"dec_deg": 21.0}, science=GEOMETRY_ONLY), out)
    settings = {"nbranch": 1, "fc_iterations": 1}
    pair = pipelines.contrast_gain(out, **settings)
    report = pipelines.build_report(out, tmp_path / "report", **settings)
    assert pair.gain_3lod == pytest.approx(report["contrast_gain_3lod"], rel=1e-12, nan_ok=True)
    # and what it is, from the two curves: their Student-t contrasts' ratio, ln of it interpolated
    # linearly to 3 lambda/D
    ratio = pair.integrator.contrast_student / pair.predictor.contrast_student
    np.testing.assert_allclose(pair.gain, ratio, rtol=1e-12)
    sep_lod, ok = pair.integrator.sep_px / pair.integrator.lod_px, np.isfinite(np.log(ratio))
    assert pair.gain_3lod == pytest.approx(np.exp(np.interp(3.0, sep_lod[ok], np.log(ratio[ok]))), rel=1e-9)
    lo, hi = pair.gain_3lod_estimate.interval(0.68)  # ln gain
    assert np.exp(lo) < pair.gain_3lod < np.exp(hi)


def test_validate_is_pwfc_validate(capsys):
    """``e2e.validate`` gives what ``pwfc validate`` prints: the warnings (returned, not printed) and
    the one line; a campaign's dataset names; a bad value one sentence."""
    from e2e.cli import main

    path = ROOT / "configs" / "keck_pywfs.toml"
    checked = e2e.validate(path, ["wfs.modulation_steps=12"])
    assert not checked.campaign and any("modulation_steps = 12 undersamples" in w for w in checked.warnings)
    assert main(["validate", str(path), "--set", "wfs.modulation_steps=12"]) == 0
    printed = capsys.readouterr()
    assert printed.out.strip() == checked.describe()
    assert [line for line in printed.err.splitlines()] == [f"pwfc: warning: {w}" for w in checked.warnings]
    campaign = e2e.validate(ROOT / "configs" / "quickstart.toml")
    assert campaign.campaign and campaign.names == ["servo_lag"] and len(campaign.configs) == 1
    with pytest.raises(ConfigError, match="controller.gain"):
        e2e.validate(path, **{"controller.gain": -1.0})


def test_run_campaign_warns_as_pwfc_run_and_checks_its_folder_first(tmp_path):
    """The config warnings ``pwfc run`` prints come as UserWarning; an output path pwfc may not
    write into stops it before any work (here a file of the user's), which stays as it was."""
    from e2e.errors import FolderError

    mine = tmp_path / "mine.txt"
    mine.write_text("not pwfc's")
    with pytest.warns(UserWarning, match="modulation_steps = 12"), pytest.raises(FolderError):
        e2e.run_campaign(ROOT / "configs" / "quickstart.toml", mine, workers=1, overrides=["wfs.modulation_steps=12"])
    assert mine.read_text() == "not pwfc's"


def test_simulate_into_a_folder_writes_what_pwfc_simulate_writes(tmp_path, capsys):
    """The CLI is a thin wrapper: e2e.simulate(out=..., aot=...) and ``pwfc simulate --out
    --aot`` write the same files (telemetry bit for bit), listed by the folder's manifest; the
    API refuses a user folder and a bad AOT name before the run, in its own spelling."""
    import json

    from astropy.io import fits

    from e2e.cli import main
    from e2e.errors import FolderError

    cfg = config_from_dict(TINY)
    e2e.simulate(cfg, seconds=0.1, out=tmp_path / "api", aot="run.fits")
    config = tmp_path / "tiny.toml"
    from conftest import to_toml
    config.write_text(to_toml(TINY))
    assert main(["simulate", str(config), "--out", str(tmp_path / "cli"), "--seconds", "0.1", "--aot", "run.fits"]) == 0
    capsys.readouterr()
    for side in ("api", "cli"):
        listed = json.loads((tmp_path / side / "manifest.json").read_text())["files"]
        assert listed == ["manifest.json", "run.fits", "summary.json", "telemetry.fits"]
    with fits.open(tmp_path / "api" / "telemetry.fits") as a, fits.open(tmp_path / "cli" / "telemetry.fits") as b:
        for name in ("CL_FILT", "POL", "DM"):
            np.testing.assert_array_equal(a[name].data, b[name].data)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(FolderError):
        e2e.simulate(cfg, seconds=0.1, out=mine)
    with pytest.raises(ConfigError, match=r"aot = 'run.npy' is invalid"):
        e2e.simulate(cfg, seconds=0.1, out=tmp_path / "new", aot="run.npy")
    assert not (tmp_path / "new").exists() and (mine / "notes.txt").read_text() == "mine"
