"""Episode boundaries for the policy node's recorder (`preflow_ros.bag_writer.EpisodeRecorder`).

A bag opens on the bridge's `start` event and closes shortly after its `end` event: messages the
bridge published before `end` can arrive a little after it on other topics, so the file is
finalised `grace_ns` later (or at the next start, whichever is first). Without any episode events
(a real robot speaking only observation/action_chunk) an episode opens at the first observation
and closes at shutdown. Log times are the node's receive clock, like `ros2 bag record`; the
messages keep their sim-time header stamps.
"""
from __future__ import annotations

from pathlib import Path


class EpisodeRecording:
    def __init__(self, recorder, task: str, grace_ns: int = 300_000_000):
        self.recorder, self.task, self.grace_ns = recorder, task, grace_ns
        self.outcome: dict | None = None   # set between `end` and finalising
        self.deadline_ns = 0
        self.events_seen = False
        self.paths: list[Path] = []
        self.dropped = 0                   # messages that arrived with no episode open

    @property
    def open(self) -> bool:
        return self.recorder.episode_open

    def on_event(self, event: dict, msg, now_ns: int) -> None:
        self.events_seen = True
        if event["event"] == "start":
            self.finalise()
            self.recorder.start_episode({k: event.get(k) for k in ("episode", "seed", "task", "stamp_ns")})
        if self.open:
            self.recorder.write("episode/event", msg, now_ns)
        if event["event"] == "end" and self.open:
            self.outcome = {k: event.get(k) for k in ("success", "return", "length", "reason")}
            self.deadline_ns = now_ns + self.grace_ns

    def write(self, topic: str, msg, now_ns: int) -> None:
        if not self.open and not self.events_seen and topic == "observation":
            self.recorder.start_episode({"episode": None, "seed": None, "task": self.task,
                                         "source": "observations without episode events"})
        if self.open:
            self.recorder.write(topic, msg, now_ns)
        else:
            self.dropped += 1

    def poll(self, now_ns: int) -> None:
        if self.outcome is not None and now_ns >= self.deadline_ns:
            self.finalise()

    def finalise(self) -> None:
        if self.outcome is not None and self.open:
            self.paths.append(self.recorder.end_episode(self.outcome))
        self.outcome = None

    def close(self) -> Path | None:
        """Finish the ended episode; one still running is kept as `.incomplete.mcap` by the recorder."""
        self.finalise()
        return self.recorder.close()
