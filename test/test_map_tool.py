"""cvsd-map prepare / inspect, and maps written as PCD tiles: the entry prepare writes is the one
the node's relocalizer reads, an interrupted prepare leaves nothing to read, a tile directory
(with or without Autoware's metadata) is the same map as the merged file."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from cvsd_model.config import load_config
from cvsd_model.io import CloudReadError, read_map, write_points
from cvsd_model.registration import Registrator
from cvsd_model.sim import SpinningLidar, make_map, make_urban_scene
from cvsd_ros import map_tool
from cvsd_ros.map_cache import MapCache, cache_key
from cvsd_ros.node_params import node_recipe_and_map_settings
from cvsd_ros.prior_map import build_map, map_fingerprint
from cvsd_ros.relocalizer import Relocalizer

FAST = {"matching": {"num_superpoints": 256, "top_k": 128}, "fpfh": {"voxel_size": 0.5}}


@pytest.fixture(scope="module")
def map_points() -> np.ndarray:
    scene = make_urban_scene(seed=5, size_m=80.0)
    lidar = SpinningLidar(beams=16, horizontal_resolution_deg=1.0, max_range=50.0)
    return make_map(scene, scene.random_sensor_poses(4, seed=2), lidar, voxel_size=0.2)


@pytest.fixture()
def params_file(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({"register_node": {"ros__parameters": {
        "recipe": FAST, "submap_size": 40.0, "submap_overlap": 20.0, "map_voxel_size": 0.3}}}))
    return path


def write_tiles(points: np.ndarray, directory, size: float = 30.0, metadata: bool = False):
    directory.mkdir()
    cells = np.floor(points[:, :2] / size).astype(int)
    listed = {}
    for cell in np.unique(cells, axis=0):
        name = f"tile_{cell[0]}_{cell[1]}.pcd"
        write_points(directory / name, points[(cells == cell).all(axis=1)])
        listed[name] = [float(cell[0] * size), float(cell[1] * size)]
    if metadata:
        (directory / "pointcloud_map_metadata.yaml").write_text(
            yaml.safe_dump({"x_resolution": size, "y_resolution": size, **listed}))
    return directory


def test_params_file_settings_are_the_nodes(params_file):
    recipe, settings = node_recipe_and_map_settings(params_file)
    assert (settings.voxel_size, settings.submap_size, settings.submap_overlap) == (0.3, 40.0, 20.0)
    assert recipe["matching.num_superpoints"] == 256 and recipe["fpfh.voxel_size"] == 0.5
    # The rest is the node's default recipe (config/register_node.yaml: the product recipe).
    assert recipe["coarse.estimator"] == "consistency" and recipe["backend"] == "fpfh"


def test_prepare_writes_the_entry_the_relocalizer_reads(tmp_path, map_points, params_file, monkeypatch):
    map_file = write_points(tmp_path / "map.pcd", map_points)
    seen = []
    report = map_tool.prepare(map_file, tmp_path / "cache", params_file, progress=lambda d, t: seen.append((d, t)))
    assert not report.cached_before and report.entry.is_dir() and report.submaps >= 4
    assert seen and seen[-1][0] == seen[-1][1]               # the progress reached its total
    recipe, settings = node_recipe_and_map_settings(params_file)
    registrator = Registrator(load_config(**recipe))
    relocalizer = Relocalizer(registrator, settings, map_cache=MapCache(tmp_path / "cache"))
    # The entry carries the fine target's surface variation: the node does not compute it again.
    from cvsd_model.fine import FineTarget

    def not_again(self):
        raise AssertionError("surface variation computed again")

    monkeypatch.setattr(FineTarget, "surface_variation", property(not_again))
    prepared = relocalizer.load_map(read_map(map_file))
    monkeypatch.undo()
    assert relocalizer.last_map_from_cache, relocalizer.map_cache.last_reason
    # ... and it is the one of the target built afresh: the map's dense points.
    fresh = FineTarget(prepared.description.map_points(), registrator.config.fine).surface_variation
    assert relocalizer._target.size == fresh.size
    np.testing.assert_allclose(relocalizer._target._surface_variation, fresh, rtol=1e-6, atol=1e-7)
    assert len(prepared.submaps) == report.submaps and len(prepared.description) == report.description_rows
    again = map_tool.prepare(map_file, tmp_path / "cache", params_file)
    assert again.cached_before and again.entry == report.entry
    summary, = map_tool.inspect(tmp_path / "cache")
    assert summary["described"] == "once (tiles)" and summary["submaps"] == report.submaps
    assert summary["description"]["num_points"] == report.description_rows
    assert summary["settings"]["submap_size"] == 40.0 and summary["backend"] == "fpfh"


def test_workers_share_the_tiles_and_write_the_same_entry(tmp_path, map_points, params_file):
    map_file = write_points(tmp_path / "map.pcd", map_points)
    one = map_tool.prepare(map_file, tmp_path / "one", params_file, workers=1)
    two = map_tool.prepare(map_file, tmp_path / "two", params_file, workers=2)
    assert one.key_digest == two.key_digest
    from safetensors.torch import load_file

    a, b = load_file(str(one.entry / "tensors.safetensors")), load_file(str(two.entry / "tensors.safetensors"))
    assert sorted(a) == sorted(b) and all(a[name].equal(b[name]) for name in a)


def test_an_interrupted_prepare_leaves_no_entry(tmp_path, map_points, params_file):
    map_file = write_points(tmp_path / "map.pcd", map_points)

    def interrupt(done, total):
        raise KeyboardInterrupt("Ctrl-C during the describe")

    with pytest.raises(KeyboardInterrupt):
        map_tool.prepare(map_file, tmp_path / "cache", params_file, progress=interrupt)
    recipe, settings = node_recipe_and_map_settings(params_file)
    key = cache_key(map_fingerprint(read_map(map_file), settings), Registrator(load_config(**recipe)))
    cache = MapCache(tmp_path / "cache")
    assert cache.load(key) is None and "no entry" in cache.last_reason
    assert map_tool.main(["inspect", str(tmp_path / "cache")]) in (0, 2)
    # Nothing under the cache directory that looks like an entry (only a save's .tmp-* may be left).
    left = list((tmp_path / "cache").iterdir()) if (tmp_path / "cache").is_dir() else []
    assert all(p.name.startswith(".tmp-") for p in left), left
    if (tmp_path / "cache").is_dir():
        assert map_tool.inspect(tmp_path / "cache") == []


@pytest.mark.parametrize("metadata", [False, True])
def test_a_tile_directory_is_the_same_map_as_the_merged_file(tmp_path, map_points, metadata):
    tiles = write_tiles(map_points, tmp_path / "tiles", metadata=metadata)
    loaded = read_map(tiles)
    assert loaded.shape == map_points.shape
    # The same points (tile order, not the merged file's order).
    np.testing.assert_array_equal(np.unique(loaded, axis=0), np.unique(map_points, axis=0))
    recipe, settings = node_recipe_and_map_settings(None)
    registrator = Registrator(load_config(**{**recipe, "matching.num_superpoints": 256}))
    from_tiles, merged = build_map(loaded, settings, registrator), build_map(map_points, settings, registrator)
    assert from_tiles.num_points == merged.num_points and len(from_tiles.submaps) == len(merged.submaps)
    assert [s.num_points for s in from_tiles.submaps] == [s.num_points for s in merged.submaps]
    np.testing.assert_allclose(np.sort(from_tiles.map_points(), axis=0), np.sort(merged.map_points(), axis=0),
                               atol=1e-4)


def test_tile_metadata_naming_a_missing_tile_is_a_clear_error(tmp_path, map_points):
    tiles = write_tiles(map_points, tmp_path / "tiles", metadata=True)
    first = sorted(tiles.glob("*.pcd"))[0]
    first.unlink()
    with pytest.raises(CloudReadError, match="not there: " + first.name):
        read_map(tiles)
    with pytest.raises(CloudReadError, match="needs .pcd tiles"):
        read_map((tmp_path / "empty").mkdir() or tmp_path / "empty")
