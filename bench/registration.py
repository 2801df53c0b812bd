#!/usr/bin/env python3
"""Global registration benchmark on the real pairs of ../shared/data (issue 2, item 6).

Every pair of ``reference_pairs.json`` is registered from seeded random offsets (up to 180 deg
of yaw and 10 m of horizontal translation applied to the source) in three variants:

* ``full``    the clouds as recorded;
* ``sparse``  every 4th beam kept on both clouds (beam ids recovered from the elevation angle,
              ``cvsd_model.data.augment.keep_every_nth_beam``; a 64-beam scan becomes 16-beam);
              skipped for the Livox MID-100 (non-repetitive pattern, no beams);
* ``dropout`` 25 % of the points of each cloud dropped at random;
* ``q_beam4`` / ``q_beam8`` / ``q_rand25`` / ``q_rand10`` (issue 13, cross-density): only the
  query (source) is thinned, to 1 beam in 4 / 8 or a random 25 % / 10 % of its points; the
  target keeps its full density. Precise and self groups only (trustworthy references);
  ``q_beam8`` only where >= 8 beams remain. ``--self-pairs`` adds each scan of SELF_SCANS
  against itself (exact reference: the offset).

Methods, run one after another on the same clouds of each case (the order rotates per case, so
that all see the same machine load):

* ``ours``    the library's ``fpfh`` method: FPFH descriptors through this project's pose
              pipeline (Registrator, default config = the paper's inference recipe); NOT
              CVSD-Reg, which needs the learned student (``--set backend=cvsd --set
              cvsd.checkpoint=DIR`` runs the library's ``cvsd`` method instead);
* ``open3d``  the library's ``open3d`` method: Open3D's own pipeline, voxel downsampling +
              normals + FPFH + ``registration_ransac_based_on_feature_matching`` (mutual
              filter, edge-length 0.9 and distance checkers, RANSACConvergenceCriteria(100000,
              0.999)), timed end to end;
* ``kiss``    the library's ``kiss-matcher`` method: KISS-Matcher (``kiss-matcher==1.0.2``)
              with its default config at the same voxel;
* ``kiss_fine`` the library's ``kiss-matcher-fine`` method: the same KISS-Matcher, then the fine
              stage of ``config/relocalization.yaml`` (``--fine-config``), the fair peer of a
              recipe with a fine stage.

``--config FILE`` runs ``ours`` with a partial recipe (e.g. ``config/fpfh_recipe.yaml``), and
``--alt-config`` a second one as ``ours_alt``; a run with cross-density variants also reports
issue 13's families and targets.

All methods are cvsd_model.eval.methods classes (the harness of ``cvsd-eval``); this bench
only builds its cases (offsets, variants) and its report around them.

Held out: every run of this bench uses the same 16 scan pairs, including the ones that chose
``config/fpfh_recipe.yaml``; ``--first-offset`` gives fresh offsets of those pairs, not a
held-out set.

References: KITTI pairs use the ICP-refined relative poses of
``kitti_odometry_00/pairs_velodyne_frame.txt`` (the official poses disagree with the scans by
15-20 %). The Hesai QT->P64 and Livox MID-100 references are approximate and are reported as a
separate "loose-reference" group. A few negative cases (unrelated scans from different
datasets) give the confidence AUROC failures to separate.

    .venv/bin/python bench/registration.py                      # full run, writes docs/benchmarks.md
    .venv/bin/python bench/registration.py --quick              # a small subset, writes bench/results/*_quick*
    .venv/bin/python bench/registration.py --from-csv bench/results/registration.csv   # re-report
    .venv/bin/python bench/registration.py --profile --config config/fpfh_recipe.yaml --alt-config config/relocalization.yaml
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import platform
import re
import sys
import time
import traceback
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from cvsd_model.data.augment import keep_every_nth_beam, random_point_dropout, random_yaw_offset  # noqa: E402
from cvsd_model.eval.metrics import auroc, finite_median, registration_errors, success_flags, success_rates  # noqa: E402
from cvsd_model.geometry import SUCCESS_THRESHOLDS, invert_transform, transform_points  # noqa: E402
from cvsd_model.io import load_kitti_pairs, load_reference_pairs, read_points  # noqa: E402
from cvsd_model.eval.report import CPU_FLAGS_CHECKED, cpu_flags, run_record, write_markdown_section  # noqa: E402

METHODS = ("ours", "ours_alt", "open3d", "kiss", "kiss_fine")   # every key a report knows; a run picks some
METHOD_LABELS = {
    # FPFH descriptors through this project's pose pipeline are not CVSD-Reg (no learned
    # descriptor); "ours" is relabelled CVSD-Reg only when --set backend=cvsd runs the student.
    "ours": "FPFH + CVSD-Reg pose pipeline (paper recipe)",
    "ours_alt": "FPFH + CVSD-Reg pose pipeline with --alt-set overrides",  # renamed by --alt-config
    "open3d": "Open3D FPFH + RANSAC",
    "kiss": "KISS-Matcher 1.0.2",
    "kiss_fine": "KISS-Matcher 1.0.2 + the fine stage of config/relocalization.yaml",
}
#: The recipe whose fine stage the kiss_fine peer runs (--fine-config changes it).
FINE_CONFIG = REPO / "config" / "relocalization.yaml"
VARIANTS = ("full", "sparse", "dropout", "q_beam4", "q_beam8", "q_rand25", "q_rand10")
#: Cross-density variants (issue 13): only the query (source) is thinned, the target keeps its
#: full density, as for a cheap LiDAR in a map made by a survey sensor.
CROSS_VARIANTS = {"q_beam4": ("beam", 4), "q_beam8": ("beam", 8),
                  "q_rand25": ("random", 0.25), "q_rand10": ("random", 0.10)}
#: q_beam8 only where 1 beam in 8 still leaves >= 8 beams (64- and 128-beam sensors): 1 in 8
#: of a 32-beam scan is a 4-beam cloud, which no relocalization LiDAR is.
MIN_THINNED_BEAMS = 8
GROUPS = ("precise", "self", "loose")
GROUP_TITLES = {
    "precise": "Precise references (KITTI 00 ICP-refined, AV2 GT, Ouster OS-1-128, small_gicp)",
    "self": "Self pairs (a scan against itself under the offset: exact reference)",
    "loose": "Loose references (Hesai PandarQT -> Pandar64, Livox MID-100): approximate",
}
LOOSE_PREFIXES = ("pjlab_", "mlcc_")
SPARSE_EVERY = 4
DROP_RATIO = 0.25

# Sensor of each cloud, by path prefix under ../shared/data: (beam count, sensor origin in the
# cloud's frame). None beams: no rings (Livox non-repetitive scanning), no sparse variant.
SENSORS = (
    ("kitti_odometry_00/", 64, None),            # Velodyne HDL-64E
    ("kitti_object/", 64, None),
    ("av2_sample/", 64, (1.4, 0.0, 1.6)),        # 2x VLP-32C merged in the ego frame; origin
                                                 # found by minimising the ring spread
    ("ouster/OS-0-128", 128, None), ("ouster/OS-1-128", 128, None), ("ouster/OS-2-128", 128, None),
    ("ouster/OS-0-32", 32, None), ("ouster/OS-1-32", 32, None), ("ouster/OS-2-32", 32, None),
    ("gicp_pair/", 32, None),                    # HDL-32E (elevations -30.67 .. +10.67 deg)
    ("hesai_pandar/p64", 64, None), ("hesai_pandar/qt", 64, None),
    ("nuscenes_sample/", 32, None),              # HDL-32E
    ("livox_mid100/", None, None),
)

# Unrelated scans (different datasets, different places): no correct transform exists.
NEGATIVE_PAIRS = (
    ("kitti_odometry_00/velodyne/000000.bin", "ouster/OS-2-128-U1_v2.3.0_1024x10_scan1.npy"),
    ("nuscenes_sample/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin",
     "av2_sample/315966265259836000.feather.npy"),
    ("kitti_object/training/velodyne/000000.bin", "gicp_pair/target.ply"),
    ("ouster/OS-1-128_v2.3.0_1024x10_lb_n3_scan1.npy", "hesai_pandar/p64.pcd"),
    ("ouster/OS-0-128-U1_v2.3.0_1024x10_scan1.npy", "kitti_odometry_00/velodyne/000005.bin"),
    ("gicp_pair/source.ply", "av2_sample/315966265360032000.feather.npy"),
)

# Self pairs (group "self", --self-pairs): one scan of each spinning sensor against itself, so the
# reference (the offset alone) is exact, also for scans that belong to no reference pair.
SELF_SCANS = (
    "kitti_odometry_00/velodyne/000000.bin",
    "kitti_object/training/velodyne/000000.bin",
    "av2_sample/315966265259836000.feather.npy",
    "ouster/OS-1-128_v2.3.0_1024x10_lb_n3_scan1.npy",
    "ouster/OS-0-128-U1_v2.3.0_1024x10_scan1.npy",
    "ouster/OS-2-128-U1_v2.3.0_1024x10_scan1.npy",
    "gicp_pair/target.ply",
    "nuscenes_sample/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin",
    "hesai_pandar/p64.pcd",
)

QUICK_PAIRS = ("kitti00_0_3", "ouster_os1_128_lb_n3_scan1_scan3", "small_gicp_source_to_target",
               "pjlab_qt_to_p64")

CSV_FIELDS = ("case_id", "group", "variant", "pair", "offset_index", "method", "rte_m", "rre_deg",
              "success_0.5m_1deg", "success_1m_2deg", "success_2m_5deg", "time_s", "score",
              "num_inliers", "num_correspondences", "valid", "error", "n_source", "n_target",
              "extra")


# ---------------------------------------------------------------------------------------------
# cases
# ---------------------------------------------------------------------------------------------
@dataclass
class Case:
    case_id: str
    group: str                 # precise | loose | negative
    variant: str
    pair: str
    offset_index: int
    src: Path
    tgt: Path
    T_ref: np.ndarray | None   # T_tgt_src of the recorded clouds; None for a negative
    offset: np.ndarray         # applied to the source: src' = offset * src

    @property
    def T_expected(self) -> np.ndarray | None:
        return None if self.T_ref is None else self.T_ref @ invert_transform(self.offset)


def _key(text: str) -> int:
    return zlib.crc32(text.encode())


def sensor_of(data: Path, path: Path):
    rel = path.resolve().relative_to(data.resolve()).as_posix()
    for prefix, beams, origin in SENSORS:
        if rel.startswith(prefix):
            return beams, origin
    raise KeyError(f"no sensor entry for {rel}")


def has_beams(data: Path, *paths: Path) -> bool:
    """Whether every cloud comes from a spinning sensor (a sparse variant exists)."""
    return all(sensor_of(data, path)[0] is not None for path in paths)


def variant_applies(data: Path, variant: str, group: str, src: Path, tgt: Path) -> bool:
    """Whether a case of `variant` exists for this pair: `sparse` needs beams on both clouds;
    the cross-density variants thin the query only, on trustworthy references only (precise
    and self groups), the beam ones on a spinning query with enough beams left."""
    if variant == "sparse":
        return has_beams(data, src, tgt)
    if variant in CROSS_VARIANTS:
        if group not in ("precise", "self"):
            return False
        kind, amount = CROSS_VARIANTS[variant]
        if kind == "beam":
            beams = sensor_of(data, src)[0]
            return beams is not None and beams // amount >= MIN_THINNED_BEAMS
    return True


def build_cases(data: Path, offsets_per_pair: int, variants, seed: int, quick: bool,
                negatives: bool, first_offset: int = 0, self_pairs: bool = False) -> list[Case]:
    """Positive cases: each reference pair under offsets first_offset .. first_offset +
    offsets_per_pair - 1 (offset k of a pair is the same in every run, so a run with
    first_offset = 2 uses offsets no run with the default 0 / 2 ever saw). With `self_pairs`,
    also each scan of SELF_SCANS against itself (group "self", reference = identity)."""
    pairs = load_reference_pairs(data)
    kitti = {(p.target_frame, p.source_frame): p for p in
             load_kitti_pairs(data / "kitti_odometry_00" / "pairs_velodyne_frame.txt")
             if p.kind == "icp_refined"}
    if quick:
        pairs = [p for p in pairs if p.name in QUICK_PAIRS]
        offsets_per_pair = 1
    cases = []
    for pair in pairs:
        T_ref, src, tgt = pair.T_tgt_src, pair.src, pair.tgt
        match = re.fullmatch(r"kitti00_(\d+)_(\d+)", pair.name)
        if match:  # the ICP-refined relative pose, not the official one
            k = kitti[(int(match.group(1)), int(match.group(2)))]
            if k.src.resolve() != src.resolve() or k.tgt.resolve() != tgt.resolve():
                raise RuntimeError(f"{pair.name}: pairs_velodyne_frame.txt frames do not match")
            T_ref = k.T_tgt_src
        group = "loose" if pair.name.startswith(LOOSE_PREFIXES) else "precise"
        for k_off in range(first_offset, first_offset + offsets_per_pair):
            offset = random_yaw_offset(np.random.default_rng([seed, _key(pair.name), k_off]))
            for variant in variants:
                if not variant_applies(data, variant, group, src, tgt):
                    continue
                cases.append(Case(f"{pair.name}/o{k_off}/{variant}", group, variant, pair.name,
                                  k_off, src, tgt, T_ref, offset))
    for rel_path in SELF_SCANS if self_pairs and not quick else ():
        path = data / rel_path
        if not path.is_file():
            continue
        name = f"self:{Path(rel_path).parts[0]}/{path.name.split('.')[0][:24]}"
        for k_off in range(first_offset, first_offset + offsets_per_pair):
            offset = random_yaw_offset(np.random.default_rng([seed, _key(name), k_off]))
            for variant in variants:
                if variant == "full" or not variant_applies(data, variant, "self", path, path):
                    continue  # a full-density scan against itself is no registration problem
                cases.append(Case(f"{name}/o{k_off}/{variant}", "self", variant, name, k_off,
                                  path, path, np.eye(4), offset))
    if negatives:
        chosen = NEGATIVE_PAIRS[:2] if quick else NEGATIVE_PAIRS
        for src_rel, tgt_rel in chosen:
            src, tgt = data / src_rel, data / tgt_rel
            if not (src.is_file() and tgt.is_file()):
                continue
            name = f"negative:{Path(src_rel).parts[0]}-vs-{Path(tgt_rel).parts[0]}"
            offset = random_yaw_offset(np.random.default_rng([seed, _key(name), 0]))
            for variant in variants:
                if not variant_applies(data, variant, "precise", src, tgt):
                    continue
                cases.append(Case(f"{name}/o0/{variant}", "negative", variant, name, 0, src, tgt, None, offset))
    return cases


class Clouds:
    """Reads each file once; thins / drops points per variant with per-case seeds."""

    def __init__(self, data: Path, seed: int):
        self.data, self.seed = data, seed
        self._raw: dict[Path, np.ndarray] = {}
        self._sparse: dict[Path, np.ndarray] = {}

    def raw(self, path: Path) -> np.ndarray:
        if path not in self._raw:
            self._raw[path] = read_points(path)
        return self._raw[path]

    def sparse(self, path: Path, every: int = SPARSE_EVERY) -> np.ndarray:
        if (path, every) not in self._sparse:
            beams, origin = sensor_of(self.data, path)
            self._sparse[(path, every)] = keep_every_nth_beam(self.raw(path), every, beams, origin=origin)
        return self._sparse[(path, every)]

    def pair(self, case: Case) -> tuple[np.ndarray, np.ndarray]:
        """(source moved by the case offset, target), both in the variant's form."""
        clouds = []
        for role, path in (("src", case.src), ("tgt", case.tgt)):
            if case.variant == "full":
                points = self.raw(path)
            elif case.variant == "sparse":
                points = self.sparse(path)   # thinned in the sensor frame, before the offset
            elif case.variant == "dropout":
                rng = np.random.default_rng([self.seed, _key(case.pair), case.offset_index, _key(role)])
                points = random_point_dropout(self.raw(path), DROP_RATIO, rng)
            elif case.variant in CROSS_VARIANTS:
                kind, amount = CROSS_VARIANTS[case.variant]
                if role == "tgt":
                    points = self.raw(path)       # the map keeps its full density
                elif kind == "beam":
                    points = self.sparse(path, amount)
                else:
                    rng = np.random.default_rng([self.seed, _key(case.pair), case.offset_index, _key(role)])
                    points = random_point_dropout(self.raw(path), 1.0 - amount, rng)
            else:
                raise ValueError(f"unknown variant {case.variant!r}")
            clouds.append(points)
        source = transform_points(case.offset, clouds[0]).astype(np.float32)
        return np.ascontiguousarray(source), np.ascontiguousarray(clouds[1])


