"""Two "hosts" on this machine: network namespaces joined by a veth pair (shared by the
multi-host test and benchmarks/network.py; docs/multihost.md).

``TwoHosts`` makes the namespaces ``camera`` and ``processing`` with 10.<d>.0.1 and 10.<d>.0.2
on the two ends of the veth pair (a multicast route on it for DDS discovery, optionally a
``tc`` rate limit), runs commands inside either, reads the link's byte counters, and removes
everything on exit. Nothing in a namespace can reach another machine: its only interfaces are
its loopback and its end of the veth pair. DDS in both goes over UDP (``multihost_env``): the
shared-memory transport would still work between namespaces of one kernel (/dev/shm is
shared) and hide the network.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path

SIDES = ("camera", "processing")
WATCH = Path(__file__).with_name("multihost_watch.py")


def unavailable() -> str | None:
    """Why namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); not root here"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    probe = f"sdic_probe_{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode:
        return f"ip netns add failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def multihost_env(base: Mapping[str, str], domain_id: int) -> dict[str, str]:
    """The environment of every process in either namespace: DDS over UDP only (the project's
    multi-host profile), discovery by multicast on the veth subnet."""
    from stereo_dic.ros.dds import MULTIHOST_PROFILE, PROFILE_VARIABLES
    env = dict(base)
    env.update({v: str(MULTIHOST_PROFILE) for v in PROFILE_VARIABLES})
    env.update(FASTDDS_BUILTIN_TRANSPORTS="UDPv4", ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET",
               ROS_DOMAIN_ID=str(domain_id))
    env.pop("ROS_STATIC_PEERS", None)
    return env


class TwoHosts:
    """The two namespaces; a context manager that always removes them."""

    def __init__(self, domain_id: int, *, rate: str | None = "1gbit") -> None:
        tag = f"{os.getpid() % 100000}"
        self.ns = {"camera": f"sdic_cam_{tag}", "processing": f"sdic_proc_{tag}"}
        self.dev = {"camera": f"sdc{tag}", "processing": f"sdp{tag}"}
        self.address = {"camera": f"10.{domain_id}.0.1", "processing": f"10.{domain_id}.0.2"}
        self.rate = rate

    def __enter__(self) -> TwoHosts:
        try:
            for side in SIDES:
                _ip("netns", "add", self.ns[side])
            _ip("link", "add", self.dev["camera"], "netns", self.ns["camera"], "type", "veth",
                "peer", "name", self.dev["processing"], "netns", self.ns["processing"])
            for side in SIDES:
                ns, dev = self.ns[side], self.dev[side]
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("-n", ns, "addr", "add", f"{self.address[side]}/24", "dev", dev)
                _ip("-n", ns, "link", "set", dev, "up")
                _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev)  # DDS discovery
                if self.rate:  # a 1 GbE link: its rate, a 1 MB queue
                    subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev,
                                    "root", "tbf", "rate", self.rate, "burst", "256kb",
                                    "limit", "1mb"], check=True, capture_output=True)
        except BaseException:
            self.close()
            raise
        return self

    def command(self, side: str, cmd: Sequence[str]) -> list[str]:
        """``cmd`` run inside namespace ``side``."""
        return ["ip", "netns", "exec", self.ns[side], *cmd]

    def link_bytes(self) -> int:
        """Bytes through the veth pair so far, both directions (the camera end's counters)."""
        out = subprocess.run(["ip", "-n", self.ns["camera"], "-s", "-j", "link", "show", "dev",
                              self.dev["camera"]], check=True, capture_output=True, text=True)
        stats = json.loads(out.stdout)[0]["stats64"]
        return int(stats["rx"]["bytes"]) + int(stats["tx"]["bytes"])

    def close(self) -> None:
        for side in SIDES:  # deleting a namespace deletes its end of the veth pair, and both
            subprocess.run(["ip", "netns", "del", self.ns[side]], capture_output=True)

    def __exit__(self, *exc) -> None:
        self.close()


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)
