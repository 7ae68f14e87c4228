"""The one writer of run folders (stereo_dic.record), without DDS: the pair ledger, the
liveness of a running test, the folder checks, and a live test folder written from CDR bytes
as the recorder node hands them over (serialised with rclpy, nothing published)."""
from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from stereo_dic.errors import InputError
from stereo_dic.nodes import clouds, diagnostics, graph
from stereo_dic.nodes.inputs import inspect_bag
from stereo_dic.record import folder as layout
from stereo_dic.record.ledger import PairLedger, describe_drops
from stereo_dic.record.live import LiveRecord, prepare_folder
from stereo_dic.record.summary import heartbeat, writer_alive
from stereo_dic.report.run_status import read_run_status
from stereo_dic.ros.bag import bag_topics, header_stamp_ns, read_messages
from stereo_dic.ros.image import array_to_image, ns_to_stamp, stamp_to_ns

NS = "/stereo"
T0 = 1_000_000_000
DT = 200_000_000


_stamp = ns_to_stamp


def _image(ns: int, value: int = 0):
    return array_to_image(np.full((8, 10), value, np.uint8), "mono8", stamp_ns=ns)


def _points(ns: int, dz: float):
    valid = np.array([True, True, False, True])
    floats = {name: np.zeros(4) for name in clouds.POINT_FIELDS}
    floats["dz"] = np.array([dz, -2 * dz, 5.0, dz / 2])  # the invalid point must not count
    return clouds.make(_stamp(ns), "specimen", (2, 2), floats, valid)


def _pair_status(ns: int, reference_id: str):
    values = {"stamp": ns, "valid_fraction": 0.75, "epipolar_rms_px": 0.02,
              "mean_zncc": 0.99, "warnings": [], "reference_id": reference_id}
    return diagnostics.array(_stamp(ns), [diagnostics.status(
        f"{NS}/stereo_node/pair", diagnostics.OK, "ok", values)])


def _offer(record: LiveRecord, bag: str, topic: str, msg, stamp_ns: int) -> bool:
    from stereo_dic.ros.bag import msgtype_of
    offer = record.offer_input if bag == "input" else record.offer_result
    return offer(f"{NS}/{topic}" if not topic.startswith("/") else topic, msgtype_of(msg),
                 serialize_message(msg), stamp_ns)


def _stream(record: LiveRecord, pairs: int, *, results_from: int = 0) -> None:
    """``pairs`` image pairs in; a result for each from ``results_from`` on, the first of
    them the reference (its reference image latched)."""
    for k in range(pairs):
        ns = T0 + k * DT
        for side in ("left", "right"):
            _offer(record, "input", f"{side}/image_raw", _image(ns, k), ns + 1000)
        if k < results_from:
            continue
        if k == results_from:
            _offer(record, "results", "left/dic/reference_image", _image(ns, k), ns)
        _offer(record, "results", "dic/points", _points(ns, 1e-6 * k), ns)
        _offer(record, "results", "/diagnostics", _pair_status(ns, "ref-a"), ns)


