"""The pair scheduler on simulated streams: two trackers that take time, lose images, restart.

A small discrete-event simulation: image pairs arrive every ``period`` s (stamps = arrival
times); each camera's tracker answers a request after ``busy`` s (or never, for a lost image).
The invariants hold for any timing: both cameras track the same stamps, a pair is processed
only with both tracks, every pair is accounted for (processed, dropped by cause, or still
pending), and the backlog, hence the latency, stays bounded once both cameras are ready.
"""
from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from stereo_dic.ros.schedule import LIVE_WAIT_S, SIDES, PaceWindow, Pair, PairScheduler

NS = 1_000_000_000


def simulate(frames: int, period: float, busy: dict[str, float], *, lose=(),
             right_ready_at: float = 0.0, timeout_s: float = 1.0, max_lag_s: float = 5.0,
             slop_s: float = 0.0, jitter_s: float = 0.0, buffer_s: float | None = None,
             down: tuple[str, float, float] | None = None):
    """Run the scheduler; returns (scheduler, processed pairs, requests per side, the largest
    backlog while live). ``lose``: (side, frame) whose request is never answered;
    ``buffer_s``: the trackers keep the images of that long (their ``image_buffer_mb``), an
    older one asked for is answered at once as not tracked (the stereo node counts the pair
    ``not_tracked``); ``down``: (side, from, to) that camera's tracker is dead (its requests
    lost) and at ``to`` restarted: it takes up the reference, and the stereo node asks it
    again for the pair in flight (``rejoined``);
    ``jitter_s``: a free-running right camera, its stamps up to that far from the left's
    (paired within ``slop_s``, as the stereo node's ``sync_slop`` does); ``busy[side]`` a
    time (s) or a function of the request's time; ``timeout_s`` 0: the measured limit."""
    s = PairScheduler(max_lag_s=max_lag_s, timeout_s=timeout_s, slop_s=slop_s)
    processed: list[Pair] = []
    asked: dict[str, list[int]] = {side: [] for side in SIDES}
    answers: list[tuple[float, str, int]] = []  # (time, side, stamp)
    untracked: set[tuple[str, int]] = set()
    arrivals = [k * period for k in range(frames)]

    def took(side: str, at: float) -> float:
        b = busy[side]
        return b(at) if callable(b) else b
    ready_right = right_ready_at <= 0
    back = None if down is None else down[2]
    worst_live = 0
    t = 0.0
    while True:
        while arrivals and arrivals[0] <= t:
            k = round(arrivals.pop(0) / period)
            stamp = round(k * period * NS)
            s.image("left", stamp, t)
            s.image("right", stamp + right_offset_ns(k, jitter_s), t)
            if k == 0:
                s.begin(Pair(0, 0), t, ready=("left",) + (("right",) if ready_right else ()))
                for side in SIDES if ready_right else ("left",):
                    answers.append((t + took(side, t), side, 0))
        if not ready_right and t >= right_ready_at:
            ready_right = True
            s.set_ready("right", t)
            answers.append((t + took("right", t), "right", 0))
        if back is not None and t >= back:
            back = None
            pair = s.rejoined(down[0], t)
            if pair is not None:
                answers.append((t + took(down[0], t), down[0], pair.stamp(down[0])))
        for answer in sorted(a for a in answers if a[0] <= t):
            answers.remove(answer)
            pair = s.track(answer[1], answer[2], None if answer[1:] in untracked else t)
            if pair is not None and {("left", pair.left_ns), ("right", pair.right_ns)} & untracked:
                s.dropped["not_tracked"] += 1  # as the stereo node counts it
            elif pair is not None:
                processed.append(pair)
        s.expire(t)
        for side, pair in s.requests(t):
            stamp = pair.stamp(side)
            asked[side].append(stamp)
            if buffer_s is not None and t - stamp / NS > buffer_s:
                untracked.add((side, stamp))  # no longer in the tracker's buffer
                answers.append((t + 1e-6, side, stamp))
            elif down is not None and side == down[0] and down[1] <= t < down[2]:
                pass  # the tracker is dead: never answered
            elif (side, round(stamp / NS / period)) not in lose:
                answers.append((t + took(side, t), side, stamp))
        if not s.catching_up:
            worst_live = max(worst_live, s.pending)
        waiting = [s.in_flight[x] for x in SIDES if s.in_flight[x] is not None]
        times = [*arrivals[:1], *(a[0] for a in answers),
                 *(e.asked[x] + limit + 1e-6 for e in waiting for x in SIDES
                   for limit in (s.limit(x), s.reference_timeout_s)
                   if x in e.asked and x not in e.done and s.ready[x])]
        if not ready_right:
            times.append(right_ready_at)
        if back is not None:
            times.append(back)
        times = [x for x in times if x > t]
        if not times:
            return s, processed, asked, worst_live
        t = min(times)


