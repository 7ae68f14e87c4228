"""What a tracker sends the stereo node so that the images stay where the cameras are.

The stereo node's inputs per pair are small (docs/multihost.md):

- ``<camera>/dic/image_header``: every image the camera's first tracker (tile 0) received,
  as a ``sensor_msgs/Image`` without pixels (header, size, encoding; ``data`` empty): the
  stereo node pairs and paces from these as it did from the images.
- ``<camera>/dic/track_packed``: the track without its reference positions (the stereo node
  has them: the left grid, the seeds), byte-shuffled and compressed (``ros/packed.py``), with
  a CRC of the positions so that a tracker on another reference is still told apart.
- ``<camera>/dic/image_stats``: the rig-health image statistics
  (``core.stereo.rig_health.point_samples``) of the image the tracker tracked, at its
  current points, on its reference frame and on the frames the stereo node asks them for.
"""
from __future__ import annotations

import zlib
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
from sensor_msgs.msg import CompressedImage, Image, PointCloud2
from std_msgs.msg import Header

from stereo_dic.core.stereo.rig_health import PointSamples
from stereo_dic.errors import MessageConversionError
from stereo_dic.ros import packed, pointcloud

TRACK_KIND = "track"
STATS_KIND = "image_stats"
_TRACK_FLOATS = ("u", "v", "zncc")


def image_header(msg: Image) -> Image:
    """``msg`` without its pixels (what the stereo node needs of every image)."""
    return Image(header=msg.header, height=msg.height, width=msg.width,
                 encoding=msg.encoding, is_bigendian=msg.is_bigendian, step=msg.step)


class HeldAnnouncements:
    """The announcements a tracker makes while nobody subscribes to them yet, held (the
    newest ``kept``) and sent once a subscriber is there.

    A tracker that was just (re)started receives images at once, while the stereo node may not
    have discovered its announcement publisher yet; a volatile message sent then is lost, and
    its pair never forms. A transient-local topic would also hand its history to a stereo node
    that restarts, which then published pairs it had published before; this holds only what
    nobody has received. ROS-free: ``heard()`` says whether a subscriber is matched."""

    def __init__(self, send: Callable[[Any], None], heard: Callable[[], bool],
                 kept: int = 10) -> None:
        self._send, self._heard = send, heard
        self._held: deque = deque(maxlen=kept)

    def announce(self, msg: Any) -> None:
        self._held.append(msg)
        self.flush()

    def flush(self) -> None:
        """Send what is held if a subscriber is there (also called by a timer: the stream may
        have stopped with announcements still held)."""
        if self._held and self._heard():
            while self._held:
                self._send(self._held.popleft())

    @property
    def held(self) -> int:
        return len(self._held)


def _xy_crc(x: np.ndarray, y: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(np.c_[x, y], dtype="<f4").tobytes())


def pack_track(cloud: PointCloud2) -> CompressedImage:
    """A track cloud (``clouds.make``) for the wire: everything but x, y, plus their CRC over
    the valid points."""
    a = pointcloud.cloud_to_arrays(cloud)
    valid = np.asarray(a["valid"]).ravel() != 0
    arrays = {name: np.asarray(a[name], "<f4").ravel() for name in _TRACK_FLOATS}
    arrays |= {"valid": np.asarray(a["valid"], "u1").ravel(),
               "id": np.asarray(a["id"], "<u4").ravel()}
    crc = _xy_crc(np.asarray(a["x"]).ravel()[valid], np.asarray(a["y"]).ravel()[valid])
    return packed.pack(cloud.header, TRACK_KIND, (cloud.height, cloud.width), arrays,
                       {"xy_crc32": crc})


def unpack_track(msg: CompressedImage, reference_px: np.ndarray | None
                 ) -> tuple[Header, dict[str, np.ndarray], tuple[int, int]] | None:
    """A packed track as ``clouds.read`` gives the cloud (float64 fields, valid, id), its x, y
    the float32 ``reference_px`` (N, 2) of its point ids; None when those are not the
    positions it was tracked from (a tracker on another reference, or none known yet)."""
    p = packed.unpack(msg, TRACK_KIND)
    missing = [n for n in (*_TRACK_FLOATS, "valid", "id") if n not in p.arrays]
    if missing:
        raise MessageConversionError(f"packed track lacks field(s) {', '.join(missing)}; has "
                                     f"{', '.join(p.arrays)}")
    ids = p.arrays["id"].astype(np.int64)
    valid = p.arrays["valid"] != 0
    if reference_px is None or (ids.size and ids.max() >= len(reference_px)):
        return None
    ref = np.asarray(reference_px, dtype=np.float32)[ids]
    if _xy_crc(ref[valid, 0], ref[valid, 1]) != int(p.meta.get("xy_crc32", -1)):
        return None
    out = {"x": np.where(valid, ref[:, 0], np.nan).astype(np.float64),
           "y": np.where(valid, ref[:, 1], np.nan).astype(np.float64)}
    out |= {name: p.arrays[name].astype(np.float64) for name in _TRACK_FLOATS}
    for name in ("x", "y", *_TRACK_FLOATS):
        valid &= np.isfinite(out[name])
    out |= {"valid": valid, "id": ids}
    return p.header, out, p.grid_shape


def pack_stats(header: Header, grid_shape: tuple[int, int], ids: np.ndarray,
               samples: PointSamples) -> CompressedImage:
    """A tracker's image statistics of one frame (its tile's points, by id)."""
    return packed.pack(header, STATS_KIND, grid_shape, {
        "point_mean": np.asarray(samples.point_means, "<f4"),
        "id": np.asarray(ids, "<u4")}, {
        "gradient": repr(samples.gradient), "coarse_gradient": repr(samples.coarse_gradient),
        "count": samples.count})


def unpack_stats(msg: CompressedImage) -> tuple[Header, np.ndarray, PointSamples]:
    """(header, ids, samples) of ``pack_stats``; the float32 point means are exact (they
    are sums of grey levels in float32)."""
    p = packed.unpack(msg, STATS_KIND)
    try:
        samples = PointSamples(p.arrays["point_mean"].astype(np.float64),
                               float(p.meta["gradient"]), float(p.meta["coarse_gradient"]),
                               int(p.meta["count"]))
    except (KeyError, ValueError) as exc:
        raise MessageConversionError(f"packed image_stats: missing {exc}") from None
    return p.header, p.arrays["id"].astype(np.int64), samples
