"""Shared fixtures. Anything that may start DDS stays on loopback in a domain of its own."""
from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

# Set before any test imports rclpy: loopback only, and a domain that parallel runs don't share.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(5, 95)))
os.environ.setdefault("NUMBA_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".numba_cache"))

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The public test images beside the checkout (never written to)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"public test data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def ros_env(monkeypatch) -> dict[str, str]:
    """Environment for a child process that starts DDS: loopback and a fresh domain id."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(random.randint(5, 95))
    return env
