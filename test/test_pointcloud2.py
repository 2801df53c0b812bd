"""PointCloud2 <-> numpy: checked against clouds packed by hand with struct, not only our writer."""
from __future__ import annotations

import array
import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sensor_msgs.msg import PointCloud2, PointField

from cvsd_ros.pointcloud2 import (
    PointCloud2Error,
    array_to_cloud,
    cloud_to_array,
    pointcloud2_fields_summary,
    stamp_to_ns,
)

# PointField datatype -> (struct format char, a few exactly representable test values)
STRUCT_CODES = {
    PointField.INT8: ("b", [-128, -1, 0, 7, 127]),
    PointField.UINT8: ("B", [0, 1, 42, 200, 255]),
    PointField.INT16: ("h", [-32768, -300, 0, 12345, 32767]),
    PointField.UINT16: ("H", [0, 1, 999, 40000, 65535]),
    PointField.INT32: ("i", [-2**31, -70000, 0, 1 << 20, 2**31 - 1]),
    PointField.UINT32: ("I", [0, 3, 1 << 24, 3_000_000_000, 2**32 - 1]),
    PointField.FLOAT32: ("f", [-1.5, 0.0, 0.25, 1234.5, 3.0e38]),
    PointField.FLOAT64: ("d", [-2.75, 0.0, 1e-3, 1e6, 123456.789]),
}


def pack_cloud(layout, points, *, point_step, height=1, width=None, row_step=None,
               big_endian=False, fill=0, extra_fields=()):
    """A PointCloud2 packed with struct.pack_into: layout is [(name, offset, datatype)].

    points is a list of rows (one value per layout entry), laid out row-major into
    height x width; bytes not covered by a field are `fill` so stray reads would show.
    """
    width = len(points) // height if width is None else width
    row_step = width * point_step if row_step is None else row_step
    data = bytearray([fill]) * (height * row_step)
    order = ">" if big_endian else "<"
    for index, values in enumerate(points):
        row, col = divmod(index, width)
        base = row * row_step + col * point_step
        for (name, offset, datatype), value in zip(layout, values):
            struct.pack_into(order + STRUCT_CODES[datatype][0], data, base + offset, value)
    msg = PointCloud2()
    msg.height, msg.width = height, width
    msg.point_step, msg.row_step = point_step, row_step
    msg.is_bigendian = big_endian
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in layout]
    msg.fields += [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in extra_fields]
    msg.data = array.array("B", bytes(data))
    return msg


def expected_float32(rows):
    with np.errstate(over="ignore"):
        return np.array(rows, dtype=np.float64).astype(np.float32)


# ----------------------------------------------------------------------------- reading


@pytest.mark.parametrize("big_endian", [False, True], ids=["little", "big"])
@pytest.mark.parametrize("datatype", sorted(STRUCT_CODES), ids=lambda d: f"dt{d}")
def test_every_datatype_and_byte_order(datatype, big_endian):
    code, values = STRUCT_CODES[datatype]
    size = struct.calcsize(code)
    # Fields packed back to back plus 3 bytes of padding at the end of each point.
    layout = [(name, i * size, datatype) for i, name in enumerate(("x", "y", "z", "intensity"))]
    rows = [[values[i], values[(i + 1) % 5], values[(i + 2) % 5], values[(i + 3) % 5]]
            for i in range(5)]
    msg = pack_cloud(layout, rows, point_step=4 * size + 3, big_endian=big_endian, fill=0xAB)
    out = cloud_to_array(msg)
    assert out.dtype == np.float32 and out.shape == (5, 4)
    np.testing.assert_array_equal(out, expected_float32(rows))


def test_mixed_types_unaligned_offsets_and_ignored_fields():
    layout = [("z", 13, PointField.INT16), ("x", 0, PointField.FLOAT64),
              ("intensity", 15, PointField.UINT8), ("y", 8, PointField.FLOAT32)]
    rows = [[-5, 1.25, 200, -3.5], [7, -100.0625, 3, 0.5], [0, 1e5, 255, 2.0]]
    # Extra fields the converter must ignore, including a count>1 vector and an unknown
    # datatype; they overlap the read fields and run past point_step.
    extra = [("ring", 16, PointField.UINT16, 1), ("normal", 0, PointField.FLOAT32, 3),
             ("vendor", 2, 99, 1)]
    msg = pack_cloud(layout, rows, point_step=19, row_step=3 * 19 + 4, fill=0xFF,
                     extra_fields=extra)
    out = cloud_to_array(msg)
    expected = np.array([[1.25, -3.5, -5, 200], [-100.0625, 0.5, 7, 3], [1e5, 2.0, 0, 255]],
                        dtype=np.float32)
    np.testing.assert_array_equal(out, expected)


