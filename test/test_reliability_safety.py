"""Input safety: sizes from messages bounded before allocating, output paths that never
leave the output folder, images checked against the calibration."""
from __future__ import annotations

import array
import os
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from stereo_dic.core import files, limits
from stereo_dic.core.stereo.camera import check_stereo_images
from stereo_dic.errors import InputError, MessageConversionError
from stereo_dic.synthetic.rig import default_rig

pytestmark = pytest.mark.ros  # builds rclpy message objects (no DDS)


def _peak_bytes(fn) -> int:
    tracemalloc.start()
    try:
        fn()
    except (InputError, MessageConversionError):
        pass
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def test_a_100000_square_image_is_refused_before_allocating():
    from sensor_msgs.msg import Image

    from stereo_dic.ros.image import image_to_array, image_to_gray
    msg = Image(height=100_000, width=100_000, encoding="mono8", step=100_000)
    msg.data = array.array("B", bytes(1000))
    for convert in (image_to_array, image_to_gray):
        with pytest.raises(MessageConversionError, match="exceeds the limit"):
            convert(msg)
        assert _peak_bytes(lambda c=convert: c(msg)) < 1 << 20  # nothing near 10 GB
    with pytest.raises(InputError, match="exceeds the limit"):
        limits.check_image_header(100_000, 100_000, 100_000, 1, 1000)


def test_a_cloud_claiming_1e10_points_is_refused_before_allocating():
    from sensor_msgs.msg import PointCloud2, PointField

    from stereo_dic.ros.pointcloud import cloud_to_arrays
    msg = PointCloud2(height=100_000, width=100_000, point_step=4, row_step=400_000,
                      fields=[PointField(name="x", offset=0, datatype=PointField.FLOAT32,
                                         count=1)])
    msg.data = array.array("B", bytes(64))
    # the conversion checks the header with the same bound before it reads anything
    with pytest.raises(MessageConversionError, match="exceeds the limit"):
        cloud_to_arrays(msg)
    assert _peak_bytes(lambda: cloud_to_arrays(msg)) < 1 << 20
    with pytest.raises(InputError, match="exceeds the limit"):
        limits.check_cloud_header(msg)


@pytest.mark.parametrize("dims, ok", [((10, 10), True), ((0, 5), True), ((-1, 5), False),
                                      ((2 ** 40, 2 ** 40), False), ((3.5, 2), False),
                                      ((True, 2), False)])
def test_bounded_count(dims, ok):
    if ok:
        assert limits.bounded_count("x", *dims, limit=1000) == dims[0] * dims[1]
    else:
        with pytest.raises(InputError):
            limits.bounded_count("x", *dims, limit=1000)


@settings(max_examples=200, deadline=None)
@given(hs.integers(0, 2 ** 33), hs.integers(0, 2 ** 33), hs.integers(0, 2 ** 35),
       hs.integers(1, 8), hs.integers(0, 10 ** 7))
def test_image_header_check_never_passes_a_buffer_that_is_too_short(w, h, step, bpp, n):
    try:
        limits.check_image_header(w, h, step, bpp, n, max_pixels=10 ** 8)
    except InputError:
        return
    assert 0 < w * h <= 10 ** 8 and step >= w * bpp and n >= step * h


# ---------------------------------------------------------------- output paths

def test_safe_output_path_stays_inside(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    assert files.safe_output_path(out, "summary.json") == (out / "summary.json").resolve()
    assert files.safe_output_path(out, "frames/0001.csv").parent == (out / "frames").resolve()
    assert files.safe_output_path(out, "a/../b.csv") == (out / "b.csv").resolve()
    for name in ["../escape.json", "/etc/passwd", "a/../../x", "", "x\0y", ".", "a/.."]:
        with pytest.raises(InputError):
            files.safe_output_path(out, name)


def test_safe_output_path_refuses_a_symlink_that_leads_out(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (tmp_path / "elsewhere").mkdir()
    os.symlink(tmp_path / "elsewhere", out / "link")
    with pytest.raises(InputError, match="leaves the output folder"):
        files.safe_output_path(out, "link/file.csv")


@settings(max_examples=300, deadline=None)
@given(hs.lists(hs.sampled_from(["..", ".", "a", "b", "", "/", "c.csv", "~", "\\", ".."]),
                min_size=1, max_size=6))
def test_safe_output_path_fuzz(tmp_path_factory, parts):
    out = tmp_path_factory.getbasetemp() / "fuzz_out"
    out.mkdir(exist_ok=True)
    name = "/".join(parts)
    try:
        p = files.safe_output_path(out, name)
    except InputError:
        return
    root = out.resolve()
    assert root in p.parents


# ---------------------------------------------------------------- images vs calibration

def test_stereo_images_must_fit_the_calibration():
    rig = default_rig(64, 48)
    left = np.zeros((48, 64), np.uint8)
    check_stereo_images(left, left.copy(), rig)
    with pytest.raises(InputError, match="right image size 32x48"):
        check_stereo_images(left, np.zeros((48, 32), np.uint8), rig)
    with pytest.raises(InputError, match="pixel type"):
        check_stereo_images(left, np.zeros((48, 64), np.uint16), rig)
