"""The gauges node in the stereo graph over a synthetic tensile test with known truth:
`process` records dic/gauges (extensometer, strain gauge, probe within their tolerances at
every pair), the machine's load read from the bag at 100 Hz with an offset clock gives the known
stress-strain line, and gauges added or moved through the parameter service apply from the
next pair while a refused one says why."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from nodes_helpers import process_bag

from stereo_dic.ros.bag import BagWriter, read_messages
from stereo_dic.ros.image import stamp_to_ns
from stereo_dic.synthetic.scenarios import settings_with, write_scenario

pytestmark = pytest.mark.ros

FRAMES = 6
CX = 320  # the specimen's axis in the left image (the rig looks at its centre)
EXT = f"extensometer {CX} 130 {CX} 380"
GAUGE = f"gauge {CX - 40} 200 {CX + 40} 320"
PROBE = f"probe {CX + 10} 170"
OFFSET_S = 2.5  # the machine's clock runs 2.5 s ahead of the cameras'
AREA = 2.0e-5  # m^2
MODULUS = 70e9  # Pa: load = MODULUS * AREA * nominal strain


def _nominal(truth, stamp_ns: int) -> float:
    """The scenario's strain ramp at any camera time (linear between frames)."""
    t0, t1 = truth.frames[0].stamp_ns, truth.frames[-1].stamp_ns
    return truth.parameters["tension_strain"] * (stamp_ns - t0) / (t1 - t0)


@pytest.fixture(scope="module")
def tensile(tmp_path_factory):
    """The tensile bag with the machine's load at 100 Hz (stamped by the machine's clock),
    recorded as it arrives (by camera time), from before the first pair to after the last."""
    root = tmp_path_factory.mktemp("tensile")
    plain = root / "plain"
    truth = write_scenario("tensile", plain, settings_with(frames=FRAMES))
    bag = root / "with_load"
    t0, t1 = truth.frames[0].stamp_ns, truth.frames[-1].stamp_ns
    with BagWriter(bag, crash_safe=False) as out:
        samples = iter(range(t0 - 53_000_000, t1 + 300_000_000, 10_000_000))  # off-phase
        t_load = next(samples)
        for topic, t, msg in read_messages(plain):
            while t_load is not None and t_load <= t:
                out.write("/stereo/load/wrench", _wrench(truth, t_load), t_load)
                t_load = next(samples, None)
            out.write(topic, msg, t)
        while t_load is not None:
            out.write("/stereo/load/wrench", _wrench(truth, t_load), t_load)
            t_load = next(samples, None)
    return bag, truth


def _wrench(truth, camera_ns: int) -> WrenchStamped:
    msg = WrenchStamped()
    t = camera_ns + int(OFFSET_S * 1e9)
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t, 10**9)
    msg.wrench.force.z = MODULUS * AREA * _nominal(truth, camera_ns)  # linear: no kink at 0
    return msg


@pytest.fixture(scope="module")
def processed(tensile, tmp_path_factory):
    bag, _ = tensile
    root = tmp_path_factory.mktemp("run")
    params = root / "params.yaml"
    params.write_text(
        "/stereo/gauges_node:\n  ros__parameters:\n"
        f"    load.stamp_offset_s: {OFFSET_S}\n    load.cross_section_m2: {AREA:.6e}\n"
        f"    gauges:\n      ext: '{EXT}'\n      sg: '{GAUGE}'\n      pr: '{PROBE}'\n"
        "      peak: 'field area=sg'\n      corner: 'gauge 2 2 40 40'\n")
    return process_bag(bag, root / "out", "--params", str(params))


def _channels(msg) -> dict[str, float]:
    return dict(zip(msg.name, msg.position, strict=True))


def _by_topic(results, topic):
    return [(stamp_to_ns(m.header.stamp), m) for _, _, m in read_messages(results, [topic])]