def right_offset_ns(k: int, jitter_s: float) -> int:
    """The right camera's stamp minus the left's in frame k: within +-jitter_s, 0 at k = 0."""
    return 0 if k == 0 else round(jitter_s * NS * ((k * 7919) % 11 - 5) / 5)


def accounted(s: PairScheduler, frames: int, processed: list[Pair]) -> int:
    return len(processed) + sum(s.dropped.values()) + s.pending


def test_a_graph_that_keeps_up_processes_every_pair_in_order():
    s, processed, asked, _ = simulate(50, 0.1, {"left": 0.04, "right": 0.05})
    assert [p.left_ns for p in processed] == [round(k * 0.1 * NS) for k in range(50)]
    assert not s.dropped and s.pending == 0
    assert asked["left"] == asked["right"]  # the same stamps for both cameras


def test_an_overloaded_graph_drops_whole_pairs_and_keeps_latency_bounded():
    s, processed, asked, worst = simulate(100, 0.1, {"left": 0.17, "right": 0.13})
    assert 30 <= len(processed) <= 70
    assert set(s.dropped) == {"busy"}
    assert set(asked["left"]) == set(asked["right"])  # no camera tracks a stamp alone
    assert worst <= 3  # the pair each camera works on and the newest: bounded latency
    assert accounted(s, 100, processed) == 100
    # the newest pairs are the ones tracked: the last one processed is among the last three
    assert processed[-1].left_ns >= round(97 * 0.1 * NS)


def test_a_lost_image_gives_up_its_pair_and_the_cameras_go_on():
    s, processed, asked, _ = simulate(40, 0.1, {"left": 0.03, "right": 0.03},
                                      lose={("right", 10)}, timeout_s=0.5)
    stamps = [p.left_ns for p in processed]
    lost = round(10 * 0.1 * NS)
    assert lost not in stamps and s.dropped["timeout"] == 1
    assert len(stamps) >= 40 - 1 - 6  # the timeout costs at most a few pairs (dropped as busy)
    assert stamps[-1] == round(39 * 0.1 * NS)
    assert accounted(s, 40, processed) == 40


def test_the_right_camera_catches_up_after_the_stereo_match():
    """The right trackers get the seeds 2 s after the reference pair: the pairs of those 2 s
    wait and are all tracked, in order, by both cameras."""
    s, processed, asked, _ = simulate(60, 0.2, {"left": 0.05, "right": 0.05},
                                      right_ready_at=2.0)
    assert [p.left_ns for p in processed] == [round(k * 0.2 * NS) for k in range(60)]
    assert asked["left"] == asked["right"]


def test_a_restarted_tracker_is_asked_again_for_the_pair_in_flight():
    """The right tracker restarts: the request for pair 2 was sent while it was down. When it
    takes up the reference again, pair 2 is asked for again at once (before its timeout), and
    once answered the pair is processed as if nothing happened."""
    s = PairScheduler(timeout_s=2.0)
    for k in range(3):
        s.image("left", k * NS)
        s.image("right", k * NS)
        if k == 0:
            assert s.rejoined("right", 0.0) is None  # not tracking yet
            s.begin(Pair(0, 0), 0.0, ready=SIDES)
            assert s.rejoined("right", 0.0) is None  # the reference is what is in flight
            s.track("left", 0)
            s.track("right", 0)
    asked = dict((side, pair) for side, pair in s.requests(0.1))
    assert asked == {"left": Pair(NS, NS), "right": Pair(NS, NS)}
    assert s.track("left", NS) is None and s.track("right", NS) == Pair(NS, NS)
    assert dict(s.requests(0.2)) == {"left": Pair(2 * NS, 2 * NS),
                                     "right": Pair(2 * NS, 2 * NS)}  # right's never arrives
    assert s.track("left", 2 * NS) is None
    assert s.rejoined("right", 1.0) == Pair(2 * NS, 2 * NS)
    assert s.expire(2.5) == []  # asked again at 1.0: not overdue at 2.5 (it was, from 0.2)
    assert s.track("right", 2 * NS) == Pair(2 * NS, 2 * NS)
    assert s.rejoined("right", 3.0) is None  # nothing in flight
    assert not s.dropped and s.processed == 3


