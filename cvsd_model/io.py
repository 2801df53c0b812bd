"""Reading and writing LiDAR clouds, reference transforms and reference pair lists.

Every cloud reader returns one shape: ``(N, 4) float32`` rows of ``x, y, z, intensity`` in the
file's own frame, with non-finite rows dropped. Intensity is passed through in the sensor's own
scale (KITTI reflectance is 0..1, most spinning sensors report 0..255); a file without an
intensity channel yields zeros.

Formats: KITTI ``.bin`` (float32 x 4), nuScenes ``.pcd.bin`` (float32 x 5, ring dropped),
``.npy`` (N x 3, N x 4+ or a structured array with x/y/z fields), PCD (ascii, binary and
binary_compressed, any field types) and PLY (ascii and binary). PCD and PLY are parsed here
rather than through Open3D because Open3D's readers drop the intensity channel.

Any failure to produce a cloud raises :class:`CloudReadError` (a ``ValueError``) whose one-line
message names the file.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

__all__ = [
    "CloudReadError",
    "TransformReadError",
    "read_points",
    "read_map",
    "map_tile_files",
    "write_points",
    "read_transform",
    "ReferencePair",
    "KittiPair",
    "load_reference_pairs",
    "load_kitti_pairs",
    "lzf_compress",
    "lzf_decompress",
]


class CloudReadError(ValueError):
    """A point cloud file is missing, empty, malformed or of an unsupported format."""


class TransformReadError(ValueError):
    """A transform or pair-list file is missing or does not hold valid rigid transforms."""


# Field names that carry the return strength, in order of preference. Ouster calls it
# "reflectivity" (calibrated) beside "intensity" (raw signal); CloudCompare exports "scalar_*".
_INTENSITY_NAMES = ("intensity", "reflectivity", "reflectance", "remission", "i",
                    "scalar_intensity", "scalar_reflectivity", "scalar_reflectance")

SUPPORTED_SUFFIXES = (".bin", ".pcd.bin", ".npy", ".pcd", ".ply")


def _fail(path: Path, why: str) -> CloudReadError:
    return CloudReadError(f"{path}: {why}")


def _cloud_suffix(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".pcd.bin"):
        return ".pcd.bin"
    return path.suffix.lower()


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------
def read_points(path: str | Path) -> np.ndarray:
    """Read a LiDAR cloud as ``(N, 4) float32`` (x, y, z, intensity), non-finite rows dropped.

    Raises CloudReadError (one line, naming the file) when the file is missing, has an
    unsupported suffix, is malformed or truncated, or holds no finite point.
    """
    path = Path(path)
    if not path.exists():
        raise _fail(path, "no such file")
    if not path.is_file():
        raise _fail(path, "not a regular file")
    suffix = _cloud_suffix(path)
    readers = {".bin": _read_kitti_bin, ".pcd.bin": _read_nuscenes_bin, ".npy": _read_npy,
               ".pcd": _read_pcd, ".ply": _read_ply}
    reader = readers.get(suffix)
    if reader is None:
        raise _fail(path, f"unsupported cloud format {suffix or '(no suffix)'!r}; "
                          f"expected one of {', '.join(SUPPORTED_SUFFIXES)}")
    try:
        points = reader(path)
    except CloudReadError:
        raise
    except (OSError, ValueError, struct.error, UnicodeDecodeError) as exc:
        # Malformed content surfaces as many different numpy/struct errors; report them as one.
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise _fail(path, f"unreadable {suffix} file ({message})") from exc
    points = np.asarray(points, dtype=np.float32)
    points = points[np.isfinite(points).all(axis=1)]
    if points.shape[0] == 0:
        raise _fail(path, "cloud is empty (no finite points)")
    return np.ascontiguousarray(points)


AUTOWARE_MAP_METADATA = "pointcloud_map_metadata.yaml"


def map_tile_files(directory: str | Path) -> list[Path]:
    """The PCD tiles of a tiled map directory, sorted by name: the files Autoware's
    `pointcloud_map_metadata.yaml` lists (each `name.pcd: [x_min, y_min]`), or without it every
    `*.pcd` in the directory (as many SLAM tools write their map in tiles)."""
    directory = Path(directory)
    metadata = directory / AUTOWARE_MAP_METADATA
    if metadata.is_file():
        import yaml

        try:
            data = yaml.safe_load(metadata.read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise _fail(metadata, f"unreadable tile metadata ({str(exc).splitlines()[0]})") from exc
        if not isinstance(data, dict):
            raise _fail(metadata, "tile metadata is not a mapping")
        names = sorted(str(k) for k in data if str(k).lower().endswith(".pcd"))
        if not names:
            raise _fail(metadata, "tile metadata lists no .pcd file")
        missing = [n for n in names if not (directory / n).is_file()]
        if missing:
            raise _fail(metadata, f"lists {len(missing)} tile(s) that are not there: {', '.join(missing[:3])}")
        return [directory / n for n in names]
    tiles = sorted(p for p in directory.iterdir() if p.is_file() and p.suffix.lower() == ".pcd")
    if not tiles:
        raise _fail(directory, "a map directory needs .pcd tiles (or an Autoware pointcloud_map_metadata.yaml)")
    return tiles


def read_map(path: str | Path) -> np.ndarray:
    """A prior map as ``(N, 4) float32``: one cloud file (read_points), or a directory of PCD
    tiles (map_tile_files) read as one map, tile after tile in name order."""
    path = Path(path)
    if path.is_dir():
        return np.ascontiguousarray(np.concatenate([read_points(tile) for tile in map_tile_files(path)]))
    return read_points(path)


def _read_float_rows(path: Path, columns: int, what: str) -> np.ndarray:
    size = path.stat().st_size
    row_bytes = 4 * columns
    if size == 0:
        raise _fail(path, "cloud is empty (0 bytes)")
    if size % row_bytes:
        raise _fail(path, f"size {size} bytes is not a multiple of {row_bytes} "
                          f"({what}: {columns} float32 per point)")
    return np.fromfile(path, dtype="<f4").reshape(-1, columns)


def _read_kitti_bin(path: Path) -> np.ndarray:
    return _read_float_rows(path, 4, "KITTI .bin")


def _read_nuscenes_bin(path: Path) -> np.ndarray:
    # x, y, z, intensity, ring: the ring index is dropped, it is not part of the point contract.
    return _read_float_rows(path, 5, "nuScenes .pcd.bin")[:, :4]


def _read_npy(path: Path) -> np.ndarray:
    array = np.load(path, allow_pickle=False)
    if array.dtype.names:  # structured array, e.g. saved from a PointCloud2 conversion
        return _columns_from_fields(path, {n: array[n] for n in array.dtype.names}, len(array))
    if array.ndim != 2 or array.shape[1] < 3:
        raise _fail(path, f"array of shape {array.shape} is not N x 3 or N x 4+")
    if not np.issubdtype(array.dtype, np.number):
        raise _fail(path, f"array dtype {array.dtype} is not numeric")
    out = np.zeros((array.shape[0], 4), dtype=np.float32)
    out[:, : min(4, array.shape[1])] = array[:, :4]
    return out


def _columns_from_fields(path: Path, fields: dict, count: int) -> np.ndarray:
    """Assemble (N, 4) from named per-point fields (x, y, z required; intensity optional)."""
    lower = {name.lower(): name for name in fields}
    missing = [axis for axis in "xyz" if axis not in lower]
    if missing:
        raise _fail(path, f"no {'/'.join(missing)} field (fields: {' '.join(fields)})")
    out = np.zeros((count, 4), dtype=np.float32)
    for column, axis in enumerate("xyz"):
        out[:, column] = np.asarray(fields[lower[axis]]).reshape(count, -1)[:, 0]
    for name in _INTENSITY_NAMES:
        if name in lower:
            out[:, 3] = np.asarray(fields[lower[name]]).reshape(count, -1)[:, 0]
            break
    return out


# --- PCD ------------------------------------------------------------------------------------
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8",
              ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
              ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}


@dataclass
class _PcdHeader:
    fields: list[str]
    dtypes: list[np.dtype]
    counts: list[int]
    points: int
    data: str
    data_offset: int


def _parse_pcd_header(path: Path, raw: bytes) -> _PcdHeader:
    entries: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0:
            raise _fail(path, "PCD header has no DATA line")
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        entries[key.upper()] = values
        if key.upper() == "DATA":
            break
    if "FIELDS" not in entries:
        raise _fail(path, "PCD header has no FIELDS line")
    fields = entries["FIELDS"]
    n = len(fields)
    sizes = [int(v) for v in entries.get("SIZE", ["4"] * n)]
    types = [v.upper() for v in entries.get("TYPE", ["F"] * n)]
    counts = [int(v) for v in entries.get("COUNT", ["1"] * n)]
    if not (len(sizes) == len(types) == len(counts) == n):
        raise _fail(path, f"PCD header FIELDS/SIZE/TYPE/COUNT lengths differ "
                          f"({n}/{len(sizes)}/{len(types)}/{len(counts)})")
    dtypes = []
    for name, kind, size in zip(fields, types, sizes):
        if (kind, size) not in _PCD_TYPES:
            raise _fail(path, f"PCD field {name!r} has unsupported TYPE {kind} SIZE {size}")
        dtypes.append(np.dtype(_PCD_TYPES[(kind, size)]))
    if "POINTS" in entries:
        points = int(entries["POINTS"][0])
    else:
        points = int(entries.get("WIDTH", ["0"])[0]) * int(entries.get("HEIGHT", ["1"])[0])
    data = entries["DATA"][0].lower() if entries["DATA"] else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise _fail(path, f"PCD DATA {data!r} is not ascii, binary or binary_compressed")
    return _PcdHeader(fields, dtypes, counts, points, data, offset)


def _read_pcd(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    if not raw:
        raise _fail(path, "cloud is empty (0 bytes)")
    header = _parse_pcd_header(path, raw)
    if header.points <= 0:
        raise _fail(path, "cloud is empty (PCD header declares 0 points)")
    body = raw[header.data_offset:]
    n = header.points
    fields: dict[str, np.ndarray] = {}
    if header.data == "ascii":
        values = np.array(body.split(), dtype=np.float64)
        width = sum(header.counts)
        if values.size < n * width:
            raise _fail(path, f"PCD ascii data holds {values.size} values, header needs {n * width}")
        table = values[: n * width].reshape(n, width)
        column = 0
        for name, count in zip(header.fields, header.counts):
            fields[name] = table[:, column: column + count]
            column += count
    elif header.data == "binary":
        # Padding fields are all called "_" in PCL files; structured dtypes need unique names.
        record = np.dtype([(f"f{k}", dt, (c,)) for k, (dt, c)
                           in enumerate(zip(header.dtypes, header.counts))])
        if len(body) < n * record.itemsize:
            raise _fail(path, f"PCD binary data is truncated ({len(body)} bytes, "
                              f"header needs {n * record.itemsize})")
        table = np.frombuffer(body, dtype=record, count=n)
        for k, name in enumerate(header.fields):
            fields[name] = table[f"f{k}"]
    else:
        if len(body) < 8:
            raise _fail(path, "PCD binary_compressed data is truncated (no size words)")
        compressed_size, uncompressed_size = struct.unpack("<II", body[:8])
        if len(body) < 8 + compressed_size:
            raise _fail(path, f"PCD binary_compressed data is truncated ({len(body) - 8} of "
                              f"{compressed_size} bytes)")
        expected = n * sum(dt.itemsize * c for dt, c in zip(header.dtypes, header.counts))
        if uncompressed_size != expected:
            raise _fail(path, f"PCD binary_compressed declares {uncompressed_size} bytes, "
                              f"header fields need {expected}")
        data = lzf_decompress(body[8: 8 + compressed_size], uncompressed_size)
        # Compressed PCD stores each field as one contiguous block (column-major).
        offset = 0
        for name, dt, count in zip(header.fields, header.dtypes, header.counts):
            block = dt.itemsize * count * n
            fields[name] = np.frombuffer(data, dtype=dt, count=count * n,
                                         offset=offset).reshape(n, count)
            offset += block
    fields.pop("_", None)
    return _columns_from_fields(path, fields, n)


# --- PLY ------------------------------------------------------------------------------------
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
              "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
              "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    if not raw.startswith(b"ply"):
        raise _fail(path, "not a PLY file (missing 'ply' magic)")
    end = raw.find(b"end_header")
    if end < 0:
        raise _fail(path, "PLY header has no end_header")
    body_start = raw.find(b"\n", end) + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str | None]]]] = []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise _fail(path, "PLY property before any element")
            if words[1] == "list":
                elements[-1][2].append((words[-1], None))
            else:
                if words[1] not in _PLY_TYPES:
                    raise _fail(path, f"PLY property type {words[1]!r} is not supported")
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _fail(path, f"PLY format {fmt!r} is not supported")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise _fail(path, "PLY file has no vertex element")
    vertex_index = names.index("vertex")
    _, count, props = elements[vertex_index]
    if count == 0:
        raise _fail(path, "cloud is empty (PLY declares 0 vertices)")
    if any(dt is None for _, dt in props):
        raise _fail(path, "PLY vertex element has list properties (not a point cloud)")
    body = raw[body_start:]
    if fmt == "ascii":
        text_lines = body.decode("ascii", errors="replace").splitlines()
        skip = sum(e[1] for e in elements[:vertex_index])
        rows = text_lines[skip: skip + count]
        if len(rows) < count:
            raise _fail(path, f"PLY ascii data holds {len(rows)} of {count} vertices")
        table = np.array(" ".join(rows).split(), dtype=np.float64).reshape(count, len(props))
        fields = {name: table[:, k] for k, (name, _) in enumerate(props)}
        return _columns_from_fields(path, fields, count)
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = 0
    for name, n_items, eprops in elements[:vertex_index]:
        if any(dt is None for _, dt in eprops):
            raise _fail(path, f"PLY element {name!r} before vertex has list properties")
        offset += n_items * sum(np.dtype(dt).itemsize for _, dt in eprops)
    record = np.dtype([(f"p{k}", order + dt) for k, (_, dt) in enumerate(props)])
    if len(body) < offset + count * record.itemsize:
        raise _fail(path, f"PLY binary data is truncated ({len(body)} bytes)")
    table = np.frombuffer(body, dtype=record, count=count, offset=offset)
    fields = {name: table[f"p{k}"] for k, (name, _) in enumerate(props)}
    return _columns_from_fields(path, fields, count)


# --------------------------------------------------------------------------------------------
# LZF (the compression of PCD binary_compressed), pure Python
# --------------------------------------------------------------------------------------------
def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress an LZF stream (liblzf format, as written by PCL) of known output size.

    Control byte ``c < 32``: a literal run of ``c + 1`` bytes follows. Otherwise a back
    reference: length ``(c >> 5) + 2`` (``c >> 5 == 7`` adds the next byte), distance
    ``((c & 31) << 8) + next byte + 1``.
    """
    out = bytearray()
    src = memoryview(data)
    i, n = 0, len(data)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            if i + run > n:
                raise ValueError("LZF literal run past end of input")
            out += src[i: i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise ValueError("LZF back reference past end of input")
            length += src[i]
            i += 1
        if i >= n:
            raise ValueError("LZF back reference past end of input")
        start = len(out) - ((ctrl & 31) << 8) - src[i] - 1
        i += 1
        length += 2
        if start < 0:
            raise ValueError("LZF back reference before start of output")
        distance = len(out) - start
        if distance >= length:
            out += out[start: start + length]
        else:
            # Overlapping copy repeats the last `distance` bytes (run-length style).
            pattern = bytes(out[start:])
            reps, rest = divmod(length, distance)
            out += pattern * reps + pattern[:rest]
    if len(out) != expected_size:
        raise ValueError(f"LZF output is {len(out)} bytes, expected {expected_size}")
    return bytes(out)


def lzf_compress(data: bytes) -> bytes:
    """Compress bytes into an LZF stream that :func:`lzf_decompress` (and liblzf) can read.

    Greedy matching on 3-byte prefixes through a dictionary of last positions; not as tight as
    liblzf, but a valid stream (max distance 8192, max match 264).
    """
    data = bytes(data)
    n = len(data)
    out = bytearray()
    literals = bytearray()
    last_seen: dict[bytes, int] = {}

    def flush_literals() -> None:
        for k in range(0, len(literals), 32):
            chunk = literals[k: k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        literals.clear()

    i = 0
    while i < n:
        match_len = 0
        if i + 3 <= n:
            key = data[i: i + 3]
            candidate = last_seen.get(key)
            last_seen[key] = i
            if candidate is not None and i - candidate <= 8192:
                limit = min(264, n - i)
                length = 3
                while length < limit and data[candidate + length] == data[i + length]:
                    length += 1
                match_len = length
                distance = i - candidate - 1
        if match_len >= 3:
            flush_literals()
            code = match_len - 2
            if code < 7:
                out.append((code << 5) | (distance >> 8))
            else:
                out.append((7 << 5) | (distance >> 8))
                out.append(code - 7)
            out.append(distance & 0xFF)
            for k in range(i + 1, min(i + match_len, n - 2)):
                last_seen[data[k: k + 3]] = k
            i += match_len
        else:
            literals.append(data[i])
            i += 1
    flush_literals()
    return bytes(out)


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def _as_xyzi(points) -> np.ndarray:
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 3:
        raise ValueError(f"points must be N x 3 or N x 4+, got shape {array.shape}")
    out = np.zeros((array.shape[0], 4), dtype=np.float32)
    out[:, : min(4, array.shape[1])] = array[:, :4]
    return out


def write_points(path: str | Path, points, *, pcd_data: str = "binary") -> Path:
    """Write an (N, 3) or (N, 4+) cloud as x, y, z, intensity float32; returns the path.

    Formats by suffix: ``.bin`` (KITTI), ``.npy``, ``.pcd`` (``pcd_data`` = ``binary``,
    ``binary_compressed`` or ``ascii``) and ``.ply`` (binary little endian). N x 3 input is
    written with zero intensity. nuScenes ``.pcd.bin`` is not written: its ring channel would
    have to be invented. ``binary_compressed`` uses the pure-Python LZF coder (about 1 s per
    100k points).
    """
    path = Path(path)
    cloud = _as_xyzi(points)
    suffix = _cloud_suffix(path)
    if suffix == ".bin":
        cloud.astype("<f4").tofile(path)
    elif suffix == ".npy":
        np.save(path, cloud, allow_pickle=False)
    elif suffix == ".pcd":
        _write_pcd(path, cloud, pcd_data)
    elif suffix == ".ply":
        header = ("ply\nformat binary_little_endian 1.0\n"
                  f"element vertex {len(cloud)}\n"
                  "property float x\nproperty float y\nproperty float z\n"
                  "property float intensity\nend_header\n")
        path.write_bytes(header.encode("ascii") + cloud.astype("<f4").tobytes())
    else:
        raise ValueError(f"{path}: cannot write format {suffix or '(no suffix)'!r}; "
                         "expected .bin, .npy, .pcd or .ply")
    return path


def _write_pcd(path: Path, cloud: np.ndarray, data: str) -> None:
    if data not in ("ascii", "binary", "binary_compressed"):
        raise ValueError(f"pcd_data must be ascii, binary or binary_compressed, got {data!r}")
    n = len(cloud)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              "FIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")
    if data == "binary":
        body = cloud.astype("<f4").tobytes()
    elif data == "binary_compressed":
        column_major = np.ascontiguousarray(cloud.astype("<f4").T).tobytes()
        compressed = lzf_compress(column_major)
        body = struct.pack("<II", len(compressed), len(column_major)) + compressed
    else:
        # repr of float32 round-trips exactly; "%.9g" is its fixed-width equivalent.
        body = "".join(f"{x:.9g} {y:.9g} {z:.9g} {i:.9g}\n"
                       for x, y, z, i in cloud.tolist()).encode("ascii")
    path.write_bytes(header.encode("ascii") + body)


# --------------------------------------------------------------------------------------------
# transforms and reference pairs
# --------------------------------------------------------------------------------------------
def _as_rigid(values: Iterable[float], where: str, tolerance: float = 1e-3) -> np.ndarray:
    """12 or 16 row-major numbers -> 4x4 float64, checked to be a proper rigid transform."""
    values = np.asarray(list(values), dtype=np.float64)
    if values.size == 12:
        transform = np.eye(4)
        transform[:3, :] = values.reshape(3, 4)
    elif values.size == 16:
        transform = values.reshape(4, 4)
        if not np.allclose(transform[3], [0, 0, 0, 1], atol=1e-9):
            raise TransformReadError(f"{where}: last row {transform[3].tolist()} is not 0 0 0 1")
    else:
        raise TransformReadError(f"{where}: {values.size} numbers, expected 12 (3x4) or 16 (4x4)")
    if not np.isfinite(transform).all():
        raise TransformReadError(f"{where}: transform has non-finite entries")
    rotation = transform[:3, :3]
    if (np.abs(rotation @ rotation.T - np.eye(3)).max() > tolerance
            or np.linalg.det(rotation) < 0):
        raise TransformReadError(f"{where}: rotation block is not orthonormal with det +1")
    return transform


def read_transform(path: str | Path) -> np.ndarray:
    """Read a rigid transform (4x4 or 3x4 numbers, whitespace/commas, '#' comments) as 4x4."""
    path = Path(path)
    if not path.is_file():
        raise TransformReadError(f"{path}: no such file")
    numbers: list[float] = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].replace(",", " ")
        try:
            numbers.extend(float(word) for word in line.split())
        except ValueError as exc:
            raise TransformReadError(f"{path}: non-numeric entry ({exc})") from exc
    return _as_rigid(numbers, str(path))