@pytest.mark.parametrize("big_endian", [False, True], ids=["little", "big"])
def test_organized_cloud_with_row_padding(big_endian):
    height, width, point_step = 3, 4, 16
    row_step = width * point_step + 5  # 5 bytes of padding after every row
    layout = [("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32),
              ("z", 8, PointField.FLOAT32), ("intensity", 12, PointField.UINT16)]
    rows = [[r * 10.0 + c, -r, c * 0.5, r * width + c] for r in range(height) for c in range(width)]
    msg = pack_cloud(layout, rows, point_step=point_step, height=height, row_step=row_step,
                     big_endian=big_endian, fill=0x7F)
    out = cloud_to_array(msg)
    np.testing.assert_array_equal(out, expected_float32(rows))  # row-major order kept


def test_non_finite_points_dropped_and_non_finite_intensity_zeroed():
    nan, inf = float("nan"), float("inf")
    layout = [("x", 0, PointField.FLOAT64), ("y", 8, PointField.FLOAT32),
              ("z", 12, PointField.FLOAT32), ("intensity", 16, PointField.FLOAT32)]
    rows = [
        [1.0, 2.0, 3.0, 4.0],
        [nan, 0.0, 0.0, 1.0],
        [0.0, inf, 0.0, 1.0],
        [0.0, 0.0, -inf, 1.0],
        [1e300, 0.0, 0.0, 1.0],  # finite float64 that overflows float32: dropped
        [5.0, 6.0, 7.0, nan],  # good position, bad intensity: kept with intensity 0
        [8.0, 9.0, 10.0, inf],
    ]
    out = cloud_to_array(pack_cloud(layout, rows, point_step=20))
    np.testing.assert_array_equal(
        out, np.array([[1, 2, 3, 4], [5, 6, 7, 0], [8, 9, 10, 0]], dtype=np.float32))


XYZ = [("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32), ("z", 8, PointField.FLOAT32)]


def test_intensity_absent_is_zero():
    out = cloud_to_array(pack_cloud(XYZ, [[1, 2, 3], [4, 5, 6]], point_step=12))
    np.testing.assert_array_equal(out, [[1, 2, 3, 0], [4, 5, 6, 0]])


def test_intensity_field_fallbacks():
    # "i" is used when there is no "intensity" ...
    msg = pack_cloud(XYZ + [("i", 12, PointField.UINT8)], [[1, 2, 3, 9]], point_step=13)
    np.testing.assert_array_equal(cloud_to_array(msg), [[1, 2, 3, 9]])
    # ... "intensity" wins over "i" ...
    msg = pack_cloud(XYZ + [("i", 12, PointField.UINT8), ("intensity", 13, PointField.UINT8)],
                     [[1, 2, 3, 9, 50]], point_step=14)
    np.testing.assert_array_equal(cloud_to_array(msg), [[1, 2, 3, 50]])
    # ... and "reflectivity" is deliberately not a stand-in.
    msg = pack_cloud(XYZ + [("reflectivity", 12, PointField.UINT16)], [[1, 2, 3, 77]],
                     point_step=14)
    np.testing.assert_array_equal(cloud_to_array(msg), [[1, 2, 3, 0]])


def test_reads_rosbags_typestore_messages():
    """The offline bag tool feeds rosbags dataclasses (numpy data) straight in."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    msg = pack_cloud(XYZ + [("intensity", 12, PointField.FLOAT32)],
                     [[1, 2, 3, 4], [5, 6, 7, 8]], point_step=16, big_endian=True)
    Field = store.types["sensor_msgs/msg/PointField"]
    Cloud = store.types["sensor_msgs/msg/PointCloud2"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    bag_msg = Cloud(
        header=Header(stamp=Time(sec=1, nanosec=2), frame_id="lidar"),
        height=msg.height, width=msg.width,
        fields=[Field(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                for f in msg.fields],
        is_bigendian=True, point_step=msg.point_step, row_step=msg.row_step,
        data=np.frombuffer(bytes(msg.data), dtype=np.uint8), is_dense=True)
    np.testing.assert_array_equal(cloud_to_array(bag_msg), [[1, 2, 3, 4], [5, 6, 7, 8]])
    assert stamp_to_ns(bag_msg.header.stamp) == 1_000_000_002


# ----------------------------------------------------------------------------- malformed


def good_cloud():
    return pack_cloud(XYZ + [("intensity", 12, PointField.FLOAT32)],
                      [[1, 2, 3, 4], [5, 6, 7, 8]], point_step=16)


def set_field(msg, name, **changes):
    fields = []
    for field in msg.fields:
        if field.name == name:
            values = dict(name=field.name, offset=field.offset, datatype=field.datatype,
                          count=field.count)
            values.update(changes)
            field = PointField(**values)
        fields.append(field)
    msg.fields = fields
    return msg


def _drop_field(name):
    def mutate(msg):
        msg.fields = [f for f in msg.fields if f.name != name]
        return msg
    return mutate


def _setattrs(**values):
    def mutate(msg):
        for key, value in values.items():
            setattr(msg, key, value)
        return msg
    return mutate


def _all_nan(msg):
    msg.data = array.array("B", struct.pack("<4f", *[float("nan")] * 4) * 2)
    return msg


def _duplicate_x(msg):
    msg.fields = list(msg.fields) + [PointField(name="x", offset=4, datatype=7, count=1)]
    return msg


MALFORMED = {
    "missing x": (_drop_field("x"), "lacks required field"),
    "missing y and z": (lambda m: _drop_field("z")(_drop_field("y")(m)), "y, z"),
    "no fields": (_setattrs(fields=[]), "lacks required field"),
    "duplicate x": (_duplicate_x, "more than once"),
    "unknown datatype": (lambda m: set_field(m, "y", datatype=9), "unknown datatype"),
    "datatype zero": (lambda m: set_field(m, "x", datatype=0), "unknown datatype"),
    "bad intensity datatype": (lambda m: set_field(m, "intensity", datatype=42),
                               "unknown datatype"),
    "count 3": (lambda m: set_field(m, "x", count=3), "count=3"),
    "count 0": (lambda m: set_field(m, "z", count=0), "count=0"),
    "offset outside point": (lambda m: set_field(m, "z", offset=14), "outside point_step"),
    "offset far outside": (lambda m: set_field(m, "x", offset=1000), "outside point_step"),
    "float64 past end": (lambda m: set_field(m, "intensity", datatype=8), "outside point_step"),
    "point_step too small": (_setattrs(point_step=8, row_step=16), "outside point_step"),
    "point_step zero": (_setattrs(point_step=0, row_step=0), "outside point_step"),
    "row_step too small": (_setattrs(row_step=31), "row_step=31 is smaller"),
    "data too short": (_setattrs(data=array.array("B", bytes(31))), "data is 31 bytes"),
    "data too long": (_setattrs(data=array.array("B", bytes(33))), "data is 33 bytes"),
    "height too large": (_setattrs(height=2), "height \\* row_step"),
    "width zero": (_setattrs(width=0), "row_step"),  # 32 bytes for 0 points
    "empty": (_setattrs(width=0, row_step=0, data=array.array("B")), "empty"),
    "height zero": (_setattrs(height=0, data=array.array("B")), "empty"),
    "all NaN": (_all_nan, "no finite points"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_clouds_raise_clear_errors(case):
    mutate, message = MALFORMED[case]
    with pytest.raises(PointCloud2Error, match=message):
        cloud_to_array(mutate(good_cloud()))


class FakeCloud:
    """A look-alike message with values rclpy's typed setters would refuse."""

    def __init__(self, **values):
        base = good_cloud()
        for key in ("height", "width", "fields", "is_bigendian", "point_step", "row_step"):
            setattr(self, key, getattr(base, key))
        self.data = bytes(base.data)
        self.__dict__.update(values)


@pytest.mark.parametrize("values, message", [
    (dict(height=-1), "height must be a non-negative integer"),
    (dict(width=2.0), "width must be a non-negative integer"),
    (dict(point_step=None), "point_step must be"),
    (dict(data=None), "no 'data'"),
    (dict(data="text"), "byte buffer"),
    (dict(data=[300] * 32), "byte buffer"),
    (dict(fields=None), "no 'fields'"),
])
def test_look_alike_messages_with_bad_types(values, message):
    with pytest.raises(PointCloud2Error, match=message):
        cloud_to_array(FakeCloud(**values))


def test_look_alike_with_list_data_is_read():
    assert cloud_to_array(FakeCloud(data=list(bytes(good_cloud().data)))).shape == (2, 4)


def test_errors_are_value_errors_and_summary_names_layout():
    assert issubclass(PointCloud2Error, ValueError)
    summary = pointcloud2_fields_summary(good_cloud())
    assert "point_step=16" in summary and "x:FLOAT32@0" in summary and "data=32 B" in summary


# ----------------------------------------------------------------------------- writing


def unpack_cloud(msg):
    """Independent reader for our writer's output: struct over the raw bytes."""
    assert msg.height == 1 and not msg.is_bigendian
    codes = {f.datatype: STRUCT_CODES[f.datatype][0] for f in msg.fields}
    data = bytes(msg.data)
    rows = []
    for i in range(msg.width):
        rows.append([struct.unpack_from("<" + codes[f.datatype], data, i * msg.point_step + f.offset)[0]
                     for f in msg.fields])
    return rows


@pytest.mark.parametrize("datatype", sorted(STRUCT_CODES), ids=lambda d: f"dt{d}")
def test_array_to_cloud_every_dtype(datatype):
    code, values = STRUCT_CODES[datatype]
    numpy_type = np.dtype("<" + code)
    points = np.array([[values[i], values[(i + 1) % 5], values[(i + 2) % 5], values[(i + 3) % 5]]
                       for i in range(5)], dtype=np.float64)
    msg = array_to_cloud(points, "lidar", 1_500_000_000, dtype=numpy_type)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity"]
    assert all(f.datatype == datatype and f.count == 1 for f in msg.fields)
    assert msg.point_step == 4 * numpy_type.itemsize and msg.row_step == 5 * msg.point_step
    assert (msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec) == ("lidar", 1, 500_000_000)
    np.testing.assert_array_equal(np.array(unpack_cloud(msg), dtype=np.float64),
                                  points.astype(numpy_type).astype(np.float64))
    np.testing.assert_array_equal(cloud_to_array(msg), expected_float32(points))


def test_array_to_cloud_three_columns_nan_and_empty():
    msg = array_to_cloud(np.array([[1, 2, 3], [np.nan, 0, 0]], dtype=np.float32), "map")
    assert [f.name for f in msg.fields] == ["x", "y", "z"] and not msg.is_dense
    assert msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0
    np.testing.assert_array_equal(cloud_to_array(msg), [[1, 2, 3, 0]])
    empty = array_to_cloud(np.zeros((0, 4)), "map")
    assert empty.width == 0 and len(empty.data) == 0 and empty.is_dense
    custom = array_to_cloud(np.ones((2, 4)), "map", fields=("x", "y", "z", "i"), dtype=np.float64)
    assert [f.name for f in custom.fields] == ["x", "y", "z", "i"] and custom.point_step == 32


@pytest.mark.parametrize("kwargs, message", [
    (dict(points=np.zeros((3, 5))), "shape"),
    (dict(points=np.zeros(3)), "shape"),
    (dict(points=np.array([["a", "b", "c"]])), "numeric"),
    (dict(points=np.zeros((2, 3)), fields=("x", "y", "z", "intensity")), "columns"),
    (dict(points=np.zeros((2, 3)), fields=("x", "x", "z")), "distinct"),
    (dict(points=np.zeros((2, 3)), dtype=np.int64), "not a PointField type"),
    (dict(points=np.full((1, 3), 300.0), dtype=np.uint8), "outside uint8 range"),
    (dict(points=np.full((1, 3), np.nan), dtype=np.int16), "NaN/Inf"),
    (dict(points=np.full((1, 3), 1e300)), "beyond float32"),
    (dict(points=np.zeros((1, 3)), frame_id=5), "frame_id"),
])
def test_array_to_cloud_rejects_bad_input(kwargs, message):
    kwargs.setdefault("frame_id", "map")
    with pytest.raises(PointCloud2Error, match=message):
        array_to_cloud(**kwargs)


# ----------------------------------------------------------------------------- properties

FIELD_NAMES = ["x", "y", "z", "intensity", "i", "reflectivity", "ring", "", "X"]


def reference_decode(msg):
    """Per-point struct decoding, written independently of the converter, for valid clouds."""
    order = ">" if msg.is_bigendian else "<"
    by_name = {f.name: f for f in msg.fields}
    names = ["x", "y", "z"] + [next((n for n in ("intensity", "i") if n in by_name), None)]
    data = bytes(msg.data)
    rows = []
    for r in range(msg.height):
        for c in range(msg.width):
            base = r * msg.row_step + c * msg.point_step
            row = []
            for name in names:
                if name is None:
                    row.append(0.0)
                    continue
                f = by_name[name]
                row.append(struct.unpack_from(order + STRUCT_CODES[f.datatype][0], data,
                                              base + f.offset)[0])
            with np.errstate(over="ignore"):
                row32 = [float(np.float32(v)) for v in row]
            if all(math.isfinite(v) for v in row32[:3]):
                rows.append(row32[:3] + [row32[3] if math.isfinite(row32[3]) else 0.0])
    return np.array(rows, dtype=np.float32).reshape(-1, 4)


def _layout_end(fields):
    sizes = {d: struct.calcsize(code) for d, (code, _) in STRUCT_CODES.items()}
    return max((f.offset + sizes.get(f.datatype, 1) for f in fields), default=0)


@st.composite
def valid_clouds(draw):
    """Consistent clouds with random layouts: any datatypes, offsets, padding, byte order."""
    names = ["x", "y", "z"] + draw(st.lists(st.sampled_from(FIELD_NAMES), max_size=3))
    names = list(dict.fromkeys(draw(st.permutations(names))))
    fields = [PointField(name=name, offset=draw(st.integers(0, 24)),
                         datatype=draw(st.integers(1, 8)), count=1) for name in names]
    height, width = draw(st.integers(1, 4)), draw(st.integers(1, 6))
    point_step = _layout_end(fields) + draw(st.integers(0, 5))
    row_step = width * point_step + draw(st.integers(0, 7))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    # Random bytes, sprinkled with 0xFF so NaN/Inf float patterns are common.
    data = rng.integers(0, 256, height * row_step, dtype=np.uint8)
    data[rng.random(data.size) < 0.1] = 0xFF
    msg = PointCloud2()
    msg.height, msg.width, msg.point_step, msg.row_step = height, width, point_step, row_step
    msg.is_bigendian = draw(st.booleans())
    msg.fields = fields
    msg.data = array.array("B", data.tobytes())
    return msg


# Ways to break a valid cloud; each takes the message and one random integer.
def _mutate_field(msg, value, **change):
    fields = list(msg.fields)
    if fields:
        f = fields[value % len(fields)]
        values = dict(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
        values.update({k: (v(value) if callable(v) else v) for k, v in change.items()})
        fields[value % len(fields)] = PointField(**values)
    msg.fields = fields


MUTATIONS = {
    "drop field": lambda m, v: setattr(m, "fields", [f for i, f in enumerate(m.fields)
                                                     if i != v % max(len(m.fields), 1)]),
    "duplicate field": lambda m, v: setattr(m, "fields", list(m.fields) + list(m.fields)[v % 2:][:1]),
    "rename field": lambda m, v: _mutate_field(m, v, name=FIELD_NAMES[v % len(FIELD_NAMES)]),
    "datatype": lambda m, v: _mutate_field(m, v, datatype=lambda v: (v >> 3) % 256),
    "count": lambda m, v: _mutate_field(m, v, count=lambda v: (v >> 3) % 4),
    "offset": lambda m, v: _mutate_field(m, v, offset=lambda v: (v >> 3) % 64),
    "point_step": lambda m, v: setattr(m, "point_step", v % 48),
    "row_step": lambda m, v: setattr(m, "row_step", v % 320),
    "height": lambda m, v: setattr(m, "height", v % 6),
    "width": lambda m, v: setattr(m, "width", v % 9),
    "truncate data": lambda m, v: setattr(m, "data", m.data[: v % (len(m.data) + 1)]),
    "extend data": lambda m, v: setattr(m, "data", m.data + array.array("B", bytes(v % 9 + 1))),
    "resize data to fit": lambda m, v: setattr(m, "data", array.array(
        "B", bytes(m.data[: m.height * m.row_step]).ljust(m.height * m.row_step, b"\xff"))),
}


@st.composite
def broken_clouds(draw):
    """A valid cloud with 0-3 random mutations: reaches every validation branch."""
    msg = draw(valid_clouds())
    mutations = draw(st.lists(st.tuples(st.sampled_from(sorted(MUTATIONS)), st.integers(0, 2**16)),
                              max_size=3))
    for name, value in mutations:
        MUTATIONS[name](msg, value)
    return msg


@settings(max_examples=2500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(broken_clouds())
def test_property_random_clouds_convert_or_raise_pointcloud2error(msg):
    try:
        out = cloud_to_array(msg)
    except PointCloud2Error:
        return
    assert isinstance(out, np.ndarray) and out.dtype == np.float32
    assert out.ndim == 2 and out.shape[1] == 4 and 1 <= out.shape[0] <= msg.height * msg.width
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out, reference_decode(msg))


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_clouds())
def test_property_valid_layouts_match_struct_reference(msg):
    expected = reference_decode(msg)
    if expected.shape[0] == 0:
        with pytest.raises(PointCloud2Error, match="no finite points"):
            cloud_to_array(msg)
    else:
        np.testing.assert_array_equal(cloud_to_array(msg), expected)
