"""cvsd_model.io: every real file format in ../shared/data, round trips, hand-made files, errors.

Independent expectations: file sizes and header counts, raw numpy views of the same bytes,
Open3D's own (C++) PCD/PLY readers, and hand-assembled byte strings.
"""
import struct

import numpy as np
import pytest

from cvsd_model.io import (CloudReadError, TransformReadError, load_kitti_pairs, load_reference_pairs,
                           lzf_compress, lzf_decompress, read_points, read_transform, write_points)


def _open3d():
    """Open3D is only the independent referee here; io itself does not need it."""
    return pytest.importorskip("open3d")

NUSCENES_BIN = "nuscenes_sample/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"


def _assert_cloud(points, max_range_m=400.0):
    assert points.dtype == np.float32
    assert points.ndim == 2 and points.shape[1] == 4
    assert points.flags.c_contiguous
    assert np.isfinite(points).all()
    ranges = np.linalg.norm(points[:, :3], axis=1)
    assert ranges.max() < max_range_m
    assert 2.0 < np.median(ranges) < 60.0  # a street-level scan, not a unit mix-up


def _open3d_xyz_intensity(path, intensity_attribute="intensity"):
    """Open3D's tensor reader keeps extra attributes; its legacy reader is xyz only."""
    cloud = _open3d().t.io.read_point_cloud(str(path))
    xyz = cloud.point.positions.numpy()
    intensity = cloud.point[intensity_attribute].numpy().reshape(-1)
    return xyz, intensity


# --------------------------------------------------------------------------------------------
# real files
# --------------------------------------------------------------------------------------------
def test_kitti_bin_count_is_file_size_over_16_and_matches_raw_floats(shared_data):
    path = shared_data / "kitti_odometry_00/velodyne/000000.bin"
    points = read_points(path)
    assert len(points) == path.stat().st_size // 16 == 124668
    _assert_cloud(points, max_range_m=130.0)
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    np.testing.assert_array_equal(points, raw)
    # KITTI reflectance is normalised to [0, 1).
    assert points[:, 3].min() >= 0.0 and 0.5 < points[:, 3].max() < 1.0


def test_nuscenes_pcd_bin_count_is_file_size_over_20_and_ring_dropped(shared_data):
    path = shared_data / NUSCENES_BIN
    points = read_points(path)
    assert len(points) == path.stat().st_size // 20 == 34688
    _assert_cloud(points, max_range_m=130.0)
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 5)
    np.testing.assert_array_equal(points, raw[:, :4])
    assert points[:, 3].max() > 100.0  # 0..255 intensity, not the 0..31 ring index
    assert raw[:, 4].max() == 31.0  # the dropped column really was the HDL-32E ring


@pytest.mark.parametrize("name", ["av2_sample/315966265259836000.feather.npy",
                                  "ouster/OS-1-128_v2.3.0_1024x10_lb_n3_scan1.npy",
                                  "ouster/OS-0-32-U1_v2.2.0_1024x10_scan1.npy"])
def test_npy_scans_read_as_stored(shared_data, name):
    path = shared_data / name
    points = read_points(path)
    stored = np.load(path)
    np.testing.assert_array_equal(points, stored.astype(np.float32))
    _assert_cloud(points, max_range_m=350.0)
    assert 200.0 < points[:, 3].max() <= 255.0


def test_ply_scalar_intensity_matches_open3d(shared_data):
    path = shared_data / "gicp_pair/source.ply"
    points = read_points(path)
    assert len(points) == 69792  # "element vertex 69792" in the header
    xyz, intensity = _open3d_xyz_intensity(path, "scalar_intensity")
    np.testing.assert_array_equal(points[:, :3], xyz)
    np.testing.assert_array_equal(points[:, 3], intensity)
    assert np.isfinite(points).all() and points[:, 3].max() > 100.0


@pytest.mark.parametrize("name, count, data_kind", [
    ("livox_mid100/unit1_10.pcd", 240887, "binary"),  # WIDTH 0 HEIGHT 0: POINTS decides
    ("hesai_pandar/qt.pcd", 12414, "binary"),  # extra float64 field "t"
    ("hesai_pandar/p64.pcd", 77547, "binary_compressed"),  # uint16 ring, float64 timestamp
    ("hesai_camera/0.pcd", 78238, "ascii"),
])
def test_pcd_variants_match_open3d(shared_data, name, count, data_kind):
    path = shared_data / name
    assert f"DATA {data_kind}".encode() in path.read_bytes()[:1000]
    points = read_points(path)
    assert len(points) == count
    _assert_cloud(points, max_range_m=250.0)
    xyz, intensity = _open3d_xyz_intensity(path)
    if data_kind == "ascii":
        # We parse the decimal text in float64 then round once; Open3D rounds differently by
        # at most an ulp or two of float32.
        np.testing.assert_allclose(points[:, :3], xyz, rtol=2e-7, atol=1e-6)
    else:
        np.testing.assert_array_equal(points[:, :3], xyz)
    np.testing.assert_array_equal(points[:, 3], intensity)


