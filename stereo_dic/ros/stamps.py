"""Camera stamps that go back or jump: a clock event, never a new test. ROS-free.

A camera's stamps normally grow by about one frame period per image. Three things break that,
and each is handled without touching the test's reference (docs/live.md, "Clock events"):

- a **single implausible stamp** (0, or far from the stream: a stray message, a driver's
  glitch): refused and counted (``refused["zero"]``, ``refused["far"]``);
- a **single stamp out of order** (at or up to ``far_s`` before the last one): refused and
  counted (``refused["out_of_order"]``); an image is never tracked twice;
- a **camera whose clock restarted** (a camera power-cycled, a bag played again: its stamps
  jump back, or forward, by more than ``far_s`` and then go on consistently): after
  ``confirm`` consistent images the camera is **re-synchronised**: an offset is applied from
  then on, so that its stamps continue the stream (``stamp_ns = raw + offset_ns``), paired
  with the other camera's as before. The images before the confirmation are refused (counted
  as ``far``); ``resyncs`` counts the events.

The stream's clock ("stream stamps") is what the pairing, the schedule and the published
results use; each camera's own stamps ("raw stamps") are what its images, its tracker and its
tracks carry. The stereo node maps one to the other (``StampMap``).

Where the restarted camera's stamps land: predicted from the stream's stamp rate and the
image's arrival time (live), or one frame period per image since the last accepted one
(offline, where nothing is lost), then snapped onto the other camera's stamp grid (its last
stamp plus whole periods), so that pairs form again exactly as before.
"""
from __future__ import annotations

import itertools
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass

NS_PER_S = 1_000_000_000
FAR_S = 1.0  # a stamp this far back of the stream (or forward, beyond FORWARD_*) is far
FORWARD_SLACK_S = 10.0  # live: a stamp may run this far ahead of what the wall clock allows
FORWARD_RATE_MAX = 20.0  # live: stream seconds per wall second at most (a bag played fast)
OFFLINE_FORWARD_S = 86_400.0  # offline (no wall clock): the largest plausible gap
CONFIRM = 3  # consistent images that make a jump a clock restart
HISTORY = 20  # accepted images kept for the period and rate estimates


REASONS = {"zero": "stamp 0", "out_of_order": "out of order", "far": "far from the stream"}


@dataclass(frozen=True)
class Verdict:
    """What to do with one image: ``accepted`` with its stream stamp ``stamp_ns``, or refused
    for ``reason`` (``zero``, ``out_of_order``, ``far``); ``resynced``: this image
    re-synchronised the camera (its clock restarted)."""

    accepted: bool
    stamp_ns: int
    reason: str = ""
    resynced: bool = False


@dataclass(frozen=True)
class _Seen:
    stamp_ns: int  # stream stamp
    arrival_s: float | None


