"""cvsd_ros.map_cache: round trip, keys, damaged entries, atomic replacement."""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from cvsd_model.registration import Registrator
from cvsd_model.sim import SpinningLidar, make_map, make_urban_scene
from cvsd_ros import map_cache
from cvsd_ros.map_cache import MapCache, cache_key, checkpoint_identity
from cvsd_ros.relocalizer import MapSettings, build_map, map_fingerprint

SETTINGS = MapSettings(voxel_size=0.3, submap_size=30.0, submap_overlap=10.0, min_submap_points=200)
FAST = {"matching.num_superpoints": 256, "matching.top_k": 128, "fpfh.voxel_size": 0.5,
        "ransac.num_hypotheses": 500, "lgr.iterations": 10}


# FPFH describes a map once (cvsd_ros.map_description); a range limit makes the recipe describe
# submap by submap, the path of backends that cannot describe a map in pieces (cvsd). Both
# entry formats are checked.
PER_SUBMAP = {"fpfh.max_range": 1000.0}


@pytest.fixture(scope="module", params=["described_once", "per_submap"])
def registrator(request) -> Registrator:
    built = Registrator(**recipe(request.param))
    built.test_recipe = request.param
    return built


def recipe(kind: str, **override) -> dict:
    return {**FAST, **(PER_SUBMAP if kind == "per_submap" else {}), **override}


@pytest.fixture(scope="module")
def map_points() -> np.ndarray:
    scene = make_urban_scene(seed=2, size_m=60.0)
    lidar = SpinningLidar(beams=16, horizontal_resolution_deg=1.0, max_range=40.0)
    return make_map(scene, scene.random_sensor_poses(3, seed=1), lidar, voxel_size=0.3)


@pytest.fixture(scope="module")
def prepared(map_points, registrator):
    built = build_map(map_points, SETTINGS, registrator)
    assert len(built.submaps) >= 2, "the fixture map should split into several submaps"
    return built


def assert_same_map(a, b) -> None:
    assert (a.fingerprint, a.num_input_points, a.num_points) == (b.fingerprint, b.num_input_points, b.num_points)
    assert a.describe_seconds == pytest.approx(b.describe_seconds)
    assert len(a.submaps) == len(b.submaps)
    assert (a.description is None) == (b.description is None)
    if a.description is not None:
        assert torch.equal(a.description.points, b.description.points)
        assert torch.equal(a.description.codes, b.description.codes)
        np.testing.assert_array_equal(a.description.centre, b.description.centre)
    for s, t in zip(a.submaps, b.submaps):
        assert s.index == t.index
        np.testing.assert_array_equal(s.origin, t.origin)
        assert s.bounds == t.bounds
        assert s.num_points == t.num_points
        if a.description is None:
            np.testing.assert_array_equal(s.points, t.points)
            assert s.points.dtype == t.points.dtype == np.float32
        else:      # described once: no points per submap, rows of the description
            assert s.points is None and t.points is None
            np.testing.assert_array_equal(s.rows, t.rows)
            np.testing.assert_array_equal(s.superpoints, t.superpoints)
        full_s, full_t = a.descriptors_of(s), b.descriptors_of(t)
        for one, other in ((s.descriptors, t.descriptors), (full_s, full_t)):
            assert torch.equal(one.points, other.points)
            assert torch.equal(one.features, other.features)
            assert one.num_input_points == other.num_input_points
            assert sorted(one.extras) == sorted(other.extras)
            for name in one.extras:
                assert torch.equal(one.extras[name], other.extras[name])


