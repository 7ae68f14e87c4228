"""Stereo pair synchronisation with message_filters semantics, free of ROS.

``PairSynchronizer`` works on (stamp_ns, payload) items, which is what bag iteration has;
``StereoSynchronizer`` wraps it for anything with ``header.stamp`` (rclpy messages).

- Exact mode (``slop_s == 0``), as message_filters' TimeSynchronizer: a left and a right item
  with the same stamp form a pair as soon as both are there, in any arrival order; when a pair
  is emitted every older incomplete item is dropped; at most ``queue_size`` stamps wait.
- Approximate mode (``slop_s > 0``), like ApproximateTimeSynchronizer for two streams (each
  assumed in stamp order): a pair is emitted when the two items are within the slop and each is
  the other's closest candidate, and no later arrival can be closer (that needs the next item of
  the other stream, or an exact stamp match, or ``flush()`` at the end of a stream). An item is
  never used twice; items that cannot be paired any more are dropped and counted.
- Automatic window (``slop_s < 0``, the default of the nodes' ``sync_slop``: ``AUTO_SLOP``):
  approximate mode whose slop is ``AUTO_WINDOW_FRACTION`` of the frame period measured from
  the stamps themselves (``StreamTiming``), so free-running cameras pair by nearest stamp
  with no setting; equal stamps (a hardware trigger) pair at once as in exact mode. Like
  message_filters' inter-message lower bound, a pair closer than a quarter of the period is
  decided without waiting for the next frame (the next frame of a camera is at least half a
  period away).

``StreamTiming`` also measures the stamp offset of the pairs (shown on /diagnostics by the
stereo node), flags a pair whose offset exceeds ``TIMING_OFFSET_FRACTION`` of the frame period
(``timing_offset_warning``: the right image then shows the specimen that much of a frame's
motion later than the left, which the rig-health checks would otherwise take for a moved
camera) and says why no pair forms (``PairSynchronizer.no_pair_reason``). ``pair_stamps`` is
the same rule over two complete stamp lists (what ``process`` uses to account for every pair).
"""
from __future__ import annotations

import bisect
import statistics
import threading
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from stereo_dic.errors import InputError
from stereo_dic.ros.image import stamp_to_ns


class Stamped(NamedTuple):
    stamp_ns: int
    payload: Any


PairCallback = Callable[[Stamped, Stamped], None]

#: ``sync_slop`` / ``slop_s`` value asking for the window derived from the stream (any < 0)
AUTO_SLOP = -1.0
#: the automatic window: this fraction of the measured frame period (nearest stamps of two
#: cameras at the same rate are never farther apart)
AUTO_WINDOW_FRACTION = 0.5
#: the automatic window before two stamps of a camera gave its period (end of a 1-pair input)
AUTO_FALLBACK_WINDOW_NS = 50_000_000
#: a pair is flagged ``timing_offset`` when its stamps differ by more than this fraction of
#: the frame period
TIMING_OFFSET_FRACTION = 0.1
#: items seen on both cameras since the last pair before ``no_pair_reason`` speaks
STALL_ITEMS = 3
#: the ``sync_slop`` parameter's description (stereo and calibration nodes)
SYNC_SLOP_TEXT = ("largest stamp difference (s) of a left/right pair; 0 = equal stamps only "
                  "(a hardware trigger); negative (-1, the default) = auto: half the frame "
                  "period measured from the stamps, nearest stamps paired (free-running "
                  "cameras; docs/ros-plumbing.md)")


def timing_offset_warning(offset_ns: int, period_ns: int | None) -> str | None:
    """``timing_offset: ...`` for a pair whose right stamp lies more than
    ``TIMING_OFFSET_FRACTION`` of the frame period from its left stamp, else None."""
    if period_ns is None or abs(offset_ns) <= TIMING_OFFSET_FRACTION * period_ns:
        return None
    return (f"timing_offset: right image {offset_ns / 1e6:+.1f} ms from the left "
            f"({100 * abs(offset_ns) / period_ns:.0f} % of the {period_ns / 1e6:.1f} ms frame "
            "period): the cameras saw the specimen at different times (free-running cameras, "
            "which a hardware trigger avoids)")