def test_intensity_scales_per_sensor(shared_data):
    """Intensity is passed through in each sensor's own scale (see the io module docstring)."""
    kitti = read_points(shared_data / "kitti_odometry_00/velodyne/000000.bin")[:, 3]
    pandar = read_points(shared_data / "hesai_pandar/p64.pcd")[:, 3]
    livox = read_points(shared_data / "livox_mid100/unit2_12.pcd")[:, 3]
    assert kitti.max() < 1.0
    assert 200.0 < pandar.max() <= 255.0 and np.array_equal(pandar, np.round(pandar))
    assert not livox.any()  # these MID-100 files store an all-zero intensity field


def test_read_transform_of_gicp_pair_matches_file_text(shared_data):
    transform = read_transform(shared_data / "gicp_pair/T_target_source.txt")
    assert transform.shape == (4, 4) and transform.dtype == np.float64
    np.testing.assert_array_equal(transform[0], [0.999925, 0.0121483, -0.00177009, 0.488882])
    np.testing.assert_array_equal(transform[2], [0.00174218, 0.00230791, 0.999996, -0.0253342])
    np.testing.assert_array_equal(transform[3], [0, 0, 0, 1])


def test_reference_pairs_load_and_agree_with_other_files(shared_data):
    pairs = load_reference_pairs(shared_data)
    assert len(pairs) == 16 and len({p.name for p in pairs}) == 16
    for pair in pairs:
        assert pair.src.is_file() and pair.tgt.is_file(), pair.name
        assert pair.T_tgt_src.shape == (4, 4)
        # the stored translation magnitude is the one of the matrix
        assert abs(np.linalg.norm(pair.T_tgt_src[:3, 3]) - pair.ref_translation_m) < 1e-3
        assert pair.icp_from_ref_moves_m >= 0.0
    by_name = {p.name: p for p in pairs}
    gicp = by_name["small_gicp_source_to_target"]
    np.testing.assert_allclose(gicp.T_tgt_src, read_transform(shared_data / "gicp_pair/T_target_source.txt"),
                               atol=1e-6)
    official = {(k.target_frame, k.source_frame): k for k in
                load_kitti_pairs(shared_data / "kitti_odometry_00/pairs_velodyne_frame.txt")
                if k.kind == "official"}
    kitti01 = by_name["kitti00_0_1"]
    assert kitti01.src.name == "000001.bin" and kitti01.tgt.name == "000000.bin"
    np.testing.assert_allclose(kitti01.T_tgt_src, official[(0, 1)].T_tgt_src, atol=1e-8)


def test_kitti_pairs_parse_and_follow_the_target_from_source_convention(shared_data):
    from scipy.spatial import cKDTree

    pairs = load_kitti_pairs(shared_data / "kitti_odometry_00/pairs_velodyne_frame.txt")
    assert len(pairs) == 20
    assert sorted({p.kind for p in pairs}) == ["icp_refined", "official"]
    first = pairs[0]
    assert (first.kind, first.target_frame, first.source_frame) == ("official", 0, 1)
    assert first.T_tgt_src[0, 3] == 8.587678969e-01  # copied from the file's first line
    assert first.src.name == "000001.bin" and first.tgt.name == "000000.bin"
    # Convention check on the data itself: the transform must map scan j onto scan i, and do
    # so much better than its inverse.
    refined = next(p for p in pairs if p.kind == "icp_refined" and (p.target_frame, p.source_frame) == (0, 2))
    source = read_points(refined.src)[::4, :3].astype(np.float64)
    tree = cKDTree(read_points(refined.tgt)[:, :3])

    def median_gap(T):
        return float(np.median(tree.query(source @ T[:3, :3].T + T[:3, 3])[0]))

    forward, inverse = median_gap(refined.T_tgt_src), median_gap(np.linalg.inv(refined.T_tgt_src))
    assert forward < 0.15 and inverse > 2 * forward


