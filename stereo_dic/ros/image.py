"""sensor_msgs/Image <-> numpy, and builtin_interfaces/Time <-> integer nanoseconds.

Reading is zero-copy where the layout allows it: the returned array is a strided view of
``msg.data`` (so it shares memory with the message; copy it if the message will be reused).
Byte-swapping (``is_bigendian`` on a little-endian host) and debayering make a copy.

sensor_msgs/CompressedImage (image_transport's ``<camera>/image_raw/compressed``) is decoded
with OpenCV (``decompress_image``): PNG and TIFF are lossless (8 and 16 bit come back bit for
bit), JPEG is lossy (``is_lossy``; docs/ros-plumbing.md says what it costs DIC). The size in
the file's header is checked against ``core.limits`` before OpenCV allocates the pixels.
"""
from __future__ import annotations

import array
import io
import sys
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CompressedImage, Image

from stereo_dic.core.limits import MAX_IMAGE_PIXELS, MAX_MESSAGE_BYTES, check_image_header
from stereo_dic.errors import InputError, MessageConversionError

DEFAULT_MAX_PIXELS = MAX_IMAGE_PIXELS
_NS = 1_000_000_000
_HOST_BIG_ENDIAN = sys.byteorder == "big"


@dataclass(frozen=True)
class EncodingInfo:
    """Memory layout of one ROS image encoding."""

    dtype: np.dtype
    channels: int
    bayer: str = ""  # OpenCV colour-code stem for a Bayer mosaic, e.g. "BayerBG"


def _enc(dtype, channels: int, bayer: str = "") -> EncodingInfo:
    return EncodingInfo(np.dtype(dtype), channels, bayer)


ENCODINGS: dict[str, EncodingInfo] = {
    "mono8": _enc(np.uint8, 1), "mono16": _enc(np.uint16, 1),
    "8UC1": _enc(np.uint8, 1), "16UC1": _enc(np.uint16, 1), "32FC1": _enc(np.float32, 1),
    "bgr8": _enc(np.uint8, 3), "rgb8": _enc(np.uint8, 3),
    "bgr16": _enc(np.uint16, 3), "rgb16": _enc(np.uint16, 3),
    "bgra8": _enc(np.uint8, 4), "rgba8": _enc(np.uint8, 4),
    "8UC3": _enc(np.uint8, 3),
}
# OpenCV names a mosaic after its second row's first two pixels (the classic names exist in
# OpenCV 4 and 5; the RGGB-style aliases only in newer releases)
_OPENCV_BAYER = {"rggb": "BayerBG", "bggr": "BayerRG", "gbrg": "BayerGR", "grbg": "BayerGB"}
for _pattern, _stem in _OPENCV_BAYER.items():
    for _bits, _dt in ((8, np.uint8), (16, np.uint16)):
        ENCODINGS[f"bayer_{_pattern}{_bits}"] = _enc(_dt, 1, _stem)

_GRAY_CODES = {"bgr": cv2.COLOR_BGR2GRAY, "rgb": cv2.COLOR_RGB2GRAY,
               "bgra": cv2.COLOR_BGRA2GRAY, "rgba": cv2.COLOR_RGBA2GRAY, "8UC3": cv2.COLOR_BGR2GRAY}


def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time (anything with sec, nanosec) -> integer nanoseconds."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds since the epoch -> builtin_interfaces/Time."""
    ns = int(ns)
    sec, nanosec = divmod(ns, _NS)
    if not 0 <= sec < 2**31:
        raise InputError(f"time stamp {ns} ns is outside the range of builtin_interfaces/Time")
    return Time(sec=sec, nanosec=nanosec)


def encoding_info(encoding: str) -> EncodingInfo:
    """Layout of a supported encoding; MessageConversionError names the supported ones."""
    try:
        return ENCODINGS[encoding]
    except KeyError:
        raise MessageConversionError(
            f"unsupported image encoding {encoding!r}; supported: {', '.join(ENCODINGS)}"
        ) from None


def _raw_view(msg: Image, max_pixels: int) -> tuple[np.ndarray, EncodingInfo]:
    """Validate the header against the buffer, then view the pixels without copying."""
    info = encoding_info(msg.encoding)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    pixel_bytes = info.channels * info.dtype.itemsize
    try:
        buf = memoryview(msg.data).cast("B")
    except (TypeError, ValueError):
        raise MessageConversionError("image data is not a contiguous byte buffer") from None
    check_image_header(w, h, step, pixel_bytes, buf.nbytes, max_pixels=max_pixels)
    dtype = info.dtype
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">" if msg.is_bigendian else "<")
    shape: tuple[int, ...] = (h, w, info.channels)
    strides: tuple[int, ...] = (step, pixel_bytes, dtype.itemsize)
    if info.channels == 1:
        shape, strides = shape[:2], strides[:2]
    view = np.ndarray(shape, dtype=dtype, buffer=buf, strides=strides)
    if not dtype.isnative:
        view = view.astype(dtype.newbyteorder("="))
    return view, info


