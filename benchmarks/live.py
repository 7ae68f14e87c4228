"""The live graph as a user sees it: pairs/s delivered, end-to-end latency, drops, CPU, memory.

Each case writes a synthetic stereo bag of a moving plate (``synthetic.plate_stream``: one
period of a motion forth and back, so that ``play --loop`` streams it seamlessly for as long
as wanted), starts ``stereo-dic run --processes`` (default parameters but the grid step that
gives the case's points per camera, default QoS), then ``stereo-dic play BAG --loop`` at the
case's rate without waiting for subscribers, as on a rig, for ``--seconds``. An independent
subscriber (this process) records when each left image and each dic/points cloud arrive: the
latency of a pair is the difference. Figures are taken over the steady state, the pairs whose
stamps are more than ``--warmup`` seconds after the reference pair (the set-up of the
reference - grid, stereo match, catch-up - is reported separately). CPU and peak RSS are read
from /proc for every node process.

    .venv/bin/python benchmarks/live.py [--quick] [--seconds S] [--recorded]

``--quick``: only 1224 x 1024 with about 2,000 points per camera. ``--recorded``: the 5 Hz
cases (``--quick``: 1224 x 1024 only) twice, as they are and recorded (``stereo-dic run --out
TEST_DIR``): the recorded column adds the images recorded of those the recorder received,
and the MB/s it wrote (``summary.json`` ``recording``), so the cost of recording is the
difference of the two rows.
Prints a table and writes benchmarks/results/live.json (``--recorded``: its ``recorded``
entry, the other cases kept).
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
sys.path.insert(0, str(REPO))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(5, 95)))
os.environ.setdefault("NUMBA_CACHE_DIR", str(REPO / ".numba_cache"))

RESULTS = REPO / "benchmarks" / "results" / "live.json"
CASES = [((1224, 1024), 2000, 5.0), ((1224, 1024), 2000, 10.0),
         ((2448, 2048), 10000, 5.0), ((2448, 2048), 10000, 10.0)]
BAG_RATE_HZ = 10.0


def grid_step(width: int, height: int, points: int, subset: int = 21) -> tuple[int, int]:
    """The grid step whose point count is closest to ``points``, and that count."""
    from stereo_dic.core.tracking.grid import make_grid
    steps = range(4, 200)
    counts = [make_grid((height, width), subset_size=subset, step=s).points.shape[0]
              for s in steps]
    i = int(np.argmin([abs(c - points) for c in counts]))
    return steps[i], counts[i]


def node_processes(root_pid: int) -> dict[str, int]:
    """{node name: pid} of the node processes under ``stereo-dic run``."""
    out = {}
    children = Path(f"/proc/{root_pid}/task/{root_pid}/children")
    for pid in children.read_text().split() if children.exists() else []:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        for arg in cmd:
            if arg.startswith(b"__node:="):
                out[arg.decode().split(":=", 1)[1]] = int(pid)
    return out


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run_case(size: tuple[int, int], points: int, rate_hz: float, seconds: float,
             warmup_s: float, work: Path, *, record: bool = False) -> dict:
    from live_harness import LiveRun

    from stereo_dic.synthetic.plate_stream import ping_pong, rigid_motions, write_plate_bag
    width, height = size
    step, n_points = grid_step(width, height, points)
    distinct = 30 if width * height < 2e6 else 15
    bag = work / f"plate_{width}x{height}"
    if not bag.exists():
        write_plate_bag(bag, rigid_motions(distinct), width=width, height=height,
                        rate_hz=BAG_RATE_HZ, field_width=0.13,
                        order=ping_pong(distinct, 2 * (distinct - 1)))
    params = work / f"step{step}.yaml"
    params.write_text(f"/**:\n  ros__parameters:\n    tracker.step: {step}\n")
    rate = rate_hz / BAG_RATE_HZ
    load_before = os.getloadavg()
    live = LiveRun(bag, work / "live.log", dict(os.environ), rate=rate, params=params,
                   play_args=("--loop",))
    test_dir = work / f"test_{width}x{height}_{time.monotonic_ns()}"
    if record:
        live.run_cmd += ["--out", str(test_dir)]
    t_start = time.monotonic()
    with live as run:
        run.play()
        cpu0: dict[str, float] = {}
        t_steady = None
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            run.watcher.spin(0.2)
            got = run.watcher.got
            if t_steady is None and got.reference_ns is not None and got.points and \
                    max(got.points) > got.reference_ns + warmup_s * 1e9:
                t_steady = time.monotonic()
                cpu0 = {n: cpu_seconds(p) for n, p in node_processes(run.graph.pid).items()}
        t_end = time.monotonic()
        procs = node_processes(run.graph.pid)
        cpu = {n: cpu_seconds(p) for n, p in procs.items()}
        rss = {n: peak_rss_mb(p) for n, p in procs.items()}
        run.player.send_signal(2)  # the stream ends; what is in flight may still arrive
        run.watcher.spin(3.0)
        got = run.watcher.got
        log = run.log()
    ref = got.reference_ns
    if ref is None:
        return {"error": "no reference pair", "log": log[-2000:]}
    # the pairs the cameras sent (as the independent subscriber saw them), up to the end
    stamps = sorted(s for s, t in got.image_at.items() if t <= t_end)
    steady = [s for s in stamps if s > ref + warmup_s * 1e9]
    done = [s for s in steady if s in got.points]
    latency = [got.points_at[s] - got.image_at[s] for s in done if s in got.image_at]
    startup = [s for s in stamps if ref <= s <= ref + warmup_s * 1e9]
    stereo = next((v for k, v in got.diagnostics.items() if k.endswith("/stereo_node")), {})
    span = (done[-1] - done[0]) / 1e9 * (BAG_RATE_HZ / rate_hz) if len(done) > 1 else 0
    seconds = (t_end - t_steady) if t_steady else float("nan")
    return {
        "image": f"{width}x{height}", "points_per_camera": n_points, "step": step,
        "rate_hz": rate_hz, "seconds": seconds,
        "reference_after_s": (ref - min(got.image_at)) / 1e9 / rate if got.image_at else None,
        "steady_pairs": len(steady), "steady_delivered": len(done),
        "delivered_pairs_per_s": (len(done) - 1) / span if span > 0 else float("nan"),
        "latency_ms": {k: float(1e3 * np.percentile(latency, q)) for k, q in
                       (("median", 50), ("p95", 95), ("max", 100))} if latency else {},
        "startup_delivered": sum(s in got.points for s in startup), "startup_pairs": len(startup),
        "dropped": {k[len("dropped_"):]: int(v) for k, v in stereo.items()
                    if k.startswith("dropped_") and k != "dropped_frames"},
        "cpu_percent": {n: 100 * (cpu[n] - cpu0.get(n, cpu[n])) / seconds for n in cpu},
        # from the graph's start to the end of the stream, set-up included (``--recorded``:
        # the recorder's share whether or not the graph reached its steady state)
        "cpu_percent_whole_run": {n: 100 * cpu[n] / (t_end - t_start) for n in cpu},
        "peak_rss_mb": rss, "load_average_before": load_before,
        **({"recorded": recorded(test_dir)} if record else {}),
    }


def recorded(test_dir: Path) -> dict:
    """What the recorder says it wrote (summary.json ``recording``), and the folder's size."""
    summary = json.loads((test_dir / "summary.json").read_text())
    rec = summary["recording"]
    images = [t for t in rec["received"] if t.endswith("image_raw")]
    size = sum(f.stat().st_size for f in test_dir.rglob("*") if f.is_file())
    return {"status": summary["status"],
            "images_received": sum(rec["received"][t] for t in images),
            "images_recorded": sum(rec["recorded"].get(t, 0) for t in images),
            "messages_not_recorded": sum(rec["not_recorded"].values()),
            "not_recorded_causes": rec["not_recorded_causes"],
            "mb_written": rec["bytes_written"] / 1e6,
            "mb_per_s": rec["bytes_written"] / 1e6 / summary["seconds"],
            "folder_mb": size / 1e6, "error": rec["error"]}


