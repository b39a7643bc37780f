"""What stands between a decision and the robot, without ROS: motion limits and the freshness watchdog.

Both are the node's, not the policy's: the policy (trainer/policy.py) proposes, these bound what is sent
and decide when nothing fresh enough came in to decide on. Rules in docs/ros.md#safe-stop-rules.

- `MotionLimits`: per-dimension bounds [lower, upper] and a bound on the change between consecutive
  actions, applied to a chunk after refinement: inside the chunk (point k against k - 1) and across the
  chunk switch (point 0 against the action that runs just before it). Bounds are applied first, then the
  rate, point by point, so the sent chunk satisfies both (the rate bound can only pull a point towards
  the previous one, which lies inside the bounds). Every clipped entry is counted.
- `Watchdog`: armed by a fresh observation, it trips once when none follows within the timeout
  (`watchdog_timeout_ns`: the `observation_timeout` parameter's rule).

What runs when, and so what a chunk's point 0 is limited against, is the schedule's rule (trainer/execution.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from trainer.errors import UserError


class LimitsError(UserError, ValueError):
    """Limits that cannot be applied (NaN, inverted, negative, wrong length): refused at configure."""


def _per_dim(name: str, values, dim: int, default: float) -> np.ndarray:
    """[] -> default everywhere; one value -> every dimension; else exactly one per action dimension."""
    values = [float(v) for v in (values or ())]
    if not values:
        return np.full(dim, default, dtype=np.float64)
    if len(values) == 1:
        values = values * dim
    if len(values) != dim:
        raise LimitsError(f"{name} has {len(values)} values; give 1 or one per action dimension ({dim})")
    out = np.asarray(values, dtype=np.float64)
    if np.isnan(out).any():
        raise LimitsError(f"{name} contains NaN: {values}")
    return out


@dataclass
class LimitCounts:
    """What one application changed: entries moved by the bounds and by the rate bound."""

    bound: int = 0
    rate: int = 0

    @property
    def clipped(self) -> bool:
        return bool(self.bound or self.rate)


@dataclass
class MotionLimits:
    lower: np.ndarray       # (A,)
    upper: np.ndarray       # (A,)
    max_change: np.ndarray  # (A,), inf = unbounded

    @classmethod
    def build(cls, action_dim: int, env_low: float, env_high: float, lower=(), upper=(), max_change=()):
        """The limits from node parameters; empty ones default to the env's bounds and no rate bound."""
        lo = _per_dim("action_lower", lower, action_dim, env_low)
        hi = _per_dim("action_upper", upper, action_dim, env_high)
        rate = _per_dim("max_action_change", max_change, action_dim, math.inf)
        if (bad := np.flatnonzero(lo > hi)).size:
            raise LimitsError(f"action_lower > action_upper in dimension(s) {bad.tolist()}: "
                              f"{lo[bad].tolist()} > {hi[bad].tolist()}")
        if (bad := np.flatnonzero(rate < 0)).size:
            raise LimitsError(f"max_action_change must be >= 0, got {rate[bad].tolist()} in dimension(s) "
                              f"{bad.tolist()}")
        return cls(lo, hi, rate)

    def describe(self) -> dict:
        return {"action_lower": self.lower.tolist(), "action_upper": self.upper.tolist(),
                "max_action_change": [None if math.isinf(v) else v for v in self.max_change.tolist()]}

    def apply(self, chunk: np.ndarray, previous: np.ndarray,
              committed: np.ndarray | None = None) -> tuple[np.ndarray, LimitCounts]:
        """(h, A) chunk, (A,) the action before its first point -> the limited chunk (float32) and counts.
        `committed` (d, A), for a strategy that commits: the chunk's first d points are what runs then whatever
        this chunk says (the last sent chunk's points, or the hold's zero where it ran out), so they are kept
        as they are and the rate bound starts from the last of them, the action the robot really has there."""
        chunk = np.asarray(chunk, dtype=np.float64)
        d = 0 if committed is None else len(committed)
        bounded = np.clip(chunk, self.lower, self.upper)
        bounded[:d] = chunk[:d]
        counts = LimitCounts(bound=int(np.count_nonzero(bounded != chunk)))
        if np.isinf(self.max_change).all():
            return bounded.astype(np.float32), counts
        out = np.empty_like(bounded)
        out[:d] = bounded[:d]
        prev = np.asarray(committed[-1] if d else previous, dtype=np.float64)
        for k in range(d, len(bounded)):  # each new point is bounded against the one that runs before it
            out[k] = np.clip(bounded[k], prev - self.max_change, prev + self.max_change)
            prev = out[k]
        counts.rate = int(np.count_nonzero(out != bounded))
        return out.astype(np.float32), counts


@dataclass
class Watchdog:
    """Trips once when `timeout_ns` pass after the last fresh observation; disarmed until the next one.

    Armed only inside an episode (between a fresh observation and an end event, a deactivation or a
    disable): between episodes silence is expected, not a fault."""

    timeout_ns: int
    last_ns: int | None = None   # monotonic time of the last fresh observation while armed

    def fresh(self, now_ns: int) -> None:
        self.last_ns = now_ns

    def disarm(self) -> None:
        self.last_ns = None

    def check(self, now_ns: int) -> int | None:
        """The silence in ns when it trips now (then disarmed), else None."""
        if self.timeout_ns <= 0 or self.last_ns is None or now_ns - self.last_ns < self.timeout_ns:
            return None
        silence, self.last_ns = now_ns - self.last_ns, None
        return silence


# How many chunk lengths of silence the watchdog waits by default: one chunk may run out while the next
# observation is on its way; two cannot without a fault.
DEFAULT_TIMEOUT_CHUNKS = 2


def watchdog_timeout_ns(observation_timeout_s: float, horizon: int, dt_ns: int) -> int:
    """The `observation_timeout` parameter in ns: seconds; 0 = off (as every duration parameter's 0 is), negative
    = derived: DEFAULT_TIMEOUT_CHUNKS chunk lengths (2 h dt: 0.5 s at 20 Hz, h = 5)."""
    if observation_timeout_s < 0:
        return DEFAULT_TIMEOUT_CHUNKS * horizon * dt_ns
    return round(observation_timeout_s * 1e9)


def limits_for(policy, params: dict) -> MotionLimits:
    """The node's limits from its parameters (as recorded in a bag's run meta, or read at configure)."""
    low, high = policy.config["action_low"], policy.config["action_high"]
    return MotionLimits.build(policy.action_dim, low, high, params.get("action_lower") or (),
                              params.get("action_upper") or (), params.get("max_action_change") or ())