def _true_extensometer_strain(truth, k: int) -> float:
    """(L - L0) / L0 of the material points under the extensometer's ends."""
    ends = np.array([[CX, 130.0], [CX, 380.0]])
    P = truth.reference_points(ends) + truth.displacement(k, ends)
    P0 = truth.reference_points(ends)
    return float(np.linalg.norm(P[1] - P[0]) / np.linalg.norm(P0[1] - P0[0]) - 1)


def test_gauges_match_the_truth_at_every_pair(processed, tensile):
    _, truth = tensile
    gauges = _by_topic(processed / "results", "/stereo/dic/gauges")
    assert [s for s, _ in gauges] == [f.stamp_ns for f in truth.frames]
    for k, (_, msg) in enumerate(gauges):
        c = _channels(msg)
        true_strain = _true_extensometer_strain(truth, k)
        assert abs(c["ext/strain"] - true_strain) < 20e-6 + 0.005 * abs(true_strain), k
        assert 0 < c["ext/strain_sigma"] < 20e-6 or k == 0
        d = truth.displacement(k, np.array([[CX + 10.0, 170.0]]))[0]
        assert np.linalg.norm([c["pr/dx"], c["pr/dy"], c["pr/dz"]]) == pytest.approx(
            np.linalg.norm(d), abs=2e-6)
        assert c["sg/valid"] == 1 and c["sg/n_valid"] > 50
        assert c["corner/valid"] == 0 and math.isnan(c["corner/exx"])
        assert c["peak/max_e1"] >= c["sg/e1"]


def test_strain_gauge_mean_matches_the_truth_over_its_area(processed, tensile):
    """Truth: the mean Green-Lagrange strain at the gauge's valid grid points."""
    from stereo_dic.core.gauges.definitions import parse_gauge
    from stereo_dic.core.gauges.grid import inside_polygon
    from stereo_dic.nodes import clouds
    _, truth = tensile
    results = processed / "results"
    (_, ref), = _by_topic(results, "/stereo/left/dic/reference")
    r, _ = clouds.read(ref, ("x", "y"))
    strains = dict(_by_topic(results, "/stereo/dic/strain"))
    polygon = parse_gauge("sg", GAUGE).polygon()
    for k, (stamp, msg) in enumerate(_by_topic(results, "/stereo/dic/gauges")):
        s, _ = clouds.read(strains[stamp], ("exx",))
        px = np.c_[r["x"], r["y"]]
        members = inside_polygon(px, polygon) & s["valid"][r["id"]]
        true = truth.strain(k, px[members]).mean(axis=0)
        c = _channels(msg)
        assert c["sg/n_valid"] == members.sum()
        # exx, eyy: the specimen frame's axes are the material frame's up to their signs
        assert abs(c["sg/exx"] - true[0]) < 20e-6 and abs(c["sg/eyy"] - true[1]) < 20e-6, k


def test_status_says_why_a_gauge_is_invalid(processed):
    statuses = _by_topic(processed / "results", "/stereo/dic/gauges/status")
    assert len(statuses) == FRAMES
    by_name = {s.name.rsplit("/", 1)[-1]: s for s in statuses[-1][1].status}
    assert by_name["ext"].level == b"\x00" and by_name["ext"].message == "valid"
    assert by_name["corner"].level == b"\x01"
    assert "no valid grid point" in by_name["corner"].message


def test_load_with_an_offset_clock_gives_the_known_stress_strain_line(processed, tensile):
    _, truth = tensile
    loads = _by_topic(processed / "results", "/stereo/dic/gauges/load")
    assert [s for s, _ in loads] == [f.stamp_ns for f in truth.frames]
    for stamp, msg in loads:
        c = _channels(msg)
        # the ramp is linear between the 100 Hz samples: interpolation is exact
        assert c["load/stress"] == pytest.approx(MODULUS * _nominal(truth, stamp), rel=1e-9,
                                                 abs=1.0)
        assert c["load/force"] == pytest.approx(c["load/stress"] * AREA, rel=1e-9, abs=1e-6)
    # stress against the measured extensometer strain is the true line: slope E times
    # nominal / true strain of the extensometer's length (the gauge section strains a little
    # more than nominal), through the origin, to the extensometer's accuracy
    true_ext = _true_extensometer_strain(truth, FRAMES - 1)
    slope = MODULUS * truth.parameters["tension_strain"] / true_ext
    stress = np.array([_channels(m)["load/stress"] for _, m in loads])
    strain = np.array([_channels(m)["ext/strain"] for _, m in loads])
    fit, intercept = np.polyfit(strain, stress, 1)
    assert fit == pytest.approx(slope, rel=0.01) and abs(intercept) < 0.01 * stress.max()


