"""`preflow finetune`: fine-tune a checkpoint on recorded episode bags, alone or in union with its dataset.

    preflow finetune --checkpoint cube-single-task1 --bags bags/run1 --steps 2000 --out runs/ft1
    preflow finetune --checkpoint runs/cs1/checkpoint --bags bags/run1,bags/run2 \\
        --dataset-path data/cube-single/cube-single-play-v0.npz --bags-share 0.5 --out runs/ft2
    preflow finetune ... --resume                     # a killed fine-tune continues from <out>/checkpoint

The bags become chunk transitions from the actions actually executed (`preflow_ros.bags.transitions`, which
checks each bag against the checkpoint: task, sizes, family); the trainer gets them as one more sampler
(`trainer.train.TrainingData`) and knows nothing of bags. Every bag used is recorded by sha256 in
`<out>/bags.json` and in the new checkpoint's `provenance`. Any config field can be overridden as in
`preflow train` (`--agent.lr 1e-4`).
"""
from __future__ import annotations

import json
from dataclasses import MISSING, dataclass
from pathlib import Path

from preflow_ros.bags.transitions import FAMILY_KEYS, Expectation, load_bag_transitions
from trainer.checkpoint import read_config
from trainer.data.episodes import DecisionBuffer, UnionSampler
from trainer.errors import ConfigError
from trainer.field_help import add_field_argument, described
from trainer.run_config import add_train_arguments, config_from_args
from trainer.train import TrainingData, dataset_training_data, train

ACCEPTS_OVERRIDES = True  # `--agent.x V` as for `preflow train`


@dataclass
class BagOptions:
    """Which recorded episodes a fine-tune uses, and how much of each batch they make (`--bags-*`)."""

    paths: str = described(MISSING, "episode bags: directories or .mcap files, comma-separated")
    include_incomplete: bool = described(False, "also use crashed episodes (.incomplete.mcap, .mcap.partial)")
    skip_bad: bool = described(False, "skip unusable bags (listed in bags.json) instead of stopping")
    any_checkpoint: bool = described(False, "keep episodes recorded by a checkpoint of another family (method, "
                                            "sizes, horizon)")
    share: float | None = described(None, "with --dataset-path: fraction of each batch from the bags (0.5: RLPD's "
                                          "symmetric sampling)")


def add_bag_arguments(p) -> None:
    """`--bags`, `--bags-incomplete`, ... for the commands that fine-tune on bags (`finetune`, `improve`)."""
    add_field_argument(p, BagOptions, "paths", "--bags", required=True, unset=None)
    for name, flag in (("include_incomplete", "--bags-incomplete"), ("skip_bad", "--bags-skip-bad"),
                       ("any_checkpoint", "--bags-any-checkpoint")):
        add_field_argument(p, BagOptions, name, flag, action="store_true", default=False, unset=None)
    add_field_argument(p, BagOptions, "share", "--bags-share", type=float, unset="default: uniform over both")


def bag_training_data(cfg, bags: BagOptions):
    """The recorded episodes as chunk transitions, in union with the offline dataset when the config names
    one (the online phase's rule). Writes `<out>/bags.json` once the bags have been read."""
    ckpt = read_config(cfg.init_checkpoint)
    expect = Expectation(cfg.env, ckpt["obs_dim"], ckpt["action_dim"], {k: ckpt[k] for k in FAMILY_KEYS},
                         bags.any_checkpoint)
    arrays, report = load_bag_transitions(bags.paths, expect, cfg.agent.horizon, cfg.agent.discount,
                                          bags.include_incomplete, bags.skip_bad)
    offline = dataset_training_data(cfg) if cfg.dataset_path else None
    recorded = DecisionBuffer(arrays, cfg.device)   # cfg.device is resolved by then (trainer/train.py)
    provenance = {"bags": {"paths": bags.paths.split(","), "content_sha256": report.content_hash,
                           "transitions": report.transitions, "used": report.used, "skipped": report.skipped},
                  "init_checkpoint": cfg.init_checkpoint}
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    (Path(cfg.out) / "bags.json").write_text(json.dumps(provenance, indent=2))
    replay = UnionSampler(offline.replay if offline else None, recorded, bags.share)
    dataset_id = "+".join(x for x in (offline.dataset_id if offline else None,
                                      f"bags-{report.content_hash[:12]}:{report.transitions}") if x)
    return TrainingData(replay, offline.val if offline else recorded, ckpt["obs_dim"], ckpt["action_dim"],
                        offline.offline_size if offline else replay.size, dataset_id, provenance)


def finetune(cfg, bags: BagOptions, resume: bool = False, progress: bool = True) -> dict:
    """Train `cfg` (a config with `init_checkpoint`, e.g. `trainer.run_config.train_config(checkpoint=...)`) on
    the bags; returns the run summary."""
    if not cfg.init_checkpoint:
        raise ConfigError("preflow finetune needs --checkpoint: the policy to start from (the one that "
                          "recorded the bags, or another of its family)")
    if cfg.online_steps:
        raise ConfigError("preflow finetune trains offline on recorded episodes; it does not take --online-steps")
    return train(cfg, resume=resume, progress=progress, data_source=lambda c: bag_training_data(c, bags))


def add_arguments(p) -> None:
    add_train_arguments(p)
    p.add_argument("--checkpoint", default=None, help="the checkpoint to fine-tune (a shipped policy's name or a "
                                                      "directory); required")
    add_bag_arguments(p)

def run(args) -> dict:
    if args.bags_share is not None and not 0 < args.bags_share < 1:
        raise ConfigError(f"--bags-share must be in (0, 1), got {args.bags_share}")
    bags = BagOptions(args.bags, args.bags_incomplete, args.bags_skip_bad, args.bags_any_checkpoint, args.bags_share)
    summary = finetune(config_from_args(args, args.overrides), bags, args.resume, not args.no_progress)
    print(json.dumps(summary, indent=2))
    return summary
