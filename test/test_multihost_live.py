"""The graph over two hosts (docs/multihost.md), as two network namespaces of this machine
joined by a veth pair limited to 1 Gbit/s: the camera host plays a 1224x1024 stereo bag at
5 Hz and runs the trackers (`stereo-dic run --only trackers`), the processing host the stereo,
strain and gauges nodes (`--only stereo,strain,gauges`) and a subscriber recording
dic/points. DDS goes over UDP between them; every parameter is the default.

The camera host plays the first pairs (one becomes the reference; more than one, since a
player that exits right after its last image cannot resend what the link lost of it) and the
rest of the stream once the reference is set up (the stereo match takes seconds, and on a
loaded machine longer than the graph's catch-up window `max_lag_s`), so that every pair after
it is tracked in order, as offline.
After the reference pair the images stay on the camera host: what crosses the link per pair
(both directions, every byte of the veth's counters: tracks, statistics, headers, requests,
DDS' own traffic) is below 10 % of one image pair, every pair arrives, and the values are
those of `stereo-dic process` (the same graph on one host) within 1e-5.

Every pair after the reference is delivered: at 12,221 points per camera and 5 Hz the
trackers take 130-170 ms of the 200 ms between pairs on this quiet 2-core machine, and the
pairs that arrive during a moment's slowness wait and are worked off (docs/live.md, pacing).
On a machine loaded by other work the graph drops whole pairs it cannot keep up with
(``busy``): the test then fails and says so, with the stereo node's drops by cause and its
measured track times.
"""
from __future__ import annotations

import os
import time

import pytest
from live_harness import bag_stamps, compare, offline_from, stereo_dic, warm_kernel_cache
from netns_harness import TwoHosts, Watch, multihost_env, split_bag, start, stop, unavailable
from nodes_helpers import outputs_by_stamp

pytestmark = [pytest.mark.ros, pytest.mark.slow]
WIDTH, HEIGHT, RATE_HZ, PAIRS = 1224, 1024, 5.0, 50
DOMAIN_ID = 61
IMAGE_PAIR_BYTES = 2 * WIDTH * HEIGHT  # mono8
MEASURE_FROM = 5  # pairs after the reference before the link is measured (the seeds went)
FIRST = 3  # pairs played before the reference is set up


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    from stereo_dic.synthetic.plate_stream import rigid_motions, write_plate_bag
    path = tmp_path_factory.mktemp("multihost") / "plate_1224x1024"
    write_plate_bag(path, rigid_motions(PAIRS), width=WIDTH, height=HEIGHT, rate_hz=RATE_HZ)
    return path


def test_two_hosts_exchange_no_images_after_the_reference(bag, tmp_path, ros_env):
    reason = unavailable()
    if reason:
        pytest.skip(f"two hosts as network namespaces: {reason}")
    warm_kernel_cache()
    stamps = bag_stamps(PAIRS, RATE_HZ)
    first, stream = split_bag(bag, tmp_path, stamps[FIRST])
    ns = f"/multihost_{os.getpid()}"
    env = multihost_env(ros_env, DOMAIN_ID)
    recorded = tmp_path / "points"
    log = open(tmp_path / "graph.log", "w")  # noqa: SIM115 - closed below
    procs = []
    with TwoHosts(DOMAIN_ID) as hosts:
        try:
            watch = Watch(hosts, "processing", ns, env, points=recorded, link=hosts.link_bytes,
                          stereo=True, stderr=log)
            procs.append(watch.proc)
            assert watch.ready.wait(60), "the watcher did not start"
            procs.append(start(hosts, "processing", stereo_dic(
                "run", "--processes", "--only", "stereo,strain,gauges", "--namespace", ns),
                env, log))
            procs.append(start(hosts, "camera", stereo_dic(
                "run", "--processes", "--only", "trackers", "--namespace", ns), env, log))
            # the player waits for both image subscribers: the left tracker and the stereo
            # node (choosing its reference pair), i.e. for discovery across the link
            player = start(hosts, "camera", stereo_dic(
                "play", str(first), "--namespace", ns, "--wait-subscribers", "2",
                "--wait-timeout", "120"), env, log)
            assert player.wait(timeout=180) == 0, _tail(tmp_path)
            assert watch.wait_reference(120) in stamps[:FIRST - 1], _tail(tmp_path)
            player = start(hosts, "camera", stereo_dic(  # the trackers' subscriptions only
                "play", str(stream), "--namespace", ns, "--wait-subscribers", "1"), env, log)
            assert player.wait(timeout=PAIRS / RATE_HZ + 120) == 0, _tail(tmp_path)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and stamps[-1] not in watch.points:
                time.sleep(0.2)
            time.sleep(2.0)
        finally:
            stop(procs[::-1])
            watch.done.wait(10)
            log.close()
    last = max(watch.link)
    per_pair = (watch.link[last] - watch.link[MEASURE_FROM]) / (last - MEASURE_FROM)
    print(f"link: {per_pair / 1e3:.1f} kB per pair after the reference = "
          f"{100 * per_pair / IMAGE_PAIR_BYTES:.1f} % of an image pair")
    assert per_pair < 0.1 * IMAGE_PAIR_BYTES, f"{per_pair:.0f} B per pair"
    stamps = [s for s in stamps if s >= watch.reference]  # the reference and every one after
    missing = sorted(set(stamps) - set(watch.points))
    drops = {k.removeprefix("dropped_"): int(v) for k, v in watch.stereo.items()
             if k.startswith("dropped_") and k != "dropped_frames"}
    pace = {k.removeprefix("pace_"): v for k, v in watch.stereo.items() if k.startswith("pace_")}
    print(f"{len(stamps) - len(missing)} of {len(stamps)} pairs delivered; dropped: {drops}; "
          f"missing (pairs after the reference): {[stamps.index(s) for s in missing]}; "
          f"pace: {pace}")
    assert not missing, (f"{len(missing)} pairs missing, the stereo node dropped {drops} "
                         f"(busy: the machine could not keep up; pace {pace})\n" + _tail(tmp_path))
    live = outputs_by_stamp(recorded, [f"{ns}/dic/points"])[f"{ns}/dic/points"]
    offline = offline_from(bag, watch.reference, tmp_path)
    assert sorted(offline) == stamps
    compare(live, offline, stamps, exact_until=stamps[-1])


def _tail(tmp_path) -> str:
    return (tmp_path / "graph.log").read_text(errors="replace")[-3000:]
