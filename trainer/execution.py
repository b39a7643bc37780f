"""Executing action chunks while the next one is being computed: the control loop under inference delay.

One scheduling rule, used by the sim bridge in real time (sim_bridge/node.py, clock in nanoseconds) and
by `preflow eval --inference-delay D` on a virtual clock (here, clock in control steps):

- a chunk answering the observation taken at time T has its point k scheduled at T + k·dt;
- at each tick t the point scheduled at t is applied from the newest chunk that has one; points whose
  time has passed are skipped, never replayed late; when no chunk covers t the zero action is applied
  (OGBench's relative end-effector control: "stay where you are, keep the gripper as it is");
- a new observation is taken when the points left to run are <= the strategy's request lead, and only
  one decision is in flight at a time. The check follows each tick (the bridge publishes the state the
  tick left), so a chunk that becomes available at tick t lets the next request go out at t + 1 at the
  earliest: with `naive` and 2d + 1 > h the policy cannot keep up, and the robot holds between chunks.

`d` (the inference delay) is the number of control steps between the observation a decision answers
and the first tick at which its chunk is available. Execution strategies (`STRATEGIES`, each a `Strategy`:
when it asks for the next observation, whether it decides with the committed prefix, and with which guidance;
the policy node, `preflow demo`, `preflow eval --inference-delay` and replay all take them from here):

- `hold`: ask when the chunk is done; the robot holds still (zero action) for d steps while the policy
  thinks, then runs the new chunk's points from index d (the earlier ones are past).
- `naive`: ask d steps before the chunk ends, so the new chunk arrives as the old one runs out and takes
  over from its first executable point, index d: h − d actions per decision, no pause, but nothing makes
  the new chunk agree with the d actions that ran while it was computed.
- `replace`: ask as `naive` does, and tell the policy what will run meanwhile (the committed prefix: the
  schedule's actions for the next d ticks). PReFlow samples every proposal as an inpainting of it
  (replacement: `flows.CommittedPrefix`), scores them with it in place and refines only the free part,
  so the new chunk starts with exactly what ran and continues it: the cheap alternative to `rtc`.
- `rtc`: real-time chunking (Black et al., 2025) for PReFlow: as `replace`, but every proposal is sampled
  with RTC's guided inpainting (`flows.guided_inpainting_rollout`, maximum weight `RTC_GUIDANCE`): a
  vector-Jacobian product through the behavior flow per step pulls its predicted endpoint towards the
  committed actions, instead of overwriting them, so the free part is generated as the flow's own
  continuation. The critic scores each proposal with the committed actions in place and the refinement
  leaves them as committed (shared with `replace`).

With d = 0 both are exactly lockstep evaluation (trainer/evaluation.py; tested bit for bit).

The schedule's helpers for one sent chunk (`scheduled_actions`, `action_before`, `hold_chunk`) live here too:
the policy node takes a decision's committed prefix and its motion limits' reference from its last sent chunk
by this rule (preflow_ros/policy_runtime.py), and replay rebuilds both the same way.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, field

import numpy as np
from tqdm import tqdm

from trainer.envs import make_env
from trainer.errors import ConfigError
from trainer.intervals import wilson_interval
from trainer.rollout import chunk_steps

RTC_GUIDANCE = 5.0  # RTC's maximum guidance weight beta (the paper's value)


@dataclass(frozen=True)
class Strategy:
    """One execution strategy: the module docstring's rules as data."""

    name: str
    asks_early: bool      # the next observation goes out d points before the chunk ends (else when it ends)
    commits: bool         # the decision is told the d actions that run meanwhile (the committed prefix)
    guidance: float = 0.0  # > 0: RTC's guided inpainting of that prefix with this maximum weight; 0: replacement

    def request_lead(self, delay: int) -> int:
        """Points left when the next observation is taken."""
        return delay if self.asks_early else 0

    def decide(self, policy, obs: np.ndarray, committed: np.ndarray | None):
        """`policy.decide` under this strategy: `committed` (d, A) is used only by a strategy that commits."""
        if not self.commits:
            return policy.decide(obs)
        return policy.decide(obs, committed, self.guidance)

    @property
    def decides_as(self) -> str:
        """The strategy a deciding node runs for this one: one that does not commit decides as `naive` does
        (`hold` differs from `naive` only in when the robot asks for the next observation, its request lead)."""
        return self.name if self.commits else "naive"

    def describe(self) -> dict:
        return asdict(self)


EXECUTION = {s.name: s for s in (Strategy("hold", asks_early=False, commits=False),
                                 Strategy("naive", asks_early=True, commits=False),
                                 Strategy("replace", asks_early=True, commits=True),
                                 Strategy("rtc", asks_early=True, commits=True, guidance=RTC_GUIDANCE))}
