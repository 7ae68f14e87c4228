"""The folder of a run: what ``stereo-dic process --out OUT`` and ``stereo-dic run --out TEST_DIR``
write, and the checks before either starts.

A run folder (both commands; see docs/record.md)::

    job.json          what was asked: inputs, settings, hashes (written first)
    results/          rosbag2 of every output topic, one message per processed pair
                      (sqlite3 while the run goes on: a killed run leaves it readable)
    summary.json      status, pairs_in_input, dropped_pairs by cause, one entry per frame
                      (process: at the end; a live test: updated while it runs, status running)
    calibration/      a copy of the calibration used (left.yaml, right.yaml, report.json)
    failure.json      why a run stopped on an error (instead of a summary)

A live test folder has also::

    input/            rosbag2 of everything the graph received (``stereo-dic process`` input)
    state/            the nodes' reference state (``state/<node name>``), so a respawned node
                      resumes the test's reference
    session-<n>/      the input, results and summary of an earlier session of a continued test
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from stereo_dic.core.files import write_atomic, write_json
from stereo_dic.errors import InputError

JOB = "job.json"
RESULTS = "results"
INTERRUPTED = "results.interrupted"
SUMMARY = "summary.json"
FAILURE = "failure.json"
STAGING = "results.mcap.part"  # the MCAP copy being written by finish_results
INPUT = "input"  # a live test: the recorded input bag
STATE = "state"  # a live test: the nodes' state folders
SESSION = "session-"  # a continued live test: session-1/, session-2/, ... the earlier ones
RUN_FILES = (JOB, RESULTS, INTERRUPTED, SUMMARY, FAILURE, STAGING)


def read_json(path: Path) -> dict | None:
    """A small JSON file of a run folder, or None when it is missing or unreadable."""
    try:
        doc = json.loads(path.read_text(encoding="utf8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def check_output_dir(out: str | Path, *, resume: bool) -> None:
    """Before anything runs: a new run needs a fresh folder, a resume an interrupted one."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; give a folder path (it is created)")
    has_results = (out / RESULTS).exists() or (out / INTERRUPTED).exists()
    if (out / SUMMARY).exists():
        status = (read_json(out / SUMMARY) or {}).get("status", "complete")
        raise InputError(f"{out} already holds a {status} run (summary.json); "
                         + ("nothing to resume" if resume else "choose a new --out folder"))
    if has_results and not (out / JOB).exists():
        raise InputError(f"{out} holds a results folder that `stereo-dic process` did not "
                         "write (no job.json); choose another --out folder")
    if not resume and has_results:
        raise InputError(f"{out} already holds results of an interrupted run; resume it with "
                         "--resume or choose a new --out folder")
    if resume and not has_results:
        raise InputError(f"{out} holds no interrupted run to resume (no results bag); "
                         "run without --resume")


def write_failure(out: str | Path, error: str, **facts: Any) -> None:
    """``OUT/failure.json``: why a run ended without a summary (export and report say so)."""
    write_json(Path(out) / FAILURE, {"error": error, **facts}, sort_keys=True)


