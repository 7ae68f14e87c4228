"""No stuck states: the graph gets out of every failure by itself (in-process, deterministic).

The node objects run on the offline bus, which keeps latched messages for nodes that start
later, as DDS does: a tracker restarted without any state of its own takes up the current
reference, a reference pair that cannot be matched is replaced by the next pair, stray stamps
are refused and a camera clock that restarts is followed (the reference is kept), and a
tracker that cannot track a requested image answers at once so both cameras move on.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
from nodes_helpers import frames_by_stamp
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.errors import InputError
from stereo_dic.nodes import clouds, graph
from stereo_dic.nodes.offline import OfflineGraph
from stereo_dic.ros.image import ns_to_stamp, stamp_to_ns

pytestmark = pytest.mark.ros
NS = "/stereo"
N = 8
MOTIONS = [PlateMotion((3e-5 * k, 0.0, 5e-5 * k), 2e-4 * k) for k in range(N)]


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    bag = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(bag, MOTIONS, width=192, height=160)
    return frames_by_stamp(bag)


class Run:
    def __init__(self, frames, *, tiles: int = 1) -> None:
        self.frames = frames
        self.g = OfflineGraph(graph.stereo_graph(tiles=tiles))
        self.points: dict[int, object] = {}
        self.warnings: list[str] = []  # what /diagnostics said at WARN or worse
        self.reference_ids: list[str] = []  # of the pairs' statuses
        self.g.bus.listeners.append(self._listen)
        for side in ("left", "right"):
            self.g.deliver(f"{NS}/{side}/camera_info", frames[0][1][f"{NS}/{side}/camera_info"])

    def _listen(self, topic, msg) -> None:
        if topic == f"{NS}/dic/points":
            self.points[stamp_to_ns(msg.header.stamp)] = msg
        elif topic == "/diagnostics":
            self.warnings += [s.message for s in msg.status if s.level >= b"\x01"]
            self.reference_ids += [kv.value for s in msg.status if s.name.endswith("/pair")
                                   for kv in s.values if kv.key == "reference_id"]

    def pair(self, k: int, *, shift_ns: int = 0) -> None:
        for side in ("left", "right"):
            msg = self.frames[k][1][f"{NS}/{side}/image_raw"]
            if shift_ns:
                msg = copy.deepcopy(msg)
                msg.header.stamp = ns_to_stamp(stamp_to_ns(msg.header.stamp) + shift_ns)
            self.g.deliver(f"{NS}/{side}/image_raw", msg)

    def close(self) -> None:
        self.g.close()


def _dz(msg) -> np.ndarray:
    a, _ = clouds.read(msg, ("dz",))
    return a["dz"][a["valid"]]


@pytest.fixture
def straight(frames):
    run = Run(frames)
    for k in range(N):
        run.pair(k)
    run.close()
    assert len(run.points) == N
    return run.points


@pytest.mark.parametrize("name", ["left_tracker", "right_tracker"])
def test_a_restarted_tracker_takes_up_the_current_reference(frames, straight, name):
    run = Run(frames)
    for k in range(4):
        run.pair(k)
    node = run.g.restart(name)  # no state of its own: only the latched topics
    assert node.tracker is not None and node.reference_ns == frames[0][0]
    for k in range(4, N):
        run.pair(k)
    run.close()
    assert sorted(run.points) == [f[0] for f in frames]  # no pair lost, no new reference
    for k in range(4, N):
        stamp = frames[k][0]
        # from the reference again, not from the last frame: the same motion within noise
        assert np.abs(np.median(_dz(run.points[stamp])) - MOTIONS[k].translation[2]) < 2e-6
        assert np.abs(np.median(_dz(run.points[stamp])) - np.median(_dz(straight[stamp]))) \
            < 1e-6


def test_a_reference_pair_that_cannot_be_matched_is_replaced_by_the_next(frames, monkeypatch):
    from stereo_dic.nodes import stereo_node
    real = stereo_node._match
    calls = []

    def failing_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise InputError("no SIFT seeds between the two images")
        return real(*args, **kwargs)

    monkeypatch.setattr(stereo_node, "_match", failing_once)
    run = Run(frames)
    for k in range(N):
        run.pair(k)
    run.close()
    assert len(calls) == 2
    assert sorted(run.points) == [f[0] for f in frames[1:]]  # pair 1 became the reference
    assert np.abs(_dz(run.points[frames[1][0]])).max() < 1e-6
    assert any("could not be matched" in w for w in run.warnings), run.warnings


def _image(frames, k: int, side: str, *, stamp_ns: int | None = None):
    msg = frames[k][1][f"{NS}/{side}/image_raw"]
    if stamp_ns is not None:
        msg = copy.deepcopy(msg)
        msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


def _reference_ids(run: Run) -> set[str]:
    """The reference_id of every pair's status."""
    return set(run.reference_ids)