def table(results: list[dict]) -> str:
    head = ("| image | points/camera | camera Hz | delivered pairs/s | steady delivered | "
            "latency median / p95 / max (ms) | dropped | peak RSS max (MB) |")
    lines = [head, "|" + "---|" * 8]
    for r in results:
        if "error" in r:
            lines.append(f"| {r.get('image', '?')} | error: {r['error']} |")
            continue
        lat = r["latency_ms"]
        lat_text = (f"{lat['median']:.0f} / {lat['p95']:.0f} / {lat['max']:.0f}" if lat
                    else "-")
        drops = ", ".join(f"{k} {v}" for k, v in sorted(r["dropped"].items())) or "none"
        lines.append(f"| {r['image']} | {r['points_per_camera']} | {r['rate_hz']:g} | "
                     f"{r['delivered_pairs_per_s']:.1f} | {r['steady_delivered']}/"
                     f"{r['steady_pairs']} | {lat_text} | {drops} | "
                     f"{max(r['peak_rss_mb'].values()):.0f} |")
    return "\n".join(lines)


def recorded_table(results: list[dict]) -> str:
    lines = ["| image | camera Hz | recorded | delivered pairs/s | steady delivered | "
             "latency median / p95 (ms) | images recorded / received | MB/s written | "
             "CPU % of the graph's nodes / of the recorder |",
             "|" + "---|" * 9]
    for r in results:
        if "error" in r:
            lines.append(f"| {r.get('image', '?')} | error: {r['error']} |")
            continue
        lat, rec, cpu = r["latency_ms"], r.get("recorded"), r["cpu_percent_whole_run"]
        lat_text = f"{lat['median']:.0f} / {lat['p95']:.0f}" if lat else "-"
        lines.append(
            f"| {r['image']} | {r['rate_hz']:g} | {'yes' if rec else 'no'} | "
            f"{r['delivered_pairs_per_s']:.1f} | {r['steady_delivered']}/{r['steady_pairs']} | "
            f"{lat_text} | "
            + (f"{rec['images_recorded']}/{rec['images_received']} | {rec['mb_per_s']:.1f} | "
               if rec else "- | - | ")
            + f"{sum(v for k, v in cpu.items() if k != 'recorder_node'):.0f} / "
            f"{cpu.get('recorder_node', 0.0):.0f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only 1224 x 1024, 2,000 points")
    ap.add_argument("--seconds", type=float, default=45.0, help="wall-clock seconds of stream")
    ap.add_argument("--warmup", type=float, default=12.0,
                    help="seconds of stream after the reference pair left out of the figures "
                    "(its set-up and the catching up)")
    ap.add_argument("--recorded", action="store_true",
                    help="the 5 Hz cases unrecorded and recorded (stereo-dic run --out)")
    a = ap.parse_args()
    if a.recorded:
        return main_recorded(a)
    cases = CASES[:2] if a.quick else CASES
    results = []
    with tempfile.TemporaryDirectory(prefix="stereo_dic_live_") as tmp:
        for size, points, rate in cases:
            r = run_case(size, points, rate, a.seconds, a.warmup, Path(tmp))
            results.append(r)
            print(table([r]).splitlines()[-1], flush=True)
    print(table(results))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"command": "benchmarks/live.py" + (" --quick" if a.quick
                                                                       else ""),
                                   "cases": results}, indent=1))
    print(f"wrote {RESULTS}")
    return 0


def main_recorded(a) -> int:
    results = []
    with tempfile.TemporaryDirectory(prefix="stereo_dic_live_") as tmp:
        cases = [c for c in CASES if c[2] == 5.0]
        for size, points, rate in cases[:1] if a.quick else cases:
            for record in (False, True):
                r = run_case(size, points, rate, a.seconds, a.warmup, Path(tmp), record=record)
                results.append(r)
                print(recorded_table([r]).splitlines()[-1], flush=True)
    print(recorded_table(results))
    doc = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    doc["recorded"] = {"command": "benchmarks/live.py --recorded"
                       + (" --quick" if a.quick else ""), "cases": results}
    RESULTS.write_text(json.dumps(doc, indent=1))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
