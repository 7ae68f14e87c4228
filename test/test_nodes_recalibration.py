"""`health.self_recalibration` in the stereo node, on the camera-bump scenario of
`stereo-dic make-bag` (a still plate; the right camera turns by 0.05 deg before frame 3).

The plate stands still, so the truth of every point's displacement is zero and the 3D error
of a pair is the RMS length of its dic/points displacements.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from nodes_helpers import frames_by_stamp, outputs_by_stamp, process_bag

from stereo_dic.cli.main import main as cli
from stereo_dic.core import state as st
from stereo_dic.nodes import clouds, diagnostics, graph
from stereo_dic.nodes.graph import NodeSpec
from stereo_dic.nodes.offline import OfflineGraph
from stereo_dic.ros.bag import read_messages
from stereo_dic.ros.image import stamp_to_ns
from stereo_dic.synthetic.truth import load_truth

pytestmark = pytest.mark.ros

FRAMES, BUMP_AT, BUMP_DEG = 6, 3, 0.05


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp("bump") / "bump"
    assert cli(["make-bag", "camera-bump", "--out", str(bag), "--width", "320", "--height",
                "256", "--frames", str(FRAMES), "--bump-frame", str(BUMP_AT), "--bump-deg",
                str(BUMP_DEG), "--quiet"]) == 0
    return bag


@pytest.fixture(scope="module")
def runs(bag):
    tmp = bag.parent
    params = tmp / "recalibrate.yaml"
    params.write_text("/**:\n  ros__parameters:\n    health.self_recalibration: rotation\n")
    return (load_truth(bag), process_bag(bag, tmp / "on", "--params", str(params)),
            process_bag(bag, tmp / "off"))


def _errors_um(run) -> list[float]:
    """RMS 3D error per pair (um): the plate stands still."""
    points = outputs_by_stamp(run / "results", ["/stereo/dic/points"])["/stereo/dic/points"]
    out = []
    for stamp in sorted(points):
        a, _ = clouds.read(points[stamp], ("dx", "dy", "dz"))
        ok = a["valid"]
        assert ok.mean() > 0.8
        out.append(1e6 * float(np.sqrt(np.mean(a["dx"][ok] ** 2 + a["dy"][ok] ** 2
                                               + a["dz"][ok] ** 2))))
    return out


def test_truth_is_a_still_plate_and_a_bumped_right_camera(runs):
    truth, on, _ = runs
    track = next(m for _, _, m in read_messages(on / "results", ["/stereo/left/dic/track"]))
    a, _ = clouds.read(track, ("x", "y"))
    px = np.c_[a["x"], a["y"]][a["valid"]]
    for k, frame in enumerate(truth.frames):
        d = truth.displacement(k, px)
        assert np.all(d[np.isfinite(d)] == 0.0) and np.isfinite(d).mean() > 0.8
        assert frame.faults["right_camera_moved"] == (k >= BUMP_AT)


def test_with_self_recalibration_the_error_returns_after_the_bump(runs):
    truth, on, _ = runs
    errors = _errors_um(on)  # measured 0, 4.0, 4.2 | 6.7, 6.6, 6.7 um
    before, after = errors[1:BUMP_AT], errors[BUMP_AT:]
    assert max(after) <= 2 * max(before), errors
    summary = json.loads((on / "summary.json").read_text())
    (fix,) = summary["recalibrated"]
    assert fix["camera"] == "right" and fix["stamp"] == truth.frames[BUMP_AT].stamp_ns
    assert fix["angle_deg"] == pytest.approx(BUMP_DEG, abs=0.002)  # measured 0.05007
    # the camera did move since its calibration: the pairs are still flagged
    flagged = ["camera_moved" in f["warnings"] for f in summary["frames"]]
    assert flagged == [k >= BUMP_AT for k in range(FRAMES)]
    # and /diagnostics said so: one recalibration status, then every pair carries it
    statuses = [s for _, _, msg in read_messages(on / "results", ["/diagnostics"])
                for s in msg.status]
    assert sum(s.name.endswith("stereo_node/recalibrated") for s in statuses) == 1
    pairs = [{kv.key: kv.value for kv in s.values} for s in statuses
             if s.name.endswith("stereo_node/pair")]
    assert [p.get("recalibrated", "").split(" ")[0] for p in pairs] == \
        [""] * BUMP_AT + ["right"] * (FRAMES - BUMP_AT)


def test_without_it_the_pairs_after_the_bump_are_flagged_and_wrong(runs):
    _, _, off = runs
    errors = _errors_um(off)  # measured 0, 4.0, 4.2 | 1045 um
    assert min(errors[BUMP_AT:]) > 100 * max(errors[1:BUMP_AT])
    summary = json.loads((off / "summary.json").read_text())
    assert summary["recalibrated"] == []
    flagged = ["camera_moved" in f["warnings"] for f in summary["frames"]]
    assert flagged == [k >= BUMP_AT for k in range(FRAMES)]


class _Graph:
    """The stereo graph in-process with self-recalibration on (and a state folder)."""

    def __init__(self, frames, state_dir=None, resume: bool = False) -> None:
        extra = {"health.self_recalibration": "rotation"}
        if state_dir is not None:
            extra |= {"state_dir": str(state_dir), "resume": resume}
        self.frames, self.points = frames, {}
        self.g = OfflineGraph([NodeSpec(s.kind, s.name, {**s.params, **extra})
                               if s.kind in ("tracker", "stereo") else s
                               for s in graph.stereo_graph()])
        self.g.bus.listeners.append(self._listen)
        for side in ("left", "right"):
            topic = f"/stereo/{side}/camera_info"
            self.g.deliver(topic, frames[0][1][topic])

    def _listen(self, topic, msg) -> None:
        if topic == "/stereo/dic/points":
            self.points[stamp_to_ns(msg.header.stamp)] = msg

    def pairs(self, ks) -> None:
        for k in ks:
            for side in ("left", "right"):
                topic = f"/stereo/{side}/image_raw"
                self.g.deliver(topic, self.frames[k][1][topic])


def test_a_resumed_stereo_node_keeps_the_self_recalibration(bag, tmp_path):
    """Stopped after the bump was corrected, resumed from its state folder: the later pairs
    are triangulated with the corrected rig, exactly as in an uninterrupted run (without the
    saved correction they would be ~1 mm off, see the test above)."""
    frames = frames_by_stamp(bag)
    straight = _Graph(frames)
    straight.pairs(range(FRAMES))
    straight.g.close()
    first = _Graph(frames, tmp_path / "state")
    first.pairs(range(BUMP_AT + 1))  # the bump and its correction
    first.g.close()
    saved = tmp_path / "state" / "stereo_node"
    (side, rotation), = st.load_corrections(saved, st.load_reference_state(saved))
    assert side == "right"
    assert np.degrees(np.arccos((np.trace(rotation) - 1) / 2)) == pytest.approx(BUMP_DEG,
                                                                                abs=0.002)
    second = _Graph(frames, tmp_path / "state", resume=True)
    session = second.g.node("stereo_node")._session
    assert session.reconstructor.recalibrated == "right"
    assert session.recalibrated.startswith("right 0.05")
    second.pairs(range(BUMP_AT + 1, FRAMES))
    second.g.close()
    assert sorted(second.points) == [frames[k][0] for k in range(BUMP_AT + 1, FRAMES)]
    for stamp, msg in second.points.items():
        a, _ = clouds.read(msg, clouds.POINT_FIELDS)
        b, _ = clouds.read(straight.points[stamp], clouds.POINT_FIELDS)
        np.testing.assert_array_equal(a["valid"], b["valid"])
        for name in ("x", "y", "z", "dx", "dy", "dz"):
            np.testing.assert_array_equal(a[name][a["valid"]], b[name][b["valid"]])
    # a damaged corrections file is refused, never half-used: the reference is given up, as
    # an ERROR, and a new one is taken
    (saved / st.CORRECTIONS).write_text('{"format": "stereo_dic.reference_state"')
    third = _Graph(frames, tmp_path / "state", resume=True)
    stereo = third.g.node("stereo_node")
    assert stereo.reference is None
    status = stereo.standing_statuses()[0]  # <node>/reference
    assert status.level == diagnostics.ERROR and "corrupt" in status.message
    third.g.close()
