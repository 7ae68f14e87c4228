"""Camera stamps that go back or jump (ros/stamps.py) and the reference id (ros/reference_id.py):
a stray stamp is refused and counted, a camera clock that restarted is re-synchronised onto the
other camera's stamps, and a change of reference is never silent."""
from __future__ import annotations

import numpy as np
import pytest

from stereo_dic.ros.reference_id import ERROR, OK, WARN, ReferenceLedger, reference_id
from stereo_dic.ros.stamps import StampGuard, StampMap

NS = 1_000_000_000
PERIOD = NS // 10  # 10 Hz


def _stream(guard, stamps, arrivals=None, partner=None):
    out = []
    for i, s in enumerate(stamps):
        out.append(guard.check(s, None if arrivals is None else arrivals[i], partner))
    return out


def test_a_steady_stream_is_accepted_as_it_is():
    g = StampGuard("left")
    verdicts = _stream(g, [NS + k * PERIOD for k in range(10)])
    assert all(v.accepted and v.stamp_ns == NS + k * PERIOD for k, v in enumerate(verdicts))
    assert not g.refused and g.resyncs == 0 and g.period_ns() == PERIOD


@pytest.mark.parametrize("stray, reason", [(0, "zero"), (NS + 2 * PERIOD, "out_of_order"),
                                           (NS + 3 * PERIOD, "out_of_order"),
                                           (NS + 10**18, "far"), (NS // 10, "far")])
@pytest.mark.parametrize("live", [False, True])
def test_one_stray_stamp_is_refused_and_counted(stray, reason, live):
    g = StampGuard("left")
    stamps = [NS + k * PERIOD for k in range(4)] + [stray] + \
        [NS + k * PERIOD for k in range(4, 10)]
    arrivals = [0.2 * k for k in range(len(stamps))] if live else None
    verdicts = _stream(g, stamps, arrivals)
    assert [v.accepted for v in verdicts] == [True] * 4 + [False] + [True] * 6
    assert [v.stamp_ns for v in verdicts if v.accepted] == [NS + k * PERIOD for k in range(10)]
    assert g.refused == {reason: 1} and g.resyncs == 0


def test_a_stray_first_image_does_not_set_the_clock():
    """The very first image is the stray (10^9 s away): the stream that follows is taken as it
    is, without an offset, once it is clear it goes on."""
    g = StampGuard("left")
    assert g.check(10**18).accepted  # nothing to judge it against yet
    verdicts = _stream(g, [NS + k * PERIOD for k in range(6)])
    assert [v.accepted for v in verdicts] == [False, False, True, True, True, True]
    assert [v.stamp_ns for v in verdicts[2:]] == [NS + k * PERIOD for k in range(2, 6)]
    assert g.offset_ns == 0 and g.resyncs == 0


def test_a_forward_gap_the_wall_clock_explains_is_no_stray():
    """Live: the camera paused for a minute (no trigger), then went on."""
    g = StampGuard("left")
    _stream(g, [NS + k * PERIOD for k in range(5)], [0.1 * k for k in range(5)])
    assert g.check(NS + 64 * NS, 60.5).accepted


@pytest.mark.parametrize("live", [False, True])
def test_a_restarted_camera_clock_is_resynchronised_onto_the_other_camera(live):
    """The right camera's clock restarts 5 minutes back (and its stamps go on): after three
    consistent images it continues the stream, each stamp equal to the left camera's of the
    same instant again; the first two are refused."""
    left, right = StampGuard("left"), StampGuard("right")
    back = 300 * NS
    base = 1000 * NS
    rate = 0.5  # a bag played at half speed: wall = stream / 2
    accepted = []
    for k in range(20):
        stamp = base + k * PERIOD
        wall = k * PERIOD / NS / rate if live else None
        raw_right = stamp - back if k >= 8 else stamp
        for guard, other, raw in ((left, right, stamp), (right, left, raw_right)):
            v = guard.check(raw, None if wall is None else wall + 0.003, other)
            if guard is right:
                accepted.append((k, v))
            else:
                assert v.accepted and v.stamp_ns == stamp
    ok = {k: v.stamp_ns for k, v in accepted if v.accepted}
    assert sorted(ok) == [*range(8), *range(10, 20)]
    assert all(ok[k] == base + k * PERIOD for k in ok)  # paired with the left stamps again
    assert right.refused == {"far": 2} and right.resyncs == 1
    assert right.offset_ns == back
    assert [v.resynced for k, v in accepted].count(True) == 1


def test_both_cameras_played_again_pair_again():
    """A bag looped: both cameras' stamps go back by the same 10 s; each is re-synchronised,
    and the pairs form again (equal stamps)."""
    left, right = StampGuard("left"), StampGuard("right")
    stamps = [NS + k * PERIOD for k in range(10)]
    out = {"left": [], "right": []}
    for s in stamps + stamps:
        for name, g, other in (("left", left, right), ("right", right, left)):
            v = g.check(s + (10 * NS if len(out[name]) < 10 else 0), None, other)
            out[name].append(v.stamp_ns if v.accepted else None)
    assert out["left"] == out["right"]
    later = [s for s in out["left"][10:] if s is not None]
    assert len(later) == 8 and later == sorted(later) and later[0] > out["left"][9]


def test_the_stamp_map_goes_both_ways_and_forgets_old_entries():
    m = StampMap(size=3)
    assert m.raw(5) == 5 and m.stream(5) == 5  # nothing re-synchronised: the identity
    for k in range(5):
        m.add(100 + k, k)
    assert m.raw(104) == 4 and m.stream(4) == 104
    assert m.raw(100) == 100  # forgotten


def test_the_reference_ledger_never_changes_silently():
    led = ReferenceLedger()
    assert not led.adopt("a") and led.level == OK  # the first reference
    assert not led.adopt("a")  # the same again (a resumed node)
    led.lost("the operator asked", operator=True)
    assert led.waiting and led.level == WARN
    assert led.adopt("b") and led.previous == "a" and led.level == WARN
    assert led.adopt("c") and led.level == ERROR and led.changes == 2  # no cause: an ERROR
    fresh = ReferenceLedger()
    fresh.lost("the saved state cannot be used")  # before any reference in this process
    assert fresh.adopt("d") and fresh.level == ERROR and "cannot be used" in fresh.message()
    assert fresh.values()["reference_id"] == "d"


def test_the_reference_id_follows_the_content():
    image = np.arange(64, dtype=np.uint8).reshape(8, 8)
    px = np.array([[1.0, 2.0], [3.0, 4.0]])
    valid = np.array([True, True])
    a = reference_id(5, image, px, px + 1, valid)
    assert a == reference_id(5, image.copy(), px.astype(np.float32), px + 1, valid)
    assert a.startswith("5-")
    assert a != reference_id(5, image, px, px + 2, valid)
    assert a != reference_id(6, image, px, px + 1, valid)
