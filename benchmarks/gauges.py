"""The gauges' fast path live: rate and latency of dic/gauges/fast beside the full field.

Each case writes a synthetic stereo bag of a moving, stretching plate (``synthetic.plate_stream``,
forth and back so ``play --loop`` streams it without a jump), starts ``stereo-dic run
--processes --fast-gauges`` with 8 gauges (6 extensometers, 2 probes) and the full-field grid
of the live benchmark's case (about 2,000 / 10,000 points per camera), and plays the bag at
``--rate-hz`` (50) without waiting for subscribers, as a camera does. ``--input``: the fast
node's input (docs/gauges.md#the-fast-path): ``trackers`` (default; the tracker nodes track
the gauges' nodes and publish ``<camera>/dic/gauge_track``), ``images`` (the fast node tracks
them in the images itself) or ``both`` (one run each). An independent subscriber (this
process) records when each left image arrives and when its dic/gauges/fast, both cameras'
gauge tracks and dic/points arrive: latency = gauge value received - image received. Figures
over the pairs whose left image arrived in the ``--seconds`` after ``--warmup`` s past the
reference pair, with the CPU (cores) each process used over that window and the load average
before and after. Rates are wall-clock, per second of that window: the images the subscriber
received ("camera Hz: played / received", less than played when the player falls behind),
the fast values and the full-field clouds of those images.

Then, in this process alone, the core of the fast path (``core.gauges.fast.FastGauges``, the
same 8 gauges, the kernels serial as in the tracker nodes' gauge threads and on the kernel
pool): wall and CPU time per stereo pair, and its two parts: one camera's nodes (what each
tracker node spends per image) and the triangulation and evaluation (the fast node's share),
over ``--pairs`` pairs of the plate, the reference set up from the closed-form right
partners of the grid (what the stereo match gives). CPU time per pair is
what the fast path costs whatever else runs; the live figures depend on the machine's load.

    .venv/bin/python benchmarks/gauges.py [--quick] [--seconds S] [--core-only]
        [--input trackers|images|both] [--rate-hz HZ [HZ ...]] [--full-points N]

``--quick``: 1224 x 1024 only. Prints tables, writes benchmarks/results/gauges.json (or
``--out``).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(5, 95)))
os.environ.setdefault("NUMBA_CACHE_DIR", str(REPO / ".numba_cache"))

RESULTS = REPO / "benchmarks" / "results" / "gauges.json"
CASES = [((1224, 1024), 2000), ((2448, 2048), 10000)]
BAG_RATE_HZ = 10.0


def gauge_params(width: int, height: int, step: int, source: str = "trackers") -> str:
    """8 gauges over the middle of the view: 6 extensometers (3 along x, 3 along y), 2
    probes; and the full field's grid step."""
    cx, cy, a = width / 2, height / 2, 0.3 * min(width, height)
    lines = []
    for i, off in enumerate((-0.5, 0.0, 0.5)):
        lines.append(f"e{i}x: 'extensometer {cx - a:.0f} {cy + off * a:.0f} "
                     f"{cx + a:.0f} {cy + off * a:.0f}'")
        lines.append(f"e{i}y: 'extensometer {cx + off * a:.0f} {cy - a:.0f} "
                     f"{cx + off * a:.0f} {cy + a:.0f}'")
    lines += [f"p0: 'probe {cx:.0f} {cy:.0f}'", f"p1: 'probe {cx + a / 2:.0f} {cy - a / 2:.0f}'"]
    body = "".join(f"      {line}\n" for line in lines)
    return (f"/**:\n  ros__parameters:\n    tracker.step: {step}\n"
            f"/stereo/gauges_fast_node:\n  ros__parameters:\n    input: {source}\n"
            f"/stereo/gauges_node:\n  ros__parameters:\n    gauges:\n{body}")


