"""sensor_msgs/Image <-> numpy: every encoding both ways, padding, byte order, bad messages."""
from __future__ import annotations

import array

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import Image

from stereo_dic.errors import InputError, MessageConversionError
from stereo_dic.ros.image import (
    ENCODINGS,
    array_to_image,
    image_to_array,
    image_to_gray,
    ns_to_stamp,
    stamp_to_ns,
)

RNG = np.random.default_rng(2)
PLAIN = [e for e, info in ENCODINGS.items() if not info.bayer]
BAYER = [e for e, info in ENCODINGS.items() if info.bayer]


def random_pixels(encoding: str, h: int = 7, w: int = 9) -> np.ndarray:
    info = ENCODINGS[encoding]
    shape = (h, w) if info.channels == 1 else (h, w, info.channels)
    if info.dtype.kind == "f":
        return RNG.normal(size=shape).astype(info.dtype)
    return RNG.integers(0, np.iinfo(info.dtype).max, size=shape, endpoint=True,
                        dtype=info.dtype)


def make_msg(pixels: np.ndarray, encoding: str, *, pad: int = 0, big: bool = False) -> Image:
    """An Image built by hand (not with array_to_image), with row padding and byte order."""
    h, w = pixels.shape[:2]
    dt = pixels.dtype.newbyteorder(">" if big else "<")
    rows = pixels.astype(dt).reshape(h, -1).view(np.uint8)
    padded = np.zeros((h, rows.shape[1] + pad), np.uint8)
    padded[:, : rows.shape[1]] = rows
    padded[:, rows.shape[1]:] = 0xAB  # garbage in the padding must not leak into pixels
    msg = Image(height=h, width=w, encoding=encoding, is_bigendian=int(big),
                step=padded.shape[1])
    msg.data = array.array("B", padded.tobytes())
    return msg


@pytest.mark.parametrize("encoding", PLAIN)
def test_round_trip_every_plain_encoding(encoding):
    pixels = random_pixels(encoding)
    msg = array_to_image(pixels, encoding, stamp_ns=1_500_000_007, frame_id="cam")
    assert (msg.height, msg.width, msg.encoding) == (7, 9, encoding)
    assert msg.step == 9 * ENCODINGS[encoding].channels * pixels.dtype.itemsize
    assert stamp_to_ns(msg.header.stamp) == 1_500_000_007 and msg.header.frame_id == "cam"
    back = image_to_array(msg)
    assert back.dtype == pixels.dtype and back.shape == pixels.shape
    np.testing.assert_array_equal(back, pixels)


@pytest.mark.parametrize("encoding", PLAIN)
@pytest.mark.parametrize("pad", [0, 3])
@pytest.mark.parametrize("big", [False, True])
def test_reads_padding_and_byte_order(encoding, pad, big):
    pixels = random_pixels(encoding)
    back = image_to_array(make_msg(pixels, encoding, pad=pad, big=big))
    np.testing.assert_array_equal(back, pixels)
    assert back.dtype.isnative


def test_read_is_a_view_of_the_message_data():
    msg = make_msg(random_pixels("mono8"), "mono8", pad=5)
    view = image_to_array(msg)
    assert np.shares_memory(view, np.frombuffer(msg.data, np.uint8))


def test_default_encodings_follow_dtype_and_channels():
    cases = {(np.uint8, ()): "mono8", (np.uint16, ()): "mono16", (np.float32, ()): "32FC1",
             (np.uint8, (3,)): "bgr8", (np.uint16, (3,)): "bgr16", (np.uint8, (4,)): "bgra8"}
    for (dtype, extra), encoding in cases.items():
        assert array_to_image(np.zeros((2, 3, *extra), dtype)).encoding == encoding


def test_array_to_image_accepts_non_contiguous_and_swapped_input():
    pixels = random_pixels("mono16", 10, 12)
    strided = pixels[::2, ::3]
    np.testing.assert_array_equal(image_to_array(array_to_image(strided)), strided)
    swapped = pixels.astype(">u2")
    msg = array_to_image(swapped)
    assert msg.is_bigendian == 0
    np.testing.assert_array_equal(image_to_array(msg), pixels)


def mosaic(bgr: np.ndarray, pattern: str) -> np.ndarray:
    """Sample a BGR image on a Bayer pattern such as 'rggb' (top-left 2x2 cell, row-major)."""
    channel = {"b": 0, "g": 1, "r": 2}
    out = np.empty(bgr.shape[:2], bgr.dtype)
    for k, colour in enumerate(pattern):
        dy, dx = divmod(k, 2)
        out[dy::2, dx::2] = bgr[dy::2, dx::2, channel[colour]]
    return out


