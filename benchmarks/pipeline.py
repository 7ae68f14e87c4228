"""Throughput of ``stereo-dic process`` as a user sees it, and where its time goes.

Steady state (wall clock): the real command, run as a child process, over a short and a long
synthetic bag of the same scene (the long bag's first pairs ARE the short bag); the difference
of the two wall times divided by the difference in pairs cancels start-up, imports, numba
cache loading and the reference pair (stereo match), so what is left is the cost of one more
pair. Cases: 1224x1024 with ~2,000 points per camera (grid step 25) and 2448x2048 with
~10,000. Runs alternate short, long, short, long ... (``--repeats`` pairs). The figure is
the extra pairs over the difference of the median long and the median short wall time (one
slow run of either kind does not move it); the median of the per-repeat rates, whose spread
shows how noisy the machine was, and the load average are printed beside it.

Per stage (DERIVED, one profiled in-process run of the long bag): wall and CPU time per pair
of every node's input callbacks (left tracker, right tracker, stereo node, strain node) and
of everything else (bag reading, message decoding, results writing), plus the functions with
the largest cumulative time. The profiler slows Python-heavy code, so these add up to more
than the wall-clock figure; they show where the time goes, not how fast it is.

The live graph (``stereo-dic run``) has its own benchmark, benchmarks/live.py.

    .venv/bin/python benchmarks/pipeline.py [--quick] [--case WxH] [--repeats 5] [--no-profile]

``--quick``: only 1224x1024. Bags are rendered once into ``--bag-dir`` (default
benchmarks/.bags, git-ignored) and reused. Prints a table and writes
benchmarks/results/pipeline.json (cases not run are kept from the previous file).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))  # the plate scene of the node tests
sys.path.insert(0, str(REPO))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(5, 95)))
os.environ.setdefault("NUMBA_CACHE_DIR", str(REPO / ".numba_cache"))

RESULTS = REPO / "benchmarks" / "results" / "pipeline.json"


def grid_step(width: int, height: int, points: int, subset: int = 21) -> tuple[int, int]:
    """The grid step whose point count is closest to ``points``, and that count."""
    from stereo_dic.core.tracking.grid import make_grid
    best = None
    for step in range(4, 200):
        n = make_grid((height, width), subset_size=subset, step=step).points.shape[0]
        if best is None or abs(n - points) < abs(best[1] - points):
            best = (step, n)
    return best


def params_file(path: Path, step: int) -> Path:
    """Default parameters but the grid step (a ROS params-file)."""
    import yaml
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"tracker.step": step}}}))
    return path


# ------------------------------------------------------------------ bags

@dataclass(frozen=True)
class Case:
    width: int
    height: int
    points: int  # wanted points per camera (the grid step is chosen to match)
    short: int   # pairs in the short bag (the reference pair included)
    long: int    # pairs in the long bag

    @property
    def size(self) -> str:
        return f"{self.width}x{self.height}"


# The long bags are long enough that the run-to-run jitter of start-up and of the reference
# pair's match (about +-1 s here) moves the steady-state figure by less than 10 %.
CASES = [Case(1224, 1024, 2000, short=11, long=101), Case(2448, 2048, 10000, short=6, long=46)]
SCENE = "plate-v3"  # part of the cached bags' names: change it when make_bag changes
TURN = 40  # pairs out before the plate moves back


def make_bag(path: Path, width: int, height: int, frames: int) -> None:
    """The plate of the node tests moving ~0.5 px and stretching 0.01 % per pair, out for
    ``TURN`` pairs and back (a long bag stays in the field of view)."""
    from nodes_scene import PlateMotion, make_stereo_bag
    steps = [TURN - abs(k % (2 * TURN) - TURN) for k in range(frames)]
    motions = [PlateMotion((5e-5 * k, 2.5e-5 * k, 1e-4 * k), 1e-4 * k) for k in steps]
    make_stereo_bag(path, motions, width=width, height=height, samples=1, field_width=0.13)


def prefix_bag(src: Path, dst: Path, pairs: int) -> None:
    """The first ``pairs`` stereo pairs of ``src`` (every topic up to that stamp) as a bag."""
    from stereo_dic.ros.bag import BagWriter, read_raw
    stamps: list[int] = []
    with BagWriter(dst, storage="sqlite3") as writer:
        for topic, msgtype, stamp, raw in read_raw(src):
            if stamp not in stamps:
                if len(stamps) == pairs:
                    break
                stamps.append(stamp)
            writer.write_raw(topic, msgtype, raw, stamp)


def ensure_bags(bag_dir: Path, case: Case) -> tuple[Path, Path]:
    """(short, long) bag of the case, rendered once and kept in ``bag_dir``."""
    long_bag = bag_dir / f"{SCENE}-{case.size}-{case.long}"
    short_bag = bag_dir / f"{SCENE}-{case.size}-{case.long}-first{case.short}"
    if not (long_bag / "metadata.yaml").exists():
        bag_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        shutil.rmtree(long_bag, ignore_errors=True)
        make_bag(long_bag, case.width, case.height, case.long)
        print(f"rendered {long_bag.name} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if not (short_bag / "metadata.yaml").exists():
        shutil.rmtree(short_bag, ignore_errors=True)
        prefix_bag(long_bag, short_bag, case.short)
    return short_bag, long_bag


# ------------------------------------------------------------------ steady state (wall clock)

def process_command(bag: Path, params: Path, out: Path) -> list[str]:
    """``stereo-dic process`` as a user types it (the venv's console script)."""
    script = Path(sys.executable).with_name("stereo-dic")
    head = [str(script)] if script.exists() else [sys.executable, "-m", "stereo_dic.cli.main"]
    return [*head, "process", str(bag), "--params", str(params), "--out", str(out), "--quiet"]


def timed_run(cmd: list[str], out: Path) -> dict:
    """Wall and CPU seconds (this child alone, all its threads) and its peak RSS."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode(errors="replace")
    proc.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{err[-2000:]}")
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
            "peak_rss_mb": usage.ru_maxrss / 1024}


def steady_state(case: Case, short_bag: Path, long_bag: Path, params: Path, tmp: Path,
                 repeats: int) -> dict:
    """Short and long bag in turn; per repeat (long - short) pairs / (long - short) seconds."""
    # One run first, not counted: numba compiles into its cache after a code change.
    timed_run(process_command(short_bag, params, tmp / "out_short"), tmp / "out_short")
    runs = []
    for _ in range(repeats):
        load = os.getloadavg()[0]
        short = timed_run(process_command(short_bag, params, tmp / "out_short"), tmp / "out_short")
        long_ = timed_run(process_command(long_bag, params, tmp / "out_long"), tmp / "out_long")
        extra = case.long - case.short
        runs.append({"short": short, "long": long_, "load_before": load,
                     "load_after": os.getloadavg()[0],
                     "pairs_per_s": extra / (long_["wall_s"] - short["wall_s"]),
                     "cpu_ms_per_pair": 1e3 * (long_["cpu_s"] - short["cpu_s"]) / extra})
    rates = sorted(r["pairs_per_s"] for r in runs)
    long_s = statistics.median(r["long"]["wall_s"] for r in runs)
    short_s = statistics.median(r["short"]["wall_s"] for r in runs)
    return {"short_pairs": case.short, "long_pairs": case.long, "runs": runs,
            "median_short_s": short_s, "median_long_s": long_s,
            "pairs_per_s": (case.long - case.short) / (long_s - short_s),
            "pairs_per_s_median": statistics.median(rates), "pairs_per_s_min": rates[0],
            "pairs_per_s_max": rates[-1],
            "cpu_ms_per_pair_median": statistics.median(r["cpu_ms_per_pair"] for r in runs),
            "peak_rss_mb": max(r["long"]["peak_rss_mb"] for r in runs)}


# ------------------------------------------------------------------ per stage (derived)

# the worker jobs of the reference pair (set-up, left out of the per-pair figures)
REFERENCE_JOBS = ("reference", "matching the reference pair")


def profile_case(bag: Path, params: Path, out: Path) -> dict:
    """One in-process run under cProfile with every node callback, every node's worker job
    (the tracking, matching and triangulation run there, on the node's thread) and the results
    writer timed, wall and CPU of the thread that ran it; the reference pair is left out.
    cProfile sees the main thread only: its function list leaves out the worker threads."""
    import cProfile
    import pstats

    from stereo_dic.nodes import offline
    from stereo_dic.nodes.worker import Worker
    from stereo_dic.ros.image import stamp_to_ns
    wall: dict[str, dict[int, float]] = {}
    cpu: dict[str, dict[int, float]] = {}
    jobs: dict[str, list[float]] = {}  # "<node>: <job>" -> [wall, cpu, count]

    def timed(stage: str, fn):
        def call(*args):
            msg = args[-1]
            header = getattr(msg, "header", msg)  # a std_msgs/Header (track request) itself
            stamp = stamp_to_ns(header.stamp) if hasattr(header, "stamp") else -1
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                return fn(*args)
            finally:
                w = wall.setdefault(stage, {})
                c = cpu.setdefault(stage, {})
                w[stamp] = w.get(stamp, 0.0) + time.perf_counter() - t0
                c[stamp] = c.get(stamp, 0.0) + time.thread_time() - c0
        return call

    original_submit = Worker.submit

    def submit(self, what, work, *args, **kwargs):
        key = f"{self._node.get_name()}: {what}"

        def timed_work():
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                return work()
            finally:
                total = jobs.setdefault(key, [0.0, 0.0, 0])
                total[0] += time.perf_counter() - t0
                total[1] += time.thread_time() - c0
                total[2] += 1
        return original_submit(self, what, timed_work, *args, **kwargs)

    Worker.submit = submit

    original_attach = offline.LocalBus.attach

    def attach(self, node):
        original_attach(self, node)
        mine = {inp.callback for inp in node.inputs}
        for callbacks in self.subscribers.values():
            for i, cb in enumerate(callbacks):
                if cb in mine:
                    callbacks[i] = timed(node.get_name(), cb)

    offline.LocalBus.attach = attach
    original_call = offline.ResultsRecorder.__call__
    offline.ResultsRecorder.__call__ = timed("results writer", original_call)
    profiler = cProfile.Profile()
    t0, c0 = time.perf_counter(), time.process_time()
    profiler.enable()
    result = offline.process_bag(bag, out, params_file=str(params), progress=None)
    profiler.disable()
    total_wall, total_cpu = time.perf_counter() - t0, time.process_time() - c0
    stamps = sorted({s for per in wall.values() for s in per if s >= 0})
    steady = stamps[1:]  # the reference pair (stereo match, first compilation) left out
    n = max(len(steady), 1)
    stages = {name: {"wall_ms": 1e3 * sum(per.get(s, 0.0) for s in steady) / n,
                     "cpu_ms": 1e3 * sum(cpu[name].get(s, 0.0) for s in steady) / n}
              for name, per in wall.items()}
    ref = {name: {"wall_s": per.get(stamps[0], 0.0), "cpu_s": cpu[name].get(stamps[0], 0.0)}
           for name, per in wall.items()} if stamps else {}
    pairs = max(len(result.frames) - 1, 1)
    worker_jobs = {key: {"wall_ms": 1e3 * w / pairs, "cpu_ms": 1e3 * c / pairs, "jobs": k}
                   for key, (w, c, k) in sorted(jobs.items())
                   if not key.endswith(REFERENCE_JOBS)}
    stats = pstats.Stats(profiler)
    top = sorted(((fn, v) for fn, v in stats.stats.items()), key=lambda x: -x[1][3])[:30]
    return {"pairs": len(result.frames), "total_wall_s": total_wall, "total_cpu_s": total_cpu,
            "stages_per_pair": stages, "worker_jobs_per_pair": worker_jobs,
            "reference_pair": ref,
            "top_cumulative_s": [{"function": f"{Path(f[0]).name}:{f[1]}({f[2]})",
                                  "calls": v[1], "tottime_s": round(v[2], 4),
                                  "cumtime_s": round(v[3], 4)} for f, v in top],
            "load_average": os.getloadavg()}

# ------------------------------------------------------------------ driver

def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only 1224x1024 / 2,000 points")
    ap.add_argument("--case", action="append", choices=[c.size for c in CASES],
                    help="run only this case (repeatable)")
    ap.add_argument("--repeats", type=int, default=5, help="short/long pairs of runs")
    ap.add_argument("--no-profile", action="store_true", help="skip the profiled run")
    ap.add_argument("--bag-dir", type=Path, default=REPO / "benchmarks" / ".bags")
    ap.add_argument("--profile-child", nargs=3, metavar=("BAG", "PARAMS", "OUT"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.profile_child:
        bag, params, out = (Path(a) for a in args.profile_child)
        print(json.dumps(profile_case(bag, params, out)))
        return 0
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        tmp = Path(tmp)
        wanted = args.case or [c.size for c in (CASES[:1] if args.quick else CASES)]
        for case in [c for c in CASES if c.size in wanted]:
            short_bag, long_bag = ensure_bags(args.bag_dir, case)
            step, count = grid_step(case.width, case.height, case.points)
            params = params_file(tmp / f"p_{case.size}.yaml", step)
            row = {"size": case.size, "points_per_camera": count, "step": step,
                   "command": " ".join(process_command(Path("BAG"), Path("PARAMS"),
                                                       Path("OUT"))[-7:]),
                   "steady": steady_state(case, short_bag, long_bag, params, tmp, args.repeats)}
            if not args.no_profile:
                child = subprocess.run([sys.executable, __file__, "--profile-child",
                                        str(long_bag), str(params),
                                        str(tmp / f"out_prof_{case.size}")],
                                       capture_output=True, text=True)
                if child.returncode != 0:
                    print(child.stderr[-2000:], file=sys.stderr)
                    return 1
                row["profile_derived"] = json.loads(child.stdout.strip().splitlines()[-1])
            rows.append(row)
            _print_row(row)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"machine": os.uname().nodename, "cpus": os.cpu_count(),
                                   "scene": SCENE, "cases": _merged(rows)}, indent=1))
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
    return [r for r in old if key(r) not in new and "steady" in r] + rows


def _print_row(row: dict) -> None:
    st = row["steady"]
    print(f"\n{row['size']}, {row['points_per_camera']} points per camera (step {row['step']}):"
          f" `stereo-dic process` steady state {st['pairs_per_s']:.1f} pairs/s wall clock "
          f"({st['long_pairs'] - st['short_pairs']} pairs / (median {st['median_long_s']:.2f} s"
          f" - median {st['median_short_s']:.2f} s); per-repeat rates: median "
          f"{st['pairs_per_s_median']:.1f}, {st['pairs_per_s_min']:.1f} - "
          f"{st['pairs_per_s_max']:.1f}), {st['cpu_ms_per_pair_median']:.0f} ms CPU per pair, "
          f"peak RSS {st['peak_rss_mb']:.0f} MB")
    for r in st["runs"]:
        print(f"  {st['short_pairs']} pairs {r['short']['wall_s']:.2f} s, {st['long_pairs']} "
              f"pairs {r['long']['wall_s']:.2f} s -> {r['pairs_per_s']:.2f} pairs/s "
              f"(load {r['load_before']:.1f} -> {r['load_after']:.1f})")
    prof = row.get("profile_derived")
    if prof:
        print(f"  per stage, DERIVED from one profiled run of {prof['pairs']} pairs "
              f"({prof['total_wall_s']:.1f} s wall under the profiler), ms per pair after "
              "the reference pair:")
        rows = [(f"{name} callbacks", v) for name, v in prof["stages_per_pair"].items()]
        rows += list(prof.get("worker_jobs_per_pair", {}).items())
        for name, v in sorted(rows, key=lambda kv: -kv[1]["cpu_ms"]):
            print(f"    {name:>44}: wall {v['wall_ms']:6.1f}  CPU {v['cpu_ms']:6.1f}")
        print(f"    {'(sum of CPU)':>44}: {sum(v['cpu_ms'] for _, v in rows):6.1f}")


if __name__ == "__main__":
    sys.exit(main())
