"""A fuzz test of our own, for the options and the files (issue 20, item 5; the configs are in
test_fuzz.py): every numeric option of every command, in turn, given a value no run may take,
and every command given a config or input file that is damaged, through the CLI in process. The
promise: exit 2, one line naming the option or the file, nothing written.

Before: --workers 1e18 forked until the machine ran out of memory, --nproc 1e18 did the same in
VIP, --fwhm 1e-300 hung, --sigma 9 gave an infinite threshold (Phi(9) = 1 in a float), a bad
option printed argparse's usage as well as the error, and a config that was not UTF-8 or a
folder was a traceback."""
import json
import shutil

import pytest

from conftest import tiny_dict
from e2e.cli import main
from pipelines import synthetic

#: values no numeric option takes, as the command line gives them (``--opt=VALUE``)
ABSURD = ("-1e300", "1e300", "nan", "inf", "-inf", "0", "-1", str(10 ** 18), "ten")
#: the numeric options of pwfc contrast; each takes none of ABSURD
CONTRAST_OPTIONS = ("--fwhm", "--pxscale", "--sigma", "--nbranch", "--fc-snr", "--fc-iterations",
                    "--noise-step", "--outer-lod", "--crop", "--nproc", "--wavelength", "--diameter")
#: its own corners: a FWHM too small to fit, a threshold beyond a float's CDF, a starphot of 0
CORNERS = (("--fwhm", "1e-300"), ("--fwhm", "0.5"), ("--sigma", "9"), ("--starphot", "0"),
           ("--starphot", "nan"), ("--wavelength", "1e-300"), ("--diameter", "1e-300"))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic.write_dataset(tmp_path_factory.mktemp("data") / "dataset", n_frames=8, size=64)


