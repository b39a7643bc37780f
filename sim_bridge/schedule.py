"""Which chunk the bridge accepts, and which action it applies at each real-time tick.

Pure logic (no ROS, no env), unit-tested on its own.

Acceptance (both modes): a chunk must answer the newest published observation: its stamp equals
that observation's stamp. Anything else is `stale` (answers an older state, or arrives when no
observation is outstanding) or `duplicate` (a second answer to a state already acted on).

Real-time rule: `trainer.execution` (`TimedChunk`, `RealtimeSchedule`), the one rule the bridge and
`preflow eval --inference-delay` share. A chunk answering the observation at T has its point k
scheduled at T + k*dt; at each tick the point scheduled then is applied from the newest chunk that has
one, points whose time has passed are skipped, and when no chunk covers a tick the bridge holds with
the zero action ("stay where you are"; repeating the last action would keep the arm moving). A new
observation is published when the points left to run are <= `request_lead`; with the default 0 every
chunk runs all its points when the policy answers within one control period, which is exactly the
lockstep (and in-process evaluation) behaviour.
"""
from __future__ import annotations

from preflow_ros.interface.conversions import MessageRejected
from trainer.execution import RealtimeSchedule, TimedChunk

__all__ = ["ChunkGate", "CommandPairs", "RealtimeSchedule", "TimedChunk"]


class ChunkGate:
    """Tracks the one observation stamp a chunk may answer."""

    def __init__(self):
        self.pending_ns: int | None = None
        self.last_accepted_ns: int | None = None

    def published(self, stamp_ns: int) -> None:
        self.pending_ns = stamp_ns

    def accept(self, stamp_ns: int) -> None:
        """Raise MessageRejected unless `stamp_ns` answers the outstanding observation."""
        if stamp_ns == self.pending_ns:
            self.pending_ns, self.last_accepted_ns = None, stamp_ns
            return
        if stamp_ns == self.last_accepted_ns:
            raise MessageRejected("duplicate", f"a chunk for stamp {stamp_ns} was already executed")
        raise MessageRejected("stale", f"chunk answers stamp {stamp_ns}, the outstanding observation is "
                                       f"{self.pending_ns if self.pending_ns is not None else 'none'}")

    def clear(self) -> None:
        self.pending_ns = None


class CommandPairs:
    """The twist interface sends each tick's command as two messages of one stamp, the gripper rate and the twist
    (preflow_ros/interface/commands.py); they make one action once both are here, in either order. Only the
    newest `keep` stamps wait for their other half."""

    def __init__(self, keep: int = 8):
        self.keep = keep
        self.halves: dict[int, dict] = {}

    def add(self, part: str, stamp_ns: int, value) -> tuple[int, dict] | None:
        """`part` is 'twist' or 'gripper'; returns (stamp, both parts) when this completes a pair."""
        halves = self.halves.setdefault(stamp_ns, {})
        halves[part] = value
        if len(halves) == 2:
            return stamp_ns, self.halves.pop(stamp_ns)
        while len(self.halves) > self.keep:
            self.halves.pop(min(self.halves))
        return None

    def clear(self) -> None:
        self.halves.clear()
