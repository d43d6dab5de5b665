"""The [observation], [science] and [target] config sections: defaults, ranges, one-sentence errors."""
import pytest

from e2e.config.base import ConfigError, validate_model
from e2e.config.science import CompanionConfig, ObservationConfig, ScienceConfig, TargetConfig


def test_defaults_are_the_paper_exposure():
    cfg = ScienceConfig()
    assert (cfg.itime_s, cfg.coadds, cfg.frame_integration_s) == (0.3, 90, pytest.approx(27.0))
    assert cfg.band == "Lp" and cfg.coronagraph and cfg.vortex_charge == 2 and not cfg.exact
    assert ObservationConfig().frames_per_controller == 20  # choice: ~10 min of ADI per controller (SOURCES)
    assert TargetConfig().companions == []


def test_exact_mode_and_too_long_segment():
    assert ScienceConfig(ao_seconds_per_frame=27.0).exact
    with pytest.raises(ConfigError, match="ao_seconds_per_frame"):
        validate_model(ScienceConfig, {"ao_seconds_per_frame": 30.0})


@pytest.mark.parametrize("data, field", [
    ({"band": "H"}, "band"),
    ({"subarray_px": 2048}, "subarray_px"),
    ({"itime_s": 0}, "itime_s"),
    ({"emissivity": 1.5}, "emissivity"),
    ({"coadds": "90"}, "coadds"),
    ({"lyot_stop": "round"}, "lyot_stop"),
    ({"jitter_mas": -1.0}, "jitter_mas"),
    ({"read_noise": 40.0}, "read_noise"),
])
def test_bad_science_values_name_the_field(data, field):
    with pytest.raises(ConfigError, match=field):
        validate_model(ScienceConfig, data, source="x.toml")


def test_companions_from_toml_like_dicts():
    cfg = validate_model(TargetConfig, {"name": "HIP 1", "companions": [
        {"separation_mas": 300.0, "position_angle_deg": 45.0, "contrast": 1e-4},
        {"separation_lod": 4, "contrast": 1e-3},
    ]})
    assert cfg.companions[1].separation_lod == 4.0
    with pytest.raises(ConfigError, match="exactly one"):
        validate_model(CompanionConfig, {"separation_mas": 300.0, "separation_lod": 4.0})
    with pytest.raises(ConfigError, match="exactly one"):
        validate_model(CompanionConfig, {"contrast": 1e-3})
    with pytest.raises(ConfigError, match="contrast"):
        validate_model(CompanionConfig, {"separation_lod": 4.0, "contrast": 2.0})


def test_every_field_documents_its_default():
    for model in (ObservationConfig, ScienceConfig, TargetConfig, CompanionConfig):
        for name, field in model.model_fields.items():
            assert field.description, f"{model.__name__}.{name} has no description"


def test_burn_in_covers_the_predictors_history():
    """After a jump of the AO clock the burn-in refills a predictor's history (order + lag frames)
    and then runs the loop's 10-frame transient: order 20 at lag 2 needs 32 frames, more than the
    configured 10; the integrator alone keeps the configured burn-in, and a longer one is kept."""
    from e2e.config import burn_in_frames, config_from_dict

    eof = {"kind": "eof", "order": 20, "lag": 2.0, "training_frames": 20_000}
    assert burn_in_frames(config_from_dict({"science": {"burn_in_frames": 10}})) == 10
    assert burn_in_frames(config_from_dict({"science": {"burn_in_frames": 10}, "predictor": eof})) == 32
    assert burn_in_frames(config_from_dict({"science": {"burn_in_frames": 10},
                                            "predictor": {**eof, "lag": 1.7}})) == 32
    assert burn_in_frames(config_from_dict({"science": {"burn_in_frames": 50}, "predictor": eof})) == 50
