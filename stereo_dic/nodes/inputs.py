"""What ``stereo-dic process`` reads from a bag.

``inspect_bag`` chooses the job explicitly: a bag with the right camera's image topic is a
stereo job; one without it but with a second image topic or both cameras' camera_info is an
error naming the image topics found (a right camera recorded as ``right/image_rect`` must not
quietly turn the job into 2D DIC in pixels); otherwise it is a 2D job. ``--left-topic`` /
``--right-topic`` name the bag's topics, which are delivered under the graph's fixed names
(``BagInputs.rename``), each camera's camera_info being the ``camera_info`` beside its images
(the image_transport convention). A camera recorded as sensor_msgs/CompressedImage
(``<camera>/image_raw/compressed``, found by default when ``image_raw`` is absent) is delivered
as the graph's ``<camera>/image_raw/compressed``, which the nodes decode; a JPEG one is named
in the job's line with a warning (lossy compression biases DIC).

What became of each pair (``PairLedger``) is kept by ``stereo_dic.record.ledger``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stereo_dic.errors import BagError, InputError
from stereo_dic.ros import topics

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)
COMPRESSED = "/compressed"  # image_transport's topic of a camera's compressed images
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
    lossy: tuple[str, ...] = ()  # JPEG image topics
    load_topics: tuple[str, ...] = ()  # the testing machine's load, when the bag has it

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
                    f"results in {unit}{self._lossy_warning()}")
        cal = calibration_dir or f"the bag's {self.left_info} and {self.right_info}"
        return (f"stereo DIC job: {self.left} + {self.right}, {self.pairs} pairs; "
                f"calibration from {cal}{self._lossy_warning()}")

    def _lossy_warning(self) -> str:
        from stereo_dic.ros.image import JPEG_WARNING
        return "".join("\nwarning: " + JPEG_WARNING.format(topic=t) for t in self.lossy)


def camera_info_topic(image_topic: str) -> str:
    """The camera_info beside an image topic (``/cam/right/image_rect`` -> ``/cam/right/
    camera_info``; ``/cam/right/image_raw/compressed`` -> ``/cam/right/camera_info``)."""
    return f"{image_topic.removesuffix(COMPRESSED).rsplit('/', 1)[0]}/camera_info"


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
    left = left_topic or _default_image(present, topics.REL_LEFT_IMAGE, namespace)
    right = right_topic or _default_image(present, topics.REL_RIGHT_IMAGE, namespace)
    images = sorted(t for t, (kind, _) in present.items() if kind in IMAGE_TYPES)
    found = (f"its image topics: {', '.join(images)}" if images else
             f"it has no image topic, only: {', '.join(sorted(present)) or 'nothing'}")
    if left not in present:
        hint = "; name the left camera's with --left-topic" if images else ""
        raise BagError(f"bag {bag} has no {left} topic; {found}{hint}")
    if present[left][1] == 0:
        raise BagError(f"bag {bag} has no message on {left}")
    stereo = _is_stereo(bag, present, left, right, found, mode=mode, named=bool(right_topic))
    inputs = _inputs(present, left, right if stereo else None, namespace)
    return _with_lossy(bag, inputs)


def _default_image(present: dict, relative: str, namespace: str) -> str:
    """``<ns>/<camera>/image_raw``, or its compressed topic when only that was recorded."""
    raw = topics.absolute(relative, namespace)
    compressed = raw + COMPRESSED
    if raw not in present and present.get(compressed, ("", 0))[0] == COMPRESSED_TYPE:
        return compressed
    return raw


def _with_lossy(bag, inputs: BagInputs) -> BagInputs:
    """``inputs`` naming its JPEG topics (their first message tells)."""
    from dataclasses import replace

    from stereo_dic.ros.bag import read_messages
    from stereo_dic.ros.image import is_lossy
    lossy = []
    for topic in inputs.image_topics:
        if inputs.present[topic][0] == COMPRESSED_TYPE:
            first = next(iter(read_messages(bag, [topic])), None)
            if first is not None and is_lossy(first[2]):
                lossy.append(topic)
    return replace(inputs, lossy=tuple(lossy)) if lossy else inputs


def _is_stereo(bag, present: dict, left: str, right: str, found: str, *, mode: str,
               named: bool) -> bool:
    if mode == "2d":
        return False
    if present.get(right, ("", 0))[1] > 0:
        return True
    if mode == "stereo" or named:
        raise BagError(f"bag {bag} has no message on {right}; {found}; name the right "
                       "camera's with --right-topic")
    images = [t for t, (kind, n) in present.items() if kind in IMAGE_TYPES and n and t != left]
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

    def graph_name(topic: str, side: str) -> str:  # the nodes subscribe both transports
        compressed = present[topic][0] == COMPRESSED_TYPE
        return ns_topic[side] + (COMPRESSED if compressed else "")
    rename = {left: graph_name(left, "left"), left_info: ns_topic["left_info"]}
    if right is not None:
        rename.update({right: graph_name(right, "right"), right_info: ns_topic["right_info"]})
    load = tuple(t for t in (topics.absolute(r, namespace) for r in (topics.REL_LOAD_WRENCH,
                                                                     topics.REL_LOAD_FORCE))
                 if t in present)
    return BagInputs(right is not None, left, right, left_info, right_info, present, rename,
                     load_topics=load)


def camera_remaps(left_topic: str | None, right_topic: str | None) -> dict[str, str]:
    """ROS remap rules that take a live graph's camera topics to a driver's layout
    (``--left-topic /cam0/image_raw``: ``left/image_raw``, its ``/compressed``, the
    ``camera_info`` beside it and ``set_camera_info``), as ``process`` reads a bag's."""
    rules: dict[str, str] = {}
    for side, topic in (("left", left_topic), ("right", right_topic)):
        if not topic:
            continue
        if not topic.startswith("/"):
            raise InputError(f"--{side}-topic {topic!r}: give the absolute topic name "
                             "(e.g. /cam0/image_raw)")
        raw = topic.removesuffix(COMPRESSED)
        beside = camera_info_topic(raw).rsplit("/", 1)[0]
        rules.update({f"{side}/image_raw": raw, f"{side}/image_raw{COMPRESSED}": raw + COMPRESSED,
                      f"{side}/camera_info": f"{beside}/camera_info",
                      f"{side}/set_camera_info": f"{beside}/set_camera_info"})
    return rules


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
