"""What became of every pair a run received (``stereo-dic process`` and a live test alike).

``PairLedger`` keeps the stamps of the images delivered and, after the run (or while a live
test goes on), tells why each pair that gave no result was lost: a repeated stamp, a stamp
older than the one before (a camera clock reset), no image of the other camera, a pair before
the test's reference pair (live: the graph was still starting), or the nodes' refusal.
"""
from __future__ import annotations

from collections import Counter

from stereo_dic.ros.sync import pair_stamps

#: summary.json's ``dropped_pairs`` keys and what each means
DROP_CAUSES = {
    "duplicate_stamp": "a stamp repeated an earlier image's",
    "stamp_backwards": "a stamp older than the one before (a camera clock reset?)",
    "no_right_frame": "no right image within the pairing window (sync_slop; auto: half the "
                      "frame period) of the left one's stamp",
    "no_left_frame": "no left image for a right one",
    "before_reference": "received before the test's reference pair (the graph was starting)",
    "not_processed": "refused or not tracked by the nodes (summary.json nodes.*.last_error)",
}


class PairLedger:
    """The stamps of the images delivered to the graph, per camera, in arrival order."""

    def __init__(self, stereo: bool, slop_s: float = 0.0) -> None:
        self.stereo = stereo
        self.slop_s = slop_s  # the stereo node's sync_slop (negative: auto, as it pairs)
        self.stamps: dict[str, list[int]] = {"left": [], "right": []}

    def add(self, side: str, stamp_ns: int) -> None:
        self.stamps[side].append(int(stamp_ns))

    @property
    def pairs(self) -> int:
        return max(len(self.stamps["left"]), len(self.stamps["right"]))

    def dropped(self, processed: set[int], *, reference_ns: int | None = None
                ) -> dict[str, int]:
        """Cause -> number of pairs that gave no result (keys of ``DROP_CAUSES``); the counts
        add up to ``pairs - len(processed)``. ``reference_ns``: the stamp of the test's
        reference pair when it is not the first pair (a live test)."""
        paired = {left for left, _ in pair_stamps(sorted(set(self.stamps["left"])),
                                                   sorted(set(self.stamps["right"])),
                                                   self.slop_s)}
        causes: Counter[str] = Counter()
        claimed: set[int] = set()
        seen: set[int] = set()
        newest: int | None = None
        for stamp in self.stamps["left"]:
            if stamp in processed and stamp not in claimed:
                claimed.add(stamp)
            elif stamp in seen:
                causes["duplicate_stamp"] += 1
            elif newest is not None and stamp < newest:
                causes["stamp_backwards"] += 1
            elif self.stereo and stamp not in paired:
                causes["no_right_frame"] += 1
            elif reference_ns is not None and stamp < reference_ns:
                causes["before_reference"] += 1
            else:
                causes["not_processed"] += 1
            seen.add(stamp)
            newest = stamp if newest is None else max(newest, stamp)
        extra = len(self.stamps["right"]) - len(self.stamps["left"])
        if self.stereo and extra > 0:
            causes["no_left_frame"] += extra
        return dict(causes)


def describe_drops(dropped: dict[str, int]) -> str:
    """'2 duplicate_stamp (a stamp repeated ...), 1 ...' in DROP_CAUSES order."""
    return ", ".join(f"{dropped[k]} {k} ({text})" for k, text in DROP_CAUSES.items()
                     if dropped.get(k))
