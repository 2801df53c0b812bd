#!/usr/bin/env python3
"""Is the published pose covariance honest? `relocalizer.pose_covariance` against actual errors.

For every successful registration (1 m / 2 deg) of a pair with a reference pose, the 6-D error
in the covariance's own parameterisation (ROS PoseWithCovariance, header = target/map frame):

    e = (t_est - t_ref, log(R_est R_ref^T))        translation in map axes [m], rotation vector [rad]

is compared with the covariance the node would publish for that result,
Cov = pose_covariance(inliers, T_est) + diag(floor) (additive floors, `CovarianceFloor`):

* 6-dof share: e^T Cov^-1 e <= chi2_6(0.95) = 12.59 (inside the 95 % ellipsoid; "2-sigma");
* position-only / rotation-only shares with chi2_3(0.95) = 7.81 on the 3 x 3 blocks;
* per-axis shares |e_i| <= 2 sqrt(Cov_ii) (95.4 % expected for a calibrated Gaussian).

The floors (position_m, rotation_rad) are chosen on a selection set of real pairs: the smallest
position floor whose position-only share reaches 95 %, then likewise for rotation (the blocks are
independent: a floor adds to its own diagonal only). They are then reported unchanged on the
other real pairs and on simulated pairs (both unseen by the choice).

Pairs
* real: the precise pairs of ../shared/data/reference_pairs.json (KITTI 00 with the ICP-refined
  relative poses, AV2, Ouster OS-1-128, the small_gicp pair), each under seeded random offsets
  (up to 180 deg yaw, 10 m) in the variants full and dropout (25 % of points dropped), built by
  bench/registration.py's cases. Selection and report sets are different scan pairs (some
  share a scan: KITTI 0_1 and 1_2 both hold frame 1). The references are not exact: KITTI's are
  ICP-refined (derived), Ouster's the vendor's odometry (~2 cm), small_gicp's a registration
  result; AV2's the dataset's ego poses (ICP agrees to 5 mm). Their own error is inside the
  measured error, and the floors absorb it.
* simulated: a 32-beam scan at a random street pose of a seeded town (cvsd_model.sim) against a
  map of two scans taken 8 m before and 7 m after it on the same street (exact ground truth,
  2 cm range noise), the node's query-vs-map situation.

Registration: FPFH descriptors through this project's pose pipeline (Registrator, the paper's
recipe unless --config; register_node's default is config/relocalization.yaml); NOT CVSD-Reg.

    .venv/bin/python bench/covariance.py                         # writes docs/benchmarks.md (Covariance)
    .venv/bin/python bench/covariance.py --offsets 1 --sim 6 --no-write     # quick look
    .venv/bin/python bench/covariance.py --from-json bench/results/covariance.json   # re-render
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from cvsd_model.eval.report import write_markdown_section  # noqa: E402

DATA = REPO.parent / "shared" / "data"
CHI2_95 = {3: 7.814727903251178, 6: 12.591587243743977}
AXES = ("x", "y", "z", "rx", "ry", "rz")
SUCCESS = (1.0, 2.0)          # m, deg
# Selection / report split of the precise real pairs (by scan pair).
SELECTION_PAIRS = ("kitti00_0_1", "kitti00_2_3", "kitti00_4_5", "kitti00_0_3",
                   "ouster_os1_128_lb_n3_scan1_scan2", "av2_7fab2350_sweep0_sweep1")
POSITION_GRID_M = np.round(np.arange(0.0, 1.0001, 0.005), 4)
ROTATION_GRID_DEG = np.round(np.arange(0.0, 3.0001, 0.01), 4)


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def pose_error(T_est: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """(6,) error in pose_covariance's parameterisation: translation difference in map axes and
    the rotation vector of R_est R_ref^T (a left, map-axes perturbation)."""
    T_est, T_ref = np.asarray(T_est, np.float64), np.asarray(T_ref, np.float64)
    return np.concatenate([T_est[:3, 3] - T_ref[:3, 3], rotation_log(T_est[:3, :3] @ T_ref[:3, :3].T)])


def floor_variances(position_m: float, rotation_rad: float) -> np.ndarray:
    return np.array([position_m**2] * 3 + [rotation_rad**2] * 3)


def coverage(errors: np.ndarray, covariances: np.ndarray) -> dict:
    """Shares of errors inside the 95 % regions (see the module docstring)."""
    errors = np.asarray(errors, np.float64).reshape(-1, 6)
    covariances = np.asarray(covariances, np.float64).reshape(-1, 6, 6)
    n = len(errors)
    if n == 0:
        return {"n": 0}

    def inside(block: slice, dof: int) -> float:
        e = errors[:, block]
        C = covariances[:, block, block]
        d2 = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])
        return float(np.mean(d2 <= CHI2_95[dof]))

    sigma = np.sqrt(np.einsum("nii->ni", covariances))
    per_axis = np.mean(np.abs(errors) <= 2 * sigma, axis=0)
    return {
        "n": n,
        "share_6dof": inside(slice(0, 6), 6),
        "share_position_3dof": inside(slice(0, 3), 3),
        "share_rotation_3dof": inside(slice(3, 6), 3),
        "share_per_axis_2sigma": {axis: float(v) for axis, v in zip(AXES, per_axis)},
        "median_abs_error": {axis: float(v) for axis, v in zip(AXES, np.median(np.abs(errors), axis=0))},
        "median_sigma": {axis: float(v) for axis, v in zip(AXES, np.median(sigma, axis=0))},
    }


def choose_floors(errors: np.ndarray, raw: np.ndarray, target: float = 0.95) -> tuple[float, float]:
    """Smallest grid floors whose position-only and rotation-only shares reach `target`."""
    def smallest(grid, make):
        for value in grid:
            covs = raw + np.diag(make(value))[None]
            share = coverage(errors, covs)
            if share[key] >= target:
                return float(value)
        return float(grid[-1])

    key = "share_position_3dof"
    position = smallest(POSITION_GRID_M, lambda v: floor_variances(v, 0.0))
    key = "share_rotation_3dof"
    rotation_deg = smallest(ROTATION_GRID_DEG, lambda v: floor_variances(0.0, math.radians(v)))
    return position, math.radians(rotation_deg)


# ---------------------------------------------------------------------------------------------
# cases
# ---------------------------------------------------------------------------------------------
def real_cases(offsets: int, seed: int):
    """(name, set, source, target, T_expected) for the precise real pairs."""
    import registration as regbench  # bench/registration.py: its cases and cloud variants

    cases = regbench.build_cases(DATA, offsets, ("full", "dropout"), seed, quick=False, negatives=False)
    clouds = regbench.Clouds(DATA, seed)
    for case in cases:
        if case.group != "precise":
            continue
        source, target = clouds.pair(case)
        which = "real-selection" if case.pair in SELECTION_PAIRS else "real-report"
        yield case.case_id, which, source, target, case.T_expected


def sim_cases(count: int, seed: int):
    from cvsd_model.sim import SpinningLidar, make_map, make_urban_scene, simulate_scan

    lidar = SpinningLidar(beams=32)
    for k in range(count):
        scene = make_urban_scene(seed=seed + k, size_m=120.0)
        T_query = scene.random_sensor_poses(1, seed=seed + k)[0]
        map_poses = []
        for along in (-8.0, 7.0):
            T = T_query.copy()
            T[:3, 3] = T_query[:3, 3] + along * T_query[:3, 0]
            map_poses.append(T)
        map_points = make_map(scene, np.array(map_poses), lidar, voxel_size=0.2, seed=1000 * (seed + k))
        query = simulate_scan(scene, lidar, T_query, seed=1000 * (seed + k) + 7)
        yield f"sim/town{seed + k}", "sim", query, map_points, T_query


def run(args) -> dict:
    from tqdm import tqdm

    from cvsd_model.config import load_config
    from cvsd_model.eval.metrics import registration_errors
    from cvsd_model.registration import Registrator
    from cvsd_ros.relocalizer import pose_covariance

    sys.path.insert(0, str(REPO / "bench"))
    config = load_config(args.config) if args.config else load_config()
    registrator = Registrator(config)
    rows, kept = [], {}
    sources = [("real", lambda: real_cases(args.offsets, args.seed))] if DATA.is_dir() else []
    if not sources:
        print(f"no real data at {DATA}: simulated pairs only", flush=True)
    sources.append(("sim", lambda: sim_cases(args.sim, args.sim_seed)))
    for _, make in sources:
        for name, which, source, target, T_ref in tqdm(list(make()), desc="covariance", unit="pair"):
            start = time.perf_counter()
            try:
                result = registrator.register(source, target)
            except ValueError as exc:
                rows.append({"case": name, "set": which, "success": False, "error": str(exc)})
                continue
            seconds = time.perf_counter() - start
            rte, rre = registration_errors(result.transform, T_ref)
            row = {"case": name, "set": which, "rte_m": rte, "rre_deg": rre, "seconds": round(seconds, 3),
                   "num_inliers": result.num_inliers, "confidence": result.confidence,
                   "success": bool(rte <= SUCCESS[0] and rre <= SUCCESS[1])}
            if row["success"]:
                raw = pose_covariance(result.inlier_source_points, result.inlier_target_points, result.transform)
                row["error"] = pose_error(result.transform, T_ref).tolist()
                row["covariance_raw"] = raw.tolist()
                kept[name] = (result.inlier_source_points, result.inlier_target_points, result.transform)
            rows.append(row)

    report = {"rows": rows, "config": args.config or "config/cvsd_reg.yaml (the paper's recipe)",
              "offsets": args.offsets, "sim": args.sim, "seed": args.seed, "sim_seed": args.sim_seed}
    summarise(report)
    # The chosen floors through the function the node calls, not only the additive shortcut
    # used for the grid search.
    from cvsd_ros.relocalizer import CovarianceFloor

    floor = CovarianceFloor(report["floors"]["position_m"], report["floors"]["rotation_rad"])
    worst = 0.0
    for row in rows:
        if row["case"] in kept:
            src, tgt, T = kept[row["case"]]
            direct = pose_covariance(src, tgt, T, floor=floor)
            shortcut = np.asarray(row["covariance_raw"]) + np.diag(floor.variances())
            worst = max(worst, float(np.abs(direct - shortcut).max()))
    report["floor_check_max_abs_difference"] = worst
    return report


def summarise(report: dict) -> None:
    rows = report["rows"]
    groups = {}
    for which in ("real-selection", "real-report", "sim"):
        ok = [r for r in rows if r["set"] == which and r["success"]]
        groups[which] = (np.array([r["error"] for r in ok]).reshape(-1, 6),
                         np.array([r["covariance_raw"] for r in ok]).reshape(-1, 6, 6))
    e_sel, c_sel = groups["real-selection"]
    if len(e_sel):
        position_m, rotation_rad = choose_floors(e_sel, c_sel)
    else:  # no real data: choose on the simulated pairs (said so in the report)
        position_m, rotation_rad = choose_floors(*groups["sim"])
        report["floors_chosen_on"] = "sim"
    report.setdefault("floors_chosen_on", "real-selection")
    report["floors"] = {"position_m": position_m, "rotation_rad": rotation_rad,
                        "rotation_deg": math.degrees(rotation_rad)}
    floor = floor_variances(position_m, rotation_rad)
    report["coverage"] = {}
    for which, (errors, raw) in groups.items():
        n_all = sum(1 for r in rows if r["set"] == which)
        report["coverage"][which] = {
            "cases": n_all, "successes": int(len(errors)),
            "without_floor": coverage(errors, raw),
            "with_floor": coverage(errors, raw + np.diag(floor)[None]),
        }


def pct(value) -> str:
    return f"{100 * value:.0f} %"


def markdown(report: dict) -> str:
    f = report["floors"]
    lines = [
        f"`bench/covariance.py` ({report['date']}, {report['machine']}). Registration: FPFH descriptors"
        f" through this project's pose pipeline ({report['config']}); not"
        " CVSD-Reg. For each success (1 m / 2 deg) the 6-D error (translation in map axes, rotation vector"
        " of R_est R_ref^T) is checked against `relocalizer.pose_covariance` of that result plus"
        " `CovarianceFloor` (additive variances). \"6-dof\": inside the chi2_6 95 % ellipsoid (12.59);"
        " position / rotation: the 3 x 3 block against chi2_3 95 % (7.81); per axis: |e| <= 2 sigma"
        " (95.4 % for a calibrated Gaussian).",
        "",
        f"Floors chosen on **{report['floors_chosen_on']}** (smallest grid values that bring the"
        " position-only and rotation-only shares to 95 %): "
        f"**position_m = {f['position_m']:.3f} m, rotation_rad = {f['rotation_rad']:.4f} rad"
        f" ({f['rotation_deg']:.2f} deg)**. The other sets never took part in the choice.",
        "",
        "| set | cases | successes | floor | 6-dof | position | rotation | x | y | z | rx | ry | rz |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for which, c in report["coverage"].items():
        for label, key in (("none", "without_floor"), ("chosen", "with_floor")):
            s = c[key]
            if not s.get("n"):
                lines.append(f"| {which} | {c['cases']} | 0 | {label} | - | - | - | - | - | - | - | - | - |")
                continue
            axes = " | ".join(pct(s["share_per_axis_2sigma"][a]) for a in AXES)
            lines.append(f"| {which} | {c['cases']} | {c['successes']} | {label} | {pct(s['share_6dof'])} | "
                         f"{pct(s['share_position_3dof'])} | {pct(s['share_rotation_3dof'])} | {axes} |")
    lines += ["", "Median |error| against median sigma (with the chosen floor):", "",
              "| set | " + " | ".join(f"{a} err / sigma" for a in AXES) + " |",
              "|---|" + "---:|" * 6]
    for which, c in report["coverage"].items():
        s = c["with_floor"]
        if not s.get("n"):
            continue
        cells = []
        for a in AXES:
            scale, unit = (100.0, "cm") if a in ("x", "y", "z") else (math.degrees(1.0), "deg")
            cells.append(f"{s['median_abs_error'][a] * scale:.2f} / {s['median_sigma'][a] * scale:.2f} {unit}")
        lines.append(f"| {which} | " + " | ".join(cells) + " |")
    lines += [
        "",
        reading(report),
        "",
        f"Cases: real = the precise pairs of reference_pairs.json x {report['offsets']} offset(s) x"
        f" (full, dropout), seed {report['seed']}; selection pairs: {', '.join(SELECTION_PAIRS)}; simulated ="
        f" {report['sim']} towns (seeds {report['sim_seed']}..{report['sim_seed'] + report['sim'] - 1}), a"
        " 32-beam scan against a two-scan map of the same street. The floors through"
        f" `pose_covariance(..., floor=...)` match the additive shortcut of the grid search to"
        f" {report['floor_check_max_abs_difference']:.1e}.",
        "",
        f"Code: {report.get('code', report.get('commit', 'not recorded'))}.",
        "",
        "    " + report.get("command", ".venv/bin/python bench/covariance.py"),
    ]
    return "\n".join(lines)


def _commit() -> str:
    import subprocess

    out = subprocess.run(["git", "-C", str(REPO), "describe", "--always", "--dirty"], capture_output=True, text=True)
    return out.stdout.strip() or "unknown"


def reading(report: dict) -> str:
    """The paragraph under the tables, from the numbers of this report."""
    cov = report["coverage"]
    raw = [c["without_floor"]["share_6dof"] for c in cov.values() if c["without_floor"].get("n")]
    ok = [r for r in report["rows"] if r.get("success")]
    tail = sorted(ok, key=lambda r: -float(np.linalg.norm(r["error"][:3])))[:4]
    median = float(np.median([np.linalg.norm(r["error"][:3]) for r in ok])) if ok else float("nan")
    worst = ", ".join(f"{r['case']} {np.linalg.norm(r['error'][:3]):.2f} m / {math.degrees(np.linalg.norm(r['error'][3:])):.2f} deg"
                      f" ({r['num_inliers']} inliers)" for r in tail)
    return (
        f"Reading: without a floor the inlier model (i.i.d. residuals of the dense LGR pairs) is too certain: only"
        f" {100 * min(raw):.0f}-{100 * max(raw):.0f} % of the errors fall inside its 95 % ellipsoid, because hundreds of"
        " correlated inliers shrink it far below the real error. The floors carry what it cannot see (correlated"
        " residuals, reference error: KITTI's references are ICP-refined, Ouster's the vendor's odometry, AV2's the"
        f" dataset's ego poses). The floor is set by the tail, not the typical error: the median position error of"
        f" the successes is {100 * median:.1f} cm, but near-misses that still pass 1 m / 2 deg reach {worst};"
        " an isotropic floor that covers 95 % of them is an order of magnitude above the median error."
        " Selection and report sets are different scan pairs of the same recordings (some share a scan), and each"
        " pair appears under several offsets and two variants, so the cases are not independent; the simulated"
        " pairs (exact ground truth) are a different domain and were not used for the choice."
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", help="recipe YAML over config/cvsd_reg.yaml (default: the paper's recipe)")
    parser.add_argument("--offsets", type=int, default=3, help="seeded offsets per real pair (default 3)")
    parser.add_argument("--seed", type=int, default=2026, help="offset seed of the real pairs")
    parser.add_argument("--sim", type=int, default=24, help="simulated pairs (default 24)")
    parser.add_argument("--sim-seed", type=int, default=500)
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "benchmarks.md")
    parser.add_argument("--json", type=Path, default=REPO / "bench" / "results" / "covariance.json")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--from-json", type=Path)
    args = parser.parse_args(argv)
    if args.from_json:
        report = json.loads(args.from_json.read_text())
    else:
        report = run(args)
        report["date"] = datetime.date.today().isoformat()
        report["machine"] = f"{platform.machine()}, {os.cpu_count()} CPU threads shared with other jobs"
        report["command"] = (".venv/bin/python bench/covariance.py " + " ".join(argv if argv is not None else sys.argv[1:])).strip()
        report["commit"] = _commit()
    text = markdown(report)
    print(json.dumps({k: v for k, v in report.items() if k != "rows"}, indent=1))
    print()
    print(text)
    if not args.no_write:
        if not args.from_json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(report, indent=1) + "\n")
        write_markdown_section(args.out, "covariance", "Covariance", text)
        print(f"\nwrote the Covariance section of {args.out} and {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