def run_case(size: tuple[int, int], points: int, rate_hz: float, seconds: float,
             warmup_s: float, work: Path, source: str = "trackers") -> dict:
    from live import cpu_seconds, grid_step, node_processes
    from live_harness import LiveRun
    from sensor_msgs.msg import JointState, PointCloud2

    from stereo_dic.ros import qos
    from stereo_dic.ros.image import stamp_to_ns
    from stereo_dic.synthetic.plate_stream import ping_pong, rigid_motions, write_plate_bag
    width, height = size
    step, n_points = grid_step(width, height, points)
    distinct = 20 if width * height < 2e6 else 10
    bag = work / f"plate_{width}x{height}"
    if not bag.exists():
        write_plate_bag(bag, rigid_motions(distinct, step_m=(4e-6, 2e-6, 6e-6),
                                           stretch_step=2e-5),
                        width=width, height=height, rate_hz=BAG_RATE_HZ, field_width=0.13,
                        order=ping_pong(distinct, 2 * (distinct - 1)))
    params = work / f"gauges_{width}.yaml"
    params.write_text(gauge_params(width, height, step, source))
    fast_at: dict[int, float] = {}
    tracks_at: dict[str, dict[int, float]] = {"left": {}, "right": {}}
    fast_valid: list[float] = []
    load_before = os.getloadavg()
    with LiveRun(bag, work / "live.log", dict(os.environ), rate=rate_hz / BAG_RATE_HZ,
                 params=params, play_args=("--loop",), graph_first=False,
                 namespace="/stereo") as run:  # the params-file names /stereo/gauges_node
        run.run_cmd.append("--fast-gauges")
        watcher = run.watcher

        def on_fast(msg) -> None:
            fast_at.setdefault(stamp_to_ns(msg.header.stamp), time.monotonic())
            c = dict(zip(msg.name, msg.position, strict=True))
            fast_valid.append(np.mean([v for k, v in c.items() if k.endswith("/valid")]))

        watcher.node.create_subscription(JointState, "/stereo/dic/gauges/fast", on_fast,
                                         qos.results_qos())
        for camera, arrived in tracks_at.items():  # the trackers' gauge tracks (split path)
            watcher.node.create_subscription(
                PointCloud2, f"/stereo/{camera}/dic/gauge_track",
                lambda m, a=arrived: a.setdefault(stamp_to_ns(m.header.stamp),
                                                  time.monotonic()), qos.results_qos())
        run.start_graph()
        run.play()
        watcher.spin(90.0, until=lambda: watcher.got.reference_ns is not None)
        watcher.spin(warmup_s)
        procs = {**node_processes(run.graph.pid), "player": run.player.pid,
                 "benchmark subscriber": os.getpid()}
        cpu0, t0 = _cpu(procs, cpu_seconds), time.monotonic()
        end = t0 + seconds
        while time.monotonic() < end:
            watcher.spin(0.2)
        t_end = time.monotonic()
        cpu1 = _cpu(procs, cpu_seconds)
        run.player.send_signal(2)
        watcher.spin(2.0)
        got = watcher.got
        log = run.log()
    ref = got.reference_ns
    if ref is None:
        return {"image": f"{width}x{height}", "error": "no reference pair", "log": log[-3000:]}
    steady = sorted(s for s, t in got.image_at.items() if t0 <= t <= t_end)
    done = [s for s in steady if s in fast_at]
    latency = [fast_at[s] - got.image_at[s] for s in done]
    # image -> the later of the two cameras' gauge tracks (the trackers' part)
    both = [s for s in done if s in tracks_at["left"] and s in tracks_at["right"]]
    to_tracks = [max(tracks_at["left"][s], tracks_at["right"][s]) - got.image_at[s]
                 for s in both]
    # wall-clock rates over the window: a player that falls behind the bag's rate (a loaded
    # machine; 2448 x 2048 at 50 Hz is 500 MB/s of images) delivers fewer images than "camera
    # Hz" says, and a per-stamp rate would hide it
    window_s = t_end - t0
    full = [s for s in steady if s in got.points]
    fast_diag = next((v for k, v in got.diagnostics.items() if k.endswith("/gauges_fast_node")),
                     {})
    gauge_busy = {k.rsplit("/", 1)[1]: v.get("dropped_gauge_busy", "0")
                  for k, v in got.diagnostics.items() if k.endswith("_tracker")}
    return {
        "image": f"{width}x{height}", "points_per_camera": n_points, "gauges": 8,
        "camera_rate_hz": rate_hz, "seconds": seconds, "steady_pairs": len(steady),
        "fast_pairs": len(done),
        "camera_received_hz": len(steady) / window_s,
        "fast_rate_hz": len(done) / window_s,
        "fast_per_image": len(done) / len(steady) if steady else float("nan"),
        "full_field_rate_hz": len(full) / window_s,
        "input": source,
        "latency_ms": _percentiles_ms(latency),
        "image_to_tracks_ms": _percentiles_ms(to_tracks),
        "fast_valid_fraction": float(np.mean(fast_valid)) if fast_valid else float("nan"),
        "fast_node": {k: v for k, v in fast_diag.items() if k.startswith(("dropped", "frames",
                                                                          "processing"))},
        "trackers_dropped_gauge_busy": gauge_busy,
        "cpu_cores": {k: round((cpu1[k] - cpu0[k]) / (t_end - t0), 3) for k in cpu0},
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        **({"log": log[-6000:], "log_gauges": [
            line for line in log.splitlines()
            if any(w in line for w in ("gauge", "Error", "error", "Traceback"))][:60]}
           if len(done) < 10 else {}),
    }


