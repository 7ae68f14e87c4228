"""Node-graph throughput: pairs/s, latency per node, peak memory (issue 8).

Offline: ``stereo-dic process`` (the real nodes on the local bus, one process) over synthetic
plate bags at 1224x1024 and 2448x2048 with about 2,000 and 10,000 points per camera; each
case runs in a child process so its peak RSS is its own. Live (``--live``, default on for the
small case): the four nodes as separate processes, pairs published at 5 Hz, end-to-end latency
from publishing a pair to receiving its dic/points, and each node process's peak RSS.

    .venv/bin/python benchmarks/pipeline.py [--quick] [--no-live]

``--quick``: only 1224x1024 with 2,000 points (offline and live). Offline it reports per node
the wall-clock and the process CPU time per pair (on a shared machine the wall clock mostly
measures the other jobs; the load average is recorded with each case). Prints a table and
writes benchmarks/results/pipeline.json (a ``--quick`` run replaces only its own case).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))  # the plate scene of the node tests
sys.path.insert(0, str(REPO))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(5, 95)))
os.environ.setdefault("NUMBA_CACHE_DIR", str(REPO / ".numba_cache"))

SIZES = [(1224, 1024), (2448, 2048)]
POINTS = [2000, 10000]
FRAMES = 6  # the reference pair + 5 tracked pairs
RESULTS = REPO / "benchmarks" / "results" / "pipeline.json"


def grid_step(width: int, height: int, points: int, subset: int = 21) -> tuple[int, int]:
    """The grid step whose point count is closest to ``points``, and that count."""
    from stereo_dic.core.grid import make_grid
    best = None
    for step in range(4, 200):
        n = make_grid((height, width), subset_size=subset, step=step).points.shape[0]
        if best is None or abs(n - points) < abs(best[1] - points):
            best = (step, n)
    return best


def make_bag(path: Path, width: int, height: int, frames: int) -> None:
    from nodes_scene import PlateMotion, make_stereo_bag
    motions = [PlateMotion((2e-4 * k, 1e-4 * k, 3e-4 * k), 5e-4 * k) for k in range(frames)]
    make_stereo_bag(path, motions, width=width, height=height, samples=1, field_width=0.13)


def params_file(path: Path, step: int, namespace: str = "/stereo") -> Path:
    """The grid step, and reliable image subscriptions: a 1-5 MB image sent best-effort loses
    a fragment now and then on a loaded machine (the sensor-data default drops it whole)."""
    import yaml
    def reliable() -> dict:  # a fresh dict each time: rcl refuses YAML aliases
        return {"subscription": {"reliability": "reliable", "depth": 10}}

    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "tracker.step": step,
        "qos_overrides": {f"{namespace}/left/image_raw": reliable(),
                          f"{namespace}/right/image_raw": reliable()}}}}))
    return path


# ------------------------------------------------------------------ one offline case (child)

def offline_case(bag: Path, params: Path, out: Path) -> dict:
    from stereo_dic.nodes import diagnostics, offline
    timings: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    original = offline.OfflineGraph.close
    original_attach = offline.LocalBus.attach
    original_done = diagnostics.NodeHealth.frame_done

    def close_and_collect(self):
        for node in self.nodes:
            timings[node.get_name()] = list(node.health.processing_log)
            cpu[node.get_name()] = list(getattr(node.health, "cpu_log", []))
        original(self)

    def attach_timed(self, node):
        # Process CPU time from the start of the callback (the bus runs one callback at a
        # time, so it is this node's, its kernel threads included): on a shared machine the
        # wall clock mostly measures the other jobs.
        original_attach(self, node)
        for callbacks in self.subscribers.values():
            for i, cb in enumerate(callbacks):
                if cb in [inp.callback for inp in node.inputs]:
                    callbacks[i] = _cpu_started(cb, node.health)

    def frame_done_timed(self, **kw):
        self.cpu_log = getattr(self, "cpu_log", [])
        self.cpu_log.append(time.process_time() - getattr(self, "cpu_t0", time.process_time()))
        original_done(self, **kw)

    offline.OfflineGraph.close = close_and_collect
    offline.LocalBus.attach = attach_timed
    diagnostics.NodeHealth.frame_done = frame_done_timed
    t0 = time.perf_counter()
    result = offline.process_bag(bag, out, params_file=str(params), progress=None)
    total = time.perf_counter() - t0
    steady = {name: sum(v[1:]) / max(len(v) - 1, 1) for name, v in timings.items()}
    steady_cpu = {name: sum(v[1:]) / max(len(v) - 1, 1) for name, v in cpu.items()}
    pair_s = sum(steady.values())  # one process: the nodes run one after the other
    return {
        "pairs": len(result.frames), "total_s": total,
        "reference_pair_s": sum(v[0] for v in timings.values() if v),
        "steady_pairs_per_s": 1.0 / pair_s if pair_s > 0 else None,
        "latency_ms_per_node": {k: 1e3 * v for k, v in steady.items()},
        "cpu_ms_per_node": {k: 1e3 * v for k, v in steady_cpu.items()},
        "cpu_ms_per_frame": {k: [round(1e3 * x, 1) for x in v] for k, v in cpu.items()},
        "load_average": os.getloadavg(),
        "valid_fraction": min(f.valid_fraction for f in result.frames),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _cpu_started(callback, health):
    def timed(msg):
        health.cpu_t0 = time.process_time()
        callback(msg)
    return timed


# ------------------------------------------------------------------ live case

def live_case(bag: Path, step: int, rate_hz: float = 5.0) -> dict:
    """The graph as separate processes, under a namespace of its own (other jobs on this
    host may share the DDS domain)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    from stereo_dic.nodes import graph
    from stereo_dic.nodes.common import LATCHED_QOS, RESULT_QOS
    from stereo_dic.ros.bag import read_messages
    from stereo_dic.ros.image import stamp_to_ns

    domain = random.randint(5, 95)
    ns = f"/bench_{os.getpid()}"
    params = params_file(Path(tempfile.gettempdir()) / f"bench_pipeline_{os.getpid()}.yaml",
                         step, ns)
    log = (Path(tempfile.gettempdir()) / "bench_pipeline_nodes.log").open("w")
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    msgs = list(read_messages(bag))
    pairs: dict[int, dict] = {}
    for topic, _, m in msgs:
        pairs.setdefault(stamp_to_ns(m.header.stamp), {})[topic] = m
    procs = graph.start_processes(graph.stereo_graph(), params_file=str(params), env=env,
                                  namespace=ns,
                                  stdout=log, stderr=log)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("bench_player", context=ctx)
    pubs = {t: node.create_publisher(CameraInfo if t.endswith("info") else Image,
                                     ns + t[len("/stereo"):],
                                     LATCHED_QOS if t.endswith("info") else RESULT_QOS)
            for t in pairs[min(pairs)]}
    received: dict[int, float] = {}
    node.create_subscription(PointCloud2, f"{ns}/dic/points",
                             lambda m: received.setdefault(stamp_to_ns(m.header.stamp),
                                                           time.perf_counter()), RESULT_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    sent: dict[int, float] = {}
    try:
        deadline = time.monotonic() + 120
        images = [p for t, p in pubs.items() if t.endswith("image_raw")]
        while any(p.get_subscription_count() < 2 for p in images):
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                raise RuntimeError("the node processes did not come up; see " + log.name)
            ex.spin_once(timeout_sec=0.1)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        stamps = sorted(pairs)
        # the reference pair first, then wait for its result (stereo matching happens once)
        for i, stamp in enumerate(stamps):
            for topic in sorted(pairs[stamp]):
                pubs[topic].publish(pairs[stamp][topic])
            sent[stamp] = time.perf_counter()
            wait_until = time.monotonic() + (60 if i == 0 else 1.0 / rate_hz)
            while time.monotonic() < wait_until and not (i == 0 and stamp in received):
                ex.spin_once(timeout_sec=0.01)
        end = time.monotonic() + 10
        while time.monotonic() < end and len(received) < len(stamps):
            ex.spin_once(timeout_sec=0.05)
        rss = {p.args[2].rsplit(".", 1)[-1] + f"[{i}]": _vm_hwm_mb(p.pid)
               for i, p in enumerate(procs)}
    finally:
        node.destroy_node()
        ctx.try_shutdown()
        graph.stop_processes(procs)
        log.close()
    lat = sorted(1e3 * (received[s] - sent[s]) for s in received if s != min(pairs))
    return {
        "rate_hz": rate_hz, "pairs_sent": len(sent), "pairs_received": len(received),
        "latency_ms_median": lat[len(lat) // 2] if lat else None,
        "latency_ms_max": lat[-1] if lat else None,
        "peak_rss_mb_per_process": rss,
    }


def _vm_hwm_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


# ------------------------------------------------------------------ driver

def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only 1224x1024 / 2,000 points")
    ap.add_argument("--no-live", action="store_true")
    ap.add_argument("--live-only", nargs=2, metavar=("WIDTH", "HEIGHT"), type=int,
                    help="only the live case of one size (2,000 points)")
    ap.add_argument("--child", nargs=3, metavar=("BAG", "PARAMS", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(offline_case(Path(args.child[0]), Path(args.child[1]),
                                      Path(args.child[2]))))
        return 0
    if args.live_only:
        return _live_only(*args.live_only)
    rows = []
    sizes = SIZES[:1] if args.quick else SIZES
    points = POINTS[:1] if args.quick else POINTS
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        tmp = Path(tmp)
        for width, height in sizes:
            bag = tmp / f"bag_{width}"
            t0 = time.perf_counter()
            make_bag(bag, width, height, FRAMES)
            print(f"rendered {width}x{height} bag in {time.perf_counter() - t0:.0f} s",
                  file=sys.stderr)
            for n in points:
                step, count = grid_step(width, height, n)
                params = params_file(tmp / f"p_{width}_{n}.yaml", step)
                out = tmp / f"out_{width}_{n}"
                child = subprocess.run([sys.executable, __file__, "--child", str(bag),
                                        str(params), str(out)], capture_output=True, text=True)
                if child.returncode != 0:
                    print(child.stderr[-2000:], file=sys.stderr)
                    return 1
                row = {"size": f"{width}x{height}", "points_per_camera": count, "step": step,
                       "offline": json.loads(child.stdout.strip().splitlines()[-1])}
                if not args.no_live and n == 2000:
                    row["live"] = live_case(bag, step)
                rows.append(row)
                _print_row(row)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"machine": os.uname().nodename, "cpus": os.cpu_count(),
                                   "frames_per_bag": FRAMES, "cases": _merged(rows)},
                                  indent=1))
    print(f"wrote {RESULTS}")
    return 0


