"""`preflow eval`: success rate of a checkpoint (default: the embedded policy) on its task, with a 95% CI.

    preflow eval                     # the embedded default policy on its own task, 100 episodes (test seeds 0+)
    preflow eval --checkpoint runs/preflow/checkpoint --episodes 50 --seed 0 --json out.json
    preflow eval --list-policies     # the shipped policies, loadable by name everywhere
    preflow eval --inference-delay 2 --execution rtc   # acting while thinking (docs/realtime.md)
"""
from __future__ import annotations

from trainer.config import AgentConfig
from trainer.device import Compute, add_device_argument
from trainer.errors import ConfigError
from trainer.execution import STRATEGIES, evaluate_delayed
from trainer.field_help import add_field_argument


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", default=None,
                   help="a shipped policy's name (see --list-policies) or a checkpoint directory "
                        "(default: the embedded policy)")
    p.add_argument("--list-policies", action="store_true", help="print the shipped policies' names, one a line")
    p.add_argument("--env", default=None, help="env (default: the checkpoint's own task)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    checkpoints = "default: the checkpoint's"
    add_field_argument(p, AgentConfig, "num_proposals", "--num-proposals", "-K", metavar="K", unset=checkpoints)
    add_field_argument(p, AgentConfig, "delta", unset=f"for FEdit it sets edit_scale; {checkpoints}")
    add_field_argument(p, AgentConfig, "action_noise", unset=checkpoints)
    add_field_argument(p, AgentConfig, "selection", unset=checkpoints)
    add_field_argument(p, AgentConfig, "precision", unset="default fp32, whatever trained the weights")
    p.add_argument("--inference-delay", type=int, default=None, metavar="D",
                   help="control steps between an observation and the first tick its chunk can run "
                        "(trainer/execution.py: a virtual clock, no waiting); default: lockstep")
    p.add_argument("--execution", default=None, choices=STRATEGIES,
                   help="how chunks overlap under delay: hold (ask when done, stand still d steps), naive "
                        "(ask d steps early; the new chunk replaces the old), replace (as naive, the new chunk "
                        "inpainting the d actions that run meanwhile) or rtc (real-time chunking's guided "
                        "inpainting of them); default hold")
    add_device_argument(p, batch=True)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> dict:
    # Imported here, not above: `preflow eval --help` builds this parser and stays torch-free (tests/test_cli.py).
    from trainer.checkpoint import SHIPPED_POLICIES
    from trainer.evaluation import evaluate
    from trainer.policy import Policy

    if args.list_policies:
        print("\n".join(SHIPPED_POLICIES))
        return {"policies": list(SHIPPED_POLICIES)}
    compute = Compute.from_args(args)
    policy = Policy.load(args.checkpoint, compute.device, num_proposals=args.num_proposals, delta=args.delta,
                         selection=args.selection, precision=args.precision, action_noise=args.action_noise)
    if args.inference_delay is not None or args.execution is not None:
        if compute.batch > 1:
            raise ConfigError("--batch steps lockstep episodes side by side; --inference-delay/--execution run "
                              "one episode at a time on their virtual clock")
        return _eval_delayed(policy, args)
    result = evaluate(policy, args.env or policy.env, args.episodes, args.seed, progress=not args.no_progress,
                      batch=compute.batch)
    lo, hi = result.success_ci95
    print(f"{result.env}: success {result.success_rate:.3f} (95% CI {lo:.3f}-{hi:.3f}) over {result.episodes} "
          f"episodes, mean length {result.mean_episode_length:.1f}")
    return result.as_dict()


def _eval_delayed(policy, args) -> dict:
    r = evaluate_delayed(policy, args.env or policy.env, args.episodes, args.seed, args.inference_delay or 0,
                         args.execution or "hold", progress=not args.no_progress)
    lo, hi = r.success_ci95
    ratio = r.mean_switch_jump / r.mean_inner_delta if r.mean_inner_delta > 0 else float("nan")
    print(f"{r.env} (inference delay {r.inference_delay} steps, {r.execution}): success {r.success_rate:.3f} "
          f"(95% CI {lo:.3f}-{hi:.3f}) over {r.episodes} episodes, mean length {r.mean_episode_length:.1f}; "
          f"jump at chunk switches {r.mean_switch_jump:.3f} vs {r.mean_inner_delta:.3f} inside chunks "
          f"({ratio:.2f}x), holding {100 * r.hold_fraction:.0f}% of steps")
    return r.as_dict()