def _wait_summary(root: Path, key, timeout=10.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        doc = layout.read_json(root / layout.SUMMARY) or {}
        if key(doc):
            return doc
        time.sleep(0.05)
    raise AssertionError(f"summary.json never satisfied the condition: {doc}")


# ---------------------------------------------------------------- ledger and summary

def test_the_ledger_counts_pairs_before_the_reference_apart():
    ledger = PairLedger(stereo=True)
    for k in range(6):
        ledger.add("left", T0 + k * DT)
        ledger.add("right", T0 + k * DT)
    processed = {T0 + k * DT for k in (2, 3, 5)}
    dropped = ledger.dropped(processed, reference_ns=T0 + 2 * DT)
    assert dropped == {"before_reference": 2, "not_processed": 1}
    assert ledger.dropped(processed) == {"not_processed": 3}  # process: no such cause
    assert "2 before_reference" in describe_drops(dropped)


def test_a_writer_is_alive_while_its_process_runs_and_its_heartbeat_is_fresh():
    assert writer_alive(heartbeat())
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    assert not writer_alive({**heartbeat(), "pid": gone.pid})
    assert not writer_alive({**heartbeat(), "heartbeat": time.time() - 3600})  # pid reused?
    assert writer_alive({**heartbeat(), "host": "another-host", "pid": gone.pid})
    assert not writer_alive({})
    # killed with its parent alive but not reaping it (a graph killed as a whole): a zombie
    zombie = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    zombie.kill()
    time.sleep(0.5)
    try:
        assert not writer_alive({**heartbeat(), "pid": zombie.pid})
    finally:
        zombie.wait()


def test_header_stamps_are_read_from_cdr_without_deserialising():
    for msg in (_image(T0 + 123), _points(T0 + 123, 1e-6), _pair_status(T0 + 123, "r")):
        assert header_stamp_ns(serialize_message(msg)) == T0 + 123


# ---------------------------------------------------------------- the folder

def test_a_test_folder_with_a_recording_is_refused_unless_continued(tmp_path):
    root = tmp_path / "test"
    assert prepare_folder(root, run_id="a", continue_test=False) == 0
    (root / layout.STATE).mkdir()  # the nodes make it while they start: not a recording
    assert prepare_folder(root, run_id="a", continue_test=False) == 0
    (root / layout.INPUT).mkdir()
    (root / layout.JOB).write_text(json.dumps({"run_id": "a"}))
    with pytest.raises(InputError, match="--continue"):
        prepare_folder(root, run_id="b", continue_test=False)
    # the same run's recorder, restarted: its session moves aside, the state stays
    assert prepare_folder(root, run_id="a", continue_test=False) == 1
    assert (root / "session-1" / layout.INPUT).is_dir()
    assert (root / "session-1" / layout.JOB).is_file()
    assert (root / layout.STATE).is_dir() and not (root / layout.INPUT).exists()
    (root / layout.INPUT).mkdir()
    assert prepare_folder(root, run_id="c", continue_test=True) == 2


def test_a_test_folder_that_another_live_recorder_writes_is_refused(tmp_path):
    root = tmp_path / "test"
    root.mkdir()
    (root / layout.JOB).write_text(json.dumps({"run_id": "other"}))
    (root / layout.SUMMARY).write_text(json.dumps({"status": "running", **heartbeat()}))
    with pytest.raises(InputError, match="being recorded"):
        prepare_folder(root, run_id="mine", continue_test=True)


def test_with_state_gives_the_stateful_nodes_a_state_folder_and_resume(tmp_path):
    specs = graph.stereo_graph(state_root=tmp_path / "state")
    by_name = {s.name: s.params for s in specs}
    for name in ("left_tracker", "right_tracker", "stereo_node"):
        assert by_name[name]["state_dir"] == str((tmp_path / "state").resolve())
        assert by_name[name]["resume"] is True
    assert "state_dir" not in by_name["strain_node"]
    assert "state_dir" not in {k for s in graph.stereo_graph() for k in s.params}
    mono = {s.name: s.params for s in graph.mono_graph(state_root=tmp_path)}
    assert mono["left_tracker"]["resume"] is True


def test_the_nodes_start_fresh_on_resume_with_an_empty_state_folder(tmp_path):
    from stereo_dic.nodes.offline import OfflineGraph
    with OfflineGraph(graph.stereo_graph(state_root=tmp_path / "state")) as g:
        assert g.node("stereo_node").reference is None
        assert g.node("left_tracker").tracker is None


# ---------------------------------------------------------------- a live test folder

def test_a_live_test_folder_reads_as_a_process_folder(tmp_path):
    root = tmp_path / "test"
    record = LiveRecord(root, {"kind": "live"}, namespace=NS, summary_period_s=0.2).open()
    _stream(record, 5, results_from=1)
    running = _wait_summary(root, lambda d: d.get("frames_processed") == 4)
    assert running["status"] == "running" and running["pid"] == os.getpid()
    status = read_run_status(root)
    assert status.state == "running" and status.accepted and status.marked
    assert "RUNNING" in status.note() and status.pairs_held == 4
    assert record.close() == "partial"  # pair 0 came before the reference
    summary = json.loads((root / layout.SUMMARY).read_text())
    assert summary["status"] == "partial" and "pid" not in summary
    assert summary["pairs_in_input"] == 5 and summary["frames_processed"] == 4
    assert summary["dropped_pairs"] == {"before_reference": 1}
    assert summary["reference_stamp"] == T0 + DT
    assert summary["references"] == ["ref-a"]
    frames = summary["frames"]
    assert [f["stamp"] for f in frames] == [T0 + k * DT for k in range(1, 5)]
    assert frames[2]["max_abs_dz"] == pytest.approx(2 * 3e-6)  # the invalid 5.0 left out
    assert frames[2]["valid_fraction"] == 0.75 and frames[2]["reference_id"] == "ref-a"
    assert summary["recording"]["not_recorded"] == {}
    # the input is a bag process takes as it is; the results hold the reference image too
    inputs = inspect_bag(root / layout.INPUT, NS)
    assert inputs.stereo and inputs.pairs == 5
    stamps = [stamp_to_ns(m.header.stamp) for _, _, m in
              read_messages(root / layout.INPUT, [f"{NS}/left/image_raw"])]
    assert stamps == [T0 + k * DT for k in range(5)]
    db = next((root / layout.INPUT).glob("*.db3"))
    assert sqlite3.connect(db).execute("PRAGMA page_size").fetchone()[0] == 65536
    results = bag_topics(root / layout.RESULTS)
    assert results[f"{NS}/dic/points"][1] == 4 and results[f"{NS}/left/image_raw"][1] == 1
    assert layout.live_reference(root / layout.INPUT) == T0 + DT
    assert layout.live_input(root) == root / layout.INPUT
    assert layout.live_input(root / layout.INPUT) == root / layout.INPUT
    assert read_run_status(root).state == "partial"


def test_a_result_the_recorder_cannot_read_is_recorded_and_counted(tmp_path):
    record = LiveRecord(tmp_path / "odd", {}, namespace=NS).open()
    _stream(record, 2)
    odd = _points(T0, 1e-6)  # a strain cloud without the strain fields
    _offer(record, "results", "dic/strain", odd, T0)
    _stream(record, 3)
    record.close()
    summary = json.loads((tmp_path / "odd" / layout.SUMMARY).read_text())
    assert summary["recording"]["results_not_understood"] == 1
    assert "e1" in summary["recording"]["last_not_understood"]
    assert summary["recording"]["error"] == ""
    assert bag_topics(tmp_path / "odd" / layout.RESULTS)[f"{NS}/dic/strain"][1] == 1


def test_what_the_disk_cannot_take_is_counted_never_waited_for(tmp_path):
    record = LiveRecord(tmp_path / "slow", {}, namespace=NS, queue_bytes=1).open()
    assert not _offer(record, "input", "left/image_raw", _image(T0), T0)
    assert record.stats()["not_recorded_queue_full"] == 1
    assert record.close() == "failed"  # nothing was processed either
    summary = json.loads((tmp_path / "slow" / layout.SUMMARY).read_text())
    assert summary["recording"]["not_recorded"] == {f"{NS}/left/image_raw": 1}
    assert summary["error"]


def test_a_disk_error_stops_that_bag_and_is_said(tmp_path, monkeypatch):
    from stereo_dic.ros.bag import BagWriter
    real = BagWriter.write_raw

    def full(self, topic, *args):
        if self.path.name == layout.INPUT:
            raise OSError(28, "No space left on device")
        return real(self, topic, *args)
    monkeypatch.setattr(BagWriter, "write_raw", full)
    record = LiveRecord(tmp_path / "full", {}, namespace=NS).open()
    _stream(record, 3)
    assert record.close() == "partial"
    summary = json.loads((tmp_path / "full" / layout.SUMMARY).read_text())
    assert "No space left" in summary["recording"]["error"]
    assert summary["recording"]["not_recorded_causes"]["write_error"] == 6
    assert summary["frames_processed"] == 3  # the results went on


KILLED = """
import sys, time
sys.path.insert(0, {test!r})
from test_record import LiveRecord, NS, _stream
record = LiveRecord({root!r}, {{"kind": "live"}}, namespace=NS, summary_period_s=0.1).open()
_stream(record, 4)
time.sleep(1.5)
print("written", flush=True)
time.sleep(60)
"""


def test_a_killed_recorder_leaves_an_interrupted_test_that_is_read_as_such(tmp_path):
    root = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", KILLED.format(
        test=str(Path(__file__).parent), root=str(root))], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "written"
    finally:
        proc.kill()
        proc.wait()
    status = read_run_status(root)
    assert status.state == "interrupted" and not status.accepted and status.marked
    assert "INTERRUPTED" in status.note() and status.pairs_held == 4
    assert len(list(read_messages(root / layout.INPUT, [f"{NS}/right/image_raw"]))) == 4


