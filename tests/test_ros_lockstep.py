"""Evaluation through ROS (sim_bridge + policy_node processes, lockstep) == in-process evaluation."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from ros_helpers import ENV, RosGraph, tiny_checkpoint
from std_msgs.msg import String

from preflow_ros.bags.reader import episode_files, read_episode
from preflow_ros.graph.private_graph import ends_of
from preflow_ros.interface import conversions, topics
from trainer.evaluation import evaluate
from trainer.policy import Policy

SEED, EPISODES = 7, 3


class RecordingPolicy:
    """The real Policy, keeping every observation it was shown and every chunk it returned."""

    def __init__(self, policy):
        self.policy, self.obs, self.chunks = policy, [], []
        self.env = policy.env

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def decide(self, obs):
        d = self.policy.decide(obs)
        self.obs.append(np.asarray(obs, dtype=np.float64))
        self.chunks.append(d.chunk)
        return d


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")


def in_process(checkpoint):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the node runs with one thread; keep the arithmetic identical
    try:
        policy = RecordingPolicy(Policy.load(checkpoint))
        result = evaluate(policy, ENV, episodes=EPISODES, seed=SEED, progress=False)
    finally:
        torch.set_num_threads(threads)
    return result, policy


def test_ros_lockstep_matches_in_process_evaluation(tmp_path, checkpoint):
    """Sequences come from the policy node's own bags (every observation it answered and chunk it
    sent, in order); a test subscriber could miss a depth-1 observation on a loaded machine."""
    with RosGraph(tmp_path) as g:
        g.start("policy_node", checkpoint=str(checkpoint), record_dir=str(tmp_path / "bags"))
        g.start("sim_bridge", episodes=EPISODES, seed=SEED)
        assert g.observer.spin_until(g.observer.finished, timeout=120), g.log("sim_bridge")[-2000:]
        # The counters are final once the last episode ended: take the reports published after that.
        assert g.observer.wait_for_diagnostics("policy_node", "sim_bridge"), g.log("policy_node")[-2000:]
        policy_diag, bridge_diag = g.observer.diagnostics["policy_node"], g.observer.diagnostics["sim_bridge"]
        # A monitor that joins after the run gets only the latest event (TRANSIENT_LOCAL, depth 1): the finished
        # event, which repeats every end, so it still learns all outcomes.
        late = []
        g.observer.subscribe(topics.EPISODE_EVENT, String, late.append)
        assert g.observer.spin_until(lambda: late, timeout=30)
        late_events = [conversions.event_from_msg(m) for m in late]
        assert [e["event"] for e in late_events] == ["finished"]
        assert ends_of(late_events) == g.observer.ends()
        assert [e["episode"] for e in ends_of(late_events)] == list(range(EPISODES))
        assert g.stop("policy_node") == 0 and g.stop("sim_bridge") == 0

    expected, recorded = in_process(checkpoint)
    episodes = [read_episode(p) for p in episode_files(tmp_path / "bags")]
    assert [e.episode["seed"] for e in episodes] == [SEED + i for i in range(EPISODES)]
    assert all(e.complete for e in episodes)
    assert [int(e.outcome["success"]) for e in episodes] == expected.successes
    assert np.mean([e.outcome["length"] for e in episodes]) == expected.mean_episode_length
    assert np.mean([e.outcome["return"] for e in episodes]) == expected.mean_return

    # Every decision: the same observation in and a bit-identical chunk out, in the same order.
    ros_obs = np.concatenate([e.obs for e in episodes])
    ros_chunks = np.concatenate([e.chunks for e in episodes])
    assert ros_obs.shape[0] == len(recorded.obs) and ros_chunks.shape[0] == len(recorded.chunks)
    assert np.array_equal(ros_obs, np.stack(recorded.obs))
    assert np.array_equal(ros_chunks.astype(np.float32), np.stack(recorded.chunks))
    assert all(np.all(np.diff(e.obs_stamp_ns) > 0) for e in episodes)

    assert policy_diag.get("late_episode_start", "0") == "0"
    assert int(policy_diag["chunks"]) == len(recorded.chunks)
    rejected = {k: v for k, v in {**policy_diag, **bridge_diag}.items() if k.startswith("rejected_")}
    assert not rejected, rejected