# --------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------
@pytest.fixture()
def random_cloud():
    rng = np.random.default_rng(7)
    cloud = rng.normal(0.0, 30.0, size=(1000, 4)).astype(np.float32)
    cloud[:, 3] = rng.uniform(0, 255, 1000).astype(np.float32)
    cloud[0] = [1e-30, -3.4e38, 7.0, 0.0]  # extreme but finite float32 values survive
    return cloud


@pytest.mark.parametrize("name, options", [
    ("cloud.bin", {}), ("cloud.npy", {}), ("cloud.ply", {}), ("cloud.pcd", {}),
    ("cloud.pcd", {"pcd_data": "binary_compressed"}), ("cloud.pcd", {"pcd_data": "ascii"}),
])
def test_write_read_round_trip_is_bit_exact(tmp_path, random_cloud, name, options):
    path = write_points(tmp_path / name, random_cloud, **options)
    np.testing.assert_array_equal(read_points(path), random_cloud)


@pytest.mark.parametrize("name, options", [
    ("cloud.ply", {}), ("cloud.pcd", {}), ("cloud.pcd", {"pcd_data": "binary_compressed"}),
    ("cloud.pcd", {"pcd_data": "ascii"}),
])
def test_written_files_are_readable_by_open3d(tmp_path, random_cloud, name, options):
    path = write_points(tmp_path / name, random_cloud[1:], **options)
    xyz, intensity = _open3d_xyz_intensity(path)
    np.testing.assert_allclose(xyz, random_cloud[1:, :3], rtol=1e-7)
    np.testing.assert_allclose(intensity, random_cloud[1:, 3], rtol=1e-7)


def test_xyz_only_input_is_written_with_zero_intensity(tmp_path):
    xyz = np.arange(30, dtype=np.float64).reshape(10, 3) + 0.25
    for name in ("a.bin", "a.npy", "a.pcd", "a.ply"):
        points = read_points(write_points(tmp_path / name, xyz))
        np.testing.assert_array_equal(points[:, :3], xyz.astype(np.float32))
        assert not points[:, 3].any()


# --------------------------------------------------------------------------------------------
# hand-made files
# --------------------------------------------------------------------------------------------
def test_lzf_decompress_hand_assembled_streams():
    # literal "a" (ctrl 0), then a back reference of length 7 + 5 + 2 = 14 at distance 1
    # (ctrl 0xE0: length code 7, long form; extra byte 5; offset byte 0) -> run of "a".
    assert lzf_decompress(b"\x00a\xe0\x05\x00", 15) == b"a" * 15
    # literal "abc" (ctrl 2), back reference length 3 (code 1 -> ctrl 0x20) distance 3.
    assert lzf_decompress(b"\x02abc\x20\x02", 6) == b"abcabc"
    with pytest.raises(ValueError):
        lzf_decompress(b"\x05ab", 6)  # literal run longer than the input


def test_lzf_compress_round_trip_and_compression():
    rng = np.random.default_rng(3)
    for data in (b"", b"x", bytes(5000), rng.bytes(3000), b"abcabcabd" * 500,
                 np.repeat(rng.normal(size=50).astype(np.float32), 40).tobytes()):
        packed = lzf_compress(data)
        assert lzf_decompress(packed, len(data)) == data
    assert len(lzf_compress(bytes(5000))) < 100


def test_hand_made_binary_compressed_pcd(tmp_path):
    # Two points, column-major blocks: x = (1, 1), y = (2, 2), z = (3, 3), intensity = (0, 0).
    one, two, three = (struct.pack("<f", v) for v in (1.0, 2.0, 3.0))
    stream = b""
    for value in (one, two, three):
        stream += b"\x03" + value + b"\x40\x03"  # 4-byte literal, then copy it (len 4, dist 4)
    stream += b"\x00\x00" + b"\xa0\x00"  # one zero byte, then 7 more by overlapping copy
    header = (b"VERSION .7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              b"WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary_compressed\n")
    path = tmp_path / "tiny.pcd"
    path.write_bytes(header + struct.pack("<II", len(stream), 32) + stream)
    np.testing.assert_array_equal(read_points(path), [[1, 2, 3, 0], [1, 2, 3, 0]])
    # and Open3D decodes the same hand-made stream to the same points
    np.testing.assert_array_equal(np.asarray(_open3d().io.read_point_cloud(str(path)).points),
                                  [[1, 2, 3], [1, 2, 3]])


def test_pcd_mixed_field_types_counts_padding_and_reflectivity(tmp_path):
    record = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("normal", "<f4", (3,)),
                       ("pad", "u1", (2,)), ("reflectivity", "<u2"), ("ring", "<u2")])
    table = np.zeros(3, dtype=record)
    table["x"], table["y"], table["z"] = [1.5, -2.0, np.nan], [0.25, 4.0, 1.0], [3.0, 5.0, 1.0]
    table["normal"] = 9.0
    table["reflectivity"] = [10, 65535, 7]
    table["ring"] = [1, 2, 3]
    header = (b"# made by hand\nVERSION 0.7\nFIELDS x y z normal _ reflectivity ring\n"
              b"SIZE 8 8 8 4 1 2 2\nTYPE F F F F U U U\nCOUNT 1 1 1 3 2 1 1\n"
              b"WIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA binary\n")
    path = tmp_path / "mixed.pcd"
    path.write_bytes(header + table.tobytes())
    # the NaN row is dropped; reflectivity stands in for the missing intensity field
    np.testing.assert_array_equal(read_points(path), [[1.5, 0.25, 3.0, 10.0], [-2.0, 4.0, 5.0, 65535.0]])


