"""sensor_msgs/PointCloud2 <-> numpy (N x 4 float32: x, y, z, intensity), without sensor_msgs_py.

Reading builds one numpy structured dtype from the message's fields (offsets, byte order,
itemsize = point_step) and lays it over the data buffer with strides (row_step, point_step), so
padding inside a point, padding at the end of a row and organized clouds all cost nothing and no
Python runs per point.

Policy (what the converter does with clouds that are legal but unusual):
- Only the fields it reads are validated: ``x``, ``y``, ``z`` (required) and the intensity field
  (optional). Other fields (``ring``, ``time``, normals, vendor fields, even ones with an unknown
  datatype) are ignored, so a driver's extra channels never make a cloud unreadable.
- Intensity is taken from ``intensity``, else from ``i`` (used by some drivers and PCL point
  types); when neither exists it is 0. ``reflectivity`` is deliberately NOT used as a stand-in:
  on Ouster/Livox sensors it is a calibrated target reflectance with a different range and
  meaning from return intensity, and substituting it silently would shift the descriptor input.
- A read field must have ``count == 1``: ``x`` with count 3 (or 0) has no single sane meaning.
- Points whose x, y or z is NaN/Inf (including float64 values beyond float32 range) are dropped;
  a non-finite intensity on a point with a valid position becomes 0 (the geometry is still good).
- Organized clouds (height > 1) are flattened row-major; the result is always unorganized.
- ``is_dense`` is not trusted: every cloud is filtered.

Both functions accept rclpy messages and the look-alike classes from other libraries (the
``rosbags`` typestore's PointCloud2 dataclass, whose ``data`` is a numpy uint8 array): reading
only needs the attributes height, width, fields (name, offset, datatype, count), is_bigendian,
point_step, row_step, data. rclpy is imported only to build messages, so offline tools can read
bags on a machine without ROS.
"""
from __future__ import annotations

import array
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

__all__ = [
    "PointCloud2Error",
    "DATATYPE_NAMES",
    "cloud_to_array",
    "array_to_cloud",
    "pack_points",
    "PackedPoints",
    "pointcloud2_fields_summary",
    "stamp_to_ns",
    "ns_to_stamp",
]

# sensor_msgs/PointField datatype constants (fixed by the message definition).
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPE_NAMES = {
    INT8: "INT8", UINT8: "UINT8", INT16: "INT16", UINT16: "UINT16",
    INT32: "INT32", UINT32: "UINT32", FLOAT32: "FLOAT32", FLOAT64: "FLOAT64",
}
# numpy kind+size without byte order; byte order is prefixed from is_bigendian.
_DATATYPE_TO_NUMPY = {
    INT8: "i1", UINT8: "u1", INT16: "i2", UINT16: "u2",
    INT32: "i4", UINT32: "u4", FLOAT32: "f4", FLOAT64: "f8",
}
_NUMPY_TO_DATATYPE = {np.dtype(code).newbyteorder("<"): dt for dt, code in _DATATYPE_TO_NUMPY.items()}

POSITION_FIELDS = ("x", "y", "z")
# Looked up in this order; see the module docstring for why "reflectivity" is not here.
INTENSITY_FIELDS = ("intensity", "i")


class PointCloud2Error(ValueError):
    """A PointCloud2 that cannot be converted: the message says what is wrong with it."""


# ----------------------------------------------------------------------------- helpers


def _datatype_name(datatype: Any) -> str:
    return DATATYPE_NAMES.get(datatype, f"datatype {datatype!r}")


def pointcloud2_fields_summary(msg: Any) -> str:
    """One line describing a cloud's layout, for error and log messages."""
    def get(name: str) -> Any:
        return getattr(msg, name, "?")

    try:
        data_len = len(get("data"))
    except TypeError:
        data_len = "?"
    fields = []
    for field in getattr(msg, "fields", None) or ():
        name = getattr(field, "name", "?")
        datatype = _datatype_name(getattr(field, "datatype", None))
        offset = getattr(field, "offset", "?")
        count = getattr(field, "count", "?")
        fields.append(f"{name}:{datatype}@{offset}" + ("" if count == 1 else f"x{count}"))
    return (
        f"height={get('height')} width={get('width')} point_step={get('point_step')} "
        f"row_step={get('row_step')} is_bigendian={get('is_bigendian')} data={data_len} B "
        f"fields=[{', '.join(fields)}]"
    )


