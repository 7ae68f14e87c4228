"""Bad messages to the real node objects (in-process, as the offline driver runs them): each is
rejected with a log line and a diagnostic, counted, and the node carries on."""
from __future__ import annotations

import array
import copy
import math

import numpy as np
import pytest
from nodes_helpers import GraphRun, frames_by_stamp
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.nodes import clouds
from stereo_dic.nodes.graph import NodeSpec
from stereo_dic.nodes.offline import OfflineGraph
from stereo_dic.ros.image import array_to_image

pytestmark = pytest.mark.ros

NS = "/stereo"
MOTIONS = [PlateMotion(), PlateMotion((1e-4, 0.0, 2e-4), 0.0005),
           PlateMotion((2e-4, 0.0, 4e-4), 0.001), PlateMotion((3e-4, 0.0, 6e-4), 0.0015)]


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """[(stamp, {topic: msg})] of a small stereo bag with camera_info."""
    bag = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(bag, MOTIONS, width=224, height=176)
    return frames_by_stamp(bag)


class Run(GraphRun):
    """The stereo graph on a local bus, recording what it emits."""

    def pair(self, msgs: dict, *, infos: bool = True) -> None:
        if infos:
            for side in ("left", "right"):
                self.deliver(f"{side}/camera_info", msgs[f"{NS}/{side}/camera_info"])
        for side in ("left", "right"):
            self.deliver(f"{side}/image_raw", msgs[f"{NS}/{side}/image_raw"])

    def points(self) -> list:
        return self.emitted("dic/points")

    def node(self, name: str):
        return self.g.node(name)


@pytest.fixture
def run():
    r = Run()
    yield r
    r.close()


def _image(frames, k: int, side: str):
    return copy.deepcopy(frames[k][1][f"{NS}/{side}/image_raw"])