def test_pcd_ascii_with_i_field_and_without_intensity(tmp_path):
    with_i = tmp_path / "with_i.pcd"
    with_i.write_text("VERSION 0.7\nFIELDS x y z i\nSIZE 4 4 4 1\nTYPE F F F U\nCOUNT 1 1 1 1\n"
                      "WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3 200\n-4.5 5 6e1 17\n")
    np.testing.assert_array_equal(read_points(with_i), [[1, 2, 3, 200], [-4.5, 5, 60, 17]])
    xyz_only = tmp_path / "xyz.pcd"
    xyz_only.write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nDATA ascii\n7 8 9\n")
    np.testing.assert_array_equal(read_points(xyz_only), [[7, 8, 9, 0]])


def test_ply_ascii_and_big_endian(tmp_path):
    ascii_ply = tmp_path / "a.ply"
    ascii_ply.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                         "property float z\nproperty uchar intensity\nelement face 1\n"
                         "property list uchar int vertex_indices\nend_header\n"
                         "1 2 3 4\n5 6 7 8\n3 0 1 0\n")
    np.testing.assert_array_equal(read_points(ascii_ply), [[1, 2, 3, 4], [5, 6, 7, 8]])
    big = tmp_path / "b.ply"
    body = struct.pack(">ddd", 1.25, -2.5, 1e3) + struct.pack(">ddd", 0.0, 0.5, 2.0)
    big.write_bytes(b"ply\nformat binary_big_endian 1.0\ncomment no intensity\nelement vertex 2\n"
                    b"property double x\nproperty double y\nproperty double z\nend_header\n" + body)
    np.testing.assert_array_equal(read_points(big), [[1.25, -2.5, 1000, 0], [0, 0.5, 2, 0]])


def test_npy_shapes_and_structured(tmp_path):
    np.save(tmp_path / "xyz.npy", np.array([[1.0, 2.0, 3.0]]))
    np.testing.assert_array_equal(read_points(tmp_path / "xyz.npy"), [[1, 2, 3, 0]])
    np.save(tmp_path / "wide.npy", np.array([[1, 2, 3, 4, 5, 6]], dtype=np.float64))
    np.testing.assert_array_equal(read_points(tmp_path / "wide.npy"), [[1, 2, 3, 4]])
    structured = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "u1")])
    structured["x"], structured["intensity"] = [1, 2], [50, 60]
    np.save(tmp_path / "structured.npy", structured)
    np.testing.assert_array_equal(read_points(tmp_path / "structured.npy"), [[1, 0, 0, 50], [2, 0, 0, 60]])


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------
def _bad_files(tmp_path):
    """(file name, how to make it) for every failure read_points must report."""
    def write(name, data):
        path = tmp_path / name
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
        return path

    header = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA {kind}\n"
    return {
        "missing.bin": lambda: tmp_path / "missing.bin",
        "empty.bin": lambda: write("empty.bin", b""),
        "odd_size.bin": lambda: write("odd_size.bin", bytes(17)),
        "odd_size.pcd.bin": lambda: write("odd_size.pcd.bin", bytes(32)),  # 32 % 20 != 0
        "all_nan.bin": lambda: write("all_nan.bin", np.full((3, 4), np.nan, np.float32).tobytes()),
        "cloud.xyz": lambda: write("cloud.xyz", "1 2 3\n"),
        "garbage.pcd": lambda: write("garbage.pcd", b"\x00\x01 not a pcd at all"),
        "zero_points.pcd": lambda: write("zero_points.pcd", header.format(n=0, kind="binary")),
        "truncated.pcd": lambda: write("truncated.pcd",
                                       header.format(n=10, kind="binary").encode() + bytes(20)),
        "short_ascii.pcd": lambda: write("short_ascii.pcd", header.format(n=2, kind="ascii") + "1 2 3\n"),
        "no_xyz.pcd": lambda: write("no_xyz.pcd",
                                    "FIELDS a b\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n"),
        "bad_type.pcd": lambda: write("bad_type.pcd",  # 3-byte floats do not exist
                                      "FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n"),
        "bad_lzf.pcd": lambda: write("bad_lzf.pcd", header.format(n=1, kind="binary_compressed").encode()
                                     + struct.pack("<II", 3, 12) + b"\x1f\x00\x00"),
        "garbage.ply": lambda: write("garbage.ply", b"plx\nnonsense"),
        "mesh_only.ply": lambda: write("mesh_only.ply",
                                       "ply\nformat ascii 1.0\nelement face 0\nend_header\n"),
        "vector.npy": lambda: (np.save(tmp_path / "vector.npy", np.arange(4.0)), tmp_path / "vector.npy")[1],
        "empty.npy": lambda: (np.save(tmp_path / "empty.npy", np.zeros((0, 4))), tmp_path / "empty.npy")[1],
        "objects.npy": lambda: (np.save(tmp_path / "objects.npy", np.array([[1, "a", None]], dtype=object)),
                                tmp_path / "objects.npy")[1],
        "not_npy.npy": lambda: write("not_npy.npy", b"hello"),
    }


