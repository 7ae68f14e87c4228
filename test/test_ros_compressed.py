"""sensor_msgs/CompressedImage: lossless round trips, JPEG detection, bounded and safe decoding,
one transport per camera."""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import CompressedImage, Image

from stereo_dic.errors import MessageConversionError
from stereo_dic.ros.image import (
    ImageTransports,
    array_to_image,
    compress_image,
    decompress_image,
    image_to_gray,
    is_lossy,
)


def speckle(dtype, shape=(48, 64), seed=1) -> np.ndarray:
    top = np.iinfo(dtype).max
    return np.random.default_rng(seed).integers(0, top + 1, shape).astype(dtype)


@pytest.mark.parametrize("fmt", ["png", "tiff"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_png_and_tiff_come_back_bit_for_bit(fmt, dtype):
    pixels = speckle(dtype)
    msg = array_to_image(pixels, stamp_ns=1_500_000_123, frame_id="left_camera_optical_frame")
    packed = compress_image(msg, fmt)
    assert isinstance(packed, CompressedImage) and not is_lossy(packed)
    assert packed.format.endswith(f"{fmt} compressed {msg.encoding}")
    back = decompress_image(packed)
    assert isinstance(back, Image) and back.encoding == msg.encoding
    assert back.header.stamp == msg.header.stamp and back.header.frame_id == msg.header.frame_id
    np.testing.assert_array_equal(image_to_gray(back), pixels)


def test_jpeg_is_lossy_and_close():
    pixels = cv2.GaussianBlur(speckle(np.uint8), (0, 0), 1.5)  # a speckle-like texture
    packed = compress_image(array_to_image(pixels), "jpeg", jpeg_quality=95)
    assert is_lossy(packed)
    error = image_to_gray(decompress_image(packed)).astype(int) - pixels
    assert 0 < np.abs(error).max() <= 8 and np.abs(error).mean() < 1.5


@pytest.mark.parametrize("data", [b"", b"not an image at all", b"\x89PNG\r\n\x1a\n" + b"\0" * 40,
                                  b"\xff\xd8\xff\xe0" + b"\x01" * 100])
def test_a_bad_payload_is_a_conversion_error(data):
    msg = CompressedImage(format="png", data=data)
    with pytest.raises(MessageConversionError):
        decompress_image(msg)


def _png_header(width: int, height: int) -> bytes:
    """A PNG that claims ``width`` x ``height`` grey pixels and holds almost nothing."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(
            ">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0"))
            + chunk(b"IEND", b""))


def test_an_absurd_size_is_refused_before_decoding():
    msg = CompressedImage(format="png", data=_png_header(100_000, 100_000))
    with pytest.raises(MessageConversionError, match="exceeds the limit"):
        decompress_image(msg)


def test_one_transport_per_camera_and_a_warning_for_jpeg():
    got, warned = [], []
    images = ImageTransports("left/image_raw", got.append, warned.append)
    raw = array_to_image(speckle(np.uint8), stamp_ns=1)
    images(compress_image(raw, "png"))  # the first message chooses the transport
    images(raw)  # the same frame raw (image_transport publishes both): ignored
    assert len(got) == 1 and images.ignored == 1 and not warned
    np.testing.assert_array_equal(image_to_gray(got[0]), image_to_gray(raw))
    jpeg_camera = ImageTransports("right/image_raw", got.append, warned.append)
    for _ in range(3):
        jpeg_camera(compress_image(raw, "jpeg"))
    assert len(warned) == 1 and "right/image_raw/compressed: JPEG" in warned[0]


@pytest.mark.parametrize("fmt", ["png", "tiff", "jpeg"])
def test_a_truncated_file_is_refused(fmt):
    packed = compress_image(array_to_image(speckle(np.uint8)), fmt)
    packed.data = packed.data[: len(packed.data) // 2]
    with pytest.raises(MessageConversionError):
        decompress_image(packed)


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300), st.sampled_from([b"", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff",
                                                 b"II*\x00", b"MM\x00*"]))
def test_fuzzed_payloads_raise_only_conversion_errors(data, magic):
    try:
        decompress_image(CompressedImage(format="png", data=magic + data))
    except MessageConversionError:
        pass
