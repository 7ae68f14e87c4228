"""sensor_msgs/CameraInfo <-> CameraModel / StereoRig <-> camera_calibration_parsers YAML.

A thin message layer: the YAML format, its validation and the stereo rectification live in
the ROS-free :mod:`stereo_dic.core.calibration.calibration_io` (on :class:`CameraRecord`);
this module only converts CameraInfo messages to and from those records and adds header and
frame ids.

Stereo convention (ROS, as OpenCV's stereoRectify produces it): each camera's ``R`` rotates
its optical frame into the common rectified frame; ``P = K' [I | t]`` with ``t = 0`` for the
left camera and ``P[0, 3] = -fx' * baseline`` for the right one.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from sensor_msgs.msg import CameraInfo

from stereo_dic.core.calibration import calibration_io as cio
from stereo_dic.core.calibration.calibration_io import (  # noqa: F401 - re-exported, the ROS-side names
    LEFT_YAML,
    RIGHT_YAML,
    CameraRecord,
    load_calibration_dir,
    read_camera_name,
)
from stereo_dic.core.stereo.camera import CameraModel, StereoRig
from stereo_dic.ros.image import ns_to_stamp
from stereo_dic.ros.topics import LEFT_FRAME, RIGHT_FRAME


def camera_info_from_record(record: CameraRecord, *, stamp_ns: int = 0,
                            frame_id: str = "") -> CameraInfo:
    """The CameraInfo message of a record (the camera name has no field in CameraInfo)."""
    info = CameraInfo()
    info.header.stamp = ns_to_stamp(stamp_ns)
    info.header.frame_id = frame_id
    info.width, info.height = record.width, record.height
    info.distortion_model = record.distortion_model
    info.d = record.D.tolist()
    info.k = record.K.ravel().tolist()
    info.r = record.R.ravel().tolist()
    info.p = record.P.ravel().tolist()
    return info


def record_from_camera_info(info: CameraInfo, camera_name: str = "") -> CameraRecord:
    """The record of a CameraInfo message (not validated: see validate_camera_info)."""
    return CameraRecord(int(info.width), int(info.height), list(info.k), list(info.d),
                        info.distortion_model, list(info.r), list(info.p), camera_name)


def calibration_key(info: CameraInfo) -> tuple:
    """What a CameraInfo says about its camera (not the header): equal keys, equal cameras.
    A driver repeats the same CameraInfo with every image; comparing keys skips re-checking
    and rebuilding the rig for each (~1 ms per pair)."""
    return (int(info.width), int(info.height), info.distortion_model, tuple(info.d),
            tuple(info.k), tuple(info.r), tuple(info.p), int(info.binning_x),
            int(info.binning_y))


def camera_info_from_model(cam: CameraModel, *, R_rect=None, P=None, stamp_ns: int = 0,
                           frame_id: str = "") -> CameraInfo:
    """CameraInfo of one camera; R defaults to identity and P to [K | 0] (a mono camera)."""
    return camera_info_from_record(cio.record_from_model(cam, R=R_rect, P=P),
                                   stamp_ns=stamp_ns, frame_id=frame_id)


def stereo_camera_infos(rig: StereoRig, *, stamp_ns: int = 0,
                        alpha: float = 0.0) -> tuple[CameraInfo, CameraInfo]:
    """(left, right) CameraInfo with R, P from cv2.stereoRectify (zero disparity at infinity)."""
    left, right = cio.stereo_rectification(rig, alpha=alpha)
    return (camera_info_from_record(left, stamp_ns=stamp_ns, frame_id=LEFT_FRAME),
            camera_info_from_record(right, stamp_ns=stamp_ns, frame_id=RIGHT_FRAME))


def camera_model_from_info(info: CameraInfo, *, name: str = "camera") -> CameraModel:
    """Intrinsics and distortion of a CameraInfo (pose at the origin)."""
    return cio.camera_model_from_record(record_from_camera_info(info), name=name,
                                        source="CameraInfo")


def rig_from_camera_infos(left_info: CameraInfo, right_info: CameraInfo) -> StereoRig:
    """Raw (unrectified) stereo extrinsics from a ROS stereo CameraInfo pair."""
    return cio.rig_from_records(record_from_camera_info(left_info),
                                record_from_camera_info(right_info),
                                sources=("the left CameraInfo", "the right CameraInfo"))


def validate_camera_info(info: CameraInfo, *, source: str = "CameraInfo") -> None:
    """InputError unless sizes, focal lengths and coefficients make a usable camera."""
    cio.validate_record(record_from_camera_info(info), source=source)


def camera_yaml_text(info: CameraInfo, camera_name: str) -> str:
    """The camera_calibration_parsers YAML of one CameraInfo."""
    return cio.camera_yaml_text(record_from_camera_info(info, camera_name))


def write_camera_yaml(path: str | Path, info: CameraInfo, camera_name: str) -> None:
    """Write atomically (temporary file, then rename), so a failure leaves no partial file."""
    cio.write_camera_yaml(path, record_from_camera_info(info, camera_name))


def read_camera_yaml(path: str | Path) -> CameraInfo:
    """camera_calibration_parsers YAML -> CameraInfo (validated; InputError on bad files)."""
    return camera_info_from_record(cio.read_camera_yaml(path))


def save_calibration_dir(directory: str | Path, rig: StereoRig, *,
                         alpha: float = 0.0) -> tuple[CameraInfo, CameraInfo]:
    """Write DIR/left.yaml and DIR/right.yaml for a rig; returns the two CameraInfos."""
    left, right = cio.save_calibration_dir(directory, rig, alpha=alpha)
    return (camera_info_from_record(left, frame_id=LEFT_FRAME),
            camera_info_from_record(right, frame_id=RIGHT_FRAME))


def uncalibrated(info: CameraInfo) -> bool:
    """A camera_info of a driver that has no calibration: K all zero (ROS's convention for an
    uncalibrated camera). That is no calibration yet, not a bad message."""
    return not any(info.k)


def calibration_sources(node, info_topics: Sequence[str]) -> tuple[str, str | None]:
    """Who publishes each camera_info ``node`` subscribes (live graph), in words, and a
    ``calibration_sources`` warning when a topic has more than one publisher (a driver and a
    calibration node both publishing: the graph must use one calibration source)."""
    found: dict[str, list[str]] = {}
    for topic in info_topics:
        name = node.resolve_topic_name(topic)
        found[name] = sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                              for i in node.get_publishers_info_by_topic(name)})
    text = ", ".join(f"{t} from {', '.join(p) or 'no publisher yet'}" for t, p in found.items())
    doubled = {t: p for t, p in found.items() if len(p) > 1}
    if not doubled:
        return text, None
    return text, ("calibration_sources: " + ", ".join(
        f"{t} has {len(p)} publishers ({', '.join(p)})" for t, p in doubled.items()) +
        ": use one calibration source (the calibration node stores its result in drivers "
        "that offer <camera>/set_camera_info, else stop the other publisher)")
