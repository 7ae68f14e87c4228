"""The graph over two hosts (docs/multihost.md), as two network namespaces of this machine
joined by a veth pair limited to 1 Gbit/s: the camera host plays a 1224x1024 stereo bag at
5 Hz and runs the trackers (`stereo-dic run --only trackers`), the processing host the stereo,
strain and gauges nodes (`--only stereo,strain,gauges`) and a subscriber recording
dic/points. DDS goes over UDP between them; every parameter is the default.

After the reference pair the images stay on the camera host: what crosses the link per pair
(both directions, every byte of the veth's counters: tracks, statistics, headers, requests,
DDS' own traffic) is below 10 % of one image pair, every pair arrives, and the values are
those of `stereo-dic process` (the same graph on one host) within 1e-5.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from live_harness import bag_stamps, compare, offline_from, stereo_dic, warm_kernel_cache
from netns_harness import WATCH, TwoHosts, multihost_env, unavailable
from nodes_helpers import outputs_by_stamp

pytestmark = [pytest.mark.ros, pytest.mark.slow]
WIDTH, HEIGHT, RATE_HZ, PAIRS = 1224, 1024, 5.0, 50
DOMAIN_ID = 61
IMAGE_PAIR_BYTES = 2 * WIDTH * HEIGHT  # mono8
MEASURE_FROM = 3  # pairs after the reference before the link is measured (the seeds went)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    from stereo_dic.synthetic.plate_stream import rigid_motions, write_plate_bag
    path = tmp_path_factory.mktemp("multihost") / "plate_1224x1024"
    write_plate_bag(path, rigid_motions(PAIRS), width=WIDTH, height=HEIGHT, rate_hz=RATE_HZ)
    return path


class Lines:
    """The watcher's stdout, read on a thread: the reference, each cloud, the link then."""

    def __init__(self, proc: subprocess.Popen, hosts: TwoHosts) -> None:
        self.reference: int | None = None
        self.points: list[int] = []
        self.link: dict[int, int] = {}  # clouds after the reference -> link bytes then
        self.ready = threading.Event()
        self._thread = threading.Thread(target=self._read, args=(proc, hosts), daemon=True)
        self._thread.start()

    def _read(self, proc, hosts) -> None:
        for line in proc.stdout:
            word, *rest = line.split()
            if word == "ready":
                self.ready.set()
            elif word == "reference":
                self.reference = int(rest[0])
            elif word == "points":
                self.points.append(int(rest[0]))
                if self.reference is not None:
                    after = sum(s >= self.reference for s in self.points)
                    self.link[after] = hosts.link_bytes()


def _start(hosts: TwoHosts, side: str, cmd, env, log) -> subprocess.Popen:
    return subprocess.Popen(hosts.command(side, cmd), env=env, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True, text=True)


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def test_two_hosts_exchange_no_images_after_the_reference(bag, tmp_path, ros_env):
    reason = unavailable()
    if reason:
        pytest.skip(f"two hosts as network namespaces: {reason}")
    warm_kernel_cache()
    ns = f"/multihost_{os.getpid()}"
    env = multihost_env(ros_env, DOMAIN_ID)
    recorded = tmp_path / "points"
    log = open(tmp_path / "graph.log", "w")  # noqa: SIM115 - closed below
    procs: list[subprocess.Popen] = []
    with TwoHosts(DOMAIN_ID) as hosts:
        try:
            watcher = subprocess.Popen(
                hosts.command("processing", [sys.executable, str(WATCH), "--namespace", ns,
                                             "--points", str(recorded)]),
                env=env, stdout=subprocess.PIPE, stderr=log, text=True,
                start_new_session=True)
            procs.append(watcher)
            lines = Lines(watcher, hosts)
            assert lines.ready.wait(60), "the watcher did not start"
            procs.append(_start(hosts, "processing", stereo_dic(
                "run", "--processes", "--only", "stereo,strain,gauges", "--namespace", ns),
                env, log))
            procs.append(_start(hosts, "camera", stereo_dic(
                "run", "--processes", "--only", "trackers", "--namespace", ns), env, log))
            # the player waits for both image subscribers: the left tracker and the stereo
            # node (choosing its reference pair), i.e. for discovery across the link
            player = _start(hosts, "camera", stereo_dic(
                "play", str(bag), "--namespace", ns, "--wait-subscribers", "2",
                "--wait-timeout", "120"), env, log)
            assert player.wait(timeout=PAIRS / RATE_HZ + 180) == 0, _tail(tmp_path)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and lines.points[-1:] != bag_stamps(
                    PAIRS, RATE_HZ)[-1:]:
                time.sleep(0.2)
            time.sleep(2.0)
        finally:
            _stop(procs[::-1])
            log.close()
    assert lines.reference is not None, _tail(tmp_path)
    after = [s for s in bag_stamps(PAIRS, RATE_HZ) if s >= lines.reference]
    assert len(after) >= 40, f"the reference was pair {PAIRS - len(after)}"
    missing = sorted(set(after) - set(lines.points))
    assert not missing, f"{len(missing)} pairs after the reference missing: {missing[:5]}\n" \
        + _tail(tmp_path)
    last = max(lines.link)
    per_pair = (lines.link[last] - lines.link[MEASURE_FROM]) / (last - MEASURE_FROM)
    print(f"link: {per_pair / 1e3:.1f} kB per pair after the reference = "
          f"{100 * per_pair / IMAGE_PAIR_BYTES:.1f} % of an image pair")
    assert per_pair < 0.1 * IMAGE_PAIR_BYTES, f"{per_pair:.0f} B per pair"
    live = outputs_by_stamp(recorded, [f"{ns}/dic/points"])[f"{ns}/dic/points"]
    offline = offline_from(bag, lines.reference, tmp_path)
    assert sorted(offline) == after
    compare(live, offline, after, exact_until=after[-1])


def _tail(tmp_path: Path) -> str:
    return (tmp_path / "graph.log").read_text(errors="replace")[-3000:]