def test_gauges_added_and_moved_at_run_time_apply_from_the_next_pair(tensile):
    from rclpy.parameter import Parameter

    from stereo_dic.nodes import graph
    from stereo_dic.nodes.offline import OfflineGraph
    bag, truth = tensile
    out = []
    with OfflineGraph(graph.stereo_graph()) as g:
        g.bus.listeners.append(lambda t, m: out.append((t, m)))
        node = g.node("gauges_node")
        (ok,) = node.set_parameters([Parameter("gauges.ext", value=EXT)])
        assert ok.successful, ok.reason
        pairs = 0
        for topic, _, msg in read_messages(bag):
            if topic.endswith("left/image_raw"):
                pairs += 1
                if pairs == 4:  # before the 4th pair: a refused, a moved and a new gauge
                    bad, moved, new = node.set_parameters([
                        Parameter("gauges.far", value="probe 900 100"),
                        Parameter("gauges.ext", value=f"extensometer {CX} 200 {CX} 300"),
                        Parameter("gauges.pr", value=PROBE)])
                    assert not bad.successful and "outside the 640x512 image" in bad.reason
                    assert moved.successful and new.successful
                    (wrong,) = node.set_parameters([Parameter("gauge.typo", value="probe 1 1")])
                    assert not wrong.successful and "not a parameter" in wrong.reason
            g.deliver(topic, msg)
        node.publish_health()  # the once-a-second summary on /diagnostics
    (summary,) = [s for t, m in out if t == "/diagnostics" for s in m.status
                  if s.name == "/stereo/gauges_node/gauges"]
    values = {kv.key: kv.value for kv in summary.values}
    assert summary.message == "2 gauges valid" and values["gauges"] == "ext, pr"
    assert int(values["load_samples"]) == 86 and values["grid"] == "ready"  # 100 Hz, 0.85 s
    gauges = [m for t, m in out if t == "/stereo/dic/gauges"]
    assert len(gauges) == FRAMES
    lengths = [_channels(m)["ext/length0"] for m in gauges]
    assert np.allclose(lengths[:3], lengths[0]) and np.allclose(lengths[3:], lengths[3])
    assert lengths[3] == pytest.approx(lengths[0] * 100 / 250, rel=0.02)
    assert ["pr/dx" in m.name for m in gauges] == [False] * 3 + [True] * 3
    assert all("far/valid" not in m.name for m in gauges)


def test_export_and_report_carry_the_gauges(processed, tmp_path):
    from stereo_dic.report.export import export_run
    from stereo_dic.report.html import build_report
    export_run(processed, tmp_path / "export")
    lines = (tmp_path / "export" / "csv" / "gauges.csv").read_text().splitlines()
    head = lines[0].split(",")
    assert head[0] == "stamp_ns" and "ext/strain [1]" in head and "load/stress [Pa]" in head
    assert "pr/dx [m]" in head and len(lines) == 1 + FRAMES
    loads = _by_topic(processed / "results", "/stereo/dic/gauges/load")
    last = dict(zip(head, lines[-1].split(","), strict=True))
    assert float(last["ext/strain [1]"]) == pytest.approx(_channels(loads[-1][1])["ext/strain"],
                                                          rel=1e-8)
    assert last["corner/exx [1]"] == ""  # invalid: an empty cell
    page = build_report(processed, out_dir=tmp_path / "report")
    assert (tmp_path / "report" / "gauges.png").stat().st_size > 10_000
    assert "gauges.png" in Path(page).read_text()


MOVED_EXT = f"extensometer {CX} 200 {CX} 300"