@pytest.fixture(scope="module")
def configs(tmp_path_factory):
    """A tiny system config (simulate, observe, validate) and the campaign of one dataset (run)."""
    d = tmp_path_factory.mktemp("configs")
    data = tiny_dict(predictor={"kind": "eof", "order": 2, "training_frames": 200, "num_modes": 30})
    lines = [f"{k} = {json.dumps(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for section, values in data.items():
        if isinstance(values, dict):
            lines += [f"[{section}]", *(f"{k} = {json.dumps(v)}" for k, v in values.items())]
    (d / "tiny.toml").write_text("\n".join(lines) + "\n")
    (d / "campaign.toml").write_text("\n".join(lines) + '\n[[dataset]]\nname = "a"\n')
    for name in ("tiny", "campaign"):
        assert main(["validate", str(d / f"{name}.toml")]) == 0  # a sound config: each refusal below is the option's
    return {"system": d / "tiny.toml", "campaign": d / "campaign.toml"}


def config_for(command: str, configs: dict):
    return configs["campaign" if command == "run" else "system"]


def contrast_argv(d, out, option=None, value=None) -> list[str]:
    s = json.loads((d / "summary.json").read_text())
    given = {"--psf": str(d / "psf.fits"), "--pxscale": str(s["pxscale_arcsec"]), "--starphot": str(s["starphot"]),
             "--wavelength": str(s["wavelength_m"]), "--diameter": str(s["diameter_m"])}
    if option is not None:
        given[option] = value
    argv = ["contrast", "--cube-int", str(d / "integrator" / "cube.fits"),
            "--angles-int", str(d / "integrator" / "angles.fits"), "--cube-pred", str(d / "predictor" / "cube.fits"),
            "--angles-pred", str(d / "predictor" / "angles.fits"), "--out", str(out)]
    return argv + [f"{key}={v}" for key, v in given.items()]


def refused(argv, capsys, named: str, out) -> None:
    assert main(argv) == 2, argv
    captured = capsys.readouterr()
    err = [line for line in captured.err.strip().splitlines() if not line.startswith("pwfc: warning:")]
    assert not captured.out.strip() and len(err) == 1 and err[0].startswith("pwfc: error: "), (argv, captured.err)
    assert named in err[0], (named, err[0])
    assert not out.exists(), argv


def option_name(option: str) -> str:
    """The name a sentence uses for an option (the option, or the setting it fills)."""
    return {"--wavelength": "wavelength", "--diameter": "diameter"}.get(option, option)


@pytest.mark.parametrize("option", CONTRAST_OPTIONS)
def test_contrast_refuses_every_absurd_option(option, dataset, tmp_path, capsys):
    for value in ABSURD:
        refused(contrast_argv(dataset, tmp_path / "out", option, value), capsys, option_name(option), tmp_path / "out")


@pytest.mark.parametrize("option, value", CORNERS)
def test_contrast_refuses_its_numerical_corners(option, value, dataset, tmp_path, capsys):
    refused(contrast_argv(dataset, tmp_path / "out", option, value), capsys, option_name(option), tmp_path / "out")


@pytest.mark.parametrize("option", ["--nbranch", "--nproc"])
def test_report_refuses_every_absurd_option(option, dataset, tmp_path, capsys):
    for value in ABSURD:
        refused(["report", str(dataset), "--out", str(tmp_path / "out"), f"{option}={value}"], capsys, option,
                tmp_path / "out")


def test_simulate_refuses_every_absurd_duration(configs, tmp_path, capsys):
    for value in ABSURD:
        refused(["simulate", str(configs["system"]), "--out", str(tmp_path / "out"), f"--seconds={value}"], capsys, "seconds",
                tmp_path / "out")


def test_run_refuses_every_absurd_worker_count(configs, tmp_path, capsys):
    for value in ABSURD:
        refused(["run", str(configs["campaign"]), "--out", str(tmp_path / "out"), f"--workers={value}"], capsys,
                "--workers", tmp_path / "out")
    refused(["run", str(configs["campaign"]), "--out", str(tmp_path / "out"), "--scheduler=nowhere:0"], capsys, "scheduler",
            tmp_path / "out")


SETS = ("atmosphere", "atmosphere.r0_m", "atmosphere.r0_m=", "nosuch.key=1", "atmosphere.nosuch=1",
        "atmosphere.r0_m=abc", "atmosphere.r0_m=1e-300", "=1", "atmosphere..r0_m=1")


@pytest.mark.parametrize("command", ["validate", "simulate", "observe", "run"])
def test_every_command_refuses_a_malformed_override(command, configs, tmp_path, capsys):
    for value in SETS:
        argv = [command, str(config_for(command, configs)), "--set", value]
        if command != "validate":
            argv += ["--out", str(tmp_path / "out")]
        refused(argv, capsys, "", tmp_path / "out")


def _damaged_configs(tmp_path, config):
    text = config.read_bytes()
    cases = {"truncated": text[: len(text) // 3] + b"[atmos", "not UTF-8": b"seed = 1\n\xff\xfe = 2\n",
             "binary": bytes(range(256)), "empty table name": b"[]\n", "a folder": None, "missing": None}
    for name, data in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.toml"
        if name == "a folder":
            path.mkdir()
        elif data is not None:
            path.write_bytes(data)
        yield path


@pytest.mark.parametrize("command", ["validate", "simulate", "observe", "run"])
def test_every_command_refuses_a_damaged_config_naming_it(command, configs, tmp_path, capsys):
    for path in _damaged_configs(tmp_path, config_for(command, configs)):
        argv = [command, str(path)] + ([] if command == "validate" else ["--out", str(tmp_path / "out")])
        refused(argv, capsys, path.name, tmp_path / "out")


def test_contrast_refuses_damaged_inputs_naming_them(dataset, tmp_path, capsys):
    """The readers report and contrast share (pipelines/io.py), given each input damaged."""
    d = tmp_path / "d"
    shutil.copytree(dataset, d)
    for rel, keep in (("integrator/cube.fits", 3000), ("predictor/angles.fits", 2000), ("psf.fits", 100)):
        original = (d / rel).read_bytes()
        (d / rel).write_bytes(original[:keep])
        refused(contrast_argv(d, tmp_path / "out"), capsys, rel.split("/")[-1], tmp_path / "out")
        (d / rel).write_bytes(original)
    refused(contrast_argv(d, tmp_path / "out") + [f"--transmission={d / 'summary.json'}"], capsys, "summary.json",
            tmp_path / "out")
