"""Stereo synchronizer: exact (TimeSynchronizer) and approximate semantics, drops, queues."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import Image

from stereo_dic.errors import InputError
from stereo_dic.ros.image import ns_to_stamp
from stereo_dic.ros.sync import PairSynchronizer, StereoSynchronizer

MS = 1_000_000


def collector(**kw):
    pairs: list[tuple[int, int]] = []
    sync = PairSynchronizer(lambda a, b: pairs.append((a.stamp_ns, b.stamp_ns)), **kw)
    return sync, pairs


def feed(sync, events):
    """events: ('L'|'R', stamp_ns) in arrival order; the payload is (side, stamp)."""
    for side, stamp in events:
        (sync.add_left if side == "L" else sync.add_right)(stamp, (side, stamp))


def test_exact_pairs_equal_stamps_in_any_arrival_order():
    sync, pairs = collector()
    feed(sync, [("L", 10), ("L", 20), ("R", 10), ("R", 20), ("R", 30), ("L", 30)])
    assert pairs == [(10, 10), (20, 20), (30, 30)]
    assert (sync.pairs, sync.dropped_left, sync.dropped_right) == (3, 0, 0)


def test_exact_drops_older_incomplete_and_late_items():
    sync, pairs = collector()
    # left 10 never gets a partner, right 15 neither; 20 pairs and clears both
    feed(sync, [("L", 10), ("R", 15), ("L", 20), ("R", 20)])
    assert pairs == [(20, 20)]
    assert (sync.dropped_left, sync.dropped_right) == (1, 1)
    feed(sync, [("R", 10)])  # older than a pair already emitted
    assert sync.dropped_right == 2 and sync.pending() == (0, 0)
    feed(sync, [("L", 40)])
    sync.flush()
    assert sync.dropped_left == 2 and sync.pairs == 1


def test_exact_queue_size_bounds_the_waiting_stamps():
    sync, pairs = collector(queue_size=3)
    feed(sync, [("L", t) for t in (1, 2, 3, 4, 5)])
    assert sync.dropped_left == 2 and sync.pending() == (3, 0)
    feed(sync, [("R", 1)])  # stamp 1 was pushed out: the oldest (this one) goes again
    assert pairs == [] and sync.pending() == (3, 0) and sync.dropped_right == 1
    feed(sync, [("R", 4)])
    assert pairs == [(4, 4)]
    assert sync.dropped_left == 3 and sync.dropped_right == 1 and sync.pending() == (1, 0)


def test_exact_duplicate_stamp_on_one_side_keeps_the_first():
    sync, pairs = collector()
    got = []
    sync._callback = lambda a, b: got.append((a.payload, b.payload))
    sync.add_left(5, "first")
    sync.add_left(5, "second")
    sync.add_right(5, "r")
    assert got == [("first", "r")] and sync.dropped_left == 1


def test_approximate_pairs_within_slop_and_prefers_the_closest():
    sync, pairs = collector(slop_s=0.010)
    # right 8 ms is within slop of left 0 but left 10 is closer to it
    feed(sync, [("L", 0), ("R", 8 * MS), ("L", 10 * MS), ("R", 19 * MS), ("L", 20 * MS)])
    sync.flush()
    assert pairs == [(10 * MS, 8 * MS), (20 * MS, 19 * MS)]
    assert (sync.dropped_left, sync.dropped_right) == (1, 0)


def test_approximate_waits_until_no_closer_item_can_come():
    sync, pairs = collector(slop_s=0.010)
    feed(sync, [("L", 0), ("R", 3 * MS)])
    assert pairs == []  # a left frame at 3 ms might still arrive
    feed(sync, [("L", 40 * MS)])
    assert pairs == [(0, 3 * MS)]
    feed(sync, [("R", 40 * MS)])  # exact stamps need no wait
    assert pairs == [(0, 3 * MS), (40 * MS, 40 * MS)]


def test_approximate_drops_out_of_slop_and_never_reuses():
    sync, pairs = collector(slop_s=0.005)
    feed(sync, [("L", 0), ("R", 50 * MS), ("L", 51 * MS), ("L", 52 * MS), ("R", 53 * MS),
                ("R", 100 * MS), ("L", 100 * MS)])
    sync.flush()
    assert pairs == [(51 * MS, 50 * MS), (52 * MS, 53 * MS), (100 * MS, 100 * MS)]
    assert (sync.dropped_left, sync.dropped_right) == (1, 0)
    used = [s for p in pairs for s in p]
    assert len(set(pairs)) == len(pairs) and len(used) == 6


def test_approximate_queue_overflow_drops_oldest():
    sync, pairs = collector(slop_s=0.001, queue_size=2)
    feed(sync, [("L", t * 10 * MS) for t in range(5)])
    assert sync.dropped_left == 3 and sync.pending() == (2, 0)


def test_bad_settings():
    with pytest.raises(InputError):
        PairSynchronizer(lambda a, b: None, slop_s=-1)
    with pytest.raises(InputError):
        PairSynchronizer(lambda a, b: None, queue_size=0)


def image(stamp_ns: int, frame: str) -> Image:
    msg = Image()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame
    return msg


def test_stereo_synchronizer_on_messages():
    got = []
    sync = StereoSynchronizer(lambda lft, rgt: got.append((lft, rgt)), slop_s=0.002)
    sync.add_left(image(1_000 * MS, "l"))
    sync.add_right(image(1_001 * MS, "r"))
    sync.add_right(image(1_100 * MS, "r"))
    sync.add_left(image(1_200 * MS, "l"))
    sync.flush()
    assert len(got) == 1 and got[0][0].header.frame_id == "l"
    assert got[0][1].header.stamp.nanosec == 1 * MS
    assert (sync.pairs, sync.dropped_left, sync.dropped_right) == (1, 1, 1)


@settings(max_examples=200, deadline=None)
@given(left=st.lists(st.integers(0, 1000), max_size=30),
       right=st.lists(st.integers(0, 1000), max_size=30),
       slop=st.sampled_from([0, 3, 20]), interleave=st.randoms())
def test_fuzz_invariants(left, right, slop, interleave):
    """Every item is paired at most once or dropped; pairs are within slop and in order."""
    left, right = sorted(left), sorted(right)
    events = [("L", t) for t in left] + [("R", t) for t in right]
    # random interleaving that keeps each stream in order
    order = sorted(range(len(events)), key=lambda i: (interleave.random(), i))
    streams = {"L": iter(left), "R": iter(right)}
    arrival = [(events[i][0], next(streams[events[i][0]])) for i in order]
    got = []
    sync = PairSynchronizer(lambda a, b: got.append((a.payload, b.payload)), slop_s=slop * 1e-9,
                            queue_size=50)
    feed(sync, arrival)
    sync.flush()
    assert sync.pairs == len(got)
    assert sync.pairs + sync.dropped_left == len(left)
    assert sync.pairs + sync.dropped_right == len(right)
    for (ls, lt), (rs, rt) in got:
        assert (ls, rs) == ("L", "R") and abs(lt - rt) <= slop
    assert [p[0][1] for p in got] == sorted(p[0][1] for p in got)
    if slop == 0:  # exact mode with in-order streams pairs every common stamp once
        common = sorted(set(left) & set(right))
        assert [p[0][1] for p in got] == common
