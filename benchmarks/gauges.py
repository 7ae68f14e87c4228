"""The gauges' fast path live: rate and latency of dic/gauges/fast beside the full field.

Each case writes a synthetic stereo bag of a moving, stretching plate (``synthetic.plate_stream``,
forth and back so ``play --loop`` streams it without a jump), starts ``stereo-dic run
--processes --fast-gauges`` with 8 gauges (6 extensometers, 2 probes) and the full-field grid
of the live benchmark's case (about 2,000 / 10,000 points per camera), and plays the bag at
``--rate-hz`` (50) without waiting for subscribers, as a camera does. An independent
subscriber (this process) records when each left image arrives and when its dic/gauges/fast
and dic/points arrive: latency = gauge value received - image received. Figures over the
pairs more than ``--warmup`` s after the reference pair.

Then, in this process alone, the core of the fast path (``core.gauges.fast.FastGauges``, the
same 8 gauges, the kernels serial as in the node's process and on the kernel pool): wall and
CPU time per stereo pair over ``--pairs`` pairs of the plate, the reference set up from the
closed-form right partners of the grid (what the stereo match gives). CPU time per pair is
what the fast path costs whatever else runs; the live figures depend on the machine's load.

    .venv/bin/python benchmarks/gauges.py [--quick] [--seconds S] [--core-only]

``--quick``: 1224 x 1024 only. Prints tables, writes benchmarks/results/gauges.json.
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


def gauge_params(width: int, height: int, step: int) -> str:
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
            f"/stereo/gauges_node:\n  ros__parameters:\n    gauges:\n{body}")


def run_case(size: tuple[int, int], points: int, rate_hz: float, seconds: float,
             warmup_s: float, work: Path) -> dict:
    from live import grid_step, node_processes
    from live_harness import LiveRun
    from sensor_msgs.msg import JointState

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
    params.write_text(gauge_params(width, height, step))
    fast_at: dict[int, float] = {}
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
        run.start_graph()
        run.play()
        watcher.spin(90.0, until=lambda: watcher.got.reference_ns is not None)
        end = time.monotonic() + warmup_s + seconds
        while time.monotonic() < end:
            watcher.spin(0.2)
        t_end = time.monotonic()
        procs = node_processes(run.graph.pid)
        run.player.send_signal(2)
        watcher.spin(2.0)
        got = watcher.got
        log = run.log()
    ref = got.reference_ns
    if ref is None:
        return {"image": f"{width}x{height}", "error": "no reference pair", "log": log[-3000:]}
    stamps = sorted(s for s, t in got.image_at.items() if t <= t_end)
    steady = [s for s in stamps if s > ref + warmup_s * 1e9]
    done = [s for s in steady if s in fast_at]
    latency = [fast_at[s] - got.image_at[s] for s in done]
    span_s = (steady[-1] - steady[0]) / 1e9 * BAG_RATE_HZ / rate_hz if len(steady) > 1 else 0.0
    full = [s for s in steady if s in got.points]
    fast_diag = next((v for k, v in got.diagnostics.items() if k.endswith("/gauges_fast_node")),
                     {})
    return {
        "image": f"{width}x{height}", "points_per_camera": n_points, "gauges": 8,
        "camera_rate_hz": rate_hz, "seconds": seconds, "steady_pairs": len(steady),
        "fast_pairs": len(done),
        "fast_rate_hz": len(done) / span_s if span_s else float("nan"),
        "full_field_rate_hz": len(full) / span_s if span_s else float("nan"),
        "latency_ms": {k: float(1e3 * np.percentile(latency, q)) for k, q in
                       (("median", 50), ("p95", 95), ("max", 100))} if latency else {},
        "fast_valid_fraction": float(np.mean(fast_valid)) if fast_valid else float("nan"),
        "fast_node": {k: v for k, v in fast_diag.items() if k.startswith(("dropped", "frames",
                                                                          "processing"))},
        "nodes": sorted(procs), "load_average_before": load_before,
        **({"log": log[-6000:]} if len(done) < 10 else {}),
    }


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
        numba.config.NUMBA_NUM_THREADS = n_threads
        fast = FastGauges()
        problems = fast.set_reference(ref, gauges)
        fast.track(*frames[0])  # the first pair seeds (a cold start), not counted
        wall, cpu, valid = [], [], []
        for left, right in frames[1:]:
            t0, c0 = time.perf_counter(), time.process_time()
            values = fast.track(left, right)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            valid.append(np.mean([v.valid for v in values]))
        out[label] = {"threads": n_threads, "nodes": int(len(fast.nodes)),
                      "trackers_per_camera": fast.cameras["left"].tracker_count,
                      "problems": problems,
                      "wall_ms": {k: float(1e3 * np.percentile(wall, q)) for k, q in
                                  (("median", 50), ("p95", 95), ("max", 100))},
                      "cpu_ms_median": float(1e3 * np.median(cpu)),
                      "valid_fraction": float(np.mean(valid))}
    numba.config.NUMBA_NUM_THREADS = threads
    out["load_average"] = os.getloadavg()
    return out


def core_table(results: list[dict]) -> str:
    rows = ["| image | gauges | grid nodes tracked | kernels | wall ms per pair median / p95 "
            "/ max | CPU ms per pair | valid |", "|---|---|---|---|---|---|---|"]
    for r in results:
        for label in ("serial", "pool"):
            c = r[label]
            w = c["wall_ms"]
            rows.append(f"| {r['image']} | {r['gauges']} | {c['nodes']} | {label} "
                        f"({c['threads']} thread{'s' if c['threads'] > 1 else ''}) | "
                        f"{w['median']:.1f} / {w['p95']:.1f} / {w['max']:.1f} | "
                        f"{c['cpu_ms_median']:.1f} | {c['valid_fraction']:.2f} |")
    return "\n".join(rows)


def table(results: list[dict]) -> str:
    rows = ["| image | points/camera (full) | camera Hz | fast path Hz | full field Hz | "
            "latency median / p95 / max (ms) | valid |", "|---|---|---|---|---|---|---|"]
    for r in results:
        if "error" in r:
            rows.append(f"| {r['image']} | error: {r['error']} | | | | | |")
            continue
        lat = r["latency_ms"]
        rows.append(f"| {r['image']} | {r['points_per_camera']} | {r['camera_rate_hz']:g} | "
                    f"{r['fast_rate_hz']:.1f} | {r['full_field_rate_hz']:.1f} | "
                    f"{lat.get('median', float('nan')):.1f} / {lat.get('p95', float('nan')):.1f}"
                    f" / {lat.get('max', float('nan')):.1f} | {r['fast_valid_fraction']:.2f} |")
    return "\n".join(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="1224 x 1024 only")
    parser.add_argument("--seconds", type=float, default=25.0)
    parser.add_argument("--warmup", type=float, default=4.0)
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument("--pairs", type=int, default=40, help="core: pairs tracked per case")
    parser.add_argument("--core-only", action="store_true", help="the in-process core only")
    args = parser.parse_args()
    cases = CASES[:1] if args.quick else CASES
    results, core = [], []
    for size, points in cases:
        core.append(core_case(size, points, args.pairs))
        print(core_table(core[-1:]), flush=True)
    if not args.core_only:
        with tempfile.TemporaryDirectory(prefix="gauges_bench_") as tmp:
            for size, points in cases:
                results.append(run_case(size, points, args.rate_hz, args.seconds,
                                        args.warmup, Path(tmp)))
                print(table(results[-1:]), flush=True)
    print(core_table(core))
    if results:
        print(table(results))
    RESULTS.write_text(json.dumps({"core": core, "cases": results, "command": " ".join(sys.argv),
                                   "cpus": os.cpu_count()}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