@dataclass(frozen=True)
class ReferencePair:
    """One pair of ``reference_pairs.json``: ``T_tgt_src`` maps source points into the target frame."""

    name: str
    src: Path
    tgt: Path
    T_tgt_src: np.ndarray
    reference_kind: str
    icp_from_ref_moves_m: float
    icp_from_ref_moves_deg: float
    ref_translation_m: float
    ref_rotation_deg: float
    note: str = ""


def load_reference_pairs(data_dir: str | Path) -> list[ReferencePair]:
    """Read ``<data_dir>/reference_pairs.json`` (or that file itself) with absolute cloud paths."""
    data_dir = Path(data_dir)
    json_path = data_dir if data_dir.is_file() else data_dir / "reference_pairs.json"
    root = json_path.parent
    if not json_path.is_file():
        raise TransformReadError(f"{json_path}: no such file")
    try:
        entries = json.loads(json_path.read_text())
    except json.JSONDecodeError as exc:
        raise TransformReadError(f"{json_path}: invalid JSON ({exc})") from exc
    pairs = []
    for k, entry in enumerate(entries):
        where = f"{json_path} entry {k} ({entry.get('name', '?')})"
        try:
            pairs.append(ReferencePair(
                name=entry["name"], src=root / entry["src"], tgt=root / entry["tgt"],
                T_tgt_src=_as_rigid(np.ravel(entry["T_tgt_src"]), where),
                reference_kind=entry["reference_kind"],
                icp_from_ref_moves_m=float(entry["icp_from_ref_moves_m"]),
                icp_from_ref_moves_deg=float(entry["icp_from_ref_moves_deg"]),
                ref_translation_m=float(entry["ref_translation_m"]),
                ref_rotation_deg=float(entry["ref_rotation_deg"]),
                note=entry.get("note", "")))
        except KeyError as exc:
            raise TransformReadError(f"{where}: missing key {exc}") from exc
    return pairs


