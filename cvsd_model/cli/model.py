"""`cvsd-model`: inspect and create checkpoints of the CVSD network.

  cvsd-model inspect CKPT        what a checkpoint is: stage, training data, architecture,
                                 parameter count; loads it to check every tensor (--no-verify
                                 reads the header only)
  cvsd-model init DIR            write a randomly initialised (UNTRAINED) checkpoint, for
                                 testing the pipeline and for benchmarks; its descriptors mean
                                 nothing. --set backbone.enc_patch_size=[...] etc. changes the
                                 architecture (keys of the network config, see `inspect --json`).

Errors end with one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import json
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cvsd-model", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    inspect = sub.add_parser("inspect", help="describe a checkpoint")
    inspect.add_argument("checkpoint", help="checkpoint directory or .safetensors file")
    inspect.add_argument("--json", action="store_true", help="print config and metadata as JSON")
    inspect.add_argument("--no-verify", action="store_true", help="read the header only, do not load the weights")

    init = sub.add_parser("init", help="write an UNTRAINED randomly initialised checkpoint")
    init.add_argument("directory", help="checkpoint directory to create")
    init.add_argument("--seed", type=int, default=0, help="seed of the random initialisation (default 0)")
    init.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="network config override, e.g. --set backbone.enc_depths=[1,1,1,1,1] (repeatable)")
    init.add_argument("--force", action="store_true", help="replace an existing checkpoint")
    return parser


def _network_config(overrides: list[str]):
    import yaml

    from cvsd_model.network import NetworkConfig

    data = NetworkConfig().to_dict()
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        key, text = item.split("=", 1)
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"unknown network config key {key!r}")
            node = node[part]
        if parts[-1] not in node:
            raise ValueError(f"unknown network config key {key!r}")
        node[parts[-1]] = yaml.safe_load(text)
    return NetworkConfig.from_dict(data)


def _inspect(args) -> int:
    from cvsd_model.checkpoint import describe, load_checkpoint, read_checkpoint_info

    info = read_checkpoint_info(args.checkpoint)
    verified = False
    if not args.no_verify:
        _, info = load_checkpoint(args.checkpoint)
        verified = True
    if args.json:
        print(json.dumps({"path": str(info.path), "network": info.network.to_dict(), "metadata": info.metadata,
                          "num_parameters": info.num_parameters, "verified": verified}, indent=2))
        return 0
    print(describe(info))
    print("verified     " + ("all tensors match the config" if verified else "header only (--no-verify)"))
    return 0


def _init(args) -> int:
    import torch

    from cvsd_model.checkpoint import UNTRAINED_NOTE, save_checkpoint
    from cvsd_model.network import CvsdNetwork

    config = _network_config(args.set)
    torch.manual_seed(args.seed)
    network = CvsdNetwork(config)
    path = save_checkpoint(network, args.directory, stage="init", steps=0, data=[],
                           notes=f"{UNTRAINED_NOTE} Seed {args.seed}.", overwrite=args.force)
    count = sum(p.numel() for p in network.parameters())
    print(f"wrote UNTRAINED checkpoint {path} ({count:,} parameters, random weights, seed {args.seed})")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _inspect(args) if args.command == "inspect" else _init(args)
    except (ValueError, FileExistsError, OSError) as exc:
        print(f"cvsd-model: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