@pytest.mark.parametrize("encoding", BAYER)
def test_bayer_debayers_to_the_right_colour(encoding):
    dtype = ENCODINGS[encoding].dtype
    scale = 1 if dtype == np.uint8 else 200
    colour = np.array([40, 120, 220]) * scale  # B, G, R all different: a wrong pattern shows
    bgr = np.broadcast_to(colour.astype(dtype), (16, 20, 3))
    raw = mosaic(bgr, encoding.removeprefix("bayer_")[:4])
    msg = array_to_image(raw, encoding)
    out = image_to_array(msg)
    assert out.shape == (16, 20, 3) and out.dtype == dtype
    np.testing.assert_array_equal(out[2:-2, 2:-2], bgr[2:-2, 2:-2])
    grey = image_to_gray(msg)
    expected = cv2.cvtColor(np.ascontiguousarray(bgr), cv2.COLOR_BGR2GRAY)
    assert grey.shape == (16, 20)
    assert np.abs(grey[2:-2, 2:-2].astype(int) - expected[2:-2, 2:-2]).max() <= 1 * scale
    # a padded, byte-swapped mosaic debayers the same
    np.testing.assert_array_equal(image_to_array(make_msg(raw, encoding, pad=2, big=True)), out)


@pytest.mark.parametrize("encoding", ["bgr8", "rgb8", "bgr16", "rgb16", "bgra8", "rgba8"])
def test_colour_to_gray_uses_the_channel_order(encoding):
    dtype = ENCODINGS[encoding].dtype
    order = encoding.rstrip("0123456789")
    bgr = {"b": 10, "g": 20, "r": 250, "a": 255}
    pixel = np.array([bgr[c] for c in order], dtype)
    img = np.broadcast_to(pixel, (3, 4, len(order)))
    grey = image_to_gray(array_to_image(img, encoding))
    expected = round(0.299 * 250 + 0.587 * 20 + 0.114 * 10)
    assert grey.shape == (3, 4) and grey.dtype == dtype
    assert abs(int(grey[0, 0]) - expected) <= 1


def test_gray_of_mono_is_the_pixels():
    pixels = random_pixels("mono16")
    np.testing.assert_array_equal(image_to_gray(make_msg(pixels, "mono16", pad=2)), pixels)


def bad(msg: Image, match: str) -> None:
    with pytest.raises(MessageConversionError, match=match):
        image_to_array(msg)
    with pytest.raises(MessageConversionError, match=match):
        image_to_gray(msg)


def test_malformed_messages_raise_one_clear_error():
    good = make_msg(random_pixels("mono16"), "mono16", pad=2)
    short = make_msg(random_pixels("mono16"), "mono16", pad=2)
    short.data = short.data[:-1]
    bad(short, "fewer than step\\*height")
    narrow = make_msg(random_pixels("mono16"), "mono16")
    narrow.step = good.width * 2 - 1
    bad(narrow, "smaller than width")
    unknown = make_msg(random_pixels("mono8"), "yuv422_weird")
    bad(unknown, "unsupported image encoding 'yuv422_weird'")
    bad(Image(encoding="mono8"), "zero size")
    huge = Image(height=100_000, width=100_000, encoding="mono8", step=100_000)
    bad(huge, "exceeds the limit")  # checked before touching (or allocating) any data
    with pytest.raises(MessageConversionError, match="exceeds"):
        image_to_array(good, max_pixels=10)
    assert issubclass(MessageConversionError, InputError)


def test_array_to_image_rejects_mismatched_arrays():
    with pytest.raises(MessageConversionError, match="needs 3 channel"):
        array_to_image(np.zeros((2, 2), np.uint8), "bgr8")
    with pytest.raises(MessageConversionError, match="uint16"):
        array_to_image(np.zeros((2, 2), np.uint8), "mono16")
    with pytest.raises(MessageConversionError, match="no image encoding"):
        array_to_image(np.zeros((2, 2), np.int64))
    with pytest.raises(MessageConversionError, match="shape"):
        array_to_image(np.zeros((0, 3), np.uint8))


def test_stamps_round_trip_and_range():
    for ns in (0, 1, 999_999_999, 1_000_000_000, 1_734_000_000_123_456_789):
        stamp = ns_to_stamp(ns)
        assert stamp_to_ns(stamp) == ns and 0 <= stamp.nanosec < 1_000_000_000
    with pytest.raises(InputError):
        ns_to_stamp(-1)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(height=st.integers(0, 12), width=st.integers(0, 12), step=st.integers(0, 80),
       encoding=st.sampled_from([*ENCODINGS, "mono7", ""]), big=st.integers(0, 1),
       data=st.binary(max_size=600))
def test_fuzz_never_crashes_with_anything_else(height, width, step, encoding, big, data):
    msg = Image(height=height, width=width, step=step, encoding=encoding, is_bigendian=big)
    msg.data = array.array("B", data)
    for convert in (image_to_array, image_to_gray):
        try:
            out = convert(msg)
        except MessageConversionError:
            continue
        assert out.shape[:2] == (height, width)
