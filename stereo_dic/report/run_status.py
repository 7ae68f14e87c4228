"""Whether a run folder (``stereo-dic process --out`` or a live test of ``stereo-dic run
--out``) holds a finished run, and how much of its input.

``process`` writes ``job.json`` first (with the number of pairs in the input), commits every
result message to ``results/`` as it goes, and writes ``summary.json`` only at the end (or
``failure.json`` when it stops on an error). So a folder tells its state (``RunStatus.state``):

- ``complete``: summary.json, every pair of the input processed;
- ``partial``: summary.json, some pairs gave no result (``dropped_pairs`` counts them by cause);
- ``failed``: summary.json with ``status: failed`` (too few pairs processed), or failure.json;
- ``unfinished``: job.json without either: interrupted, killed, or still running;
- ``unknown``: a results bag without job.json and summary.json (not written by ``process``).

A live test writes summary.json while it runs (``status: running`` with a heartbeat,
``stereo_dic.record.summary``):

- ``running``: its recorder is alive: what is recorded so far, marked incomplete;
- ``interrupted``: it still says running but its recorder is gone (killed, the machine
  stopped): what was flushed is intact, the test did not end cleanly.

Export and report refuse ``failed``, ``unfinished`` and ``interrupted`` runs unless asked to
go ahead, and then write ``RunStatus.note()`` into every file; ``partial`` and ``running``
runs are exported with the note.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stereo_dic.record.summary import RUNNING, writer_alive
from stereo_dic.ros import topics

ACCEPTED = ("complete", "partial", "unknown", RUNNING)  # exported without --allow-incomplete


@dataclass(frozen=True)
class RunStatus:
    state: str
    mode: str | None = None  # "stereo" or "2d" as process chose it
    pairs_held: int | None = None  # pairs (2D: frames) with a result in the results bag
    pairs_in_input: int | None = None
    dropped: dict[str, int] = field(default_factory=dict)
    error: str | None = None

    @property
    def accepted(self) -> bool:
        """Exported and reported without ``--allow-incomplete``."""
        return self.state in ACCEPTED

    @property
    def marked(self) -> bool:
        """Whether outputs must say that the run is incomplete."""
        return self.state in ("partial", "failed", "unfinished", RUNNING, "interrupted")

    def held(self) -> str:
        what = "frames" if self.mode == "2d" else "pairs"
        have = "?" if self.pairs_held is None else str(self.pairs_held)
        of = f" of {self.pairs_in_input}" if self.pairs_in_input is not None else ""
        return f"it holds {have}{of} {what} of the input"

    def note(self) -> str:
        """One line for the files of an incomplete run ('' for a complete one)."""
        if self.state == "partial":
            lost = ", ".join(f"{n} {cause}" for cause, n in self.dropped.items() if n)
            return f"PARTIAL run: {self.held()} ({lost or 'some'} lost, see summary.json)"
        if self.state == "failed":
            return f"FAILED run: {self.error or 'see summary.json'}; {self.held()}"
        if self.state == RUNNING:
            return (f"RUNNING test: still being recorded, so incomplete; {self.held()} so "
                    "far")
        if self.state == "interrupted":
            return (f"INTERRUPTED test: its recorder stopped without closing it (killed or "
                    f"crashed); what was recorded until then is intact; {self.held()}")
        if self.state == "unfinished":
            return (f"INCOMPLETE run: it did not finish (no summary.json: interrupted, killed "
                    f"or still running); {self.held()}")
        return ""


def run_folder(results: str | Path) -> Path:
    """The run folder of a results bag (``OUT`` for ``OUT/results``), else ``results``."""
    path = Path(results)
    if path.name == "results" and any((path.parent / n).exists()
                                      for n in ("job.json", "summary.json", "failure.json")):
        return path.parent
    return path


def read_run_status(root: str | Path, *, namespace: str = topics.NAMESPACE) -> RunStatus:
    """The state of the run in ``root`` (see the module doc)."""
    root = Path(root)
    summary, failure, job = (_read(root / n) for n in ("summary.json", "failure.json",
                                                       "job.json"))
    if summary is not None and summary.get("status") == RUNNING:
        state = RUNNING if writer_alive(summary) else "interrupted"
        held = _pairs_held(root / "results", summary.get("mode"), namespace)
        return RunStatus(state, summary.get("mode"),
                         held if held is not None else _int(summary.get("frames_processed")),
                         _int(summary.get("pairs_in_input")),
                         dict(summary.get("dropped_pairs") or {}))
    if summary is not None:
        state = str(summary.get("status", "complete"))
        pairs_in = summary.get("pairs_in_input", summary.get("pairs_read"))
        error = summary.get("error") if state == "failed" else None
        return RunStatus(state, summary.get("mode"), _int(summary.get("frames_processed")),
                         _int(pairs_in), dict(summary.get("dropped_pairs") or {}), error)
    if failure is None and job is None:
        return RunStatus("unknown")
    mode = (failure or {}).get("mode") or (job or {}).get("mode")
    pairs_in = _int((failure or {}).get("pairs_in_input", (job or {}).get("pairs_in_input")))
    held = _pairs_held(root / "results", mode, namespace)
    if failure is not None:
        return RunStatus("failed", mode, held, pairs_in, error=str(failure.get("error")))
    return RunStatus("unfinished", mode, held, pairs_in)


def _pairs_held(bag: Path, mode: str | None, namespace: str) -> int | None:
    from stereo_dic.errors import StereoDicError
    from stereo_dic.ros.bag import bag_topics
    rel = topics.REL_LEFT_TRACK if mode == "2d" else topics.REL_POINTS
    try:
        return bag_topics(bag).get(topics.absolute(rel, namespace), ("", 0))[1]
    except StereoDicError:
        return None


def _read(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text(encoding="utf8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _int(value: Any) -> int | None:
    return int(value) if isinstance(value, int | float) and not isinstance(value, bool) else None
