"""Sizes bounded before anything is allocated: one image, one message, one cloud.

A message header can claim anything (a 100,000 x 100,000 image in a 16-byte message); these
checks compute the claimed size in Python integers and refuse it, naming the value and the
limit, before a buffer is made. ROS-free: the ROS conversions (``stereo_dic.ros.image``,
``stereo_dic.ros.pointcloud``) call them.
"""
from __future__ import annotations

from typing import Any

from stereo_dic.errors import InputError, MessageConversionError

#: one image (width * height): 200 Mpx, a 16k x 12k sensor with margin
MAX_IMAGE_PIXELS = 200_000_000
#: bytes of one message buffer we agree to hold (2 GiB)
MAX_MESSAGE_BYTES = 2 << 30
#: points of one PointCloud2 (the densest DIC grid is a point per pixel of a large sensor)
MAX_CLOUD_POINTS = 50_000_000
#: a params-file larger than this is not a params-file


def bounded_count(what: str, *dims: int, limit: int) -> int:
    """Product of ``dims`` (e.g. height, width, channels), or InputError before allocating.

    Each dimension must be a non-negative integer; the product is computed in Python
    integers, so a header claiming 100000 x 100000 pixels cannot overflow into a small number.
    """
    total = 1
    for d in dims:
        if isinstance(d, bool) or not isinstance(d, int) or d < 0:
            raise InputError(f"{what}: size {d!r} must be a non-negative integer")
        total *= d
    if total > limit:
        shown = " x ".join(str(d) for d in dims)
        raise InputError(f"{what}: {shown} = {total} exceeds the limit of {limit}; "
                         "refusing to allocate it")
    return total


def check_image_header(width: int, height: int, step: int, bytes_per_pixel: int, data_len: int,
                       *, max_pixels: int = MAX_IMAGE_PIXELS,
                       max_bytes: int = MAX_MESSAGE_BYTES) -> None:
    """MessageConversionError unless an image header describes a buffer that is sane and
    present (what ``stereo_dic.ros.image`` checks before it views the pixels)."""
    width, height, step = int(width), int(height), int(step)
    if width <= 0 or height <= 0:
        raise MessageConversionError(f"image has zero size ({width}x{height})")
    if width * height > max_pixels:
        raise MessageConversionError(f"image of {width}x{height} pixels exceeds the limit of "
                                     f"{max_pixels} pixels")
    _bounded("image buffer", step, height, limit=max_bytes)
    if step < width * bytes_per_pixel:
        raise MessageConversionError(
            f"image step {step} is smaller than width*channels*bytes = "
            f"{width * bytes_per_pixel}")
    if data_len < step * height:
        raise MessageConversionError(f"image data has {data_len} bytes, fewer than "
                                     f"step*height = {step * height}")


def check_cloud_header(msg: Any, *, max_points: int = MAX_CLOUD_POINTS,
                       max_bytes: int = MAX_MESSAGE_BYTES) -> int:
    """Number of points of a PointCloud2-like header, or MessageConversionError (checked
    before reading)."""
    h, w = int(msg.height), int(msg.width)
    n = _bounded("PointCloud2", h, w, limit=max_points)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    _bounded("PointCloud2 buffer", row_step, h, limit=max_bytes)
    if n and row_step < w * point_step:
        raise MessageConversionError(f"PointCloud2 row_step {row_step} < width*point_step = "
                                     f"{w * point_step}")
    needed = row_step * (h - 1) + w * point_step if n else 0
    if len(memoryview(msg.data).cast("B")) < needed:
        raise MessageConversionError(f"PointCloud2 data has {len(msg.data)} bytes, needs "
                                     f"{needed} for {h}x{w} points")
    return n


def _bounded(what: str, *dims: int, limit: int) -> int:
    try:
        return bounded_count(what, *dims, limit=limit)
    except InputError as exc:
        raise MessageConversionError(str(exc)) from None
