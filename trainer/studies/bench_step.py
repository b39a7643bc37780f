"""Time one full PReFlow training update on synthetic data of a given shape (no env, no dataset).

    python -m trainer.studies.bench_step --obs-dim 37 --action-dim 5 --horizon 5 --batch 256 --hidden 512,512,512,512 \
        --critics 10 --flow-steps 10 --threads 2

Protocol (paper App. timing): 5 warm-up calls, then the median of 30 timed calls.
"""
from __future__ import annotations

import json
import statistics
import sys
import time

import torch

from trainer.agents import make_agent
from trainer.command_runner import standalone
from trainer.config import AgentConfig
from trainer.machine import machine_info
from trainer.update import make_optimizer, update_step


def synthetic_batch(obs_dim: int, chunk_dim: int, batch: int) -> dict[str, torch.Tensor]:
    return {"observations": torch.randn(batch, obs_dim), "actions": torch.rand(batch, chunk_dim) * 2 - 1,
            "rewards": -torch.rand(batch), "masks": torch.ones(batch), "valid": torch.ones(batch),
            "next_observations": torch.randn(batch, obs_dim)}


def time_update(obs_dim: int, action_dim: int, cfg: AgentConfig, batch: int, warmup: int = 5,
                calls: int = 30) -> dict:
    agent = make_agent(obs_dim, action_dim, cfg)
    opt = make_optimizer(agent)
    data = synthetic_batch(obs_dim, action_dim * cfg.horizon, batch)
    for _ in range(warmup):
        update_step(agent, opt, data)
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        update_step(agent, opt, data)
        times.append(time.perf_counter() - t0)
    return {"median_ms": 1000 * statistics.median(times), "min_ms": 1000 * min(times), "calls": calls}


def add_arguments(p) -> None:
    p.add_argument("--obs-dim", type=int, default=37)
    p.add_argument("--action-dim", type=int, default=5)
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--hidden", default="512,512,512,512")
    p.add_argument("--critics", type=int, default=10)
    p.add_argument("--flow-steps", type=int, default=10)
    p.add_argument("--refinement", default="flow")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--calls", type=int, default=30)


def run(args) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = AgentConfig(hidden=tuple(int(h) for h in args.hidden.split(",")), num_critics=args.critics,
                      flow_steps=args.flow_steps, horizon=args.horizon, refinement=args.refinement)
    result = time_update(args.obs_dim, args.action_dim, cfg, args.batch, calls=args.calls)
    print(json.dumps({**vars(args), **result, "torch_threads": torch.get_num_threads(),
                      "machine": machine_info()}))


main = standalone("trainer.studies.bench_step")


if __name__ == "__main__":
    sys.exit(main())