def test_a_graph_that_cannot_catch_up_goes_live_at_once():
    """The right trackers get the seeds after 2 s, but the left ones are too slow for the
    stream: as soon as the backlog grows with both cameras ready, the newest pairs are tracked
    (latency bounded) instead of an ever older backlog."""
    s, processed, _, worst = simulate(100, 0.1, {"left": 0.17, "right": 0.13},
                                      right_ready_at=2.0)
    assert not s.catching_up and s.dropped["busy"] > 20 and worst <= 3
    assert processed[-1].left_ns >= round(97 * 0.1 * NS)


def test_catching_up_is_bounded_by_max_lag():
    s, processed, _, _ = simulate(60, 0.1, {"left": 0.02, "right": 0.02}, right_ready_at=4.0,
                                  max_lag_s=1.0)
    assert s.dropped["lag"] >= 25  # about 3 s of pairs older than the lag when the seeds came
    assert accounted(s, 60, processed) == 60
    assert processed[-1].left_ns == round(59 * 0.1 * NS)


@settings(max_examples=40, deadline=None)
@given(period=st.sampled_from([0.05, 0.1, 0.2]),
       left=st.floats(0.01, 0.5), right=st.floats(0.01, 0.5),
       lose=st.sets(st.tuples(st.sampled_from(SIDES), st.integers(1, 29)), max_size=4),
       right_ready_at=st.floats(0.0, 3.0))
def test_invariants_hold_for_any_timing(period, left, right, lose, right_ready_at):
    s, processed, asked, worst = simulate(30, period, {"left": left, "right": right}, lose=lose,
                                          right_ready_at=right_ready_at, timeout_s=0.5)
    stamps = [p.left_ns for p in processed]
    assert stamps == sorted(set(stamps))  # each pair once, in order
    assert all(p.left_ns == p.right_ns for p in processed)  # never mismatched
    for p in processed:
        assert p.left_ns in asked["left"] or p.left_ns == 0
        assert p.right_ns in asked["right"] or p.right_ns == 0
    assert accounted(s, 30, processed) == 30
    # live: the pair each camera works on and those that may wait (LIVE_WAIT_S of stream while
    # the graph keeps up on average, else the newest)
    assert worst <= 3 + LIVE_WAIT_S / period


@settings(max_examples=30, deadline=None)
@given(period=st.sampled_from([0.05, 0.1]), left=st.floats(0.01, 0.3),
       right=st.floats(0.01, 0.3), jitter=st.floats(0.0, 0.015),
       lose=st.sets(st.tuples(st.sampled_from(SIDES), st.integers(1, 29)), max_size=3),
       right_ready_at=st.floats(0.0, 2.0))
def test_invariants_hold_for_a_free_running_camera_within_the_slop(period, left, right, jitter,
                                                                   lose, right_ready_at):
    """The stereo node's pairing with sync_slop > 0 (``PairSynchronizer``'s approximate mode
    inside the scheduler): each pair is the two images of one frame, both cameras are asked
    for exactly those stamps, and every frame is accounted for but the newest, which waits in
    the synchronizer for the next frame that could be closer."""
    s, processed, asked, worst = simulate(30, period, {"left": left, "right": right},
                                          lose=lose, right_ready_at=right_ready_at,
                                          timeout_s=0.5, slop_s=0.02, jitter_s=jitter)
    for p in processed:
        k = round(p.left_ns / NS / period)
        assert p.right_ns == p.left_ns + right_offset_ns(k, jitter)  # the same frame
        assert abs(p.right_ns - p.left_ns) <= 0.02 * NS
        assert p.left_ns in asked["left"] or k == 0
        assert p.right_ns in asked["right"] or k == 0
    stamps = [p.left_ns for p in processed]
    assert stamps == sorted(set(stamps))
    for side in SIDES:  # a request is always for a stamp of the other camera's pair
        frames = {round(st_ / NS / period) for st_ in asked[side]}
        assert len(frames) == len(asked[side])
    assert accounted(s, 30, processed) in (29, 30)
    assert worst <= 3 + LIVE_WAIT_S / period


