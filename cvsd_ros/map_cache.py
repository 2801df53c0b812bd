"""On-disk cache of prepared maps, so that a restart does not describe the same map again.

A prepared map (`prior_map.SubmapMap`: its submaps with their local points and cvsd_model
`Descriptors`) is stored under a key built from everything that decides its contents:

- the map fingerprint (`prior_map.map_fingerprint`: the input points' bytes and MapSettings);
- the recipe keys the backend's describe reads (`DescriptorBackend.describe_keys`: fpfh's
  section, the superpoint count; a backend that declares none: every flattened key). Tuning
  matching, RANSAC, LGR or the fine stage does not describe a 1 km map again (30 min here);
  a change of describe code changes the code hash below, and whoever makes describe read a new
  key declares it next to that code;
- what computed the descriptors: the backend's name and the SHA-256 of every source file
  describing runs (`describe_modules`: the backend's module and the cvsd_model modules it
  imports, transitively, e.g. network.py, backbone/, checkpoint.py for cvsd; and
  cvsd_ros/prior_map.py, the map's layout) and of the functions of `DESCRIBE_FUNCTIONS`
  (`Registrator.describe`), the Open3D and torch versions, and the cvsd backend's precision
  decision (bfloat16 and float32 features differ);
- the checkpoint's identity for the cvsd backend: SHA-256 of its files' contents
  (`model.safetensors` and `config.json`), not its path or mtime; fpfh: none.

An entry is one directory ``<key>/`` holding ``tensors.safetensors`` and ``meta.json`` (format
version, the key parts in clear, per-submap index / origin / bounds / sizes, the map's counts).
A map described once (cvsd_ros.map_description: fpfh) stores its description once (dense
points and features), each submap's footprint, point count and superpoints (rows into its
footprint), but no points: `load` needs nothing but the entry (the key's fingerprint names the
map's points), finds each footprint's rows of the description again and checks their count
against the stored one. A map described submap by submap (cvsd) stores every submap's points
and descriptors. Nothing is pickled. An entry is written into a temporary directory beside it and renamed into place, so
a reader sees a whole entry or none; a crash leaves at most a ``.tmp-*`` directory, removed by
the next save of that key.

`load` never raises for a bad entry: a missing, truncated, corrupt or mismatching entry (other
format version, other key parts, shapes that disagree with the metadata) returns None, and the
reason is kept in `MapCache.last_reason` (and logged through `log` if given), so the caller
describes the map again and `save` replaces the entry.

    cache = MapCache("~/.cache/cvsd_ros/maps")
    key = cache_key(map_fingerprint(points, settings), registrator)
    prepared = cache.load(key)
    if prepared is None:
        prepared = build_map(points, settings, registrator)
        cache.save(key, prepared)
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
import time
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from cvsd_model.config import flatten
from cvsd_model.descriptors.base import Descriptors

from cvsd_ros.prior_map import Submap, SubmapMap

__all__ = ["FORMAT", "FORMAT_VERSION", "MapCache", "CacheKey", "cache_key", "key_parts",
           "checkpoint_identity", "default_cache_dir"]

FORMAT = "cvsd_ros.map_cache"
FORMAT_VERSION = 3
TENSORS_FILE = "tensors.safetensors"
META_FILE = "meta.json"
_HASH_CHUNK = 1 << 20


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/cvsd_ros/maps, else ~/.cache/cvsd_ros/maps (the suggested node default)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cvsd_ros" / "maps"


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


# Content hashes of checkpoint files, by (path, size, mtime_ns): a node restart hashes a large
# checkpoint once per process, not once per map.
_CHECKPOINT_HASHES: dict[tuple[str, int, int], str] = {}


def checkpoint_identity(path: str | os.PathLike) -> dict[str, str]:
    """{file name: SHA-256 of its contents} for a checkpoint directory (model.safetensors and
    config.json) or a single .safetensors file. Raises FileNotFoundError when there is none."""
    from cvsd_model.checkpoint import CONFIG_FILE, weights_path

    weights = weights_path(path)
    files = [weights]
    config = weights.parent / CONFIG_FILE
    if Path(path).expanduser().is_dir() and config.is_file():
        files.append(config)
    out = {}
    for file in files:
        stat = file.stat()  # FileNotFoundError for a missing checkpoint
        memo = (str(file.resolve()), stat.st_size, stat.st_mtime_ns)
        if memo not in _CHECKPOINT_HASHES:
            _CHECKPOINT_HASHES[memo] = _sha256_file(file)
        out[file.name] = _CHECKPOINT_HASHES[memo]
    return out


#: Functions outside the backend's modules that describing a map runs (their source enters the key).
DESCRIBE_FUNCTIONS = ("cvsd_model.registration:Registrator.describe", "cvsd_model.registration:Registrator._role_needs",
                      "cvsd_model.registration:prepare_points")


def describe_modules(backend: Any) -> list[Path]:
    """The source files describing a map runs with `backend` (an instance or its class), whole:
    the backend's module and every cvsd_model
    module it imports, transitively (cvsd: network, backbone/*, heads, checkpoint, precision...;
    fpfh: base, sampling), plus cvsd_ros/prior_map.py (the map's layout: what each submap holds)
    and cvsd_ros/map_description.py (describing a map once, tile by tile).
    Derived from the imports, so a new helper of describing joins the key by itself."""
    import ast
    import importlib.util
    import inspect

    try:
        root: Path | None = Path(inspect.getsourcefile(backend if isinstance(backend, type) else type(backend)))
    except TypeError:  # a built-in or C-extension backend: no Python source of its own to hash
        root = None
    package = Path(importlib.util.find_spec("cvsd_model").origin).parent
    descriptors = package / "descriptors"
    # The other backends (base.make_backend's registry imports them all) describe nothing here.
    others = {p for p in descriptors.glob("*.py") if p.name not in ("base.py", root.name if root else "")}
    seen: list[Path] = []
    todo = [root] if root is not None else []
    while todo:
        path = todo.pop()
        if path in seen or path in others or not path.is_file():
            continue
        seen.append(path)
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            for name in names:
                if not name.startswith("cvsd_model."):
                    continue
                parts = name.split(".")[1:]
                # Importing a.b.c runs the __init__.py of every package on the way as well.
                inits = [package.joinpath(*parts[:i], "__init__.py") for i in range(len(parts) + 1)]
                for candidate in (package.joinpath(*parts).with_suffix(".py"), *inits):
                    if candidate.is_file():
                        todo.append(candidate)
    here = Path(__file__).resolve().parent
    seen += [here / "prior_map.py", here / "map_description.py"]
    return sorted(set(seen))


def _function_source(qualified: str) -> str:
    import importlib
    import inspect

    module, attribute = qualified.split(":")
    target: Any = importlib.import_module(module)
    for part in attribute.split("."):
        target = getattr(target, part)
    return inspect.getsource(target)


# How a source file is read for the key (tests swap it to see an edit of any file reach the key).
_read_source: Callable[[Path], bytes] = Path.read_bytes


def _code_identity(backend: Any) -> dict[str, str]:
    """SHA-256 of the code that computes a prepared map: every file of `describe_modules` and the
    source of DESCRIBE_FUNCTIONS (new describe code never reads old descriptors)."""
    package = Path(__file__).resolve().parents[1]
    out = {}
    for path in describe_modules(backend):
        try:
            name = str(path.relative_to(package))
        except ValueError:
            name = path.name
        out[name] = hashlib.sha256(_read_source(path)).hexdigest()
    for qualified in DESCRIBE_FUNCTIONS:
        out[qualified] = hashlib.sha256(_function_source(qualified).encode()).hexdigest()
    return out


def _versions() -> dict[str, str]:
    import open3d

    return {"torch": torch.__version__, "open3d": open3d.__version__}


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def key_parts(fingerprint: str, registrator: Any) -> dict[str, Any]:
    """Everything the cache key is a hash of, in clear (stored in meta.json and compared on load)."""
    config = registrator.config
    keys = getattr(registrator.backend, "describe_keys", None)
    recipe = {k: _jsonable(v) for k, v in sorted(flatten(config).items())
              if keys is None or any(k == key or (key.endswith(".") and k.startswith(key)) for key in keys)}
    checkpoint = None
    if config.backend == "cvsd":
        checkpoint = checkpoint_identity(config.cvsd.checkpoint)
    return {
        "format_version": FORMAT_VERSION,
        "map_fingerprint": str(fingerprint),
        "recipe": recipe,
        "backend": str(config.backend),
        "describe_code": _code_identity(registrator.backend),
        "versions": _versions(),
        "precision": dict(getattr(registrator, "diagnostics", {}) or {}).get("precision", ""),
        "checkpoint": checkpoint,
    }


@dataclass(frozen=True)
class CacheKey:
    """A cache key: `digest` names the entry, `parts` are what it hashes (checked on load)."""

    digest: str
    parts: dict[str, Any]

    def __str__(self) -> str:
        return self.digest


def cache_key(fingerprint: str, registrator: Any) -> CacheKey:
    """The key of a map prepared by `registrator` (see the module docstring for its parts)."""
    parts = key_parts(fingerprint, registrator)
    text = json.dumps(parts, sort_keys=True, separators=(",", ":"))
    return CacheKey(hashlib.sha256(text.encode()).hexdigest()[:32], parts)


def _digest(key: CacheKey | str) -> str:
    digest = key.digest if isinstance(key, CacheKey) else str(key)
    if not digest or not all(c in "0123456789abcdef" for c in digest):
        raise ValueError(f"a cache key is a lowercase hex digest, got {digest!r}")
    return digest


class MapCache:
    """A directory of prepared maps, one sub-directory per key (see the module docstring).

    log: called with one line per notable event (a miss with its reason, a rewrite); the node
    passes its logger. `last_reason` holds why the latest `load` returned None ("" on a hit).
    """

    def __init__(self, directory: str | os.PathLike, log: Callable[[str], None] | None = None):
        self.directory = Path(directory).expanduser()
        self.log = log or (lambda message: None)
        self.last_reason = ""

    def path(self, key: CacheKey | str) -> Path:
        return self.directory / _digest(key)

    # -- reading ----------------------------------------------------------------------------

    def load(self, key: CacheKey | str) -> SubmapMap | None:
        """The prepared map stored under `key`, or None (reason in `last_reason`). A CacheKey
        is also checked part by part against the entry's metadata."""
        try:
            prepared = self._load(key)
        except _Miss as miss:
            self.last_reason = str(miss)
            self.log(f"map cache: {self.last_reason}")
            return None
        except Exception as exc:  # a damaged entry must never take the caller down
            self.last_reason = f"entry {_digest(key)} unreadable ({type(exc).__name__}: {exc})"
            self.log(f"map cache: {self.last_reason}")
            return None
        self.last_reason = ""
        return prepared

    def describe_reason(self) -> str:
        """Why the latest load missed, as a sentence for a log line ("" after a hit)."""
        return self.last_reason

    def _load(self, key: CacheKey | str) -> SubmapMap:
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        entry = self.path(key)
        meta_path, tensor_path = entry / META_FILE, entry / TENSORS_FILE
        if not entry.is_dir():
            raise _Miss(f"no entry {entry.name} (first use of this map, recipe and checkpoint)")
        try:
            meta = json.loads(meta_path.read_text())
        except FileNotFoundError:
            raise _Miss(f"entry {entry.name} has no {META_FILE}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise _Miss(f"entry {entry.name}: {META_FILE} is not valid JSON ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise _Miss(f"entry {entry.name}: {META_FILE} is not a {FORMAT} file")
        if meta.get("format_version") != FORMAT_VERSION:
            raise _Miss(f"entry {entry.name}: format version {meta.get('format_version')!r}, "
                        f"this code reads {FORMAT_VERSION}")
        if isinstance(key, CacheKey):
            stored = meta.get("key", {})
            differing = sorted(k for k in set(stored) | set(key.parts) if stored.get(k) != key.parts.get(k))
            if differing:
                raise _Miss(f"entry {entry.name}: key parts differ ({', '.join(differing)})")
        try:
            tensors = load_file(str(tensor_path))
        except FileNotFoundError:
            raise _Miss(f"entry {entry.name} has no {TENSORS_FILE}") from None
        except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
            raise _Miss(f"entry {entry.name}: {TENSORS_FILE} is corrupt ({exc})") from None
        if meta.get("tensors_sha256") != _tensors_digest(tensor_path):
            raise _Miss(f"entry {entry.name}: {TENSORS_FILE} does not match the hash in {META_FILE}")
        if "description" in meta:
            return _with_fine_surface(_restore_described_once(entry.name, meta, tensors), meta, tensors)
        submaps = []
        for k, info in enumerate(meta["submaps"]):
            prefix = f"submap.{k}."
            extras_names = list(info["extras"])
            needed = [prefix + "points", prefix + "desc.points", prefix + "desc.features"] + \
                [prefix + "extra." + name for name in extras_names]
            missing = [name for name in needed if name not in tensors]
            if missing:
                raise _Miss(f"entry {entry.name}: tensors missing ({', '.join(missing[:3])})")
            points = tensors[prefix + "points"].numpy()
            desc_points = tensors[prefix + "desc.points"]
            features = tensors[prefix + "desc.features"]
            if points.ndim != 2 or points.shape != (info["num_points"], 4):
                raise _Miss(f"entry {entry.name}: submap {k} points shape {tuple(points.shape)}")
            if desc_points.shape != (info["num_superpoints"], 3) or features.shape[0] != desc_points.shape[0]:
                raise _Miss(f"entry {entry.name}: submap {k} descriptor shapes disagree with {META_FILE}")
            descriptors = Descriptors(
                points=desc_points, features=features, num_input_points=int(info["desc_num_input_points"]),
                extras={name: tensors[prefix + "extra." + name] for name in extras_names},
            )
            submaps.append(Submap(
                index=int(info["index"]), origin=np.asarray(info["origin"], dtype=np.float64),
                bounds=tuple(float(b) for b in info["bounds"]), points=points, descriptors=descriptors,
            ))
        return _with_fine_surface(SubmapMap(
            fingerprint=str(meta["map"]["fingerprint"]), num_input_points=int(meta["map"]["num_input_points"]),
            num_points=int(meta["map"]["num_points"]), submaps=submaps,
            describe_seconds=float(meta["map"]["describe_seconds"]),
        ), meta, tensors)

    # -- writing ----------------------------------------------------------------------------

    def save(self, key: CacheKey | str, prepared: SubmapMap) -> Path:
        """Store `prepared` under `key`, replacing any entry there; returns the entry directory.

        Written to a temporary directory beside the entry, fsynced and renamed into place: a
        concurrent reader sees the old entry, the new one, or none, never half of one."""
        from safetensors.torch import save_file

        digest = _digest(key)
        parts = key.parts if isinstance(key, CacheKey) else {}
        self.directory.mkdir(parents=True, exist_ok=True)
        for stale in self.directory.glob(f".tmp-{digest}-*"):  # left by an interrupted save
            shutil.rmtree(stale, ignore_errors=True)
        tensors: dict[str, torch.Tensor] = {}
        submaps = []
        extra_meta: dict[str, Any] = {}
        if prepared.description is not None:
            tensors, submaps, extra_meta = _described_once_tensors(prepared)
        for k, submap in enumerate([] if prepared.description is not None else prepared.submaps):
            desc = submap.descriptors
            if desc is None:
                raise ValueError(f"submap {submap.index} has no descriptors; describe the map before caching it")
            prefix = f"submap.{k}."
            tensors[prefix + "points"] = torch.from_numpy(np.ascontiguousarray(submap.points, dtype=np.float32))
            tensors[prefix + "desc.points"] = desc.points.detach().cpu().contiguous()
            tensors[prefix + "desc.features"] = desc.features.detach().cpu().contiguous()
            for name, value in desc.extras.items():
                tensors[prefix + "extra." + name] = value.detach().cpu().contiguous()
            submaps.append({
                "index": int(submap.index), "origin": [float(v) for v in submap.origin],
                "bounds": [float(b) for b in submap.bounds], "num_points": int(submap.points.shape[0]),
                "num_superpoints": len(desc), "desc_num_input_points": int(desc.num_input_points),
                "extras": sorted(desc.extras),
            })
        if prepared.fine_surface is not None:
            tensors["fine.surface_variation"] = torch.from_numpy(
                np.ascontiguousarray(prepared.fine_surface[1], np.float32))
            extra_meta["fine_surface"] = prepared.fine_surface[0]
        temporary = Path(tempfile.mkdtemp(prefix=f".tmp-{digest}-", dir=self.directory))
        try:
            tensor_path = temporary / TENSORS_FILE
            save_file(tensors, str(tensor_path), metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION)})
            meta = {
                "format": FORMAT, "format_version": FORMAT_VERSION, "key_digest": digest, "key": parts,
                "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "tensors_sha256": _tensors_digest(tensor_path),
                "map": {"fingerprint": prepared.fingerprint, "num_input_points": int(prepared.num_input_points),
                        "num_points": int(prepared.num_points), "describe_seconds": float(prepared.describe_seconds)},
                "submaps": submaps,
                **extra_meta,
            }
            (temporary / META_FILE).write_text(json.dumps(meta, indent=1) + "\n")
            for name in (TENSORS_FILE, META_FILE):
                _fsync(temporary / name)
            entry = self.path(digest)
            if entry.exists():  # replace: move the old entry aside first, so the rename is atomic
                old = Path(tempfile.mkdtemp(prefix=f".tmp-{digest}-old-", dir=self.directory))
                os.replace(entry, old / "entry")
                os.replace(temporary, entry)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(temporary, entry)
            _fsync_dir(self.directory)
        except BaseException:
            shutil.rmtree(temporary, ignore_errors=True)
            raise
        return entry


def _described_once_tensors(prepared: SubmapMap) -> tuple[dict, list, dict]:
    """A map described once: its description once, each submap's superpoints (rows into its
    footprint) and layout; no points and no per-submap copies."""
    description = prepared.description
    tensors = {"description.points": description.points.contiguous(),
               "description.codes": description.codes.contiguous()}
    submaps = []
    for k, submap in enumerate(prepared.submaps):
        tensors[f"submap.{k}.superpoints"] = torch.from_numpy(np.ascontiguousarray(submap.superpoints, np.int32))
        submaps.append({"index": int(submap.index), "origin": [float(v) for v in submap.origin],
                        "bounds": [float(b) for b in submap.bounds], "num_points": int(submap.num_points),
                        "num_rows": int(submap.rows.size), "num_superpoints": int(submap.superpoints.size)})
    extra = {"description": {"centre": [float(v) for v in description.centre], "num_points": len(description),
                             "feature_dim": int(description.codes.shape[1]),
                             "num_input_points": int(description.num_input_points),
                             "tile_size": float(description.tile_size), "margin": float(description.margin),
                             "seconds": float(description.seconds)},
             "layout": {"settings": dataclasses.asdict(prepared.settings) if prepared.settings else None,
                        "min_points": int(prepared.min_points),
                        "far": [float(v) for v in prepared.far_edge]}}
    return tensors, submaps, extra


def _restore_described_once(name: str, meta: dict, tensors: dict) -> SubmapMap:
    from cvsd_ros.map_description import MapDescription
    from cvsd_ros.prior_map import MapSettings, restore_described_once

    layout = meta.get("layout", {})
    if not layout.get("settings") or "far" not in layout:
        raise _Miss(f"entry {name}: no map layout in {META_FILE}")
    info = meta["description"]
    for needed in ("description.points", "description.codes"):
        if needed not in tensors:
            raise _Miss(f"entry {name}: tensors missing ({needed})")
    description = MapDescription(
        centre=np.asarray(info["centre"], dtype=np.float64), points=tensors["description.points"],
        codes=tensors["description.codes"], num_input_points=int(info["num_input_points"]),
        tile_size=float(info["tile_size"]), margin=float(info["margin"]), seconds=float(info["seconds"]))
    if description.points.ndim != 2 or description.points.shape[1] != 3 \
            or description.codes.shape[0] != description.points.shape[0] \
            or description.codes.dtype not in (torch.uint8, torch.int8):
        raise _Miss(f"entry {name}: description shapes disagree")
    superpoints = []
    for k in range(len(meta["submaps"])):
        value = tensors.get(f"submap.{k}.superpoints")
        if value is None:
            raise _Miss(f"entry {name}: tensors missing (submap.{k}.superpoints)")
        superpoints.append(value.numpy().astype(np.int64))
    try:
        return restore_described_once(
            str(meta["map"]["fingerprint"]), int(meta["map"]["num_input_points"]), int(meta["map"]["num_points"]),
            MapSettings(**layout["settings"]), description, meta["submaps"], np.asarray(layout["far"], np.float64),
            superpoints, int(layout["min_points"]), float(meta["map"]["describe_seconds"]))
    except (ValueError, KeyError, TypeError) as exc:
        raise _Miss(f"entry {name}: the stored layout does not fit its description ({exc})") from None


def _with_fine_surface(prepared: SubmapMap, meta: dict, tensors: dict) -> SubmapMap:
    """The fine target's surface variation, where the entry has it (checked against the recipe
    and the target when the relocalizer attaches it: prior_map.attach_fine_surface)."""
    if meta.get("fine_surface") and "fine.surface_variation" in tensors:
        prepared.fine_surface = (meta["fine_surface"], tensors["fine.surface_variation"].numpy())
    return prepared


class _Miss(Exception):
    """Why a cache entry cannot be used (becomes MapCache.last_reason)."""


def _tensors_digest(path: Path) -> str:
    # Whole-file hash: safetensors checks its header, not the bytes of the tensors.
    return _sha256_file(path)


def _fsync(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