# ---------------------------------------------------------------------------------------------
# methods
# ---------------------------------------------------------------------------------------------
class LibraryMethod:
    """A method of the library's harness (cvsd_model.eval.methods) behind the bench's row
    interface: ``method(source, target) -> dict`` with T, score, inliers, validity, extras."""

    def __init__(self, key: str, method):
        self.key = key
        self.method = method

    def __call__(self, source, target) -> dict:
        out = self.method.register(source, target)
        extra = {k: round(v, 4) for k, v in out.timings.items()}
        extra.update({k: round(v, 4) if isinstance(v, float) else v for k, v in out.info.items()})
        return {"T": out.transform, "score": out.confidence,
                "num_inliers": "" if out.num_inliers is None else out.num_inliers,
                "num_correspondences": "" if out.num_correspondences is None
                else out.num_correspondences,
                "valid": out.valid, "extra": extra}


class Ours(LibraryMethod):
    """This project's pose pipeline (the library's ``fpfh`` method, or ``cvsd`` when the
    overrides select that backend), plus the bench's failure attribution."""

    def __init__(self, overrides=None, key="ours"):
        from cvsd_model.eval.methods import make_method
        overrides = dict(overrides or {})
        name = "cvsd" if overrides.get("backend") == "cvsd" else "fpfh"
        super().__init__(key, make_method(name, overrides=overrides))
        self.reg = self.method.registrator

    def diagnose(self, source, target, T_gt, T_est) -> dict:
        """Post-hoc (untimed) stage attribution of a failure: how many of the top-K
        correspondences are consistent with the reference pose vs with the estimate."""
        src = self.reg.describe(source, role="source")
        tgt = self.reg.matching_target(self.reg.describe(target, role="target"))
        corr = self.reg.match(src, tgt)
        ps = src.points[corr.source_index].double().numpy()
        pt = tgt.points[corr.target_index].double().numpy()
        delta = self.reg.config.ransac.inlier_threshold
        out = {"top_k": len(corr), "n_superpoints": [int(src.points.shape[0]), int(tgt.points.shape[0])]}
        for label, T in (("ref", T_gt), ("est", T_est)):
            res = np.linalg.norm(transform_points(T, ps) - pt, axis=1)
            out[f"support_{label}"] = int((res < delta).sum())
        if out["support_ref"] < 3:
            out["stage"] = "matching (top-K holds < 3 correspondences consistent with the reference)"
        elif out["support_ref"] > out["support_est"]:
            out["stage"] = "ransac/lgr (the reference pose has more support than the estimate)"
        else:
            out["stage"] = "scoring (a wrong pose has at least the reference pose's support)"
        return out