@dataclass(frozen=True)
class KittiPair:
    """One line of ``pairs_velodyne_frame.txt``: scan ``source_frame`` mapped into ``target_frame``.

    The file's line ``i j ...`` is T_velo_i<-velo_j, so target = i and source = j.
    ``kind`` is ``official`` (from poses.txt + calib) or ``icp_refined`` (derived, not truth).
    """

    kind: str
    target_frame: int
    source_frame: int
    T_tgt_src: np.ndarray
    src: Path
    tgt: Path


def load_kitti_pairs(path: str | Path) -> list[KittiPair]:
    """Parse ``kitti_odometry_00/pairs_velodyne_frame.txt``; scans are ``velodyne/NNNNNN.bin`` beside it."""
    path = Path(path)
    if not path.is_file():
        raise TransformReadError(f"{path}: no such file")
    scans = path.parent / "velodyne"
    pairs = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        words = line.split()
        where = f"{path}:{number}"
        if len(words) != 15:
            raise TransformReadError(f"{where}: expected 'kind i j' + 12 numbers, got {len(words)} words")
        kind = words[0]
        if kind not in ("official", "icp_refined"):
            raise TransformReadError(f"{where}: unknown kind {kind!r}")
        try:
            target, source = int(words[1]), int(words[2])
            numbers = [float(w) for w in words[3:]]
        except ValueError as exc:
            raise TransformReadError(f"{where}: non-numeric entry ({exc})") from exc
        pairs.append(KittiPair(kind=kind, target_frame=target, source_frame=source,
                               T_tgt_src=_as_rigid(numbers, where),
                               src=scans / f"{source:06d}.bin", tgt=scans / f"{target:06d}.bin"))
    return pairs