def _non_negative_int(msg: Any, name: str) -> int:
    value = getattr(msg, name, None)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 0:
        raise PointCloud2Error(
            f"PointCloud2 {name} must be a non-negative integer, got {value!r} "
            f"({pointcloud2_fields_summary(msg)})"
        )
    return int(value)


def _find_fields(msg: Any) -> dict[str, Any]:
    """name -> PointField for the fields we read; duplicates of those names are an error."""
    wanted = set(POSITION_FIELDS) | set(INTENSITY_FIELDS)
    found: dict[str, Any] = {}
    fields = getattr(msg, "fields", None)
    if fields is None:
        raise PointCloud2Error("PointCloud2 has no 'fields' attribute")
    for field in fields:
        name = getattr(field, "name", None)
        if name in wanted:
            if name in found:
                raise PointCloud2Error(
                    f"PointCloud2 field {name!r} appears more than once "
                    f"({pointcloud2_fields_summary(msg)})"
                )
            found[name] = field
    missing = [name for name in POSITION_FIELDS if name not in found]
    if missing:
        raise PointCloud2Error(
            f"PointCloud2 lacks required field(s) {', '.join(missing)} "
            f"({pointcloud2_fields_summary(msg)})"
        )
    return found


def _field_dtype(msg: Any, field: Any, point_step: int, byte_order: str) -> tuple[np.dtype, int]:
    """numpy dtype and offset of one read field, checked against the point layout."""
    name = field.name
    datatype = getattr(field, "datatype", None)
    if datatype not in _DATATYPE_TO_NUMPY:
        raise PointCloud2Error(
            f"PointCloud2 field {name!r} has unknown datatype {datatype!r} "
            f"(expected 1..8, INT8..FLOAT64) ({pointcloud2_fields_summary(msg)})"
        )
    count = getattr(field, "count", None)
    if count != 1:
        raise PointCloud2Error(
            f"PointCloud2 field {name!r} has count={count!r}; only count=1 is supported "
            f"for x, y, z and intensity ({pointcloud2_fields_summary(msg)})"
        )
    offset = getattr(field, "offset", None)
    if isinstance(offset, bool) or not isinstance(offset, (int, np.integer)) or offset < 0:
        raise PointCloud2Error(
            f"PointCloud2 field {name!r} has invalid offset {offset!r} "
            f"({pointcloud2_fields_summary(msg)})"
        )
    dtype = np.dtype(byte_order + _DATATYPE_TO_NUMPY[datatype])
    if offset + dtype.itemsize > point_step:
        raise PointCloud2Error(
            f"PointCloud2 field {name!r} ({_datatype_name(datatype)} at offset {offset}) "
            f"ends at byte {offset + dtype.itemsize}, outside point_step={point_step} "
            f"({pointcloud2_fields_summary(msg)})"
        )
    return dtype, int(offset)


def _data_bytes(msg: Any) -> np.ndarray:
    """The data buffer as a flat uint8 array without copying when the type allows it."""
    data = getattr(msg, "data", None)
    if data is None:
        raise PointCloud2Error("PointCloud2 has no 'data' attribute")
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except (TypeError, ValueError, BufferError):
        pass
    try:
        # A plain list of ints (e.g. a hand-built message); values must be bytes.
        values = np.asarray(data)
        if values.ndim != 1 or (values.size and (values.dtype.kind not in "iu"
                                                 or values.min() < 0 or values.max() > 255)):
            raise ValueError
        return values.astype(np.uint8)
    except (TypeError, ValueError, OverflowError):
        raise PointCloud2Error(
            f"PointCloud2 data must be a byte buffer, got {type(data).__name__}"
        ) from None


# ----------------------------------------------------------------------------- reading


