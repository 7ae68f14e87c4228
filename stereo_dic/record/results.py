"""The results of a run: the results bag, and the record of every frame (``summary.json``).

``ResultsRecorder`` is what ``stereo-dic process`` and the live recorder node both hand
every output message to: it writes the message to ``OUT/results`` and keeps one
``FrameRecord`` per pair (valid fraction, epipolar RMS, ZNCC, warnings, max |dz|, max e1, and
the reference id a live stereo node gives each pair).

Resuming an interrupted ``stereo-dic process``: the frames done are kept, the rest is done.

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
state of a live node is kept differently: ``stereo_dic.core.state``,
the nodes' side in ``stereo_dic.nodes.resume``).
"""
from __future__ import annotations

import math
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stereo_dic.core.files import write_json
from stereo_dic.errors import BagError, InputError
from stereo_dic.record.folder import (
    FAILURE,
    INTERRUPTED,
    JOB,
    RESULTS,
    STAGING,
    check_job,
    check_output_dir,
)
from stereo_dic.ros import topics
from stereo_dic.ros.image import stamp_to_ns

RESULT_STORAGES = ("mcap", "sqlite3")
# committed once per delivered input message, i.e. per frame (``offline._deliver_bag``);
# the live recorder commits a batch at a time (``stereo_dic.record.live``)
RESULTS_BAG_OPTIONS = dict(storage="sqlite3", crash_safe=True, commit_each=False,
                           latched_suffixes=("camera_info", "seeds", "reference",
                                             "reference_image", "specimen_transform"))



def open_results(out: str | Path, job: Mapping[str, Any], *, resume: bool, frame_topic: str):
    """The writer of ``OUT/results`` for a new run or a resumed one (see the module doc)."""
    from stereo_dic.ros.bag import BagWriter
    out = Path(out)
    check_output_dir(out, resume=resume)
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        write_json(out / JOB, dict(job), sort_keys=True)
        return BagWriter(out / RESULTS, **RESULTS_BAG_OPTIONS).open()
    check_job(out, job)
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


# ------------------------------------------------------------------------ frame records

@dataclass
class FrameRecord:
    stamp: int
    valid_fraction: float = math.nan
    epipolar_rms_px: float = math.nan
    mean_zncc: float = math.nan
    warnings: list[str] = field(default_factory=list)
    max_abs_dz: float = math.nan
    max_e1: float = math.nan
    stamp_offset_ms: float = math.nan  # right stamp - left stamp of the pair (stereo)
    reference_id: str | None = None  # live: the reference the stereo node measured it from

    def to_dict(self) -> dict:
        out = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
               for k, v in self.__dict__.items()}
        if out["reference_id"] is None:
            del out["reference_id"]  # a stereo node that gives none (process)
        return out