def test_stray_stamps_change_nothing_but_a_counter(frames, straight):
    """One left image stamped 0 and one right image 10^9 s away, among the pairs: refused and
    counted by the stereo node and the trackers; every pair as in a run without them."""
    run = Run(frames)
    for k in range(N):
        if k == 3:
            run.g.deliver(f"{NS}/left/image_raw", _image(frames, 2, "left", stamp_ns=0))
        if k == 5:
            far = frames[4][0] + 10**9 * 10**9
            run.g.deliver(f"{NS}/right/image_raw", _image(frames, 4, "right", stamp_ns=far))
        run.pair(k)
    stereo = run.g.node("stereo_node")
    counts = dict(stereo.health.dropped_by_cause)
    trackers = [dict(run.g.node(n).health.dropped_by_cause)
                for n in ("left_tracker", "right_tracker")]
    run.close()
    assert sorted(run.points) == [f[0] for f in frames]
    for stamp, msg in run.points.items():
        a, _ = clouds.read(msg, clouds.POINT_FIELDS)
        b, _ = clouds.read(straight[stamp], clouds.POINT_FIELDS)
        np.testing.assert_array_equal(a["dz"], b["dz"])
    assert counts == {"left_stamp_zero": 1, "right_stamp_far": 1}, counts
    assert trackers == [{"stamp_zero": 1}, {"stamp_far": 1}]
    assert len(_reference_ids(run)) == 1


def test_a_camera_clock_restart_keeps_the_reference(frames, straight):
    """The right camera's clock restarts after pair 3: its stamps start again from 0.1 s and
    go on. Its first images of the new clock are refused (counted) until it is clear the
    clock goes on, then it is re-synchronised onto the left camera's stamps: the pairs form
    again, measured from the same reference."""
    run = Run(frames)
    back = frames[4][0] - 100_000_000
    for k in range(N):
        if k < 4:
            run.pair(k)
            continue
        run.g.deliver(f"{NS}/right/image_raw",
                      _image(frames, k, "right", stamp_ns=frames[k][0] - back))
        run.g.deliver(f"{NS}/left/image_raw", _image(frames, k, "left"))
    stereo = run.g.node("stereo_node")
    run.close()
    confirmed = 4 + 2  # the third image of the new clock confirms it
    assert sorted(run.points) == [f[0] for k, f in enumerate(frames) if k < 4 or k >= confirmed]
    assert stereo.health.dropped_by_cause.get("right_stamp_far") == 2
    assert any("clock restarted" in w for w in run.warnings), run.warnings
    assert len(_reference_ids(run)) == 1
    for k in range(confirmed, N):
        stamp = frames[k][0]
        assert np.abs(np.median(_dz(run.points[stamp])) - np.median(_dz(straight[stamp]))) \
            < 1e-6


def test_a_bag_played_again_keeps_the_reference(frames):
    """Both cameras' stamps go back by 10 s (the bag played again): a clock event, not a new
    test; after re-synchronising, the replayed pairs are measured from the first reference."""
    run = Run(frames)
    for k in range(4):
        run.pair(k, shift_ns=10_000_000_000)
    for k in range(N):  # the bag played again: 10 s earlier stamps
        run.pair(k)
    run.close()
    assert len(run.points) == 4 + N - 2  # the first two replayed pairs confirm the clock
    assert any("clock restarted" in w for w in run.warnings), run.warnings
    assert len(_reference_ids(run)) == 1
    replayed = sorted(run.points)[4:]
    for k, stamp in zip(range(2, N), replayed, strict=True):
        assert np.abs(np.median(_dz(run.points[stamp])) - MOTIONS[k].translation[2]) < 2e-6


def _one_image_missed(frames, tracker: str, *, tiles: int = 1):
    """Pairs 0-7, but ``tracker``'s connection drops the right image of pair 3."""
    run = Run(frames, tiles=tiles)
    for k in range(3):
        run.pair(k)
    node = run.g.node(tracker)
    run.g.bus.detach(node)
    run.g.deliver(f"{NS}/right/image_raw", frames[3][1][f"{NS}/right/image_raw"])
    run.g.bus.attach(node)
    run.g.deliver(f"{NS}/left/image_raw", frames[3][1][f"{NS}/left/image_raw"])
    for k in range(4, N):
        run.pair(k)
    stereo = run.g.node("stereo_node")
    stereo.publish_health()
    run.close()
    return run, node, stereo


def test_an_image_the_tracker_never_got_leaves_its_pair_unpaired(frames):
    """The right tracker misses an image: the stereo node learns of images from the trackers
    (docs/multihost.md), so it never sees that one; the left image stays unpaired, is counted,
    and the next pairs go on."""
    run, right, stereo = _one_image_missed(frames, "right_tracker")
    assert sorted(run.points) == [f[0] for f in frames if f[0] != frames[3][0]]
    assert stereo.health.dropped_by_cause == {"unpaired": 1}
    assert right.health.dropped_by_cause == {}


def test_a_requested_image_that_never_came_is_answered_at_once(frames):
    """A tile misses an image the camera's first tile announced: asked for it, it answers
    'not tracked' as soon as a later image arrives, the pair is dropped, and the next pairs
    go on."""
    run, tile, stereo = _one_image_missed(frames, "right_tracker_1", tiles=2)
    assert sorted(run.points) == [f[0] for f in frames if f[0] != frames[3][0]]
    assert stereo.health.dropped_by_cause == {"not_tracked": 1}
    assert tile.health.dropped_by_cause == {"not_received": 1}


def test_a_tile_that_missed_its_image_drops_the_pair_whole(frames):
    """Two tiles per camera, one of them misses an image: the pair is dropped and counted, not
    published with that tile's half of the grid invalid."""
    run, tile, stereo = _one_image_missed(frames, "right_tracker_1", tiles=2)
    assert sorted(run.points) == [f[0] for f in frames if f[0] != frames[3][0]]
    assert stereo.health.dropped_by_cause == {"not_tracked": 1}
    valid = [clouds.read(m, ("z",))[0]["valid"].mean() for m in run.points.values()]
    assert min(valid) > 0.8, valid
    assert tile.health.dropped_by_cause == {"not_received": 1}
