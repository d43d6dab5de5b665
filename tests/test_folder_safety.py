"""pwfc never deletes or overwrites what it did not write (pwfc_files/folders.py): a folder that is
not a pwfc output of the same command is refused before anything is written, a pwfc folder is
written again only with --resume (run) or --overwrite, which removes the files its manifest lists
and no other, and a re-run leaves no file of the older output beside the new ones."""
import hashlib
import json
import shutil
from pathlib import Path

import pytest

import e2e
from conftest import GEOMETRY_ONLY, tiny_dict
from e2e.cli import main
from e2e.config import ConfigError
from e2e.config.campaign import load_campaign
from e2e.errors import FolderError, UserError
from pipelines import synthetic
from pwfc_files.folders import MANIFEST, campaign_names

#: the tiniest dataset of the tests (test_campaign's, with 0.02 s of AO per NIRC2 frame)
SYSTEM = tiny_dict(
    predictor={"kind": "eof", "order": 2, "training_frames": 200, "gain": 0.3, "num_modes": 30, "ho_gain": 0.0},
    observation={"frames_per_controller": 3, "drop_frames": 0},
    science={"subarray_px": 128, "ao_seconds_per_frame": 0.02, "snapshot_every": 10, **GEOMETRY_ONLY},
    target={"dec_deg": 25.0, "hour_angle_start_h": -0.05},
    loop={"seconds": 0.05, "settle_s": 0.02})


