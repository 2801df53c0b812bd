"""`cvsd-eval`: the paper's benchmark protocols for any method, on identical pair lists.

Pair lists (cvsd_model.datasets.pairs JSON; built from the datasets' own poses):

    cvsd-eval pairs kitti --poses DIR [--sequences 08,09,10] [--calib ROOT] --out FILE
    cvsd-eval pairs nuscenes --dataroot DIR [--version v1.0-trainval] [--split val]
                             [--max-pairs 500] --out FILE
    cvsd-eval pairs helipr --root DIR [--sequences KAIST05,DCC05,RIVER05] --out FILE
    cvsd-eval pairs reloc --poses DIR [--sequences 00,05,08] [--negatives-per-query 1] --out FILE
    cvsd-eval pairs negatives --poses DIR --sequences 08,09,10 --count 50 --out FILE

Runs (cvsd_model.eval.benchmark; per-pair JSONL appended, an interrupted run resumes):

    cvsd-eval --benchmark kitti|nuscenes|helipr|reloc|PAIRS.json --root DATASET_ROOT
              --method cvsd|fpfh|open3d|kiss-matcher|dinov2-projection
              [--pairs FILE] [--checkpoint C] [--config F] [--set KEY=VALUE] [--out DIR]

A named benchmark uses --pairs when given, else builds its list: kitti from --poses (default
ROOT/poses), nuscenes from ROOT (split val, 500 pairs, seed 0), helipr from ROOT, reloc from
--poses. Writes DIR/<benchmark>-<method>.jsonl and the tables DIR/<benchmark>-<method>.{md,json}.

Reports over several runs (tables, radar plot, overlays, failure detection):

    cvsd-eval report RESULTS.jsonl ... --out DIR [--name NAME] [--layout single|sensors]
              [--radar] [--overlays N --root DATASET_ROOT --pairs FILE] [--failure]

Errors end with one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

BENCHMARKS = ("kitti", "nuscenes", "helipr", "reloc")


def _csv(text: str | None) -> list[str] | None:
    return None if text is None else [item for item in text.split(",") if item]


def _pairs_parser() -> argparse.ArgumentParser:
    from cvsd_model.datasets.pairs import KITTI_TEST_SEQUENCES, NUSCENES_TEST_SPLIT

    parser = argparse.ArgumentParser(prog="cvsd-eval pairs", description="build a pair list")
    sub = parser.add_subparsers(dest="dataset", required=True)
    kitti = sub.add_parser("kitti", help="KITTI odometry, FCGF rule (08-10: 555 pairs)")
    kitti.add_argument("--poses", required=True, help="folder of NN.txt poses (or poses/NN.txt)")
    kitti.add_argument("--sequences", default=",".join(KITTI_TEST_SEQUENCES))
    kitti.add_argument("--calib", help="odometry dataset root with sequences/NN/calib.txt "
                                       "(default: the built-in Tr of 00-10)")
    kitti.add_argument("--scans", help="only frames whose scan exists under this root")
    kitti.add_argument("--icp", metavar="ROOT", help="ICP-refine the ground truth on the "
                                                     "scans under ROOT (cached beside --out)")
    nus = sub.add_parser("nuscenes", help="nuScenes key-frame pairs 1-5 m apart")
    nus.add_argument("--dataroot", required=True)
    nus.add_argument("--version", default="v1.0-trainval")
    nus.add_argument("--split", default=NUSCENES_TEST_SPLIT)
    nus.add_argument("--split-file", help="JSON {split: [scene names]}")
    nus.add_argument("--max-pairs", type=int, default=500)
    nus.add_argument("--seed", type=int, default=0)
    hel = sub.add_parser("helipr", help="HeLiPR cross-sensor pairs (600)")
    hel.add_argument("--root", required=True, help="folder holding <Sequence>/LiDAR")
    hel.add_argument("--sequences", default="KAIST05,DCC05,RIVER05")
    hel.add_argument("--sensors", default="Ouster,Velodyne,Avia,Aeva")
    hel.add_argument("--pairs-per-sequence", type=int, default=50)
    hel.add_argument("--max-distance", type=float, default=5.0)
    rel = sub.add_parser("reloc", help="relocalization: later pass vs first-pass submaps")
    rel.add_argument("--poses", required=True)
    rel.add_argument("--sequences", default="00,05,08")
    rel.add_argument("--calib")
    rel.add_argument("--negatives-per-query", type=int, default=1)
    rel.add_argument("--max-queries", type=int)
    rel.add_argument("--seed", type=int, default=0)
    neg = sub.add_parser("negatives", help="wrong-place pairs: one sequence, >= 50 m apart")
    neg.add_argument("--poses", required=True)
    neg.add_argument("--sequences", required=True)
    neg.add_argument("--calib")
    neg.add_argument("--count", type=int, required=True, help="pairs per sequence")
    neg.add_argument("--min-distance", type=float, default=50.0)
    neg.add_argument("--seed", type=int, default=0)
    for p in (kitti, nus, hel, rel, neg):
        p.add_argument("--out", required=True, help="pair-list JSON to write")
    return parser


def build_pairs(args: argparse.Namespace):
    """The pair list an argparse namespace of `cvsd-eval pairs` asks for."""
    if args.dataset == "kitti":
        from cvsd_model.datasets.pairs import icp_cache_path, kitti_pairs, refine_pair_list

        records = kitti_pairs(args.poses, _csv(args.sequences), args.calib,
                              scans_root=args.scans)
        if args.icp:
            records = refine_pair_list(records, args.icp, icp_cache_path(args.out))
        return records
    if args.dataset == "nuscenes":
        from cvsd_model.datasets.pairs import nuscenes_pairs

        return nuscenes_pairs(args.dataroot, args.version, args.split, args.split_file,
                              max_pairs=args.max_pairs, seed=args.seed)
    if args.dataset == "helipr":
        from cvsd_model.datasets.helipr import helipr_pairs

        return helipr_pairs(args.root, _csv(args.sequences), _csv(args.sensors),
                            pairs_per_sequence=args.pairs_per_sequence,
                            max_distance_m=args.max_distance)
    if args.dataset == "reloc":
        from cvsd_model.datasets.reloc import kitti_relocalization_pairs

        return kitti_relocalization_pairs(args.poses, _csv(args.sequences), args.calib,
                                          negatives_per_query=args.negatives_per_query,
                                          max_queries=args.max_queries, seed=args.seed)
    from cvsd_model.datasets.reloc import kitti_wrong_place_pairs

    return kitti_wrong_place_pairs(args.poses, _csv(args.sequences), args.count, args.calib,
                                   min_distance_m=args.min_distance, seed=args.seed)


def _pairs_main(argv: list[str]) -> str:
    from cvsd_model.datasets.pairs import write_pair_list

    args = _pairs_parser().parse_args(argv)
    records = build_pairs(args)
    path = write_pair_list(args.out, records)
    negatives = sum(1 for r in records if r.extra.get("negative"))
    return f"wrote {path}: {len(records)} pairs ({negatives} negatives)"


def _run_parser() -> argparse.ArgumentParser:
    from cvsd_model.eval.methods import method_names

    parser = argparse.ArgumentParser(prog="cvsd-eval", description=__doc__.splitlines()[0],
                                     epilog="Subcommands: `cvsd-eval pairs ...`, "
                                            "`cvsd-eval report ...` (see --help of each).")
    parser.add_argument("--benchmark", required=True,
                        help=f"{'|'.join(BENCHMARKS)} or a pair-list JSON")
    parser.add_argument("--method", required=True, choices=method_names())
    parser.add_argument("--root", required=True, help="dataset root of the list's scan paths")
    parser.add_argument("--pairs", help="pair list of a named benchmark (default: built)")
    parser.add_argument("--poses", help="KITTI poses folder (kitti, reloc; default ROOT/poses)")
    parser.add_argument("--checkpoint", help="checkpoint of the cvsd method")
    parser.add_argument("--config", help="partial registration YAML over the defaults")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one registration key (repeatable)")
    parser.add_argument("--cameras", choices=("kitti_odometry", "kitti_object"),
                        help="frame dataset under ROOT giving the cameras (dinov2-projection)")
    parser.add_argument("--teacher-model", help="DINOv2 id or directory (dinov2-projection)")
    parser.add_argument("--limit", type=int, help="only the first N pairs of the list")
    parser.add_argument("--out", default="eval_results", help="output folder")
    parser.add_argument("--name", help="file stem (default <benchmark>-<method>)")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def _records_for(args: argparse.Namespace):
    from cvsd_model.datasets.pairs import (KITTI_TEST_SEQUENCES, NUSCENES_TEST_SPLIT, kitti_pairs,
                                           nuscenes_pairs, read_pair_list)

    if args.pairs:
        return read_pair_list(args.pairs, allow_absolute=True)
    bench = args.benchmark
    if bench not in BENCHMARKS:
        return read_pair_list(bench, allow_absolute=True)
    poses = args.poses or str(Path(args.root) / "poses")
    if bench == "kitti":
        return kitti_pairs(poses, list(KITTI_TEST_SEQUENCES))
    if bench == "nuscenes":
        return nuscenes_pairs(args.root, split=NUSCENES_TEST_SPLIT, max_pairs=500, seed=0)
    if bench == "helipr":
        from cvsd_model.datasets.helipr import helipr_pairs

        return helipr_pairs(args.root)
    from cvsd_model.datasets.reloc import kitti_relocalization_pairs

    return kitti_relocalization_pairs(poses, negatives_per_query=1)


def _run_main(argv: list[str]) -> str:
    from cvsd_model.config import parse_overrides
    from cvsd_model.eval.benchmark import PairLoader, kitti_camera_lookup, run_benchmark
    from cvsd_model.eval.methods import make_method
    from cvsd_model.eval.tables import summarize, write_tables

    args = _run_parser().parse_args(argv)
    records = _records_for(args)
    options = {}
    if args.method == "dinov2-projection":
        from cvsd_model.teacher.dinov2 import TeacherConfig

        options["teacher"] = TeacherConfig(**({"model": args.teacher_model}
                                              if args.teacher_model else {}))
    method = make_method(args.method, config=args.config, checkpoint=args.checkpoint,
                         overrides=parse_overrides(args.set), **options)
    cameras = None
    if args.cameras:
        from cvsd_model.datasets import build_dataset

        cameras = kitti_camera_lookup(build_dataset(args.cameras, root=args.root))
    elif method.needs_cameras:
        raise ValueError(f"method {args.method} needs cameras: pass --cameras")
    bench = args.benchmark if args.benchmark in BENCHMARKS else Path(args.benchmark).stem
    name = args.name or f"{bench}-{args.method}"
    out = Path(args.out)
    results = run_benchmark(records, method, out / f"{name}.jsonl",
                            loader=PairLoader(args.root, cameras), limit=args.limit,
                            progress=not args.no_progress,
                            meta={"benchmark": bench, "root": str(args.root)})
    layout = "sensors" if bench == "helipr" else "single"
    summary = summarize(results, method=method.name, label=method.label, benchmark=bench)
    md, js = write_tables([summary], out, name, layout)
    from cvsd_model.eval.tables import markdown_table

    return markdown_table([summary], layout) + f"\n\nwrote {out / (name + '.jsonl')}, {md}, {js}"


def _report_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cvsd-eval report",
                                     description="tables, radar plot, overlays and failure "
                                                 "detection over results files")
    parser.add_argument("results", nargs="+", help="results JSONL files (cvsd-eval runs)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--name", default="report", help="file stem of the tables")
    parser.add_argument("--layout", choices=("single", "sensors"),
                        help="table layout (default: sensors when any sensor is helipr/*)")
    parser.add_argument("--radar", action="store_true",
                        help="radar plot of strict SR over benchmarks x sensors")
    parser.add_argument("--overlays", type=int, default=0, metavar="N",
                        help="overlay PNGs of the first N pairs of each run (needs --root)")
    parser.add_argument("--root", help="dataset root (overlays)")
    parser.add_argument("--pairs", help="the runs' pair list (overlays of reloc submaps)")
    parser.add_argument("--failure", action="store_true",
                        help="failure detection: AUROC and wrong-pose share, calibration / "
                             "report splits")
    parser.add_argument("--max-wrong-share", type=float, default=0.01,
                        help="failure detection: largest share of wrong poses accepted on the "
                             "calibration split when choosing min_confidence (default 0.01)")
    parser.add_argument("--split-by", choices=("key", "sequence"), default="key")
    return parser


def _report_main(argv: list[str]) -> str:
    from cvsd_model.eval.benchmark import read_results
    from cvsd_model.eval.tables import summarize_runs, write_tables

    args = _report_parser().parse_args(argv)
    runs = [read_results(path) for path in args.results]
    summaries = summarize_runs(runs)
    layout = args.layout or ("sensors" if any(k.startswith("helipr/") for s in summaries
                                              for k in s["sensors"]) else "single")
    out = Path(args.out)
    written = list(write_tables(summaries, out, args.name, layout))
    if args.radar:
        from cvsd_model.eval.plots import radar_plot

        written.append(radar_plot(summaries, out / f"{args.name}-radar.png"))
    if args.overlays:
        if not args.root:
            raise ValueError("--overlays needs --root")
        from cvsd_model.eval.plots import overlays_for_runs

        written.extend(overlays_for_runs(runs, args.root, out / "overlays", args.overlays,
                                         pairs=args.pairs))
    if args.failure:
        from cvsd_model.eval.failure import failure_report, write_failure_report

        report = failure_report(runs, max_wrong_share=args.max_wrong_share,
                                split_by=args.split_by)
        written.extend(write_failure_report(report, out, f"{args.name}-failure"))
    return "wrote " + ", ".join(str(p) for p in written)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from cvsd_model.config import ConfigError
    from cvsd_model.datasets.pairs import PairListError
    from cvsd_model.eval.benchmark import BenchmarkError

    try:
        if argv and argv[0] == "pairs":
            message = _pairs_main(argv[1:])
        elif argv and argv[0] == "report":
            message = _report_main(argv[1:])
        else:
            message = _run_main(argv)
    except (ConfigError, PairListError, BenchmarkError, ValueError, FileNotFoundError,
            ImportError) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        print(f"cvsd-eval: error: {text}", file=sys.stderr)
        return 2
    print(message)
    return 0


if __name__ == "__main__":
    sys.exit(main())