def _ms3(d: dict, keys: tuple[str, ...] = ("median", "p95", "max")) -> str:
    """'median / p95 / max' of a ``_percentiles_ms`` dict (nan where missing)."""
    return " / ".join(f"{d.get(k, float('nan')):.1f}" for k in keys)


def _cpu(procs: dict[str, int], cpu_seconds) -> dict[str, float]:
    out = {}
    for name, pid in procs.items():
        try:
            out[name] = cpu_seconds(pid)
        except OSError:
            out[name] = float("nan")
    return out


def _percentiles_ms(seconds: list[float]) -> dict:
    return {k: float(1e3 * np.percentile(seconds, q)) for k, q in
            (("median", 50), ("p95", 95), ("max", 100))} if seconds else {}


def core_case(size: tuple[int, int], points: int, pairs: int) -> dict:
    """Wall and CPU ms per pair of FastGauges.track on the plate (module doc)."""
    import numba
    from live import grid_step

    from stereo_dic.core.gauges.definitions import parse_gauge
    from stereo_dic.core.gauges.fast import FastGauges, FastReference
    from stereo_dic.core.tracking.grid import make_grid
    from stereo_dic.synthetic.plate_stream import PlateMotion, PlateStream, rigid_motions
    from stereo_dic.synthetic.render import intersect_plane
    from stereo_dic.synthetic.rig import default_rig
    width, height = size
    step, _ = grid_step(width, height, points)
    rig = default_rig(width, height, field_width=0.13)
    plate = PlateStream(rig, field_width=0.13)
    left_px = make_grid((height, width), subset_size=21, step=step).points
    n = rig.left.undistort_normalized(left_px)
    X, Y = intersect_plane(rig.left, n[:, 0], n[:, 1], np.eye(3), np.zeros(3))
    right_px = rig.right.project(np.c_[X, Y, np.zeros(len(X))])
    ref = FastReference(plate.image(rig.left, PlateMotion(), seed=0),
                        plate.image(rig.right, PlateMotion(), seed=1), left_px, right_px,
                        np.ones(len(left_px), bool), rig)
    doc = gauge_params(width, height, step).split("gauges:\n", 1)[1]
    gauges = [parse_gauge(*(s.strip().strip("'") for s in line.split(":", 1)))
              for line in doc.splitlines() if line.strip()]
    frames = [(plate.image(rig.left, m, seed=2 * k + 2), plate.image(rig.right, m, seed=2 * k + 3))
              for k, m in enumerate(rigid_motions(pairs, step_m=(4e-6, 2e-6, 6e-6),
                                                  stretch_step=2e-5))]
    out = {"image": f"{width}x{height}", "gauges": len(gauges), "pairs": pairs}
    threads = numba.config.NUMBA_NUM_THREADS
    for label, n_threads in (("serial", 1), ("pool", threads)):
        fast = FastGauges(serial=n_threads == 1)
        problems = fast.set_reference(ref, gauges)
        fast.track(*frames[0])  # the first pair seeds (a cold start), not counted
        wall, cpu, valid, camera, evaluate = [], [], [], [], []
        for left, right in frames[1:]:
            t0, c0 = time.perf_counter(), time.process_time()
            tracks = [fast.cameras[c].track(image) for c, image in
                      zip(("left", "right"), (left, right), strict=True)]
            t1 = time.perf_counter()
            values = fast.evaluate(*tracks)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            camera.append((t1 - t0) / 2)
            evaluate.append(time.perf_counter() - t1)
            valid.append(np.mean([v.valid for v in values]))
        out[label] = {"threads": n_threads, "nodes": int(len(fast.nodes)),
                      "trackers_per_camera": fast.cameras["left"].tracker_count,
                      "problems": problems, "wall_ms": _percentiles_ms(wall),
                      "cpu_ms_median": float(1e3 * np.median(cpu)),
                      "camera_ms_median": float(1e3 * np.median(camera)),
                      "evaluate_ms_median": float(1e3 * np.median(evaluate)),
                      "valid_fraction": float(np.mean(valid))}
    out["beside_full_field"] = beside_full_field(ref, fast.selection["left"], frames, step)
    out["load_average"] = os.getloadavg()
    return out


