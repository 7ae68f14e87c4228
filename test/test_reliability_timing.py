"""Timing faults: unsynchronised pairs, repeated and out-of-order stamps, a camera that stops,
bursts. Sync logic directly, then the real nodes in-process."""
from __future__ import annotations

import copy

import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from nodes_helpers import GraphRun, frames_by_stamp
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.ros.image import ns_to_stamp, stamp_to_ns
from stereo_dic.ros.sync import PairSynchronizer, StaleWatch

pytestmark = pytest.mark.ros
NS = "/stereo"
MS = 1_000_000


# ---------------------------------------------------------------- the synchroniser

@settings(max_examples=200, deadline=None)
@given(hs.lists(hs.integers(0, 400), max_size=40), hs.lists(hs.integers(0, 400), max_size=40),
       hs.sampled_from([0, 3, 10]), hs.integers(1, 6))
def test_pairs_are_never_mismatched_and_every_item_is_accounted_for(lefts, rights, slop_ms,
                                                                    queue):
    """Random arrival order, duplicates, gaps: a pair is within the slop and never reuses an
    item; every item is paired, dropped (counted) or still pending."""
    pairs = []
    sync = PairSynchronizer(lambda a, b: pairs.append((a, b)), slop_s=slop_ms / 1000,
                            queue_size=queue)
    events = sorted([(t, 0, i) for i, t in enumerate(lefts)]
                    + [(t + 1, 1, i) for i, t in enumerate(rights)])
    for _t, side, i in events:
        stamp = (lefts[i] if side == 0 else rights[i]) * MS
        (sync.add_left if side == 0 else sync.add_right)(stamp, (side, i))
    sync.flush()
    used = set()
    for a, b in pairs:
        assert a.payload[0] == 0 and b.payload[0] == 1
        assert abs(a.stamp_ns - b.stamp_ns) <= slop_ms * MS
        assert a.payload not in used and b.payload not in used
        used |= {a.payload, b.payload}
    assert 2 * len(pairs) + sync.dropped_left + sync.dropped_right == len(lefts) + len(rights)
    emitted = [a.stamp_ns for a, _ in pairs]
    assert emitted == sorted(emitted)  # pairs come out in stamp order


def test_an_offset_camera_pairs_only_within_the_slop():
    pairs = []
    exact = PairSynchronizer(lambda a, b: pairs.append((a, b)))
    for k in range(20):
        exact.add_left(k * 100 * MS, k)
        exact.add_right(k * 100 * MS + 37 * MS, k)  # a free-running right camera
    exact.flush()
    assert pairs == [] and exact.dropped_left == 20 and exact.dropped_right == 20
    approx = PairSynchronizer(lambda a, b: pairs.append((a, b)), slop_s=0.04)
    for k in range(20):
        approx.add_left(k * 100 * MS, k)
        approx.add_right(k * 100 * MS + 37 * MS, k)
    approx.flush()
    assert [(a.payload, b.payload) for a, b in pairs] == [(k, k) for k in range(20)]


# ---------------------------------------------------------------- stale cameras

def test_stale_watch_names_the_camera_that_stopped():
    w = StaleWatch(("left", "right"), timeout_s=1.0)
    for k in range(30):
        w.seen("left", k * 100 * MS)
        if k < 10:
            w.seen("right", k * 100 * MS)
        if k < 15:
            assert w.stale() == []
    (warning,) = w.stale()
    assert warning.startswith("right_stale") and "2.0 s" in warning
    w.seen("right", 29 * 100 * MS)
    assert w.stale() == []
    # both stopped: only a clock can tell
    assert w.stale(now_ns=29 * 100 * MS + 500 * MS) == []
    assert [s.split(":")[0] for s in w.stale(now_ns=29 * 100 * MS + 3000 * MS)] == [
        "left_stale", "right_stale"]
    never = StaleWatch(("left", "right"), timeout_s=1.0)
    for k in range(30):
        never.seen("left", k * 100 * MS)
    assert never.stale()[0].startswith("right_stale")


# ---------------------------------------------------------------- the real nodes

