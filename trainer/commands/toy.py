"""`preflow toy`: the three-peak bandit of App. toy-edit-family, one method (flow / Gaussian / QAM).

    preflow toy --method flow|gaussian|qam --steps 2000 --seed 0 --out runs/toy/flow
"""
from __future__ import annotations

from trainer.device import add_device_argument
from trainer.studies.toy import run_toy, toy_config


def add_arguments(p) -> None:
    p.add_argument("--method", default="flow", choices=["flow", "gaussian", "qam"])
    p.add_argument("--steps", type=int, default=None, help="gradient steps (default 2000; --paper: 100000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output directory (default runs/toy/<method>)")
    p.add_argument("--batch-size", type=int, default=None, help="default per method; --paper: 4096 / 32768 / 4096")
    p.add_argument("--eval-samples", type=int, default=None, help="final KL samples, saved (default 10000)")
    p.add_argument("--paper", action="store_true", help="the paper's budget: 100K steps, its batch sizes, "
                                                        "100K KL samples (1-4 days per method on one CPU core)")
    add_device_argument(p, default="cpu")  # the toy's networks are small: a GPU only pays at --paper's batches


def run(args) -> dict:
    cfg = toy_config(args.method, paper=args.paper, seed=args.seed, steps=args.steps, batch_size=args.batch_size,
                     eval_samples=args.eval_samples, device=args.device)
    result = run_toy(cfg, args.out or f"runs/toy/{args.method}")
    print(f"toy {result['method']}: KL(q||q*) {result['final_kl']:.3f} after {result['steps']} steps; near modes "
          f"{', '.join(f'{f:.2f}' for f in result['mode_fractions'])}; {result['wall_s']:.0f} s -> {result['out']}")
    return result
