"""Which stereo pairs the live graph tracks, so that both cameras track the same stamps.

Each camera's tracker is its own process and may fall behind: if each took the newest image it
could, the two would soon track different stamps and no pair would form. So the stereo node,
which sees both image streams, decides: it pairs the images by stamp (``PairSynchronizer``) and
asks each camera's trackers for one image at a time (``PairScheduler.requests``). A pair is
processed when both cameras' tracks are in (``track``). ROS-free: stamps in, stamps out.

Two regimes:

- **Catching up**, from the reference pair on: the pairs that arrive while the reference is set
  up (the left grid, then the stereo match: seconds) wait, and each camera, once its trackers
  are ready, is asked for them oldest first, so the start of a test is not lost. It ends when
  the backlog is worked off, or as soon as it is clear that the graph cannot catch up: over
  ``CATCH_UP_CHECK_S`` of stream with both cameras ready the pairs still to track, and those
  lost on the way (not tracked: gone from a tracker's images), grew by more than
  ``CATCH_UP_SLACK``, or pairs fall out of ``max_lag_s``. The window starts again
  after each camera's reference frame's track: that one includes the tracker's set-up (the
  seeds, the reference's interpolation), which says nothing about the rate it tracks at;
  and when a restarted tracker rejoins. No window is judged while a camera's request waits
  for more than ``STALLED_FACTOR`` of its track times (a tracker down has no rate). Giving up
  is said in ``notes``.
- **Live**: a free camera is first asked for a pair the other camera has started, else for
  the oldest pair that may still wait, but never more than one pair ahead of the other
  camera. Both cameras thus track the same pairs, and latency stays bounded when the graph is
  too slow. While the graph keeps up on average (each camera's median track time, or its
  mean over the last ``KEEP_UP_TRACKS``, below the mean interval between the last pairs, by
  the wall clock), the pairs nobody has started
  may wait up to ``LIVE_WAIT_S`` of stream: a moment's slowness (another node's burst of
  work on the same cores), or the images a restarted tracker announces at once when the
  stereo node has found it, are worked off instead of costing pairs. Otherwise only the
  newest waits, so a graph that is too slow keeps its latency at about one pair.

What is dropped, always whole pairs, and counted by cause:

- ``busy``: live, a pair no camera has started when newer pairs arrive while a camera is
  still working, beyond the pairs that may wait (the graph is behind; the newest pairs are
  the ones worth tracking);
- ``lag``: a pair some camera has not started ``max_lag_s`` after a newer pair's stamp, or
  that only one camera had started when catching up was given up;
- ``timeout``: a pair whose requested track has not come within the time limit after the
  request, by the wall clock (``expire``) or by the stream's own stamps (the stream went on
  for longer; deterministic on a bag): a track lost on the way, a tracker restarted; the
  camera is asked for the next pair. The limit follows what the graph measures
  (``timeout_s = 0``, the default): ``AUTO_FACTOR`` times the slowest of the camera's last
  ``TRACK_TIMES`` request-to-track times, at least ``AUTO_FLOOR_S``, and
  ``reference_timeout_s`` until three are measured (answers that could not be tracked are
  not timed: they come at once); so a slow pair (5 Mpx on a busy machine)
  is finished rather than given up, and only a track that is really lost costs the limit. A
  positive ``timeout_s`` is a fixed limit. A restarted tracker announces itself by tracking the
  reference frame again; its request in flight is then sent again at once (``rejoined``);
- ``not_tracked`` (counted by the stereo node): a tracker answered that it could not track the
  image (it never arrived, or was refused);
- ``unpaired``: an image whose partner never came (counted by the synchronizer).

Offline (every message delivered in order, work done at once) nothing is ever dropped: each
pair is complete before the next image arrives.
"""
from __future__ import annotations

from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, field
from statistics import fmean, median

from stereo_dic.ros.sync import PairSynchronizer, Stamped