def test_a_free_running_camera_is_paired_and_tracked_to_the_end():
    """A graph that keeps up loses no pair with sync_slop either, not even when two pairs come
    out of the synchronizer at once (an approximate pair is decided by the next image; when
    that image's pair has equal stamps, both are ready together: frames 5/6, 16/17, ...)."""
    s, processed, asked, _ = simulate(40, 0.1, {"left": 0.03, "right": 0.04}, slop_s=0.02,
                                      jitter_s=0.012)
    assert not s.dropped and s.pending == 0
    assert [round(p.left_ns / NS / 0.1) for p in processed] == list(range(40))
    assert [p.left_ns for p in processed][1:] == asked["left"]
    assert [p.right_ns for p in processed][1:] == asked["right"]


def _gaps(processed: list[Pair]) -> list[float]:
    stamps = [p.left_ns / NS for p in processed]
    return [b - a for a, b in zip(stamps, stamps[1:], strict=False)]


def test_slow_pairs_are_finished_and_whole_pairs_dropped():
    """5 Mpx on a busy machine: each track takes 2.5 s, 5 pairs arrive per second. With the
    measured limit every requested pair is finished (none given up), a steady share is
    tracked (one pair per track time: 14 of 150 over 30 s) and the others are dropped whole,
    the newest kept. A fixed 2 s limit threw the work in flight away: nearly nothing."""
    s, processed, asked, worst = simulate(150, 0.2, {"left": 2.5, "right": 2.4}, timeout_s=0)
    assert s.dropped["timeout"] == 0 and set(s.dropped) == {"busy"}
    assert len(processed) >= 10
    assert max(_gaps(processed)[1:]) <= 2.5 + 0.2 + 1e-9  # steady: never a stall
    assert worst <= 3
    assert processed[-1].left_ns >= round(135 * 0.2 * NS)  # the newest pairs
    assert 2.4 <= s.limit("right") / 5 <= 2.5
    fixed, done, _, _ = simulate(150, 0.2, {"left": 2.5, "right": 2.4}, timeout_s=2.0)
    assert len(done) <= 2 and fixed.dropped["timeout"] > 10


def test_a_lost_track_costs_the_measured_limit_only():
    """Tracks take 0.05 s; one right track is lost: given up after the floor of the
    measured limit (2 s), not later, and the cameras go on."""
    s, processed, _, _ = simulate(60, 0.1, {"left": 0.05, "right": 0.05},
                                  lose={("right", 20)}, timeout_s=0)
    assert s.dropped["timeout"] == 1
    assert s.limit("right") == 2.0  # 5 x 0.05 s is below the floor
    assert len(processed) >= 60 - 1 - 22  # the 2 s wait drops at most its own pairs as busy
    assert processed[-1].left_ns == round(59 * 0.1 * NS)


def test_the_limit_follows_tracks_that_become_slower():
    """The machine gets busy after 5 s: tracks that took 0.1 s take 3 s. The first of them
    run into the 2 s limit, but their late answers are timed too, so the limit grows and the
    graph goes on tracking (a fixed limit would give every pair up from then on)."""
    busy = {side: (lambda at: 0.1 if at < 5.0 else 3.0) for side in SIDES}
    s, processed, _, _ = simulate(200, 0.1, busy, timeout_s=0)
    late = [p for p in processed if p.left_ns > 10 * NS]
    assert s.dropped["timeout"] <= 6
    assert len(late) >= 3 and s.limit("left") >= 3 * 3.0


def test_a_slow_first_track_from_the_seeds_does_not_end_catching_up():
    """The right tracker's first track (its reference frame, after the seeds) takes 0.6 s of
    set-up; after it, it tracks faster than the pairs arrive: every pair of the backlog is
    tracked, none given up."""
    s, processed, asked, _ = simulate(
        80, 0.2, {"left": 0.05, "right": lambda at: 0.6 if at == 2.0 else 0.17},
        right_ready_at=2.0)
    assert not s.dropped and not s.notes
    assert [p.left_ns for p in processed] == [round(k * 0.2 * NS) for k in range(80)]


def test_giving_up_catching_up_is_said_with_what_it_cost():
    s, processed, _, _ = simulate(60, 0.2, {"left": 0.05, "right": 0.3}, right_ready_at=2.0)
    assert s.dropped["lag"] > 0 and len(s.notes) == 1
    assert f"{s.dropped['lag']} of them given up" in s.notes[0]
    assert "pairs still to track" in s.notes[0]