def _merged(rows: list[dict]) -> list[dict]:
    """The earlier results with these cases replaced (``--quick`` keeps the other rows)."""
    def key(row: dict) -> tuple:
        return row["size"], row["step"]
    try:
        old = json.loads(RESULTS.read_text()).get("cases", [])
    except (OSError, ValueError):
        old = []
    new = {key(r) for r in rows}
    return [r for r in old if key(r) not in new] + rows


def _live_only(width: int, height: int) -> int:
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        bag = Path(tmp) / "bag"
        make_bag(bag, width, height, FRAMES)
        step, count = grid_step(width, height, 2000)
        live = live_case(bag, step)
    print(json.dumps({"size": f"{width}x{height}", "points_per_camera": count, "live": live}))
    return 0


def _print_row(row: dict) -> None:
    o = row["offline"]
    nodes = o["latency_ms_per_node"]
    per_node = " ".join(f"{k.replace('_tracker', '').replace('_node', '')}={v:.0f}"
                        for k, v in nodes.items())
    cpu = " ".join(f"{k.replace('_tracker', '').replace('_node', '')}={v:.0f}"
                   for k, v in o.get("cpu_ms_per_node", {}).items())
    print(f"{row['size']:>10} {row['points_per_camera']:>6} pts | offline "
          f"{o['steady_pairs_per_s']:5.1f} pairs/s (ref pair {o['reference_pair_s']:.1f} s) "
          f"| ms/node {per_node} | CPU ms/node {cpu} | peak {o['peak_rss_mb']:.0f} MB | "
          f"load {o['load_average'][0]:.1f}")
    if "live" in row:
        live = row["live"]
        print(f"{'':>10} live @ {live['rate_hz']:.0f} Hz: {live['pairs_received']}/"
              f"{live['pairs_sent']} pairs, latency median {live['latency_ms_median']} ms, "
              f"max {live['latency_ms_max']} ms, peak RSS/process "
              f"{max(v or 0 for v in live['peak_rss_mb_per_process'].values()):.0f} MB")


if __name__ == "__main__":
    sys.exit(main())
