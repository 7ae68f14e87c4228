"""Live nodes resumed from their state directory, in-process: the graph is stopped
after a few pairs, a fresh graph (new node objects, new rclpy context) is started with
``resume: true`` and the same ``state_dir``, takes up the saved reference states, and the rest
of the pairs give exactly the uninterrupted results."""
from __future__ import annotations

import numpy as np
import pytest
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.core import state as st
from stereo_dic.nodes import clouds, diagnostics, graph
from stereo_dic.nodes.graph import NodeSpec
from stereo_dic.nodes.offline import OfflineGraph
from stereo_dic.ros.bag import read_messages
from stereo_dic.ros.image import stamp_to_ns

pytestmark = pytest.mark.ros
NS = "/stereo"
N = 7
CUT = 3  # pairs done before the stop
TRACKERS = ("left_tracker", "right_tracker")


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    bag = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(bag, [PlateMotion((3e-5 * k, 0.0, 5e-5 * k), 2e-4 * k) for k in range(N)],
                    width=160, height=128)
    by_stamp: dict[int, dict] = {}
    for topic, t, msg in read_messages(bag):
        by_stamp.setdefault(t, {})[topic] = msg
    return sorted(by_stamp.items())


def _specs(state_dir, resume: bool, **extra) -> list[NodeSpec]:
    specs = graph.stereo_graph()
    if state_dir is None:
        return specs
    return [NodeSpec(s.kind, s.name, {**s.params, "state_dir": str(state_dir),
                                      "resume": resume, **extra.get(s.name, {})})
            if s.kind in ("tracker", "stereo") else s for s in specs]


class Graph:
    def __init__(self, frames, state_dir=None, *, resume: bool = False) -> None:
        self.frames = frames
        self.g = OfflineGraph(_specs(state_dir, resume))
        self.points: dict[int, object] = {}
        self.g.bus.listeners.append(self._listen)
        for side in ("left", "right"):
            self.g.deliver(f"{NS}/{side}/camera_info", frames[0][1][f"{NS}/{side}/camera_info"])

    def resumed(self, name: str) -> bool:
        node = self.g.node(name)
        return node.reference is not None if name == "stereo_node" else node.tracker is not None

    def _listen(self, topic, msg) -> None:
        if topic == f"{NS}/dic/points":
            self.points[stamp_to_ns(msg.header.stamp)] = msg

    def pair(self, k: int) -> None:
        msgs = self.frames[k][1]
        for side in ("left", "right"):
            self.g.deliver(f"{NS}/{side}/image_raw", msgs[f"{NS}/{side}/image_raw"])

    def close(self) -> None:
        self.g.close()


def _same(a, b) -> None:
    x, gx = clouds.read(a, clouds.POINT_FIELDS)
    y, gy = clouds.read(b, clouds.POINT_FIELDS)
    assert gx == gy
    np.testing.assert_array_equal(x["valid"], y["valid"])
    for name in clouds.POINT_FIELDS:
        np.testing.assert_array_equal(x[name][x["valid"]], y[name][y["valid"]], err_msg=name)


def test_a_resumed_graph_continues_the_same_test(frames, tmp_path):
    straight = Graph(frames)
    for k in range(N):
        straight.pair(k)
    straight.close()
    assert len(straight.points) == N

    first = Graph(frames, tmp_path / "state")
    for k in range(CUT):
        first.pair(k)
    first.close()  # the process stops; only the state directory is left
    for name in (*TRACKERS, "stereo_node"):
        assert st.has_reference_state(tmp_path / "state" / name), name

    second = Graph(frames, tmp_path / "state", resume=True)
    assert all(second.resumed(n) for n in (*TRACKERS, "stereo_node"))
    for k in range(CUT, N):
        second.pair(k)
    second.close()
    assert sorted(second.points) == [frames[k][0] for k in range(CUT, N)]
    for stamp, msg in second.points.items():
        _same(straight.points[stamp], msg)  # the same reference, the same warm start
    ref_stamp = frames[0][0]
    assert st.load_reference_state(tmp_path / "state" / "stereo_node").reference_stamp_ns \
        == ref_stamp


def test_without_resume_a_new_test_forgets_the_old_state(frames, tmp_path):
    first = Graph(frames, tmp_path / "state")
    first.pair(0)
    first.close()
    fresh = Graph(frames, tmp_path / "state", resume=False)
    assert not any(fresh.resumed(n) for n in (*TRACKERS, "stereo_node"))
    fresh.close()
    assert not st.has_reference_state(tmp_path / "state" / "left_tracker")