class StreamTiming:
    """Frame period and left-right stamp offsets of two streams, from the stamps alone."""

    def __init__(self, keep: int = 32) -> None:
        self.recent: tuple[deque[int], deque[int]] = (deque(maxlen=keep), deque(maxlen=keep))
        self.offsets: deque[int] = deque(maxlen=100)  # right - left of the recent pairs (ns)
        self.since_pair = [0, 0]  # items seen per camera since the last pair

    def seen(self, side: int, stamp_ns: int) -> None:
        self.recent[side].append(stamp_ns)
        self.since_pair[side] += 1

    def paired(self, left_ns: int, right_ns: int) -> None:
        self.offsets.append(right_ns - left_ns)
        self.since_pair = [0, 0]

    @property
    def period_ns(self) -> int | None:
        """Median interval between consecutive stamps of either camera (None before two)."""
        steps = [int(d) for q in self.recent for d in np.diff(sorted(q)) if d > 0]
        return round(statistics.median(steps)) if steps else None

    def nearest_offsets_ns(self) -> list[int]:
        """Per recent left stamp, the signed offset of the nearest recent right stamp."""
        right = sorted(self.recent[1])
        out = []
        for stamp in self.recent[0]:
            i = bisect.bisect_left(right, stamp)
            near = [right[j] for j in (i - 1, i) if 0 <= j < len(right)]
            if near:
                out.append(min(near, key=lambda r: abs(r - stamp)) - stamp)
        return out

    def values(self) -> dict[str, float]:
        """The offsets of the recent pairs (ms), for /diagnostics."""
        period = self.period_ns
        out = {"frame_period_ms": period / 1e6 if period else float("nan")}
        if self.offsets:
            ms = [o / 1e6 for o in self.offsets]
            out.update(stamp_offset_ms_last=ms[-1], stamp_offset_ms_median=statistics.median(ms),
                       stamp_offset_ms_max=max(ms, key=abs))
        return out