class StampGuard:
    """One camera's stamps checked against its stream (one per camera)."""

    def __init__(self, name: str, *, far_s: float = FAR_S, confirm: int = CONFIRM) -> None:
        self.name = name
        self.far_ns = round(far_s * NS_PER_S)
        self.confirm = int(confirm)
        self.offset_ns = 0
        self.refused: Counter[str] = Counter()
        self.resyncs = 0
        self.history: deque[_Seen] = deque(maxlen=HISTORY)
        self._candidates: list[tuple[int, float | None]] = []  # (raw, arrival) of a new clock

    @property
    def last_ns(self) -> int | None:
        return self.history[-1].stamp_ns if self.history else None

    def check(self, raw_ns: int, arrival_s: float | None = None,
              partner: StampGuard | None = None) -> Verdict:
        """Judge the image stamped ``raw_ns`` that arrived at ``arrival_s`` (monotonic
        seconds; None offline). ``partner``: the other camera's guard (to snap a
        re-synchronised camera onto its stamps)."""
        raw_ns = int(raw_ns)
        if raw_ns <= 0:
            return self._refuse("zero", raw_ns)
        last = self.history[-1] if self.history else None
        stamp = raw_ns + self.offset_ns
        if last is None or 0 < stamp - last.stamp_ns <= self._forward_ns(last, arrival_s):
            return self._accept(stamp, arrival_s)
        if last.stamp_ns - self.far_ns < stamp <= last.stamp_ns:
            return self._refuse("out_of_order", stamp)
        return self._candidate(raw_ns, arrival_s, partner)

    def _forward_ns(self, last: _Seen, arrival_s: float | None) -> float:
        """How far ahead of the last stamp the next may plausibly be."""
        if arrival_s is None or last.arrival_s is None:
            return OFFLINE_FORWARD_S * NS_PER_S
        wall = max(0.0, arrival_s - last.arrival_s)
        return (FORWARD_SLACK_S + FORWARD_RATE_MAX * wall) * NS_PER_S

    def _accept(self, stamp: int, arrival_s: float | None, *, resynced: bool = False) -> Verdict:
        self._candidates.clear()  # a jump that the stream did not follow was a stray
        self.history.append(_Seen(stamp, arrival_s))
        return Verdict(True, stamp, resynced=resynced)

    def _refuse(self, reason: str, stamp: int) -> Verdict:
        self.refused[reason] += 1
        return Verdict(False, stamp, reason)

    def _candidate(self, raw_ns: int, arrival_s: float | None,
                   partner: StampGuard | None) -> Verdict:
        """A stamp far from the stream: a stray, or the first images of a restarted clock."""
        if self._candidates:
            prev_raw, prev_arrival = self._candidates[-1]
            step = raw_ns - prev_raw
            if not 0 < step <= self._forward_ns(_Seen(prev_raw, prev_arrival), arrival_s):
                self._candidates.clear()  # not a continuing clock: start over from this one
        self._candidates.append((raw_ns, arrival_s))
        if len(self._candidates) < self.confirm:
            return self._refuse("far", raw_ns + self.offset_ns)
        if len(self.history) < self.confirm:  # what came before was the stray (the first
            self.history.clear()  # image of the stream): this clock is the stream's, as it is
            return self._accept(raw_ns + self.offset_ns, arrival_s)
        target = self._resync_target(arrival_s, partner)
        self.offset_ns = target - raw_ns
        self.resyncs += 1
        return self._accept(target, arrival_s, resynced=True)

    def _resync_target(self, arrival_s: float | None, partner: StampGuard | None) -> int:
        """The stream stamp of the image that confirmed a clock restart."""
        period = self.period_ns() or (partner.period_ns() if partner else None) or NS_PER_S
        last = self.history[-1]
        seen = [last] + ([partner.history[-1]] if partner and partner.history else [])
        rate = self.rate() or (partner.rate() if partner else None)
        if arrival_s is not None and rate and all(s.arrival_s is not None for s in seen):
            newest = max(seen, key=lambda s: s.arrival_s)  # the least extrapolation
            predicted = newest.stamp_ns + (arrival_s - newest.arrival_s) * rate
        else:  # offline: nothing is lost, one period per image since the last accepted one
            predicted = last.stamp_ns + period * len(self._candidates)
        grid = partner.history[-1].stamp_ns if partner and partner.history else last.stamp_ns
        grid_period = (partner.period_ns() if partner else None) or period
        return int(grid + round((predicted - grid) / grid_period) * grid_period)

    def period_ns(self) -> int | None:
        """The median stamp step of the recent images (None with fewer than two)."""
        stamps = [s.stamp_ns for s in self.history]
        steps = sorted(b - a for a, b in itertools.pairwise(stamps))
        return steps[len(steps) // 2] if steps else None

    def rate(self) -> float | None:
        """Stream nanoseconds per wall second over the recent images (live), else None."""
        if len(self.history) < 2 or self.history[0].arrival_s is None:
            return None
        first, last = self.history[0], self.history[-1]
        wall = last.arrival_s - first.arrival_s
        return (last.stamp_ns - first.stamp_ns) / wall if wall > 0 else None


class StampMap:
    """Stream stamp <-> a camera's raw stamp for its recent images (identity for the others:
    a camera whose clock never restarted has offset 0)."""

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self._raw: OrderedDict[int, int] = OrderedDict()  # stream -> raw
        self._stream: OrderedDict[int, int] = OrderedDict()  # raw -> stream

    def add(self, stream_ns: int, raw_ns: int) -> None:
        if stream_ns == raw_ns and not self._raw:
            return  # nothing to map yet
        for table, key, value in ((self._raw, stream_ns, raw_ns),
                                  (self._stream, raw_ns, stream_ns)):
            table[key] = value
            table.move_to_end(key)
            while len(table) > self.size:
                table.popitem(last=False)

    def raw(self, stream_ns: int) -> int:
        return self._raw.get(stream_ns, stream_ns)

    def stream(self, raw_ns: int) -> int:
        return self._stream.get(raw_ns, raw_ns)
