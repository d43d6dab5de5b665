"""`pwfc run`: campaign configs, Dask scale-out, reproducibility, resume, lock, failures."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from e2e.config import ConfigError
from e2e.config.campaign import load_campaign

BASE = """
seed = 5
[telescope]
pupil_pixels = 32
[wfs]
pixels_across_pupil = 16
[dm]
actuators_across = 9
pitch_m = 1.3066666
[calibration]
calibrated_modes = 40
[controller]
num_modes = 30
[predictor]
kind = "eof"
order = 2
training_frames = 200
gain = 0.3
num_modes = 30
ho_gain = 0.0
[observation]
frames_per_controller = 3
drop_frames = 1
[science]
subarray_px = 128
ao_seconds_per_frame = 0.05
[target]
dec_deg = 25.0
hour_angle_start_h = -0.05
"""
TWO = BASE + """
[[dataset]]
name = "a"
[dataset.predictor]
mixing = 0.5

[[dataset]]
name = "b"
frames_per_controller = 4
[dataset.predictor]
mixing = 0.3
[dataset.atmosphere]
wind_speed_scale = 1.5
"""


def write(tmp_path, text, name="campaign.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def pwfc(*args, **kw):
    return subprocess.run([sys.executable, "-m", "e2e.cli", *args], capture_output=True, text=True, timeout=900, **kw)


def test_campaign_config_merges_and_validates(tmp_path):
    camp = load_campaign(write(tmp_path, TWO))
    a, b = camp.datasets
    assert a.config.predictor.mixing == 0.5 and b.config.predictor.mixing == 0.3
    assert b.config.observation.frames_per_controller == 4 and a.config.observation.frames_per_controller == 3
    assert b.config.atmosphere.wind_speed_scale == 1.5 and a.config.atmosphere.wind_speed_scale == 1.0
    assert a.config.seed != b.config.seed  # each dataset its own seed, from the campaign's
    assert load_campaign(write(tmp_path, TWO, "again.toml")).datasets[1].config.seed == b.config.seed


@pytest.mark.parametrize("text, match", [
    (BASE, "at least one"),
    (BASE + '[[dataset]]\nname = "a"\nfoo = 1\n', r"dataset\[0\] 'a': unknown key 'foo'"),
    (BASE + '[[dataset]]\nname = "a"\n[[dataset]]\nname = "a"\n', "used by another"),
    (BASE + '[[dataset]]\nname = "a"\n[dataset.predictor]\nmixing = 2.0\n', r"dataset\[0\] 'a'.*predictor\.mixing"),
    (BASE + '[[dataset]]\nname = "a b/c"\n', "name"),
])
def test_bad_campaign_configs(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_campaign(write(tmp_path, text))
    proc = pwfc("run", str(tmp_path / "campaign.toml"), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The same campaign with 1 and with 2 workers."""
    tmp = tmp_path_factory.mktemp("campaign")
    cfg = write(tmp, TWO)
    outs = {}
    for workers in (1, 2):
        out = tmp / f"w{workers}"
        t0 = time.perf_counter()
        proc = pwfc("run", str(cfg), "--out", str(out), "--workers", str(workers))
        assert proc.returncode == 0, proc.stderr[-3000:]
        outs[workers] = (out, time.perf_counter() - t0)
    return cfg, outs


