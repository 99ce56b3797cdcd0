"""The confidence block of a response: top-1, margin and normalised entropy of one distribution."""

import math

import numpy as np
import pytest

from vadv2.service.response import confidence_of


def test_confidence_of_uniform_one_hot_and_single():
    uniform = confidence_of(np.full(8, 0.125, np.float32))
    assert (uniform.top1, uniform.margin) == (0.125, 0.0)
    assert uniform.normalized_entropy == pytest.approx(1.0, rel=1e-6)
    one_hot = confidence_of(np.eye(5, dtype=np.float32)[3])
    assert (one_hot.top1, one_hot.margin, one_hot.normalized_entropy) == (1.0, 1.0, 0.0)  # 0 log 0 = 0
    single = confidence_of(np.array([1.0], np.float32))  # no runner-up: margin is top-1
    assert (single.top1, single.margin, single.normalized_entropy) == (1.0, 1.0, 0.0)


def test_confidence_of_a_large_uniform_distribution_is_at_most_1():
    for n in (4096, 16384, 65536):
        entropy = confidence_of(np.full(n, 1.0 / n, np.float32)).normalized_entropy
        assert entropy == pytest.approx(1.0, abs=1e-6) and entropy <= 1.0 + 1e-7, (n, entropy)


def test_confidence_of_two_way_tie_has_no_margin():
    conf = confidence_of(np.array([0.1, 0.4, 0.1, 0.4], np.float32))
    assert conf.top1 == pytest.approx(0.4) and conf.margin == 0.0
    expected = -(2 * 0.1 * math.log(0.1) + 2 * 0.4 * math.log(0.4)) / math.log(4)
    assert conf.normalized_entropy == pytest.approx(expected, rel=1e-5)