def cloud_to_array(msg: Any) -> np.ndarray:
    """Points of a PointCloud2 as an (N, 4) float32 array: x, y, z, intensity.

    Any PointField datatype and either byte order; padding, any point_step/row_step and
    organized clouds are handled. Non-finite points are dropped (see module docstring).

    Raises:
        PointCloud2Error: missing x/y/z, an unsupported read field (datatype, count, offset
            outside point_step), inconsistent sizes (row_step < width * point_step, data length
            != height * row_step), or no finite points at all.
    """
    height = _non_negative_int(msg, "height")
    width = _non_negative_int(msg, "width")
    point_step = _non_negative_int(msg, "point_step")
    row_step = _non_negative_int(msg, "row_step")
    fields = _find_fields(msg)
    byte_order = ">" if bool(getattr(msg, "is_bigendian", False)) else "<"

    intensity_name = next((name for name in INTENSITY_FIELDS if name in fields), None)
    read_names = list(POSITION_FIELDS) + ([intensity_name] if intensity_name else [])
    layout = {name: _field_dtype(msg, fields[name], point_step, byte_order) for name in read_names}

    if row_step < width * point_step:
        raise PointCloud2Error(
            f"PointCloud2 row_step={row_step} is smaller than width * point_step = "
            f"{width} * {point_step} = {width * point_step} ({pointcloud2_fields_summary(msg)})"
        )
    data = _data_bytes(msg)
    if data.size != height * row_step:
        raise PointCloud2Error(
            f"PointCloud2 data is {data.size} bytes but height * row_step = {height} * "
            f"{row_step} = {height * row_step} ({pointcloud2_fields_summary(msg)})"
        )
    if height == 0 or width == 0:
        raise PointCloud2Error(f"PointCloud2 is empty: {pointcloud2_fields_summary(msg)}")

    point_dtype = np.dtype({
        "names": read_names,
        "formats": [layout[name][0] for name in read_names],
        "offsets": [layout[name][1] for name in read_names],
        "itemsize": point_step,
    })
    # One strided view over the whole buffer: rows start every row_step bytes, points every
    # point_step bytes, so row padding is simply skipped.
    structured = np.ndarray(
        shape=(height, width), dtype=point_dtype, buffer=data, offset=0,
        strides=(row_step, point_step),
    )
    points = np.empty((height * width, 4), dtype=np.float32)
    # float64 -> float32 may overflow to inf; those points are dropped below, so no warning.
    with np.errstate(over="ignore", invalid="ignore"):
        for column, name in enumerate(POSITION_FIELDS):
            points[:, column] = structured[name].reshape(-1)
        if intensity_name:
            points[:, 3] = structured[intensity_name].reshape(-1)
        else:
            points[:, 3] = 0.0
    finite_position = np.isfinite(points[:, :3]).all(axis=1)
    if not finite_position.all():
        points = points[finite_position]
    if points.shape[0] == 0:
        raise PointCloud2Error(
            f"PointCloud2 has no finite points ({height * width} points, all with NaN/Inf "
            f"x, y or z) ({pointcloud2_fields_summary(msg)})"
        )
    bad_intensity = ~np.isfinite(points[:, 3])
    if bad_intensity.any():
        points[bad_intensity, 3] = 0.0
    return np.ascontiguousarray(points)


