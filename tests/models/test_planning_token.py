import math

import torch

from vadv2.models.planning_token import PlanningTokenEncoder, sinusoidal_encoding


def test_encoding_matches_equation_2_by_hand():
    # One trajectory, T=2 waypoints, L=4 frequencies: gamma(pos, j) = (cos, sin)(pos / 10000^(2*pi*j/L)).
    traj = torch.tensor([[[1.5, -2.0], [3.0, 0.25]]], dtype=torch.float64)
    enc = sinusoidal_encoding(traj, 4)
    assert enc.shape == (1, 2 * 2 * 4 * 2)
    expected = []
    for x, y in [(1.5, -2.0), (3.0, 0.25)]:
        for pos in (x, y):
            for j in range(4):
                div = 10000 ** (2 * math.pi * j / 4)
                expected += [math.cos(pos / div), math.sin(pos / div)]
    torch.testing.assert_close(enc[0], torch.tensor(expected, dtype=torch.float64))


def test_encoding_first_frequency_is_plain_cos_sin():
    pos = torch.tensor([[[0.7, 0.0]]])
    enc = sinusoidal_encoding(pos, 8)
    assert torch.allclose(enc[0, :2], torch.tensor([math.cos(0.7), math.sin(0.7)]))


def test_planning_token_encoder_shape(tiny):
    tokens = PlanningTokenEncoder(tiny)(torch.zeros(10, tiny.num_waypoints, 2))
    assert tokens.shape == (10, tiny.d_model)


def test_vad_encoding_matches_the_official_code_by_hand():
    # VAD's pos2posemb: angle = pos * 2*pi / 10000^(2*floor(k/2)/F) with F = 2L channels.
    traj = torch.tensor([[[1.5, -2.0]]], dtype=torch.float64)
    enc = sinusoidal_encoding(traj, 4, "vad")
    expected = []
    for pos in (1.5, -2.0):
        for j in range(4):
            angle = pos * 2 * math.pi / 10000 ** (2 * j / 8)
            expected += [math.cos(angle), math.sin(angle)]
    torch.testing.assert_close(enc[0], torch.tensor(expected, dtype=torch.float64))


def test_vad_encoding_varies_in_more_channels_over_a_vocabulary(tiny):
    from tests.conftest import random_vocabulary

    vocab = torch.from_numpy(random_vocabulary(tiny.replace(vocab_size=512)))
    varying = {e: int((sinusoidal_encoding(vocab, 16, e).std(0) > 0.01).sum()) for e in ("paper", "vad")}
    assert varying["vad"] > 2 * varying["paper"], varying


def test_a_config_from_before_the_option_keeps_the_papers_ladder(tiny):
    stored = tiny.to_dict()
    del stored["token_encoding"]
    assert type(tiny).from_dict(stored).token_encoding == "paper"
    assert tiny.token_encoding == "vad"  # new models take the ladder that measured better