def beside_full_field(ref, nodes, frames, step: int, seconds: float = 5.0) -> list[dict]:
    """One camera's gauge nodes tracked at 50 Hz on one thread while a full-field tracker of
    that camera tracks frames back to back on another, in one process (a tracker node's gauge
    thread and worker; the full field at its highest rate, the worst case): wall ms per gauge
    image and the full field's rate, per setting (the kernels of the gauge thread on the pool
    or serial; the interpreter's switch interval)."""
    import threading

    from stereo_dic.core.gauges.fast import CameraGaugeTracker
    from stereo_dic.core.tracking import parallel
    from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings
    images = [left for left, _ in frames]
    full = Tracker(TrackerSettings(step=step))
    full.set_reference(ref.left_image)
    full.track(images[0])
    before = sys.getswitchinterval()
    out = []
    for label, serial, interval, nice in (
            ("serial, alone", True, before, None),
            ("pool, switch interval 5 ms", False, 0.005, 0),
            ("serial, switch interval 5 ms", True, 0.005, 0),
            ("serial, switch interval 0.5 ms", True, 0.0005, 0),
            ("serial, full field at nice 10", True, before, 10)):
        sys.setswitchinterval(interval)
        with_full = nice is not None
        parallel.set_pool_priority(nice or 0)
        camera = CameraGaugeTracker(serial=serial)
        camera.set_reference(ref.left_image, nodes)
        camera.track(images[0])
        stop, full_frames = threading.Event(), [0]

        def full_field(stop=stop, count=full_frames, nice=nice or 0) -> None:
            parallel.set_thread_priority(nice)
            while not stop.is_set():
                full.track(images[count[0] % len(images)])
                count[0] += 1
        worker = threading.Thread(target=full_field, daemon=True)
        if with_full:
            worker.start()
        wall, t_start = [], time.perf_counter()
        for k in range(int(seconds * 50)):
            t0 = time.perf_counter()
            camera.track(images[k % len(images)])
            wall.append(time.perf_counter() - t0)
            time.sleep(max(0.0, t_start + (k + 1) / 50 - time.perf_counter()))
        stop.set()
        if with_full:
            worker.join()
        span = time.perf_counter() - t_start
        out.append({"setting": label, "gauge_ms": _percentiles_ms(wall),
                    "full_field_hz": full_frames[0] / span, "load_average": os.getloadavg()})
    sys.setswitchinterval(before)
    parallel.set_pool_priority(0)
    return out


def beside_table(results: list[dict]) -> str:
    rows = ["| image | setting | one camera's gauge nodes, ms median / p95 / max | full field "
            "frames/s (back to back) | load |", "|---|---|---|---|---|"]
    for r in results:
        for b in r.get("beside_full_field", []):
            rows.append(f"| {r['image']} | {b['setting']} | {_ms3(b['gauge_ms'])} | "
                        f"{b['full_field_hz']:.1f} | "
                        f"{b['load_average'][0]:.1f} |")
    return "\n".join(rows)


