"""``summary.json``: one writer for ``stereo-dic process`` and a live test, and whether the
writer of a live test is still alive.

``process`` writes its summary once, at the end. A live test (``stereo-dic run --out``)
writes it while it runs, every few seconds, with ``status: running``, the recorder's ``pid``
and ``host`` and a ``heartbeat`` (Unix time of the update), and once more at a clean stop
with ``complete`` or ``partial``. A folder whose summary still says ``running`` while its
writer is gone (``writer_alive``: the pid is not running on this host, or the heartbeat is
older than ``STALE_S``) is an interrupted test: never complete.
"""
from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from stereo_dic.core.files import write_json

RUNNING = "running"
#: a heartbeat older than this (s) means the writer is gone, whatever its pid says (another
#: host, or the pid was reused); a live test refreshes it every ``summary_period_s``
STALE_S = 60.0


def summary_document(*, bag: str, stereo: bool, status: str, extra: Mapping | None,
                     pairs_read: int, pairs_in_input: int, frames: Iterable,
                     dropped: Mapping[str, int], seconds: float,
                     nodes: Mapping | None = None) -> dict[str, Any]:
    """The summary of a run (``frames``: ``FrameRecord`` objects, in stamp order)."""
    frames = list(frames)
    return {
        "bag": bag,
        "mode": "stereo" if stereo else "2d",
        "status": status,
        **(extra or {}),
        "pairs_read": pairs_read,
        "pairs_in_input": pairs_in_input,
        "frames_processed": len(frames),
        "dropped_pairs": dict(dropped),
        "processing_rate_hz": len(frames) / seconds if seconds > 0 else math.nan,
        "seconds": seconds,
        "nodes": dict(nodes or {}),
        "frames": [f.to_dict() for f in frames],
    }


def heartbeat() -> dict[str, Any]:
    """What a running writer adds to its summary so that a reader can tell it is alive."""
    return {"pid": os.getpid(), "host": socket.gethostname(), "heartbeat": time.time()}


def writer_alive(summary: Mapping[str, Any], *, now: float | None = None) -> bool:
    """Whether the writer of a ``running`` summary is still running (see the module doc)."""
    beat = summary.get("heartbeat")
    if not isinstance(beat, int | float) or (now or time.time()) - beat > STALE_S:
        return False
    pid = summary.get("pid")
    if summary.get("host") != socket.gethostname() or not isinstance(pid, int):
        return True  # another host: the heartbeat alone says it
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, owned by someone else
    return not _zombie(pid)


def _zombie(pid: int) -> bool:
    """A killed process whose parent died too stays a zombie until someone reaps it: it
    answers ``kill(pid, 0)`` but runs no more (Linux ``/proc``; elsewhere: not known)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[-1].split()[:1] == ["Z"]


def write_summary(path: str | Path, summary: Mapping[str, Any]) -> None:
    """Atomically: a reader sees the previous summary or this one, never half of one."""
    write_json(Path(path), dict(summary), default=_json_default)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))
