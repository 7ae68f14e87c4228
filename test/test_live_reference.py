"""The reference belongs to the test (slow, live): `stereo-dic run --processes` with every
node's state folder (``state_dir`` + ``resume``), default parameters otherwise, `stereo-dic
play` of a 100-pair 1024x768 bag at 5 Hz, watched from outside.

- the stereo node's process SIGKILLed mid-stream and respawned by `run`: it resumes the
  reference from its state folder; the later pairs equal `stereo-dic process` of the bag from
  that reference (dz within 2 um), and every pair's status names the same reference_id;
- one image stamped 0 and one 10^9 s away among the camera images: refused and counted, and
  nothing else changes;
- the right camera's clock restarts mid-stream (its stamps jump back by 5 minutes and go on):
  re-synchronised, the later pairs measured from the same reference.
"""
from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml
from live_harness import LiveRun, compare, kill_node_when, offline_from, play_through, play_when_up

from stereo_dic.ros.bag import BagWriter, read_messages
from stereo_dic.ros.image import ns_to_stamp, stamp_to_ns
from stereo_dic.synthetic.plate_stream import rigid_motions, write_plate_bag

pytestmark = [pytest.mark.ros, pytest.mark.slow]
RATE_HZ, PLAY_RATE, PAIRS = 10.0, 0.5, 100
HOUR_NS = 3600 * 10**9
LEFT, RIGHT = "/stereo/left/image_raw", "/stereo/right/image_raw"
SHARE_SLACK = 0.15


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("live") / "plate_1024x768_100"
    write_plate_bag(path, rigid_motions(PAIRS), width=1024, height=768, rate_hz=RATE_HZ)
    return path


def _stamps(bag: Path) -> list[int]:
    return sorted({t for _, t, _ in read_messages(bag, [LEFT])})


def _rewrite(bag: Path, out: Path, change) -> Path:
    """A copy of ``bag`` where ``change(topic, t, msg)`` gives the messages to write instead
    (a list of (topic, t, msg))."""
    with BagWriter(out, storage="mcap") as writer:
        for topic, t, msg in read_messages(bag):
            for topic_out, t_out, msg_out in change(topic, t, msg):
                writer.write(topic_out, msg_out, t_out)
    return out


def _restamped(msg, stamp_ns: int):
    msg = copy.deepcopy(msg)
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


def _state_params(tmp_path: Path) -> Path:
    params = tmp_path / "state.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "state_dir": str(tmp_path / "state"), "resume": True}}}))
    return params


def _watch_reference_ids(run: LiveRun, into: list[str]) -> None:
    """Every pair status's reference_id (the key a consumer reads per pair)."""
    from diagnostic_msgs.msg import DiagnosticArray

    from stereo_dic.ros import qos

    def on_diagnostics(msg) -> None:
        for status in msg.status:
            if status.name.endswith("/stereo_node/pair"):
                into.extend(kv.value for kv in status.values if kv.key == "reference_id")
    run.watcher.node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics,
                                         qos.results_qos())


def _live(played: Path, tmp_path: Path, env, *, during=None):
    """The graph with state folders, the bag played once the nodes are up; (what the watcher
    got, the log, the reference_id of every pair's status)."""
    ids: list[str] = []
    with LiveRun(played, tmp_path / "live.log", env, rate=PLAY_RATE,
                 params=_state_params(tmp_path)) as run:
        _watch_reference_ids(run, ids)
        play_when_up(run)
        got, log = play_through(run, PAIRS / (RATE_HZ * PLAY_RATE), during=during)
    return got, log, ids


def _kept_pace(got, before: list[int], after: list[int], log: str) -> list[int]:
    """The pairs of ``after`` that came out; asserts the event cost no more than a few pairs:
    the share delivered after it is that before it, less ``SHARE_SLACK`` (the share itself is
    what the machine allows: all pairs when idle; 0.2-0.3 was seen here with a load of 10
    from other jobs on the 2 cores, before and after alike)."""
    share = [sum(s in got.points for s in stamps) / len(stamps) for stamps in (before, after)]
    assert share[1] >= share[0] - SHARE_SLACK, f"{share} delivered before/after\n{log[-3000:]}"
    return [s for s in after if s in got.points]


def _stereo_status(got) -> dict[str, str]:
    return next(v for k, v in got.diagnostics.items() if k.endswith("/stereo_node"))


