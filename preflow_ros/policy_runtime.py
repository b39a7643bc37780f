"""What the policy node does, without ROS plumbing: validate an observation message, run the
trainer's `Policy.decide` under the execution strategy, bound the chunk by the motion limits, build the
chunk and trace messages, build hold chunks, reseed per episode, time itself.

Action generation itself is `trainer.policy.Policy` (the single implementation) and the strategies are
`trainer.execution`'s; this module only adapts messages to them, so ROS evaluation and in-process evaluation
make the same decisions. It is also what replay runs (preflow_ros/replay.py): the recorded parameters go
through `load_policy` and `PolicyRuntime.from_params`, the recorded events, observations and holds through
`on_event`, `decide` and `hold`, so a bag is re-run by the code that made it.
"""
from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from preflow_ros.interface import conversions, topics
from preflow_ros.interface.conversions import DEFAULT_DT_NS  # until a start event gives the env's own
from preflow_ros.interface.labels import action_labels, observation_labels
from preflow_ros.safety import LimitCounts, MotionLimits, limits_for
from trainer.execution import Strategy, TimedChunk, action_before, execution_strategy, hold_chunk, scheduled_actions

# Observations are positions, angles and velocities of order 1 (OGBench); any entry beyond this is not a
# physical state, and values near the float32 limit overflow inside the networks. Rejected as out_of_range.
OBS_ABS_LIMIT = 1e6


class NonFiniteDecision(conversions.MessageRejected):
    """The networks returned NaN/inf for a finite observation: nothing is published for it."""

    def __init__(self, detail: str):
        super().__init__("non_finite_decision", detail)

    @property
    def counter(self) -> str:
        return "non_finite_decisions"


class LatencyStats:
    """Per-chunk latency samples (ns) over a sliding window; percentiles in ms."""

    def __init__(self, window: int = 100_000):
        self.samples: deque[int] = deque(maxlen=window)
        self.total = 0

    def add(self, ns: int) -> None:
        self.samples.append(int(ns))
        self.total += 1

    def summary(self) -> dict:
        if not self.samples:
            return {"count": 0}
        ms = np.asarray(self.samples, dtype=np.float64) / 1e6
        return {"count": self.total, "p50_ms": round(float(np.percentile(ms, 50)), 3),
                "p99_ms": round(float(np.percentile(ms, 99)), 3), "max_ms": round(float(ms.max()), 3)}


@dataclass
class Answer:
    stamp_ns: int
    obs: np.ndarray
    chunk: object                                  # trajectory_msgs/JointTrajectory
    trace: dict = field(default_factory=dict)      # topic -> Float32MultiArray
    decision: object = None                        # trainer.policy.Decision
    repeated: bool = False                         # the same observation again: same chunk, no new decision
    sent: np.ndarray | None = None                 # (h, A) the chunk's actions after the motion limits
    limited: LimitCounts = field(default_factory=LimitCounts)
    committed: np.ndarray | None = None            # (d, A) the prefix it was told (a strategy that commits)


def selected_label(selected: int) -> str:
    """The q_values dim label; it carries the chosen proposal, which the three arrays alone do not."""
    return topics.selected_label(selected)


def trace_messages(decision, sent: np.ndarray | None = None, committed: np.ndarray | None = None) -> dict:
    """The trace topics; `policy/limits` (what the motion limits moved, sent - refined) only when they did,
    `policy/committed` only for a decision told a committed prefix."""
    trace = {topics.PROPOSALS: conversions.multiarray_msg(decision.proposals, ["proposal", "step", "action"]),
             topics.Q_VALUES: conversions.multiarray_msg(decision.q_values, [selected_label(decision.selected)]),
             topics.REFINEMENT: conversions.multiarray_msg(decision.refinement, ["step", "action"])}
    if sent is not None and not np.array_equal(sent, decision.chunk):
        trace[topics.LIMITS] = conversions.multiarray_msg(sent - decision.chunk, ["step", "action"])
    if committed is not None:
        trace[topics.COMMITTED] = conversions.multiarray_msg(committed, ["step", "action"])
    return trace


def load_policy(params, path=None, device: str | None = None, num_proposals: int | None = None):
    """The `trainer.policy.Policy` the node's parameters name, with their overrides (K, delta, selection,
    precision); replay passes the checkpoint it found, its own device and the K the bag shows."""
    from trainer.policy import Policy

    return Policy.load(path or params.checkpoint or None, device=device or params.device,
                       num_proposals=num_proposals or params.num_proposals or None,
                       selection=params.selection or None, delta=params.delta if params.delta >= 0 else None,
                       precision=params.precision)


