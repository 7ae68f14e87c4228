"""QoS profiles and parameter overrides (no DDS needed)."""
from __future__ import annotations

import pytest
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

from stereo_dic.errors import InputError
from stereo_dic.ros.qos import (
    image_qos,
    latched_qos,
    qos_from_parameters,
    results_qos,
    with_overrides,
)


def test_profiles():
    assert image_qos().reliability == ReliabilityPolicy.BEST_EFFORT
    assert image_qos().durability == DurabilityPolicy.VOLATILE
    assert results_qos().reliability == ReliabilityPolicy.RELIABLE and results_qos().depth == 10
    latched = latched_qos()
    assert (latched.reliability, latched.durability, latched.history, latched.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, HistoryPolicy.KEEP_LAST, 1)


def test_overrides_from_parameters():
    params = {"qos.image.reliability": "reliable", "qos.image.depth": 2,
              "qos.image.durability": "", "other": 1}
    qos = qos_from_parameters("image", params)
    assert qos.reliability == ReliabilityPolicy.RELIABLE and qos.depth == 2
    assert qos.durability == DurabilityPolicy.VOLATILE
    assert image_qos().reliability == ReliabilityPolicy.BEST_EFFORT  # defaults untouched
    assert with_overrides(results_qos(), {"history": "keep_all"}).history == (
        HistoryPolicy.KEEP_ALL)


@pytest.mark.parametrize("overrides,match", [
    ({"reliability": "sometimes"}, "not one of: system_default, reliable, best_effort"),
    ({"depth": 0}, "positive integer"),
    ({"depth": "3"}, "positive integer"),
    ({"lifespan": 3}, "unknown QoS setting"),
])
def test_bad_overrides(overrides, match):
    with pytest.raises(InputError, match=match):
        with_overrides(image_qos(), overrides)
    with pytest.raises(InputError, match="unknown QoS profile"):
        qos_from_parameters("video", {})