def test_a_killed_stereo_node_resumes_the_reference(bag, tmp_path, ros_env):
    killed_at: list[int] = []  # the newest pair out before the kill
    reference: list[int] = []  # the reference pair then

    def kill_when_due(run):
        if not killed_at and kill_node_when(run, "stereo_node", 20):
            killed_at.append(max(run.watcher.got.points))
            reference.append(run.watcher.got.reference_ns)

    got, log, ids = _live(bag, tmp_path, ros_env, during=kill_when_due)
    assert killed_at, log[-3000:]
    assert "stereo_node exited" in log and "resumed the reference pair" in log, log[-3000:]
    assert got.reference_ns == reference[0], log[-3000:]  # latched again, the same pair
    assert len(set(ids)) == 1, set(ids)
    after = [s for s in _stamps(bag) if s > killed_at[0]]
    back = next((s for s in after if s in got.points), None)
    assert back is not None and back - killed_at[0] <= 5e9, (back, killed_at, log[-3000:])
    before = [s for s in _stamps(bag) if got.reference_ns < s <= killed_at[0]]
    delivered = _kept_pace(got, before, [s for s in after if s >= back], log)
    offline = offline_from(bag, got.reference_ns, tmp_path)
    compare(got.points, offline, delivered, exact_until=None)


def test_stray_stamps_change_nothing_but_a_counter(bag, tmp_path, ros_env):
    stamps = _stamps(bag)
    zero_after, far_after = stamps[40], stamps[60]

    def strays(topic, t, msg):
        out = [(topic, t, msg)]
        if topic == LEFT and t == zero_after:
            out.append((topic, t + 30_000_000, _restamped(msg, 0)))
        if topic == RIGHT and t == far_after:
            out.append((topic, t + 30_000_000, _restamped(msg, t + 10**18)))
        return out

    played = _rewrite(bag, tmp_path / "strays", strays)
    got, log, ids = _live(played, tmp_path, ros_env)
    stereo = _stereo_status(got)
    assert stereo.get("dropped_left_stamp_zero") == "1", stereo
    assert stereo.get("dropped_right_stamp_far") == "1", stereo
    assert "went back" not in log and "new reference" not in log, log[-3000:]
    assert len(set(ids)) == 1, set(ids)
    after = [s for s in stamps if s >= got.reference_ns]
    _kept_pace(got, [s for s in after if s <= zero_after], [s for s in after if s > zero_after],
               log)
    delivered = [s for s in after if s in got.points]
    gaps = [s for s in after if s not in got.points]
    offline = offline_from(bag, got.reference_ns, tmp_path)
    compare(got.points, offline, delivered, exact_until=gaps[0] if gaps else after[-1])


def test_a_camera_clock_restart_keeps_the_reference(bag, tmp_path, ros_env):
    """Stamps an hour into the camera clocks; from pair 50 on the right camera's stamps are
    5 minutes earlier (it restarted with its clock set back) and go on."""
    restart_at = _stamps(bag)[50]

    def shifted(topic, t, msg):
        if hasattr(msg, "header"):
            msg = _restamped(msg, stamp_to_ns(msg.header.stamp) + HOUR_NS)
        return [(topic, t + HOUR_NS, msg)]

    def restarted(topic, t, msg):
        ((topic, t_out, msg),) = shifted(topic, t, msg)
        if topic == RIGHT and t >= restart_at:
            msg = _restamped(msg, stamp_to_ns(msg.header.stamp) - 300 * 10**9)
        return [(topic, t_out, msg)]

    straight = _rewrite(bag, tmp_path / "straight", shifted)
    played = _rewrite(bag, tmp_path / "restarted", restarted)
    got, log, ids = _live(played, tmp_path, ros_env)
    assert "clock restarted" in log, log[-3000:]
    assert len(set(ids)) == 1, set(ids)
    stamps = _stamps(straight)
    assert got.reference_ns < restart_at + HOUR_NS, log[-3000:]
    restart = restart_at + HOUR_NS
    delivered = _kept_pace(got, [s for s in stamps if got.reference_ns < s < restart],
                           [s for s in stamps if s >= restart + 1e9], log)  # 1 s to re-sync
    assert _stereo_status(got).get("dropped_right_stamp_far") in ("2", "3"), _stereo_status(got)
    offline = offline_from(straight, got.reference_ns, tmp_path)
    compare(got.points, offline, delivered, exact_until=None)