class ResultsRecorder:
    """Writes every output message to the results bag and keeps one record per frame.

    ``recorder(topic, msg)``: an rclpy message (process, on the offline bus);
    ``recorder.record_raw(topic, msgtype, raw)``: its CDR bytes (the live recorder), written
    as they came and deserialised only for the topics the frame records read."""

    def __init__(self, writer, *, stereo: bool, namespace: str) -> None:
        self.writer = writer
        self.stereo = stereo
        self.frames: dict[int, FrameRecord] = {}
        ns = namespace.rstrip("/")
        self.frame_topic = f"{ns}/{topics.REL_POINTS if stereo else topics.REL_LEFT_TRACK}"
        self.strain_topic = f"{ns}/{topics.REL_STRAIN if stereo else topics.REL_STRAIN2D}"
        self.done: list[int] = []
        self.recalibrated: list[dict] = []  # the stereo node's self-recalibrations
        self.planar: dict | None = None  # its check of reconstruction: planar
        self.references: list[str] = []  # reference ids seen, in order (live)
        self.nodes: dict[str, dict[str, str]] = {}  # node status name -> its last counters
        self.unreadable = 0  # live: results written but not understood (``record_raw``)
        self.last_unreadable = ""

    def __call__(self, topic: str, msg: Any) -> None:
        if topic.endswith(topics.BETWEEN_NODES):
            return  # the stereo node's pacing of the trackers and their inputs: not results
        stamp = stamp_to_ns(msg.header.stamp)
        if self.writer is not None:
            self.writer.write(topic, msg, stamp)
        self._observe(topic, stamp, msg)

    def record_raw(self, topic: str, msgtype: str, raw: bytes, stamp_ns: int) -> None:
        """CDR bytes of an output message stamped ``stamp_ns`` (its header's stamp)."""
        if topic.endswith(topics.BETWEEN_NODES):
            return
        if self.writer is not None:
            self.writer.write_raw(topic, msgtype, raw, stamp_ns)
        if topic in (self.frame_topic, self.strain_topic, topics.DIAGNOSTICS):
            from stereo_dic.errors import StereoDicError
            from stereo_dic.ros.bag import raw_to_message
            try:
                self._observe(topic, stamp_ns, raw_to_message(raw, msgtype))
            except (StereoDicError, ValueError) as exc:
                # recorded as it came; only its line in summary.json is missing
                self.unreadable += 1
                self.last_unreadable = f"{topic}: {exc}"

    def _observe(self, topic: str, stamp: int, msg: Any) -> None:
        if topic == self.frame_topic:
            self._frame_cloud(stamp, msg)
        elif topic == self.strain_topic:
            self._strain_cloud(stamp, msg)
        elif topic == topics.DIAGNOSTICS:
            self._diagnostics(stamp, msg)

    def record(self, stamp: int) -> FrameRecord:
        if stamp not in self.frames:
            self.frames[stamp] = FrameRecord(stamp)
            self.done.append(stamp)
        return self.frames[stamp]

    def _frame_cloud(self, stamp: int, msg) -> None:
        rec = self.record(stamp)
        if self.stereo:
            a = _cloud(msg, ("dz",))
            dz = np.abs(a["dz"][a["valid"]])
            rec.max_abs_dz = float(dz.max()) if dz.size else math.nan
        else:
            a = _cloud(msg, ("zncc",))
            rec.valid_fraction = float(a["valid"].mean()) if a["valid"].size else 0.0
            z = a["zncc"][a["valid"]]
            rec.mean_zncc = float(z.mean()) if z.size else math.nan

    def _strain_cloud(self, stamp: int, msg) -> None:
        a = _cloud(msg, ("e1",))
        e1 = a["e1"][a["valid"]]
        self.record(stamp).max_e1 = float(e1.max()) if e1.size else math.nan

    def _diagnostics(self, stamp: int, msg) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name.endswith("/recalibrated"):
                self.recalibrated.append({"camera": values.get("camera"),
                                          "angle_deg": _float(values.get("angle_deg")),
                                          "stamp": int(values.get("stamp", stamp)),
                                          "rms_px": _float(values.get("rms_px"))})
            elif status.name.endswith("/planar"):
                self.planar = {"relative_error": _float(values.get("relative_error")),
                               "within_budget": values.get("within_budget") == "True",
                               "summary": status.message}
            if not status.name.endswith("/pair"):
                self._node_counters(status.name, values)
                continue
            rec = self.record(int(values.get("stamp", stamp)))
            rec.valid_fraction = _float(values.get("valid_fraction"))
            rec.epipolar_rms_px = _float(values.get("epipolar_rms_px"))
            rec.mean_zncc = _float(values.get("mean_zncc"))
            rec.stamp_offset_ms = _float(values.get("stamp_offset_ms"))
            text = values.get("warnings", "")
            rec.warnings = [w for w in text.split("; ") if w]
            if "reference_id" in values:
                rec.reference_id = values["reference_id"]
                if rec.reference_id not in self.references:
                    self.references.append(rec.reference_id)


    def _node_counters(self, name: str, values: dict[str, str]) -> None:
        """A node's last counters (statuses of two threads of a node may come out of order:
        the frame count tells which is later)."""
        if "frames" not in values or "internal_errors" not in values:
            return  # not a node's own status (a pair's, the recorder's recording)
        old = self.nodes.get(name, {})
        if _count(values["frames"]) >= old.get("frames", 0):
            self.nodes[name] = {k: (v if k == "state" else _count(v)) for k, v in values.items()
                                if k in NODE_COUNTERS or k.startswith("dropped_")}


NODE_COUNTERS = ("frames", "dropped_frames", "rejected_messages", "internal_errors", "state")


def _cloud(msg, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Float fields (float64) and ``valid`` (bool, finite in every field) of a cloud."""
    from stereo_dic.errors import MessageConversionError
    from stereo_dic.ros.pointcloud import cloud_to_arrays
    arrays = cloud_to_arrays(msg)
    missing = [n for n in (*names, "valid") if n not in arrays]
    if missing:
        raise MessageConversionError(
            f"PointCloud2 lacks field(s) {', '.join(missing)}; has {', '.join(arrays)}")
    out = {n: np.asarray(arrays[n], dtype=np.float64).ravel() for n in names}
    valid = np.asarray(arrays["valid"]).ravel().astype(bool)
    for name in names:
        valid &= np.isfinite(out[name])
    out["valid"] = valid
    return out


def _float(text: str | None) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def _count(text: str | None) -> int:
    value = _float(text)
    return int(value) if math.isfinite(value) else 0