def _bad_images(good):
    """Ways an Image can be broken, each (label, message, expected words in the reason)."""
    cases = []
    m = copy.deepcopy(good)
    m.encoding = "yuv422_yuy2"
    cases.append(("encoding", m, "unsupported image encoding"))
    m = copy.deepcopy(good)
    m.step = good.width - 1
    cases.append(("step", m, "step"))
    m = copy.deepcopy(good)
    m.data = array.array("B", bytes(good.data)[: len(good.data) // 2])
    cases.append(("truncated", m, "fewer than step*height"))
    m = copy.deepcopy(good)
    m.height, m.width, m.step = 100_000, 100_000, 100_000  # claims 10 Gpx, carries 80 kB
    cases.append(("huge", m, "exceeds the limit"))
    m = copy.deepcopy(good)
    m.height = 0
    cases.append(("zero", m, "zero size"))
    small = array_to_image(np.zeros((good.height // 2, good.width // 2), np.uint8),
                           stamp_ns=0)
    small.header = copy.deepcopy(good.header)
    cases.append(("size", small, "shape"))
    return cases


def _stamped(msg, frames, k):
    msg.header.stamp = copy.deepcopy(frames[k][1][f"{NS}/left/image_raw"].header.stamp)
    return msg


def test_bad_images_are_rejected_counted_and_tracking_goes_on(run, frames, capfd):
    run.pair(frames[0][1])
    assert len(run.points()) == 1
    tracker = run.node("left_tracker")
    cases = _bad_images(_image(frames, 1, "left"))
    for count, (label, bad, words) in enumerate(cases, start=1):
        run.deliver("left/image_raw", _stamped(bad, frames, 1))
        assert tracker.health.rejected_messages == count, label
        assert words in tracker.health.last_error, label
    run.deliver("right/image_raw", _image(frames, 1, "right"))
    status = run.diagnostics_of("left_tracker")
    assert status.level == b"\x01" and f"rejected {len(cases)} message" in status.message
    values = {kv.key: kv.value for kv in status.values}
    assert values["rejected_messages"] == str(len(cases))
    assert "message rejected" in capfd.readouterr().err  # the (throttled) log line
    # the next good pairs are tracked and triangulated as if nothing had happened
    for k in (2, 3):
        run.pair(frames[k][1], infos=False)
    assert [clouds_stamp(m) for m in run.points()] == [frames[k][0] for k in (0, 2, 3)]
    p, _ = clouds.read(run.points()[-1], ("dz",))
    assert p["valid"].mean() > 0.8
    assert np.abs(p["dz"][p["valid"]] - MOTIONS[3].translation[2]).max() < 1e-5


def test_a_bad_right_image_never_pairs_with_a_good_left_one(run, frames):
    run.pair(frames[0][1])
    bad = _bad_images(_image(frames, 1, "right"))[2][1]  # truncated
    run.deliver("left/image_raw", _image(frames, 1, "left"))
    run.deliver("right/image_raw", _stamped(bad, frames, 1))
    run.pair(frames[2][1], infos=False)
    stamps = [clouds_stamp(m) for m in run.points()]
    assert stamps == [frames[0][0], frames[2][0]]  # frame 1 is missing, not mismatched
    assert run.node("right_tracker").health.rejected_messages == 1


def clouds_stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _broken_info(good, label: str):
    info = copy.deepcopy(good)
    if label == "nan_focal":
        info.k[0] = math.nan
    elif label == "zero_focal":
        info.k[0] = 0.0
    elif label == "inf_k":
        info.k[2] = math.inf
    elif label == "bad_model":
        info.distortion_model = "fisheye_of_doom"
    elif label == "short_d":
        info.d = [0.0, 0.0]
    return info


def test_bad_camera_infos_are_rejected_and_a_good_one_still_works(run, frames):
    good_left = frames[0][1][f"{NS}/left/camera_info"]
    stereo = run.node("stereo_node")
    labels = ["nan_focal", "zero_focal", "inf_k", "bad_model", "short_d"]
    for count, label in enumerate(labels, start=1):
        run.deliver("left/camera_info", _broken_info(good_left, label))
        assert stereo.health.rejected_messages == count, label
        assert "camera_info" in stereo.health.last_error, label
    run.deliver("right/camera_info", frames[0][1][f"{NS}/right/camera_info"])
    for side in ("left", "right"):
        run.deliver(f"{side}/image_raw", _image(frames, 0, side))
    assert run.points() == []  # never triangulated without a valid calibration
    # a good calibration arrives (latched topics are re-sent on reconnect): work starts
    run.pair(frames[1][1])
    run.pair(frames[2][1], infos=False)
    assert len(run.points()) >= 1


def test_a_camera_info_of_another_image_size_is_refused(run, frames):
    info = copy.deepcopy(frames[0][1][f"{NS}/left/camera_info"])
    info.width, info.height = info.width * 2, info.height * 2  # valid, but not these images
    run.deliver("left/camera_info", info)
    run.deliver("right/camera_info", frames[0][1][f"{NS}/right/camera_info"])
    for side in ("left", "right"):
        run.deliver(f"{side}/image_raw", _image(frames, 0, side))
    stereo = run.node("stereo_node")
    assert stereo.health.rejected_messages >= 1 and "size" in stereo.health.last_error
    assert run.points() == []


@pytest.mark.parametrize("missing", ["u", "zncc", "valid"])
def test_a_track_without_its_fields_is_rejected(run, frames, missing):
    """The stereo node's track input is the packed track (nodes/wire.py)."""
    from stereo_dic.ros import packed
    run.pair(frames[0][1])
    track = next(m for t, m in run.out if t == f"{NS}/left/dic/track_packed")
    p = packed.unpack(track, "track")
    bad = packed.pack(p.header, "track", p.grid_shape,
                      {k: v for k, v in p.arrays.items() if k != missing}, p.meta)
    stereo = run.node("stereo_node")
    run.deliver("left/dic/track_packed", bad)
    assert stereo.health.rejected_messages == 1 and missing in stereo.health.last_error
    run.pair(frames[1][1], infos=False)
    assert len(run.points()) == 2


def test_a_truncated_cloud_is_rejected_by_the_strain_node(run, frames):
    run.pair(frames[0][1])
    points = run.points()[-1]
    bad = copy.deepcopy(points)
    bad.data = array.array("B", bytes(points.data)[:10])
    strain = run.node("strain_node")
    run.deliver("dic/points", bad)
    assert strain.health.rejected_messages == 1 and "bytes" in strain.health.last_error
    bad = copy.deepcopy(points)
    bad.height, bad.width = 100_000, 100_000
    run.deliver("dic/points", bad)
    assert strain.health.rejected_messages == 2


def test_a_2d_tracker_alone_survives_a_burst_of_garbage(frames):
    good = [_image(frames, k, "left") for k in range(3)]
    with OfflineGraph([NodeSpec("tracker", "left_tracker", {"camera": "left",
                                                            "mode": "2d"})]) as g:
        out = []
        g.bus.listeners.append(lambda t, m: out.append(t))
        node = g.node("left_tracker")
        g.deliver(f"{NS}/left/image_raw", good[0])
        garbage = [c[1] for c in _bad_images(good[1])] * 5
        for m in garbage:
            g.deliver(f"{NS}/left/image_raw", _stamped(m, frames, 1))
        g.deliver(f"{NS}/left/image_raw", good[2])
        assert node.health.rejected_messages == len(garbage)
        assert out.count(f"{NS}/left/dic/track") == 2