def _bursty(seed: int, usual: float, burst: float, every: int):
    """Track times of a camera on cores shared with other nodes: usually ``usual`` s, one
    request in ``every`` (at random) ``burst`` s."""
    import random
    rng = random.Random(seed)
    return lambda at: burst if rng.random() < 1 / every else usual


def test_a_graph_that_keeps_up_on_average_works_off_a_moments_slowness():
    """Pairs every 0.2 s; a camera's tracks usually take 0.15 s, one in twenty 0.45 s (another
    node's burst of work on the same cores): the pairs that arrive meanwhile wait and are
    worked off: none is lost. With only the newest waiting, 16 of these 300 were."""
    s, processed, _, worst = simulate(300, 0.2, {"left": _bursty(1, 0.15, 0.45, 20),
                                                 "right": _bursty(2, 0.15, 0.45, 20)},
                                      timeout_s=0)
    assert len(processed) == 300 and not s.dropped
    assert worst <= 3 + LIVE_WAIT_S / 0.2


def test_seconds_of_slower_tracks_made_good_after_lose_nothing():
    """Pairs every 0.2 s; both cameras usually take 0.17 s a pair, but for 3 s of every 10
    (another job on the same cores) 0.24 s: on average they keep up, and the pairs that wait
    meanwhile are worked off. Judged by the median of the last 10 tracks alone, each slow
    spell looked like an overload and cost 8-13 of these 300 pairs."""
    import math
    import random

    def spells(seed: int, usual: float):
        rng = random.Random(seed)
        return lambda at: (0.24 if 5 <= at % 10 < 8 else usual) * math.exp(rng.gauss(0, 0.1))
    s, processed, _, worst = simulate(300, 0.2, {"left": spells(1, 0.17),
                                                 "right": spells(2, 0.16)}, timeout_s=0)
    assert len(processed) == 300 and not s.dropped
    assert worst <= 3 + LIVE_WAIT_S / 0.2


def test_a_graph_too_slow_on_average_keeps_only_the_newest_pair_waiting():
    s, processed, _, worst = simulate(300, 0.2, {"left": 0.24, "right": 0.22}, timeout_s=0)
    assert s.dropped["busy"] > 30 and worst <= 3  # latency stays at about one pair
    assert processed[-1].left_ns >= round(297 * 0.2 * NS)


def test_a_restarted_trackers_first_announcements_are_worked_off():
    """The right tracker dies with pair 10 in flight and comes back: the images it received
    before the stereo node found it are announced at once (9 headers in a burst, 1.1-1.9 s);
    it answers pair 10 (never received) at once, then it is asked for those 9 oldest first, and
    since it tracks faster than the pairs arrive none is lost and the graph is live again."""
    period, took = 0.2, 0.1
    s = PairScheduler(timeout_s=0)
    processed = []

    def arrive(side, k, t):
        s.image(side, round(k * period * NS), t)

    def work(t):  # every camera free answers its request `took` s later (in this order)
        for side, pair in s.requests(t):
            done = s.track(side, pair.stamp(side), t + took)
            if done is not None:
                processed.append(round(done.left_ns / NS / period))

    for k in range(10):  # tracking, both cameras quick
        t = k * period
        arrive("left", k, t)
        arrive("right", k, t)
        if k == 0:
            s.begin(Pair(0, 0), t, ready=SIDES)
            s.track("left", 0, t + took)
            s.track("right", 0, t + took)
        work(t)
    t = 10 * period
    arrive("left", 10, t)
    arrive("right", 10, t)
    asked = dict(s.requests(t))
    assert s.track("left", asked["left"].left_ns, t + took) is None  # right: killed
    for k in range(11, 20):  # only the left camera's images pair... with nothing
        arrive("left", k, k * period)
    t = 20 * period
    for k in range(11, 20):  # the restarted tracker's held announcements, at once
        arrive("right", k, t)
    assert s.track("right", round(10 * period * NS), t) == Pair(2 * NS, 2 * NS)  # not tracked
    for k in range(20, 40):
        t = k * period
        arrive("left", k, t)
        arrive("right", k, t)
        for _ in range(3):  # a camera may answer and be asked again within one period
            work(t)
            t += took
    assert not s.dropped
    assert processed == [k for k in range(1, 40) if k != 10]  # 10: answered not tracked


