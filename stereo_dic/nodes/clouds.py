"""The PointCloud2 layouts the nodes exchange, on top of ``stereo_dic.ros.pointcloud``.

Every cloud is an organized grid (height = rows, width = cols) of points of interest; besides
the fields of ../shared/INTERFACE.md each carries ``id`` (uint32, the point's index in the
camera's full grid) so tiles of one grid can be merged. Invalid points are NaN with valid = 0.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from sensor_msgs.msg import PointCloud2

from stereo_dic.errors import MessageConversionError
from stereo_dic.ros import pointcloud

TRACK_FIELDS = ("x", "y", "u", "v", "zncc")
SEED_FIELDS = ("x", "y")
POINT_FIELDS = ("x", "y", "z", "dx", "dy", "dz", "zncc")
STRAIN_FIELDS = ("x", "y", "z", "exx", "eyy", "exy", "e1", "e2", "von_mises")
STRAIN2D_FIELDS = ("x", "y", "exx", "eyy", "exy", "e1", "e2", "von_mises")


def make(stamp, frame_id: str, grid_shape: tuple[int, int], floats: Mapping[str, np.ndarray],
         valid: np.ndarray, ids: np.ndarray | None = None) -> PointCloud2:
    """Organized cloud of float32 fields + valid (uint8) + id (uint32); NaN where invalid."""
    valid = np.asarray(valid, dtype=bool).ravel()
    n = valid.size
    fields: dict[str, np.ndarray] = {}
    for name, values in floats.items():
        a = np.asarray(values, dtype=np.float32).ravel().copy()
        a[~valid] = np.nan
        fields[name] = a
    fields["valid"] = valid.astype(np.uint8)
    fields["id"] = (np.arange(n, dtype=np.uint32) if ids is None
                    else np.asarray(ids, dtype=np.uint32).ravel())
    msg = pointcloud.arrays_to_cloud(fields, grid_shape=tuple(grid_shape), frame_id=frame_id)
    msg.header.stamp = stamp
    return msg


def read(msg: PointCloud2, names: tuple[str, ...]) -> tuple[dict[str, np.ndarray], tuple[int, int]]:
    """Float fields (float64), ``valid`` (bool) and ``id`` of a cloud, and its grid shape."""
    arrays = pointcloud.cloud_to_arrays(msg)
    missing = [n for n in (*names, "valid") if n not in arrays]
    if missing:
        raise MessageConversionError(
            f"PointCloud2 lacks field(s) {', '.join(missing)}; has {', '.join(arrays)}")
    out = {n: np.asarray(arrays[n], dtype=np.float64).ravel() for n in names}
    out["valid"] = np.asarray(arrays["valid"]).ravel().astype(bool)
    n = out["valid"].size
    out["id"] = (np.asarray(arrays["id"]).ravel().astype(np.int64) if "id" in arrays
                 else np.arange(n, dtype=np.int64))
    for name in names:
        out["valid"] &= np.isfinite(out[name])
    return out, (int(msg.height), int(msg.width))