MOTIONS = [PlateMotion((1e-4 * k, 0.0, 2e-4 * k), 0.0005 * k) for k in range(5)]


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    bag = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(bag, MOTIONS, width=192, height=160)
    return frames_by_stamp(bag)


class Run(GraphRun):
    def __init__(self, frames) -> None:
        super().__init__(NS)
        self.frames = frames
        for side in ("left", "right"):
            self.deliver(f"{side}/camera_info", frames[0][1][f"{NS}/{side}/camera_info"])

    def image(self, side: str, k: int, *, stamp_ns: int | None = None) -> None:
        msg = self.frames[k][1][f"{NS}/{side}/image_raw"]
        if stamp_ns is not None:
            msg = copy.deepcopy(msg)
            msg.header.stamp = ns_to_stamp(stamp_ns)
        self.deliver(f"{side}/image_raw", msg)

    def pair(self, k: int) -> None:
        self.image("left", k)
        self.image("right", k)

    def stamps(self, topic: str = "dic/points") -> list[int]:
        return [stamp_to_ns(m.header.stamp) for m in self.emitted(topic)]


@pytest.fixture
def run(frames):
    r = Run(frames)
    yield r
    r.close()


def test_repeated_and_out_of_order_frames_are_dropped_not_reprocessed(run, frames):
    for k in (0, 1, 1, 3, 2, 4):  # a repeated pair, then one that arrives late
        run.pair(k)
    stamps = run.stamps()
    assert stamps == sorted(set(stamps)), stamps  # each stamp once, in order
    assert stamps == [frames[k][0] for k in (0, 1, 3, 4)]
    for name in ("left_tracker", "right_tracker"):
        assert run.g.node(name).health.dropped_frames == 2, name


def test_a_right_camera_that_stops_gives_a_stale_warning_and_bounded_queues(run, frames):
    run.pair(0)
    run.pair(1)
    stereo = run.g.node("stereo_node")
    t0 = frames[1][0]
    for j in range(1, 60):  # 6 s of left images only, a burst with no partner
        run.image("left", 2 + j % 3, stamp_ns=t0 + j * 100 * MS)
    assert len(run.stamps()) == 2  # nothing paired with a missing camera
    assert any(w.startswith("right_stale") for w in stereo.health.warnings), \
        stereo.health.warnings
    status = run.diagnostics_of("stereo_node")
    assert status.level == b"\x01" and "right_stale" in status.message
    # every queue stayed bounded, and what could not pair was counted
    assert max(len(q) for q in stereo.images.values()) <= 8
    assert sum(stereo.schedule._sync.pending()) <= 30 and stereo.schedule.pending <= 2
    assert stereo.health.dropped_by_cause["unpaired"] >= 59 - 30
    assert stereo.health.dropped_frames >= 59 - 30
    # the camera comes back: pairs resume and the warning clears
    late = t0 + 60 * 100 * MS
    run.image("left", 4, stamp_ns=late)
    run.image("right", 4, stamp_ns=late)
    assert run.stamps()[-1] == late
    assert not any("stale" in w for w in stereo.health.warnings)


def test_live_image_qos_keeps_only_the_newest_frames():
    from rclpy.qos import HistoryPolicy

    from stereo_dic.nodes.common import IMAGE_QOS
    assert IMAGE_QOS.history == HistoryPolicy.KEEP_LAST and IMAGE_QOS.depth <= 10


def test_both_cameras_stopping_is_noticed_by_the_live_health_timer(run, monkeypatch):
    """No stamp lags another when both cameras stop: a live node's once-a-second health timer
    watches the wall-clock time since each camera's last image instead."""
    run.pair(0)
    run.pair(1)
    stereo = run.g.node("stereo_node")
    stereo.health.warnings = []
    real = __import__("time").monotonic_ns
    stereo.bus = None  # live: the timer's call, published on DDS in the graph's own context
    stereo.publish_health()
    assert not any("stale" in w for w in stereo.health.warnings)
    monkeypatch.setattr("stereo_dic.nodes.stereo_node.time.monotonic_ns",
                        lambda: real() + 3_000_000_000)
    stereo.publish_health()
    assert sorted(w.split(":")[0] for w in stereo.health.warnings) == ["left_stale",
                                                                       "right_stale"]
