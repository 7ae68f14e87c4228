"""What the graph sends over the network per stereo pair, one host against two (docs/multihost.md).

Two "hosts" are two network namespaces of this machine joined by a veth pair limited to
1 Gbit/s (``test/netns_harness.py``), DDS over UDP between them. Each case writes a synthetic
stereo bag of a moving plate, starts the graph with default parameters, plays the first
pairs, then (once the reference is set up) the rest of the stream at the case's rate:

- ``one host``: player, trackers, stereo, strain and gauges nodes in one namespace;
- ``two hosts``: player and trackers (`stereo-dic run --only trackers`) in the camera
  namespace, the stereo, strain and gauges nodes (`--only stereo,strain,gauges`) in the other;
- ``two hosts, tiles 2``: two tiles per camera, tile 0 beside the camera, tile 1 on the
  processing host (whose trackers then need the images there).

Measured: the link's bytes per delivered pair after the reference (both directions, the
veth's counters: everything, DDS' own traffic included, and the image headers of pairs the
graph dropped when it could not keep up) and per second; each topic's messages and
serialized bytes per image played or per pair tracked (raw subscriptions on the side that
publishes it, so that counting adds no traffic; the tiled case counts no track topic, whose
tile 1 is on the other side); the stereo node's status comes from /diagnostics, which brings
the trackers' (about 1 kB/s) too;
pairs delivered of those played, and the latency from a left image's arrival on the camera
host to its dic/points on the processing host (one clock: both namespaces share the kernel).
``before`` is what the stereo node received per pair when it subscribed to the images and
the full tracks (its inputs until the images stayed on the camera host).

    .venv/bin/python benchmarks/network.py [--quick] [--tiles 2]

Needs root (network namespaces). ``--quick``: 1224x1024 only, 20 pairs. ``--tiles 2`` adds
the tiled case (the speed-up is delivered pairs per second and latency against ``two
hosts``; both namespaces share this machine's two cores). Prints a table and writes
benchmarks/results/network.json.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))
sys.path.insert(0, str(REPO))
os.environ.setdefault("NUMBA_CACHE_DIR", str(REPO / ".numba_cache"))

RESULTS = REPO / "benchmarks" / "results" / "network.json"
DOMAIN_ID = 61  # inside the namespaces only: nothing there reaches another graph
MEASURE_FROM = 5
FIRST = 3  # pairs played before the reference is set up (a player that exits at once cannot
#            resend what the link lost of its last image)
CAMERA_TOPICS = [f"{side}/{t}" for side in ("left", "right") for t in (
    "dic/image_header", "dic/track_packed", "dic/image_stats", "camera_info", "image_raw",
    "dic/track")]
STEREO_TOPICS = ["left/dic/track_request", "right/dic/track_request"]
#: topics that cross from the camera host to the stereo node's host, and before
CROSS_NOW = ("dic/image_header", "dic/track_packed", "dic/image_stats", "camera_info",
             "track_request")
CROSS_BEFORE = ("image_raw", "dic/track", "camera_info", "track_request")
PER_IMAGE = ("image_raw", "image_header", "camera_info")  # the others: per tracked pair


def run_case(bag: Path, folder: Path, *, layout: str, tiles: int, pairs: int,
             rate: float) -> dict:
    from live_harness import bag_stamps, stereo_dic, warm_kernel_cache
    from netns_harness import TwoHosts, Watch, multihost_env, split_bag, start, stop

    warm_kernel_cache()
    stamps = bag_stamps(pairs, rate)
    first, stream = split_bag(bag, folder, stamps[FIRST])
    ns = f"/network_{os.getpid()}"
    env = multihost_env(os.environ, DOMAIN_ID)
    far = "camera" if layout == "one host" else "processing"
    run = ["run", "--processes", "--namespace", ns, "--tiles", str(tiles)]
    if tiles == 1:
        parts = {"camera": "trackers", far: "stereo,strain,gauges"}
    else:
        near = ",".join(f"{s}_tracker_0" for s in ("left", "right"))
        parts = {"camera": near, far: "left_tracker_1,right_tracker_1,stereo,strain,gauges"}
    if layout == "one host":
        parts = {"camera": None}
    log = open(folder / "graph.log", "w")  # noqa: SIM115 - closed below
    procs = []
    with TwoHosts(DOMAIN_ID) as hosts:
        try:
            watch = Watch(hosts, far, ns, env, points=folder / "points", link=hosts.link_bytes,
                          count=STEREO_TOPICS, stereo=True, stderr=log)
            # tiles: tile 1's tracks come from the other host, counting them would add traffic
            counted = [t for t in CAMERA_TOPICS if tiles == 1 or "track" not in t
                       and "stats" not in t]
            monitor = Watch(hosts, "camera", ns, env, count=counted, stderr=log)
            procs += [watch.proc, monitor.proc]
            assert watch.ready.wait(60) and monitor.ready.wait(60)
            for side, only in parts.items():
                procs.append(start(hosts, side, stereo_dic(
                    *run, *(["--only", only] if only else [])), env, log))
            image_subscribers = (2 if tiles == 1 else 3) + 1  # the monitor's too
            player = start(hosts, "camera", stereo_dic(
                "play", str(first), "--namespace", ns, "--wait-subscribers",
                str(image_subscribers), "--wait-timeout", "180"), env, log)
            player.wait(timeout=240)
            if watch.wait_reference(180) is None:
                log.flush()
                raise RuntimeError(f"{layout}: no reference pair\n"
                                   + (folder / "graph.log").read_text()[-3000:])
            link_start = hosts.link_bytes()
            t0 = time.monotonic()
            player = start(hosts, "camera", stereo_dic(
                "play", str(stream), "--namespace", ns, "--wait-subscribers",
                str(image_subscribers - 1)), env, log)
            player.wait(timeout=pairs / rate + 240)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and stamps[-1] not in watch.points:
                time.sleep(0.2)
            streamed_s = time.monotonic() - t0
            time.sleep(2.0)
            link_end = hosts.link_bytes()
        finally:
            stop(procs[::-1])
            for w in (watch, monitor):
                w.done.wait(10)
            log.close()
    stamps = [s for s in stamps if s >= watch.reference]
    return _figures(watch, monitor, stamps, layout=layout, tiles=tiles, rate=rate,
                    stream_link=link_end - link_start, streamed_s=streamed_s)


def _figures(watch, monitor, stamps, *, layout, tiles, rate, stream_link, streamed_s) -> dict:
    delivered = sorted(s for s in stamps if s in watch.points)
    latency = [watch.points[s] - monitor.images[s] for s in delivered if s in monitor.images]
    measured = sorted(k for k in watch.link if k >= MEASURE_FROM)
    per_pair = ((watch.link[measured[-1]] - watch.link[measured[0]])
                / (measured[-1] - measured[0]) if len(measured) > 1 else float("nan"))
    topics = {}
    for topic, (count, size) in {**monitor.counts, **watch.counts}.items():
        short = topic.split("/", 2)[-1]
        # one per image, or one per tracked pair: the budget of a graph that keeps up
        pairs = len(stamps) if short.endswith(PER_IMAGE) else max(len(delivered), 1)
        topics[short] = {"messages": count, "bytes_per_message": size / max(count, 1),
                         "bytes_per_pair": size / pairs}
    drops = {k.removeprefix("dropped_"): int(v) for k, v in watch.stereo.items()
             if k.startswith("dropped_") and k != "dropped_frames"}
    return {"layout": layout, "tiles": tiles, "rate_hz": rate, "pairs_played": len(stamps),
            "pairs_delivered": len(delivered), "dropped": drops,
            "delivered_per_s": len(delivered[1:]) / streamed_s,
            "latency_ms_median": 1e3 * statistics.median(latency) if latency else None,
            "link_bytes_per_pair": per_pair,
            "link_mb_per_s": stream_link / streamed_s / 1e6, "topics": topics,
            "crossing_now_bytes_per_pair": _crossing(topics, CROSS_NOW),
            "crossing_before_bytes_per_pair": _crossing(topics, CROSS_BEFORE)}


def _crossing(topics: dict, suffixes) -> float:
    return sum(t["bytes_per_pair"] for name, t in topics.items() if name.endswith(suffixes))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--tiles", type=int, default=1, choices=(1, 2))
    args = parser.parse_args()
    from netns_harness import unavailable
    reason = unavailable()
    if reason:
        print(f"benchmarks/network.py: {reason}", file=sys.stderr)
        return 1
    from stereo_dic.synthetic.plate_stream import rigid_motions, write_plate_bag
    sizes = [((1224, 1024), 20 if args.quick else 40, 5.0)]
    if not args.quick:
        sizes.append(((2448, 2048), 12, 1.0))
    layouts = [("one host", 1), ("two hosts", 1)] + ([("two hosts", 2)] if args.tiles == 2
                                                      else [])
    cases = []
    with tempfile.TemporaryDirectory(prefix="network_") as tmp:
        for (width, height), pairs, rate in sizes:
            bag = Path(tmp) / f"plate_{width}x{height}"
            write_plate_bag(bag, rigid_motions(pairs), width=width, height=height, rate_hz=rate)
            for layout, tiles in layouts:
                folder = Path(tmp) / f"{width}-{layout.replace(' ', '-')}-{tiles}"
                folder.mkdir()
                case = run_case(bag, folder, layout=layout, tiles=tiles, pairs=pairs,
                                rate=rate)
                case |= {"size": f"{width}x{height}", "image_pair_bytes": 2 * width * height}
                cases.append(case)
                _print(case)
    _speed_up(cases)
    RESULTS.write_text(json.dumps({"machine": "vm", "cpus": os.cpu_count(),
                                   "link": "veth, tc tbf 1gbit", "transport": "UDPv4",
                                   "cases": cases}, indent=1) + "\n")
    print(f"wrote {RESULTS.relative_to(REPO)}")
    return 0


def _print(c: dict) -> None:
    share = 100 * c["link_bytes_per_pair"] / c["image_pair_bytes"]
    latency = c["latency_ms_median"]
    print(f"{c['size']:>9} {c['layout']:<10} tiles {c['tiles']}: link "
          f"{c['link_bytes_per_pair'] / 1e3:8.1f} kB/pair ({share:5.1f} % of an image pair, "
          f"{c['link_mb_per_s']:.2f} MB/s); crossing now "
          f"{c['crossing_now_bytes_per_pair'] / 1e3:.1f} kB/pair, before "
          f"{c['crossing_before_bytes_per_pair'] / 1e3:.1f}; {c['pairs_delivered']}/"
          f"{c['pairs_played']} pairs, {c['delivered_per_s']:.2f}/s, latency "
          + (f"{latency:.0f} ms" if latency is not None else "-"), flush=True)
    for name, t in sorted(c["topics"].items()):
        print(f"      {name:<24} {t['messages']:5d} msgs {t['bytes_per_message'] / 1e3:9.1f} kB"
              f"/msg {t['bytes_per_pair'] / 1e3:9.1f} kB/pair")


def _speed_up(cases: list[dict]) -> None:
    for c in cases:
        if c["tiles"] == 2:
            base = next(b for b in cases if b["size"] == c["size"] and b["tiles"] == 1
                        and b["layout"] == c["layout"])
            c["speed_up"] = c["delivered_per_s"] / base["delivered_per_s"]
            print(f"{c['size']}: tiles 2 across the hosts deliver {c['speed_up']:.2f} x the "
                  "pairs per second of tiles 1")


if __name__ == "__main__":
    sys.exit(main())
