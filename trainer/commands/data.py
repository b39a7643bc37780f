"""`preflow data generate`: an OGBench play dataset from the scripted oracles (OGBench's format and size).

    preflow data generate --domain cube-single --episodes 100 --out data/cube-single
    preflow data generate --domain cube-double --episodes 1000 --seed 0 --out data/cube-double-1000

One seed gives one dataset on any x86-64 CPU with AVX2 (numpy's kernels capped there; docs/ogbench-data.md): the
printed `content_sha256` says whether two machines' files hold the same arrays.
"""
from __future__ import annotations

import json

from trainer.data.generate import content_digest, generate_play_dataset, generation_simd
from trainer.envs import GENERATABLE

# What `preflow data` does, by name. A word, not a nested subparser, so the arguments every command gets
# (`--json`, trainer/command_runner.py) sit on this parser and may follow `generate`.
ACTIONS = ("generate",)


def add_arguments(p) -> None:
    p.add_argument("action", choices=ACTIONS, help="generate: an OGBench play dataset with the scripted oracles")
    p.add_argument("--domain", default="cube-single", choices=GENERATABLE)
    p.add_argument("--episodes", type=int, default=100, help="training episodes (val gets episodes//10 more)")
    p.add_argument("--out", default="data", help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episode-steps", type=int, default=1001)


def run(args) -> dict:
    return {"generate": generate}[args.action](args)


def generate(args) -> dict:
    train_path, val_path = generate_play_dataset(args.domain, args.episodes, args.out, seed=args.seed,
                                                 episode_steps=args.episode_steps)
    result = {"train": str(train_path), "val": str(val_path), "episodes": args.episodes, "seed": args.seed,
              "content_sha256": {"train": content_digest(train_path), "val": content_digest(val_path)},
              "generated_with": generation_simd()}
    print(json.dumps(result, indent=2))
    return result