class PairSynchronizer:
    """Pairs left/right (stamp_ns, payload) items; calls ``callback(left, right)`` per pair."""

    def __init__(self, callback: PairCallback, *, slop_s: float = 0.0,
                 queue_size: int = 10) -> None:
        if queue_size < 1:
            raise InputError(f"sync needs queue_size >= 1, got {queue_size}")
        self._callback = callback
        self.auto = slop_s < 0
        self.slop_ns = 0 if self.auto else round(slop_s * 1e9)
        self.queue_size = int(queue_size)
        self.pairs = 0
        self.dropped_left = 0
        self.dropped_right = 0
        self.timing = StreamTiming()
        self._last_pair_ns: int | None = None
        # approximate mode: per side a list of Stamped sorted by stamp
        self._queues: tuple[list[Stamped], list[Stamped]] = ([], [])
        # exact mode: stamp -> [left, right]
        self._exact: dict[int, list[Stamped | None]] = {}
        # subscriptions of a multi-threaded executor may call in at the same time; the
        # callback runs under the lock, so pairs come out in order
        self._lock = threading.RLock()

    @property
    def exact(self) -> bool:
        return not self.auto and self.slop_ns == 0

    @property
    def slop_s(self) -> float:
        """What was asked for: the slop in seconds, or ``AUTO_SLOP``."""
        return AUTO_SLOP if self.auto else self.slop_ns / 1e9

    @property
    def period_ns(self) -> int | None:
        with self._lock:  # the stereo node's worker thread asks while images arrive
            return self.timing.period_ns

    def window_ns(self, *, final: bool = False) -> int | None:
        """The largest stamp difference of a pair now (auto: None while the period is
        unknown, unless ``final``)."""
        if not self.auto:
            return self.slop_ns
        period = self.period_ns
        if period is None:
            return AUTO_FALLBACK_WINDOW_NS if final else None
        return round(AUTO_WINDOW_FRACTION * period)

    def timing_warning(self, left_ns: int, right_ns: int) -> str | None:
        return timing_offset_warning(right_ns - left_ns, self.period_ns)

    def add_left(self, stamp_ns: int, payload: Any) -> None:
        with self._lock:
            self._add(0, Stamped(int(stamp_ns), payload))

    def add_right(self, stamp_ns: int, payload: Any) -> None:
        with self._lock:
            self._add(1, Stamped(int(stamp_ns), payload))

    def pending(self) -> tuple[int, int]:
        """Items waiting on (left, right)."""
        if self.exact:
            return (sum(v[0] is not None for v in self._exact.values()),
                    sum(v[1] is not None for v in self._exact.values()))
        return len(self._queues[0]), len(self._queues[1])

    def flush(self) -> None:
        """End of streams: emit what can still pair, drop the rest."""
        with self._lock:
            if not self.exact:
                self._match(final=True)
            for side, queue in enumerate(self._queues):
                self._drop(side, len(queue))
                queue.clear()
            for item in self._exact.values():
                self._count_incomplete(item)
            self._exact.clear()

    def values(self) -> dict[str, Any]:
        """The pairing window and the stamp offsets, for /diagnostics."""
        with self._lock:
            return self._values()

    def _values(self) -> dict[str, Any]:
        window = self.window_ns()
        return {"sync_window_ms": window / 1e6 if window is not None else float("nan"),
                "sync_window_from": self._window_source(), **self.timing.values(),
                "unpaired_left": self.dropped_left, "unpaired_right": self.dropped_right}

    def _window_source(self) -> str:
        if self.auto:
            return f"auto ({AUTO_WINDOW_FRACTION:g} x the frame period)"
        return "sync_slop (exact stamps)" if self.exact else "sync_slop"

    def no_pair_reason(self) -> str | None:
        """Why images arrive on both cameras but no pair forms (None while pairs form)."""
        with self._lock:
            return self._no_pair_reason()

    def _no_pair_reason(self) -> str | None:
        if min(self.timing.since_pair) < STALL_ITEMS:
            return None
        offsets = self.timing.nearest_offsets_ns()
        if not offsets:
            return None
        near = sorted(abs(o) for o in offsets)
        seen = (f"{near[0] / 1e6:.1f}-{near[-1] / 1e6:.1f} ms" if near[-1] > near[0]
                else f"{near[0] / 1e6:.1f} ms")
        window = self.window_ns(final=True)
        text = (f"no_pair: left and right images arrive but no pair forms: the nearest stamps "
                f"of the two cameras are {seen} apart, the pairing window is "
                f"{window / 1e6:g} ms ({self._window_source()}): ")
        if not self.auto:
            need = 1.5 * near[-1] / 1e9
            return text + (f"set sync_slop to {AUTO_SLOP:g} (auto) or to at least "
                           f"{need:.3g} s")
        return text + ("the cameras' clocks differ by more than half a frame period: "
                       "synchronise them (PTP/NTP, or a hardware trigger), or set sync_slop "
                       f"to at least {1.5 * near[-1] / 1e9:.3g} s")

    # -- internals ------------------------------------------------------------------------
    def _drop(self, side: int, n: int = 1) -> None:
        if side == 0:
            self.dropped_left += n
        else:
            self.dropped_right += n

    def _emit(self, left: Stamped, right: Stamped) -> None:
        self.pairs += 1
        self._last_pair_ns = max(left.stamp_ns, right.stamp_ns)
        self.timing.paired(left.stamp_ns, right.stamp_ns)
        self._callback(left, right)

    def _add(self, side: int, item: Stamped) -> None:
        self.timing.seen(side, item.stamp_ns)
        if self._last_pair_ns is not None and item.stamp_ns <= self._last_pair_ns:
            self._drop(side)  # older than (or reusing the stamp of) a pair already emitted
            return
        if self.exact:
            self._add_exact(side, item)
        else:
            queue = self._queues[side]
            bisect.insort(queue, item, key=lambda s: s.stamp_ns)
            if len(queue) > self.queue_size:
                del queue[0]
                self._drop(side)
            self._match(final=False)

    def _count_incomplete(self, slot: list[Stamped | None]) -> None:
        for side in (0, 1):
            if slot[side] is not None:
                self._drop(side)

    def _add_exact(self, side: int, item: Stamped) -> None:
        slot = self._exact.setdefault(item.stamp_ns, [None, None])
        if slot[side] is not None:
            self._drop(side)  # a second item with the same stamp on one side: keep the first
            return
        slot[side] = item
        if slot[0] is not None and slot[1] is not None:
            del self._exact[item.stamp_ns]
            for stamp in [s for s in self._exact if s < item.stamp_ns]:
                self._count_incomplete(self._exact.pop(stamp))
            self._emit(slot[0], slot[1])
        elif len(self._exact) > self.queue_size:
            self._count_incomplete(self._exact.pop(min(self._exact)))

    def _match(self, *, final: bool) -> None:
        left, right = self._queues
        while left and right:
            older = 0 if left[0].stamp_ns <= right[0].stamp_ns else 1
            a, others = self._queues[older][0], self._queues[older]
            b = self._queues[1 - older][0]  # a's closest candidate: streams are in stamp order
            gap = b.stamp_ns - a.stamp_ns
            window = 0 if gap == 0 else self.window_ns(final=final)
            if window is None:
                return  # auto: the frame period is not known yet
            if gap > window:
                others.pop(0)  # every present and future partner of a is even further away
                self._drop(older)
                continue
            # b's closest candidate on a's side (ties go to the older item)
            best = min(others, key=lambda s: abs(s.stamp_ns - b.stamp_ns))
            if best is not a:
                others.pop(0)  # b prefers a later item; a has nobody else
                self._drop(older)
                continue
            if not (gap == 0 or final or others[-1].stamp_ns >= b.stamp_ns
                    or self._closer_than_any_later(gap)):
                return  # a later item on a's side might still be closer to b
            others.pop(0)
            self._queues[1 - older].pop(0)
            pair = (a, b) if older == 0 else (b, a)
            self._emit(*pair)
            for side, queue in enumerate(self._queues):  # e.g. a repeated stamp still queued
                while queue and queue[0].stamp_ns <= self._last_pair_ns:
                    queue.pop(0)
                    self._drop(side)

    def _closer_than_any_later(self, gap: int) -> bool:
        """Auto: the next frame of a camera comes at least half a period later, so a pair
        closer than a quarter period cannot be beaten (message_filters' inter-message lower
        bound)."""
        period = self.period_ns if self.auto else None
        return period is not None and 4 * gap < period


