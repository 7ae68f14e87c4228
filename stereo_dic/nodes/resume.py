"""Resuming an interrupted ``stereo-dic process``: the frames done are kept, the rest is done.

``process`` writes ``OUT/results`` with the sqlite3 storage and a commit per frame, and
``OUT/summary.json`` only at the very end (atomically), so a killed run leaves a readable
results bag of the frames done and no summary (it does not look complete). With
``--storage mcap`` (the default) the finished bag is rewritten as MCAP just before the summary
(``finish_results``): rosbags cannot read an MCAP file whose writer was killed (the footer and
the index are written by ``close()``: "File end magic is invalid"), so MCAP is never the
storage of a run in progress. It also writes
``OUT/job.json`` at the start: what was asked (bag, calibration, parameters, tiles, ...) and a
fingerprint of the input (``input_fingerprint``: size, message count, first and last stamps, a
hash of the first pair), so a bag re-recorded under the same path is told from the original.
A run that fails on its input writes ``OUT/failure.json`` (the error) instead of a summary.

``process --resume`` (``open_results(..., resume=True)``):

1. refuses when the job differs (another bag, or the same path holding another recording,
   other parameters: that would mix two tests), naming what differs, or when ``summary.json``
   says the run has ended;
2. moves the partial bag aside (``results.interrupted``), opens a new ``results`` and copies
   into it every message of the frames that were finished - all but the last frame found,
   which may have been cut in the middle;
3. runs the graph over the whole input bag again. The node graph is deterministic and every
   frame's warm start depends on the frame before, so re-tracking the finished frames is what
   makes the resumed results identical to an uninterrupted run; their outputs are not written
   twice (the writer drops every message stamped like a finished frame);
4. when the new bag is closed, removes ``results.interrupted``.

A crash during a resume leaves ``results.interrupted`` untouched, so resuming again starts
from it. The cost of a resume is the time to re-track the finished frames (the reference
state of a live node is kept differently: ``stereo_dic.core.state``).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stereo_dic.core.files import write_json
from stereo_dic.errors import BagError, InputError

JOB = "job.json"
RESULTS = "results"
INTERRUPTED = "results.interrupted"
SUMMARY = "summary.json"
FAILURE = "failure.json"
STAGING = "results.mcap.part"  # the MCAP copy being written by finish_results
RUN_FILES = (JOB, RESULTS, INTERRUPTED, SUMMARY, FAILURE, STAGING)
RESULT_STORAGES = ("mcap", "sqlite3")
# committed once per delivered input message, i.e. per frame (``offline._deliver_bag``)
RESULTS_BAG_OPTIONS = dict(storage="sqlite3", crash_safe=True, commit_each=False,
                           latched_suffixes=("camera_info", "seeds", "reference",
                                             "reference_image", "specimen_transform"))


def job_description(bag: str | Path, *, calibration_dir: str | None, params_file: str | None,
                    scale: float, tiles: int, namespace: str, max_pairs: int | None = None,
                    input_topics: Sequence[str] = (), mode: str | None = None,
                    source: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What a ``process`` run computes from: its inputs and settings, with content hashes of
    the small files (a changed params file or calibration is another test) and, given the
    image topics read, the fingerprint of the bag (``input_fingerprint``). ``source``: what
    the bag was made from (an image folder's ``folder_fingerprint``)."""
    job: dict[str, Any] = {
        "bag": str(Path(bag).resolve()), "calibration_dir": _folder_digest(calibration_dir),
        "params_file": _file_digest(params_file), "scale": float(scale), "tiles": int(tiles),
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


def open_results(out: str | Path, job: Mapping[str, Any], *, resume: bool, frame_topic: str):
    """The writer of ``OUT/results`` for a new run or a resumed one (see the module doc)."""
    from stereo_dic.ros.bag import BagWriter
    out = Path(out)
    check_output_dir(out, resume=resume)
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        write_json(out / JOB, dict(job), sort_keys=True)
        return BagWriter(out / RESULTS, **RESULTS_BAG_OPTIONS).open()
    _check_job(out, job)
    (out / FAILURE).unlink(missing_ok=True)  # this attempt writes its own outcome
    shutil.rmtree(out / STAGING, ignore_errors=True)  # an MCAP copy cut short
    src = out / INTERRUPTED
    if src.exists():
        shutil.rmtree(out / RESULTS, ignore_errors=True)  # a resume that was cut short itself
    else:
        (out / RESULTS).rename(src)
    done = finished_frames(src, frame_topic)
    writer = BagWriter(out / RESULTS, **RESULTS_BAG_OPTIONS).open()
    try:
        _copy_frames(src, writer, done)
        writer.flush()
    except BaseException:
        writer.close()
        shutil.rmtree(out / RESULTS, ignore_errors=True)
        raise
    return ResumingWriter(writer, done, src)


def finish_results(out: str | Path, storage: str) -> None:
    """The finished results bag in its final ``storage`` (before ``summary.json``).

    ``sqlite3``: as written. ``mcap``: copied into ``OUT/results.mcap.part/results``, then
    moved into ``OUT/results`` file by file: the ``.mcap`` beside the ``.db3`` first, then the
    new ``metadata.yaml`` over the old one (an atomic replace), then the ``.db3`` is removed.
    ``OUT/results`` is thus one complete, readable bag at every moment, so a kill anywhere
    leaves a run that export refuses as unfinished and ``--resume`` continues.
    """
    from stereo_dic.ros.bag import BagWriter, read_raw
    if storage not in RESULT_STORAGES:
        raise InputError(f"unknown results storage {storage!r}; use one of "
                         f"{', '.join(RESULT_STORAGES)}")
    if storage == "sqlite3":
        return
    out = Path(out)
    results, staging = out / RESULTS, out / STAGING
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    options = dict(RESULTS_BAG_OPTIONS, storage="mcap", crash_safe=False)
    with BagWriter(staging / RESULTS, **options) as writer:
        for topic, msgtype, stamp, raw in read_raw(results):
            writer.write_raw(topic, msgtype, raw, stamp)
    old = [f for f in results.iterdir() if f.suffix == ".db3"]
    copy = staging / RESULTS
    for f in copy.glob("*.mcap"):
        f.rename(results / f.name)
    os.replace(copy / "metadata.yaml", results / "metadata.yaml")
    for f in old:
        f.unlink()
    shutil.rmtree(staging)


def write_failure(out: str | Path, error: str, **facts: Any) -> None:
    """``OUT/failure.json``: why a run ended without a summary (export and report say so)."""
    write_json(Path(out) / FAILURE, {"error": error, **facts}, sort_keys=True)


def finished_frames(results: str | Path, frame_topic: str) -> set[int]:
    """Stamps of the frames an interrupted results bag holds in full (all but its last)."""
    from stereo_dic.ros.bag import read_raw
    try:
        stamps = sorted({t for _, _, t, _ in read_raw(results, [frame_topic])})
    except BagError as exc:
        if "holds no messages" in str(exc):
            return set()
        raise BagError(f"the interrupted results cannot be read ({exc}); delete "
                       f"{results} and run again without --resume") from None
    return set(stamps[:-1])


class ResumingWriter:
    """A results writer that drops what the interrupted run wrote already."""

    def __init__(self, writer, done: set[int], interrupted: Path) -> None:
        self.writer = writer
        self.done = done
        self.interrupted = interrupted
        self.skipped = 0

    @property
    def counts(self) -> dict[str, int]:
        return self.writer.counts

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        if int(stamp_ns) in self.done:
            self.skipped += 1
            return
        self.writer.write(topic, msg, stamp_ns)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
        shutil.rmtree(self.interrupted, ignore_errors=True)


def _copy_frames(src: Path, writer, done: set[int]) -> None:
    from stereo_dic.ros.bag import read_raw
    if not done:
        return
    for topic, msgtype, stamp, raw in read_raw(src):
        if stamp in done:
            writer.write_raw(topic, msgtype, raw, stamp)


def _check_job(out: Path, job: Mapping[str, Any]) -> None:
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


def _file_digest(path: str | Path | None) -> str | None:
    if not path:
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return f"unreadable:{path}"


def _folder_digest(folder: str | Path | None) -> str | None:
    if not folder:
        return None
    h = hashlib.sha256()
    for name in ("left.yaml", "right.yaml"):
        h.update(name.encode())
        h.update((_file_digest(Path(folder) / name) or "").encode())
    return h.hexdigest()


# ---------------------------------------------------------------------- live nodes
#
# A node with the parameters ``state_dir`` (a folder; empty = off) and ``resume`` (bool)
# keeps its reference state in ``state_dir/<node name>`` (``stereo_dic.core.state``). The nodes
# call these functions with what they hold; nothing here reaches into a node.
#
#   tracker_node: ``load_tracker_reference`` at start (resume: the saved reference and warm
#   start, else the old state is forgotten), ``save_tracker_reference`` when it takes a
#   reference, ``save_tracker_progress`` after each frame (all on its worker thread).
#   stereo_node: ``load_stereo_reference`` (+ ``load_stereo_corrections``) at start,
#   ``save_stereo_reference`` after the reference pair is matched, ``save_stereo_corrections``
#   after a self-recalibration.

def state_dir_of(node) -> Path | None:
    """``state_dir/<node name>`` when the node keeps its state, else None."""
    root = node.params.get("state_dir", "")
    return Path(root) / node.get_name() if root else None


def reference_params(node) -> dict[str, Any]:
    """The parameters a reference depends on (read-only ones: the grid and the matching)."""
    keep = {}
    for spec in node.specs:
        if spec.read_only and spec.name not in ("resume", "state_dir"):
            value = node.params.get(spec.name)
            keep[spec.name] = list(value) if isinstance(value, tuple) else value
    return keep


def _saved_state(node):
    """The saved state to take up (resume), or None; without resume the old one is removed
    (a new test: an old reference must never be taken up later)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is None:
        return None, None
    if not node.params.get("resume", False):
        st.clear_state(folder)
        return folder, None
    if not st.has_reference_state(folder):
        node.get_logger().info(f"no saved reference state in {folder} (a new test): the "
                               "reference is taken afresh")
        return folder, None
    return folder, st.load_reference_state(folder)


def load_tracker_reference(node):
    """Tracker start with resume: ``(saved state, progress or None)``, else None."""
    from stereo_dic.core import state as st
    folder, saved = _saved_state(node)
    if saved is None:
        return None
    st.check_compatible(saved, params=reference_params(node))
    node.get_logger().info(f"resumed the reference of {saved.reference_stamp_ns} from {folder}")
    return saved, st.load_progress(folder, saved)


def save_tracker_reference(node, session):
    """Tracker: save the reference just taken; returns the saved state (None: not kept)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is None:
        return None
    tr = session.tracker
    now = tr.state()
    # the points' validity as given to the tracker, not its ``inside`` (which also holds the
    # texture test): given back, ``inside`` would narrow the texture statistics, and the
    # resumed tracker would converge ~1e-8 px elsewhere instead of exactly where it was
    given = np.ones(len(tr.points), bool) if now.valid is None else now.valid
    return st.save_reference_state(
        folder, left_image=now.reference_image, points=tr.points,
        grid_shape=session.tile_shape,
        valid=given, reference_stamp_ns=session.reference_ns, ids=session.ids,
        params=reference_params(node))


def save_tracker_progress(node, session) -> None:
    """Tracker: record the frame just published and the tracker's warm start. The state folder
    keeps the original reference only, so after a reference update (``reference_update``) the
    warm start, relative to the updated reference, is not kept: a resumed node starts from
    seeds against the original reference (correct, one slower frame)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is None or session.saved is None:
        return
    now = session.tracker.state()
    st.save_progress(folder, session.saved, stamp_ns=session.last_ns,
                     frames_done=session.frames,
                     warm_start=now.warm_start if now.updated is None else None)


def load_stereo_reference(node, rig):
    """Stereo start: the saved reference pair (images, grid, seeds, calibration), or None.
    ``rig``: the calibration the node was given (checked against the saved one)."""
    folder, saved = _saved_state(node)
    if saved is None:
        return None
    from stereo_dic.core import state as st
    if not saved.stereo or saved.rig is None:
        raise InputError("the saved state holds no stereo reference (seeds and calibration); "
                         "start without resume")
    st.check_compatible(saved, params=reference_params(node), rig=rig)
    node.get_logger().info(f"resumed the reference pair {saved.reference_stamp_ns} from "
                           f"{folder}")
    return saved


def save_stereo_reference(node, *, left_image, right_image, left_px, right_px, valid,
                          grid_shape, stamp_ns: int, ids, rig):
    """Stereo: save the matched reference pair, its seeds and the calibration in use; returns
    the saved state (None: not kept)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is None:
        return None
    return st.save_reference_state(
        folder, left_image=left_image, right_image=right_image, points=left_px,
        grid_shape=grid_shape, valid=valid, reference_stamp_ns=stamp_ns, right_points=right_px,
        right_valid=valid, ids=ids, rig=rig, params=reference_params(node))


def save_stereo_corrections(node, saved, corrections) -> None:
    """Stereo: record the self-recalibrations applied under the saved reference ``saved``."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    if folder is not None and saved is not None:
        st.save_corrections(folder, saved, corrections)


def load_stereo_corrections(node, saved) -> list:
    """Stereo resume: the self-recalibrations saved with the reference ``saved`` (in order)."""
    from stereo_dic.core import state as st
    folder = state_dir_of(node)
    corrections = st.load_corrections(folder, saved) if folder is not None else []
    if corrections:
        node.get_logger().warn(
            f"resumed {len(corrections)} self-recalibration(s) of the "
            f"{', '.join(side for side, _ in corrections)} camera from {folder}")
    return corrections