def test_round_trip_equal_and_registers_the_same(tmp_path, map_points, prepared, registrator):
    cache = MapCache(tmp_path / "maps")
    key = cache_key(map_fingerprint(map_points, SETTINGS), registrator)
    assert cache.load(key) is None and "no entry" in cache.last_reason
    entry = cache.save(key, prepared)
    assert entry == tmp_path / "maps" / key.digest
    assert sorted(p.name for p in entry.iterdir()) == ["meta.json", "tensors.safetensors"]
    loaded = cache.load(key)
    assert loaded is not None and cache.last_reason == ""
    assert_same_map(prepared, loaded)
    # The loaded descriptors are usable as they are: the same registration result.
    query = prepared.map_points()[:, :3] - prepared.submaps[0].origin   # the map near submap 0, its frame
    query = query[np.linalg.norm(query[:, :2], axis=1) < 20.0]
    a = registrator.register(query, prepared.descriptors_of(prepared.submaps[0]))
    b = registrator.register(query, loaded.descriptors_of(loaded.submaps[0]))
    np.testing.assert_array_equal(a.transform, b.transform)
    if prepared.description is not None:  # no points in the entry: the description's rows
        assert "submap.0.points" not in safetensors_names(entry)
    # The metadata is plain JSON with the key parts in clear.
    meta = json.loads((entry / "meta.json").read_text())
    assert meta["key"]["map_fingerprint"] == map_fingerprint(map_points, SETTINGS)
    assert meta["key"]["recipe"]["matching.num_superpoints"] == 256
    assert meta["key"]["checkpoint"] is None


def safetensors_names(entry: Path) -> set[str]:
    from safetensors import safe_open

    with safe_open(str(entry / "tensors.safetensors"), "pt") as f:
        return set(f.keys())


def test_key_changes_with_points_settings_recipe_and_not_otherwise(map_points, registrator):
    fingerprint = map_fingerprint(map_points, SETTINGS)
    base = cache_key(fingerprint, registrator)
    assert cache_key(fingerprint, registrator).digest == base.digest            # deterministic
    moved = map_points.copy()
    moved[0, 0] += 0.01
    assert cache_key(map_fingerprint(moved, SETTINGS), registrator).digest != base.digest
    other_settings = MapSettings(0.3, 30.0, 12.0, 200)
    assert cache_key(map_fingerprint(map_points, other_settings), registrator).digest != base.digest
    for override in ({"fpfh.feature_radius": 2.0}, {"matching.num_superpoints": 300},
                     {"fpfh.implementation": "open3d"}, {"min_points": 50}):
        other = Registrator(**recipe(registrator.test_recipe, **override))
        assert cache_key(fingerprint, other).digest != base.digest, override
    # Stages after describe read the descriptors, they do not change them: the same entry.
    for override in ({"ransac.num_hypotheses": 1000}, {"fine.max_iterations": 5}, {"lgr.patch_size": 0},
                     {"matching.top_k": 64}, {"coarse.estimator": "consistency"}):
        other = Registrator(**recipe(registrator.test_recipe, **override))
        assert cache_key(fingerprint, other).digest == base.digest, override
        a, b = registrator.describe(map_points[:3000]), other.describe(map_points[:3000])
        assert torch.equal(a.features, b.features) and torch.equal(a.extras["dense_points"], b.extras["dense_points"])


def test_key_follows_checkpoint_contents_not_path(tmp_path, map_points, monkeypatch):
    a = tmp_path / "a" / "model.safetensors"
    b = tmp_path / "b" / "model.safetensors"
    for path in (a, b):
        path.parent.mkdir()
        path.write_bytes(b"weights-1")
        (path.parent / "config.json").write_text("{}")
    assert checkpoint_identity(a.parent) == checkpoint_identity(b.parent)
    before = checkpoint_identity(a.parent)
    b.write_bytes(b"weights-2")
    os.utime(b, ns=(1, 1))  # a new mtime as well: the memo is keyed by (path, size, mtime)
    assert checkpoint_identity(b.parent)["model.safetensors"] != before["model.safetensors"]
    with pytest.raises(FileNotFoundError):
        checkpoint_identity(tmp_path / "missing")

    # The key carries it for the cvsd backend (a registrator stand-in: building the real
    # backend needs a loadable network, which key_parts does not).
    class Config:
        backend = "cvsd"

        class cvsd:
            checkpoint = str(a.parent)

    class FakeRegistrator:
        config = Config()
        backend = object()
        diagnostics = {"precision": "float32"}

    monkeypatch.setattr(map_cache, "flatten", lambda config: {"backend": "cvsd", "cvsd.checkpoint": "x"})
    k1 = cache_key("f", FakeRegistrator())
    Config.cvsd.checkpoint = str(b.parent)
    k2 = cache_key("f", FakeRegistrator())
    assert k1.parts["checkpoint"]["model.safetensors"] != k2.parts["checkpoint"]["model.safetensors"]
    assert k1.digest != k2.digest
    FakeRegistrator.diagnostics = {"precision": "bfloat16"}
    assert cache_key("f", FakeRegistrator()).digest != k2.digest