def make_methods(names, overrides=None, alt_overrides=None, fine_config=None) -> dict:
    """The methods by key, all from the library's harness (cvsd_model.eval.methods).
    `overrides` (dotted config keys) change this project's config only, `alt_overrides`
    configure the second instance "ours_alt"; the peers always use the default config's voxel
    size and FPFH radii."""
    from cvsd_model.eval.methods import make_method
    from cvsd_model.config import load_config
    kiss_voxel = load_config().fpfh.voxel_size  # KISS-Matcher at the default config's voxel, as "kiss"
    factories = {"ours": lambda: Ours(overrides), "ours_alt": lambda: Ours(alt_overrides, key="ours_alt"),
                 "open3d": lambda: LibraryMethod("open3d", make_method("open3d")),
                 "kiss": lambda: LibraryMethod("kiss", make_method("kiss-matcher")),
                 "kiss_fine": lambda: LibraryMethod("kiss_fine", make_method(
                     "kiss-matcher-fine", config=fine_config or FINE_CONFIG, kiss_voxel=kiss_voxel))}
    return {name: factories[name]() for name in names}


def parse_overrides(items) -> dict:
    """['ransac.num_hypotheses=5000', ...] -> {'ransac.num_hypotheses': 5000} (YAML scalars)."""
    import yaml
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects key=value, got {item!r}")
        out[key.strip()] = yaml.safe_load(value)
    return out


# ---------------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------------
def run_one(method, case: Case, source, target, diagnose: bool = True) -> dict:
    row = {"case_id": case.case_id, "group": case.group, "variant": case.variant, "pair": case.pair,
           "offset_index": case.offset_index, "method": method.key, "n_source": len(source),
           "n_target": len(target), "error": "", "score": "", "num_inliers": "",
           "num_correspondences": "", "valid": "", "extra": ""}
    start = time.perf_counter()
    try:
        out = method(source, target)
        row["time_s"] = time.perf_counter() - start
    except Exception as exc:  # a peer that fails on a case is a failure, with the reason
        row["time_s"] = time.perf_counter() - start
        row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:200]
        out = {"T": None}
    T_gt = case.T_expected
    rte, rre = registration_errors(out.get("T"), T_gt) if T_gt is not None else (math.nan, math.nan)
    row.update(rte_m=rte, rre_deg=rre)
    for (t, r), name in zip(SUCCESS_THRESHOLDS, ("success_0.5m_1deg", "success_1m_2deg", "success_2m_5deg")):
        row[name] = bool(success_flags(rte, rre, t, r)) if T_gt is not None else False
    for k in ("score", "num_inliers", "num_correspondences", "valid"):
        if k in out:
            row[k] = out[k]
    if out.get("extra"):
        row["extra"] = dict(out["extra"])
        coarse = row["extra"].pop("coarse_transform", None)
        if coarse is not None and T_gt is not None:  # the pose before the fine stage
            c_rte, c_rre = registration_errors(np.asarray(coarse), T_gt)
            row["extra"].update(coarse_rte_m=round(float(c_rte), 4), coarse_rre_deg=round(float(c_rre), 4))
    if diagnose and method.key == "ours" and T_gt is not None and out.get("T") is not None \
            and not row["success_1m_2deg"]:
        try:
            row["extra"]["diagnosis"] = method.diagnose(source, target, T_gt, out["T"])
        except Exception as exc:  # diagnostics must never break the benchmark
            row["extra"]["diagnosis"] = {"error": repr(exc)}
    return row


def _csv_value(v):
    if isinstance(v, dict):
        return json.dumps(v, sort_keys=True)
    if isinstance(v, float):
        return "inf" if math.isinf(v) else ("nan" if math.isnan(v) else f"{v:.6g}")
    return v


def write_row(writer, handle, row):
    writer.writerow({k: _csv_value(row.get(k, "")) for k in CSV_FIELDS})
    handle.flush()


def read_rows(path: Path) -> list[dict]:
    rows = []
    with path.open(newline="") as handle:
        for raw in csv.DictReader(handle):
            row = dict(raw)
            for k in ("rte_m", "rre_deg", "time_s"):
                row[k] = float(row[k]) if row[k] not in ("", None) else math.nan
            for k in ("success_0.5m_1deg", "success_1m_2deg", "success_2m_5deg"):
                row[k] = row[k] == "True"
            row["score"] = float(row["score"]) if row["score"] not in ("", None) else math.nan
            row["num_inliers"] = float(row["num_inliers"]) if row["num_inliers"] not in ("", None) else math.nan
            row["offset_index"] = int(row["offset_index"])
            row["extra"] = json.loads(row["extra"]) if row.get("extra") else {}
            rows.append(row)
    return rows


