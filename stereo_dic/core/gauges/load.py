"""The testing machine's load, paired to the stereo pairs by stamp.

The machine stamps its samples with its own clock; ``offset_s`` is that clock minus the
cameras' (a sample stamped t_m belongs to the camera time t_m - offset_s). A pair at camera
stamp t takes the load linearly interpolated between the two samples around t + offset_s.
A pair waits until a sample after it has arrived (samples come in at 10-1000 Hz, pairs
are published well after their stamp); a pair that has no such sample within ``wait_s`` of
stream time (the newest sample or pair is that much later), or that lies before the first
sample or in a gap longer than ``max_gap_s``, is given out with NaN and the reason.
Engineering stress = load / cross-section (``area_m2``; 0 = not given: NaN).
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any

MAX_SAMPLES = 200_000  # ~30 min at 100 Hz; older samples are forgotten


@dataclass
class PairedLoad:
    """The load at one pair: ``force`` (N), ``stress`` (Pa), NaN with ``reason`` if none."""

    stamp_ns: int
    force: float
    stress: float
    reason: str = ""
    payload: Any = None  # what the caller gave with the pair (its gauge values)


class LoadPairer:
    """Load samples in, pairs in; pairs with their load out, in stamp order."""

    def __init__(self, *, offset_s: float = 0.0, area_m2: float = 0.0, wait_s: float = 1.0,
                 max_gap_s: float = 0.5) -> None:
        self.configure(offset_s=offset_s, area_m2=area_m2, wait_s=wait_s, max_gap_s=max_gap_s)
        self._t: list[int] = []  # sorted machine stamps (lists: bisect needs O(1) indexing)
        self._f: list[float] = []
        self._pending: list[tuple[int, Any]] = []
        self.samples = 0
        self.refused = 0

    def configure(self, *, offset_s: float, area_m2: float, wait_s: float,
                  max_gap_s: float) -> None:
        """New settings from the next pair on; the samples received are kept."""
        self.offset_ns = int(round(offset_s * 1e9))
        self.area_m2 = area_m2
        self.wait_ns = int(wait_s * 1e9)
        self.max_gap_ns = int(max_gap_s * 1e9)

    @property
    def active(self) -> bool:
        return self.samples > 0

    def add_sample(self, stamp_ns: int, force: float) -> list[PairedLoad]:
        """A machine sample; returns the pairs it completes. Out-of-order or non-finite
        samples are refused (counted)."""
        if not math.isfinite(force) or (self._t and stamp_ns <= self._t[-1]):
            self.refused += 1
            return []
        self._t.append(int(stamp_ns))
        self._f.append(float(force))
        if len(self._t) > MAX_SAMPLES:
            del self._t[: MAX_SAMPLES // 2], self._f[: MAX_SAMPLES // 2]
        self.samples += 1
        return self._ready(int(stamp_ns) - self.offset_ns)

    def add_pair(self, stamp_ns: int, payload: Any = None) -> list[PairedLoad]:
        """A pair's values; returns the pairs now ready (this one, if a later sample is in)."""
        bisect.insort(self._pending, (int(stamp_ns), payload), key=lambda p: p[0])
        return self._ready(int(stamp_ns))

    def flush(self) -> list[PairedLoad]:
        """Every waiting pair with the load known now (the end of a run)."""
        out = [self._paired(t, p) for t, p in self._pending]
        self._pending = []
        return out

    def _ready(self, now_camera_ns: int) -> list[PairedLoad]:
        """Pairs whose load is known, or that waited ``wait_s`` of stream time."""
        newest = self._t[-1] - self.offset_ns if self._t else None
        out = []
        while self._pending:
            t, payload = self._pending[0]
            bracketed = newest is not None and newest >= t
            timed_out = now_camera_ns - t > self.wait_ns
            if not (bracketed or timed_out):
                break
            self._pending.pop(0)
            out.append(self._paired(t, payload))
        return out

    def _paired(self, t: int, payload: Any) -> PairedLoad:
        force, reason = self.force_at(t)
        stress = force / self.area_m2 if self.area_m2 > 0 else math.nan
        return PairedLoad(t, force, stress, reason, payload)

    def force_at(self, camera_ns: int) -> tuple[float, str]:
        """(force, '') interpolated at a camera stamp, or (NaN, why not)."""
        if not self._t:
            return math.nan, "no load sample received"
        tm = camera_ns + self.offset_ns
        i = bisect.bisect_left(self._t, tm)
        if i < len(self._t) and self._t[i] == tm:
            return self._f[i], ""
        if i == 0:
            return math.nan, "the pair is older than the first load sample kept"
        if i == len(self._t):
            return math.nan, "no load sample after the pair (the machine stopped sending?)"
        t0, t1 = self._t[i - 1], self._t[i]
        if t1 - t0 > self.max_gap_ns:
            return math.nan, f"a {1e-9 * (t1 - t0):.2f} s gap in the load samples"
        w = (tm - t0) / (t1 - t0)
        return self._f[i - 1] + w * (self._f[i] - self._f[i - 1]), ""