def core_table(results: list[dict]) -> str:
    rows = ["| image | gauges | grid nodes tracked | trackers per camera | kernels | wall ms per "
            "pair median / p95 / max | CPU ms per pair | one camera's nodes ms | triangulate + "
            "evaluate ms | valid |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for label in ("serial", "pool"):
            c = r[label]
            rows.append(f"| {r['image']} | {r['gauges']} | {c['nodes']} | "
                        f"{c['trackers_per_camera']} | {label} ({c['threads']} "
                        f"thread{'s' if c['threads'] > 1 else ''}) | {_ms3(c['wall_ms'])} | "
                        f"{c['cpu_ms_median']:.1f} | {c['camera_ms_median']:.1f} | "
                        f"{c['evaluate_ms_median']:.1f} | {c['valid_fraction']:.2f} |")
    return "\n".join(rows)


def table(results: list[dict]) -> str:
    rows = ["| image | input | points/camera (full) | camera Hz: played / received | fast path "
            "Hz | full field Hz | "
            "latency median / p95 / max (ms) | image -> both tracks median / p95 (ms) | valid | "
            "load before / after |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        if "error" in r:
            rows.append(f"| {r['image']} | {r.get('input', '')} | error: {r['error']} "
                        "| | | | | | | |")
            continue
        rows.append(f"| {r['image']} | {r['input']} | {r['points_per_camera']} | "
                    f"{r['camera_rate_hz']:g} / {r['camera_received_hz']:.1f} | "
                    f"{r['fast_rate_hz']:.1f} | "
                    f"{r['full_field_rate_hz']:.1f} | {_ms3(r['latency_ms'])} | "
                    f"{_ms3(r['image_to_tracks_ms'], ('median', 'p95'))} | "
                    f"{r['fast_valid_fraction']:.2f} | {r['load_average_before'][0]:.1f} / "
                    f"{r['load_average_after'][0]:.1f} |")
    return "\n".join(rows)


def cpu_table(results: list[dict]) -> str:
    """CPU cores each process used over the measured window (what limits the rate)."""
    names = sorted({k for r in results if "cpu_cores" in r for k in r["cpu_cores"]})
    rows = ["| image | input | " + " | ".join(names) + " | sum |",
            "|---|---|" + "---|" * (len(names) + 1)]
    for r in results:
        if "cpu_cores" not in r:
            continue
        c = r["cpu_cores"]
        rows.append(f"| {r['image']} | {r['input']} | "
                    + " | ".join(f"{c.get(n, float('nan')):.2f}" for n in names)
                    + f" | {sum(v for v in c.values() if v == v):.2f} |")
    return "\n".join(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="1224 x 1024 only")
    parser.add_argument("--seconds", type=float, default=25.0)
    parser.add_argument("--warmup", type=float, default=4.0)
    parser.add_argument("--rate-hz", type=float, nargs="+", default=[50.0],
                        help="camera rate(s) of the live runs")
    parser.add_argument("--pairs", type=int, default=40, help="core: pairs tracked per case")
    parser.add_argument("--core-only", action="store_true", help="the in-process core only")
    parser.add_argument("--out", type=Path, default=RESULTS, help="the JSON written")
    parser.add_argument("--full-points", type=int, default=0, metavar="N",
                        help="live: the full field's points per camera (default: the case's)")
    parser.add_argument("--input", choices=("trackers", "images", "both"), default="trackers",
                        help="the fast node's input (gauges_fast_node input; both: each)")
    args = parser.parse_args()
    cases = CASES[:1] if args.quick else CASES
    results, core = [], []
    for size, points in cases:
        core.append(core_case(size, points, args.pairs))
        print(core_table(core[-1:]), beside_table(core[-1:]), sep="\n", flush=True)
    if not args.core_only:
        with tempfile.TemporaryDirectory(prefix="gauges_bench_") as tmp:
            sources = ("trackers", "images") if args.input == "both" else (args.input,)
            for size, points in cases:
                for rate in args.rate_hz:
                    for source in sources:
                        results.append(run_case(size, args.full_points or points, rate,
                                                args.seconds, args.warmup, Path(tmp), source))
                        print(table(results[-1:]), flush=True)
    print(core_table(core))
    print(beside_table(core))
    if results:
        print(table(results))
        print(cpu_table(results))
    args.out.write_text(json.dumps({"core": core, "cases": results, "command": " ".join(sys.argv),
                                   "cpus": os.cpu_count()}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