def pair_stamps(left: Sequence[int], right: Sequence[int], slop_s: float,
                queue_size: int = 30) -> list[tuple[int, int]]:
    """The (left, right) stamp pairs ``PairSynchronizer`` forms from two complete streams
    delivered in stamp order (left first on equal stamps) and flushed: the pairing rule of
    the live graph applied to a finished input."""
    pairs: list[tuple[int, int]] = []
    sync = PairSynchronizer(lambda a, b: pairs.append((a.stamp_ns, b.stamp_ns)),
                            slop_s=slop_s, queue_size=queue_size)
    events = sorted([(int(s), 0) for s in left] + [(int(s), 1) for s in right])
    for stamp, side in events:
        (sync.add_left if side == 0 else sync.add_right)(stamp, None)
    sync.flush()
    return pairs


class StereoSynchronizer:
    """Pairs left/right messages by ``header.stamp``; calls ``callback(left_msg, right_msg)``."""

    def __init__(self, callback: Callable[[Any, Any], None], *, slop_s: float = 0.0,
                 queue_size: int = 10) -> None:
        self._core = PairSynchronizer(lambda lft, rgt: callback(lft.payload, rgt.payload),
                                      slop_s=slop_s, queue_size=queue_size)

    def add_left(self, msg: Any) -> None:
        self._core.add_left(stamp_to_ns(msg.header.stamp), msg)

    def add_right(self, msg: Any) -> None:
        self._core.add_right(stamp_to_ns(msg.header.stamp), msg)

    def flush(self) -> None:
        self._core.flush()

    def pending(self) -> tuple[int, int]:
        return self._core.pending()

    @property
    def pairs(self) -> int:
        return self._core.pairs

    @property
    def core(self) -> PairSynchronizer:
        """The stamp pairing itself (window, offsets, ``no_pair_reason``)."""
        return self._core

    @property
    def dropped_left(self) -> int:
        return self._core.dropped_left

    @property
    def dropped_right(self) -> int:
        return self._core.dropped_right


# ---------------------------------------------------------------- streams that stop

#: a camera whose images lag the other's by more than this (s) is reported stale
STALE_TIMEOUT_S = 2.0


class StaleWatch:
    """Notices a camera that stopped while the others go on (or all of them, given a clock).

    ``seen(name, stamp_ns)`` per message. ``stale(now_ns)`` lists one warning per stream whose
    newest stamp lags the newest stamp of any other stream by more than ``timeout_s`` - that
    needs no clock, so it works the same on a bag and live - and, when ``now_ns`` is given,
    per stream silent for more than ``timeout_s`` of that clock.
    """

    def __init__(self, names: tuple[str, ...], *, timeout_s: float = STALE_TIMEOUT_S) -> None:
        if timeout_s <= 0:
            raise InputError(f"stale timeout must be positive, got {timeout_s}")
        self.names = tuple(names)
        self.timeout_ns = round(timeout_s * 1e9)
        self.last: dict[str, int] = {}
        self.first: dict[str, int] = {}

    def seen(self, name: str, stamp_ns: int) -> None:
        stamp_ns = int(stamp_ns)
        self.first.setdefault(name, stamp_ns)
        self.last[name] = max(stamp_ns, self.last.get(name, stamp_ns))

    def stale(self, now_ns: int | None = None) -> list[str]:
        if not self.last:
            return []
        newest = max(self.last.values())
        out = []
        for name in self.names:
            last = self.last.get(name)
            if last is None:
                span = newest - min(self.first.values())
                if span > self.timeout_ns:
                    out.append(f"{name}_stale: no {name} image received while the others "
                               f"have sent for {span / 1e9:.1f} s")
                continue
            lag = max(newest - last, (now_ns - last) if now_ns is not None else 0)
            if lag > self.timeout_ns:
                out.append(f"{name}_stale: no {name} image for {lag / 1e9:.1f} s (check the "
                           "camera and its cable)")
        return out
