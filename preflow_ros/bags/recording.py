"""Which episode bag each received message goes to (the policy node's use of `EpisodeRecorder`).

The node's own traffic (observations it answered, its chunks and trace, the events) arrives in
order. The bridge's step topics (`joint_states`, `reward`) arrive independently and may lag:
rclpy takes one message per subscription per executor cycle, and the policy's decisions hold
the executor. So the boundary between two episodes is decided by content, not arrival:

- `joint_states` carry the sim-time stamp: stamps up to the `end` event's `stamp_ns` belong to
  the ending episode (the sim clock never repeats across episodes); `executed_action` is stamped
  with the state before its step, so stamps below the end's belong to it;
- `reward` is unstamped but ordered: the ending episode takes rewards until it holds `length`.

While an ended episode still waits for such stragglers, whatever belongs to later episodes is
held in memory; the old bag is finalised once complete (or `grace_ns` after its end), then the
held messages are replayed in order into the next one. Without any episode events (a real robot
speaking only observation/action_chunk) one episode opens at the first observation and closes at
shutdown. Log times are the node's receive clock, like `ros2 bag record`; messages keep their
header stamps.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from preflow_ros.interface import topics
from preflow_ros.interface.conversions import stamp_to_ns


@dataclass
class _Ending:
    end_stamp_ns: int
    length: int
    outcome: dict
    deadline_ns: int


def _meta(event: dict) -> dict:
    return {k: event.get(k) for k in ("episode", "seed", "task", "stamp_ns")}


class EpisodeRecording:
    def __init__(self, recorder, task: str, grace_ns: int = 1_000_000_000):
        self.recorder, self.task, self.grace_ns = recorder, task, grace_ns
        self.ending: _Ending | None = None
        self.held: list = []          # (topic, msg, log_ns, event or None) for after the ending episode
        self.rewards = 0              # rewards in the open episode
        self.executed = 0             # executed actions in the open episode
        self.executed_seen = False    # the bridge publishes executed_action: wait for them too
        self.last_joint_ns = -1       # newest joint_states stamp in the open episode
        self.events_seen = False
        self.paths: list[Path] = []
        self.dropped = 0              # messages that arrived with no episode to put them in

    @property
    def open(self) -> bool:
        return self.recorder.episode_open

    # ---- input ----
    def on_event(self, event: dict, msg, now_ns: int) -> None:
        self.events_seen = True
        if self.ending is not None and (event["event"] == "start" or self._holding):
            self.held.append((topics.EPISODE_EVENT, msg, now_ns, event))
            self._finish_if_complete(now_ns)
            return
        if event["event"] == "start":
            if self.open:  # its end event never came: keep what there is, marked incomplete
                self.paths.append(self.recorder.close())
            self._start(_meta(event))
        self._put(topics.EPISODE_EVENT, msg, now_ns)
        if event["event"] == "end" and self.open:
            outcome = {k: event.get(k) for k in ("success", "return", "length", "reason")}
            self.ending = _Ending(int(event.get("stamp_ns", 0)), int(event.get("length", 0)), outcome,
                                  now_ns + self.grace_ns)
            self._finish_if_complete(now_ns)

    def write(self, topic: str, msg, now_ns: int) -> None:
        if not self.open and not self.events_seen and topic == topics.OBSERVATION:
            self._start({"episode": None, "seed": None, "task": self.task,
                         "source": "observations without episode events"})
        if self.ending is not None and not self._belongs_to_ending(topic, msg):
            self.held.append((topic, msg, now_ns, None))
            return
        self._put(topic, msg, now_ns)
        if self.ending is not None:
            self._finish_if_complete(now_ns)

    def poll(self, now_ns: int) -> None:
        if self.ending is not None and now_ns >= self.ending.deadline_ns:
            self._finalise()

    def close(self) -> Path | None:
        """Finish the ended episode; one still running is kept as `.incomplete.mcap` by the recorder."""
        while self.ending is not None:
            self._finalise()
        return self.recorder.close()

    # ---- routing ----
    @property
    def _holding(self) -> bool:
        return any(event is not None and event["event"] == "start" for *_, event in self.held)

    def _belongs_to_ending(self, topic: str, msg) -> bool:
        if topic == topics.JOINT_STATES:
            return stamp_to_ns(msg.header.stamp) <= self.ending.end_stamp_ns
        if topic == topics.EXECUTED_ACTION:  # stamped with the state before the step
            return stamp_to_ns(msg.header.stamp) < self.ending.end_stamp_ns
        if topic == topics.REWARD:
            return self.rewards < self.ending.length
        return not self._holding  # e.g. the `finished` event after the last episode

    def _put(self, topic: str, msg, now_ns: int) -> None:
        if not self.open:
            self.dropped += 1
            return
        self.recorder.write(topic, msg, now_ns)
        if topic == topics.REWARD:
            self.rewards += 1
        elif topic == topics.EXECUTED_ACTION:
            self.executed, self.executed_seen = self.executed + 1, True
        elif topic == topics.JOINT_STATES:
            self.last_joint_ns = max(self.last_joint_ns, stamp_to_ns(msg.header.stamp))

    # ---- lifecycle ----
    def _finish_if_complete(self, now_ns: int) -> None:
        e = self.ending
        executed_done = not self.executed_seen or self.executed >= e.length
        if self._holding and self.rewards >= e.length and self.last_joint_ns >= e.end_stamp_ns and executed_done:
            self._finalise()

    def _start(self, meta: dict) -> None:
        self.recorder.start_episode(meta)
        self.rewards, self.executed, self.last_joint_ns = 0, 0, -1

    def _finalise(self) -> None:
        """Close the ending episode, then replay what was held, in arrival order."""
        ending, self.ending = self.ending, None
        if self.open:
            self.paths.append(self.recorder.end_episode(ending.outcome))
        held, self.held = self.held, []
        first_start = next((i for i, (*_, ev) in enumerate(held) if ev is not None and ev["event"] == "start"), None)
        if first_start is None:
            self.dropped += len(held)  # after the last episode: nothing to file them under
            return
        self._start(_meta(held[first_start][3]))
        for i, (topic, msg, log_ns, event) in enumerate(held):
            if i == first_start:
                self._put(topic, msg, log_ns)
            elif event is not None:
                self.on_event(event, msg, log_ns)
            else:
                self.write(topic, msg, log_ns)
