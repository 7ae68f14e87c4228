"""The live graph as a user starts it, watched from outside (shared by tests and benchmarks).

``LiveRun`` starts ``stereo-dic run`` (one process per node, or composed) and then
``stereo-dic play BAG`` without waiting for subscribers, in a DDS domain and namespace of its
own, while an independent subscriber (``Watcher``, in this process) records every dic/points
cloud, the reference pair (``right/dic/seeds``) and when each left image and each cloud
arrived. Nothing is overridden: the nodes run with their default parameters and QoS unless a
params file is given.

Each run is a start of the graph after the first one on the machine: numba's kernel cache is
filled before (``warm_kernel_cache``). The first start after an install compiles for about
20 s before the nodes subscribe (docs/live.md); test_tracking_warmup covers that start.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stereo_dic.nodes import clouds
from stereo_dic.ros.bag import BagWriter, header_stamp_ns, read_raw

POINTS = "/stereo/dic/points"
DISPLACEMENT_TOL_M = 2e-6


@dataclass
class Received:
    points: dict[int, object] = field(default_factory=dict)  # stamp -> dic/points
    points_at: dict[int, float] = field(default_factory=dict)  # stamp -> monotonic arrival
    image_at: dict[int, float] = field(default_factory=dict)  # stamp -> left image arrival
    reference_ns: int | None = None
    diagnostics: dict[str, dict[str, str]] = field(default_factory=dict)  # node -> values
    pair_warnings: dict[int, str] = field(default_factory=dict)  # stamp -> its /pair warnings
    last_result_at: float = 0.0  # monotonic arrival of the latest cloud or pair status


def warm_kernel_cache() -> None:
    """Compile the default tracker and stereo-matching kernels into numba's on-disk cache
    (``NUMBA_CACHE_DIR``, inherited by the graph's processes); once per test process, as
    ``warm_up`` does each warm-up once."""
    from stereo_dic.core.tracking.tracker import TrackerSettings
    from stereo_dic.core.tracking.warmup import warm_up
    warm_up(TrackerSettings(), given_points=True)
    warm_up(TrackerSettings(shape_function="quadratic"), given_points=True)


class Watcher:
    """An rclpy node of its own context that records what the graph publishes."""

    def __init__(self, domain_id: int, namespace: str, *, images: bool = True) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import Image, PointCloud2

        from stereo_dic.ros import qos
        from stereo_dic.ros.image import stamp_to_ns

        self.got = Received()
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("live_watcher", context=self.context)
        ns = namespace.rstrip("/")

        def on_points(msg) -> None:
            stamp = stamp_to_ns(msg.header.stamp)
            self.got.points[stamp] = msg
            self.got.points_at[stamp] = self.got.last_result_at = time.monotonic()

        def on_image(data: bytes) -> None:
            self.got.image_at.setdefault(header_stamp_ns(data), time.monotonic())

        def on_seeds(msg) -> None:
            self.got.reference_ns = stamp_to_ns(msg.header.stamp)

        def on_diagnostics(msg) -> None:
            # the latest status of each node; statuses from two threads of a node may arrive
            # out of order, the counters tell which is later
            for status in msg.status:
                if status.name.startswith(ns + "/"):
                    values = {kv.key: kv.value for kv in status.values}
                    if status.name.endswith("/pair") and "stamp" in values:
                        self.got.pair_warnings[int(values["stamp"])] = values.get("warnings", "")
                        self.got.last_result_at = time.monotonic()
                    old = self.got.diagnostics.get(status.name, {})
                    if int(values.get("frames", 0)) >= int(old.get("frames", 0)):
                        self.got.diagnostics[status.name] = values

        self.node.create_subscription(PointCloud2, f"{ns}/dic/points", on_points,
                                      qos.results_qos())
        self.node.create_subscription(PointCloud2, f"{ns}/right/dic/seeds", on_seeds,
                                      qos.latched_qos())
        self.node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics,
                                      qos.results_qos())
        if images:  # a viewer of the camera, as on a rig; the start of the latency. Raw:
            # the stamp is read from the message's bytes, the pixels never become a Python
            # object (1.25 MB at 50 Hz would cost this watcher a tenth of a core)
            self.node.create_subscription(Image, f"{ns}/left/image_raw", on_image,
                                          qos.image_qos(), raw=True)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin(self, seconds: float, until=None) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not (until and until()):
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


def stereo_dic(*args: str) -> list[str]:
    return [sys.executable, "-m", "stereo_dic.cli.main", *args]


class LiveRun:
    """``stereo-dic run`` + ``stereo-dic play``, watched; use as a context manager. The graph
    starts on entering unless ``graph_first=False`` (then ``start_graph()`` when wanted)."""

    def __init__(self, bag: Path, logs: Path, env: dict[str, str], *, rate: float,
                 processes: bool = True, tiles: int = 1, params: Path | None = None,
                 namespace: str | None = None, play_args: Sequence[str] = (),
                 graph_first: bool = True, watch_images: bool = True) -> None:
        self.bag, self.env, self.rate = bag, env, rate
        self.namespace = namespace or f"/live_{os.getpid()}"
        self.run_cmd = stereo_dic("run", "--namespace", self.namespace, "--tiles", str(tiles),
                                  *(["--processes"] if processes else []),
                                  *(["--params", str(params)] if params else []))
        self.play_cmd = stereo_dic("play", str(bag), "--rate", str(rate), "--namespace",
                                   self.namespace, "--start-delay", "0", *play_args)
        self.log_path = logs
        self.graph_first = graph_first
        self.watch_images = watch_images  # the watcher is a viewer of the left camera too
        self.graph: subprocess.Popen | None = None
        self.player: subprocess.Popen | None = None
        self.watcher: Watcher | None = None

    def __enter__(self) -> LiveRun:
        warm_kernel_cache()
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in __exit__
        self.watcher = Watcher(int(self.env["ROS_DOMAIN_ID"]), self.namespace,
                               images=self.watch_images)
        if self.graph_first:
            self.start_graph()
        return self

    def start_graph(self) -> None:
        # own process group: a SIGINT reaches the graph and every node process it started,
        # as Ctrl-C in a terminal does
        self.graph = subprocess.Popen(self.run_cmd, env=self.env, stdout=self._log,
                                      stderr=subprocess.STDOUT, start_new_session=True)

    def play(self, *, delay_s: float = 0.0) -> None:
        """Start the player (the nodes may still be starting: nobody waits for anybody)."""
        self.watcher.spin(delay_s)
        self.player = subprocess.Popen(self.play_cmd, env=self.env, stdout=self._log,
                                       stderr=subprocess.STDOUT)

    def wait_played(self, timeout: float, settle_s: float = 3.0,
                    max_settle_s: float = 60.0) -> int:
        """Spin until the player is done and then until no result came for ``settle_s``
        (at most ``max_settle_s``): a loaded graph may still be working through the pairs it
        buffered, and a result lost on the way is re-sent after a writer's heartbeat."""
        deadline = time.monotonic() + timeout
        while self.player.poll() is None and time.monotonic() < deadline:
            self.watcher.spin(0.2)
        played = time.monotonic()
        got = self.watcher.got

        def quiet() -> bool:
            return time.monotonic() - max(played, got.last_result_at) >= settle_s

        self.watcher.spin(max_settle_s, until=quiet)
        return self.player.poll()

    def stop_graph(self) -> int | None:
        if self.graph is None or self.graph.poll() is not None:
            return None if self.graph is None else self.graph.returncode
        os.killpg(self.graph.pid, signal.SIGINT)
        try:
            return self.graph.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(self.graph.pid, signal.SIGKILL)
            return self.graph.wait()

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def __exit__(self, *exc) -> None:
        if self.player is not None and self.player.poll() is None:
            self.player.kill()
        self.stop_graph()
        if self.watcher is not None:
            self.watcher.close()
        self._log.close()


STEREO_NODES = ("/stereo_node", "/left_tracker", "/right_tracker")


def play_when_up(run: LiveRun, nodes: Sequence[str] = STEREO_NODES) -> None:
    """Start the player once ``nodes`` report on /diagnostics (they are up), so that a test
    has its whole stream after the start of the graph."""
    got = run.watcher.got
    run.watcher.spin(60.0, until=lambda: all(any(k.endswith(n) for k in got.diagnostics)
                                             for n in nodes))
    run.play()


def play_through(run: LiveRun, seconds: float, *, during=None) -> tuple[Received, str]:
    """Spin while the player plays (at most ``seconds`` + 90 s), calling ``during(run)``
    between spins, then 6 s more; asserts the player finished and a reference was taken."""
    deadline = time.monotonic() + seconds + 90
    while run.player.poll() is None and time.monotonic() < deadline:
        run.watcher.spin(0.2)
        if during is not None:
            during(run)
    run.watcher.spin(6.0)
    log = run.log()
    assert run.player.poll() == 0, log[-3000:]
    assert run.watcher.got.reference_ns is not None, log[-3000:]
    return run.watcher.got, log


def node_pid(run: LiveRun, name: str) -> int | None:
    """The pid of the node process ``name`` that `stereo-dic run --processes` started."""
    children = f"/proc/{run.graph.pid}/task/{run.graph.pid}/children"
    for pid in open(children).read().split():
        try:
            cmd = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if f"__node:={name}".encode() in cmd:
            return int(pid)
    return None


def kill_node_when(run: LiveRun, name: str, pairs: int) -> bool:
    """SIGKILL (no clean-up at all) node process ``name`` once ``pairs`` pairs came out after
    the reference; True when it was killed now."""
    got = run.watcher.got
    pid = node_pid(run, name) if got.reference_ns is not None and len(got.points) >= pairs \
        else None
    if pid is not None:
        os.kill(pid, signal.SIGKILL)
    return pid is not None


def bag_from(bag: Path, out: Path, first_stamp_ns: int) -> Path:
    """A copy of ``bag`` from ``first_stamp_ns`` on (what the live graph saw as its test)."""
    with BagWriter(out, storage="mcap") as writer:
        for topic, msgtype, stamp, raw in read_raw(bag):
            if stamp >= first_stamp_ns:
                writer.write_raw(topic, msgtype, raw, stamp)
    return out


def bag_stamps(pairs: int, rate_hz: float) -> list[int]:
    """The stamps of ``synthetic.plate_stream.write_plate_bag``."""
    return [1_000_000_000 + round(k * 1e9 / rate_hz) for k in range(pairs)]


def offline_from(bag: Path, reference_ns: int, folder: Path, *options: str) -> dict[int, object]:
    """dic/points of `stereo-dic process` on the bag from ``reference_ns`` on."""
    from nodes_helpers import outputs_by_stamp, process_bag
    trimmed = bag_from(bag, folder / "from_reference", reference_ns)
    results = process_bag(trimmed, folder / "offline", *options) / "results"
    return outputs_by_stamp(results, [POINTS])[POINTS]


def compare(live: dict, offline: dict, stamps: list[int], *, exact_until: int | None) -> None:
    """Same grid and point ids; up to ``exact_until`` every value within 1e-5 relative (the
    same frames were tracked in the same order), after it the displacements within 2 um where
    both are valid, and as many valid points as offline (no pair published half done)."""
    for stamp in stamps:
        a, grid_a = clouds.read(live[stamp], clouds.POINT_FIELDS)
        b, grid_b = clouds.read(offline[stamp], clouds.POINT_FIELDS)
        assert grid_a == grid_b and live[stamp].header.frame_id == offline[stamp].header.frame_id
        np.testing.assert_array_equal(a["id"], b["id"])
        if exact_until is not None and stamp <= exact_until:
            np.testing.assert_array_equal(a["valid"], b["valid"], err_msg=str(stamp))
            ok = a["valid"]
            for name in clouds.POINT_FIELDS:
                np.testing.assert_allclose(a[name][ok], b[name][ok], rtol=1e-5, atol=1e-12,
                                           err_msg=f"{name} {stamp}")
            continue
        assert a["valid"].sum() >= 0.99 * b["valid"].sum(), stamp
        ok = a["valid"] & b["valid"]
        for name in ("dx", "dy", "dz"):
            err = np.abs(a[name][ok] - b[name][ok]).max()
            assert err < DISPLACEMENT_TOL_M, f"{name} {stamp}: {err * 1e6:.2f} um"
