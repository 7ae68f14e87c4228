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
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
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


class Watch:
    """A ``multihost_watch.py`` process inside a namespace, its stdout read on a thread: the
    reference, when each cloud (or left image) came, the counts at its end; ``link`` (if
    given) is read as each cloud after the reference comes (clouds after it -> bytes)."""

    def __init__(self, hosts: TwoHosts, side: str, namespace: str, env, *, points: Path | None
                 = None, count: Sequence[str] = (), link: Callable[[], int] | None = None,
                 stereo: bool = False, stderr=None) -> None:
        cmd = [sys.executable, str(WATCH), "--namespace", namespace]
        cmd += ["--stereo"] if stereo else []
        cmd += ["--points", str(points)] if points else []
        cmd += ["--count", *count] if count else []
        self.proc = subprocess.Popen(hosts.command(side, cmd), env=env, stdout=subprocess.PIPE,
                                     stderr=stderr, text=True, start_new_session=True)
        self.reference: int | None = None
        self.points: dict[int, float] = {}  # stamp -> monotonic arrival
        self.images: dict[int, float] = {}
        self.counts: dict[str, list[int]] = {}
        self.stereo: dict[str, str] = {}  # the stereo node's last status values
        self.link: dict[int, int] = {}
        self._link = link
        self.ready, self.done = threading.Event(), threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            word, _, rest = line.strip().partition(" ")
            if word == "ready":
                self.ready.set()
            elif word == "reference":
                self.reference = int(rest)
            elif word in ("points", "image"):
                stamp, at = rest.split()
                (self.points if word == "points" else self.images)[int(stamp)] = float(at)
                if word == "points" and self.reference is not None and self._link:
                    self.link[sum(s >= self.reference for s in self.points)] = self._link()
            elif word == "counts":
                self.counts = json.loads(rest)
            elif word == "stereo":
                self.stereo = json.loads(rest)
        self.done.set()

    def wait_reference(self, timeout: float) -> int | None:
        deadline = time.monotonic() + timeout
        while self.reference is None and time.monotonic() < deadline:
            time.sleep(0.1)
        return self.reference


def start(hosts: TwoHosts, side: str, cmd: Sequence[str], env, log) -> subprocess.Popen:
    """``cmd`` in namespace ``side``, in a process group of its own (a SIGINT stops it all)."""
    return subprocess.Popen(hosts.command(side, cmd), env=env, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True, text=True)


def stop(procs: Sequence[subprocess.Popen]) -> None:
    """SIGINT each process group, SIGKILL what is left after 30 s."""
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def split_bag(bag: Path, folder: Path, first_ns: int) -> tuple[Path, Path]:
    """The first pairs (everything stamped before ``first_ns``: the reference is one of them)
    and the rest, as bags."""
    from stereo_dic.ros.bag import BagWriter, read_raw
    parts = (folder / "first_pairs", folder / "stream")
    with BagWriter(parts[0], storage="mcap") as head, BagWriter(parts[1], storage="mcap") as tail:
        for topic, msgtype, stamp, raw in read_raw(bag):
            (head if stamp < first_ns else tail).write_raw(topic, msgtype, raw, stamp)
    return parts