def test_run_refuses_a_test_folder_that_holds_something_unless_continued(tmp_path, capfd):
    from bad_input_helpers import one_error_line, run_cli
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "summary.json").write_text("{}")
    line = one_error_line(run_cli(capfd, "run", "--out", tmp_path / "old"), "run")
    assert "not empty" in line and "--continue" in line
    line = one_error_line(run_cli(capfd, "run", "--continue"), "run")
    assert "--out" in line
    (tmp_path / "file").write_text("")
    assert "is a file" in one_error_line(run_cli(capfd, "run", "--out", tmp_path / "file"),
                                         "run")


def test_a_recorder_that_cannot_open_its_folder_says_so_and_the_graph_goes_on(tmp_path):
    from stereo_dic.nodes.offline import OfflineGraph
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / layout.JOB).write_text(json.dumps({"run_id": "another run"}))
    spec = graph.recorder_spec(tmp_path / "taken", run_id="this run")
    with OfflineGraph([spec]) as g:
        health = g.node("recorder_node").health
        assert health.internal_errors == 1 and "NOT recorded" in health.last_error
        assert health.to_status().level == diagnostics.ERROR
    assert not (tmp_path / "taken" / layout.INPUT).exists()


def test_the_recorder_says_on_diagnostics_what_it_did_not_record(tmp_path):
    from stereo_dic.nodes.offline import OfflineGraph
    spec = graph.recorder_spec(tmp_path / "test", run_id="r")
    spec = graph.NodeSpec(spec.kind, spec.name, {**spec.params, "queue_mb": 16})
    seen = []
    with OfflineGraph([spec]) as g:
        g.bus.listeners.append(lambda topic, msg: seen.extend(msg.status))
        node = g.node("recorder_node")

        def recording():
            node.publish_health()
            return next(s for s in reversed(seen) if s.name.endswith("/recording"))
        ok = recording()
        assert ok.level == diagnostics.OK and ok.message == "every message recorded"
        big = np.zeros((4200, 4200), np.uint8)  # 17.6 MB: more than the queue takes
        assert not _offer(node.record, "input", "left/image_raw",
                          array_to_image(big, "mono8", stamp_ns=T0), T0)
        warn = recording()
        values = {kv.key: kv.value for kv in warn.values}
        assert warn.level == diagnostics.WARN and "1 of 1 messages not recorded" in warn.message
        assert values["not_recorded_queue_full"] == "1"
    summary = json.loads((tmp_path / "test" / layout.SUMMARY).read_text())
    assert summary["status"] == "failed" and summary["recording"]["not_recorded_causes"] == \
        {"queue_full": 1}


