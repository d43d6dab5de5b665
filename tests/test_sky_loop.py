"""``pwfc sky-loop``: the sky through the loop (e2e.sky_loop), with known answers.

- the boiling line's inversion against its formula, the shares' bias correction against its;
- a sky whose POL reads what the probe run reads is given back the probe's rate, on a second
  line (the tiny system); one whose shares read what the runs read is given back the runs' shares;
- bad inputs: one sentence, exit 2, no output folder."""
from __future__ import annotations

import json

import pytest

from conftest import tiny_dict, to_toml
from e2e.cli import main
from e2e.sky_loop import line_through


def test_the_line_is_inverted():
    """reading = a + b rate: a = 0.1, b = 0.5 (the probe boiling at 1/s reads 0.6): a reading of
    0.35 is a rate of 0.5; its sd is the reading's over b when the runs have none."""
    rate, sd = line_through((0.35, 0.02), (0.1, 0.0), (0.6, 0.0), 1.0)
    assert rate == pytest.approx(0.5)
    assert sd == pytest.approx(0.04)
    rate_plus, _ = line_through((0.35, 0.0), (0.1 + 1e-6, 0.0), (0.6, 0.0), 1.0)
    _, sd_a = line_through((0.35, 0.0), (0.1, 1.0), (0.6, 0.0), 1.0)
    assert sd_a == pytest.approx(abs(rate_plus - rate) / 1e-6, rel=1e-3)  # first order in a


def test_a_loop_that_shows_no_boiling_is_refused():
    from e2e.config.base import ConfigError

    with pytest.raises(ConfigError, match="does not measure boiling"):
        line_through((0.3, 0.0), (0.2, 0.0), (0.2, 0.0), 0.6)


LAYERS = [{"cn2_fraction": 0.6, "speed_mps": 10.0, "direction_deg": 0.0},
          {"cn2_fraction": 0.4, "speed_mps": 20.0, "direction_deg": 90.0}]


def sky_folder(path, rate_hz: float, shares=(0.6, 0.4), frames: int = 8400):
    """A folder as pwfc sky writes it: sky.json with the POL's boiling reading and the layers'
    shares ``shares`` as measured, atmosphere.toml with LAYERS."""
    path.mkdir()
    (path / "sky.json").write_text(json.dumps({
        "layers": [{**lay, "cn2_fraction": x} for lay, x in zip(LAYERS, shares)], "frozen_share": 0.3, "r0_m": 0.15,
        "boiling_rate_hz": rate_hz, "boiling_rate_sd_hz": 0.0, "boiling_time_s": 1 / rate_hz,
        "boiling_time_68_s": [1 / rate_hz, 1 / rate_hz], "frames": frames, "frame_rate_hz": 1000.0,
        "outer_scale_m": 20.0}))
    toml = '[atmosphere]\nprofile = "custom"\nr0_m = 0.15\n'
    for lay in LAYERS:
        toml += "[[atmosphere.layers]]\n" + "".join(f"{k} = {v}\n" for k, v in lay.items())
    (path / "atmosphere.toml").write_text(toml)
    return path


def test_the_shares_bias_is_removed():
    """Given 0.6 and 0.4, the runs read 0.5 and 0.5 (and 0.52, 0.48): the bias is -0.09, +0.09, so
    a measured 0.55, 0.45 becomes 0.64, 0.36."""
    from e2e.sky_loop import corrected_shares

    assert corrected_shares([0.55, 0.45], [0.6, 0.4], [[0.5, 0.5], [0.52, 0.48]]) == pytest.approx([0.64, 0.36])


@pytest.fixture(scope="module")
def tiny_system(tmp_path_factory):
    path = tmp_path_factory.mktemp("system") / "tiny.toml"
    path.write_text(to_toml(tiny_dict(controller={"ho_gain": 1.0})))
    return path


