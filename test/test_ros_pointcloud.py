"""PointCloud2 <-> numpy: dtypes, organized layout, padding, byte order, NaN, bad clouds."""
from __future__ import annotations

import array

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import PointCloud2, PointField

from stereo_dic.errors import MessageConversionError
from stereo_dic.ros.bag import message_to_raw, raw_to_message
from stereo_dic.ros.image import stamp_to_ns
from stereo_dic.ros.pointcloud import (
    DATATYPES,
    arrays_to_cloud,
    cloud_grid_shape,
    cloud_to_arrays,
    mask_invalid,
    require_fields,
)

RNG = np.random.default_rng(5)
DTYPES = [np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.float32, np.float64]


def values(dtype, n: int) -> np.ndarray:
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return RNG.normal(size=n).astype(dtype)
    info = np.iinfo(dtype)
    return RNG.integers(info.min, info.max, size=n, endpoint=True, dtype=dtype)


def test_every_datatype_round_trips_in_the_given_order():
    fields = {f"f{np.dtype(d).name}": values(d, 13) for d in DTYPES}
    msg = arrays_to_cloud(fields, stamp_ns=77, frame_id="specimen")
    assert [f.name for f in msg.fields] == list(fields)
    assert [f.datatype for f in msg.fields] == list(range(1, 9))
    assert [f.offset for f in msg.fields] == [0, 1, 2, 4, 6, 10, 14, 18]
    assert msg.point_step == 26 and (msg.height, msg.width) == (1, 13)
    assert msg.row_step == 26 * 13 and len(msg.data) == 26 * 13
    assert stamp_to_ns(msg.header.stamp) == 77 and msg.header.frame_id == "specimen"
    back = cloud_to_arrays(msg)
    assert list(back) == list(fields)
    for name, a in fields.items():
        assert back[name].dtype == a.dtype and back[name].shape == (13,)
        np.testing.assert_array_equal(back[name], a)


def test_organized_cloud_is_row_major_not_transposed():
    rows, cols = 3, 5
    r, c = np.mgrid[0:rows, 0:cols]
    fields = {"x": c.astype(np.float32).ravel(), "y": r.astype(np.float32).ravel()}
    msg = arrays_to_cloud(fields, grid_shape=(rows, cols))
    assert (msg.height, msg.width) == (3, 5) and msg.row_step == 5 * 8
    assert cloud_grid_shape(msg) == (3, 5)
    # the second point of the cloud is row 0, column 1
    second = np.frombuffer(msg.data, np.float32)[2:4]
    np.testing.assert_array_equal(second, [1.0, 0.0])
    back = cloud_to_arrays(msg)
    np.testing.assert_array_equal(back["x"].reshape(rows, cols), c)
    np.testing.assert_array_equal(back["y"].reshape(rows, cols), r)
    # 2D arrays give the grid by themselves
    msg2 = arrays_to_cloud({"x": c.astype(np.float32), "y": r.astype(np.float32)})
    assert (msg2.height, msg2.width) == (3, 5) and msg2.data == msg.data


def test_is_dense_and_mask_invalid():
    n = 6
    valid = np.array([1, 1, 0, 1, 0, 1], np.uint8)
    fields = {"x": np.arange(n, dtype=np.float32), "z": np.ones(n),
              "id": np.arange(n, dtype=np.int32), "valid": valid}
    assert arrays_to_cloud({"x": fields["x"]}).is_dense
    assert not arrays_to_cloud(fields).is_dense  # valid has zeros
    masked = mask_invalid(fields, valid.astype(bool))
    assert np.isnan(masked["x"][[2, 4]]).all() and np.isnan(masked["z"][[2, 4]]).all()
    np.testing.assert_array_equal(masked["x"][[0, 1, 3, 5]], [0, 1, 3, 5])
    np.testing.assert_array_equal(masked["id"], fields["id"])  # integers untouched
    assert not np.isnan(fields["x"]).any()  # the input is not modified
    back = cloud_to_arrays(arrays_to_cloud(masked))
    assert np.isnan(back["x"][2]) and back["valid"][2] == 0
    nan_only = {"x": np.array([0.0, np.nan], np.float32), "valid": np.ones(2, np.uint8)}
    assert not arrays_to_cloud(nan_only).is_dense


