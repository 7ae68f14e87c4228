"""Default topic names (INTERFACE.md), in one place. Nodes use the relative names so a
namespace remaps them; bags and tools use the absolute defaults under ``NAMESPACE``."""
from __future__ import annotations

NAMESPACE = "/stereo"

# Relative names (resolved against the node namespace).
REL_LEFT_IMAGE = "left/image_raw"
REL_RIGHT_IMAGE = "right/image_raw"
REL_LEFT_INFO = "left/camera_info"
REL_RIGHT_INFO = "right/camera_info"
REL_LEFT_TRACK = "left/dic/track"
REL_RIGHT_TRACK = "right/dic/track"
REL_POINTS = "dic/points"
REL_STRAIN = "dic/strain"
REL_STRAIN2D = "left/dic/strain2d"
#: geometry_msgs/TransformStamped, latched: left_camera_optical_frame -> specimen
REL_SPECIMEN_TRANSFORM = "dic/specimen_transform"
# Between the nodes of the graph (docs/live.md): the reference pair and who tracks what.
REL_LEFT_REFERENCE = "left/dic/reference"
REL_LOAD_WRENCH = "load/wrench"  # the testing machine's load (docs/gauges.md)
REL_LOAD_FORCE = "load/force"
REL_SEEDS = "right/dic/seeds"
REL_REFERENCE_ID = "dic/reference_id"  # latched std_msgs/String (docs/live.md)


def image(camera: str) -> str:
    return f"{camera}/image_raw"


def camera_info(camera: str) -> str:
    return f"{camera}/camera_info"


def track(camera: str) -> str:
    return f"{camera}/dic/track"


def reference_image(camera: str) -> str:
    """The camera's image of the reference pair, latched by the stereo node."""
    return f"{camera}/dic/reference_image"


def track_request(camera: str) -> str:
    """std_msgs/Header: the stamp the camera's trackers are to track next."""
    return f"{camera}/dic/track_request"


def image_header(camera: str) -> str:
    """sensor_msgs/Image without pixels: the header and size of every image the camera's
    (first) tracker received, from which the stereo node pairs (docs/multihost.md)."""
    return f"{camera}/dic/image_header"


def track_packed(camera: str) -> str:
    """The camera's track, losslessly packed for the wire (``ros/packed.py``)."""
    return f"{camera}/dic/track_packed"


def image_stats(camera: str) -> str:
    """The rig-health image statistics of a tracked image, packed (``ros/packed.py``)."""
    return f"{camera}/dic/image_stats"


#: topics between the graph's nodes that are control or a second form of a result (the
#: packed track), never results themselves: ``stereo-dic process`` does not record them
BETWEEN_NODES = ("/dic/track_request", "/dic/image_header", "/dic/track_packed",
                 "/dic/image_stats")

#: track_request frame_id: measure the image statistics of this frame too
STATS_REQUEST = "image_statistics"

#: role -> relative name of each result topic that `stereo-dic process` records
RESULT_TOPICS: dict[str, str] = {
    "points": REL_POINTS, "strain": REL_STRAIN, "strain2d": REL_STRAIN2D,
    "left_track": REL_LEFT_TRACK, "right_track": REL_RIGHT_TRACK,
}


def absolute(relative: str, namespace: str = NAMESPACE) -> str:
    """Resolve a relative topic name against a namespace ('/stereo' + 'left/image_raw')."""
    return f"{namespace.rstrip('/')}/{relative}"


LEFT_IMAGE = absolute(REL_LEFT_IMAGE)
RIGHT_IMAGE = absolute(REL_RIGHT_IMAGE)
LEFT_INFO = absolute(REL_LEFT_INFO)
RIGHT_INFO = absolute(REL_RIGHT_INFO)
LEFT_TRACK = absolute(REL_LEFT_TRACK)
RIGHT_TRACK = absolute(REL_RIGHT_TRACK)
POINTS = absolute(REL_POINTS)
STRAIN = absolute(REL_STRAIN)
STRAIN2D = absolute(REL_STRAIN2D)
DIAGNOSTICS = "/diagnostics"  # absolute by ROS convention

LEFT_FRAME = "left_camera_optical_frame"
RIGHT_FRAME = "right_camera_optical_frame"
SPECIMEN_FRAME = "specimen"


def frame(camera: str) -> str:
    """The camera's optical frame (REP 103)."""
    return f"{camera}_camera_optical_frame"
