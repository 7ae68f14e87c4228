"""The test folder a live graph records into (``stereo-dic run --out TEST_DIR``), ROS-free.

``LiveRecord`` takes CDR bytes from the recorder node's subscriptions (``offer_input`` for
what the graph receives, ``offer_result`` for what it publishes) and returns at once: a
writer thread of its own writes them, so the node's executor never waits for the disk. The
queue between the two is bounded (``queue_bytes``): when the disk is slower than the cameras,
or full, what does not fit is not recorded and counted per topic and cause (``stats()``,
which the node puts on ``/diagnostics``); the graph itself is untouched and keeps measuring.

Both bags use the sqlite3 storage and are committed a batch at a time (every
``COMMIT_S``, and whenever the queue runs empty): a writer that is killed leaves every
committed message readable, where an MCAP file whose writer was killed cannot be read at all
(no footer, no index; docs/record.md has the measurements behind the choice). The results go
through the same ``ResultsRecorder`` as ``stereo-dic process``, so a live test folder and a
process folder hold the same topics and the same ``summary.json`` fields. ``summary.json`` is
rewritten every ``summary_period_s`` with ``status: running`` and a heartbeat
(``record.summary``), and finalised by ``close()`` (``complete``, ``partial`` or ``failed``).
"""
from __future__ import annotations

import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stereo_dic.errors import InputError
from stereo_dic.record import folder as layout
from stereo_dic.record.ledger import PairLedger, describe_drops
from stereo_dic.record.results import RESULTS_BAG_OPTIONS, ResultsRecorder
from stereo_dic.record.summary import (
    RUNNING,
    heartbeat,
    summary_document,
    write_summary,
    writer_alive,
)
from stereo_dic.ros import topics
from stereo_dic.ros.bag import header_stamp_ns

COMMIT_S = 0.5  # at most this much of a killed recording is lost
#: niceness of the writer thread: the disk waits (the queue absorbs it), the measurement
#: does not (a camera image arrives when both trackers start on it; docs/record.md)
WRITER_NICE = 10
# 64 KB pages: half the CPU of writing camera images (ros.bag.BagWriter, docs/record.md)
INPUT_BAG_OPTIONS = dict(storage="sqlite3", crash_safe=True, commit_each=False,
                         page_size=65536)
#: ``stats()['not_recorded_causes']`` keys
NOT_RECORDED = {"queue_full": "the writer was behind by more than queue_mb (a slow disk)",
                "write_error": "the disk refused the write (full?)",
                "after_stop": "arrived while the recording was being closed"}


@dataclass(frozen=True)
class _Item:
    bag: str  # "input" or "results"
    topic: str
    msgtype: str
    raw: bytes
    stamp_ns: int