SIDES = ("left", "right")
NS_PER_S = 1_000_000_000
CATCH_UP_CHECK_S = 2.0  # stream time over which catching up must gain on the arrivals
CAUGHT_UP = 2  # pairs left to track when the graph has caught up (in flight and the next)
CATCH_UP_SLACK = 2  # pairs the backlog may grow by in one window (a moment's slowness)
STALLED_FACTOR = 3.0  # catching up: a request waiting this many track times is a tracker down
TRACK_TIMES = 10  # the last request-to-track times the automatic limit and the median use
AUTO_FACTOR = 5.0  # the automatic limit: this many times the slowest of them
AUTO_FLOOR_S = 2.0  # ... and never less
AUTO_STREAM_FACTOR = 4.0  # by the stream's stamps, the automatic limit is this much longer
# (a bag played slower than real time runs its stamps ahead of the wall clock)
ASKED_KEPT = 8  # recent requests per camera whose late answers are still timed
LIVE_WAIT_S = 2.0  # live, how long (of stream) a pair nobody started may wait while the graph
# keeps up on average
KEEP_UP_TRACKS = 50  # track times per camera whose mean also says whether the graph keeps up
# (10 s at 5 Hz: a few seconds of slower tracks, made good by faster ones, do not flip it)
ARRIVALS_KEPT = 21  # wall-clock arrival times of the last pairs: their mean interval (a burst
# of pairs, e.g. a restarted tracker's first announcements, does not change it)


@dataclass(frozen=True)
class Pair:
    left_ns: int
    right_ns: int

    def stamp(self, side: str) -> int:
        return self.left_ns if side == "left" else self.right_ns


@dataclass
class _Entry:
    pair: Pair
    asked: dict[str, float] = field(default_factory=dict)  # side -> time of the request
    asked_at_ns: dict[str, int] = field(default_factory=dict)  # side -> newest stamp then
    done: set[str] = field(default_factory=set)