class PolicyRuntime:
    """`execution` (a `trainer.execution.Strategy` or its name): `naive` answers an observation as it is;
    `replace` and `rtc` start the chunk with the actions that run while it is computed (this node's previous
    chunk at the next d ticks, the zero action where it has none) and continue them. d is `inference_delay`
    control steps, or, when that is negative, this node's p99 decision latency rounded up to steps."""

    def __init__(self, policy, seed: int = 0, strict_labels: bool = False, warn: Callable[[str], None] = print,
                 execution: str | Strategy = "naive", inference_delay: int = -1, limits: MotionLimits | None = None):
        self.policy, self.seed, self.strict_labels, self.warn = policy, seed, strict_labels, warn
        self.strategy = execution if isinstance(execution, Strategy) else execution_strategy(execution)
        self.inference_delay = inference_delay
        low, high = policy.config["action_low"], policy.config["action_high"]
        self.limits = limits or MotionLimits.build(policy.action_dim, low, high)
        self.expected_labels = observation_labels(policy.env, policy.obs_dim)
        self.joint_names = action_labels(policy.env, policy.action_dim)
        self.dt_ns = DEFAULT_DT_NS
        self.counts: Counter = Counter()
        self.latency = LatencyStats()
        self.episode: dict | None = None
        self.last: Answer | None = None       # the last decision
        self.sent: TimedChunk | None = None   # the last chunk sent (a decision or a hold): what runs now
        # observation stamps answered since the last event (bounded: a robot without events never clears it)
        self.answered_since_event: deque[int] = deque(maxlen=4096)
        self.last_start_ns: int | None = None  # stamp of the last start event
        self.labels_warned = False
        policy.decide(np.zeros(policy.obs_dim, dtype=np.float32))  # warm-up: the first torch call is slow
        policy.reset(seed)  # without episode events (a real robot) the node's seed parameter rules

    @classmethod
    def from_params(cls, policy, params, warn: Callable[[str], None] = print,
                    execution: Strategy | None = None) -> "PolicyRuntime":
        """The runtime the node's parameters make (`preflow_ros.policy_params`); `execution` overrides the
        strategy the `execution` parameter names (replay: the one a bag recorded)."""
        return cls(policy, params.seed, params.strict_labels, warn, execution or params.execution,
                   params.inference_delay, limits_for(policy, vars(params)))

    @property
    def execution(self) -> str:
        return self.strategy.name

    # ---- episodes ----
    def on_event(self, msg) -> dict:
        """Parse an episode event; a start reseeds the policy so its noise matches in-process evaluation."""
        event = conversions.event_from_msg(msg)  # every field validated (type, finiteness, range)
        if event["event"] == "start":
            self.policy.reset(event["seed"])
            self.episode, self.last, self.sent = event, None, None
            self.dt_ns = event.get("dt_ns", self.dt_ns)
            self.counts["episodes"] += 1
            start = event.get("stamp_ns")
            # A start not after the previous one is a new sim clock (a restarted bridge): what was answered
            # before it belongs to the old clock. Otherwise an observation of this episode (stamp >= its
            # start) answered since the previous event was answered with the wrong seed.
            new_clock = start is not None and self.last_start_ns is not None and start <= self.last_start_ns
            if start is not None and not new_clock and any(t >= start for t in self.answered_since_event):
                self.counts["late_episode_start"] += 1
                self.warn(f"episode {event.get('episode')} start arrived after its first observation was "
                          "answered; that episode's decisions are not reproducible")
            self.last_start_ns = start if start is not None else self.last_start_ns
        # Lateness is judged only against what was answered since the previous event, never all history.
        self.answered_since_event.clear()
        return event

    def forget_episode(self) -> None:
        """The `~/reset` service: no episode, no previous chunk; the seed parameter rules until a start event."""
        self.policy.reset(self.seed)
        self.episode, self.last, self.sent, self.last_start_ns = None, None, None, None
        self.answered_since_event.clear()
        self.counts["resets"] += 1

    # ---- observations ----
    def check_labels(self, names) -> None:
        if list(names) == self.expected_labels:
            return
        if self.strict_labels:
            raise conversions.MessageRejected("labels", f"observation labels {list(names)[:3]}... differ from the "
                                                        f"policy's {self.expected_labels[:3]}... (strict_labels)")
        if not self.labels_warned:
            self.labels_warned = True
            self.warn(f"observation labels differ from the policy's (read by position anyway): got "
                      f"{list(names)[:4]}..., expected {self.expected_labels[:4]}...")

    @staticmethod
    def check_observation(obs: np.ndarray) -> None:
        """MessageRejected for entries no physical state has (however the vector was built)."""
        if np.abs(obs).max() > OBS_ABS_LIMIT:
            bad = np.flatnonzero(np.abs(obs) > OBS_ABS_LIMIT)[:5].tolist()
            raise conversions.MessageRejected("out_of_range",
                                              f"observation entries {bad} exceed |x| <= {OBS_ABS_LIMIT:g}")

    def parse(self, msg) -> tuple[int, np.ndarray]:
        """Observation message -> (stamp, obs); raises MessageRejected for input the node must not act on."""
        stamp, obs = conversions.observation_from_msg(msg, self.policy.obs_dim)
        self.check_observation(obs)
        self.check_labels(msg.name)
        return stamp, obs

    def answer(self, msg, delay_steps: int | None = None) -> Answer:
        """Observation message -> Answer; raises MessageRejected for input the node must not act on.
        `delay_steps` as for `decide`."""
        stamp, obs = self.parse(msg)
        if self.last is not None and stamp == self.last.stamp_ns:
            # A re-sent observation: answering again would consume noise and diverge from evaluation.
            self.counts["repeated"] += 1
            return replace(self.last, repeated=True)
        return self.decide(stamp, obs, delay_steps)

    def decide(self, stamp: int, obs: np.ndarray, delay_steps: int | None = None) -> Answer:
        """A decision on a checked observation taken at `stamp` (the flat message's stamp, or the control tick).
        `delay_steps`: the d of its committed prefix (default `delay_steps()`; replay: the recorded prefix's)."""
        committed = self.committed(stamp, delay_steps) if self.strategy.commits else None
        try:
            decision = self.strategy.decide(self.policy, obs, committed)
        except ValueError as e:
            raise conversions.MessageRejected("invalid", str(e)) from e
        if not all(np.isfinite(a).all() for a in (decision.chunk, decision.proposals, decision.refinement)):
            raise NonFiniteDecision(f"the policy returned NaN/inf for the observation at stamp {stamp}; "
                                    "no chunk is published (the bridge holds, as for a late chunk)")
        sent, limited = self.limits.apply(decision.chunk, self.action_before(stamp), committed)
        self.count_limits(limited)
        chunk = conversions.chunk_msg(sent, stamp, self.dt_ns, self.joint_names)
        self.last = Answer(stamp, obs, chunk, trace_messages(decision, sent, committed), decision, sent=sent,
                           limited=limited, committed=committed)
        self.sent = TimedChunk(stamp, self.dt_ns, sent)
        self.answered_since_event.append(stamp)
        self.counts["chunks"] += 1
        return self.last

    def hold(self, stamp_ns: int, reason: str):
        """The hold chunk (zero action throughout) answering `stamp_ns`; it replaces what runs from then."""
        actions = hold_chunk(self.policy.horizon, self.policy.action_dim)
        self.sent = TimedChunk(stamp_ns, self.dt_ns, actions)
        self.counts[reason] += 1
        return conversions.chunk_msg(actions, stamp_ns, self.dt_ns, self.joint_names)

    def count_limits(self, limited: LimitCounts) -> None:
        if limited.clipped:
            self.counts["limited_chunks"] += 1
            self.counts["limited_bound_values"] += limited.bound
            self.counts["limited_rate_values"] += limited.rate

    def action_before(self, stamp_ns: int) -> np.ndarray:
        return action_before(self.sent, stamp_ns, self.dt_ns, self.policy.action_dim)

    def delay_steps(self) -> int:
        """d for `replace`/`rtc`: the fixed parameter, else the p99 decision latency in whole control steps."""
        if self.inference_delay >= 0:
            d = self.inference_delay
        else:
            p99 = self.latency.summary().get("p99_ms")
            d = 1 if p99 is None else math.ceil(p99 * 1e6 / self.dt_ns)
        return int(min(max(d, 0), self.policy.horizon - 1))

    def committed(self, stamp_ns: int, delay_steps: int | None = None) -> np.ndarray:
        """(d, A): what runs at the d ticks from `stamp_ns` on: the last sent chunk's points scheduled then
        (the bridge's rule, trainer/execution.py), the zero action (hold) where it has none."""
        d = self.delay_steps() if delay_steps is None else delay_steps
        return scheduled_actions(self.sent, stamp_ns, d, self.dt_ns, self.policy.action_dim)

    def request_lead(self) -> int:
        """Points left on the running chunk when this node asks itself for the next decision (its control loop):
        d for a strategy that commits, 0 otherwise, as a lockstep robot asks when its chunk has run out."""
        return self.delay_steps() if self.strategy.commits else 0

    def settings(self) -> dict:
        """The episode and the execution settings in use (with the decisions' diagnostics)."""
        timing = {"execution": self.execution, "inference_delay_steps": self.delay_steps()} \
            if self.strategy.commits else {}
        return {"episode": (self.episode or {}).get("episode", -1), **timing}

    def diagnostics(self) -> dict:
        lat = {f"latency_{k}": v for k, v in self.latency.summary().items()}
        return {**self.settings(), **lat, **dict(sorted(self.counts.items()))}