def test_resume_refuses_a_state_of_other_settings(frames, tmp_path):
    first = Graph(frames, tmp_path / "state")
    first.pair(0)
    first.close()
    other = {"left_tracker": {"tracker.subset_size": 25}}
    with OfflineGraph(_specs(tmp_path / "state", True, **other)) as g:  # an ERROR, no crash
        (status,) = g.node("left_tracker").standing_statuses()
        assert status.level == diagnostics.ERROR and "subset_size is 25" in status.message
    # a damaged state is refused, never half-used: the test's reference is lost, said as an
    # ERROR, and a new one is taken
    png = next((tmp_path / "state" / "stereo_node").glob("ref-*/left.png"))
    png.write_bytes(png.read_bytes()[:100])
    with OfflineGraph(_specs(tmp_path / "state", True)) as g:
        stereo = g.node("stereo_node")
        assert stereo.reference is None
        status = stereo.standing_statuses()[0]  # <node>/reference
        assert status.level == diagnostics.ERROR and "corrupt" in status.message
    assert st.has_reference_state(tmp_path / "state" / "stereo_node")  # kept for a look


def test_resume_of_an_empty_state_folder_starts_a_new_test(frames, tmp_path):
    """resume: true with nothing saved yet (the first start of a test): a fresh start."""
    with OfflineGraph(_specs(tmp_path / "state", True)) as g:
        assert g.node("stereo_node").reference is None
        assert g.node("stereo_node").standing_statuses()[0].level == diagnostics.OK
        assert not g.node("left_tracker").standing_statuses()


def test_resume_through_a_params_file(frames, tmp_path):
    """What a user does: `stereo-dic run --params p.yaml` with state_dir and resume."""
    import yaml
    first = Graph(frames, tmp_path / "state")
    first.pair(0)
    first.pair(1)
    first.close()
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "state_dir": str(tmp_path / "state"), "resume": True}}}))
    with OfflineGraph(graph.stereo_graph(), params_file=str(p)) as g:
        assert g.node("left_tracker").tracker is not None
        assert g.node("stereo_node").reference is not None


def test_a_restarted_stereo_node_keeps_the_reference(frames, tmp_path):
    """Only the stereo node restarts mid-test (its process killed and respawned, the trackers
    running on): with its state folder it takes up the same reference and reference id, and
    every later pair is what an uninterrupted run gives."""
    straight = Graph(frames)
    for k in range(N):
        straight.pair(k)
    straight.close()
    g = Graph(frames, tmp_path / "state", resume=True)  # nothing saved yet: a fresh test
    for k in range(CUT):
        g.pair(k)
    before = g.g.node("stereo_node").ledger.current
    node = g.g.restart("stereo_node")
    assert node.reference is not None and node.ledger.current == before
    (status, _) = node.standing_statuses()
    assert status.level == diagnostics.OK, status.message
    for k in range(CUT, N):
        g.pair(k)
    g.close()
    assert sorted(g.points) == [frames[k][0] for k in range(N)]
    for stamp, msg in g.points.items():
        _same(straight.points[stamp], msg)


def test_a_resumed_right_tracker_awaits_nothing_when_the_latched_reference_comes_again(
        frames, tmp_path):
    """Live, a resumed right tracker then receives the stereo node's latched reference image
    and seeds: the reference it already has, so it neither starts again nor waits (its
    'still waiting for right/dic/seeds' warning would send the operator looking for a stereo
    node that is running)."""
    first = Graph(frames, tmp_path / "state")
    latched = {}
    first.g.bus.listeners.append(lambda topic, msg: latched.setdefault(topic, msg) if topic in (
        f"{NS}/right/dic/reference_image", f"{NS}/right/dic/seeds") else None)
    for k in range(CUT):
        first.pair(k)
    first.close()
    second = Graph(frames, tmp_path / "state", resume=True)
    right = second.g.node("right_tracker")
    tracker = right.tracker
    for topic in (f"{NS}/right/dic/reference_image", f"{NS}/right/dic/seeds"):
        second.g.deliver(topic, latched[topic])
    assert right.tracker is tracker and right._wait.what == ""
    for k in range(CUT, N):
        second.pair(k)
    second.close()
    assert sorted(second.points) == [frames[k][0] for k in range(CUT, N)]