@pytest.mark.slow
def test_outputs_of_a_campaign(two_runs):
    _, outs = two_runs
    out = outs[1][0]
    manifest = json.loads((out / "manifest.json").read_text())
    assert {d["status"] for d in manifest["datasets"].values()} == {"complete"}
    assert manifest["pwfc_version"] and manifest["packages"]["hcipy"] and manifest["campaign_seed"] == 5
    assert set(manifest["datasets"]["a"]["timings"]) == {"observe_s", "pipelines_s"}
    header = (out / "summary.csv").read_text().splitlines()[0].split(",")
    assert header == ["dataset", "protocol", "replicas", "filt_median_ratio", "filt_median_ratio_lo",
                      "filt_median_ratio_hi", "filt_std_ratio", "full_median_ratio", "full_std_ratio",
                      "ref_median_ratio", "ref_std_ratio", "contrast_gain_3lod", "contrast_gain_3lod_lo",
                      "contrast_gain_3lod_hi", "log_gain_3_7lod", "log_gain_3_7lod_lo", "log_gain_3_7lod_hi",
                      "frames_int", "frames_pred", "rotation_int_deg", "rotation_pred_deg",
                      "gain", "mixing", "ho_gain", "cutoff_lod", "order", "integrator_ho_gain", "integrator_cutoff_lod",
                      "sweep_key", "sweep_value"]
    row = dict(zip(header, (out / "summary.csv").read_text().splitlines()[1].split(",")))
    assert row["frames_int"] == row["frames_pred"] and float(row["rotation_int_deg"]) > 0  # like with like
    for stem in ("contrast_curves", "contrast_gains", "rms_histograms", "rms_timeseries", "psd"):
        assert (out / f"{stem}.png").stat().st_size > 0 and (out / f"{stem}.pdf").stat().st_size > 0
    for name in ("a", "b"):
        d = out / name
        assert (d / "contrast.csv").read_text().splitlines()[0] == \
            "sep_lod,sep_arcsec,noise_integrator,noise_predictor,contrast_integrator,contrast_predictor,gain,gain_lo,gain_hi," \
            "gain_raw,flag_rotation,flag_throughput,frames_int,frames_pred,rotation_int_deg,rotation_pred_deg"
        for f in ("integrator/telemetry.fits", "predictor/telemetry.fits", "integrator/cube.fits",
                  "predictor/angles.fits", "psf.fits"):
            assert (d / f).exists(), f
    assert (out / "pwfc.log").read_text()
    assert not (out / ".work").exists() and not (out / ".lock").exists()


@pytest.mark.slow
def test_same_summary_whatever_the_number_of_workers(two_runs):
    """The same summary, and the same cubes and telemetry bit for bit, with 1 and 2 workers."""
    from astropy.io import fits

    _, outs = two_runs
    assert (outs[1][0] / "summary.csv").read_text() == (outs[2][0] / "summary.csv").read_text()
    files = sorted(p.relative_to(outs[1][0]) for p in outs[1][0].glob("*/*/*.fits"))
    assert any(p.name == "cube.fits" for p in files) and any(p.name == "telemetry.fits" for p in files)
    for rel in files:
        with fits.open(outs[1][0] / rel) as a, fits.open(outs[2][0] / rel) as b:
            for ha, hb in zip(a, b):
                if ha.data is None:
                    continue
                if isinstance(ha, fits.BinTableHDU):
                    for name in ha.columns.names:
                        np.testing.assert_array_equal(ha.data[name], hb.data[name], err_msg=f"{rel} {name}")
                else:
                    np.testing.assert_array_equal(ha.data, hb.data, err_msg=str(rel))


@pytest.mark.slow
def test_rerun_needs_resume_and_resume_skips_complete_datasets(two_runs):
    cfg, outs = two_runs
    out = outs[1][0]
    proc = pwfc("run", str(cfg), "--out", str(out))
    assert proc.returncode == 2 and "--resume" in proc.stderr
    stamp = (out / "a" / "dataset.json").stat().st_mtime_ns
    proc = pwfc("run", str(cfg), "--out", str(out), "--resume")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "a" / "dataset.json").stat().st_mtime_ns == stamp


def test_a_live_lock_keeps_a_second_run_out(tmp_path):
    cfg = write(tmp_path, TWO)
    out = tmp_path / "out"
    out.mkdir()
    import socket

    (out / ".lock").write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "since": "now"}))
    proc = pwfc("run", str(cfg), "--out", str(out))
    assert proc.returncode == 2 and "in use by another pwfc run" in proc.stderr
    assert not (out / "manifest.json").exists()


