"""What ``stereo-dic process`` reads from a bag.

``inspect_bag`` chooses the job explicitly: a bag with the right camera's image topic is a
stereo job; one without it but with a second image topic or both cameras' camera_info is an
error naming the image topics found (a right camera recorded as ``right/image_rect`` must not
quietly turn the job into 2D DIC in pixels); otherwise it is a 2D job. ``--left-topic`` /
``--right-topic`` name the bag's topics, which are delivered under the graph's fixed names
(``BagInputs.rename``), each camera's camera_info being the ``camera_info`` beside its images
(the image_transport convention).

What became of each pair (``PairLedger``) is kept by ``stereo_dic.record.ledger``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stereo_dic.errors import BagError, InputError
from stereo_dic.ros import topics

IMAGE_TYPE = "sensor_msgs/msg/Image"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
MODES = ("auto", "stereo", "2d")

@dataclass(frozen=True)
class BagInputs:
    """The bag topics a run reads, and the graph's names they are delivered under."""

    stereo: bool
    left: str
    right: str | None
    left_info: str
    right_info: str
    present: dict[str, tuple[str, int]]
    rename: dict[str, str] = field(default_factory=dict)

    def count(self, topic: str | None) -> int:
        return self.present.get(topic, ("", 0))[1] if topic else 0

    @property
    def image_topics(self) -> list[str]:
        return [self.left] + ([self.right] if self.stereo else [])

    @property
    def info_topics(self) -> list[str]:
        return [self.left_info, self.right_info]

    @property
    def has_infos(self) -> bool:
        return all(self.count(t) > 0 for t in self.info_topics)

    @property
    def pairs(self) -> int:
        """Pairs (2D: frames) in the bag: the larger image count of the two cameras."""
        return max(self.count(t) for t in self.image_topics)

    def graph_topic(self, topic: str) -> str:
        return self.rename.get(topic, topic)

    def describe(self, calibration_dir: str | None, scale: float) -> str:
        """The first line ``process`` prints: what kind of job this is."""
        if not self.stereo:
            unit = f"metres ({scale:g} m/px)" if scale != 1.0 else "pixels"
            return (f"2D DIC job (one camera: {self.left}, {self.count(self.left)} frames); "
                    f"results in {unit}")
        cal = calibration_dir or f"the bag's {self.left_info} and {self.right_info}"
        return (f"stereo DIC job: {self.left} + {self.right}, {self.pairs} pairs; "
                f"calibration from {cal}")


def camera_info_topic(image_topic: str) -> str:
    """The camera_info beside an image topic (``/cam/right/image_rect`` -> ``/cam/right/
    camera_info``)."""
    return f"{image_topic.rsplit('/', 1)[0]}/camera_info"


def inspect_bag(bag: str | Path, namespace: str = topics.NAMESPACE, *,
                left_topic: str | None = None, right_topic: str | None = None,
                mode: str = "auto") -> BagInputs:
    """The topics to read from ``bag`` and whether it is a stereo job (see the module doc)."""
    from stereo_dic.ros.bag import bag_topics
    if mode not in MODES:
        raise InputError(f"unknown mode {mode!r}; use one of {', '.join(MODES)}")
    if mode == "2d" and right_topic:
        raise InputError("--right-topic names a second camera, --mode 2d asks for one; "
                         "drop one of them")
    present = bag_topics(bag)
    left = left_topic or topics.absolute(topics.REL_LEFT_IMAGE, namespace)
    right = right_topic or topics.absolute(topics.REL_RIGHT_IMAGE, namespace)
    images = sorted(t for t, (kind, _) in present.items() if kind == IMAGE_TYPE)
    found = (f"its image topics: {', '.join(images)}" if images else
             f"it has no image topic, only: {', '.join(sorted(present)) or 'nothing'}")
    if left not in present:
        hint = "; name the left camera's with --left-topic" if images else ""
        raise BagError(f"bag {bag} has no {left} topic; {found}{hint}")
    if present[left][1] == 0:
        raise BagError(f"bag {bag} has no message on {left}")
    stereo = _is_stereo(bag, present, left, right, found, mode=mode, named=bool(right_topic))
    return _inputs(present, left, right if stereo else None, namespace)