def test_describe_modules_cover_what_describing_runs():
    from cvsd_model.descriptors.cvsd import CvsdBackend
    from cvsd_model.descriptors.fpfh import FpfhBackend

    package = Path(map_cache.__file__).resolve().parents[1]

    def names(backend):
        return {str(p.relative_to(package)) for p in map_cache.describe_modules(backend)}

    cvsd = names(CvsdBackend)
    # The files issue 20 names, found through the imports (not a hand-written list).
    for expected in ("cvsd_model/descriptors/cvsd.py", "cvsd_model/network.py", "cvsd_model/checkpoint.py",
                     "cvsd_model/descriptors/base.py", "cvsd_ros/prior_map.py"):
        assert expected in cvsd, expected
    backbone = {p for p in cvsd if p.startswith("cvsd_model/backbone/")}
    assert backbone == {str(p.relative_to(package)) for p in (package / "cvsd_model" / "backbone").glob("*.py")}
    fpfh = names(FpfhBackend)
    assert "cvsd_model/descriptors/fpfh.py" in fpfh and "cvsd_model/descriptors/cvsd.py" not in fpfh
    assert "cvsd_model/network.py" not in fpfh  # FPFH runs no network: its maps stay cached
    assert names(object()) == {"cvsd_ros/prior_map.py", "cvsd_ros/map_description.py"}


def test_an_edit_of_any_describe_file_or_function_changes_the_key(map_points, registrator, monkeypatch):
    fingerprint = map_fingerprint(map_points, SETTINGS)
    base = cache_key(fingerprint, registrator).digest
    files = map_cache.describe_modules(registrator.backend)
    assert len(files) >= 3
    for edited in files:
        monkeypatch.setattr(map_cache, "_read_source",
                            lambda path, edited=edited: path.read_bytes() + (b"\n# edit" if path == edited else b""))
        assert cache_key(fingerprint, registrator).digest != base, edited
    monkeypatch.setattr(map_cache, "_read_source", Path.read_bytes)
    assert cache_key(fingerprint, registrator).digest == base

    # A new Registrator.describe (its source differs) is a new key, although it computes the same.
    original = Registrator.describe

    def describe(self, points, role="map"):  # same behaviour, other code
        return original(self, points, role)

    monkeypatch.setattr(Registrator, "describe", describe)
    assert cache_key(fingerprint, registrator).digest != base


@pytest.mark.parametrize("damage", ["truncate_tensors", "flip_tensor_byte", "bad_json", "no_meta",
                                    "other_version", "other_key_parts", "shape_mismatch"])
