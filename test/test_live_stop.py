"""Ctrl-C and SIGTERM stop the live graph (slow): `stereo-dic run` (one process per node,
composed, and the 2D graph) started as a user does, in its own process group; once every node
reports on /diagnostics, SIGINT goes to the whole group, as a terminal's Ctrl-C does. Every
process is gone within a few seconds, without a traceback and without a node started again.
The same when the graph was started with SIGINT ignored (a non-interactive shell's background
job), and for a SIGTERM to the runner alone (a service manager's stop)."""
from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest
from live_harness import Watcher, stereo_dic, warm_kernel_cache

pytestmark = [pytest.mark.ros, pytest.mark.slow]
STOP_WITHIN_S = 8.0
STEREO = ("/left_tracker", "/right_tracker", "/stereo_node", "/strain_node")
MONO = ("/left_tracker", "/strain_node")


def _descendants(pid: int) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        try:
            children = open(f"/proc/{p}/task/{p}/children").read().split()
        except OSError:
            continue
        for c in map(int, children):
            out.add(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][0] != "Z"
    except OSError:
        return False


def _run_and_stop(tmp_path, env, args, nodes, *, sig=signal.SIGINT, group=True,
                  sigint_ignored=False, after_s: float | None = None) -> str:
    """Start the graph, and once ``nodes`` all report (or ``after_s`` after the start, while
    they are still starting) send ``sig``; assert a clean stop of every process."""
    namespace = f"/stop_{os.getpid()}"
    warm_kernel_cache()
    log_path = tmp_path / "run.log"
    watcher = Watcher(int(env["ROS_DOMAIN_ID"]), namespace, images=False)

    def ignoring():
        if sigint_ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)

    with open(log_path, "w") as log:
        run = subprocess.Popen(stereo_dic("run", "--namespace", namespace, *args), env=env,
                               stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                               preexec_fn=ignoring)
        try:
            up = lambda: all(any(k.endswith(n) for k in watcher.got.diagnostics)  # noqa: E731
                             for n in nodes)
            if after_s is None:
                watcher.spin(90.0, until=up)
                assert up(), log_path.read_text()[-3000:]
            else:
                watcher.spin(after_s)
            pids = _descendants(run.pid) | {run.pid}
            t0 = time.monotonic()
            if group:
                os.killpg(run.pid, sig)
            else:
                run.send_signal(sig)
            status = run.wait(timeout=30)
            while any(_alive(p) for p in pids) and time.monotonic() - t0 < 30:
                time.sleep(0.05)
            took = time.monotonic() - t0
        finally:
            if run.poll() is None:
                os.killpg(run.pid, signal.SIGKILL)
            watcher.close()
    text = log_path.read_text()
    assert not [p for p in pids if _alive(p)], text[-3000:]
    assert took < STOP_WITHIN_S, (took, text[-3000:])
    # 130: the runner itself was still importing (the conventional status of a Ctrl-C)
    assert status in ((0, 130) if after_s is not None else (0,)), text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    assert "starting it again" not in text, text[-3000:]
    return text


@pytest.mark.parametrize("args, nodes", [(("--processes",), STEREO), ((), STEREO),
                                         (("--mono", "--processes"), MONO)],
                         ids=["processes", "composed", "mono-processes"])
def test_ctrl_c_stops_every_process(tmp_path, ros_env, args, nodes):
    _run_and_stop(tmp_path, ros_env, args, nodes)


def test_ctrl_c_of_a_background_job_stops_it_too(tmp_path, ros_env):
    """SIGINT ignored when the graph starts (as for `cmd &` in a script): the group's SIGINT
    still stops it, and the runner starts no node again."""
    _run_and_stop(tmp_path, ros_env, ("--mono", "--processes"), MONO, sigint_ignored=True)


@pytest.mark.parametrize("after_s", [1.0, 2.5])
def test_ctrl_c_while_the_nodes_start(tmp_path, ros_env, after_s):
    """The nodes are still importing, warming up or subscribing: they stop as quietly."""
    _run_and_stop(tmp_path, ros_env, ("--processes",), STEREO, after_s=after_s)


def test_sigterm_to_the_runner_stops_the_graph(tmp_path, ros_env):
    _run_and_stop(tmp_path, ros_env, ("--processes",), STEREO, sig=signal.SIGTERM,
                  group=False)


@pytest.mark.parametrize("processes", [True, False], ids=["processes", "composed"])
def test_ctrl_c_mid_stream_stops_cleanly(tmp_path, ros_env, processes):
    """Ctrl-C while pairs are being tracked and triangulated (work in flight on every node's
    worker thread): the same clean stop."""
    from live_harness import LiveRun, play_when_up

    from stereo_dic.synthetic.plate_stream import rigid_motions, write_plate_bag
    bag = tmp_path / "plate"
    write_plate_bag(bag, rigid_motions(20), width=1024, height=768, rate_hz=10.0)
    with LiveRun(bag, tmp_path / "live.log", ros_env, rate=0.5, processes=processes,
                 play_args=("--loop",)) as run:
        play_when_up(run)
        run.watcher.spin(60.0, until=lambda: len(run.watcher.got.points) >= 3)
        assert len(run.watcher.got.points) >= 3, run.log()[-3000:]
        pids = _descendants(run.graph.pid) | {run.graph.pid}
        t0 = time.monotonic()
        status = run.stop_graph()
        while any(_alive(p) for p in pids) and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        took = time.monotonic() - t0
        text = run.log()
    assert not [p for p in pids if _alive(p)] and took < STOP_WITHIN_S, (took, text[-3000:])
    assert status == 0 and "Traceback" not in text, text[-3000:]
    assert "starting it again" not in text, text[-3000:]
