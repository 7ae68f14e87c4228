"""The live graph as a user runs it: `stereo-dic run --processes`, then `stereo-dic play` of a
100-pair 1024x768 stereo bag (10 s at 10 Hz; 50 renderings played forth and back) without
waiting for anybody (the nodes are still starting). An
independent subscriber records dic/points; the results are compared with `stereo-dic process`
of the same bag from the live graph's reference pair.

Every parameter and every QoS is the default (the default grid: subset 21, step 10, 7,500
points per camera at 1024 x 768), and the player does not wait for the graph.

At 5 Hz the graph keeps up: nearly every pair after the reference arrives, with the values of
the offline run. At 10 Hz it cannot: it drops whole pairs, counts them, and every pair it does
publish is complete and as accurate as offline (a tracker that skipped frames starts from an
older guess, so the values differ within the measurement's noise, not more).
"""
from __future__ import annotations

import pytest
from live_harness import LiveRun, bag_stamps, compare, offline_from

from stereo_dic.synthetic.plate_stream import ping_pong, rigid_motions, write_plate_bag

pytestmark = pytest.mark.ros
PAIRS = 100
RATE_HZ = 10.0


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("live") / "plate_1024x768"
    write_plate_bag(path, rigid_motions(PAIRS // 2), width=1024, height=768, rate_hz=RATE_HZ,
                    order=ping_pong(PAIRS // 2, PAIRS))
    return path


def live_run(bag, tmp_path, ros_env, rate: float):
    with LiveRun(bag, tmp_path / "live.log", ros_env, rate=rate) as run:
        run.play()
        rc = run.wait_played(timeout=PAIRS / (RATE_HZ * rate) + 60, settle_s=6.0)
        log = run.log()
        assert rc == 0, log[-3000:]
        got = run.watcher.got
    assert got.reference_ns is not None and got.points, log[-3000:]
    return got, log


def offline(bag, got, tmp_path):
    return offline_from(bag, got.reference_ns, tmp_path)


def test_at_5_hz_nearly_every_pair_arrives_with_the_offline_values(bag, tmp_path, ros_env):
    got, log = live_run(bag, tmp_path, ros_env, rate=0.5)
    after = [s for s in bag_stamps(PAIRS, RATE_HZ) if s >= got.reference_ns]
    delivered = [s for s in after if s in got.points]
    assert len(after) >= 50, f"the graph took {PAIRS - len(after)} of {PAIRS} pairs to start"
    assert len(delivered) >= 0.9 * len(after), (
        f"{len(delivered)} of {len(after)} pairs after the reference\n{log[-3000:]}")
    gaps = [s for s in after if s not in got.points]
    compare(got.points, offline(bag, got, tmp_path), delivered,
            exact_until=(gaps[0] if gaps else after[-1]))


def test_at_10_hz_whole_pairs_are_dropped_and_counted_never_half(bag, tmp_path, ros_env):
    got, log = live_run(bag, tmp_path, ros_env, rate=1.0)
    after = [s for s in bag_stamps(PAIRS, RATE_HZ) if s >= got.reference_ns]
    delivered = [s for s in after if s in got.points]
    assert len(delivered) >= 5, log[-3000:]
    compare(got.points, offline(bag, got, tmp_path), delivered, exact_until=None)
    stereo = next(v for k, v in got.diagnostics.items() if k.endswith("/stereo_node"))
    dropped = int(stereo["dropped_frames"])
    frames = int(stereo["frames"])
    assert frames == len(delivered)
    # every pair after the reference is accounted for: published or counted as dropped
    assert frames + dropped >= len(after) - 2, stereo