class PairScheduler:
    """The backlog of image pairs and the one request in flight per camera."""

    def __init__(self, *, slop_s: float = 0.0, max_lag_s: float = 5.0, timeout_s: float = 2.0,
                 reference_timeout_s: float = 10.0, queue_size: int = 30) -> None:
        self.configure(max_lag_s=max_lag_s, timeout_s=timeout_s,
                       reference_timeout_s=reference_timeout_s)
        self._reference: _Entry | None = None
        self._sync = PairSynchronizer(self._paired, slop_s=slop_s, queue_size=queue_size)
        self.backlog: deque[_Entry] = deque()
        self.in_flight: dict[str, _Entry | None] = {s: None for s in SIDES}
        self.ready: dict[str, bool] = {s: False for s in SIDES}
        self.active = False
        self.catching_up = False
        self.latest: Pair | None = None  # the newest pair (the candidate reference)
        self.dropped: Counter[str] = Counter()
        self.notes: list[str] = []  # what the scheduler decided by itself, for the node to say
        self.processed = 0
        # request-to-track times per camera, newest last
        self._times: dict[str, deque[float]] = {s: deque(maxlen=KEEP_UP_TRACKS) for s in SIDES}
        self._asked: dict[str, OrderedDict[int, float]] = {s: OrderedDict() for s in SIDES}
        self._arrivals: deque[float] = deque(maxlen=ARRIVALS_KEPT)  # of pairs, wall clock
        self._now: float | None = None  # of the image being added
        self._newest_ns = 0
        self._start_window(0)

    def configure(self, *, max_lag_s: float, timeout_s: float,
                  reference_timeout_s: float) -> None:
        """The time limits (they may change while the graph runs); ``timeout_s`` 0: measured
        (``limit``)."""
        self.max_lag_ns = round(max_lag_s * NS_PER_S)
        self.timeout_s = float(timeout_s)
        # the reference frame's track comes after the tracker set up its reference (seconds
        # at 5 Mpx), so it is given longer
        self.reference_timeout_s = max(float(reference_timeout_s), self.timeout_s)

    # ------------------------------------------------------------------ inputs
    def image(self, side: str, stamp_ns: int, now: float | None = None) -> None:
        """An image arrived (at ``now`` by the wall clock: live, the pairs' arrival rate is
        measured; stamps of one camera must grow; older ones are refused)."""
        self._now = now
        (self._sync.add_left if side == "left" else self._sync.add_right)(stamp_ns, None)

    def end_of_streams(self) -> None:
        """No more images (the end of a bag): pair what still can, count the rest."""
        self._sync.flush()

    @property
    def sync(self) -> PairSynchronizer:
        """The pairing of the images (its window, stamp offsets, why no pair forms)."""
        return self._sync

    def begin(self, reference: Pair, now: float, *, ready: tuple[str, ...] = ("left",),
              reference_tracked: bool = False) -> None:
        """Tracking starts at ``reference``: its tracks come without a request (the trackers
        track their reference frame themselves) unless ``reference_tracked`` (a resumed
        test). Pairs before it are forgotten; ``ready``: the cameras that can be asked."""
        self.active = True
        self.catching_up = not reference_tracked
        while self.backlog and self.backlog[0].pair.left_ns <= reference.left_ns:
            self.backlog.popleft()
        self.in_flight = {s: None for s in SIDES}
        self._reference = None
        if not reference_tracked:
            entry = _Entry(reference, asked={s: now for s in SIDES},
                       asked_at_ns={s: self._newest_ns for s in SIDES})
            self.backlog.appendleft(entry)
            self.in_flight = {s: entry for s in SIDES}
            self._reference = entry
        self.ready = {s: s in ready for s in SIDES}
        self._start_window(self._newest_ns)

    def set_ready(self, side: str, now: float) -> None:
        """``side``'s trackers hold the reference (the right ones once they have the seeds)."""
        self.ready[side] = True
        self._start_window(self._newest_ns)
        entry = self.in_flight[side]
        if entry is not None:
            self._ask(entry, side, now)  # the reference frame's track is due from now

    def stop(self) -> None:
        """No reference any more (a new one is being chosen): forget the backlog."""
        self.active = False
        self.catching_up = False
        self.backlog.clear()
        self.in_flight = {s: None for s in SIDES}
        self.ready = {s: False for s in SIDES}

    def rejoined(self, side: str, now: float) -> Pair | None:
        """``side``'s trackers took up the reference again while tracking (one restarted): a
        request sent while it started may never have reached it, so the pair in flight is
        asked for again now rather than after ``timeout_s``; None when nothing is in flight."""
        if self.active and self.catching_up:
            self._start_window(self._newest_ns)  # its time down says nothing of its rate
        entry = self.in_flight[side]
        if not self.active or entry is None or entry is self._reference or side in entry.done:
            return None
        self._ask(entry, side, now)
        return entry.pair

    def expects(self, side: str, stamp_ns: int) -> bool:
        """Whether ``side``'s track of ``stamp_ns`` is the one in flight."""
        entry = self.in_flight[side]
        return entry is not None and entry.pair.stamp(side) == stamp_ns

    def track(self, side: str, stamp_ns: int, now: float | None = None) -> Pair | None:
        """``side``'s track of ``stamp_ns`` is complete (at ``now``: it is timed, even when it
        came too late); the pair when both are."""
        asked = self._asked[side].pop(stamp_ns, None)
        if now is not None and asked is not None:
            self._times[side].append(now - asked)
        entry = self.in_flight[side]
        if entry is None or entry.pair.stamp(side) != stamp_ns:
            return None  # not asked for, or given up (a late answer)
        entry.done.add(side)
        self.in_flight[side] = None
        if entry is self._reference and self.catching_up:
            self._start_window(self._newest_ns)  # the rate is judged from the next track on
        if len(entry.done) < len(SIDES):
            return None
        self.backlog.remove(entry)
        self.processed += 1
        if self.catching_up and all(self.ready.values()) and self._unfinished() <= 1:
            self.catching_up = False  # worked off: live from now on
        return entry.pair

    # ------------------------------------------------------------------ decisions
    def requests(self, now: float) -> list[tuple[str, Pair]]:
        """The images to ask for now (at most one request in flight per camera)."""
        out = []
        for side in SIDES:
            if not (self.active and self.ready[side]) or self.in_flight[side] is not None:
                continue
            entry = self._next_for(side)
            if entry is not None:
                self._ask(entry, side, now)
                self.in_flight[side] = entry
                out.append((side, entry.pair))
        return out

    def _ask(self, entry: _Entry, side: str, now: float) -> None:
        """``side``'s track of ``entry`` is due from ``now`` (and from the newest stamp)."""
        entry.asked[side] = now
        entry.asked_at_ns[side] = self._newest_ns
        asked = self._asked[side]
        asked[entry.pair.stamp(side)] = now
        while len(asked) > ASKED_KEPT:
            asked.popitem(last=False)

    def _next_for(self, side: str) -> _Entry | None:
        other = SIDES[1 - SIDES.index(side)]
        untouched = [e for e in self.backlog if side not in e.asked]
        if self.catching_up:
            return untouched[0] if untouched else None  # oldest first
        started = [e for e in untouched if other in e.asked]
        if started:
            return started[0]  # what the other camera started, oldest first
        ahead = [e for e in self.backlog if side in e.asked and other not in e.asked]
        if ahead or not untouched:
            return None  # one pair ahead of the other camera at most
        if not self._behind():
            return untouched[0]  # both cameras free: nothing is late, lose nothing
        stale = self._past_waiting(untouched[:-1], untouched[-1].pair.left_ns)
        for entry in stale:
            self._drop(entry, "busy")  # the newest are the ones worth tracking
        return untouched[len(stale)]

    def _past_waiting(self, waiting: list[_Entry], newest_ns: int) -> list[_Entry]:
        """Live: of the pairs nobody has started (oldest first), those that may wait no longer
        now that the pair of ``newest_ns`` is here: while the graph keeps up on average, those
        more than ``LIVE_WAIT_S`` of stream older; else all of them."""
        if not self._keeping_up():
            return waiting
        oldest_ns = newest_ns - LIVE_WAIT_S * NS_PER_S
        return [e for e in waiting if e.pair.left_ns < oldest_ns]

    def _keeping_up(self) -> bool:
        """Every camera tracks faster than the pairs arrive (the mean interval between the
        last pairs' arrivals, wall clock): by the median of its last ``TRACK_TIMES`` tracks
        (a rare slow track, another node's burst of work, does not count) or by the mean of
        its last ``KEEP_UP_TRACKS`` (a few seconds of slower tracks, made good by faster ones
        around them, do not count either)."""
        times = self._arrivals
        if len(times) < 4:
            return False
        period = (times[-1] - times[0]) / (len(times) - 1)
        return all(len(self._times[s]) >= 3 and (
            median(self.track_times(s)) < period or fmean(self._times[s]) < period)
            for s in SIDES)

    def _behind(self) -> bool:
        """Some ready camera is still working on a request: pairs that nobody started are
        late (with ``slop_s`` > 0 two pairs can come at once, both trackable at once)."""
        return any(self.in_flight[s] is not None for s in SIDES if self.ready[s])

    def expire(self, now: float) -> list[str]:
        """Give up the pairs whose requested tracks are overdue; what was given up, in words."""
        out = []
        for side in SIDES:
            entry = self.in_flight[side]
            if entry is None:
                continue
            limit = self._timeout_of(entry, side)
            if (not self.ready[side] or side in entry.done
                    or now - entry.asked[side] <= limit):
                continue
            self._drop(entry, "timeout")
            out.append(f"no {side} track of pair {entry.pair.left_ns} {limit:.3g} s after the "
                       "request; pair given up")
        return out

    def _timeout_of(self, entry: _Entry | None, side: str) -> float:
        return self.reference_timeout_s if entry is self._reference else self.limit(side)

    def limit(self, side: str) -> float:
        """How long a requested track of ``side`` may take (s): ``timeout_s``, or measured."""
        if self.timeout_s > 0:
            return self.timeout_s
        times = self.track_times(side)
        if len(times) < 3:
            return self.reference_timeout_s  # not measured yet: the first tracks after start
        # the slowest, not a percentile: one slow track (a busier machine) is enough to
        # raise the limit before the next pairs are thrown away
        return max(AUTO_FLOOR_S, AUTO_FACTOR * max(times))

    def _stream_limit_ns(self, entry: _Entry, side: str) -> float:
        factor = AUTO_STREAM_FACTOR if self.timeout_s <= 0 and entry is not self._reference \
            else 1.0
        return self._timeout_of(entry, side) * factor * NS_PER_S

    def track_times(self, side: str) -> list[float]:
        """``side``'s last ``TRACK_TIMES`` request-to-track times (s), oldest first."""
        return list(self._times[side])[-TRACK_TIMES:]

    @property
    def pending(self) -> int:
        return len(self.backlog)

    @property
    def unpaired(self) -> int:
        return self._sync.dropped_left + self._sync.dropped_right

    def drop_counts(self) -> dict[str, int]:
        """Dropped pairs (images for ``unpaired``) by cause."""
        out = dict(self.dropped)
        if self.unpaired:
            out["unpaired"] = self.unpaired
        return out

    # ------------------------------------------------------------------ internals
    def _unfinished(self) -> int:
        """Pairs some camera has not been asked for yet."""
        return sum(len(e.asked) < len(SIDES) for e in self.backlog)

    def _paired(self, left: Stamped, right: Stamped) -> None:
        pair = Pair(left.stamp_ns, right.stamp_ns)
        self.latest = pair
        self._newest_ns = max(self._newest_ns, pair.left_ns)
        if self._now is not None:
            self._arrivals.append(self._now)
        if not self.active:
            return
        if self.catching_up and all(self.ready.values()):
            self._check_catching_up(pair.left_ns)
        if not self.catching_up and self._behind():
            waiting = [e for e in self.backlog if not e.asked]
            for entry in self._past_waiting(waiting, pair.left_ns):
                self._drop(entry, "busy")  # never started, and newer pairs are here
        for side in SIDES:
            entry = self.in_flight[side]
            if entry is not None and self.ready[side] and side in entry.asked_at_ns and \
                    pair.left_ns - entry.asked_at_ns[side] > self._stream_limit_ns(entry, side):
                self._drop(entry, "timeout")  # the stream went on without this track
        newest = pair.left_ns
        late = [e for e in self.backlog if len(e.asked) < len(SIDES)
                and newest - e.pair.left_ns > self.max_lag_ns]
        for entry in late:
            self._drop(entry, "lag")
        if late and all(self.ready.values()) and self.catching_up:
            self._give_up_catching_up(f"pairs fell out of max_lag_s "
                                      f"({self.max_lag_ns / NS_PER_S:g} s)")
        self.backlog.append(_Entry(pair))

    def _check_catching_up(self, newest_ns: int) -> None:
        """Every ``CATCH_UP_CHECK_S`` of stream with both cameras ready: the pairs still to
        track (by either camera) are not more than ``CATCH_UP_SLACK`` more than at the start
        of the window, or the graph cannot catch up. By the pairs left, not by each camera's
        tracks against the arrivals: a camera that keeps exact pace with the stream has always
        tracked one pair fewer than arrived (the newest is in flight), and on shared cores one
        camera slows while the other works off the backlog. A graph that gains on the stream
        too slowly to see in one window is bounded by ``max_lag_s``. The pairs lost in the
        window count as still to track: a backlog that reaches past the images the trackers
        keep (``image_buffer_mb``) loses its oldest pairs (answered not tracked) and stops
        growing, though the graph never gains on the stream. Not judged while a camera's
        request has waited for more than ``STALLED_FACTOR`` times its median track time (its
        tracker is down or restarting: no rate to judge); a window starts again when a
        restarted tracker takes up the reference (``rejoined``)."""
        if newest_ns - self._window_start_ns < CATCH_UP_CHECK_S * NS_PER_S:
            return
        if any(self._stalled(s) for s in SIDES):
            self._start_window(newest_ns)  # a camera stopped answering: down or restarting,
            return  # not slow (a graph that stays so is bounded by max_lag_s)
        left, lost = self.pending, self._lost() - self._window_lost
        if left > CAUGHT_UP and left + lost > self._window_to_track + CATCH_UP_SLACK:
            self._give_up_catching_up(
                f"{left} pairs still to track and {lost} lost, {self._window_to_track} to "
                f"track {CATCH_UP_CHECK_S:g} s of stream before")
        self._start_window(newest_ns)

    def _stalled(self, side: str) -> bool:
        """``side``'s request in flight has waited for more than ``STALLED_FACTOR`` times the
        camera's median track time (wall clock; never offline)."""
        entry, times = self.in_flight[side], self.track_times(side)
        if self._now is None or entry is None or side not in entry.asked or not times:
            return False
        return self._now - entry.asked[side] > STALLED_FACTOR * median(times)

    def _start_window(self, newest_ns: int) -> None:
        # the pairs some camera has still to track: the backlog (a pair leaves it when done)
        self._window_start_ns, self._window_to_track = newest_ns, self.pending
        self._window_lost = self._lost()

    def _lost(self) -> int:
        """Pairs dropped so far, whatever the cause (``not_tracked`` included)."""
        return sum(self.dropped.values())

    def _give_up_catching_up(self, why: str) -> None:
        """The graph cannot catch up: live from now on, and the pairs only one camera started
        (the backlog the other would need seconds for) are given up."""
        self.catching_up = False
        busy = {id(e) for e in self.in_flight.values() if e is not None}
        given_up = [e for e in self.backlog if e.asked and len(e.asked) < len(SIDES)
                    and id(e) not in busy]
        for entry in given_up:
            self._drop(entry, "lag")
        self.notes.append(f"the graph could not catch up with the pairs that arrived while the "
                          f"reference was set up ({why}): {len(given_up)} of them given up, the "
                          "newest pairs tracked from now on")

    def _drop(self, entry: _Entry, cause: str) -> None:
        self.backlog.remove(entry)
        self.dropped[cause] += 1
        for side in SIDES:
            if self.in_flight[side] is entry:
                self.in_flight[side] = None