def test_a_camera_at_the_streams_pace_does_not_end_the_others_catching_up():
    """The left camera tracks each pair as it arrives (it has nothing to catch up on), the
    right one works off the 10 pairs of the stereo match slowly (0.15 s a pair, one every
    0.2 s): the left camera, always one pair short of the arrivals, is not taken for one that
    cannot catch up, and no pair of the start is lost."""
    s, processed, asked, _ = simulate(80, 0.2, {"left": 0.05, "right": 0.15},
                                      right_ready_at=2.0)
    assert not s.dropped and not s.notes
    assert [p.left_ns for p in processed] == [round(k * 0.2 * NS) for k in range(80)]


def test_a_moments_slowness_while_catching_up_loses_nothing():
    """The right camera works off the backlog of the stereo match, but for its first 2.5 s it
    is slower than the stream (0.22 s a pair against one every 0.2 s: the backlog grows by a
    pair); after that it gains (0.1 s): catching up goes on and no pair of the start is lost."""
    s, processed, _, _ = simulate(80, 0.2, {"left": 0.05,
                                            "right": lambda at: 0.22 if at < 4.5 else 0.1},
                                  right_ready_at=2.0)
    assert not s.dropped and not s.notes
    assert len(processed) == 80


def test_a_graph_behind_its_trackers_buffers_goes_live():
    """2448 x 2048 at 5 Hz: each camera needs 0.65 s a pair, and the stereo match keeps the
    right one waiting 4 s. The backlog, worked off oldest first, then reaches past what the
    trackers keep (2.5 s of images, less than ``max_lag_s``): its oldest pairs come back at
    once as not tracked, so it stops growing although the graph never gains on the stream,
    and no pair falls out of ``max_lag_s``. That is not catching up:
    the graph goes live (the newest pairs tracked, latency about a pair) instead of
    tracking pairs seconds old to the end of the stream."""
    s, processed, _, worst = simulate(250, 0.2, {"left": 0.65, "right": 0.65},
                                      right_ready_at=4.0, buffer_s=2.5, timeout_s=0)
    assert not s.catching_up and len(s.notes) == 1 and "lost" in s.notes[0], s.notes
    assert worst <= 4
    assert processed[-1].left_ns >= round(245 * 0.2 * NS)  # within a track of the end
    assert s.dropped["busy"] > 100


def test_the_share_tracked_counts_pairs_published_not_pairs_answered_not_tracked():
    """At 5 Mpx the trackers answer some requests "not tracked" at once (the image left their
    buffers): those pairs complete in the scheduler but are not published, so they count as
    dropped in the share the graph reports, not as tracked."""
    s, processed, _, _ = simulate(250, 0.2, {"left": 0.65, "right": 0.65},
                                  right_ready_at=4.0, buffer_s=2.5, timeout_s=0)
    pace = PaceWindow(10.0, 0.0)
    assert pace.update(s, 5.0, tracking=True) is None and pace.share is None  # window open
    said = pace.update(s, 10.0, tracking=True)
    arrived = len(processed) + sum(s.dropped.values())
    assert pace.share == (len(processed), arrived) and PaceWindow.tracked(s) == len(processed)
    assert f"tracked {len(processed)} of {arrived} pairs" in said
    assert f"busy {s.dropped['busy']}" in said and f"not_tracked {s.dropped['not_tracked']}" in said
    assert pace.update(s, 25.0, tracking=True) is None  # nothing new: the last share is kept
    assert pace.share == (len(processed), arrived)


def test_a_tracker_restarted_while_catching_up_catches_up_after():
    """The right tracker dies while it works off the pairs of the stereo match and is back
    3 s later: while it is down its pairs wait and its requests are lost (no rate to judge),
    so catching up is not given up for it; once back it tracks faster than the pairs arrive
    and works the backlog off. Only the pair given up while it was down is lost (judged on
    the window it was down in, catching up was given up: 16 pairs of the start lost)."""
    s, processed, _, _ = simulate(100, 0.2, {"left": 0.05, "right": 0.05}, right_ready_at=2.0,
                                  timeout_s=2.0, down=("right", 2.1, 5.1))
    assert not s.notes, s.notes
    assert sum(s.dropped.values()) <= 2 and s.dropped["lag"] == 0, s.dropped
    assert len(processed) >= 98
