"""Per-point arrays packed losslessly for the wire: byte-shuffled, then zlib-compressed.

What crosses the network between the camera host and the stereo node's host per pair is the
two tracks (docs/multihost.md). A track's float32 fields vary smoothly over the grid, so their
exponent and leading mantissa bytes repeat from point to point: stored byte plane by byte
plane (all first bytes, then all second bytes, ...) they compress well, while the noisy last
bytes stay as they are. Nothing is rounded: unpacked arrays are bit for bit the packed ones.

A packed message is a ``sensor_msgs/CompressedImage``, ROS' standard "header + format +
bytes" container (image_transport's compressedDepth uses it the same way): ``header`` is the
original's, ``format`` says what it holds (``stereo_dic/<kind>; rows=R; cols=C;
fields=u:<f4,...`` and any ``key=value`` of the sender), ``data`` the compressed planes.
"""
from __future__ import annotations

import zlib
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from sensor_msgs.msg import CompressedImage
from std_msgs.msg import Header

from stereo_dic.core.limits import MAX_CLOUD_POINTS, bounded_count
from stereo_dic.errors import MessageConversionError

PREFIX = "stereo_dic/"
LEVEL = 1  # zlib's fastest: 2-4 ms for a 12,000-point track, within 5 % of the best ratio
DTYPES = ("<f4", "<f8", "|u1", "<u4", "<i8")


@dataclass(frozen=True)
class Packed:
    """An unpacked message: its arrays (flat, by name), grid shape and the sender's keys."""

    header: Header
    arrays: dict[str, np.ndarray]
    grid_shape: tuple[int, int]
    meta: dict[str, str]


def pack(header: Header, kind: str, grid_shape: tuple[int, int],
         arrays: Mapping[str, np.ndarray], meta: Mapping[str, object] | None = None
         ) -> CompressedImage:
    """``arrays`` (flat, one value per grid point, dtypes of ``DTYPES``) as one message."""
    rows, cols = (int(v) for v in grid_shape)
    planes, fields = [], []
    for name, values in arrays.items():
        a = np.ascontiguousarray(np.asarray(values).ravel())
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        if a.dtype.str not in DTYPES or a.size != rows * cols:
            raise MessageConversionError(f"cannot pack {name}: {a.dtype.str} x {a.size} for a "
                                         f"{rows} x {cols} grid")
        planes.append(a.view(np.uint8).reshape(a.size, a.dtype.itemsize).T.tobytes())
        fields.append(f"{name}:{a.dtype.str}")
    keys = [f"rows={rows}", f"cols={cols}", "fields=" + ",".join(fields)]
    keys += [f"{k}={v}" for k, v in (meta or {}).items()]
    return CompressedImage(header=header, format=f"{PREFIX}{kind}; " + "; ".join(keys),
                           data=zlib.compress(b"".join(planes), LEVEL))


def unpack(msg: CompressedImage, kind: str) -> Packed:
    """The arrays of a ``pack``ed message of ``kind``; a message that is not one, or whose
    data does not match its format, is a ``MessageConversionError`` (never a crash)."""
    head, _, rest = msg.format.partition("; ")
    if head != PREFIX + kind:
        raise MessageConversionError(f"not a packed {kind}: format {msg.format[:60]!r}")
    meta = dict(item.partition("=")[::2] for item in rest.split("; ") if item)
    try:
        rows, cols = int(meta.pop("rows")), int(meta.pop("cols"))
        fields = [f.split(":") for f in meta.pop("fields").split(",")]
        dtypes = [(name, np.dtype(code)) for name, code in fields if code in DTYPES]
    except (KeyError, ValueError, TypeError) as exc:
        raise MessageConversionError(f"packed {kind}: bad format {msg.format[:80]!r}") from exc
    if len(dtypes) != len(fields):
        raise MessageConversionError(f"packed {kind}: unknown field type in {msg.format[:80]!r}")
    n = bounded_count(f"packed {kind} points", rows, cols, limit=MAX_CLOUD_POINTS)
    size = n * sum(d.itemsize for _, d in dtypes)
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(bytes(msg.data), size)
    except zlib.error as exc:
        raise MessageConversionError(f"packed {kind}: corrupt data ({exc})") from exc
    if len(raw) != size or inflater.unconsumed_tail or not inflater.eof:
        raise MessageConversionError(f"packed {kind}: {len(raw)} bytes of data, its format "
                                     f"says {size}")
    arrays, at = {}, 0
    for name, dtype in dtypes:
        width = n * dtype.itemsize
        plane = np.frombuffer(raw, np.uint8, width, at).reshape(dtype.itemsize, n)
        arrays[name] = np.ascontiguousarray(plane.T).view(dtype).ravel()
        at += width
    return Packed(msg.header, arrays, (rows, cols), meta)