def job_description(bag: str | Path, *, calibration_dir: str | None, params_file: str | None,
                    scale: float, tiles: int, namespace: str, max_pairs: int | None = None,
                    input_topics: Sequence[str] = (), mode: str | None = None,
                    source: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What a ``process`` run computes from: its inputs and settings, with content hashes of
    the small files (a changed params file or calibration is another test) and, given the
    image topics read, the fingerprint of the bag (``input_fingerprint``). ``source``: what
    the bag was made from (an image folder's ``folder_fingerprint``)."""
    job: dict[str, Any] = {
        "bag": str(Path(bag).resolve()), "calibration_dir": folder_digest(calibration_dir),
        "params_file": file_digest(params_file), "scale": float(scale), "tiles": int(tiles),
        "namespace": namespace, "max_pairs": max_pairs}
    if input_topics:
        job["input"] = input_fingerprint(bag, input_topics)
        pairs = max(job["input"]["image_messages"].values())
        job["pairs_in_input"] = pairs if max_pairs is None else min(pairs, max_pairs)
    if mode is not None:
        job["mode"] = mode
    if source:
        job["source"] = dict(source)
    return job


def input_fingerprint(bag: str | Path, image_topics: Sequence[str]) -> dict[str, Any]:
    """Size, message count, first and last stamps, image messages per topic and a hash of the
    first message of each image topic (the first pair): what tells two recordings apart."""
    from stereo_dic.ros.bag import bag_extent, bag_topics, read_raw
    path = Path(bag)
    files = [path] if path.is_file() else [f for f in path.iterdir() if f.is_file()]
    count, first, last = bag_extent(bag)
    present = bag_topics(bag)
    h, seen = hashlib.sha256(), {}
    for topic, _, _, raw in read_raw(bag, image_topics):
        seen.setdefault(topic, hashlib.sha256(bytes(raw)).hexdigest())
        if len(seen) == len(image_topics):
            break
    for topic in image_topics:
        h.update(f"{topic}:{seen.get(topic, '')};".encode())
    return {"size_bytes": sum(f.stat().st_size for f in files), "messages": count,
            "first_stamp_ns": first, "last_stamp_ns": last,
            "image_messages": {t: present.get(t, ("", 0))[1] for t in image_topics},
            "first_pair_sha256": h.hexdigest()}


def check_job(out: Path, job: Mapping[str, Any]) -> None:
    path = out / JOB
    saved = read_json(path)
    if saved is None:
        raise InputError(f"{path} is missing or unreadable, so {out} cannot be resumed safely; "
                         "run again into a new --out folder")
    now = json.loads(json.dumps(dict(job)))
    for key in ("input", "source"):
        if key in saved and saved.get(key) != now.get(key):
            raise InputError(f"{out} was started from another recording: "
                             f"{_what_differs(key, saved, now)}; resuming would mix two tests, "
                             "so run into a new --out folder")
    diff = [k for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]
    if diff:
        raise InputError(f"{out} was started with other inputs or settings ("
                         f"{', '.join(diff)} differ); resume with the original ones or run "
                         "into a new --out folder")


def _what_differs(key: str, saved: Mapping[str, Any], now: Mapping[str, Any]) -> str:
    old, new = saved.get(key) or {}, now.get(key) or {}
    where = now.get("bag") if key == "input" else (new.get("folder") or old.get("folder"))
    parts = []
    for name in sorted(set(old) | set(new)):
        a, b = old.get(name), new.get(name)
        if a != b:
            parts.append(f"{name} {_short(a)} -> {_short(b)}")
    what = "the input bag" if key == "input" else "the image folder"
    return f"{what} {where} is not the one this run started with ({'; '.join(parts)})"


def _short(value: Any) -> Any:
    """A sha256 hex digest cut to 12 characters for a message; anything else as it is."""
    return value[:12] if isinstance(value, str) and len(value) == 64 else value


def file_digest(path: str | Path | None) -> str | None:
    if not path:
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return f"unreadable:{path}"


def folder_digest(folder: str | Path | None) -> str | None:
    if not folder:
        return None
    h = hashlib.sha256()
    for name in ("left.yaml", "right.yaml"):
        h.update(name.encode())
        h.update((file_digest(Path(folder) / name) or "").encode())
    return h.hexdigest()


def live_input(path: Path) -> Path:
    """``TEST_DIR/input`` for a live test folder ``TEST_DIR`` (job.json ``kind: live``), else
    ``path``: ``process TEST_DIR`` re-processes the test's recorded input."""
    job = read_json(path / JOB) if path.is_dir() else None
    return path / INPUT if (job or {}).get("kind") == "live" and (path / INPUT).is_dir() \
        else path


def live_reference(bag: str | Path) -> int | None:
    """The stamp of the reference pair of the live test whose input bag ``bag`` is
    (``TEST_DIR/input``), else None: ``process`` of a test's input starts there, so it
    measures from the reference the live graph measured from."""
    path = Path(bag)
    if path.name != INPUT:
        return None
    summary = read_json(path.parent / SUMMARY) or {}
    stamp = summary.get("reference_stamp")
    return int(stamp) if summary.get("live") and isinstance(stamp, int) else None


CALIBRATION_COPY = "calibration"  # OUT/<this>: the calibration a run used, as files


def check_calibration_copy(out: Path, calibration_dir: str | None, *, resume: bool) -> None:
    """Refuse a fresh run whose OUT/calibration holds something else than the calibration
    used (it would be overwritten by the copy)."""
    target = Path(out) / CALIBRATION_COPY
    same = calibration_dir is not None and target.resolve() == Path(calibration_dir).resolve()
    if target.exists() and not same and not resume:
        raise InputError(f"{target} exists; process keeps a copy of the calibration it uses "
                         "there, so choose a new --out folder")


def record_calibration(out: Path, calibration_dir: str | None, infos: dict) -> None:
    """OUT/calibration: the files of ``calibration_dir`` (left.yaml, right.yaml, report.json)
    or the camera_info the bag carried."""
    target = Path(out) / CALIBRATION_COPY
    if calibration_dir:
        if target.resolve() == Path(calibration_dir).resolve():
            return
        target.mkdir(parents=True, exist_ok=True)
        for name in ("left.yaml", "right.yaml", "report.json"):
            src = Path(calibration_dir) / name
            if src.is_file():
                write_atomic(target / name, src.read_text(encoding="utf8"))
    elif infos:
        record_camera_infos(target, infos)


def record_camera_infos(folder: Path, infos: dict[str, Any]) -> None:
    """The calibration a bag carried, as DIR/left.yaml and DIR/right.yaml."""
    from stereo_dic.ros.camera_info import write_camera_yaml
    folder.mkdir(parents=True, exist_ok=True)
    for side, msg in infos.items():
        write_camera_yaml(folder / f"{side}.yaml", msg, side)
