"""`cvsd-train STAGE --config FILE`: train the CVSD-Reg student (a thin shell over the Trainer).

    cvsd-train stage1 --config config/train/stage1.yaml [--config config/train/tiny.yaml]
                      [--set steps=1000] [--output runs/stage1] [--resume]
    cvsd-train stage2 --config config/train/stage2.yaml [--config config/train/stage2_relocalization.yaml]
                      [--init RUN/checkpoints/step_N]
    torchrun --nproc_per_node 4 -m cvsd_model.cli.train stage1 --config ...    (DDP)
    cvsd-train cache-teacher --config config/train/stage1.yaml --set teacher.cache_dir=DIR
                      (the teacher maps of every Stage-1 training frame, ahead of training;
                      sharded over ranks under torchrun, resumable: cvsd_model.train.teacher_cache)

`--config` may be given several times: later files are partial overrides of earlier ones.
Without --config the stage's own file (config/train/<stage>.yaml, the paper's values) is used.
The run directory receives config.yaml, runs.jsonl (command, commit, precision), metrics.csv,
tensorboard/, state/ (resume) and checkpoints/step_N/ (load with `--backend cvsd`).
A configuration or data problem ends with one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cvsd-train", description=__doc__.splitlines()[0])
    parser.add_argument("stage", choices=["stage1", "stage2", "cache-teacher"],
                        help="which training stage to run, or cache-teacher: fill Stage 1's teacher.cache_dir")
    parser.add_argument("--config", action="append", default=[], metavar="FILE",
                        help="training YAML (repeatable: later files override earlier ones)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one key, e.g. --set steps=1000 (repeatable)")
    parser.add_argument("--output", help="run directory (default: output_dir of the config)")
    parser.add_argument("--init", metavar="CKPT", help="stage2: start from this Stage-1 checkpoint (sets init)")
    parser.add_argument("--resume", action="store_true", help="continue the run in the run directory from its state/")
    parser.add_argument("--overwrite", action="store_true", help="start again in a run directory that holds a run")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from cvsd_model.checkpoint import CheckpointError
    from cvsd_model.config import ConfigError, parse_overrides
    from cvsd_model.teacher.dinov2 import TeacherError
    from cvsd_model.train.config import load_train_config, stage_config_path
    from cvsd_model.train.state import TrainingStateError
    from cvsd_model.train.trainer import Trainer

    try:
        # cache-teacher reads Stage 1's config (its sources and teacher).
        files = args.config or [stage_config_path("stage1" if args.stage == "cache-teacher" else args.stage)]
        overrides = parse_overrides(args.set)
        if args.init:
            if args.stage != "stage2":
                raise ConfigError("--init is for stage2 (Stage 1 starts from scratch)")
            overrides["init"] = args.init
        if args.stage == "cache-teacher":
            if args.init or args.resume or args.output:
                raise ConfigError("cache-teacher writes teacher.cache_dir; --init, --resume and --output are "
                                  "for training")
            return _cache_teacher(load_train_config(files[0], *files[1:], **overrides), files[0],
                                  progress=not args.no_progress)
        config = load_train_config(files[0], *files[1:], **overrides)
        if config.stage != args.stage:
            raise ConfigError(f"{files[0]} configures {config.stage}, not {args.stage}")
        run_dir = Path(args.output or config.output_dir)
        if args.resume and not (run_dir / "state").is_dir():
            raise TrainingStateError(f"--resume: no training state in {run_dir / 'state'}")
        if args.stage == "stage1":
            from cvsd_model.train.stage1 import Stage1Task

            task = Stage1Task(config)
        else:
            from cvsd_model.train.stage2 import Stage2Task

            task = Stage2Task(config)
        trainer = Trainer(config, task, run_dir, resume=args.resume, progress=not args.no_progress,
                          overwrite=args.overwrite)
        history = trainer.fit()
    except (ConfigError, TrainingStateError, TeacherError, CheckpointError, ValueError, FileNotFoundError) as exc:
        message = str(exc).strip()
        if "DataLoader worker" in message:  # the worker's traceback follows; its last line says what
            message = message.splitlines()[-1]
        print(f"cvsd-train: error: {message}", file=sys.stderr)
        return 2
    if history:
        last = history[-1]
        terms = ", ".join(f"{k} {v:.4f}" for k, v in sorted(last.items())
                          if k not in ("step", "lr") and not k.endswith("seconds"))
        print(f"step {int(last['step'])}: {terms}")
    print(f"run directory: {run_dir}")
    return 0


def _cache_teacher(config, file, progress: bool) -> int:
    import os

    from cvsd_model.config import ConfigError
    from cvsd_model.train.stage1 import Stage1Task
    from cvsd_model.train.teacher_cache import fill_teacher_cache

    if config.stage != "stage1":
        raise ConfigError(f"{file} configures {config.stage}: cache-teacher reads a stage1 config")
    if not config.teacher.cache_dir:
        raise ConfigError("cache-teacher needs teacher.cache_dir (e.g. --set teacher.cache_dir=DIR)")
    task = Stage1Task(config)
    report = fill_teacher_cache(task.teacher, task.frames, rank=int(os.environ.get("RANK", "0")),
                                world_size=int(os.environ.get("WORLD_SIZE", "1")),
                                num_workers=config.data.num_workers, prefetch_factor=config.data.prefetch_factor,
                                progress=progress)
    print(f"cache-teacher rank {report.rank}/{report.world_size}: {len(report.frames)} frames, "
          f"{report.images} images: {report.computed} computed, {report.skipped} already cached "
          f"({report.seconds:.1f} s) -> {report.folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
