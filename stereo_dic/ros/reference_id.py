"""Which reference the outputs belong to: the reference id and its changes. ROS-free.

Within a test the reference changes only when the operator asks for it. When it changes anyway
(the saved state of a restarted node is gone or does not fit, the reference pair could not be
matched again, the left grid changed), every later output must say so: the stereo node
publishes the id on the latched ``dic/reference_id`` and puts it into every pair's status
(docs/live.md, "Which reference a result belongs to"). ``ReferenceLedger`` keeps the id in
use, the one before it, and why it changed; the node renders that on /diagnostics: ERROR for a
reference lost, WARN for the operator's own reset.

The id is a digest of what defines the reference (its stamp, the left reference image, the
grid and the seeds): a stereo node that resumes the saved reference computes the same id
again, one that takes another reference gets another id.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

OK, WARN, ERROR = "ok", "warn", "error"


def reference_id(stamp_ns: int, left_image: np.ndarray, left_px: np.ndarray,
                 right_px: np.ndarray, valid: np.ndarray) -> str:
    """``<stamp ns>-<8 hex digits>``: readable, and unique for the reference's content."""
    h = hashlib.sha256(str(int(stamp_ns)).encode())
    for a in (left_image, np.asarray(left_px, np.float64), np.asarray(right_px, np.float64),
              np.asarray(valid, bool)):
        h.update(np.ascontiguousarray(a).tobytes())
    return f"{int(stamp_ns)}-{h.hexdigest()[:8]}"


@dataclass
class ReferenceLedger:
    """The reference in use and the story of its changes."""

    current: str = ""
    previous: str = ""
    cause: str = ""
    level: str = OK
    changes: int = 0
    _lost: bool = False  # a reference was lost and no new one is in use yet

    def lost(self, cause: str, *, operator: bool = False) -> None:
        """The reference in use (or the test's saved one) cannot be kept: ``cause``.
        ``operator``: the operator asked for a new reference (a WARN, not an ERROR)."""
        self.cause, self.level, self._lost = cause, WARN if operator else ERROR, True

    def adopt(self, new_id: str) -> bool:
        """``new_id`` is the reference of the outputs from now on; True when that is a change
        of reference a consumer must be told of (not the first one, not the same again)."""
        if new_id == self.current:
            self._lost = False
            return False
        changed = bool(self.current) or self._lost
        if changed:
            self.previous = self.current
            self.changes += 1
            if not self._lost:  # replaced without a known cause: never silently
                self.cause, self.level = "the reference was replaced", ERROR
        self.current, self._lost = new_id, False
        return changed

    @property
    def waiting(self) -> bool:
        """Lost, and no new reference yet."""
        return self._lost

    def message(self) -> str:
        if self._lost:
            was = f"reference {self.current}" if self.current else "the test's reference"
            return f"{was} cannot be kept ({self.cause}); a new reference is taken"
        if not self.current:
            return "no reference yet"
        if not self.changes:
            return f"reference {self.current}"
        was = self.previous or "the test's reference"
        return (f"reference {self.current} replaces {was} ({self.cause}): later outputs are "
                "relative to the new reference")

    def values(self) -> dict:
        return {"reference_id": self.current, "previous_reference_id": self.previous,
                "reference_changes": self.changes, "cause": self.cause}
