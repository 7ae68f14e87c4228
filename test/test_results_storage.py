"""The storage of `process`' results bag: MCAP by default (what Foxglove and PlotJuggler open),
sqlite3 on request; crash safety either way.

A run writes sqlite3 with a commit per message (a killed run stays readable: the killed-process
tests in test_reliability_restart.py and test_silent_results.py run with the default storage)
and copies the finished bag to MCAP just before summary.json. Here: the MCAP is read back with
rosbags alone, and a run stopped at each step of that copy is refused by export and then
resumed to the uninterrupted result.
"""
from __future__ import annotations

import json
import pathlib

import pytest
import yaml
from bad_input_helpers import one_error_line, run_cli
from nodes_helpers import OUTPUTS, assert_same_cloud, outputs_by_stamp, process_bag
from nodes_scene import PlateMotion, make_stereo_bag
from rosbags.rosbag2 import Reader

from stereo_dic.nodes.offline import process_bag as process_in_this_process
from stereo_dic.record import folder as run_folder
from stereo_dic.record import results as resume
from stereo_dic.ros.bag import BagWriter, read_messages, typestore

pytestmark = pytest.mark.ros

N_FRAMES = 4


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(path, [PlateMotion((2e-5 * k, 0.0, 3e-5 * k)) for k in range(N_FRAMES)],
                    width=160, height=128)
    return path


@pytest.fixture(scope="module")
def default_run(bag, tmp_path_factory):
    return process_bag(bag, tmp_path_factory.mktemp("runs") / "default")


@pytest.fixture(scope="module")
def sqlite_run(bag, tmp_path_factory):
    return process_bag(bag, tmp_path_factory.mktemp("runs") / "sqlite", "--storage", "sqlite3")


def test_the_results_are_an_mcap_bag_that_rosbags_reads(default_run, sqlite_run):
    results = default_run / "results"
    assert sorted(p.name for p in results.iterdir()) == ["metadata.yaml", "results.mcap"]
    assert not (default_run / run_folder.STAGING).exists()
    assert not (default_run / run_folder.INTERRUPTED).exists()
    assert json.loads((default_run / "summary.json").read_text())["results_storage"] == "mcap"
    meta = yaml.safe_load((results / "metadata.yaml").read_text())
    assert meta["rosbag2_bagfile_information"]["storage_identifier"] == "mcap"
    store = typestore()
    with Reader(results / "results.mcap") as reader:  # rosbags itself on the file, no rclpy
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts["/stereo/dic/points"] == N_FRAMES
        assert counts["/stereo/dic/strain"] == N_FRAMES
        assert counts["/stereo/dic/specimen_transform"] == 1
        conns = [c for c in reader.connections if c.topic == "/stereo/dic/points"]
        clouds = [store.deserialize_cdr(raw, c.msgtype) for c, _, raw in
                  reader.messages(connections=conns)]
        latched = [c for c in reader.connections if c.topic.endswith("specimen_transform")]
        assert latched[0].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
    assert [c.height * c.width for c in clouds] == [clouds[0].height * clouds[0].width] * 4
    assert {f.name for f in clouds[0].fields} >= {"x", "y", "z", "dx", "dy", "dz", "valid"}
    # the same messages as the sqlite3 storage holds (/diagnostics: timings differ)
    assert sorted(p.suffix for p in (sqlite_run / "results").iterdir()) == [".db3", ".yaml"]
    a, b = ([(t, s, m) for t, s, m in read_messages(run / "results") if t != "/diagnostics"]
            for run in (default_run, sqlite_run))
    key = lambda x: (x[0], x[1])  # noqa: E731
    a, b = sorted(a, key=key), sorted(b, key=key)
    assert [key(x) for x in a] == [key(x) for x in b] and len(a) > 4 * N_FRAMES
    assert all(x[2] == y[2] for x, y in zip(a, b, strict=True))


class Killed(BaseException):
    """Stands for a kill at one step of the MCAP copy (nothing after it runs)."""


def _stop_at(monkeypatch, step: str) -> None:
    """Raise ``Killed`` at ``step`` of ``record.results.finish_results``."""
    if step == "copying":
        real_write = BagWriter.write_raw

        def write_raw(self, topic, *args):
            if self.storage == "mcap" and self.counts.get(topic, 0) >= 1:
                raise Killed
            return real_write(self, topic, *args)
        monkeypatch.setattr(BagWriter, "write_raw", write_raw)
        return
    real_rename, real_unlink, real_replace = (pathlib.Path.rename, pathlib.Path.unlink,
                                              resume.os.replace)

    def rename(self, target):
        if step == "mcap moved in" and self.suffix == ".mcap":
            raise Killed
        return real_rename(self, target)

    def replace(src, dst):
        if step == "metadata replaced" and pathlib.Path(dst).name == "metadata.yaml":
            raise Killed
        return real_replace(src, dst)

    def unlink(self, *a, **k):
        if step == "db3 removed" and self.suffix == ".db3":
            raise Killed
        return real_unlink(self, *a, **k)

    monkeypatch.setattr(pathlib.Path, "rename", rename)
    monkeypatch.setattr(pathlib.Path, "unlink", unlink)
    monkeypatch.setattr(resume.os, "replace", replace)


@pytest.mark.parametrize("step", ["copying", "mcap moved in", "metadata replaced",
                                  "db3 removed"])
def test_a_run_stopped_while_its_mcap_is_written_is_refused_then_resumed(
        bag, default_run, tmp_path, monkeypatch, capfd, step):
    out = tmp_path / "run"
    with monkeypatch.context() as m:
        _stop_at(m, step)
        with pytest.raises(Killed):
            process_in_this_process(bag, out, progress=None)
    assert not (out / "summary.json").exists()
    line = one_error_line(run_cli(capfd, "export", out), "export")
    assert "INCOMPLETE run" in line and f"holds {N_FRAMES} of {N_FRAMES} pairs" in line
    line = one_error_line(run_cli(capfd, "report", out), "report")
    assert "INCOMPLETE run" in line
    assert run_cli(capfd, "process", bag, "--out", out, "--quiet", "--resume").rc == 0
    assert sorted(p.name for p in (out / "results").iterdir()) == ["metadata.yaml",
                                                                    "results.mcap"]
    assert not (out / run_folder.STAGING).exists() and not (out / run_folder.INTERRUPTED).exists()
    a, b = outputs_by_stamp(default_run / "results"), outputs_by_stamp(out / "results")
    for topic, fields in OUTPUTS.items():
        assert sorted(a[topic]) == sorted(b[topic]) and len(a[topic]) == N_FRAMES, topic
        for stamp, msg in a[topic].items():
            assert_same_cloud(b[topic][stamp], msg, fields, f"{topic} {stamp}", rtol=1e-6,
                              atol=1e-9)
    assert run_cli(capfd, "export", out).rc == 0


def test_storage_is_checked(bag, tmp_path, capfd):
    ran = run_cli(capfd, "process", bag, "--out", tmp_path / "o", "--storage", "db3")
    assert ran.rc == 2 and "invalid choice" in ran.err
    with pytest.raises(Exception, match="storage must be one of"):
        process_in_this_process(bag, tmp_path / "p", storage="db3", progress=None)
    assert not (tmp_path / "p").exists()