def hand_made_cloud(big: bool, pad_point: int, pad_row: int, rows: int = 2, cols: int = 3):
    """A cloud laid out like other producers do it (PCL style padding, any byte order)."""
    o = ">" if big else "<"
    dtype = np.dtype({"names": ["x", "intensity", "ring", "rgb"],
                      "formats": [o + "f4", o + "f8", o + "u2", (o + "u1", (3,))],
                      "offsets": [0, 8, 16, 18], "itemsize": 21 + pad_point})
    n = rows * cols
    rec = np.zeros(n, dtype)
    rec["x"] = np.arange(n) * 0.5
    rec["intensity"] = np.arange(n) * 1e6
    rec["ring"] = np.arange(n) + 60000
    rec["rgb"] = np.arange(3 * n).reshape(n, 3)
    grid = rec.view(np.uint8).reshape(rows, cols * dtype.itemsize)
    data = np.full((rows, grid.shape[1] + pad_row), 0xEE, np.uint8)
    data[:, : grid.shape[1]] = grid
    msg = PointCloud2(height=rows, width=cols, is_bigendian=big,
                      point_step=dtype.itemsize, row_step=data.shape[1])
    msg.fields = [PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1),
                  PointField(name="intensity", offset=8, datatype=PointField.FLOAT64, count=1),
                  PointField(name="ring", offset=16, datatype=PointField.UINT16, count=1),
                  PointField(name="rgb", offset=18, datatype=PointField.UINT8, count=3)]
    msg.data = array.array("B", data.tobytes())
    return msg, n


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("pad_point,pad_row", [(0, 0), (3, 0), (3, 7)])
def test_reads_foreign_layouts(big, pad_point, pad_row):
    msg, n = hand_made_cloud(big, pad_point, pad_row)
    back = cloud_to_arrays(msg)
    np.testing.assert_array_equal(back["x"], np.arange(n) * 0.5)
    np.testing.assert_array_equal(back["intensity"], np.arange(n) * 1e6)
    np.testing.assert_array_equal(back["ring"], np.arange(n) + 60000)
    np.testing.assert_array_equal(back["rgb"], np.arange(3 * n).reshape(n, 3))
    assert all(a.dtype.isnative for a in back.values())


def test_views_share_memory_unless_copied():
    msg = arrays_to_cloud({"x": np.arange(4, dtype=np.float32)})
    buf = np.frombuffer(msg.data, np.uint8)
    assert np.shares_memory(cloud_to_arrays(msg)["x"], buf)
    assert not np.shares_memory(cloud_to_arrays(msg, copy=True)["x"], buf)


def test_refill_reuses_the_buffer():
    first = arrays_to_cloud({"x": np.zeros(5, np.float32)})
    buffer_id = id(first.data)
    again = arrays_to_cloud({"x": np.arange(5, dtype=np.float32)}, stamp_ns=9, out=first)
    assert again is first and id(first.data) == buffer_id
    np.testing.assert_array_equal(cloud_to_arrays(first)["x"], np.arange(5))
    bigger = arrays_to_cloud({"x": np.arange(8, dtype=np.float32)}, out=first)
    np.testing.assert_array_equal(cloud_to_arrays(bigger)["x"], np.arange(8))


def test_survives_cdr_round_trip():
    msg = arrays_to_cloud({"x": values(np.float32, 10), "valid": values(np.uint8, 10)},
                          grid_shape=(2, 5))
    back = raw_to_message(message_to_raw(msg), "sensor_msgs/msg/PointCloud2")
    assert back == msg