def prepare_folder(root: str | Path, *, run_id: str, continue_test: bool) -> int:
    """Make ``root`` ready for a new session; returns the session number (0: a new test).

    A fresh test needs a folder without a recording (its ``state/`` may exist: the nodes
    create it while they start). A folder with a recording is refused unless it is this run's
    own (``run_id`` in job.json: the recorder was restarted) or ``continue_test``; then the
    earlier session's input, results and summary move to ``session-<n>/`` and the test goes on
    (its reference is in ``state/``)."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise InputError(f"test folder {root} is a file; give a folder path (it is created)")
    held = [n for n in (*layout.RUN_FILES, layout.INPUT) if (root / n).exists()]
    if not held:
        root.mkdir(parents=True, exist_ok=True)
        return 0
    job = layout.read_json(root / layout.JOB) or {}
    summary = layout.read_json(root / layout.SUMMARY) or {}
    if summary.get("status") == RUNNING and writer_alive(summary) and \
            summary.get("pid") is not None and job.get("run_id") != run_id:
        raise InputError(f"test folder {root} is being recorded by process {summary['pid']}; "
                         "stop that graph first, or choose another folder")
    if job.get("run_id") != run_id and not continue_test:
        raise InputError(f"test folder {root} holds a test already ({', '.join(held)}); "
                         "continue it with --continue (launch: continue:=true), or choose a "
                         "new folder")
    n = 1
    while (root / f"{layout.SESSION}{n}").exists():
        n += 1
    session = root / f"{layout.SESSION}{n}"
    session.mkdir()
    for name in held:
        (root / name).rename(session / name)
    return n


class LiveRecord:
    """One session of a live test folder (see the module doc); ``open()``, then ``offer_*``
    from any thread, then ``close()``."""

    def __init__(self, root: str | Path, job: Mapping[str, Any], *, stereo: bool = True,
                 namespace: str = topics.NAMESPACE, slop_s: float = 0.0,
                 queue_bytes: int = 256 << 20, summary_period_s: float = 2.0,
                 calibration_dir: str | None = None) -> None:
        self.root = Path(root)
        self.job = dict(job)
        self.stereo = stereo
        self.ns = namespace.rstrip("/")
        self.queue_bytes = queue_bytes
        self.summary_period_s = summary_period_s
        self.calibration_dir = calibration_dir
        self.ledger = PairLedger(stereo, slop_s)
        self.results = ResultsRecorder(None, stereo=stereo, namespace=namespace)
        self._sides: dict[str, str] = {}
        for side, rel in (("left", topics.REL_LEFT_IMAGE), ("right", topics.REL_RIGHT_IMAGE)):
            for transport in ("", "/compressed"):  # a camera sends one of the two
                self._sides[f"{self.ns}/{rel}{transport}"] = side
        self._infos = {f"{self.ns}/{topics.REL_LEFT_INFO}": "left",
                       f"{self.ns}/{topics.REL_RIGHT_INFO}": "right"}
        self._reference_topic = f"{self.ns}/{topics.reference_image('left')}"
        self._queue: queue.Queue[_Item | None] = queue.Queue()
        self._lock = threading.Lock()
        self._queued = 0  # bytes waiting for the writer
        self.received: Counter[str] = Counter()
        self.recorded: Counter[str] = Counter()
        self.not_recorded: Counter[str] = Counter()
        self.not_recorded_causes: Counter[str] = Counter()
        self.bytes_written = 0
        self.error = ""
        self.reference_ns: int | None = None
        self._bags: dict[str, Any] = {}
        self._broken: set[str] = set()  # bags the disk refused
        self._calibration: dict[str, Any] = {}  # side -> CameraInfo (no calibration_dir)
        self._thread: threading.Thread | None = None
        self._closing = False
        self._deadline = math.inf
        self._status = "failed"
        self._t0 = time.time()

    # ------------------------------------------------------------ any thread
    def open(self) -> LiveRecord:
        """job.json, the calibration copy, both bags and a first summary; then the writer
        thread runs (the bags are made on it: an sqlite3 connection stays in its thread)."""
        from stereo_dic.core.files import write_json
        self.root.mkdir(parents=True, exist_ok=True)
        write_json(self.root / layout.JOB, self.job, sort_keys=True)
        if self.calibration_dir:
            layout.record_calibration(self.root, self.calibration_dir, {})
        self._t0 = time.time()
        opened: list[BaseException | None] = []
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(opened, ready),
                                        name="test-folder writer", daemon=True)
        self._thread.start()
        ready.wait()
        if opened[0] is not None:
            raise opened[0]
        return self

    def _open_bags(self) -> None:
        from stereo_dic.ros.bag import BagWriter
        self._bags = {
            "input": BagWriter(self.root / layout.INPUT, **INPUT_BAG_OPTIONS).open(),
            "results": BagWriter(self.root / layout.RESULTS, **RESULTS_BAG_OPTIONS).open()}
        self.results.writer = self._bags["results"]
        self._write_summary(RUNNING)

    def offer_input(self, topic: str, msgtype: str, raw: bytes, receive_ns: int) -> bool:
        """Something the graph received, stamped with its arrival (as ``ros2 bag record``);
        False when it is not recorded (counted)."""
        side = self._sides.get(topic)
        if side is not None:
            with self._lock:
                self.ledger.add(side, header_stamp_ns(raw))
        return self._offer(_Item("input", topic, msgtype, raw, receive_ns))

    def offer_result(self, topic: str, msgtype: str, raw: bytes, stamp_ns: int) -> bool:
        """Something the graph published, stamped with its header stamp (as ``process``)."""
        return self._offer(_Item("results", topic, msgtype, raw, stamp_ns))

    def stats(self) -> dict[str, Any]:
        """Counters for ``/diagnostics``: what came, what was written, what was not and why."""
        seconds = max(time.time() - self._t0, 1e-9)
        with self._lock:
            return {"received": sum(self.received.values()),
                    "recorded": sum(self.recorded.values()),
                    "not_recorded": sum(self.not_recorded.values()),
                    **{f"not_recorded_{k}": n for k, n in sorted(
                        self.not_recorded_causes.items())},
                    "queued_mb": self._queued / 1e6,
                    "mb_written": self.bytes_written / 1e6,
                    "mb_per_s": self.bytes_written / 1e6 / seconds,
                    "pairs_in_input": self.ledger.pairs,
                    "frames": len(self.results.frames),
                    "error": self.error}

    def close(self, timeout_s: float = 20.0) -> str:
        """Write what is queued (up to ``timeout_s``), close both bags, finalise
        ``summary.json``; returns its status."""
        self._closing = True
        self._deadline = time.monotonic() + timeout_s
        if self._thread is None:
            return "failed"
        self._queue.put(None)
        self._thread.join(timeout_s + 5.0)  # the writer gives up on the queue at the deadline
        return self._status

    def _finish(self) -> None:
        """Writer thread, last: close the bags (index, metadata.yaml), the final summary."""
        with self._lock:
            while True:  # what the writer did not take counts as not recorded
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    self._count_lost(item, "after_stop")
        for bag in self._bags.values():
            try:
                bag.close()
            except Exception as exc:  # noqa: BLE001 - the disk may be full: say it, go on
                self.error = self.error or f"closing {bag.path}: {exc}"
        self._status = self._final_status()
        self._write_summary(self._status)

    # ------------------------------------------------------------ callers' thread
    def _offer(self, item: _Item) -> bool:
        size = len(item.raw)
        with self._lock:
            self.received[item.topic] += 1
            cause = ("after_stop" if self._closing else
                     "write_error" if item.bag in self._broken else
                     "queue_full" if self._queued + size > self.queue_bytes else "")
            if cause:
                self._count_lost(item, cause)
                return False
            self._queued += size
        self._queue.put(item)
        return True

    def _count_lost(self, item: _Item, cause: str) -> None:
        self.not_recorded[item.topic] += 1
        self.not_recorded_causes[cause] += 1

    # ------------------------------------------------------------ writer thread
    def _run(self, opened: list, ready: threading.Event) -> None:
        _lower_priority(WRITER_NICE)
        try:
            self._open_bags()
            opened.append(None)
        except BaseException as exc:  # noqa: BLE001 - handed to open()'s caller
            opened.append(exc)
            return
        finally:
            ready.set()
        last_commit = last_summary = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=COMMIT_S)
            except queue.Empty:
                item = False
            if item:
                self._write(item)
            now = time.monotonic()
            if not item or self._queue.empty() or now - last_commit > COMMIT_S:
                self._commit()
                last_commit = now
            if now - last_summary > self.summary_period_s and not self._closing:
                self._write_summary(RUNNING)
                last_summary = now
            if item is None or (self._closing and now > self._deadline):
                self._finish()
                return

    def _write(self, item: _Item) -> None:
        bag = self._bags[item.bag]
        try:
            if item.bag == "input":
                bag.write_raw(item.topic, item.msgtype, item.raw, item.stamp_ns)
                self._input_seen(item)
            else:
                self._result(item)
        except Exception as exc:  # noqa: BLE001 - a full disk, a broken file: count, say
            with self._lock:
                self._broken.add(item.bag)
                self.error = f"writing {bag.path}: {type(exc).__name__}: {exc}"
                self._count_lost(item, "write_error")
                self._queued -= len(item.raw)
            return
        with self._lock:
            self.recorded[item.topic] += 1
            self.bytes_written += len(item.raw)
            self._queued -= len(item.raw)

    def _result(self, item: _Item) -> None:
        self.results.record_raw(item.topic, item.msgtype, item.raw, item.stamp_ns)
        if not self.stereo and self.reference_ns is None and \
                item.topic == self.results.frame_topic:
            self.reference_ns = item.stamp_ns  # 2D: the tracker's first image is its reference
        if item.topic == self._reference_topic:
            # as process keeps the first left image: a report needs no input bag
            if self.reference_ns is None:
                self._bags["results"].write_raw(f"{self.ns}/{topics.REL_LEFT_IMAGE}",
                                                item.msgtype, item.raw, item.stamp_ns)
                self.reference_ns = item.stamp_ns

    def _input_seen(self, item: _Item) -> None:
        """The first camera_info of each camera is the calibration copy (no calibration_dir)."""
        side = self._infos.get(item.topic)
        if side is None or self.calibration_dir or side in self._calibration:
            return
        from stereo_dic.ros.bag import raw_to_message
        self._calibration[side] = raw_to_message(item.raw, item.msgtype)
        if len(self._calibration) == 2:
            layout.record_camera_infos(self.root / layout.CALIBRATION_COPY, self._calibration)

    def _commit(self) -> None:
        for name, bag in self._bags.items():
            if name in self._broken:
                continue
            try:
                bag.flush()
            except Exception as exc:  # noqa: BLE001 - as in _write
                with self._lock:
                    self._broken.add(name)
                    self.error = f"committing {bag.path}: {type(exc).__name__}: {exc}"

    # ------------------------------------------------------------ summary
    def _final_status(self) -> str:
        if not self.results.frames:
            return "failed"
        lost = self._dropped() or sum(self.not_recorded.values()) or self.error
        return "partial" if lost else "complete"

    def _dropped(self) -> dict[str, int]:
        with self._lock:
            return self.ledger.dropped(set(self.results.frames), reference_ns=self.reference_ns)

    def summary(self, status: str) -> dict[str, Any]:
        frames = [self.results.frames[s] for s in sorted(self.results.frames)]
        dropped = self._dropped()
        extra: dict[str, Any] = {
            "live": True,
            **(heartbeat() if status == RUNNING else {}),
            "started": self._t0,
            "calibration": (str(Path(self.calibration_dir).resolve()) if self.calibration_dir
                            else None),
            "calibration_copy": layout.CALIBRATION_COPY,
            "results_storage": "sqlite3", "input": layout.INPUT,
            "topics": {"left": f"{self.ns}/{topics.REL_LEFT_IMAGE}",
                       "right": f"{self.ns}/{topics.REL_RIGHT_IMAGE}" if self.stereo else None},
            "reference_stamp": self.reference_ns,
            "references": list(self.results.references),
            "recalibrated": self.results.recalibrated,
            "recording": self._recording(),
        }
        if self.results.planar is not None:
            extra["planar"] = self.results.planar
        if status == "failed":
            extra["error"] = self.error or "no frame was processed while the test was recorded"
        elif dropped:
            extra["dropped_description"] = describe_drops(dropped)
        with self._lock:
            lefts = len(self.ledger.stamps["left"])
            pairs = self.ledger.pairs
        return summary_document(
            bag=str(self.root / layout.INPUT), stereo=self.stereo, status=status, extra=extra,
            pairs_read=lefts, pairs_in_input=pairs, frames=frames, dropped=dropped,
            seconds=time.time() - self._t0, nodes=self.results.nodes)

    def _recording(self) -> dict[str, Any]:
        with self._lock:
            return {"received": dict(self.received), "recorded": dict(self.recorded),
                    "not_recorded": dict(self.not_recorded),
                    "not_recorded_causes": dict(self.not_recorded_causes),
                    "bytes_written": self.bytes_written, "error": self.error,
                    "results_not_understood": self.results.unreadable,
                    "last_not_understood": self.results.last_unreadable}

    def _write_summary(self, status: str) -> None:
        try:
            write_summary(self.root / layout.SUMMARY, self.summary(status))
        except OSError as exc:  # a full disk: the bags' counters still say it
            self.error = self.error or f"writing summary.json: {exc}"


def _lower_priority(nice: int) -> None:
    """Lower the calling thread's priority (Linux: niceness is per thread); elsewhere
    nothing."""
    import os
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):
        pass
