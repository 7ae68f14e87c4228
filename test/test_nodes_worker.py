"""The node worker: heavy work off the executor thread, results back on it, latest wins."""
from __future__ import annotations

import threading
import time

import pytest

from stereo_dic.errors import InputError
from stereo_dic.nodes.common import DicNode

pytestmark = pytest.mark.ros


@pytest.fixture
def node():
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    ctx = Context()
    rclpy.init(context=ctx)
    n = DicNode("worker_test", [], context=ctx)
    n.executor_ = SingleThreadedExecutor(context=ctx)
    n.executor_.add_node(n)
    yield n
    n.destroy_node()
    ctx.try_shutdown()


def spin_until(node, done, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not done() and time.monotonic() < deadline:
        node.executor_.spin_once(timeout_sec=0.02)
    assert done()


def test_live_work_runs_on_its_thread_and_done_on_the_executors(node):
    seen = {}
    node.worker.submit("job", lambda: seen.setdefault("work", threading.get_ident()) or 7,
                       lambda r: seen.update(done=threading.get_ident(), result=r))
    spin_until(node, lambda: "done" in seen)
    assert seen["work"] != threading.get_ident()
    assert seen["done"] == threading.get_ident()  # this thread spins the executor


def test_on_the_offline_bus_everything_runs_at_once(node):
    from stereo_dic.nodes.offline import LocalBus
    LocalBus().attach(node)  # what the offline driver does
    out = []
    node.worker.submit("job", lambda: threading.get_ident(), out.append)
    assert out == [threading.get_ident()]


def test_a_parallel_offline_bus_waits_for_the_workers(node):
    """Two nodes' jobs run at the same time; the bus delivers what they publish and runs
    their results in its own thread before it returns."""
    from std_msgs.msg import Header

    from stereo_dic.nodes.offline import LocalBus
    from stereo_dic.ros.qos import results_qos
    other = DicNode("worker_test_2", [], context=node.context)
    bus = LocalBus(parallel=True)
    both = threading.Barrier(2, timeout=5)  # passes only if the two jobs overlap
    done: list[tuple[str, int]] = []

    def job(n):
        both.wait()
        return n.get_name()

    for n in (node, other):
        n.add_input("/go", Header, lambda msg, n=n: n.worker.submit(
            "job", lambda: job(n), lambda name: done.append((name, threading.get_ident()))),
            results_qos())
        bus.attach(n)
    bus.deliver("/go", Header())
    assert sorted(name for name, _ in done) == ["worker_test", "worker_test_2"]
    assert {ident for _, ident in done} == {threading.get_ident()}
    other.destroy_node()


def test_jobs_of_one_lane_replace_each_other_while_they_wait(node):
    gate = threading.Event()
    ran, dropped = [], []
    node.worker.submit("blocker", gate.wait)
    for k in range(4):
        node.worker.submit("frame", lambda k=k: ran.append(k), lane="frame",
                           dropped=lambda k=k: dropped.append(k))
    assert node.worker.busy("frame") == 1 and dropped == [0, 1, 2]
    gate.set()
    spin_until(node, lambda: not node.worker.busy())
    assert ran == [3]


def test_a_failing_job_is_reported_and_its_recovery_runs(node):
    recovered = []
    node.worker.submit("bad input", lambda: (_ for _ in ()).throw(InputError("no texture")),
                       lambda r: pytest.fail("done must not run"),
                       failed=lambda exc: recovered.append((str(exc), threading.get_ident())))
    node.worker.submit("a bug", lambda: 1 / 0)
    spin_until(node, lambda: node.health.internal_errors == 1 and recovered)
    assert recovered == [("no texture", threading.get_ident())]
    # the expected error is the recovery's to report; the bug is an internal error
    assert node.health.rejected_messages == 0 and "ZeroDivisionError" in node.health.last_error
    assert node.health.to_status().level == b"\x02"


def test_a_node_without_jobs_spins_on_the_events_executor():
    """The recorder takes no worker jobs: it has no guard condition, which rclpy's
    EventsExecutor cannot serve, and main.new_executor gives it that executor."""
    import rclpy
    from rclpy.context import Context

    from stereo_dic.nodes.main import new_executor
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        n = DicNode("events_test", [], context=ctx)
        assert not list(n.guards)
        executor = new_executor("recorder", ctx)
        if type(executor).__name__ == "SingleThreadedExecutor":
            pytest.skip("this rclpy has no EventsExecutor")
        assert new_executor("tracker", ctx).__class__.__name__ == "SingleThreadedExecutor"
        executor.add_node(n)
        ticks = []
        n.create_timer(0.01, lambda: ticks.append(1))
        deadline = time.monotonic() + 5
        while len(ticks) < 3 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert len(ticks) >= 3
        executor.shutdown()
        n.destroy_node()
    finally:
        ctx.try_shutdown()


def test_the_first_job_makes_the_guard_condition(node):
    assert not list(node.guards)
    got = []
    node.worker.submit("job", lambda: 7, got.append)
    spin_until(node, lambda: got == [7])
    assert len(list(node.guards)) == 1


def _realtime_allowed() -> bool:
    """Whether this process may use the real-time scheduler (root, CAP_SYS_NICE, rtprio)."""
    import os

    from stereo_dic.core.tracking import parallel
    ok: list[bool] = []
    probe = threading.Thread(target=lambda: ok.append(parallel.set_thread_realtime(1)))
    probe.start()
    probe.join()
    return ok[0] and os.sched_getscheduler(0) == os.SCHED_OTHER  # the probe's only


def _scheduler_of_a_job(node, realtime_priority, *, started_realtime: bool) -> int:
    """The scheduling policy a job of a worker runs under, its thread started (by the first
    submit) from a real-time thread or a normal one."""
    import os

    from stereo_dic.core.tracking import parallel
    from stereo_dic.nodes.worker import Worker
    worker = Worker(node, realtime_priority=realtime_priority)
    seen: list[int] = []

    def start() -> None:
        if started_realtime:
            assert parallel.set_thread_realtime(5)
        worker.submit("job", lambda: seen.append(os.sched_getscheduler(0)))
    starter = threading.Thread(target=start)
    starter.start()
    starter.join()
    spin_until(node, lambda: seen)
    worker.close()
    return seen[0]


@pytest.mark.skipif(not hasattr(threading, "get_native_id"), reason="needs Linux threads")
def test_a_workers_scheduling_is_its_own_not_its_starters(node):
    """The fast gauges' thread is real-time; the full field's worker, started by an
    executor that is real-time beside those gauges, runs under the normal scheduler; a worker
    without a say inherits (docs/gauges.md#the-fast-path)."""
    import os
    if not _realtime_allowed():
        pytest.skip("this user may not use the real-time scheduler")
    assert _scheduler_of_a_job(node, 10, started_realtime=False) == os.SCHED_FIFO
    assert _scheduler_of_a_job(node, 0, started_realtime=True) == os.SCHED_OTHER
    assert _scheduler_of_a_job(node, None, started_realtime=True) == os.SCHED_FIFO
    assert _scheduler_of_a_job(node, None, started_realtime=False) == os.SCHED_OTHER
