"""Configs are validated at load time: bad input gives exit status 2, one line, no traceback,
and nothing written."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import tiny_dict, to_toml
from e2e.config import ConfigError, config_from_dict, load_config
from e2e.config.base import apply_overrides, parse_override

ROOT = Path(__file__).resolve().parents[1]


def run_pwfc(*args, cwd=None):
    """``pwfc ARGS`` in this process (``e2e.cli.main``), as a finished command: its exit status,
    stdout and stderr (a subprocess per call cost ~2 s of imports each)."""
    import contextlib
    import io
    import os

    from e2e.cli import main

    out, err, here = io.StringIO(), io.StringIO(), os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as stop:  # argparse's usage errors
                code = stop.code if isinstance(stop.code, int) else 1
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def run_pwfc_process(*args, cwd=None):
    """``pwfc ARGS`` as its own process: the entry point as a user's shell runs it."""
    return subprocess.run([sys.executable, "-m", "e2e.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


BAD_CONFIGS = {
    "negative r0": "[atmosphere]\nr0_m = -0.1\n",
    "string for a gain": "[controller]\ngain = \"0.4\"\n",
    "unknown key": "[controller]\ngian = 0.4\n",
    "unknown section": "[telescop]\npupil_pixels = 80\n",
    "list for a number": "[wfs]\nframe_rate_hz = [1000, 2000]\n",
    "broken toml": "[atmosphere\nr0_m = 0.2\n",
    "leak above 1": "[controller]\nleak = 1.5\n",
    "bad enum": "[atmosphere]\nmode = \"lab\"\n",
    "pupil not multiple of wfs": "[telescope]\npupil_pixels = 50\n",
    "more modes than calibrated": "[controller]\nnum_modes = 400\n",
    "bad r0 series": "[atmosphere]\nr0_m = [[0.0, 0.2], [1.0]]\n",
    "vibration lengths": "[vibration]\nfrequency_hz = [60.0, 80.0]\namplitude_mas = [5.0]\n",
    "float for an int": "[telescope]\npupil_pixels = 80.5\n",
    "even spatial order": "[controller]\nspatial_order = 2\n",
    "guide star disagrees": "[wfs]\nguide_star_mag_h = 5.0\n[target]\nmag_h = 7.0\n",
    "infinite number": "[controller]\nretrain_every_s = inf\n",
    "nan r0": "[atmosphere]\nr0_m = nan\n",
    "nan wind direction": "[atmosphere]\nwind_direction_deg = [nan]\n",
    "frozen fraction above 1": "[atmosphere]\nfrozen_fraction = 1.5\n",
    "underdetermined EOF": "[predictor]\nkind = \"eof\"\ntraining_frames = 2000\n",
}


@pytest.mark.parametrize("name", sorted(BAD_CONFIGS))
def test_bad_config_exits_2_with_one_line(name, tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(BAD_CONFIGS[name])
    out = tmp_path / "out"
    proc = run_pwfc("simulate", str(cfg), "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pwfc: error:"), proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_missing_file_and_directory(tmp_path):
    for target in (tmp_path / "nope.toml", tmp_path):
        proc = run_pwfc("validate", str(target))
        assert proc.returncode == 2
        assert len(proc.stderr.strip().splitlines()) == 1


def test_error_names_the_field():
    with pytest.raises(ConfigError, match=r"atmosphere\.r0_m"):
        config_from_dict({"atmosphere": {"r0_m": -1.0}})
    with pytest.raises(ConfigError, match=r"unknown key 'controller\.gian'"):
        config_from_dict({"controller": {"gian": 0.4}})
    with pytest.raises(ConfigError, match=r"controller\.gain"):
        config_from_dict({"controller": {"gain": "0.4"}})


def test_overrides_are_typed_toml_values():
    assert parse_override("controller.gain=0.3") == (["controller", "gain"], 0.3)
    assert parse_override("atmosphere.mode=dm") == (["atmosphere", "mode"], "dm")
    assert parse_override("vibration.frequency_hz=[60.0]") == (["vibration", "frequency_hz"], [60.0])
    cfg = config_from_dict({}, overrides=["controller.gain=0.3", "seed=7", "atmosphere.wind_direction_deg=45"])
    assert cfg.controller.gain == 0.3 and cfg.seed == 7 and cfg.atmosphere.wind_direction_deg == 45
    with pytest.raises(ConfigError, match="section.key=value"):
        apply_overrides({}, ["nokey"])
    with pytest.raises(ConfigError, match=r"controller\.gain"):
        config_from_dict({}, overrides=["controller.gain=fast"])


def test_reference_config_is_valid_and_holds_every_default():
    """configs/keck_pywfs.toml writes out the code's defaults (one source of truth)."""
    cfg = load_config(ROOT / "configs" / "keck_pywfs.toml")
    defaults = config_from_dict({})
    ref = cfg.model_dump(exclude={"predictor"})
    dflt = defaults.model_dump(exclude={"predictor"})
    assert ref == dflt
    assert cfg.predictor is not None and cfg.predictor.kind == "eof"


def test_validate_command(tmp_path):
    """Through the real entry point (its own process): the exit status and the one line."""
    proc = run_pwfc_process("validate", str(ROOT / "configs" / "keck_pywfs.toml"))
    assert proc.returncode == 0 and "valid" in proc.stdout
    proc = run_pwfc_process("validate", str(ROOT / "configs" / "keck_pywfs.toml"), "--set", "controller.gain=-1")
    assert proc.returncode == 2 and "controller.gain" in proc.stderr and "Traceback" not in proc.stderr


def test_simulate_writes_telemetry_and_summary(tmp_path):
    import tomllib  # noqa: F401  (the config is written as TOML below)

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(to_toml(tiny_dict(loop={"seconds": 0.05})))
    out = tmp_path / "run"
    proc = run_pwfc("simulate", str(cfg), "--out", str(out), "--set", "controller.gain=0.3")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    for key in ("cl_filt_nm_median", "cl_full_nm_median", "residual_nm_median", "strehl_h_median",
                "frames_per_second", "n_frames"):
        assert key in summary
    assert summary["n_frames"] == 50
    assert (out / "telemetry.fits").stat().st_size > 0
    assert "CL_filt" in proc.stdout
    assert not list(out.glob(".*.tmp"))


def test_unstable_gain_exits_2_and_writes_nothing(tmp_path):
    """g = 3.5, gain margin 0.41: the loop runs away (at 2.5-3 it is unstable too but the PyWFS's
    saturation can hold it in a limit cycle below the divergence threshold: tests/test_loop.py)."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(to_toml(tiny_dict(controller={"gain": 3.5}, loop={"seconds": 1.5, "divergence_frames": 100})))
    out = tmp_path / "run"
    proc = run_pwfc("simulate", str(cfg), "--out", str(out))
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if not line.startswith("pwfc: warning:")]
    assert len(errors) == 1 and "diverged" in errors[0]
    assert not out.exists()


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_is_valid(path):
    import tomllib

    from e2e.config.campaign import load_campaign

    if "dataset" in tomllib.loads(path.read_text()):
        campaign = load_campaign(path)
        assert campaign.datasets and all(d.config.predictor is not None for d in campaign.datasets)
    else:
        load_config(path)


def test_validate_accepts_every_campaign_that_run_accepts():
    proc = run_pwfc("validate", str(ROOT / "configs" / "quickstart.toml"))
    assert proc.returncode == 0 and "valid campaign of 1 dataset (servo_lag)" in proc.stdout, proc.stderr
    proc = run_pwfc("validate", str(ROOT / "configs" / "quickstart.toml"), "--set", "predictor.mixing=2")
    assert proc.returncode == 2 and "predictor.mixing" in proc.stderr


def test_undersampled_modulation_and_short_eof_training_warn(tmp_path):
    proc = run_pwfc("validate", str(ROOT / "configs" / "keck_pywfs.toml"), "--set", "wfs.modulation_steps=12")
    assert proc.returncode == 0 and "pwfc: warning: wfs.modulation_steps = 12 undersamples" in proc.stderr
    proc = run_pwfc("validate", str(ROOT / "configs" / "keck_pywfs.toml"))
    assert proc.returncode == 0 and "warning" not in proc.stderr  # the reference system is fit for science
    proc = run_pwfc("validate", str(ROOT / "configs" / "keck_pywfs.toml"), "--set", "predictor.training_frames=20000")
    assert proc.returncode == 0 and "fewer than 10 frames per EOF regressor (3490)" in proc.stderr


def test_an_underdetermined_eof_is_refused_at_load_time():
    """Order 10 on 349 actuators is 3490 regressors: 2000 training frames cannot fit Eq. 4 (the
    issue measured the loop going from Strehl 0.78 to 0.29 with it)."""
    with pytest.raises(ConfigError, match=r"predictor.training_frames \(2000\) must exceed the EOF's 3490 regressors"):
        config_from_dict({"predictor": {"kind": "eof", "order": 10, "training_frames": 2000}})
    with pytest.raises(ConfigError, match=r"controller.training_frames \(80\) must exceed the EOF's 90 regressors"):
        config_from_dict({"controller": {"kind": "eof", "order": 10, "spatial_order": 3, "training_frames": 80}})
    config_from_dict({"predictor": {"kind": "eof", "order": 10, "training_frames": 3491}})  # determined: allowed
    config_from_dict({"predictor": {"kind": "rlmmse", "order": 10, "training_frames": 2000}})  # recursive: its own ridge


@pytest.mark.parametrize("seconds", ["nan", "inf", "0", "-1", "1e9"])
def test_simulate_refuses_bad_seconds_before_any_work(seconds, tmp_path):
    out = tmp_path / "run"
    proc = run_pwfc("simulate", str(ROOT / "configs" / "keck_pywfs.toml"), "--out", str(out), "--seconds", seconds)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert "--seconds" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()


def test_simulate_checks_its_output_folder_before_the_run(tmp_path):
    """A long run (1000 s) with an --out that is a file stops at once, not after the run."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out in (blocker, blocker / "sub"):
        proc = run_pwfc("simulate", str(ROOT / "configs" / "keck_pywfs.toml"), "--out", str(out), "--seconds", "1000")
        assert proc.returncode == 2 and ("--out" in proc.stderr or "cannot create" in proc.stderr), proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
    assert blocker.read_text() == "x"


def test_a_corrupt_calibration_cache_is_recomputed(tmp_path, monkeypatch):
    """A truncated cache file (a killed write, a full disk) is not a crash: it is recalibrated."""
    from e2e.calibration import cache_dir
    from e2e.system import build_system

    cfg = config_from_dict(tiny_dict())
    key = build_system(cfg).calibration.key
    path = cache_dir() / f"calibration-{key}.npz"
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 3])
    again = build_system(cfg)
    assert again.calibration.key == key and again.calibration.im.shape[1] == 40


@pytest.mark.parametrize("section, extra, match", [
    ("controller", {"order": 3}, r"controller\.order is a key of eof and rlmmse, not of controller\.kind = \"integrator\""),
    ("predictor", {"kind": "eof", "forgetting": 0.9}, r"predictor\.forgetting is a key of rlmmse, not of predictor\.kind = \"eof\""),
    ("predictor", {"kind": "rlmmse", "alpha": 1.0}, r"RLMMSE's initial ridge is predictor\.delta"),
    ("predictor", {"kind": "eof", "delta": 1.0}, r"EOF's ridge is predictor\.alpha"),
    ("predictor", {"gain": 0.3}, r"predictor\.kind is missing: it must be \"eof\" or \"rlmmse\""),
    ("predictor", {"kind": "integrator"}, r"predictor\.kind = 'integrator' is invalid"),
])
def test_a_controller_section_takes_its_own_kinds_keys_only(section, extra, match):
    """A config per controller (discriminated on kind): a key of another kind, a [predictor]
    without a kind or that is the integrator (it would never train, so observe never swapped),
    each one sentence naming the key."""
    data = {section: extra} if section == "controller" else {"predictor": extra}
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_switching_a_kind_with_set_drops_the_old_kinds_keys():
    """`--set predictor.kind=rlmmse` on the reference config (written for EOF, with its alpha and
    retrain_every_s) gives an RLMMSE predictor with the file's shared keys and its own defaults;
    a key the overrides give is kept, and checked."""
    from e2e.config import RLMMSEConfig

    cfg = load_config(ROOT / "configs" / "keck_pywfs.toml", ["predictor.kind=rlmmse", "predictor.delta=2.0"])
    assert isinstance(cfg.predictor, RLMMSEConfig) and cfg.predictor.delta == 2.0 and cfg.predictor.order == 10
    with pytest.raises(ConfigError, match=r"predictor\.alpha is a key of eof"):
        load_config(ROOT / "configs" / "keck_pywfs.toml", ["predictor.kind=rlmmse", "predictor.alpha=2.0"])