# ----------------------------------------------------------------------------- writing


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds from a builtin_interfaces/Time (rclpy or rosbags), rclpy Time, or int ns."""
    if isinstance(stamp, (int, np.integer)) and not isinstance(stamp, bool):
        return int(stamp)
    if hasattr(stamp, "nanoseconds"):  # rclpy.time.Time
        return int(stamp.nanoseconds)
    if hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    raise TypeError(f"cannot read a time stamp from {type(stamp).__name__}: {stamp!r}")


def ns_to_stamp(ns: int):
    """builtin_interfaces/msg/Time (rclpy) for a non-negative nanosecond count."""
    from builtin_interfaces.msg import Time

    ns = int(ns)
    if ns < 0:
        raise ValueError(f"time stamp must be non-negative, got {ns} ns")
    sec, nanosec = divmod(ns, 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


@dataclass(frozen=True)
class PackedPoints:
    """Little-endian PointCloud2 payload: (name, offset, datatype) fields, one row per point."""

    fields: tuple[tuple[str, int, int], ...]
    point_step: int
    width: int
    data: bytes
    is_dense: bool


def pack_points(points: Any, fields: Sequence[str] | None = None, dtype: Any = np.float32) -> PackedPoints:
    """Pack an (N, 3|4) array as unorganized little-endian PointCloud2 data.

    The message-independent half of :func:`array_to_cloud` (the bag writer fills rosbags
    messages from it). See there for ``fields`` and ``dtype``.
    """
    array_points = np.asarray(points)
    if array_points.ndim != 2 or array_points.shape[1] not in (3, 4):
        raise PointCloud2Error(
            f"points must have shape (N, 3) or (N, 4), got {array_points.shape}"
        )
    if array_points.dtype.kind not in "biuf":
        raise PointCloud2Error(f"points must be numeric, got dtype {array_points.dtype}")
    num_columns = array_points.shape[1]
    names = tuple(fields) if fields is not None else ("x", "y", "z", "intensity")[:num_columns]
    if len(names) != num_columns:
        raise PointCloud2Error(
            f"fields {names} name {len(names)} columns but points have {num_columns}"
        )
    if len(set(names)) != len(names) or not all(isinstance(n, str) and n for n in names):
        raise PointCloud2Error(f"field names must be distinct non-empty strings, got {names}")

    field_dtype = np.dtype(dtype).newbyteorder("<")
    if field_dtype not in _NUMPY_TO_DATATYPE:
        raise PointCloud2Error(
            f"dtype {np.dtype(dtype)} is not a PointField type (int8..uint32, float32, float64)"
        )
    values = array_points.astype(np.float64, copy=False)
    finite = np.isfinite(values)
    if field_dtype.kind in "iu":
        if not finite.all():
            raise PointCloud2Error(f"points contain NaN/Inf, which {field_dtype.name} cannot hold")
        info = np.iinfo(field_dtype)
        values = np.rint(values)
        if values.size and (values.min() < info.min or values.max() > info.max):
            raise PointCloud2Error(
                f"points span [{values.min()}, {values.max()}], outside {field_dtype.name} "
                f"range [{info.min}, {info.max}]"
            )
    elif field_dtype.itemsize == 4:
        too_big = finite & (np.abs(values) > np.finfo(np.float32).max)
        if too_big.any():
            raise PointCloud2Error("points contain finite values beyond float32 range")
    itemsize = field_dtype.itemsize
    datatype = _NUMPY_TO_DATATYPE[field_dtype]
    return PackedPoints(
        fields=tuple((name, i * itemsize, datatype) for i, name in enumerate(names)),
        point_step=itemsize * num_columns,
        width=int(array_points.shape[0]),
        data=np.ascontiguousarray(values.astype(field_dtype)).tobytes(),
        is_dense=bool(finite.all()),
    )


def array_to_cloud(
    points: Any,
    frame_id: str,
    stamp: Any = None,
    *,
    fields: Sequence[str] | None = None,
    dtype: Any = np.float32,
):
    """An unorganized little-endian sensor_msgs/PointCloud2 (rclpy) from an (N, 3|4) array.

    Args:
        points: (N, 3) or (N, 4) array-like; columns are named by ``fields``.
        frame_id: header.frame_id.
        stamp: None (time 0), builtin_interfaces/Time, rclpy Time or int nanoseconds.
        fields: column names; default ("x", "y", "z") for 3 columns and
            ("x", "y", "z", "intensity") for 4. Must name one field per column.
        dtype: numpy dtype of every field (any of the 8 PointField types); integer types
            round to nearest and reject non-finite or out-of-range values.

    Empty clouds (N = 0) are written as width 0. NaN rows are kept; is_dense says whether any
    non-finite value is present.
    """
    from sensor_msgs.msg import PointCloud2, PointField

    if not isinstance(frame_id, str):
        raise PointCloud2Error(f"frame_id must be a string, got {type(frame_id).__name__}")
    packed = pack_points(points, fields, dtype)
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    msg.header.stamp = ns_to_stamp(0 if stamp is None else stamp_to_ns(stamp))
    msg.height = 1
    msg.width = packed.width
    msg.fields = [PointField(name=name, offset=offset, datatype=datatype, count=1)
                  for name, offset, datatype in packed.fields]
    msg.is_bigendian = False
    msg.point_step = packed.point_step
    msg.row_step = packed.point_step * packed.width
    msg.is_dense = packed.is_dense
    # Assigning an array.array skips rclpy's per-element validation of sequences.
    buffer = array.array("B")
    buffer.frombytes(packed.data)
    msg.data = buffer
    return msg