def check_image(msg: Image, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> None:
    """Refuse an image that cannot be converted (encoding, size, buffer) without converting
    it: what a node checks when an image arrives that it may never use."""
    _raw_view(msg, max_pixels)


def image_to_array(msg: Image, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Image -> (H, W) or (H, W, C) array in the encoding's own channel order.

    Bayer mosaics are debayered to BGR with OpenCV. A view of ``msg.data`` where possible.
    """
    view, info = _raw_view(msg, max_pixels)
    if info.bayer:
        return _convert(view, getattr(cv2, f"COLOR_{info.bayer}2BGR"), msg.encoding)
    return view


def image_to_gray(msg: Image, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Image -> 2D grey array (uint8, uint16, or float32 for 32FC1): what the DIC core takes."""
    view, info = _raw_view(msg, max_pixels)
    if info.bayer:
        return _convert(view, getattr(cv2, f"COLOR_{info.bayer}2GRAY"), msg.encoding)
    if info.channels == 1:
        return view
    stem = msg.encoding if msg.encoding == "8UC3" else msg.encoding.rstrip("0123456789")
    return _convert(view, _GRAY_CODES[stem], msg.encoding)


def _convert(view: np.ndarray, code: int, encoding: str) -> np.ndarray:
    try:
        return cv2.cvtColor(np.ascontiguousarray(view), code)
    except cv2.error as err:
        raise MessageConversionError(
            f"OpenCV cannot convert this {encoding} image: {' '.join(str(err).split())[-200:]}"
        ) from None


def _default_encoding(arr: np.ndarray) -> str:
    channels = 1 if arr.ndim == 2 else arr.shape[2]
    defaults = {(np.dtype(np.uint8), 1): "mono8", (np.dtype(np.uint16), 1): "mono16",
                (np.dtype(np.float32), 1): "32FC1", (np.dtype(np.uint8), 3): "bgr8",
                (np.dtype(np.uint16), 3): "bgr16", (np.dtype(np.uint8), 4): "bgra8"}
    key = (arr.dtype.newbyteorder("="), channels)
    if key not in defaults:
        raise MessageConversionError(
            f"no image encoding for a {arr.dtype} array with {channels} channels; "
            "pass encoding= explicitly or convert to uint8/uint16")
    return defaults[key]


def array_to_image(array_: np.ndarray, encoding: str | None = None, *, stamp_ns: int = 0,
                   frame_id: str = "") -> Image:
    """(H, W) or (H, W, C) array -> Image with a dense step (no padding), host byte order."""
    arr = np.asarray(array_)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise MessageConversionError(f"cannot make an Image from an array of shape {arr.shape}")
    encoding = encoding or _default_encoding(arr)
    info = encoding_info(encoding)
    channels = 1 if arr.ndim == 2 else arr.shape[2]
    if channels != info.channels or arr.dtype.newbyteorder("=") != info.dtype:
        raise MessageConversionError(
            f"encoding {encoding!r} needs {info.channels} channel(s) of {info.dtype}, "
            f"got {channels} channel(s) of {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=info.dtype)  # also makes the byte order native
    msg = Image()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(arr.shape[0]), int(arr.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = int(_HOST_BIG_ENDIAN and info.dtype.itemsize > 1)
    msg.step = int(arr.shape[1] * info.channels * info.dtype.itemsize)
    msg.data = bytes_to_uint8_array(arr)
    return msg


def bytes_to_uint8_array(arr: np.ndarray) -> array.array:
    """Contiguous array -> array.array('B') in one memcpy.

    The generated message setters accept an array.array('B') as is, while bytes or a list
    are checked and converted element by element (measured: ~1 ms vs ~5 ms for 5 MB, and
    far worse for lists).
    """
    out = array.array("B")
    out.frombytes(memoryview(np.ascontiguousarray(arr)).cast("B"))
    return out


# ------------------------------------------------------------------ CompressedImage

#: the formats ``compress_image`` writes (OpenCV file extensions)
COMPRESSED_FORMATS = {"png": ".png", "tiff": ".tiff", "jpeg": ".jpg"}
_JPEG_MAGIC = b"\xff\xd8"


def compress_image(msg: Image, fmt: str, *, jpeg_quality: int = 95) -> CompressedImage:
    """Image -> CompressedImage as image_transport's compressed publisher writes it
    (``format`` "<encoding>; <fmt> compressed <encoding>")."""
    if fmt not in COMPRESSED_FORMATS:
        raise InputError(f"compressed format {fmt!r}; use one of {', '.join(COMPRESSED_FORMATS)}")
    gray = np.ascontiguousarray(image_to_gray(msg))
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(COMPRESSED_FORMATS[fmt], gray, params)
    if not ok:
        raise MessageConversionError(f"OpenCV could not encode a {gray.dtype} image as {fmt}")
    out = CompressedImage()
    out.header = msg.header
    encoding = "mono16" if gray.dtype == np.uint16 else "mono8"
    out.format = f"{encoding}; {fmt} compressed {encoding}"
    out.data = bytes_to_uint8_array(buf)
    return out


def is_lossy(msg: CompressedImage) -> bool:
    """A JPEG payload (by its magic bytes, whatever ``format`` claims)."""
    return bytes(msg.data[:2]) == _JPEG_MAGIC


def compressed_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a compressed image's file header, without decoding the pixels."""
    from PIL import Image as PilImage
    from PIL import UnidentifiedImageError
    try:
        with warnings.catch_warnings():  # above 89 Mpx, on corrupt tags: our checks follow
            warnings.simplefilter("ignore")
            with PilImage.open(io.BytesIO(data)) as header:
                return int(header.width), int(header.height)
    except PilImage.DecompressionBombError as exc:
        raise MessageConversionError(f"compressed image exceeds the limit of decodable "
                                     f"sizes: {exc}") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise MessageConversionError(f"compressed image is not a PNG, TIFF or JPEG file "
                                     f"({' '.join(str(exc).split())[:120]})") from None


def decompress_image(msg: CompressedImage, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> Image:
    """CompressedImage -> Image (mono8/mono16 grey, or the colour it holds as bgr8/bgr16),
    with the message's header; MessageConversionError for an undecodable or oversized one."""
    data = memoryview(msg.data).cast("B")
    if data.nbytes == 0:
        raise MessageConversionError("compressed image has no data")
    if data.nbytes > MAX_MESSAGE_BYTES:
        raise MessageConversionError(f"compressed image of {data.nbytes} bytes exceeds the "
                                     f"limit of {MAX_MESSAGE_BYTES}")
    raw = bytes(data)
    width, height = compressed_size(raw)
    check_image_header(width, height, width, 1, width * height, max_pixels=max_pixels)
    pixels = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
    if pixels is None or pixels.shape[:2] != (height, width):
        raise MessageConversionError(f"OpenCV could not decode the {msg.format or 'unnamed'} "
                                     f"compressed image ({data.nbytes} bytes)")
    if pixels.ndim == 3 and pixels.shape[2] == 4:
        pixels = cv2.cvtColor(pixels, cv2.COLOR_BGRA2BGR)
    out = array_to_image(pixels, None if pixels.dtype != np.float32 else "32FC1")
    out.header = msg.header
    return out


def as_image(msg: Image | CompressedImage) -> Image:
    """An Image of either message (a CompressedImage decoded)."""
    return decompress_image(msg) if isinstance(msg, CompressedImage) else msg


#: a camera's image topics a node subscribes: (suffix of ``<camera>/image_raw``, type), the
#: raw image and image_transport's compressed one
IMAGE_TRANSPORTS: tuple[tuple[str, type], ...] = (("", Image), ("/compressed", CompressedImage))
COMPRESSED_SUFFIX = "/compressed"
#: what the JPEG warning says it costs (docs/ros-plumbing.md, benchmarks/bench_compressed.py)
JPEG_WARNING = ("{topic}: JPEG (lossy) images: compression artefacts bias DIC (synthetic "
                "bench, quality 95: image displacements 0.002 px RMS / 0.009 px max, 3D "
                "displacements 0.6 um RMS / 7 um max off the lossless results, "
                "docs/ros-plumbing.md): record PNG or TIFF (lossless)")


class ImageTransports:
    """One camera's images by either transport, as raw Images for ``on_image``.

    Subscribed to ``<camera>/image_raw`` and ``<camera>/image_raw/compressed`` (a driver with
    image_transport may publish both): the transport of the first message that arrives is
    used, the other one's messages are ignored, so no frame comes twice. A JPEG stream is
    accepted with one warning through ``warn``; an undecodable payload raises
    ``MessageConversionError`` (the node rejects and counts it)."""

    def __init__(self, topic: str, on_image, warn) -> None:
        self.topic = topic
        self._on_image, self._warn = on_image, warn
        self.chosen: type | None = None
        self.ignored = 0  # messages of the other transport
        self._lossy_warned = False

    def __call__(self, msg: Image | CompressedImage) -> None:
        kind = type(msg)
        if self.chosen is None:
            self.chosen = kind
        if kind is not self.chosen:
            self.ignored += 1
            return
        if isinstance(msg, CompressedImage):
            if is_lossy(msg) and not self._lossy_warned:
                self._lossy_warned = True
                self._warn(JPEG_WARNING.format(topic=f"{self.topic}{COMPRESSED_SUFFIX}"))
        self._on_image(as_image(msg))
