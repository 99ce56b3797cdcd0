"""VADv2Config: every model directory and checkpoint is read into it, so its checks are the ones a
damaged config meets; each bad value is a ValueError naming the field."""

import pytest

from vadv2.contract.config import VADv2Config, tiny_config


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"num_heads": 0}, "num_heads"),  # was a ZeroDivisionError in the divisibility check
        ({"vocab_size": -4096}, "vocab_size"),
        ({"d_model": True}, "d_model"),
        ({"dt": "x"}, "dt"),
        ({"dt": -0.5}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"dropout": 1.0}, "dropout"),
        ({"navi_classes": ()}, "navi_classes"),
        ({"cnn_channels": (32, 0)}, "cnn_channels"),
        ({"train_vocab_subset": -1}, "train_vocab_subset"),
        ({"conflict_weight": -1.0}, "conflict_weight"),
        ({"map_weight": float("inf")}, "map_weight"),
        ({"conflict_brake": -4.0}, "conflict_brake"),
    ],
)
def test_bad_values_are_refused_naming_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        VADv2Config(**changes)


def test_the_defaults_and_the_tiny_config_are_valid_and_round_trip():
    for config in (VADv2Config(), tiny_config()):
        assert VADv2Config.from_dict(config.to_dict()) == config
