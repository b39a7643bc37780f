"""The episode bag layout in one place: what `bags.writer` writes and `bags.reader` reads back.

Both import this module and not each other (the raw record reading they share is `bags.raw`). No
I/O and no heavy imports, so anything may import it: the MCAP profile, the file names of an
episode's life, the metadata records and their JSON encoding, the topic each field of the
read-back episode comes from (names from `preflow_ros.interface.topics`), and `BagError`. The full layout,
in words: bags/README.md.
"""
from __future__ import annotations

import json

from preflow_ros.interface import topics
from trainer.errors import UserError

PROFILE = "ros2"  # MCAP header profile of rosbag2's MCAP plugin

# Files: `episode_NNNN.mcap` once finished; `.partial` appended while open (or left by a crash);
# `episode_NNNN.incomplete.mcap` for an episode that never ended (closed early or recovered).
SUFFIX = ".mcap"
PARTIAL_SUFFIX = ".partial"
INCOMPLETE_SUFFIX = ".incomplete" + SUFFIX

# MCAP metadata records. PReFlow's own keep the whole dict as JSON under JSON_KEY (plus its scalars
# as strings, for tools); `rosbag2` is the plugin's record, its YAML under ROSBAG2_KEY.
RUN_RECORD = "preflow/run"          # checkpoint identity + config + node params (bags.writer.make_run_meta)
EPISODE_RECORD = "preflow/episode"  # episode index, seed, task, first stamp
OUTCOME_RECORD = "preflow/outcome"  # complete, success, return, length, reason
ROSBAG2_RECORD = "rosbag2"
ROSBAG2_KEY = "serialized_metadata"
JSON_KEY = "json"
# rosbag2 `custom_data` entries: the episode, outcome and checkpoint for tools that read only that.
CUSTOM_EPISODE, CUSTOM_OUTCOME, CUSTOM_SHA256 = "preflow.episode", "preflow.outcome", "preflow.checkpoint_sha256"
# The recorder's own topic: the metadata records again, as std_msgs/String JSON, for tools that only
# see topics. Only bags carry it; no node publishes or subscribes to it.
META_TOPIC = "episode/meta"

# Which topic fills which field of the read-back episode (`bags.reader.Episode`); each topic is found
# by its relative name under whatever namespace the bag was recorded in.
EPISODE_FIELDS: dict[str, tuple[str, ...]] = {
    topics.OBSERVATION: ("obs", "obs_names", "obs_stamp_ns", "obs_log_ns"),
    topics.ACTION_CHUNK: ("chunks", "action_names", "chunk_stamp_ns", "chunk_log_ns", "chunk_dt"),
    topics.PROPOSALS: ("proposals",),
    topics.Q_VALUES: ("q_values", "selected"),  # selected: the dim label, `topics.selected_label`
    topics.REFINEMENT: ("refinement",),
    topics.LATENCY: ("latency", "latency_log_ns"),
    topics.REWARD: ("rewards", "reward_log_ns"),
    topics.JOINT_STATES: ("joint_names", "joint_positions", "joint_log_ns"),
    topics.EXECUTED_ACTION: ("executed", "executed_stamp_ns"),
    topics.EPISODE_EVENT: ("events",),
}
# The rest of the episode comes from the metadata records and the file itself.
RECORD_FIELDS = ("complete", "run", "episode", "outcome", "rosbag2")


class BagError(UserError, ValueError):
    """A bag that cannot be written or read: missing, corrupt, not rosbag2 MCAP, or misused recorder."""


def metadata_record(payload: dict) -> dict[str, str]:
    """MCAP metadata maps str->str: the whole dict as JSON, plus scalar fields for humans/tools."""
    flat = {k: str(v) for k, v in payload.items() if isinstance(v, (str, int, float, bool)) and k != JSON_KEY}
    return {JSON_KEY: json.dumps(payload, sort_keys=True), **flat}


def metadata_payload(record: dict[str, str]) -> dict:
    """The dict a `metadata_record` holds (a record of another writer comes back as its raw map)."""
    if JSON_KEY in record:
        try:
            return json.loads(record[JSON_KEY])
        except json.JSONDecodeError:
            pass
    return dict(record)

