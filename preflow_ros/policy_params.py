"""The policy node's parameters, declared once: names, defaults, descriptions, choices and bounds (`PARAMS`).
A parameter that overrides a policy knob takes the knob's description from its config field (trainer/config.py,
trainer/agents/knobs.py; trainer/field_help.py) and adds only what its unset value means.

No ROS here, so whatever must know what a parameter meant can read it: the node declares and reads the table
(preflow_ros/policy_node.py through preflow_ros/managed_node.py), `config/policy_node.yaml` is generated from it
(scripts/write_param_files.py; a test keeps the two equal), and replay reads a bag's recorded values over these
defaults (`recorded_params`), so a bag written before a parameter existed replays with the value the node had then.
What the values do to a decision (the policy's overrides, the runtime, the limits) is
preflow_ros/policy_runtime.py's `load_policy` and `PolicyRuntime.from_params`, which both call.

Durations share one rule: 0 is off (no timeout, no minimum, no wait, no age bound) and a negative value, where a
parameter allows one, is derived from the policy or the node's own measurements (`observation_timeout`: two chunk
lengths; `inference_delay`, in control steps: the p99 decision latency).
"""
from __future__ import annotations

from types import SimpleNamespace

from preflow_ros.interface.commands import INTERFACES
from preflow_ros.interface.params import Param
from trainer.config import AgentConfig, TrainConfig
from trainer.execution import NODE_STRATEGIES
from trainer.field_help import choices_of, help_of

PARAMS = (
    Param("checkpoint", "", "a shipped policy's name (preflow eval --list-policies) or a checkpoint directory; "
                            "'' = the embedded default policy"),
    Param("num_proposals", 0, help_of(AgentConfig, "num_proposals", unset="0 = the checkpoint's"), min=0),
    Param("delta", -1.0, help_of(AgentConfig, "delta", unset="for FEdit it sets edit_scale; negative = the "
                                                             "checkpoint's")),
    Param("selection", "", help_of(AgentConfig, "selection", unset="'' = the checkpoint's"),
          choices=("", *choices_of(AgentConfig, "selection"))),
    Param("seed", 0, "noise seed used until an episode start event reseeds the policy"),
    Param("device", "cpu", help_of(TrainConfig, "device", unset="default cpu, not auto: a controller should not "
                                                                "move to a GPU because one appeared")),
    Param("torch_threads", 1, help_of(TrainConfig, "threads", unset="1 holds up on a shared machine "
                                                                    "(docs/reliability.md)"), min=0),
    Param("precision", "fp32", help_of(AgentConfig, "precision", unset="the checkpoint's is not used"),
          choices=choices_of(AgentConfig, "precision")),
    Param("record_dir", "", "directory for one MCAP bag per episode; '' = no recording"),
    Param("record_flush_period", 1.0, "seconds between bag flushes: the most of an open episode a crash loses",
          min=0.01),
    Param("rerun_mode", "off", "Rerun view of proposals/refinements", choices=("off", "live", "file")),
    Param("rerun_path", "", "rerun_mode file: the .rrd path ('' = <record_dir or .>/preflow.rrd)"),
    Param("strict_labels", False, "reject observations whose labels differ from the policy's (else warn once)"),
    Param("stats_period", 10.0, "seconds between latency log lines", min=0.1),
    Param("execution", "naive", "chunk overlap under inference delay (docs/realtime.md): naive answers each "
                                "observation as it is; replace / rtc start the chunk with the actions that run "
                                "while it is computed and continue them (run the bridge with request_lead = d)",
          choices=NODE_STRATEGIES),
    Param("inference_delay", -1, "replace/rtc: control steps d from an observation to its chunk's first "
                                 "executable point; 0 = none; -1 = this node's p99 decision latency in steps",
          min=-1),
    Param("min_decision_ms", 0.0, "publish no sooner than this after an observation arrives: emulates a slower "
                                  "computer for tests and demos (blocks this node's executor meanwhile); 0 = off",
          min=0.0),
    Param("observation_timeout", -1.0, "seconds without a fresh observation inside an episode before one hold "
                                       "chunk is sent (watchdog); 0 = off; negative = two chunk lengths (2 h dt: "
                                       "0.5 s at 20 Hz, h = 5)", min=-1.0),
    Param("max_observation_age", 0.0, "seconds: an observation stamped further in the past than this (by the "
                                      "node's clock; use_sim_time follows /clock) is answered with a hold; 0 = off",
          min=0.0),
    Param("action_lower", None, "per-dimension lower bounds of sent actions (one value or one per dimension); "
                                "unset = the checkpoint's action bounds", numbers=True, example=(-1.0,) * 5),
    Param("action_upper", None, "per-dimension upper bounds of sent actions; unset = the checkpoint's", numbers=True,
          example=(1.0,) * 5),
    Param("max_action_change", None, "bound on |a_k - a_(k-1)| between consecutive sent actions, inside a chunk "
                                     "and across the switch (one value or one per dimension); unset = none",
          numbers=True, example=(0.5,)),
    Param("observation_spec", "flat", "where the observation comes from: flat (the whole vector in one JointState on "
                                      "observation, one decision per message), standard (the sim bridge's standard "
                                      "topics) or a spec YAML file (docs/ros.md#on-your-robot): decisions on the "
                                      "node's control clock"),
    Param("command_interface", "chunk", "what a decision is sent as: chunk (JointTrajectory of actions, per "
                                        "decision), twist / pose (TwistStamped / PoseStamped per control tick, "
                                        "gripper on command/gripper), joint_trajectory (absolute joint positions "
                                        "per decision); all but chunk need an observation_spec", choices=INTERFACES),
    Param("command_frame", "world", "frame_id of twist commands (OGBench's actions move the effector in the world "
                                    "frame: the robot base at the origin)"),
    Param("observation_wait", 0.01, "with a spec: seconds a deciding tick waits for every stamped source to reach "
                                    "the tick's time before it decides on the newest it has (lockstep: a simulator's "
                                    "state and clock arrive in either order); 0 = off", min=0.0),
    Param("markers", True, "publish policy/proposal_markers (visualization_msgs/MarkerArray) per decision"),
    Param("marker_frame", "world", "frame_id of the markers (OGBench's world frame: the robot base at the origin)"),
    Param("autostart", True, "configure and activate on start (as a lifecycle manager would)", fixed=True),
    Param("diagnostics_period", 1.0, "seconds between diagnostics messages (every state)", min=0.05, fixed=True),
)
# The end of config/policy_node.yaml (scripts/write_param_files.py): what a parameter file can hold beside the table.
PARAM_FILE_NOTES = (
    "QoS of any topic, by parameter (docs/ros.md#qos), e.g. a best-effort driver's joint_states read reliably:",
    "qos_overrides:",
    "  /joint_states:",
    "    subscription: {reliability: reliable, depth: 1}",
)
FIXED = {spec.name for spec in PARAMS if spec.fixed}
BY_NAME = {spec.name: spec for spec in PARAMS}


def recorded_params(recorded: dict) -> SimpleNamespace:
    """A bag's recorded node parameters over the table's defaults (names the table no longer has are kept)."""
    return SimpleNamespace(**{**{spec.name: spec.default for spec in PARAMS}, **recorded})
