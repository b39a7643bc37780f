"""What an episode bag says ran, in time order: every chunk the node sent, and which of them ran at each tick.

    timeline = read_timeline(ep)          # ep: bags.reader.read_episode(path)
    timeline.sent                         # decisions and holds, in the order the node sent them
    schedule = executed_schedule(ep)      # per executed tick: the decision whose point ran, or a hold

- **What was sent** (`read_timeline`). A decision is an `action_chunk` with its observation and, for a strategy
  that commits (replace, rtc), its `policy/committed` prefix (d = its length); a hold is a `policy/hold` record
  (its stamp and reason: the chunk itself is the zero action, `trainer.execution.hold_chunk`). Both are recorded
  by the node's one executor thread as it sends them, so their log times give the order they were sent in:
  what the node's last sent chunk was at each decision, which its committed prefix and its motion limits'
  reference come from.
- **What ran** (`executed_schedule`). `executed_action` holds the action the robot applied at each tick, which
  depends on when each chunk arrived (a late one is not run, the previous one runs on or the robot holds). The
  tick's source is the newest decision with a point scheduled then (trainer/execution.py's rule: point k of a
  chunk answering the state at T runs at T + k dt) whose value is the applied one, bit for bit as the env got it;
  none, for the zero action, is a hold (the robot's, or the node's hold chunk). An applied action no chunk
  explains is reported, not guessed: the schedule is then unknown.

Bags written before `policy/committed` existed come back with `committed` None for every decision; bags without
`executed_action` have no schedule. Both say so (`Timeline.has_committed`, `ExecutedSchedule.problem`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from preflow_ros.bags.layout import BagError
from preflow_ros.bags.raw import read_raw
from preflow_ros.interface import conversions, topics
from trainer.execution import TimedChunk


@dataclass
class Sent:
    """One chunk the node sent: a decision (`decision` = its index in the episode's chunks) or a hold."""

    log_ns: int
    stamp_ns: int
    decision: int | None = None           # None: a hold chunk
    reason: str = ""                      # a hold's reason (watchdog, stale, disabled, deactivate, shutdown)
    committed: np.ndarray | None = None   # (d, A) the decision's recorded committed prefix; None: not recorded

    @property
    def is_hold(self) -> bool:
        return self.decision is None


@dataclass
class Timeline:
    sent: list[Sent]
    start: dict | None            # the episode's start event (None: the bag has none)
    has_committed: bool           # the bag records the committed prefixes (policy/committed)

    @property
    def holds(self) -> list[Sent]:
        return [s for s in self.sent if s.is_hold]


def _messages(raw, relative: str) -> list:
    """The raw messages of a relative topic under whatever namespace the bag was recorded in."""
    return [m for m in raw.messages if m.topic == "/" + relative or m.topic.endswith("/" + relative)]


def _decode(raw, messages: list) -> list:
    from preflow_ros.bags.reader import Decoder

    decode = Decoder(raw.schemas)
    return [decode(m) for m in messages]


def _holds(raw) -> list[Sent]:
    messages = _messages(raw, topics.HOLD)
    holds = []
    for m, msg in zip(messages, _decode(raw, messages)):
        try:
            info = json.loads(msg.data)
            holds.append(Sent(m.log_time_ns, int(info["stamp_ns"]), reason=str(info.get("reason", ""))))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise BagError(f"{raw.path}: a {topics.HOLD} record is not a hold's JSON: {msg.data[:80]!r}") from None
    return holds


def _committed(raw, decisions: int) -> list[np.ndarray] | None:
    """Each decision's recorded committed prefix, in order; None when the bag records none."""
    messages = _messages(raw, topics.COMMITTED)
    if not messages:
        return None
    prefixes = [conversions.array_from_multiarray(msg)[0] for msg in _decode(raw, messages)]
    if len(prefixes) != decisions:  # one per decision, recorded with it: anything else is a damaged bag
        raise BagError(f"{raw.path}: {len(prefixes)} {topics.COMMITTED} records for {decisions} decisions")
    return prefixes


def read_timeline(ep) -> Timeline:
    """The decisions and holds of an episode (`bags.reader.Episode`) in the order the node sent them."""
    raw = read_raw(ep.path)
    committed = _committed(raw, len(ep.chunks))
    decisions = [Sent(int(log), int(stamp), i, committed=None if committed is None else committed[i])
                 for i, (log, stamp) in enumerate(zip(ep.chunk_log_ns, ep.chunk_stamp_ns))]
    sent = sorted(decisions + _holds(raw), key=lambda s: s.log_ns)  # stable: a tie keeps the decision first
    start = next(({k: v for k, v in e.items() if k != "log_ns"} for e in ep.events if e.get("event") == "start"),
                 None)
    return Timeline(sent, start, committed is not None)


@dataclass
class ExecutedSchedule:
    """Per executed tick (the bag's `executed_action`, in stamp order): the decision whose point ran, or None
    for a hold (the zero action no decision's point explains), and that point's index."""

    stamps_ns: list[int] = field(default_factory=list)
    sources: list[tuple[int, int] | None] = field(default_factory=list)   # (decision, point) or None
    problem: str | None = None   # why the bag does not show the schedule (then it is not to be followed)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def hold_ticks(self) -> int:
        return sum(s is None for s in self.sources)


def _as_applied(actions: np.ndarray, low: float, high: float) -> np.ndarray:
    """Actions as the env got them: float32 and within its bounds (trainer/rollout.py `conform`)."""
    return np.clip(np.asarray(actions, dtype=np.float32), np.float32(low), np.float32(high))


def executed_schedule(ep, dt_ns: int) -> ExecutedSchedule:
    """Which decision's point ran at each executed tick (see the module docstring)."""
    if not len(ep.executed):
        return ExecutedSchedule(problem="the bag has no executed_action (the robot's applied actions)")
    config = ep.run.get("checkpoint", {}).get("config", {})
    low, high = config.get("action_low", -1.0), config.get("action_high", 1.0)
    chunks = [TimedChunk(int(stamp), dt_ns, _as_applied(c, low, high)) for stamp, c in zip(ep.chunk_stamp_ns,
                                                                                            ep.chunks)]
    order = np.argsort(ep.executed_stamp_ns, kind="stable")
    schedule = ExecutedSchedule()
    for tick in order:
        t, applied = int(ep.executed_stamp_ns[tick]), _as_applied(ep.executed[tick], low, high)
        source = _source(chunks, t, applied)
        if source is False:
            return ExecutedSchedule(problem=f"the action applied at tick {len(schedule)} (stamp {t}) is no "
                                            "recorded chunk's point there and not the zero action")
        schedule.stamps_ns.append(t)
        schedule.sources.append(source)
    return schedule


def _source(chunks: list[TimedChunk], t: int, applied: np.ndarray):
    """(decision, point) of the newest chunk answering a state at or before t whose point at t is `applied`;
    None for the zero action no such point is; False when neither explains it."""
    for i in range(len(chunks) - 1, -1, -1):
        chunk = chunks[i]
        if chunk.stamp_ns > t:
            continue
        k = chunk.index_at(t)
        if k is not None and np.array_equal(chunk.actions[k], applied):
            return i, k
    return None if not applied.any() else False
