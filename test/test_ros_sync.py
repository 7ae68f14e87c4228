"""Stereo synchronizer: exact (TimeSynchronizer) and approximate semantics, drops, queues."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import Image

from stereo_dic.errors import InputError
from stereo_dic.ros.image import ns_to_stamp
from stereo_dic.ros.sync import (
    AUTO_SLOP,
    PairSynchronizer,
    StereoSynchronizer,
    pair_stamps,
    timing_offset_warning,
)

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
    assert PairSynchronizer(lambda a, b: None, slop_s=AUTO_SLOP).auto  # negative: auto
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


# ------------------------------------------------------------------ free-running cameras

PERIOD = 100 * MS  # 10 Hz
#: right camera offsets of a free-running pair of cameras (0.5-4 ms) and one at 30 ms
FREE_RUNNING = [0.6, 3.9, 1.2, 0.5, 2.8, 4.0, 30.0, 1.7, 3.1, 0.9, 2.2, 3.6]


def free_running_events(offsets_ms=FREE_RUNNING, period=PERIOD):
    """Arrival order of two free-running cameras: each image arrives at its stamp."""
    events = []
    for k, off in enumerate(offsets_ms):
        events += [("L", k * period), ("R", k * period + round(off * MS))]
    return sorted(events, key=lambda e: e[1])


def test_auto_pairs_every_free_running_pair_and_flags_the_odd_one():
    sync, pairs = collector(slop_s=AUTO_SLOP)
    feed(sync, free_running_events())
    sync.flush()
    expected = [(k * PERIOD, k * PERIOD + round(off * MS)) for k, off in enumerate(FREE_RUNNING)]
    assert pairs == expected
    assert (sync.dropped_left, sync.dropped_right) == (0, 0)
    assert sync.period_ns == PERIOD and sync.window_ns() == PERIOD // 2
    flagged = [k for k, (lft, rgt) in enumerate(pairs) if sync.timing_warning(lft, rgt)]
    assert flagged == [FREE_RUNNING.index(30.0)]
    assert "timing_offset" in sync.timing_warning(*pairs[flagged[0]])
    values = sync.values()
    assert values["frame_period_ms"] == 100.0 and values["sync_window_ms"] == 50.0
    assert values["stamp_offset_ms_max"] == 30.0


def test_auto_decides_a_close_pair_without_waiting_for_the_next_frame():
    """After the period is known a pair closer than a quarter period is emitted at once (the
    live graph does not wait a frame), a farther one when the next frame shows it is best."""
    sync, pairs = collector(slop_s=AUTO_SLOP)
    feed(sync, free_running_events([1.0, 2.0]))
    assert pairs == [(0, MS), (PERIOD, PERIOD + 2 * MS)]
    feed(sync, [("L", 2 * PERIOD), ("R", 2 * PERIOD + 30 * MS)])
    assert len(pairs) == 2  # 30 ms: a later left image could still be closer
    feed(sync, [("L", 3 * PERIOD)])
    assert pairs[-1] == (2 * PERIOD, 2 * PERIOD + 30 * MS)


def test_auto_pairs_equal_stamps_at_once_like_exact_mode():
    sync, pairs = collector(slop_s=AUTO_SLOP)
    feed(sync, [("L", 0), ("R", 0)])
    assert pairs == [(0, 0)]  # no period known yet, equal stamps need none


def test_exact_mode_says_why_free_running_cameras_never_pair():
    sync, pairs = collector()
    feed(sync, free_running_events())
    assert pairs == []
    reason = sync.no_pair_reason()
    assert reason.startswith("no_pair:") and "sync_slop" in reason and "-1" in reason
    assert "0.5-30.0 ms apart" in reason or "0.5-4.0 ms apart" in reason


def test_auto_says_when_the_camera_clocks_differ():
    """Two cameras whose clocks differ by a minute: nothing pairs, and the reason says so
    (a constant offset below the stream's span would pair by nearest stamp instead)."""
    events = [(side, t if side == "L" else t + 60_000 * MS)
              for side, t in free_running_events([1.0] * 6)]
    sync, pairs = collector(slop_s=AUTO_SLOP)
    feed(sync, events)
    assert pairs == []
    reason = sync.no_pair_reason()
    assert "ms apart" in reason and "clocks" in reason and "window is 50 ms" in reason


def test_no_pair_reason_is_silent_while_pairs_form():
    sync, _ = collector(slop_s=AUTO_SLOP)
    feed(sync, free_running_events())
    assert sync.no_pair_reason() is None


def test_pair_stamps_is_the_synchronizer_rule_on_complete_streams():
    events = free_running_events()
    left = [t for s, t in events if s == "L"]
    right = [t for s, t in events if s == "R"]
    sync, pairs = collector(slop_s=AUTO_SLOP)
    feed(sync, events)
    sync.flush()
    assert pair_stamps(left, right, AUTO_SLOP) == pairs
    assert pair_stamps(left, right, 0.0) == []
    assert len(pair_stamps(left, right, 0.005)) == len(FREE_RUNNING) - 1  # 30 ms is out


def test_timing_offset_threshold_is_a_tenth_of_the_period():
    assert timing_offset_warning(10 * MS, PERIOD) is None
    assert timing_offset_warning(-11 * MS, PERIOD).startswith("timing_offset: right image -11.0")
    assert timing_offset_warning(30 * MS, None) is None  # period unknown: no claim


def test_auto_never_pairs_a_repeated_stamp_waiting_in_the_queue():
    sync, pairs = collector(slop_s=AUTO_SLOP)
    feed(sync, [("L", 0), ("R", MS), ("L", PERIOD), ("L", PERIOD), ("R", PERIOD + MS),
                ("R", 2 * PERIOD + MS), ("L", 2 * PERIOD)])
    sync.flush()
    assert pairs == [(0, MS), (PERIOD, PERIOD + MS), (2 * PERIOD, 2 * PERIOD + MS)]
    assert (sync.dropped_left, sync.dropped_right) == (1, 0)


@settings(max_examples=200, deadline=None)
@given(left=st.lists(st.integers(0, 2000), max_size=30),
       right=st.lists(st.integers(0, 2000), max_size=30), interleave=st.randoms())
def test_fuzz_invariants_of_the_automatic_window(left, right, interleave):
    """Auto: every item is paired at most once or dropped, pairs come in order, and no pair
    is farther apart than the window when it was formed."""
    left, right = sorted(set(left)), sorted(set(right))
    events = [("L", t) for t in left] + [("R", t) for t in right]
    order = sorted(range(len(events)), key=lambda i: (interleave.random(), i))
    streams = {"L": iter(left), "R": iter(right)}
    got, windows = [], []

    def paired(a, b):
        got.append((a.stamp_ns, b.stamp_ns))
        windows.append(sync.window_ns(final=True))
    sync = PairSynchronizer(paired, slop_s=AUTO_SLOP, queue_size=50)
    feed(sync, [(events[i][0], next(streams[events[i][0]])) for i in order])
    sync.flush()
    assert sync.pairs + sync.dropped_left == len(left)
    assert sync.pairs + sync.dropped_right == len(right)
    assert [p[0] for p in got] == sorted(p[0] for p in got)
    assert len({p[0] for p in got}) == len(got) == len({p[1] for p in got})
    for (lt, rt), window in zip(got, windows, strict=True):
        assert abs(lt - rt) <= window
