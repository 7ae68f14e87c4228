"""QoS profiles of the stereo_dic topics, and overrides from node parameters.

- images (subscriptions): sensor data - best effort, keep last 5, volatile. A best-effort
  subscriber also receives from reliable publishers (cameras, ``ros2 bag play``).
- results (track, points, strain, diagnostics): reliable, keep last 10, volatile.
- latched (camera_info, seeds, reference state): reliable, transient local, keep last 1, so
  a node started later still gets the last message.

Importing rclpy.qos does not start DDS.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from stereo_dic.errors import InputError

IMAGE_DEPTH = 5
RESULTS_DEPTH = 10


def image_qos() -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=IMAGE_DEPTH,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def results_qos() -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=RESULTS_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos() -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


PROFILES = {"image": image_qos, "results": results_qos, "latched": latched_qos}

_POLICIES: dict[str, tuple[str, type]] = {
    "reliability": ("reliability", ReliabilityPolicy),
    "durability": ("durability", DurabilityPolicy),
    "history": ("history", HistoryPolicy),
}


def _policy(key: str, value: Any):
    attr, enum = _POLICIES[key]
    if isinstance(value, enum):
        return value
    name = str(value).strip().upper().replace("-", "_")
    try:
        return enum[name]
    except KeyError:
        choices = ", ".join(m.name.lower() for m in enum if m.name != "UNKNOWN")
        raise InputError(f"QoS {key} {value!r} is not one of: {choices}") from None


def with_overrides(profile: QoSProfile, overrides: Mapping[str, Any]) -> QoSProfile:
    """A copy of ``profile`` with keys reliability / durability / history / depth replaced.

    Values are policy names as in ROS parameters ("reliable", "best_effort",
    "transient_local", "volatile", "keep_last", "keep_all") or the depth as an integer.
    Empty values are ignored, so unset string parameters leave the default.
    """
    kwargs = {"history": profile.history, "depth": profile.depth,
              "reliability": profile.reliability, "durability": profile.durability}
    for key, value in overrides.items():
        if value is None or value == "":
            continue
        if key == "depth":
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"QoS depth must be a positive integer, got {value!r}")
            kwargs["depth"] = value
        elif key in _POLICIES:
            kwargs[_POLICIES[key][0]] = _policy(key, value)
        else:
            raise InputError(f"unknown QoS setting {key!r}; use reliability, durability, "
                             "history or depth")
    return QoSProfile(**kwargs)


def qos_from_parameters(kind: str, parameters: Mapping[str, Any], *,
                        prefix: str | None = None) -> QoSProfile:
    """Profile ``kind`` (image, results, latched) with overrides read from parameters named
    ``<prefix>.reliability`` etc. (prefix defaults to ``qos.<kind>``)."""
    if kind not in PROFILES:
        raise InputError(f"unknown QoS profile {kind!r}; use {', '.join(PROFILES)}")
    prefix = prefix or f"qos.{kind}"
    overrides = {key: parameters[f"{prefix}.{key}"] for key in (*_POLICIES, "depth")
                 if f"{prefix}.{key}" in parameters}
    return with_overrides(PROFILES[kind](), overrides)
