"""Named configs, overrides and their round trip through JSON."""

import dataclasses
import json

import pytest

from imupose.core import configs


@pytest.mark.parametrize("name", configs.CONFIG_NAMES)
def test_every_named_config_has_consistent_dims(name):
    cfg = configs.get_config(name)
    assert cfg.model.input_dim == configs.input_dim(cfg.data)
    assert cfg.model.output_dim == 15 * configs.OUTPUT_DIMS[cfg.data.output_kind]
    assert cfg.model.aux_dim == (15 if cfg.data.use_rate else 0)


def test_paper_config_matches_the_paper():
    cfg = configs.get_config("paper6")
    assert (cfg.model.dense, cfg.model.hidden, cfg.model.num_layers, cfg.model.dropout) == (512, 512, 2, 0.2)
    assert (cfg.model.input_dim, cfg.model.output_dim) == (30, 45)
    t = cfg.train
    assert (t.batch_size, t.learning_rate, t.decay_rate, t.decay_steps, t.clip_norm) == (16, 1e-3, 0.9, 5000, 1.0)
    assert cfg.data.window == 300


def test_overrides_apply_and_convert_types():
    cfg = configs.get_config("tiny", ["model.hidden=8", "train.learning_rate=0.01", "data.augment.heading=true"])
    assert cfg.model.hidden == 8 and cfg.train.learning_rate == 0.01 and cfg.data.augment.heading is True


def test_override_changes_derived_dims():
    cfg = configs.get_config("paper6", ["data.input_kind=pitchroll3"])
    assert cfg.model.input_dim == 15


@pytest.mark.parametrize("bad", ["model.hiden=8", "nosuch.x=1", "model=3", "model.hidden=abc", "model.hidden"])
def test_unknown_or_malformed_overrides_fail(bad):
    with pytest.raises(ValueError, match="--set"):
        configs.get_config("tiny", [bad])


def test_unknown_config_name_lists_choices():
    with pytest.raises(ValueError, match="paper6"):
        configs.get_config("paper7")


def test_json_round_trip():
    cfg = configs.get_config("pitchroll3_rate", ["data.augment.noise_deg=2.5"])
    back = configs.from_dict(json.loads(configs.to_json(cfg)))
    assert back == cfg


def test_configs_are_frozen():
    cfg = configs.get_config("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.model.hidden = 3  # type: ignore[misc]
