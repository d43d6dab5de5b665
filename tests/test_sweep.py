"""A campaign's [sweep]: one setting at a time, on common seeds, and its figure."""
import numpy as np
import pytest

from e2e.config import ConfigError
from e2e.config.campaign import load_campaign
from test_campaign import BASE, write

SWEPT = BASE + """
[sweep]
"atmosphere.frozen_fraction" = [0.1, 0.5, 1.0]
"atmosphere.boiling_time_s" = [0.03, 3.0]

[[dataset]]
name = "sky"
replicas = 2
[dataset.atmosphere]
wind_speed_scale = 2.0
"""


def test_a_sweep_expands_one_setting_at_a_time_on_common_seeds(tmp_path):
    camp = load_campaign(write(tmp_path, SWEPT))
    names = [d.name for d in camp.datasets]
    assert names == ["sky-frozen_fraction-0.1", "sky-frozen_fraction-0.5", "sky-frozen_fraction-1",
                     "sky-boiling_time_s-0.03", "sky-boiling_time_s-3"]
    atm = [d.config.atmosphere for d in camp.datasets]
    assert [a.frozen_fraction for a in atm] == [0.1, 0.5, 1.0, 0.0, 0.0]  # the others at the dataset's (default) values
    assert [a.boiling_time_s for a in atm] == [1.0, 1.0, 1.0, 0.03, 3.0]
    assert all(a.wind_speed_scale == 2.0 for a in atm)  # the dataset's own settings are kept
    assert [d.sweep for d in camp.datasets] == [("atmosphere.frozen_fraction", 0.1), ("atmosphere.frozen_fraction", 0.5),
                                                ("atmosphere.frozen_fraction", 1.0), ("atmosphere.boiling_time_s", 0.03),
                                                ("atmosphere.boiling_time_s", 3.0)]
    assert len({d.config.seed for d in camp.datasets}) == 1  # common random numbers
    assert all(d.replicas == 2 for d in camp.datasets)
    assert len({t[1].seed for d in camp.datasets for t in d.tasks()}) == 2  # each replica its own, shared too


@pytest.mark.parametrize("sweep, match", [
    ('"atmosphere" = [1]', "SECTION.KEY"),
    ('"sky.r0_m" = [0.1]', "SECTION.KEY"),
    ('"atmosphere.r0_m" = 0.1', "list of 1 to"),
    ('"atmosphere.r0_m" = []', "list of 1 to"),
    ('"atmosphere.r0_m" = [0.1, 0.1]', "distinct"),
    ('"atmosphere.r0_m" = [-0.1]', r"r0_m"),
    ('"atmosphere.nonsense" = [1]', "nonsense"),
])
def test_bad_sweeps_are_one_sentence(tmp_path, sweep, match):
    text = BASE + f"[sweep]\n{sweep}\n[[dataset]]\nname = \"a\"\n"
    with pytest.raises(ConfigError, match=match):
        load_campaign(write(tmp_path, text))


def test_a_dataset_cannot_take_a_sweep_figures_name(tmp_path):
    with pytest.raises(ConfigError, match="sweep_"):
        load_campaign(write(tmp_path, BASE + '[[dataset]]\nname = "sweep_x"\n'))


def test_sweep_series_and_figure(tmp_path):
    from pipelines.campaign import sweep_figures, sweep_series

    rows = [{"dataset": f"s-{v}", "sweep_key": "atmosphere.boiling_time_s", "sweep_value": v,
             "contrast_gain_3lod": g, "contrast_gain_3lod_lo": g * 0.9, "contrast_gain_3lod_hi": g * 1.1,
             "log_gain_3_7lod": np.log(g), "log_gain_3_7lod_lo": np.log(g) - 0.05, "log_gain_3_7lod_hi": np.log(g) + 0.05}
            for v, g in ((3.0, 1.8), (0.03, 1.0), (0.3, 1.3))]
    rows.append({"dataset": "plain"})
    series = sweep_series(rows)
    assert list(series) == ["atmosphere.boiling_time_s"]
    s = series["atmosphere.boiling_time_s"]
    np.testing.assert_allclose(s["value"], [0.03, 0.3, 3.0])
    np.testing.assert_allclose(s["contrast_gain_3lod"], [1.0, 1.3, 1.8])
    np.testing.assert_allclose(s["gain_3_7lod_hi"], np.exp(np.log([1.0, 1.3, 1.8]) + 0.05))
    sweep_figures(tmp_path, rows)
    assert (tmp_path / "sweep_atmosphere.boiling_time_s.png").stat().st_size > 0