@pytest.mark.parametrize("source", ["trackers", "images"])
def test_fast_path_gives_the_full_field_values_at_every_pair(tensile, source):
    """The fast path tracks only the extensometer's and probe's nodes (from the latched
    reference, seeds and definitions) and finds what the full field finds, whether the tracker
    nodes track those nodes in their images (``gauge_track``) or the fast node does; the
    extensometer moved before the 4th pair is measured where it was moved to from that pair
    on. (The bag without the load: no load messages either.)"""
    from rclpy.parameter import Parameter

    from stereo_dic.nodes import graph
    from stereo_dic.nodes.offline import OfflineGraph
    bag = tensile[0].parent / "plain"
    out = []
    specs = [graph.NodeSpec(s.kind, s.name, {**s.params, "input": source})
             if s.kind == "gauges_fast" else s for s in graph.stereo_graph(fast_gauges=True)]
    with OfflineGraph(specs) as g:
        g.bus.listeners.append(lambda t, m: out.append((t, m)))
        node = g.node("gauges_node")
        results = node.set_parameters([
            Parameter("gauges.ext", value=EXT), Parameter("gauges.pr", value=PROBE),
            Parameter("gauges.sg", value=GAUGE)])
        assert all(r.successful for r in results)
        pairs = 0
        for topic, _, msg in read_messages(bag):
            if topic.endswith("left/image_raw"):
                pairs += 1
                if pairs == 4:
                    (moved,) = node.set_parameters([Parameter("gauges.ext", value=MOVED_EXT)])
                    assert moved.successful, moved.reason
            g.deliver(topic, msg)
        fast_node = g.node("gauges_fast_node")
        assert 0 < len(fast_node.fast.nodes) < 60  # two ends and a probe, not the grid
        tracks = [t for t, _ in out if t.endswith("/dic/gauge_track")]
        assert len(tracks) == (2 * (FRAMES - 1) if source == "trackers" else 0)
    assert not [t for t, _ in out if t == "/stereo/dic/gauges/load"]
    full = {stamp_to_ns(m.header.stamp): _channels(m) for t, m in out
            if t == "/stereo/dic/gauges"}
    fast = {stamp_to_ns(m.header.stamp): _channels(m) for t, m in out
            if t == "/stereo/dic/gauges/fast"}
    # from the pair after the reference on (the seeds it starts from come with that pair)
    assert sorted(fast) == sorted(full)[1:]
    for stamp, c in fast.items():
        assert "sg/exx" not in c and c["ext/valid"] == 1
        assert c["ext/length0"] == pytest.approx(full[stamp]["ext/length0"], rel=1e-6)
        assert c["ext/strain"] == pytest.approx(full[stamp]["ext/strain"], abs=1e-6)
        for ax in "xyz":
            assert c[f"pr/d{ax}"] == pytest.approx(full[stamp][f"pr/d{ax}"], abs=1e-7)
    lengths = [fast[s]["ext/length0"] for s in sorted(fast)]  # pairs 2..6; moved at 4
    assert lengths[2] == pytest.approx(lengths[0] * 100 / 250, rel=0.02)


def test_curve_image_is_published_live_while_subscribed():
    """The load-strain curve goes out as rgb8 on dic/gauges/curve when someone listens."""
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from stereo_dic.nodes.gauges_node import CURVE, GaugesNode
    from stereo_dic.ros import qos
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = GaugesNode(context=ctx, namespace=f"/curve_{id(ctx)}")
        assert node.outputs[CURVE].get_subscription_count() == 0
        node.publish_curve()  # nobody listens: nothing drawn
        got = []
        viewer = rclpy.create_node("viewer", context=ctx)
        viewer.create_subscription(Image, node.fq(CURVE), got.append, qos.overlay_qos())
        for i in range(20):
            node.curve.add("ext", 1e-4 * i, 3e6 * i)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.add_node(viewer)
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)  # the node's 2 Hz timer draws it
        assert got and got[0].encoding == "rgb8" and got[0].width == 640
        node.destroy_node()
        viewer.destroy_node()
    finally:
        ctx.try_shutdown()
