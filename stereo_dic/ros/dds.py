"""Fast DDS settings for large images, for the processes stereo_dic starts itself.

``fastdds_large_images.xml`` (beside this module, installed with the package) gives a Fast DDS
participant a 32 MB shared-memory segment instead of the built-in 0.5 MB, which is what makes
1-10 MB images arrive between processes on one host, best effort or reliable (docs/live.md).
``large_image_environment`` adds it to an environment unless the user chose a profile of
their own or another middleware; ``use_large_image_transport`` applies it to this process
before rclpy starts (every node's ``main`` and ``stereo-dic run``/``play`` call it), and lets
the process reuse its image buffers (``stereo_dic.ros.memory``), whatever the middleware.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, MutableMapping
from pathlib import Path

PROFILE = Path(__file__).with_name("fastdds_large_images.xml")
#: UDPv4 only, large socket buffers: every process of a graph over several hosts (docs/multihost.md)
MULTIHOST_PROFILE = Path(__file__).with_name("fastdds_multihost.xml")
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
FAST_DDS = "rmw_fastrtps_cpp"


def wants_profile(env: Mapping[str, str]) -> bool:
    """Fast DDS is the middleware (the default of Jazzy) and no profile file is set."""
    rmw = env.get("RMW_IMPLEMENTATION", "") or FAST_DDS
    return rmw == FAST_DDS and not any(env.get(v) for v in PROFILE_VARIABLES)


def large_image_environment(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """A copy of ``env`` (default: this process's) with the large-image profile set."""
    out = dict(os.environ if env is None else env)
    if wants_profile(out):
        for variable in PROFILE_VARIABLES:  # Fast DDS 2.x reads the first, 3.x the second
            out[variable] = str(PROFILE)
    return out


def use_large_image_transport(environ: MutableMapping[str, str] | None = None) -> bool:
    """Set the profile in this process's environment (before rclpy.init); True when set."""
    from stereo_dic.ros.memory import reuse_large_buffers
    reuse_large_buffers()
    environ = os.environ if environ is None else environ
    if not wants_profile(environ):
        return False
    for variable in PROFILE_VARIABLES:
        environ[variable] = str(PROFILE)
    return True