def toml(data: dict, datasets: tuple[str, ...] = ()) -> str:
    lines = [f"{k} = {json.dumps(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for key, value in data.items():
        if isinstance(value, dict):
            lines += [f"[{key}]", *(f"{k} = {json.dumps(v)}" for k, v in value.items())]
    lines += [f'[[dataset]]\nname = "{name}"' for name in datasets]
    return "\n".join(lines) + "\n"


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def snapshot(folder: Path) -> dict:
    """Every entry under ``folder`` with the bytes' hash of each file (None for a folder)."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
            for p in sorted(folder.rglob("*"))}


def files_under(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


def listed(folder: Path) -> set[str]:
    return set(json.loads((folder / MANIFEST).read_text())["files"])


def one_error(capsys) -> str:
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("pwfc: warning:")]
    assert len(err) == 1 and err[0].startswith("pwfc: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def configs(tmp_path_factory):
    d = tmp_path_factory.mktemp("configs")
    return {"system": write(d, "tiny.toml", toml(SYSTEM)),
            "campaign": write(d, "campaign.toml", toml(SYSTEM, ("a",))),
            "campaign2": write(d, "campaign2.toml", toml(SYSTEM, ("a", "c"))),
            "dataset": synthetic.write_dataset(d / "dataset", n_frames=10, size=56)}


def argv(command: str, configs: dict, out: Path) -> list[str]:
    """The command line of ``command`` writing into ``out`` (contrast's inputs need not exist:
    the folder is refused before they are read)."""
    if command == "contrast":
        return ["contrast", "--cube", "c.fits", "--angles", "a.fits", "--psf", "p.fits", "--pxscale", "0.01",
                "--starphot", "1e4", "--out", str(out)]
    if command == "report":
        return ["report", str(configs["dataset"]), "--out", str(out)]
    config = configs["campaign" if command == "run" else "system"]
    return [command, str(config), "--out", str(out), *(["--workers", "1"] if command == "run" else [])]


# -- a folder of the user's ----------------------------------------------------------------------
@pytest.mark.parametrize("command", ["run", "simulate", "observe", "contrast", "report"])
def test_a_user_folder_is_refused_by_every_command_and_left_as_it_was(command, configs, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("my notes\n")
    (out / "a").mkdir()  # named like the campaign's dataset
    (out / "a" / "data.fits").write_bytes(b"\0" * 100)
    before = snapshot(out)
    assert main(argv(command, configs, out)) == 2
    err = one_error(capsys)
    assert str(out) in err and "not empty and holds no pwfc output" in err
    assert snapshot(out) == before


def test_a_user_folder_with_only_a_dataset_named_folder_is_refused(configs, tmp_path, capsys):
    out = tmp_path / "mine"
    (out / "a").mkdir(parents=True)
    (out / "a" / "cube.fits").write_text("mine")
    assert main(["run", str(configs["campaign"]), "--out", str(out), "--resume"]) == 2
    assert str(out) in one_error(capsys)
    assert snapshot(out) == {"a": None, "a/cube.fits": hashlib.sha256(b"mine").hexdigest()}


def test_the_api_refuses_a_user_folder_too(configs, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("x")
    with pytest.raises(FolderError, match="holds no pwfc output") as info:
        e2e.observe(e2e.load_config(configs["system"]), out)
    assert isinstance(info.value, UserError) and str(out) in str(info.value)
    with pytest.raises(FolderError, match="holds no pwfc output"):
        e2e.run_campaign(configs["campaign"], out, workers=1)
    assert files_under(out) == {"notes.txt"}


def test_another_command_s_output_and_a_file_are_refused(configs, tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(argv("simulate", configs, sim)) == 0
    assert main(argv("observe", configs, sim) + ["--overwrite"]) == 2
    assert "holds the output of pwfc simulate, not of pwfc observe" in one_error(capsys)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(argv("simulate", configs, blocker)) == 2
    assert "is not a directory" in one_error(capsys) and blocker.read_text() == "x"


def test_a_command_that_fails_before_writing_leaves_no_folder(configs, tmp_path, capsys):
    out = tmp_path / "obs"
    no_predictor = write(tmp_path, "system.toml", toml(tiny_dict()))
    assert main(["observe", str(no_predictor), "--out", str(out)]) == 2
    assert "[predictor]" in one_error(capsys) and not out.exists()


# -- a pwfc folder ---------------------------------------------------------------------------------
def test_simulate_lists_its_files_needs_overwrite_and_keeps_a_user_file(configs, tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(argv("simulate", configs, out)) == 0
    assert listed(out) == files_under(out) == {MANIFEST, "summary.json", "telemetry.fits"}
    before = snapshot(out)
    assert main(argv("simulate", configs, out)) == 2
    assert "--overwrite" in one_error(capsys) and snapshot(out) == before
    (out / "notes.txt").write_text("mine")
    manifest = json.loads((out / MANIFEST).read_text())  # an older output with one more file
    manifest["files"].append("old/extra.fits")
    (out / MANIFEST).write_text(json.dumps(manifest))
    (out / "old").mkdir()
    (out / "old" / "extra.fits").write_text("pwfc's")
    assert main(argv("simulate", configs, out) + ["--overwrite"]) == 0
    assert files_under(out) == {MANIFEST, "summary.json", "telemetry.fits", "notes.txt"}
    assert not (out / "old").exists() and (out / "notes.txt").read_text() == "mine"
    assert listed(out) == {MANIFEST, "summary.json", "telemetry.fits"}


def test_a_manifest_never_makes_pwfc_remove_a_file_outside_its_folder(configs, tmp_path):
    out, outside = tmp_path / "sim", tmp_path / "precious.txt"
    assert main(argv("simulate", configs, out)) == 0
    outside.write_text("keep")
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["files"] += ["../precious.txt", str(outside), "link/x"]
    (out / MANIFEST).write_text(json.dumps(manifest))
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "x").write_text("keep")
    (out / "link").symlink_to(tmp_path / "elsewhere")
    assert main(argv("simulate", configs, out) + ["--overwrite"]) == 0
    assert outside.read_text() == "keep" and (tmp_path / "elsewhere" / "x").read_text() == "keep"


@pytest.mark.slow
def test_observe_raw_rerun_with_fewer_frames_leaves_no_stale_file(configs, tmp_path, capsys):
    out = tmp_path / "obs"
    assert main(argv("observe", configs, out) + ["--raw"]) == 0
    raw = sorted(p.name for p in (out / "raw").glob("n*.fits"))
    assert raw == [f"n{i:04d}.fits" for i in range(1, 7)]
    assert listed(out) == files_under(out)
    (out / "raw" / "my_notes.txt").write_text("mine")
    assert main(argv("observe", configs, out) + ["--raw"]) == 2
    assert "--overwrite" in one_error(capsys)
    fewer = argv("observe", configs, out) + ["--raw", "--overwrite", "--set", "observation.frames_per_controller=2"]
    assert main(fewer) == 0
    assert sorted(p.name for p in (out / "raw").glob("n*.fits")) == [f"n{i:04d}.fits" for i in range(1, 5)]
    assert len((out / "raw" / "frames.csv").read_text().strip().splitlines()) == 1 + 4
    assert (out / "raw" / "my_notes.txt").read_text() == "mine"
    assert files_under(out) - listed(out) == {"raw/my_notes.txt"}
    # without --raw the raw files of the older output go too; the user's file stays
    assert main(argv("observe", configs, out) + ["--overwrite"]) == 0
    assert files_under(out / "raw") == {"my_notes.txt"}
    # a file of the user's where pwfc would write one of its own stops the run and stays
    (out / "raw" / "n0001.fits").write_text("mine too")
    assert main(argv("observe", configs, out) + ["--raw", "--overwrite"]) == 2
    assert "n0001.fits' was not written by pwfc" in one_error(capsys)
    assert (out / "raw" / "n0001.fits").read_text() == "mine too"


def test_contrast_and_report_need_overwrite_and_keep_a_user_file(configs, tmp_path, capsys):
    out = tmp_path / "report"
    assert main(argv("report", configs, out) + ["--nbranch", "1"]) == 0  # one branch: the files are the same
    assert listed(out) == files_under(out) and "report.json" in listed(out)
    (out / "figures" / "mine.png").write_text("mine")
    before = snapshot(out)
    assert main(argv("report", configs, out)) == 2
    assert "--overwrite" in one_error(capsys) and snapshot(out) == before
    assert main(argv("report", configs, out) + ["--overwrite", "--nbranch", "1"]) == 0
    assert files_under(out) - listed(out) == {"figures/mine.png"}


# -- pwfc run ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def campaign(configs, tmp_path_factory):
    """One tiny campaign (dataset 'a') written by pwfc run."""
    out = tmp_path_factory.mktemp("campaign") / "out"
    assert main(["run", str(configs["campaign"]), "--out", str(out), "--workers", "1"]) == 0
    return out


def copy(campaign: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(campaign, out, symlinks=True)
    return out


def test_a_campaign_lists_every_file_it_wrote_under_names_of_its_own(campaign):
    assert listed(campaign) == files_under(campaign)
    assert "a/report/manifest.json" in listed(campaign) and "a/integrator/cube.fits" in listed(campaign)
    top = {p.name for p in campaign.iterdir()}
    assert top - {"a"} <= campaign_names()  # the names a dataset may not take


def test_a_campaign_rerun_needs_resume_or_overwrite(campaign, configs, tmp_path, capsys):
    out = copy(campaign, tmp_path)
    before = snapshot(out)
    assert main(["run", str(configs["campaign"]), "--out", str(out)]) == 2
    err = one_error(capsys)
    assert "--resume" in err and "--overwrite" in err and str(out) in err
    assert snapshot(out) == before


def test_a_dataset_folder_pwfc_did_not_write_is_refused_before_the_run(campaign, configs, tmp_path, capsys):
    out = copy(campaign, tmp_path)
    (out / "c").mkdir()
    (out / "c" / "mine.fits").write_text("mine")
    before = snapshot(out)
    for flag in ("--resume", "--overwrite"):
        assert main(["run", str(configs["campaign2"]), "--out", str(out), flag]) == 2
        err = one_error(capsys)
        assert f"'{out / 'c'}' exists but pwfc did not write it" in err and "dataset 'c'" in err
        assert snapshot(out) == before


def _damage_manifest(change):
    def damage(out: Path):
        data = json.loads((out / MANIFEST).read_text())
        change(data)
        (out / MANIFEST).write_text(json.dumps(data))
    return damage


MANIFEST_DAMAGE = {  # case: (damage, a phrase of the sentence)
    "truncated": (lambda out: (out / MANIFEST).write_bytes((out / MANIFEST).read_bytes()[:300]), "not valid JSON"),
    "files not a list": (_damage_manifest(lambda d: d.update(files="a/x.fits")), "'files'"),
    "command not a string": (_damage_manifest(lambda d: d.update(command=3)), "'command'"),
    "datasets a list": (_damage_manifest(lambda d: d.update(datasets=["a"])), "'datasets'"),
    "a dataset not a table": (_damage_manifest(lambda d: d["datasets"].update(a="complete")), "dataset 'a'"),
    "a status not a string": (_damage_manifest(lambda d: d["datasets"]["a"].update(status=1)), "dataset 'a'"),
    "stage times not numbers": (_damage_manifest(lambda d: d.update(stages_s={"datasets": "long"})), "'stages_s'"),
}


@pytest.mark.parametrize("case", sorted(MANIFEST_DAMAGE))
def test_resume_reads_a_damaged_manifest_as_one_sentence_and_changes_nothing(case, campaign, configs, tmp_path,
                                                                              capsys):
    """--resume and --overwrite trust the manifest to tell pwfc's files from the user's: a damaged
    one is refused, naming it (before: a dataset entry that was a string was a traceback)."""
    out = copy(campaign, tmp_path)
    damage, phrase = MANIFEST_DAMAGE[case]
    damage(out)
    before = snapshot(out)
    for flag in ("--resume", "--overwrite"):
        assert main(["run", str(configs["campaign"]), "--out", str(out), flag]) == 2
        err = one_error(capsys)
        assert f"'{out / MANIFEST}' is damaged" in err and phrase in err, err
        assert snapshot(out) == before


@pytest.mark.slow
def test_resume_replaces_a_rerun_dataset_s_files_and_the_older_figures_only(campaign, configs, tmp_path):
    """A dataset the manifest does not mark complete is run again: its older files go (one it
    no longer writes too), as do the older tables and figures; a file of the user's in the
    dataset's folder stays."""
    out = copy(campaign, tmp_path)
    (out / "a" / "mine.txt").write_text("mine")
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["datasets"]["a"]["status"] = "pending"
    manifest["files"] += ["a/report/figures/old.png", "old_figure.png"]
    (out / MANIFEST).write_text(json.dumps(manifest))
    for stale in ("a/report/figures/old.png", "old_figure.png"):
        (out / stale).write_text("pwfc's")
    stamp = (out / "a" / "dataset.json").stat().st_mtime_ns
    assert main(["run", str(configs["campaign"]), "--out", str(out), "--workers", "1", "--resume"]) == 0
    assert (out / "a" / "dataset.json").stat().st_mtime_ns != stamp  # run again
    assert files_under(out) - listed(out) == {"a/mine.txt"} and listed(out) == listed(campaign)
    assert (out / "a" / "mine.txt").read_text() == "mine"


@pytest.mark.slow
def test_run_overwrite_removes_only_the_listed_files(campaign, configs, tmp_path):
    out = copy(campaign, tmp_path)
    (out / "notes.txt").write_text("mine")
    (out / "a" / "mine.txt").write_text("mine too")
    manifest = json.loads((out / MANIFEST).read_text())  # an older output with a file this run does not write
    manifest["files"] += ["a/report/figures/old.png", "old_figure.png"]
    (out / MANIFEST).write_text(json.dumps(manifest))
    for stale in ("a/report/figures/old.png", "old_figure.png"):
        (out / stale).write_text("pwfc's")
    assert main(["run", str(configs["campaign"]), "--out", str(out), "--workers", "1", "--overwrite"]) == 0
    assert files_under(out) - listed(out) == {"notes.txt", "a/mine.txt"}
    assert listed(out) == listed(campaign)
    assert not (out / "old_figure.png").exists() and not (out / "a" / "report" / "figures" / "old.png").exists()
    assert (out / "notes.txt").read_text() == "mine" and (out / "a" / "mine.txt").read_text() == "mine too"


# -- names and the cache ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["summary.csv", "manifest.json", "pwfc.log", "psd.png", "contrast_gains.pdf",
                                  "Summary.CSV", ".work", ".lock", "a/b", "../up", "/abs", "a..b", "..", "a\n"])
def test_a_dataset_cannot_take_a_name_the_run_uses_or_a_path(name, configs, tmp_path, capsys):
    text = toml(SYSTEM) + f"[[dataset]]\nname = {json.dumps(name)}\n"
    cfg = write(tmp_path, "bad.toml", text)
    with pytest.raises(ConfigError, match="name"):
        load_campaign(cfg)
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out)]) == 2
    assert "name" in one_error(capsys) and not out.exists()


def test_an_empty_pwfc_cache_is_not_the_current_directory(monkeypatch, tmp_path):
    from e2e.calibration import cache_dir

    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("PWFC_CACHE", "")
    assert cache_dir() == tmp_path / ".cache" / "pwfc"
    monkeypatch.delenv("PWFC_CACHE")
    assert cache_dir() == tmp_path / ".cache" / "pwfc"
    monkeypatch.setenv("PWFC_CACHE", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c"