def test_damaged_entry_is_ignored_with_a_reason_and_rewritten(tmp_path, map_points, prepared, registrator, damage):
    logged = []
    cache = MapCache(tmp_path, log=logged.append)
    key = cache_key(map_fingerprint(map_points, SETTINGS), registrator)
    entry = cache.save(key, prepared)
    tensors, meta_path = entry / "tensors.safetensors", entry / "meta.json"
    meta = json.loads(meta_path.read_text())
    if damage == "truncate_tensors":
        tensors.write_bytes(tensors.read_bytes()[: tensors.stat().st_size // 2])
    elif damage == "flip_tensor_byte":
        data = bytearray(tensors.read_bytes())
        data[-5] ^= 0xFF
        tensors.write_bytes(bytes(data))
    elif damage == "bad_json":
        meta_path.write_text("{not json")
    elif damage == "no_meta":
        meta_path.unlink()
    elif damage == "other_version":
        meta["format_version"] = 999
        meta_path.write_text(json.dumps(meta))
    elif damage == "other_key_parts":
        meta["key"]["recipe"]["fpfh.voxel_size"] = 0.25
        meta_path.write_text(json.dumps(meta))
    elif damage == "shape_mismatch":
        meta["submaps"][0]["num_rows" if "description" in meta else "num_points"] += 1
        meta_path.write_text(json.dumps(meta))
    assert cache.load(key) is None
    reason = cache.last_reason
    expected = {"truncate_tensors": "corrupt", "flip_tensor_byte": "does not match the hash",
                "bad_json": "not valid JSON", "no_meta": "no meta.json", "other_version": "format version",
                "other_key_parts": "key parts differ (recipe)",
                "shape_mismatch": "rows of the description" if prepared.description is not None else "points shape"}[damage]
    assert expected in reason, reason
    assert logged and expected in logged[-1]
    cache.save(key, prepared)                     # rewritten in place
    loaded = cache.load(key)
    assert loaded is not None, cache.last_reason
    assert_same_map(prepared, loaded)


def test_save_is_atomic_an_interrupted_save_keeps_the_old_entry(tmp_path, map_points, prepared, registrator,
                                                             monkeypatch):
    cache = MapCache(tmp_path)
    key = cache_key(map_fingerprint(map_points, SETTINGS), registrator)
    cache.save(key, prepared)
    # The same map described again (another describe time marks the newer entry).
    newer = dataclasses.replace(prepared, describe_seconds=prepared.describe_seconds + 100.0)

    import safetensors.torch

    def crash(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"half a file")
        raise KeyboardInterrupt("power cut")

    monkeypatch.setattr(safetensors.torch, "save_file", crash)
    with pytest.raises(KeyboardInterrupt):
        cache.save(key, newer)
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == [key.digest]   # no temporary left behind
    still = cache.load(key)
    assert still is not None and still.describe_seconds == pytest.approx(prepared.describe_seconds)
    cache.save(key, newer)                                        # a completed save replaces it
    assert cache.load(key).describe_seconds == pytest.approx(newer.describe_seconds)
    assert [p.name for p in tmp_path.iterdir()] == [key.digest]


def test_bad_key_and_undescribed_map_are_refused(tmp_path, prepared):
    cache = MapCache(tmp_path)
    with pytest.raises(ValueError, match="hex digest"):
        cache.path("../etc")
    bare = type(prepared)(prepared.fingerprint, 1, 1, [type(prepared.submaps[0])(
        0, np.zeros(3), (0.0, 0.0, 1.0, 1.0), np.zeros((5, 4), np.float32))])
    with pytest.raises(ValueError, match="no descriptors"):
        cache.save("ab12", bare)
    assert not any(tmp_path.iterdir())


def test_map_cache_does_not_import_the_relocalizer():
    """The relocalizer uses the cache; the cache needs only the map's layout (prior_map)."""
    import ast

    tree = ast.parse(Path(map_cache.__file__).read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)} | \
        {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert "cvsd_ros.prior_map" in imported and "cvsd_ros.relocalizer" not in imported


def test_a_start_from_the_cache_answers_with_the_same_fine_target(tmp_path, map_points, registrator):
    """A map described once holds no points per submap, and its fine-stage target is its
    description's dense points: a first start and a start from the entry (which holds no map
    points) align against the same target."""
    from cvsd_ros.relocalizer import Relocalizer

    registrator = Registrator(**recipe(registrator.test_recipe, **{"fine.enabled": True}))
    first = Relocalizer(registrator, SETTINGS, map_cache=MapCache(tmp_path))
    built = first.load_map(map_points)
    again = Relocalizer(registrator, SETTINGS, map_cache=MapCache(tmp_path))
    restored = again.load_map(map_points)
    assert again.last_map_from_cache, again.map_cache.last_reason
    if built.description is not None:
        assert all(s.points is None and s.num_points > 0 for s in built.submaps + restored.submaps)
        assert sorted(map(tuple, first._target.points)) == sorted(map(tuple, built.description.map_points()))
    np.testing.assert_array_equal(first._target.points, again._target.points)
    np.testing.assert_array_equal(first._target.normals, again._target.normals)