def test_the_recorder_takes_compressed_images_the_load_and_a_drivers_topics(tmp_path):
    """A driver's layout (run --left-topic /cam0/image_raw/compressed) and the machine's load
    are recorded under the graph's names, so process takes the input as it is."""
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import CompressedImage

    from stereo_dic.nodes.inputs import camera_remaps
    from stereo_dic.nodes.offline import OfflineGraph
    spec = graph.recorder_spec(tmp_path / "test", run_id="r")
    remaps = camera_remaps("/cam0/image_raw/compressed", "/cam1/image_raw/compressed")
    spec = graph.NodeSpec(spec.kind, spec.name, spec.params, remaps=remaps)
    png = CompressedImage(format="mono8; png compressed mono8")
    png.header.stamp = ns_to_stamp(T0)
    png.data = bytes(np.frombuffer(b"\x89PNG not decoded by the recorder", np.uint8))
    load = WrenchStamped()
    load.header.stamp = ns_to_stamp(T0)
    load.wrench.force.z = -1200.0
    with OfflineGraph([spec]) as g:
        subscriptions = {s.topic_name: s for s in g.node("recorder_node").subscriptions}
        assert "/cam0/image_raw/compressed" in subscriptions  # the driver's topic, remapped
        subscriptions["/cam0/image_raw/compressed"].callback(serialize_message(png))
        subscriptions[f"{NS}/load/wrench"].callback(serialize_message(load))
        g.node("recorder_node").record.close()
    topics = bag_topics(tmp_path / "test" / layout.INPUT)
    assert topics[f"{NS}/left/image_raw/compressed"] == ("sensor_msgs/msg/CompressedImage", 1)
    assert topics[f"{NS}/load/wrench"] == ("geometry_msgs/msg/WrenchStamped", 1)
    assert json.loads((tmp_path / "test" / layout.SUMMARY).read_text())["pairs_in_input"] == 1