def _is_stereo(bag, present: dict, left: str, right: str, found: str, *, mode: str,
               named: bool) -> bool:
    if mode == "2d":
        return False
    if present.get(right, ("", 0))[1] > 0:
        return True
    if mode == "stereo" or named:
        raise BagError(f"bag {bag} has no message on {right}; {found}; name the right "
                       "camera's with --right-topic")
    images = [t for t, (kind, n) in present.items() if kind == IMAGE_TYPE and n and t != left]
    infos = [t for t, (kind, n) in present.items() if kind == INFO_TYPE and n]
    why = (f"a second image topic ({images[0]})" if images else
           f"two cameras' camera_info ({', '.join(sorted(infos))})" if len(infos) >= 2 else "")
    if why:
        raise BagError(f"bag {bag} has {why} but no {right}, so its mode is unclear; {found}; "
                       "name the cameras with --left-topic/--right-topic for a stereo job, or "
                       f"pass --mode 2d to track {left} alone")
    return False


def _inputs(present: dict, left: str, right: str | None, namespace: str) -> BagInputs:
    ns_topic = {"left": topics.absolute(topics.REL_LEFT_IMAGE, namespace),
                "right": topics.absolute(topics.REL_RIGHT_IMAGE, namespace),
                "left_info": topics.absolute(topics.REL_LEFT_INFO, namespace),
                "right_info": topics.absolute(topics.REL_RIGHT_INFO, namespace)}
    left_info = camera_info_topic(left)
    right_info = camera_info_topic(right or ns_topic["right"])
    rename = {left: ns_topic["left"], left_info: ns_topic["left_info"]}
    if right is not None:
        rename.update({right: ns_topic["right"], right_info: ns_topic["right_info"]})
    return BagInputs(right is not None, left, right, left_info, right_info, present, rename)


# ------------------------------------------------------------------------ camera_info

def first_camera_infos(bag: str | Path, inputs: BagInputs) -> dict[str, Any]:
    """The first camera_info message of each camera ({'left': msg, 'right': msg})."""
    from stereo_dic.ros.bag import read_messages
    side_of = {inputs.left_info: "left", inputs.right_info: "right"}
    found: dict[str, Any] = {}
    for topic, _, msg in read_messages(bag, inputs.info_topics):
        found.setdefault(side_of[topic], msg)
        if len(found) == 2:
            break
    return found


def check_camera_infos(bag: str | Path, inputs: BagInputs, infos: dict[str, Any]) -> None:
    """InputError naming every camera whose camera_info cannot be used (both, if both are
    bad), and what to do about it."""
    from stereo_dic.core.calibration.calibration_io import rig_from_records
    from stereo_dic.ros.camera_info import record_from_camera_info, validate_camera_info
    problems = []
    for side, topic in (("left", inputs.left_info), ("right", inputs.right_info)):
        try:
            validate_camera_info(infos[side], source=topic)
        except InputError as exc:
            problems.append(str(exc))
    if not problems:
        try:
            rig_from_records(*(record_from_camera_info(infos[s]) for s in ("left", "right")),
                             sources=(inputs.left_info, inputs.right_info))
        except InputError as exc:
            problems.append(str(exc))
    if problems:
        raise InputError(f"bag {bag}: {'; '.join(problems)}; record a valid calibration in the "
                         "bag or pass --calibration DIR")


def record_camera_infos(folder: Path, infos: dict[str, Any]) -> None:
    """The calibration a bag carried, as DIR/left.yaml and DIR/right.yaml."""
    from stereo_dic.ros.camera_info import write_camera_yaml
    folder.mkdir(parents=True, exist_ok=True)
    for side, msg in infos.items():
        write_camera_yaml(folder / f"{side}.yaml", msg, side)