def test_the_runs_own_readings_are_given_back(tmp_path, tiny_system):
    """The tiny system: a POL reading 0.6/s puts the probe at 1.2/s. A second sky whose POL reads
    what that probe read is measured against a new line (its probe at twice the reading, 0.96/s)
    and must be given back as 1.2/s: the loop's line is straight (measured: slope 0.425 at
    1.2/s, 0.422 at 0.96/s; 1.208/s given back, its sd 0.12/s). A sky whose shares read what the
    runs read back is given the runs' own shares, and its atmosphere.toml holds them."""
    from e2e.sky_loop import calibrate_sky, corrected_shares, system_config

    first = calibrate_sky(sky_folder(tmp_path / "sky", 0.6), tiny_system, tmp_path / "out")
    assert first["seed"] == system_config(tiny_system).seed + 1  # a sky of its own, not the telemetry's
    assert first["probe_boiling_rate_hz"] == pytest.approx(1.2)
    assert first["slope"] > 0
    probe = first["runs"]["probe"]
    read = [sum(r["cn2_fractions"][j] for r in first["rounds"][0]["runs"].values()) / 2 for j in range(2)]  # given 0.6, 0.4
    again = calibrate_sky(sky_folder(tmp_path / "sky2", probe["boiling_rate_hz"], read), tiny_system, tmp_path / "out2")
    # the same seed and the same given sky: the same frozen run in the first round
    assert again["rounds"][0]["runs"]["frozen"] == first["rounds"][0]["runs"]["frozen"]
    # the last round is given the shares the first corrected, and the result is read from it
    assert [r["at_corrected_shares"] for r in first["rounds"]] == [False, True]
    assert [lay["cn2_fraction"] for lay in first["rounds"][1]["layers"]] == pytest.approx(
        corrected_shares([0.6, 0.4], [0.6, 0.4], [r["cn2_fractions"] for r in first["rounds"][0]["runs"].values()]),
        abs=1e-4)
    assert first["runs"] == first["rounds"][1]["runs"]
    assert again["boiling_rate_hz"] == pytest.approx(1.2, abs=2 * again["boiling_rate_sd_hz"])
    # its probe boils at 0.96/s, not 1.2/s, and reads the shares 0.005 apart: given back within
    # 0.01 (measured 0.6025, 0.3975)
    assert again["cn2_fractions"]["corrected"] == pytest.approx([0.6, 0.4], abs=0.01)
    assert again["cn2_fractions"]["corrected"] != first["cn2_fractions"]["corrected"]
    assert first["r0_m"]["corrected"] == pytest.approx(0.15, rel=0.15)
    text = (tmp_path / "out" / "atmosphere.toml").read_text()
    assert f"boiling_time_s = {first['boiling_time_s']}" in text
    from e2e.config.base import read_toml

    atmosphere = read_toml(tmp_path / "out2" / "atmosphere.toml")["atmosphere"]
    assert atmosphere["boiling_time_s"] == pytest.approx(again["boiling_time_s"], abs=1e-3)
    assert [lay["cn2_fraction"] for lay in atmosphere["layers"]] == pytest.approx(again["cn2_fractions"]["corrected"],
                                                                                 abs=1e-4)
    assert atmosphere["r0_m"] == again["r0_m"]["corrected"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The tiny system's telemetry (an AOT file) of a sky of LAYERS exactly, boiling over 1 s, 8.4 s."""
    import e2e
    from e2e.config import config_from_dict

    path = tmp_path_factory.mktemp("recorded") / "run.fits"
    cfg = config_from_dict(tiny_dict(controller={"ho_gain": 1.0}, atmosphere={"profile": "custom", "layers": LAYERS}))
    e2e.simulate(cfg, 8.4, slopes=True).write_aot(path)
    return path


def test_a_sky_of_only_the_found_layers_gains_none(tmp_path, tiny_system, recorded):
    """The search for missed layers on the simulator's own loop: the telemetry of a sky of LAYERS,
    given LAYERS as found, is searched against the runs (which hold them, on a seed of their own)
    and none is added (measured: best 2.69 against a threshold of 4.95); then one round at the
    shares it corrected, whose runs are the result's."""
    from e2e.sky_loop import calibrate_sky

    result = calibrate_sky(sky_folder(tmp_path / "sky", 0.6), tiny_system, tmp_path / "out", telemetry=recorded)
    assert len(result["rounds"]) == 2 and result["added_layers"] == []
    search = result["rounds"][0]["search"]
    assert search["best_remaining"] < search["threshold"]
    assert result["rounds"][1]["search"] is None and result["rounds"][1]["at_corrected_shares"]
    assert result["runs"] == result["rounds"][1]["runs"]


@pytest.mark.parametrize("damage, message", [
    ("frames", "give the telemetry pwfc sky read"),
    ("seconds", "is not the telemetry's length"),
])
def test_a_telemetry_that_is_not_the_skys_is_one_sentence(tmp_path, tiny_system, recorded, capsys, damage, message):
    sky = sky_folder(tmp_path / "sky", 0.5, frames=8000 if damage == "frames" else 8400)
    args = ["sky-loop", str(sky), "--config", str(tiny_system), "--out", str(tmp_path / "out"),
            "--telemetry", str(recorded)] + (["--seconds", "9"] if damage == "seconds" else [])
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("damage, message", [
    ("no_record", "cannot be read as pwfc sky's record"),
    ("old_record", "has no boiling_rate_hz"),
    ("no_toml", "atmosphere.toml does not exist"),
    ("damaged", "is damaged"),
    ("short", "too short"),
])
def test_bad_inputs_are_one_sentence_and_no_folder(tmp_path, tiny_system, capsys, damage, message):
    sky = sky_folder(tmp_path / "sky", 0.5)
    args = ["sky-loop", str(sky), "--config", str(tiny_system), "--out", str(tmp_path / "out")]
    if damage == "no_record":
        (sky / "sky.json").write_text("{not json")
    elif damage == "old_record":
        (sky / "sky.json").write_text(json.dumps({"frame_rate_hz": 1000.0}))
    elif damage == "damaged":
        record = json.loads((sky / "sky.json").read_text())
        (sky / "sky.json").write_text(json.dumps({**record, "frames": "many"}))
    elif damage == "no_toml":
        (sky / "atmosphere.toml").unlink()
    else:
        args += ["--seconds", "2"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()
