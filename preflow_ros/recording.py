"""Which episode bag each received message goes to (the policy node's use of `EpisodeRecorder`).

The node's own traffic (observations it answered, its chunks and trace, the events) arrives in
order. The bridge's step topics (`joint_states`, `reward`) arrive independently and may lag:
rclpy takes one message per subscription per executor cycle, and the policy's decisions hold
the executor. So the boundary between two episodes is decided by content, not arrival:

- `joint_states` carry the sim-time stamp: stamps up to the `end` event's `stamp_ns` belong to
  the ending episode (the sim clock never repeats across episodes);
- `reward` is unstamped but ordered: the ending episode takes rewards until it holds `length`.

While an ended episode still waits for such stragglers, messages of the next episode are kept in
memory; the old bag is finalised once complete (or `grace_ns` after its end), then the next one
opens and receives them. Without any episode events (a real robot speaking only
observation/action_chunk) one episode opens at the first observation and closes at shutdown.
Log times are the node's receive clock, like `ros2 bag record`; messages keep their header stamps.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from preflow_ros.conversions import stamp_to_ns

STEP_TOPICS = ("joint_states", "reward")


@dataclass
class _Ending:
    end_stamp_ns: int
    length: int
    outcome: dict
    deadline_ns: int
    last_joint_ns: int = -1


class EpisodeRecording:
    def __init__(self, recorder, task: str, grace_ns: int = 1_000_000_000):
        self.recorder, self.task, self.grace_ns = recorder, task, grace_ns
        self.ending: _Ending | None = None
        self.next_meta: dict | None = None   # the start that arrived while the last episode was ending
        self.pending: list = []               # (topic, msg, log_ns) past the ending episode, for the next
        self.rewards = 0              # rewards written to the open episode
        self.events_seen = False
        self.paths: list[Path] = []
        self.dropped = 0              # messages that arrived with no episode to put them in

    @property
    def open(self) -> bool:
        return self.recorder.episode_open

    # ---- events ----
    def on_event(self, event: dict, msg, now_ns: int) -> None:
        self.events_seen = True
        kind = event["event"]
        if kind == "start":
            meta = {k: event.get(k) for k in ("episode", "seed", "task", "stamp_ns")}
            if self.ending is not None:
                self.next_meta = meta
                self.pending.append(("episode/event", msg, now_ns))
                self._finish_if_complete(now_ns)
                return
            if self.open:  # its end event never came: keep what there is, marked incomplete
                self.paths.append(self.recorder.close())
            self._start(meta)
        self.write("episode/event", msg, now_ns)
        if kind == "end" and self.open and self.ending is None:
            outcome = {k: event.get(k) for k in ("success", "return", "length", "reason")}
            self.ending = _Ending(int(event.get("stamp_ns", 0)), int(event.get("length", 0)), outcome,
                                  now_ns + self.grace_ns)
            self._finish_if_complete(now_ns)

    # ---- messages ----
    def write(self, topic: str, msg, now_ns: int) -> None:
        if not self.open and not self.events_seen and topic == "observation":
            self._start({"episode": None, "seed": None, "task": self.task,
                         "source": "observations without episode events"})
        if self.ending is not None and not self._belongs_to_ending(topic, msg):
            self.pending.append((topic, msg, now_ns))
            return
        if not self.open:
            self.dropped += 1
            return
        self.recorder.write(topic, msg, now_ns)
        if topic == "reward":
            self.rewards += 1
        if self.ending is not None:
            self._finish_if_complete(now_ns)

    def _belongs_to_ending(self, topic: str, msg) -> bool:
        if topic == "joint_states":
            stamp = stamp_to_ns(msg.header.stamp)
            if stamp <= self.ending.end_stamp_ns:
                self.ending.last_joint_ns = max(self.ending.last_joint_ns, stamp)
                return True
            return False
        if topic == "reward":
            return self.rewards < self.ending.length
        return self.next_meta is None  # e.g. the `finished` event after the last episode

    # ---- lifecycle ----
    def poll(self, now_ns: int) -> None:
        if self.ending is not None and now_ns >= self.ending.deadline_ns:
            self._finalise(now_ns)

    def _finish_if_complete(self, now_ns: int) -> None:
        e = self.ending
        if self.rewards >= e.length and e.last_joint_ns >= e.end_stamp_ns and self.next_meta is not None:
            self._finalise(now_ns)

    def _start(self, meta: dict) -> None:
        self.recorder.start_episode(meta)
        self.rewards = 0

    def _finalise(self, now_ns: int) -> None:
        ending, self.ending = self.ending, None
        if ending is not None and self.open:
            self.paths.append(self.recorder.end_episode(ending.outcome))
        meta, pending, self.next_meta, self.pending = self.next_meta, self.pending, None, []
        if meta is None:
            self.dropped += len(pending)  # after the last episode: nothing to file them under
            return
        self._start(meta)
        for topic, msg, log_ns in pending:
            self.write(topic, msg, log_ns)

    def close(self, now_ns: int = 0) -> Path | None:
        """Finish the ended episode; one still running is kept as `.incomplete.mcap` by the recorder."""
        if self.ending is not None:
            self._finalise(now_ns)
        return self.recorder.close()