class PaceWindow:
    """The share of the stream the graph tracks, over windows of ``window_s`` (wall clock):
    the pairs published against all that arrived (published, or dropped whole for any cause).
    A pair whose tracks came back "not tracked" completed in the scheduler but was not
    published: it counts as dropped (``not_tracked``), never as tracked."""

    def __init__(self, window_s: float, now: float) -> None:
        self.window_s = window_s
        self.share: tuple[int, int] | None = None  # (tracked, arrived) in the last window
        self._start: tuple[float, int, Counter[str]] = (now, 0, Counter())

    @staticmethod
    def tracked(schedule: PairScheduler) -> int:
        """Pairs published so far (completed, less those answered "not tracked")."""
        return schedule.processed - schedule.dropped["not_tracked"]

    def update(self, schedule: PairScheduler, now: float, *, tracking: bool) -> str | None:
        """Close the window when ``window_s`` passed; what to say when pairs were dropped as
        ``busy`` in it (the graph cannot keep up), else None."""
        t0, tracked0, causes0 = self._start
        if now - t0 < self.window_s:
            return None
        tracked, causes = self.tracked(schedule), Counter(schedule.dropped)
        self._start = (now, tracked, causes)
        tracked_in, by_cause = tracked - tracked0, causes - causes0  # counts only grow
        arrived = tracked_in + sum(by_cause.values())
        if not tracking or not arrived:
            return None  # (a stream that stopped: the last share is kept)
        self.share = (tracked_in, arrived)
        if not by_cause["busy"]:
            return None
        causes_said = ", ".join(f"{k} {n}" for k, n in sorted(by_cause.items()))
        return (f"the graph tracked {tracked_in} of {arrived} pairs in the last "
                f"{self.window_s:g} s ({100 * tracked_in / arrived:.0f} %), the others were "
                f"dropped whole ({causes_said}); a coarser grid (tracker.step), fewer points "
                "(roi) or a lower camera rate lets it keep up")