def test_missing_and_malformed_raise_conversion_errors():
    msg = arrays_to_cloud({"x": np.zeros(4, np.float32), "valid": np.ones(4, np.uint8)})
    require_fields(msg, ["x", "valid"])
    with pytest.raises(MessageConversionError, match="lacks field.* zncc.*it has x, valid"):
        require_fields(msg, ["x", "zncc"])
    cases = []
    short = arrays_to_cloud({"x": np.zeros(4, np.float32)})
    short.data = short.data[:-1]
    cases.append((short, "needs 16"))
    narrow = arrays_to_cloud({"x": np.zeros(4, np.float32)}, grid_shape=(2, 2))
    narrow.row_step = 7
    cases.append((narrow, "row_step"))
    unknown = arrays_to_cloud({"x": np.zeros(4, np.float32)})
    unknown.fields[0].datatype = 42
    cases.append((unknown, "unknown datatype 42"))
    outside = arrays_to_cloud({"x": np.zeros(4, np.float32)})
    outside.fields[0].offset = 2
    cases.append((outside, "does not fit in point_step"))
    repeated = arrays_to_cloud({"x": np.zeros(4, np.float32), "y": np.zeros(4, np.float32)})
    repeated.fields[1].name = "x"
    cases.append((repeated, "repeated"))
    cases.append((PointCloud2(height=1, width=1, point_step=4, row_step=4), "no fields"))
    for bad, match in cases:
        with pytest.raises(MessageConversionError, match=match):
            cloud_to_arrays(bad)


def test_arrays_to_cloud_rejects_bad_input():
    with pytest.raises(MessageConversionError, match="differ in shape"):
        arrays_to_cloud({"x": np.zeros(3, np.float32), "y": np.zeros(4, np.float32)})
    with pytest.raises(MessageConversionError, match="cannot hold int64"):
        arrays_to_cloud({"x": np.zeros(3, np.int64)})
    with pytest.raises(MessageConversionError, match="does not hold 6 points"):
        arrays_to_cloud({"x": np.zeros(6, np.float32)}, grid_shape=(4, 2))
    with pytest.raises(MessageConversionError, match="at least one field"):
        arrays_to_cloud({})
    empty = arrays_to_cloud({"x": np.zeros(0, np.float32)})
    assert empty.width == 0 and cloud_to_arrays(empty)["x"].shape == (0,)
    flags = arrays_to_cloud({"valid": np.array([True, False])})
    assert flags.fields[0].datatype == PointField.UINT8
    np.testing.assert_array_equal(cloud_to_arrays(flags)["valid"], [1, 0])


_field = st.builds(
    PointField, name=st.sampled_from(["x", "y", "z", "", "valid"]),
    offset=st.integers(0, 40), datatype=st.integers(0, 10), count=st.integers(0, 3))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(height=st.integers(0, 5), width=st.integers(0, 5), point_step=st.integers(0, 40),
       row_step=st.integers(0, 200), big=st.booleans(), fields=st.lists(_field, max_size=4),
       data=st.binary(max_size=400))
def test_fuzz_never_crashes_with_anything_else(height, width, point_step, row_step, big,
                                               fields, data):
    msg = PointCloud2(height=height, width=width, point_step=point_step, row_step=row_step,
                      is_bigendian=big, fields=fields)
    msg.data = array.array("B", data)
    try:
        out = cloud_to_arrays(msg)
    except MessageConversionError:
        return
    assert all(len(a) == height * width for a in out.values())


@settings(max_examples=100, deadline=None)
@given(n=st.integers(0, 50), kinds=st.lists(st.sampled_from(DTYPES), min_size=1, max_size=5),
       rows=st.integers(1, 5))
def test_fuzz_round_trip(n, kinds, rows):
    fields = {f"f{i}": values(d, n * rows) for i, d in enumerate(kinds)}
    back = cloud_to_arrays(arrays_to_cloud(fields, grid_shape=(rows, n)))
    for name, a in fields.items():
        np.testing.assert_array_equal(back[name], a)
    assert set(DATATYPES) == set(range(1, 9))


def test_keep_freed_memory_in_a_child_process():
    """The allocator setting is process-wide, so it is tried in a child, not in pytest."""
    import subprocess
    import sys

    code = ("import numpy as np; from stereo_dic.ros.memory import keep_freed_memory;"
            "from stereo_dic.ros.pointcloud import arrays_to_cloud, cloud_to_arrays;"
            "ok = keep_freed_memory(); x = np.arange(10**6, dtype=np.float32);"
            "m = [arrays_to_cloud({'x': x}) for _ in range(3)][-1];"
            "print(ok, bool((cloud_to_arrays(m)['x'] == x).all()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert out.split() == ["True", "True"]
