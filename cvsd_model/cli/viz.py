"""`cvsd-viz pca`: the paper's PCA feature colouring of Stage-1 distillation as a PNG;
`cvsd-viz curves`: a training run's loss curves as a PNG.

    cvsd-viz curves runs/stage2 [--terms total,pose,rte] [--window 20] --out curves.png

    cvsd-viz pca --checkpoint runs/stage1/checkpoints/step_0100000 \\
                 --frame-dataset kitti_object --frame-arg root=data/kitti_object --index 0 \\
                 [--camera 0|NAME] [--teacher-config FILE ...] [--random-baseline] --out pca.png

Panels (cvsd_model.eval.viz): (A) the teacher map over the image, (B) the teacher features
lifted onto the LiDAR points of that camera, (C) with --random-baseline a randomly initialised
student of the checkpoint's architecture, (D) the checkpoint's student; one PCA basis for all.

The checkpoint must be a Stage-1 one (it needs stage1_projector.safetensors beside
model.safetensors). The teacher is built from the `teacher` section of the training YAML(s)
given with --teacher-config, layered over the stage-1 defaults (config/train/stage1.yaml;
repeatable: later files override earlier ones, e.g. `--teacher-config config/train/tiny.yaml`
for the random-weight test teacher). It must be the teacher the checkpoint was distilled from;
a different fingerprint is reported as a warning. --frame-arg values are read as YAML (quote
strings that look like numbers: --frame-arg 'sequences=["00"]').

Errors (missing checkpoint, no projector, projector / teacher mismatch, frame without cameras,
bad arguments) end with one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cvsd-viz", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    pca = sub.add_parser("pca", help="PCA feature colouring of a Stage-1 checkpoint on one frame")
    pca.add_argument("--checkpoint", required=True, help="Stage-1 checkpoint directory")
    pca.add_argument("--frame-dataset", required=True, metavar="NAME",
                     help="frame dataset name (kitti_object, kitti_odometry, calib_pkl, nuscenes)")
    pca.add_argument("--frame-arg", action="append", default=[], metavar="KEY=VALUE",
                     help="keyword argument of the dataset, YAML value, e.g. root=data/kitti_object (repeatable)")
    pca.add_argument("--index", type=int, default=0, help="frame index in the dataset (default 0)")
    pca.add_argument("--camera", default="0", help="camera of the frame: index or name (default 0)")
    pca.add_argument("--teacher-config", action="append", default=[], metavar="FILE",
                     help="training YAML whose teacher section is used, over config/train/stage1.yaml (repeatable)")
    pca.add_argument("--random-baseline", action="store_true",
                     help="add panel (C): a randomly initialised student of the same architecture")
    pca.add_argument("--seed", type=int, default=0, help="seed of the random baseline (default 0)")
    pca.add_argument("--max-points", type=int, default=0, help="point budget of the frame, 0 = all (default)")
    pca.add_argument("--max-range", type=float, default=0.0, help="drop points beyond this range in m, 0 = keep")
    pca.add_argument("--device", default="auto", help="auto (cuda if available), cpu or cuda[:N]")
    pca.add_argument("--dpi", type=float, default=150.0, help="PNG resolution (default 150)")
    pca.add_argument("--out", required=True, metavar="FILE.png", help="PNG to write")
    curves = sub.add_parser("curves", help="loss curves of a training run (its metrics.csv)")
    curves.add_argument("run", help="run directory (cvsd-train --output)")
    curves.add_argument("--terms", default="", help="comma-separated metrics.csv columns (default: every logged term)")
    curves.add_argument("--window", type=int, default=20, help="moving average over this many logged rows (default 20)")
    curves.add_argument("--out", required=True, metavar="FILE.png", help="PNG to write")
    return parser


def _curves(args: argparse.Namespace) -> str:
    from cvsd_model.eval.plots import training_curves_png

    terms = [t.strip() for t in args.terms.split(",") if t.strip()] or None
    last = training_curves_png(args.run, args.out, terms=terms, window=args.window)
    return f"wrote {args.out}: " + ", ".join(f"{k} {v:.4g}" for k, v in last.items())


def _pca(args: argparse.Namespace) -> str:
    import torch

    from cvsd_model.checkpoint import load_checkpoint
    from cvsd_model.config import parse_overrides
    from cvsd_model.datasets import PointBudget, build_dataset
    from cvsd_model.eval.viz import VizError, checkpoint_label, load_projector, save_pca_png
    from cvsd_model.network import CvsdNetwork
    from cvsd_model.teacher.dinov2 import DinoV2Teacher
    from cvsd_model.train.config import load_train_config, stage_config_path

    if not str(args.out).lower().endswith(".png"):
        raise VizError(f"--out must name a .png file, got {args.out}")
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    network, info = load_checkpoint(args.checkpoint, device=device)
    projector = load_projector(args.checkpoint)
    if projector.weight.shape[0] != info.network.descriptor_dim:
        raise VizError(f"{projector.path}: W_proj maps to {projector.weight.shape[0]}-d, the checkpoint's "
                       f"descriptors are {info.network.descriptor_dim}-d")
    config = load_train_config(stage_config_path("stage1"), *args.teacher_config)
    teacher = DinoV2Teacher(config.teacher.build(device))
    if projector.weight.shape[1] != teacher.feature_dim:
        raise VizError(f"{projector.path}: W_proj takes {projector.weight.shape[1]}-d teacher features, the "
                       f"configured teacher ({teacher.label}) gives {teacher.feature_dim}-d; pass the "
                       "--teacher-config the checkpoint was trained with")
    note = ""
    if projector.teacher_fingerprint and projector.teacher_fingerprint != teacher.fingerprint:
        note = (f"WARNING: the projector was trained with teacher {projector.teacher_label} "
                f"(fingerprint {projector.teacher_fingerprint}), not this one ({teacher.fingerprint})")
        print(f"cvsd-viz: warning: {note[len('WARNING: '):]}", file=sys.stderr)

    frame_args = parse_overrides(args.frame_arg)
    if "budget" in frame_args:
        raise VizError("--frame-arg budget=... is not accepted; use --max-points / --max-range")
    if args.max_points or args.max_range:
        frame_args["budget"] = PointBudget(args.max_points, args.max_range)
    try:
        dataset = build_dataset(args.frame_dataset, **frame_args)
    except TypeError as exc:  # a keyword the reader does not take
        raise VizError(f"--frame-dataset {args.frame_dataset}: {exc}") from exc
    frame = dataset[args.index]

    random_network = None
    if args.random_baseline:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(args.seed)
            random_network = CvsdNetwork(info.network).to(device).eval()
    panels = save_pca_png(args.out, frame, teacher, network, projector.weight, camera=args.camera,
                          random_network=random_network, student_label=checkpoint_label(info),
                          random_label=f"same architecture, seed {args.seed}", note=note, dpi=args.dpi)
    return (f"wrote {args.out}: frame {frame.name}, camera {panels.camera_name}, "
            f"{len(panels.point_index)} visible points")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from cvsd_model.config import ConfigError
    from cvsd_model.teacher.dinov2 import TeacherError

    try:
        message = _curves(args) if args.command == "curves" else _pca(args)
    except (ConfigError, TeacherError, ValueError, FileNotFoundError, IndexError) as exc:
        # CheckpointError and VizError are ValueErrors.
        text = " ".join(str(exc).split()) or type(exc).__name__
        print(f"cvsd-viz: error: {text}", file=sys.stderr)
        return 2
    print(message)
    return 0


if __name__ == "__main__":
    sys.exit(main())