def warm_up(methods, clouds: Clouds, cases: list[Case]):
    """One untimed run per method (first-call costs: thread pools, lazy imports, allocator)."""
    case = min((c for c in cases if c.variant == "full" and c.group != "negative"),
               key=lambda c: len(clouds.raw(c.src)) + len(clouds.raw(c.tgt)), default=None)
    if case is None:
        return
    source, target = clouds.pair(case)
    for method in methods.values():
        try:
            method(source, target)
        except Exception:
            traceback.print_exc()


def run_benchmark(args, cases: list[Case], csv_path: Path) -> None:
    """Runs every (case, method) not already in the CSV (with --resume) and appends its row."""
    from tqdm import tqdm
    done: set[tuple[str, str]] = set()
    if args.resume and csv_path.is_file():
        done = {(row["case_id"], row["method"]) for row in read_rows(csv_path)}
    methods = make_methods(args.methods, args.overrides, args.alt_overrides, getattr(args, "fine_config", None))
    clouds = Clouds(args.data, args.seed)
    warm_up(methods, clouds, cases)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    append = args.resume and csv_path.is_file()
    with csv_path.open("a" if append else "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS)
        if not append:
            writer.writeheader()
        bar = tqdm(cases, desc="registration", unit="case", dynamic_ncols=True)
        for index, case in enumerate(bar):
            bar.set_postfix_str(case.case_id[:48])
            source, target = clouds.pair(case)
            names = list(args.methods)
            names = names[index % len(names):] + names[: index % len(names)]  # rotate the order
            for name in names:
                if (case.case_id, name) in done:
                    continue
                row = run_one(methods[name], case, source, target, diagnose=not args.no_diagnose)
                write_row(writer, handle, row)
                if name in ("ours", "ours_alt") and case.group != "negative":
                    tqdm.write(f"{case.case_id:55s} {name} rte {row['rte_m']:.3f} rre {row['rre_deg']:.3f} "
                               f"conf {float(row['score'] or 0):.2f} t {row['time_s']:.1f}s")


# ---------------------------------------------------------------------------------------------
# reporting
# ---------------------------------------------------------------------------------------------
def _fmt_pct(x):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _fmt(x, digits=3):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if math.isinf(x):
        return "inf"
    return f"{x:.{digits}f}"


def summarize(rows: list[dict]) -> dict:
    """Per (group, variant, method) statistics; variant 'all' pools the variants."""
    stats = {}
    for group in GROUPS:
        for variant in VARIANTS + ("all",):
            for method in METHODS:
                sel = [r for r in rows if r["group"] == group and r["method"] == method
                       and (variant == "all" or r["variant"] == variant)]
                if not sel:
                    continue
                rte = np.array([r["rte_m"] for r in sel], dtype=float)
                rre = np.array([r["rre_deg"] for r in sel], dtype=float)
                stats[(group, variant, method)] = {
                    "n": len(sel),
                    "sr": success_rates(rte, rre),
                    "median_rte": finite_median(rte), "median_rre": finite_median(rre),
                    "median_time": float(np.median([r["time_s"] for r in sel])),
                    "errors": sum(1 for r in sel if r.get("error")),
                }
    return stats


def confidence_stats(rows: list[dict]) -> dict:
    out = {}
    for method in METHODS:
        sel = [r for r in rows if r["method"] == method]
        if not sel:
            continue
        # A run that raised has no score: it ranks below every scored case (it is a failure).
        scores = np.array([-math.inf if r.get("error") else float(r["score"]) for r in sel])
        labels = np.array([bool(r["success_1m_2deg"]) for r in sel])
        precise = np.array([r["group"] in ("precise", "negative") for r in sel])
        entry = {"n": len(sel), "n_success": int(labels.sum()), "n_failure": int((~labels).sum()),
                 "n_negative": sum(1 for r in sel if r["group"] == "negative"),
                 "auroc": auroc(scores, labels),   # NaN when one class is missing
                 "auroc_precise_and_negatives": auroc(scores[precise], labels[precise])}
        if method in ("ours", "ours_alt"):
            inl = np.array([r["num_inliers"] for r in sel], dtype=float)
            entry["inliers_success"] = inl[labels]
            entry["inliers_failure"] = inl[~labels]
            entry["scores"], entry["labels"] = scores, labels
        out[method] = entry
    return out


def _quantiles(values, qs=(0, 0.05, 0.5, 0.95, 1.0)):
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return "-"
    return " / ".join(f"{np.quantile(values, q):.0f}" for q in qs)


def check_targets(stats, conf, rows, me="ours") -> list[tuple[str, bool | None, str]]:
    """The issue's targets for `me` ("ours", or "ours_alt" for the suggested overrides)."""
    targets = []
    for group in GROUPS:
        for variant in VARIANTS + ("all",):
            ours = stats.get((group, variant, me))
            if ours is None:
                continue
            peers = [stats.get((group, variant, m)) for m in ("open3d", "kiss")]
            peers = [p for p in peers if p is not None]
            if not peers:
                continue
            ok = all(ours["sr"][1] >= p["sr"][1] - 1e-12 for p in peers)
            detail = f"{me} {_fmt_pct(ours['sr'][1])} % vs " + ", ".join(
                f"{m} {_fmt_pct(stats[(group, variant, m)]['sr'][1])} %"
                for m in ("open3d", "kiss") if (group, variant, m) in stats)
            targets.append((f"SR@1m/2deg >= both peers, {group} / {variant}", ok, detail))
    positives = [r for r in rows if r["group"] != "negative"]
    t_ours = [r["time_s"] for r in positives if r["method"] == me]
    t_o3d = [r["time_s"] for r in positives if r["method"] == "open3d"]
    if t_ours and t_o3d:
        a, b = float(np.median(t_ours)), float(np.median(t_o3d))
        targets.append(("median time per pair <= Open3D FPFH + RANSAC (all positive cases)", a <= b,
                        f"{me} {a:.2f} s vs Open3D {b:.2f} s"))
    if me in conf:
        a = conf[me]["auroc"]
        targets.append(("confidence AUROC >= 0.9 (all cases, label success@1m/2deg)",
                        None if math.isnan(a) else a >= 0.9, f"AUROC {_fmt(a)}"))
    return targets


def render_markdown(rows, stats, conf, targets, meta) -> str:
    lines = []
    lines.append(f"Command: {meta['command']}  ")
    lines.append(f"Date: {meta['date']}. Machine: {meta['machine']}  ")
    lines.append(f"Versions: {meta['versions']}  ")
    lines.append(f"Per-case results: `{meta['csv']}`; figure: `{meta['figure']}`.")
    lines.append("")
    lines.append(meta["cases_text"])
    lines.append("")
    lines.append("Success rates in %; median RTE / RRE over all cases of a row (failures included, "
                 "not conditioned on success); time = wall-clock seconds per pair for the whole "
                 "pipeline (downsampling and descriptors of both clouds included).")
    for group in GROUPS:
        if not any((group, v, m) in stats for v in VARIANTS for m in METHODS):
            continue
        lines.append("")
        lines.append(f"#### {GROUP_TITLES[group]}")
        if group == "loose":
            lines.append("")
            lines.append("These references are approximate (manual-tool initial extrinsic; optimised platform "
                         "poses with an assumed unit extrinsic): ICP started at them moves 0.6-1.2 deg, so "
                         "SR@2m/5deg is the meaningful column here; the strict column partly measures the "
                         "reference error.")
        lines.append("")
        lines.append("| method | variant | cases | SR@0.5m/1deg | SR@1m/2deg | SR@2m/5deg | median RTE [m] | "
                     "median RRE [deg] | median time [s] |")
        lines.append("|---|---|---:|---:|---:|---:|---:|---:|---:|")
        for variant in VARIANTS + ("all",):
            for method in METHODS:
                s = stats.get((group, variant, method))
                if s is None:
                    continue
                err = f" ({s['errors']} errors)" if s["errors"] else ""
                lines.append(f"| {METHOD_LABELS[method]} | {variant} | {s['n']}{err} | {_fmt_pct(s['sr'][0])} | "
                             f"{_fmt_pct(s['sr'][1])} | {_fmt_pct(s['sr'][2])} | {_fmt(s['median_rte'])} | "
                             f"{_fmt(s['median_rre'])} | {_fmt(s['median_time'], 2)} |")
    lines.append("")
    lines.append("#### Confidence")
    lines.append("")
    if "ours" in conf:
        c = conf["ours"]
        negatives = (f", and {c['n_negative']} negative cases of unrelated scans, which count as failures"
                     if c["n_negative"] else "; no negative cases in this run")
        lines.append(f"AUROC of this project's `confidence` for success vs failure, label = success at "
                     f"1 m / 2 deg, over all {c['n']} cases (precise + loose groups, all variants{negatives}): "
                     f"**{_fmt(c['auroc'])}** ({c['n_success']} successes, {c['n_failure']} failures). "
                     f"Precise group{' + negatives' if c['n_negative'] else ''} only: "
                     f"{_fmt(c['auroc_precise_and_negatives'])}.")
        lines.append("")
        lines.append(f"LGR inliers (`num_inliers`) of ours, min / 5 % / median / 95 % / max: successes "
                     f"{_quantiles(c['inliers_success'])}; failures {_quantiles(c['inliers_failure'])} "
                     f"(confidence = sigmoid((num_inliers - {meta['midpoint']:g}) / {meta['scale']:g})).")
        peer_auc = ", ".join(f"{METHOD_LABELS[m]} ({'fitness' if m == 'open3d' else 'final inliers'}) "
                             f"{_fmt(conf[m]['auroc'])}" for m in ("open3d", "kiss") if m in conf)
        if peer_auc:
            lines.append("")
            lines.append(f"For context, the same AUROC for the peers' own quality scores: {peer_auc}.")
    fails = [r for r in rows if r["method"] == "ours" and r["group"] != "negative" and not r["success_1m_2deg"]]
    if fails:
        lines.append("")
        lines.append("#### Failures of this project at 1 m / 2 deg")
        lines.append("")
        lines.append("| case | RTE [m] | RRE [deg] | confidence | inliers | support ref / est (top-K @ delta_r) | stage |")
        lines.append("|---|---:|---:|---:|---:|---:|---|")
        for r in fails:
            d = (r.get("extra") or {}).get("diagnosis", {})
            lines.append(f"| {r['case_id']} | {_fmt(r['rte_m'], 2)} | {_fmt(r['rre_deg'], 1)} | "
                         f"{_fmt(r['score'], 2)} | "
                         f"{_fmt(r['num_inliers'], 0)} | {d.get('support_ref', '-')} / {d.get('support_est', '-')} | "
                         f"{d.get('stage', r.get('error') or '-')} |")
    if "ours_alt" in conf:
        c = conf["ours_alt"]
        lines.append("")
        lines.append(f"{METHOD_LABELS['ours_alt']} ({meta.get('alt', '')}): AUROC {_fmt(c['auroc'])} "
                     f"({c['n_success']} successes, {c['n_failure']} failures); LGR inliers, successes "
                     f"{_quantiles(c['inliers_success'])}; failures {_quantiles(c['inliers_failure'])}.")
        alt_fails = [r for r in rows if r["method"] == "ours_alt" and r["group"] != "negative"
                     and not r["success_1m_2deg"]]
        lines.append("")
        lines.append("Its failures at 1 m / 2 deg: " + (", ".join(
            f"{r['case_id']} (RTE {_fmt(r['rte_m'], 2)} m, RRE {_fmt(r['rre_deg'], 1)} deg, conf "
            f"{_fmt(r['score'], 2)})" for r in alt_fails) or "none") + ".")
    peer_errors = [r for r in rows if r["method"] not in ("ours", "ours_alt") and r.get("error")]
    if peer_errors:
        lines.append("")
        lines.append("Peer runs that raised (counted as failures): " + "; ".join(
            f"{r['method']} {r['case_id']}: {r['error']}" for r in peer_errors))
    lines += render_cross(rows)
    lines.append("")
    lines.append("#### Targets (issue 2)")
    lines.append("")
    for text, ok, detail in targets:
        mark = "n/a" if ok is None else ("met" if ok else "**missed**")
        lines.append(f"- {text}: {mark} ({detail})")
    if meta.get("alt_targets"):
        lines.append("")
        lines.append(f"The same targets for {METHOD_LABELS['ours_alt']} ({meta.get('alt', '')}), same run:")
        lines.append("")
        for text, ok, detail in meta["alt_targets"]:
            mark = "n/a" if ok is None else ("met" if ok else "**missed**")
            lines.append(f"- {text}: {mark} ({detail})")
    return "\n".join(lines)


def _coarse_ok(row: dict, t: float = 2.0, r: float = 5.0) -> bool:
    """Whether the pose before the fine stage (a recipe with one, or kiss_fine's KISS-Matcher
    pose) was within t m / r deg; rows without a fine stage use their final pose."""
    extra = row.get("extra") or {}
    rte, rre = extra.get("coarse_rte_m", row["rte_m"]), extra.get("coarse_rre_deg", row["rre_deg"])
    return bool(success_flags(float(rte), float(rre), t, r))


def cross_density_summary(rows: list[dict], min_confidence: float = 0.9) -> dict:
    """Issue 13's families: cross-density (query thinned, target dense: the q_* variants of the
    precise and self groups), full density (variant full of the precise and loose groups) and
    both together, per method: SR at the three thresholds, the coarse stage's SR at 2 m / 5 deg,
    median time, and wrong poses (outside 1 m / 2 deg) with confidence >= min_confidence."""
    families = {
        "cross-density": lambda r: r["variant"] in CROSS_VARIANTS and r["group"] in ("precise", "self"),
        "full density": lambda r: r["variant"] == "full" and r["group"] in ("precise", "loose"),
    }
    families["cross + full"] = lambda r: families["cross-density"](r) or families["full density"](r)
    for v in CROSS_VARIANTS:
        families[v] = lambda r, v=v: r["variant"] == v and r["group"] in ("precise", "self")
    out = {}
    for fam, keep in families.items():
        for method in METHODS:
            sel = [r for r in rows if r["method"] == method and keep(r)]
            if not sel:
                continue
            rte = np.array([r["rte_m"] for r in sel], dtype=float)
            rre = np.array([r["rre_deg"] for r in sel], dtype=float)
            ok = np.array([bool(r["success_1m_2deg"]) for r in sel])
            score = np.array([float(r["score"]) if r.get("score") not in ("", None) and not r.get("error")
                              else -math.inf for r in sel])
            out[(fam, method)] = {
                "n": len(sel), "sr": success_rates(rte, rre),
                "coarse_sr_2m5deg": float(np.mean([_coarse_ok(r) for r in sel])),
                "median_time": float(np.median([r["time_s"] for r in sel])),
                "wrong_confident": int(np.sum(~ok & (score >= min_confidence))),
                "wrong": int(np.sum(~ok)),
            }
    return out


def render_cross(rows: list[dict], min_confidence: float = 0.9) -> list[str]:
    """The issue-13 tables and targets (empty when the run has no cross-density case)."""
    summary = cross_density_summary(rows, min_confidence)
    if not any(k[0] == "cross-density" for k in summary):
        return []
    lines = ["", "#### Sparse query against a dense map (issue 13)", "",
             f"Families: cross-density = the `q_*` variants (query thinned, target at full density) of the "
             f"precise and self groups; full density = variant `full` of the precise and loose groups. "
             f"coarse SR@2m/5deg = the pose before the fine stage (LGR's; KISS-Matcher's own for the "
             f"KISS-Matcher + fine row; the final pose for recipes without a fine stage). Wrong = outside "
             f"1 m / 2 deg; 'wrong >= {min_confidence:g}' counts those whose confidence reaches the node's "
             f"default min_confidence ({min_confidence:g}; KISS-Matcher's score is an inlier count, not a "
             f"confidence, so its count is not comparable).", "",
             "| family | method | cases | SR@0.5m/1deg | SR@1m/2deg | SR@2m/5deg | coarse SR@2m/5deg | "
             f"median time [s] | wrong | wrong >= {min_confidence:g} |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    fams = ["cross-density", *CROSS_VARIANTS, "full density", "cross + full"]
    for fam in fams:
        for method in METHODS:
            st = summary.get((fam, method))
            if st is None:
                continue
            wc = "-" if method.startswith("kiss") else str(st["wrong_confident"])
            lines.append(f"| {fam} | {METHOD_LABELS[method]} | {st['n']} | {_fmt_pct(st['sr'][0])} | "
                         f"{_fmt_pct(st['sr'][1])} | {_fmt_pct(st['sr'][2])} | {_fmt_pct(st['coarse_sr_2m5deg'])} | "
                         f"{_fmt(st['median_time'], 2)} | {st['wrong']} | {wc} |")
    me, base, kiss, kfine = "ours_alt", "ours", "kiss", "kiss_fine"
    get = lambda fam, m: summary.get((fam, m))  # noqa: E731
    targets = []
    a, k = get("cross + full", me), get("cross + full", kiss)
    if a and k:
        targets.append(("strict SR (0.5 m / 1 deg) >= 90 % and above KISS-Matcher's, cross + full",
                        a["sr"][0] >= 0.9 and a["sr"][0] > k["sr"][0],
                        f"{_fmt_pct(a['sr'][0])} % vs KISS-Matcher {_fmt_pct(k['sr'][0])} %"
                        + (f", KISS-Matcher + fine {_fmt_pct(get('cross + full', kfine)['sr'][0])} %"
                           if get("cross + full", kfine) else "")))
    a, k = get("cross-density", me), get("cross-density", kiss)
    if a and k:
        targets.append(("coarse stage within 2 m / 5 deg at least as often as KISS-Matcher within 1 m / 2 deg, "
                        "cross-density", a["coarse_sr_2m5deg"] >= k["sr"][1] - 1e-12,
                        f"{_fmt_pct(a['coarse_sr_2m5deg'])} % vs {_fmt_pct(k['sr'][1])} %"))
    a, b = get("full density", me), get("full density", base)
    if a and b:
        targets.append(("no loss on the full-density cases (SR@1m/2deg and strict SR vs the recipe before)",
                        a["sr"][1] >= b["sr"][1] - 1e-12 and a["sr"][0] >= b["sr"][0] - 1e-12,
                        f"{_fmt_pct(a['sr'][1])} / {_fmt_pct(a['sr'][0])} % vs {_fmt_pct(b['sr'][1])} / "
                        f"{_fmt_pct(b['sr'][0])} %"))
    a, k = get("cross + full", me), get("cross + full", kiss)
    if a and k:
        targets.append(("median wall time per pair <= KISS-Matcher's, cross + full (both descriptors included)",
                        a["median_time"] <= k["median_time"],
                        f"{a['median_time']:.2f} s vs {k['median_time']:.2f} s"))
    a, b = get("cross + full", me), get("cross + full", base)
    if a:
        targets.append((f"no wrong pose reaches confidence {min_confidence:g}, cross + full",
                        a["wrong_confident"] == 0,
                        f"after {a['wrong_confident']} of {a['wrong']} wrong poses"
                        + (f"; before ({METHOD_LABELS[base]}) {b['wrong_confident']} of {b['wrong']}" if b else "")))
    lines += ["", "Targets (issue 13), this run:", ""]
    for text, ok, detail in targets:
        lines.append(f"- {text}: {'met' if ok else '**missed**'} ({detail})")
    return lines


def plot(rows, stats, conf, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    ax = axes[0]
    labels = [f"{g}\n{v}" for g in GROUPS for v in VARIANTS if any((g, v, m) in stats for m in METHODS)]
    keys = [(g, v) for g in GROUPS for v in VARIANTS if any((g, v, m) in stats for m in METHODS)]
    present = [m for m in METHODS if any(k[2] == m for k in stats)]
    width = 0.8 / max(len(present), 1)
    colors = {"ours": "tab:blue", "ours_alt": "tab:purple", "open3d": "tab:orange", "kiss": "tab:green",
              "kiss_fine": "tab:olive"}
    for k, method in enumerate(present):
        values = [100 * stats[(g, v, method)]["sr"][1] if (g, v, method) in stats else np.nan for g, v in keys]
        xs = np.arange(len(keys)) + (k - (len(present) - 1) / 2) * width
        bars = ax.bar(xs, values, width, label=METHOD_LABELS[method], color=colors[method])
        ax.bar_label(bars, fmt="%.0f", fontsize=5, padding=1)
    ax.set_xticks(np.arange(len(keys)), labels, fontsize=7, rotation=90 if len(keys) > 6 else 0)
    ax.set_ylabel("SR@1m/2deg [%]")
    ax.set_ylim(0, 110)
    ax.set_title("Success rate per group / variant")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    # The confidence panels show the product recipe in an issue-13 run (cross-density variants)
    me = "ours_alt" if "ours_alt" in conf and any(r["variant"] in CROSS_VARIANTS for r in rows) else "ours"
    if me in conf:
        c = conf[me]
        ax = axes[1]
        bins = np.linspace(0, 1, 21)
        ax.hist(c["scores"][c["labels"]], bins=bins, alpha=0.7, label=f"success ({c['n_success']})", color="tab:green")
        ax.hist(c["scores"][~c["labels"]], bins=bins, alpha=0.7, label=f"failure ({c['n_failure']})", color="tab:red")
        ax.set_yscale("log")
        ax.set_xlabel(f"confidence ({'product recipe' if me == 'ours_alt' else 'ours'})")
        ax.set_ylabel("cases")
        ax.set_title(f"Confidence, label success@1m/2deg, AUROC {_fmt(c['auroc'])}")
        ax.legend(fontsize=8)
        ax = axes[2]
        succ, fail = c["inliers_success"], c["inliers_failure"]
        top = max(np.nanmax(succ) if succ.size else 1, np.nanmax(fail) if fail.size else 1, 2)
        bins = np.unique(np.geomspace(1, top + 1, 30).round())
        ax.hist(np.clip(succ, 1, None) if succ.size else [], bins=bins, alpha=0.7, label="success", color="tab:green")
        ax.hist(np.clip(fail, 1, None) if fail.size else [], bins=bins, alpha=0.7, label="failure", color="tab:red")
        ax.set_xscale("log")
        ax.set_xlabel(f"LGR inliers ({'product recipe' if me == 'ours_alt' else 'ours'})")
        ax.set_title("Inlier counts behind the confidence")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cases_text(cases: list[Case], args) -> str:
    n_pos = sum(1 for c in cases if c.group != "negative")
    n_neg = sum(1 for c in cases if c.group == "negative")
    pairs = sorted({c.pair for c in cases if c.group not in ("negative", "self")})
    n_self = len({c.pair for c in cases if c.group == "self"})
    n_offsets = 1 if args.quick else args.offsets_per_pair
    cross = [v for v in args.variants if v in CROSS_VARIANTS]
    cross_text = (f" Cross-density variants {', '.join(cross)} thin the query (source) only and keep the target "
                  f"at full density: `q_beam4` / `q_beam8` keep 1 beam in 4 / 8 (`q_beam8` only where >= "
                  f"{MIN_THINNED_BEAMS} beams remain: 64- and 128-beam sensors), `q_rand25` / `q_rand10` a seeded "
                  f"random 25 % / 10 % of the points; they run on the precise and self groups only (trustworthy "
                  f"references)." if cross else "")
    self_text = (f" Plus {n_self} self pairs (group self: one scan of each spinning sensor, SELF_SCANS, against "
                 f"itself under the same kind of offset, thinned by each cross-density variant; the reference is "
                 f"the offset, exact)." if n_self else "")
    return (f"Cases: {len(pairs)} pairs of `reference_pairs.json` x {n_offsets} seeded random offsets "
            f"(indices {args.first_offset}-{args.first_offset + n_offsets - 1}, seed {args.seed}; "
            f"yaw uniform in +-180 deg, horizontal translation "
            f"uniform in 0-10 m, applied to the source) x variants {', '.join(args.variants)} = {n_pos} positive "
            f"cases, plus {n_neg} negative cases (unrelated scans of different datasets, all variants). "
            f"`sparse` keeps every {SPARSE_EVERY}th beam of both clouds (beam ids from the elevation angle, "
            f"exact 1-D k-means into the sensor's beam count: KITTI 64, Ouster OS-1 128, small_gicp HDL-32E "
            f"32, AV2 2x VLP-32C = 64 around an estimated origin (1.4, 0, 1.6) m of the ego frame, Hesai 64); "
            f"Livox MID-100 has no beams and has no sparse case. `dropout` drops {int(DROP_RATIO * 100)} % of "
            f"each cloud's points at random (seeded). KITTI references are the ICP-refined poses of "
            f"`kitti_odometry_00/pairs_velodyne_frame.txt`, not the official ones (15-20 % off). "
            f"Not a held-out set: every run of this bench uses these scan pairs, including the "
            f"runs that chose `config/fpfh_recipe.yaml`"
            + (f"; offsets {args.first_offset}+ are fresh offsets of the same pairs." if
               args.first_offset else ".") + cross_text + self_text)


def describe_run(args, command: str) -> dict:
    """What a run was: command, date, machine, versions, case settings (saved beside the CSV)."""
    import open3d
    import torch
    try:
        import kiss_matcher
        kiss_version = kiss_matcher.__version__
    except Exception:  # the benchmark still runs without the peer
        kiss_version = "not installed"
    return {
        "command": command,
        "date": datetime.date.today().isoformat(),
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": (f"{platform.machine()} Linux, {os.cpu_count()} CPU cores (all methods measured in the "
                    f"same run, interleaved per case, order rotated; see the load averages), "
                    f"{'GPU ' + torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'no GPU'}; "
                    f"torch threads {torch.get_num_threads()}."),
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
        "versions": (f"Python {platform.python_version()}, torch {torch.__version__}, open3d "
                     f"{open3d.__version__}, kiss-matcher {kiss_version}."),
        "offsets_per_pair": args.offsets_per_pair, "variants": args.variants, "methods": args.methods,
        "seed": args.seed, "quick": args.quick, "no_negatives": args.no_negatives,
        "overrides": args.overrides, "alt_overrides": args.alt_overrides, "alt_label": args.alt_label,
        "first_offset": args.first_offset, "self_pairs": args.self_pairs, "ours_label": args.ours_label,
        "negative_variants": args.negative_variants,
        "cpu_flags": cpu_flags(),
        **{k: v for k, v in run_record(command, REPO).items() if k in ("commit", "dirty")},
    }


def profile_stages(data: Path, recipes: list[Path], repeats: int = 3) -> str:
    """Stage timings (median of `repeats`) of Registrator.register for each recipe, with
    KISS-Matcher timed in the same loop, on KITTI 00 000003 -> 000000: a 16-beam query (every
    4th beam) and the full scan against the full target. The fine stage's prepared map is
    dropped before every call (both clouds' work counted, as in the benchmark)."""
    import statistics
    from cvsd_model.config import load_config
    from cvsd_model.eval.methods import make_method
    from cvsd_model.registration import Registrator
    velodyne = data / "kitti_odometry_00" / "velodyne"
    target, query = read_points(velodyne / "000000.bin"), read_points(velodyne / "000003.bin")
    kiss = make_method("kiss-matcher")
    lines = ["| pair | recipe | stages [s] (median of %d) | total [s] | KISS-Matcher [s] |" % repeats,
             "|---|---|---|---:|---:|"]
    for label, source in (("16-beam 000003 vs 000000", keep_every_nth_beam(query, 4, 64)),
                          ("64-beam 000003 vs 000000", query)):
        for recipe in recipes:
            reg = Registrator(load_config(recipe))
            reg.register(source, target)  # warm-up
            runs, kiss_times = [], []
            for _ in range(repeats):
                reg._fine_targets.clear()
                t0 = time.perf_counter()
                kiss.register(source, target)
                kiss_times.append(time.perf_counter() - t0)
                runs.append(reg.register(source, target).timings)
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            stages = ", ".join(f"{k} {v:.3f}" for k, v in med.items() if k != "total")
            lines.append(f"| {label} | `{os.path.relpath(recipe.resolve(), REPO)}` | {stages} | "
                         f"{med['total']:.3f} | {statistics.median(kiss_times):.3f} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--offsets-per-pair", type=int, default=2)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--methods", default="ours,open3d,kiss",
                        help="comma-separated subset of " + ", ".join(METHODS) + " (ours_alt is added by "
                             "--alt-set / --alt-config)")
    parser.add_argument("--quick", action="store_true", help="a few pairs, one offset, two negatives")
    parser.add_argument("--self-pairs", action="store_true",
                        help="also register each scan of SELF_SCANS against itself (group self, exact "
                             "reference; only with thinning variants)")
    parser.add_argument("--config", dest="ours_config", type=Path, default=None, metavar="FILE",
                        help="run this project (method ours) with the keys of this partial config YAML, "
                             "e.g. config/fpfh_recipe.yaml (--set items win over it)")
    parser.add_argument("--fine-config", type=Path, default=None, metavar="FILE",
                        help="recipe whose fine stage the kiss_fine peer runs (default config/relocalization.yaml)")
    parser.add_argument("--no-negatives", action="store_true")
    parser.add_argument("--negative-variants", default=None,
                        help="comma-separated variants of the negative cases (default: all of --variants)")
    parser.add_argument("--no-diagnose", action="store_true",
                        help="skip the untimed failure attribution of ours (saves a describe per failure)")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", type=Path, default=None,
                        help="markdown file whose registration section is rewritten "
                             "(default docs/benchmarks.md; bench/results/registration_quick.md with --quick)")
    parser.add_argument("--csv", type=Path, default=None, help="per-case CSV (default bench/results/registration[_quick].csv)")
    parser.add_argument("--figure", type=Path, default=None,
                        help="plot (default docs/figures/registration.png; bench/results/registration_quick.png with --quick)")
    parser.add_argument("--set", dest="set_items", action="append", default=[], metavar="KEY=VALUE",
                        help="override this project's config (dotted key, repeatable), e.g. "
                             "--set lgr.inlier_threshold=1.0; the peers are unaffected")
    parser.add_argument("--alt-set", dest="alt_items", action="append", default=[], metavar="KEY=VALUE",
                        help="also run a second instance of this project (method ours_alt) with these "
                             "overrides, interleaved with the others (a config suggestion, same load)")
    parser.add_argument("--alt-config", type=Path, default=None, metavar="FILE",
                        help="also run this project (method ours_alt) with the keys of this partial "
                             "config YAML, e.g. config/fpfh_recipe.yaml (--alt-set items win over it)")
    parser.add_argument("--first-offset", type=int, default=0,
                        help="index of the first seeded offset per pair (2 with --offsets-per-pair 4: "
                             "offsets that the default run never uses; the scan pairs are the same "
                             "ones, so this is NOT a held-out set)")
    parser.add_argument("--section", default="registration",
                        help="key of the section of --out that this run rewrites")
    parser.add_argument("--resume", action="store_true", help="reuse the rows already in --csv")
    parser.add_argument("--from-csv", type=Path, default=None, help="only re-report an existing CSV")
    parser.add_argument("--profile", action="store_true",
                        help="only print the stage timings of --config and --alt-config (default: the paper's "
                             "recipe) with KISS-Matcher on a KITTI 00 pair, 16-beam and full query")
    args = parser.parse_args(argv)
    if args.profile:
        recipes = [p for p in (args.ours_config, args.alt_config) if p is not None] or [
            REPO / "config" / "cvsd_reg.yaml"]
        print(profile_stages(args.data, recipes))
        return
    args.variants = [v for v in args.variants.split(",") if v]
    args.methods = [m for m in args.methods.split(",") if m]
    args.overrides = parse_overrides(args.set_items)
    args.alt_overrides = parse_overrides(args.alt_items)
    args.alt_label = None
    args.ours_label = None
    if args.ours_config is not None:
        import yaml
        from cvsd_model.config import ConfigError, flatten, load_config
        try:
            load_config(args.ours_config)
        except ConfigError as exc:
            parser.error(f"--config: {exc}")
        partial = yaml.safe_load(args.ours_config.read_text()) or {}
        args.overrides = {**flatten(partial), **args.overrides}
        args.ours_label = (f"FPFH + CVSD-Reg pose pipeline with "
                           f"`{os.path.relpath(args.ours_config.resolve(), REPO)}`")
    if args.alt_config is not None:
        import yaml
        from cvsd_model.config import ConfigError, flatten, load_config
        try:
            load_config(args.alt_config)  # the same checks as everywhere: unknown keys, types, values
        except ConfigError as exc:
            parser.error(f"--alt-config: {exc}")
        partial = yaml.safe_load(args.alt_config.read_text()) or {}
        args.alt_overrides = {**flatten(partial), **args.alt_overrides}
        args.alt_label = (f"FPFH + CVSD-Reg pose pipeline with "
                          f"`{os.path.relpath(args.alt_config.resolve(), REPO)}`")
    if args.alt_overrides and "ours_alt" not in args.methods:
        args.methods.append("ours_alt")
    for v in args.variants:
        if v not in VARIANTS:
            parser.error(f"unknown variant {v!r}; choose from {', '.join(VARIANTS)}")
    for m in args.methods:
        if m not in METHODS:
            parser.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    suffix = "_quick" if args.quick else ""
    out = args.out or (REPO / "bench" / "results" / "registration_quick.md" if args.quick else REPO / "docs" / "benchmarks.md")
    csv_path = args.from_csv or args.csv or REPO / "bench" / "results" / f"registration{suffix}.csv"
    figure = args.figure or (REPO / "bench" / "results" / "registration_quick.png" if args.quick
                             else REPO / "docs" / "figures" / "registration.png")

    rel = lambda p: os.path.relpath(p, REPO)  # noqa: E731
    meta_path = csv_path.with_suffix(".meta.json")
    this_command = ".venv/bin/python bench/registration.py" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    if args.from_csv:
        # Report what the CSV's run was, not this re-report's defaults.
        run_meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        for key in ("offsets_per_pair", "variants", "methods", "seed", "quick", "no_negatives", "overrides",
                    "alt_overrides", "alt_label", "first_offset", "self_pairs", "ours_label", "negative_variants"):
            if key in run_meta:
                setattr(args, key, run_meta[key])
    else:
        run_meta = describe_run(args, this_command)
    if args.alt_label and args.alt_label.startswith("CVSD-Reg with ") and \
            (args.alt_overrides or {}).get("backend") != "cvsd":
        # runs recorded before the rename: FPFH through the pose pipeline is not CVSD-Reg
        args.alt_label = "FPFH + CVSD-Reg pose pipeline with " + args.alt_label[len("CVSD-Reg with "):]
    if args.alt_label:
        METHOD_LABELS["ours_alt"] = args.alt_label
    if getattr(args, "ours_label", None):
        METHOD_LABELS["ours"] = args.ours_label
    if (args.overrides or {}).get("backend") == "cvsd":
        checkpoint = Path(str((args.overrides or {}).get("cvsd.checkpoint", "?"))).name
        METHOD_LABELS["ours"] = f"CVSD-Reg (checkpoint {checkpoint})"
    cases = build_cases(args.data, args.offsets_per_pair, args.variants, args.seed, args.quick,
                        not args.no_negatives, args.first_offset, getattr(args, "self_pairs", False))
    if getattr(args, "negative_variants", None):
        keep = set(args.negative_variants.split(","))
        cases = [c for c in cases if c.group != "negative" or c.variant in keep]
    if args.from_csv:
        rows = read_rows(args.from_csv)
    else:
        csv_path.parent.mkdir(parents=True, exist_ok=True)
        meta_path.write_text(json.dumps(run_meta, indent=1) + "\n")
        run_benchmark(args, cases, csv_path)
        run_meta["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
        run_meta["finished"] = datetime.datetime.now().isoformat(timespec="seconds")
        meta_path.write_text(json.dumps(run_meta, indent=1) + "\n")
        rows = read_rows(csv_path)  # one representation for reporting, as --from-csv sees it
        wanted = {(c.case_id, m) for c in cases for m in args.methods}
        rows = [r for r in rows if (r["case_id"], r["method"]) in wanted]

    from cvsd_model.config import load_config
    cfg = load_config(**args.overrides)
    peer_cfg = load_config()
    command = f"`{run_meta.get('command', this_command)}`"
    if args.from_csv:
        command += f" (report regenerated with `{this_command}`)"
    load = ""
    if "load_average_start" in run_meta:
        load = (f" Load average (1/5/15 min) at start {run_meta['load_average_start']}"
                + (f", at end {run_meta['load_average_end']}" if "load_average_end" in run_meta else "") + ".")
    if run_meta.get("commit"):
        command += f" at commit {run_meta['commit']}" + (" (with uncommitted changes)" if run_meta.get("dirty") else "")
    else:
        command += " (the run's commit was not recorded)"
    meta = {
        "command": command,
        "date": run_meta.get("date", datetime.date.today().isoformat()),
        "machine": run_meta.get("machine", "?") + load + (
            f" CPU flags ({CPU_FLAGS_CHECKED} present): {', '.join(run_meta['cpu_flags']) or 'none'}."
            if "cpu_flags" in run_meta else ""),
        "versions": run_meta.get("versions", "?") + (
            f" Ours: `config/cvsd_reg.yaml` defaults (backend {cfg.backend}, voxel {cfg.fpfh.voxel_size} m, "
            f"FPFH radii {cfg.fpfh.normal_radius}/{cfg.fpfh.feature_radius} m, M_inf "
            f"{cfg.matching.num_superpoints}, K_inf {cfg.matching.top_k}, delta_r {cfg.ransac.inlier_threshold} m, "
            f"delta_lgr {cfg.lgr.inlier_threshold} m"
            + (f"; overrides {args.overrides}" if args.overrides else "") + "). "
            f"Open3D: voxel {peer_cfg.fpfh.voxel_size} m and FPFH radii {peer_cfg.fpfh.normal_radius}/"
            f"{peer_cfg.fpfh.feature_radius} m (the default config's), distance threshold "
            f"{1.5 * peer_cfg.fpfh.voxel_size:.2f} m = 1.5 voxel. KISS-Matcher: default config, voxel "
            f"{peer_cfg.fpfh.voxel_size} m."),
        "csv": rel(csv_path), "figure": rel(figure),
        "cases_text": cases_text(cases, args),
        "midpoint": cfg.confidence.inlier_midpoint, "scale": cfg.confidence.inlier_scale,
        "alt": ", ".join(f"{k}={v}" for k, v in (args.alt_overrides or {}).items()),
    }
    stats = summarize(rows)
    conf = confidence_stats(rows)
    targets = check_targets(stats, conf, rows)
    if "ours_alt" in conf:
        meta["alt_targets"] = check_targets(stats, conf, rows, me="ours_alt")
    body = render_markdown(rows, stats, conf, targets, meta)
    title = "Registration" if args.section == "registration" else f"Registration ({args.section})"
    write_markdown_section(out, args.section, title, body)
    plot(rows, stats, conf, figure)
    print(body)
    print(f"\nwrote {rel(out)}, {rel(csv_path)}, {rel(figure)}")


if __name__ == "__main__":
    main()