STRATEGIES = tuple(EXECUTION)
# What a deciding node can be asked to run (its `execution` parameter): every strategy's `decides_as`.
NODE_STRATEGIES = tuple(dict.fromkeys(s.decides_as for s in EXECUTION.values()))


def execution_strategy(name: str) -> Strategy:
    """The strategy called `name` (ConfigError naming the choices for any other)."""
    if name not in EXECUTION:
        raise ConfigError(f"unknown execution strategy {name!r}; choose one of {', '.join(STRATEGIES)}")
    return EXECUTION[name]


@dataclass
class TimedChunk:
    stamp_ns: int        # when point 0 is scheduled (the observation's time); any integer clock unit
    dt_ns: int           # the control period in the same unit
    actions: np.ndarray  # (n, A)

    def index_at(self, t_ns: int) -> int | None:
        """The point scheduled at t (nearest grid step, robust to float rounding of MuJoCo time)."""
        k = (t_ns - self.stamp_ns + self.dt_ns // 2) // self.dt_ns
        return int(k) if 0 <= k < len(self.actions) else None

    def points_left(self, t_ns: int) -> int:
        """Points scheduled at or after t."""
        first = max(0, (t_ns - self.stamp_ns + self.dt_ns // 2) // self.dt_ns)
        return max(0, len(self.actions) - int(first))


class RealtimeSchedule:
    """The chunks in play (newest last) and the time-aligned merge described above."""

    def __init__(self, request_lead: int = 0):
        self.request_lead = request_lead
        self.chunks: deque[TimedChunk] = deque(maxlen=2)  # the newest and the one it may fall back on

    def add(self, chunk: TimedChunk) -> None:
        self.chunks.append(chunk)

    def point_at(self, t_ns: int) -> tuple[TimedChunk, int] | None:
        """(chunk, index) of the point applied at tick t, or None when nothing covers t (hold)."""
        for chunk in reversed(self.chunks):
            k = chunk.index_at(t_ns)
            if k is not None:
                return chunk, k
        return None

    def action_at(self, t_ns: int) -> np.ndarray | None:
        """The action for tick t, or None when the bridge must hold."""
        point = self.point_at(t_ns)
        return None if point is None else point[0].actions[point[1]]

    def needs_observation(self, t_ns: int) -> bool:
        return max((c.points_left(t_ns) for c in self.chunks), default=0) <= self.request_lead

    def clear(self) -> None:
        self.chunks.clear()


def request_lead(name: str, delay: int) -> int:
    """Points left when the next observation is taken: `hold` waits for the chunk to end, `naive` asks d
    steps early so the answer arrives as the old chunk runs out."""
    return execution_strategy(name).request_lead(delay)


def committed_actions(schedule: RealtimeSchedule, t: int, delay: int, zero: np.ndarray, dt: int = 1) -> np.ndarray:
    """(d, A): what the schedule applies at the d ticks t, t + dt, ... (the zero action where nothing covers
    one): the committed prefix of a decision taken at t, for the virtual clock here and the policy node."""
    actions = [schedule.action_at(t + i * dt) for i in range(delay)]
    return np.stack([zero if a is None else a for a in actions]) if delay else np.zeros((0, *zero.shape), zero.dtype)


def hold_chunk(horizon: int, action_dim: int) -> np.ndarray:
    """The safe chunk: the zero action throughout (OGBench's relative control: stay, keep the gripper)."""
    return np.zeros((horizon, action_dim), dtype=np.float32)


def scheduled_actions(sent: TimedChunk | None, t_ns: int, ticks: int, dt_ns: int, action_dim: int) -> np.ndarray:
    """(ticks, A): what the one chunk `sent` runs at t, t + dt, ... by this module's rule, the zero action (hold)
    where it has no point: a node's committed prefix, from the last chunk it sent."""
    schedule = RealtimeSchedule()
    if sent is not None:
        schedule.add(sent)
    return committed_actions(schedule, t_ns, ticks, np.zeros(action_dim, dtype=np.float32), dt_ns)


def action_before(sent: TimedChunk | None, stamp_ns: int, dt_ns: int, action_dim: int) -> np.ndarray:
    """The action `sent` runs in the tick before `stamp_ns`: a chunk's point 0 changes from it (the motion
    limits' reference at a chunk switch)."""
    return scheduled_actions(sent, stamp_ns - dt_ns, 1, dt_ns, action_dim)[0]


@dataclass
class DelayedEpisode:
    success: bool
    length: int
    ret: float
    decisions: int
    hold_steps: int                                          # ticks no chunk covered (zero action)
    executed: list[tuple[int, int]] = field(default_factory=list)  # per tick (decision, point); (-1, -1) = hold
    switch_jumps: list[float] = field(default_factory=list)  # ||a_t - a_{t-1}|| where a new chunk takes over
    inner_deltas: list[float] = field(default_factory=list)  # ||a_t - a_{t-1}|| inside one chunk


def run_delayed_episode(env, policy, seed: int, delay: int, strategy: str, policy_seed: int | None = None,
                        max_steps: int | None = None) -> DelayedEpisode:
    """One episode on a virtual clock in control steps: the decision for the observation at step T becomes
    available at step T + delay. Env and policy noise are seeded with `seed`, as `run_episode` does, unless
    `policy_seed` says otherwise (a bag's recorded pair); `max_steps` ends it there (an episode reset early)."""
    if delay < 0:
        raise ConfigError(f"inference delay must be >= 0 control steps, got {delay}")
    rule = execution_strategy(strategy)
    obs, _ = env.reset(seed=seed)
    policy.reset(seed if policy_seed is None else policy_seed)
    schedule = RealtimeSchedule(rule.request_lead(delay))
    zero = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    ep = DelayedEpisode(False, 0, 0.0, 0, 0)
    in_flight: tuple[int, TimedChunk] | None = None   # (step it becomes available, chunk)
    previous: tuple[np.ndarray, TimedChunk | None] | None = None   # (action, its chunk) at the last tick
    numbers: dict[int, int] = {}   # id of a chunk in play -> its decision number (chunks stay alive in play)
    t, ran_before = 0, False   # ran_before: some chunk's point has been applied this episode
    while True:
        if in_flight is None and schedule.needs_observation(t):
            committed = committed_actions(schedule, t, delay, zero) if rule.commits else None
            chunk = rule.decide(policy, obs, committed).chunk
            in_flight = (t + delay, TimedChunk(t, 1, chunk))
            numbers[id(in_flight[1])] = ep.decisions
            ep.decisions += 1
        if in_flight is not None and in_flight[0] <= t:
            schedule.add(in_flight[1])
            in_flight = None
        point = schedule.point_at(t)
        action, source = (zero, None) if point is None else (point[0].actions[point[1]], point[0])
        ep.hold_steps += point is None
        ep.executed.append((-1, -1) if point is None else (numbers[id(point[0])], point[1]))
        if source is not None and ran_before:
            # a chunk's own next step, or a switch: a new chunk taking over from the old one or from a hold
            # (the episode's first chunk taking over from the start-up hold is neither)
            jump = float(np.linalg.norm(np.asarray(action, np.float64) - np.asarray(previous[0], np.float64)))
            (ep.inner_deltas if source is previous[1] else ep.switch_jumps).append(jump)
        ran_before = ran_before or source is not None
        (step,) = chunk_steps(env, action[None])
        ep.length, ep.ret, obs, previous = ep.length + 1, ep.ret + step.reward, step.obs, (action, source)
        t += 1
        if step.done or (max_steps is not None and t >= max_steps):
            ep.success = step.success
            return ep


@dataclass
class DelayedEvalResult:
    env: str
    episodes: int
    seed: int
    inference_delay: int
    execution: str
    success_rate: float
    success_ci95: tuple[float, float]
    mean_episode_length: float
    mean_return: float
    mean_switch_jump: float     # mean ||a_first new - a_last old|| over chunk switches
    mean_inner_delta: float     # mean ||a_t - a_{t-1}|| inside chunks
    hold_fraction: float        # share of ticks with no chunk to run
    successes: list[int]

    def as_dict(self) -> dict:
        return asdict(self)


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def evaluate_delayed(policy, env_name: str | None = None, episodes: int = 100, seed: int = 0,
                     delay: int = 0, strategy: str = "hold", progress: bool = True) -> DelayedEvalResult:
    env_name = env_name or policy.env
    env = make_env(env_name)
    runs = [run_delayed_episode(env, policy, seed + i, delay, strategy)
            for i in tqdm(range(episodes), desc=f"eval {env_name} d={delay} {strategy}", disable=not progress,
                          leave=False)]
    succ = [int(r.success) for r in runs]
    return DelayedEvalResult(
        env_name, episodes, seed, delay, strategy, float(np.mean(succ)), wilson_interval(sum(succ), episodes),
        float(np.mean([r.length for r in runs])), float(np.mean([r.ret for r in runs])),
        _mean([j for r in runs for j in r.switch_jumps]), _mean([j for r in runs for j in r.inner_deltas]),
        sum(r.hold_steps for r in runs) / max(1, sum(r.length for r in runs)), succ)