@pytest.mark.slow
def test_killed_run_loses_no_completed_dataset_and_resumes(tmp_path):
    cfg = write(tmp_path, TWO)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "e2e.cli", "run", str(cfg), "--out", str(out), "--workers", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 600
    try:
        while time.time() < deadline:
            try:
                m = json.loads((out / "manifest.json").read_text())
            except (OSError, ValueError):
                m = {}
            if any(d["status"] == "complete" for d in m.get("datasets", {}).values()):
                break
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    m = json.loads((out / "manifest.json").read_text())
    done = [n for n, d in m["datasets"].items() if d["status"] == "complete"]
    assert len(done) == 1
    stamp = (out / done[0] / "dataset.json").stat().st_mtime_ns
    other = "b" if done[0] == "a" else "a"
    assert not (out / other).exists()  # nothing half-written in place
    assert not [p for p in out.rglob("*.tmp") if ".work" not in p.parts]
    resumed = pwfc("run", str(cfg), "--out", str(out), "--resume", "--workers", "1")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    m = json.loads((out / "manifest.json").read_text())
    assert all(d["status"] == "complete" for d in m["datasets"].values())
    assert (out / done[0] / "dataset.json").stat().st_mtime_ns == stamp
    assert len((out / "summary.csv").read_text().strip().splitlines()) == 3


@pytest.mark.slow
def test_a_failing_dataset_is_reported_and_the_others_complete(tmp_path):
    text = TWO.replace('[dataset.predictor]\nmixing = 0.3', '[dataset.predictor]\nmixing = 1.0\ngain = 3.0\nlaw = "integral"')
    cfg = write(tmp_path, text)
    out = tmp_path / "out"
    proc = pwfc("run", str(cfg), "--out", str(out), "--workers", "2")
    assert proc.returncode == 1
    assert "failed runs: b" in proc.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert m["datasets"]["a"]["status"] == "complete" and m["datasets"]["b"]["status"] == "failed"
    assert "diverged" in m["datasets"]["b"]["error"]
    rows = (out / "summary.csv").read_text().strip().splitlines()
    assert len(rows) == 2 and rows[1].startswith("a,")


REPLICATED = BASE.replace("[observation]\n", "[observation]\nprotocol = \"paired\"\n") + """
[[dataset]]
name = "a"
replicas = 2
"""


@pytest.mark.slow
def test_replicas_run_as_tasks_combine_and_resume_one_by_one(tmp_path):
    """Two replicas of a paired dataset: DIR/a/r00 and r01 (different seeds: different cubes),
    a combined contrast.csv and one summary row whose gain lies in its interval; a replica
    forgotten by the manifest is rerun alone on --resume."""
    from astropy.io import fits

    from pipelines import io as pio

    cfg = write(tmp_path, REPLICATED)
    out = tmp_path / "out"
    proc = pwfc("run", str(cfg), "--out", str(out), "--workers", "2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 replica(s)" in proc.stdout and "[" in proc.stdout
    m = json.loads((out / "manifest.json").read_text())
    assert set(m["datasets"]) == {"a/r00", "a/r01"} and m["datasets"]["a/r00"]["seed"] != m["datasets"]["a/r01"]["seed"]
    cubes = [fits.getdata(out / "a" / r / "integrator" / "cube.fits") for r in ("r00", "r01")]
    assert not np.array_equal(*cubes)
    rows = (out / "summary.csv").read_text().strip().splitlines()
    row = dict(zip(rows[0].split(","), rows[1].split(",")))
    assert len(rows) == 2 and row["dataset"] == "a" and row["replicas"] == "2" and row["protocol"] == "paired"
    g, lo, hi = (float(row[k]) for k in ("contrast_gain_3lod", "contrast_gain_3lod_lo", "contrast_gain_3lod_hi"))
    assert lo < g < hi
    table = pio.read_csv(out / "a" / "contrast.csv")
    ok = np.isfinite(table["gain"])
    assert ok.any() and np.all(table["gain_lo"][ok] <= table["gain"][ok]) and np.all(table["gain"][ok] <= table["gain_hi"][ok])
    m["datasets"]["a/r01"]["status"] = "pending"
    (out / "manifest.json").write_text(json.dumps(m))
    stamp = (out / "a" / "r00" / "dataset.json").stat().st_mtime_ns
    proc = pwfc("run", str(cfg), "--out", str(out), "--resume", "--workers", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "a" / "r00" / "dataset.json").stat().st_mtime_ns == stamp
    assert (out / "summary.csv").read_text().strip().splitlines()[1].split(",")[:3] == ["a", "paired", "2"]
