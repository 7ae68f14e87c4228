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

"Every pair arrives" is about the network: 12,221 points per camera at 5 Hz is about what
this 2-core machine tracks when it is quiet, and on a loaded one the graph drops whole pairs
it cannot keep up with, as on one host (counted as ``busy`` by the stereo node, docs/live.md).
Those are allowed; a pair lost on the way (``unpaired``, ``not_tracked``, ``not_received``,
``timeout``) is not. Up to the first such drop the values are those of the offline run within
1e-5; after it within 2 um (a tracker that skipped frames starts from an older guess).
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
    print(f"{len(stamps) - len(missing)} of {len(stamps)} pairs delivered; dropped: {drops}")
    assert drops.get("busy", 0) == len(missing) == sum(drops.values()), (
        f"{len(missing)} pairs missing, the stereo node dropped {drops}\n" + _tail(tmp_path))
    # enough pairs to measure the link by (a quiet machine delivers nearly all; at a load of
    # 11 on the two cores 22 of 50 came)
    assert len(stamps) - len(missing) >= MEASURE_FROM + 10, _tail(tmp_path)
    live = outputs_by_stamp(recorded, [f"{ns}/dic/points"])[f"{ns}/dic/points"]
    offline = offline_from(bag, watch.reference, tmp_path)
    assert sorted(offline) == stamps
    delivered = sorted(live)
    compare(live, offline, delivered, exact_until=(missing[0] if missing else stamps[-1]))


def _tail(tmp_path) -> str:
    return (tmp_path / "graph.log").read_text(errors="replace")[-3000:]
