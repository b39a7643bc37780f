"""Which chunk the bridge accepts, and which action it applies at each real-time tick.

Pure logic (no ROS, no env), unit-tested on its own.

Acceptance (both modes): a chunk must answer the newest published observation: its stamp equals
that observation's stamp. Anything else is `stale` (answers an older state, or arrives when no
observation is outstanding) or `duplicate` (a second answer to a state already acted on).

Real-time rule (documented in README "ROS runtime"): a chunk answering the observation at T has
its point k scheduled at T + k*dt. At each tick of time t the bridge applies the point scheduled
at t from the newest chunk that has one; points whose time has passed are skipped, never
replayed late. If a new chunk is late, the rest of the previous chunk keeps running; when no
chunk covers t the bridge holds with the zero action, which for OGBench's relative end-effector
control means "stay where you are, keep the gripper as it is" (repeating the last action would
keep the arm moving). A new observation is published when the points left to run are
<= `request_lead`; with the default 0 every chunk runs all its points when the policy answers
within one control period, which is exactly the lockstep (and in-process evaluation) behaviour.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from preflow_ros.conversions import MessageRejected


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


@dataclass
class TimedChunk:
    stamp_ns: int
    dt_ns: int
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

    def action_at(self, t_ns: int) -> np.ndarray | None:
        """The action for tick t, or None when the bridge must hold."""
        for chunk in reversed(self.chunks):
            k = chunk.index_at(t_ns)
            if k is not None:
                return chunk.actions[k]
        return None

    def needs_observation(self, t_ns: int) -> bool:
        return max((c.points_left(t_ns) for c in self.chunks), default=0) <= self.request_lead

    def clear(self) -> None:
        self.chunks.clear()