BAD_FILE_NAMES = ["missing.bin", "empty.bin", "odd_size.bin", "odd_size.pcd.bin", "all_nan.bin",
                  "cloud.xyz", "garbage.pcd", "zero_points.pcd", "truncated.pcd", "short_ascii.pcd",
                  "no_xyz.pcd", "bad_type.pcd", "bad_lzf.pcd", "garbage.ply", "mesh_only.ply",
                  "vector.npy", "empty.npy", "objects.npy", "not_npy.npy"]


def test_every_bad_file_case_is_parametrized(tmp_path):
    assert sorted(_bad_files(tmp_path)) == sorted(BAD_FILE_NAMES)


@pytest.mark.parametrize("name", BAD_FILE_NAMES)
def test_bad_files_raise_one_line_cloud_read_error_naming_the_file(tmp_path, name):
    path = _bad_files(tmp_path)[name]()
    with pytest.raises(CloudReadError) as caught:
        read_points(path)
    message = str(caught.value)
    assert name in message and "\n" not in message
    assert isinstance(caught.value, ValueError)


def test_directory_is_not_a_cloud(tmp_path):
    with pytest.raises(CloudReadError, match="not a regular file"):
        read_points(tmp_path)


def test_write_rejects_bad_shapes_and_formats(tmp_path):
    with pytest.raises(ValueError, match="N x 3"):
        write_points(tmp_path / "a.bin", np.zeros((5, 2)))
    with pytest.raises(ValueError, match="cannot write"):
        write_points(tmp_path / "a.pcd.bin", np.zeros((5, 4)))
    with pytest.raises(ValueError, match="pcd_data"):
        write_points(tmp_path / "a.pcd", np.zeros((5, 4)), pcd_data="lz4")


def test_read_transform_forms_and_errors(tmp_path):
    three_by_four = tmp_path / "T34.txt"
    three_by_four.write_text("# rotation about z by 90 deg, then (1, 2, 3)\n0 -1 0 1\n1 0 0 2\n0 0 1 3\n")
    expected = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], dtype=float)
    np.testing.assert_array_equal(read_transform(three_by_four), expected)
    commas = tmp_path / "T44.csv"
    commas.write_text("\n".join(",".join(str(v) for v in row) for row in expected))
    np.testing.assert_array_equal(read_transform(commas), expected)
    for name, text in [("short.txt", "1 0 0\n0 1 0\n"), ("scaled.txt", "2 0 0 0\n0 2 0 0\n0 0 2 0\n"),
                       ("mirror.txt", "-1 0 0 0\n0 1 0 0\n0 0 1 0\n"), ("words.txt", "one two\n"),
                       ("bad_last_row.txt", "1 0 0 0\n0 1 0 0\n0 0 1 0\n1 0 0 1\n")]:
        (tmp_path / name).write_text(text)
        with pytest.raises(TransformReadError, match=name):
            read_transform(tmp_path / name)
    with pytest.raises(TransformReadError, match="nope.txt"):
        read_transform(tmp_path / "nope.txt")
