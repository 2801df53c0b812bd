"""`cvsd-register SOURCE TARGET`: global registration of two clouds from the shell.

A thin shell over `cvsd_model.registration.Registrator`. Prints T_target_source (maps source
points into the target frame), the confidence and per-stage timings; `--json` prints the same
as one JSON object. Any input problem ends with one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cvsd-register", description=__doc__.splitlines()[0])
    parser.add_argument("source", help="cloud to align (.bin KITTI, .pcd.bin nuScenes, .npy, .pcd, .ply)")
    parser.add_argument("target", help="cloud (or map) to align it to")
    parser.add_argument("--config", help="YAML with keys of config/cvsd_reg.yaml to override")
    parser.add_argument("--backend", help="descriptor backend (fpfh, cvsd)")
    parser.add_argument("--checkpoint", help="checkpoint for the cvsd backend")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one key, e.g. --set ransac.num_hypotheses=5000 (repeatable)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from cvsd_model.config import ConfigError, load_config, parse_overrides
    from cvsd_model.io import CloudReadError, read_points
    from cvsd_model.registration import Registrator

    try:
        overrides = parse_overrides(args.set)
        if args.backend:
            overrides["backend"] = args.backend
        if args.checkpoint:
            overrides["cvsd.checkpoint"] = args.checkpoint
        config = load_config(args.config, **overrides)
        source = read_points(args.source)
        target = read_points(args.target)
        result = Registrator(config).register(source, target)
    except (CloudReadError, ConfigError, ValueError, FileNotFoundError) as exc:
        print(f"cvsd-register: error: {exc}", file=sys.stderr)
        return 2

    if args.json:
        print(json.dumps(result.as_dict()))
        return 0
    np.set_printoptions(precision=6, suppress=True)
    print("T_target_source =")
    for row in result.transform:
        print("  " + " ".join(f"{v: .6f}" for v in row))
    print(f"confidence = {result.confidence:.3f}  (inliers {result.num_inliers}, correspondences {result.num_correspondences})")
    if result.fine:  # a recipe with the fine stage (e.g. config/relocalization.yaml)
        print(f"fine stage: fitness {result.fine['fitness']:.3f} (LGR pose {result.fine['start_fitness']:.3f}), "
              f"rmse {result.fine['rmse']:.3f} m, {'ICP pose kept' if result.fine['accepted'] else 'LGR pose kept'}")
    if result.verification is not None:  # a recipe with pose verification (config/relocalization.yaml)
        e = result.verification.evidence
        print(f"verification: agreement {e.agreement:.2f} (structure {e.structure_agreement:.2f}), seen through "
              f"{e.contradiction:.2f} ({e.contradicted_cell_share:.0%} of {e.contradiction_cells} directions), "
              f"weakest constraint {e.constraint:.1f}"
              + (f"; against it: {'; '.join(result.verification.reasons)}" if result.verification.reasons else ""))
    print("timings [s]: " + ", ".join(f"{k} {v:.3f}" for k, v in result.timings.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
