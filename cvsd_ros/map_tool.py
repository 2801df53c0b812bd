"""cvsd-map: prepare a prior map offline and ship the result to the robot.

    cvsd-map prepare MAP --out DIR [--params register_node.yaml] [--workers N]
    cvsd-map inspect DIR

`prepare` describes MAP (a cloud file, or a directory of PCD tiles) the way register_node would
with that params file (recipe and map settings; default: the node's defaults) and writes the map
cache entry the node reads when started with `map_cache_dir: DIR` and `map_path: MAP` (same key
rules: cvsd_ros.map_cache). Tiles of the description are shared by N worker processes. The entry
is written whole or not at all: an interrupted prepare leaves nothing the node would read.
`inspect` says what the entries of DIR hold.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

__all__ = ["PrepareReport", "prepare", "inspect", "main"]


@dataclass
class PrepareReport:
    entry: Path
    key_digest: str
    map_points: int
    points_after_voxel: int
    submaps: int
    description_rows: int
    seconds: float
    entry_mb: float
    cached_before: bool


def prepare(map_path: str | Path, cache_dir: str | Path, params_file: str | Path | None = None, workers: int = 1,
            progress: Callable[[int, int], None] | None = None, force: bool = False) -> PrepareReport:
    """Describe the map at `map_path` as register_node with `params_file` would and store it in
    the map cache at `cache_dir`. An entry already there for the same key is kept (force: redo)."""
    from cvsd_model.config import load_config
    from cvsd_model.io import read_map
    from cvsd_model.registration import Registrator
    from cvsd_ros.map_cache import MapCache, cache_key
    from cvsd_ros.node_params import node_recipe_and_map_settings
    from cvsd_ros.prior_map import attach_fine_surface, build_map, fine_target, map_fingerprint

    start = time.perf_counter()
    recipe, settings = node_recipe_and_map_settings(Path(params_file) if params_file else None)
    registrator = Registrator(load_config(**recipe))
    points = read_map(Path(map_path).expanduser())
    fingerprint = map_fingerprint(points, settings)
    key = cache_key(fingerprint, registrator)
    cache = MapCache(cache_dir)
    prepared = None if force else cache.load(key)
    cached_before = prepared is not None
    if prepared is None:
        prepared = build_map(points, settings, registrator, fingerprint, workers=workers, progress=progress)
        config = registrator.config
        if config.fine.enabled and config.verify.enabled:
            # The node's fine-stage target of the whole map, for its surface variation (kept in
            # the entry: the node would otherwise spend a neighbour search over the map on it).
            import numpy as np

            finite = points[np.isfinite(points[:, :3]).all(axis=1)]
            attach_fine_surface(prepared, fine_target(prepared, registrator, finite), config.fine)
        cache.save(key, prepared)
    entry = cache.path(key)
    return PrepareReport(
        entry=entry, key_digest=key.digest, map_points=int(points.shape[0]), points_after_voxel=prepared.num_points,
        submaps=len(prepared.submaps),
        description_rows=len(prepared.description) if prepared.description is not None else 0,
        seconds=time.perf_counter() - start, entry_mb=_size_mb(entry), cached_before=cached_before)


def _size_mb(entry: Path) -> float:
    return sum(f.stat().st_size for f in entry.iterdir() if f.is_file()) / 1e6 if entry.is_dir() else 0.0


def inspect(directory: str | Path) -> list[dict]:
    """One summary per entry of a map cache directory (or of the entry directory itself):
    what map, recipe and code it was made from and what it holds. Unreadable entries say why."""
    from cvsd_ros.map_cache import FORMAT, META_FILE

    directory = Path(directory).expanduser()
    entries = [directory] if (directory / META_FILE).is_file() else sorted(
        p for p in directory.iterdir() if p.is_dir() and not p.name.startswith(".tmp-"))
    summaries = []
    for entry in entries:
        summary: dict = {"entry": str(entry), "size_mb": round(_size_mb(entry), 2)}
        try:
            meta = json.loads((entry / META_FILE).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            summary["error"] = f"no readable {META_FILE} ({exc})"
            summaries.append(summary)
            continue
        if meta.get("format") != FORMAT:
            summary["error"] = f"not a {FORMAT} entry"
            summaries.append(summary)
            continue
        key = meta.get("key", {})
        summary.update({
            "format_version": meta.get("format_version"),
            "written": meta.get("written"),
            "map_fingerprint": meta.get("map", {}).get("fingerprint"),
            "map_points": meta.get("map", {}).get("num_input_points"),
            "points_after_voxel": meta.get("map", {}).get("num_points"),
            "describe_seconds": meta.get("map", {}).get("describe_seconds"),
            "submaps": len(meta.get("submaps", [])),
            "backend": key.get("backend"),
            "described": "once (tiles)" if "description" in meta else "submap by submap",
            "settings": meta.get("layout", {}).get("settings"),
            "recipe": key.get("recipe"),
            "checkpoint": key.get("checkpoint"),
        })
        if "description" in meta:
            summary["description"] = meta["description"]
        summaries.append(summary)
    return summaries


def _progress_bar(description: str):
    from tqdm import tqdm

    bar = tqdm(total=0, desc=description, unit="tile")

    def update(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
            bar.refresh()
        bar.n = done
        bar.refresh()

    return bar, update


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cvsd-map", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    prep = sub.add_parser("prepare", help="describe a map and write the cache entry register_node reads")
    prep.add_argument("map", help="map file (.pcd/.ply/.bin/.npy) or a directory of PCD tiles")
    prep.add_argument("--out", required=True, help="map cache directory (register_node's map_cache_dir)")
    prep.add_argument("--params", default=None,
                      help="register_node parameters file (default: the node's config/register_node.yaml)")
    prep.add_argument("--workers", type=int, default=1, help="worker processes sharing the tiles (default 1)")
    prep.add_argument("--force", action="store_true", help="describe again even if the entry exists")
    ins = sub.add_parser("inspect", help="what the entries of a map cache directory hold")
    ins.add_argument("dir")
    ins.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args(argv)

    if args.command == "prepare":
        if args.workers < 1:
            parser.error("--workers must be >= 1")
        bar, update = _progress_bar("describing")
        try:
            report = prepare(args.map, args.out, args.params, workers=args.workers, progress=update, force=args.force)
        except (ValueError, OSError) as exc:
            bar.close()
            print(f"cvsd-map prepare: {exc}", file=sys.stderr)
            return 2
        bar.close()
        how = "already there (same key)" if report.cached_before else f"written in {report.seconds:.1f} s"
        print(f"{report.entry}: {how}; {report.map_points} points -> {report.points_after_voxel} after voxels, "
              f"{report.submaps} submaps, {report.description_rows} described points, {report.entry_mb:.1f} MB")
        return 0
    try:
        summaries = inspect(args.dir)
    except OSError as exc:
        print(f"cvsd-map inspect: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summaries, indent=1))
        return 0
    if not summaries:
        print(f"{args.dir}: no entries")
    for s in summaries:
        if "error" in s:
            print(f"{s['entry']}: {s['error']}")
            continue
        print(f"{s['entry']} ({s['size_mb']} MB, written {s['written']}, format {s['format_version']})\n"
              f"  map {s['map_fingerprint']}: {s['map_points']} points, {s['points_after_voxel']} after voxels,"
              f" {s['submaps']} submaps {s['settings'] or ''}\n"
              f"  backend {s['backend']}, described {s['described']} in {s['describe_seconds']:.1f} s"
              + (f" ({s['description']['num_points']} described points)" if s.get("description") else "")
              + (f"; checkpoint {s['checkpoint']}" if s.get("checkpoint") else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
