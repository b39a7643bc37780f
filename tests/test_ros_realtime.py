"""policy_node -p execution:=replace|rtc against the sim bridge in real time with an emulated inference
delay: every chunk starts with exactly the actions the bridge executed while it was computed."""
from __future__ import annotations

import numpy as np
import pytest
from ros_helpers import RosGraph, tiny_checkpoint

from preflow_ros.bags.reader import read_episode

DELAY, DT_MS = 2, 50


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")


@pytest.mark.parametrize("execution", ["replace", "rtc"])
def test_committed_prefix_is_what_the_bridge_executed(tmp_path, checkpoint, execution):
    bags = tmp_path / "bags"
    with RosGraph(tmp_path) as g:
        # answers ~75 ms after each observation: between the first and second tick, so d = 2
        g.start("policy_node", checkpoint=str(checkpoint), record_dir=str(bags), execution=execution,
                inference_delay=DELAY, min_decision_ms=(DELAY - 0.5) * DT_MS)
        g.start("sim_bridge", episodes=1, mode="realtime", request_lead=DELAY)
        p = g.observer
        assert p.spin_until(lambda: p.events, timeout=90)
        assert p.spin_until(p.finished, timeout=90), g.log("sim_bridge")[-2000:]
        assert p.wait_for_diagnostics("policy_node")
        policy = p.diagnostics["policy_node"]
        assert g.stop("policy_node") == 0 and g.stop("sim_bridge") == 0
    assert policy["execution"] == execution and int(policy["inference_delay_steps"]) == DELAY
    ep = read_episode(bags / "episode_0000.mcap")
    executed = {int(t): a for t, a in zip(ep.executed_stamp_ns, ep.executed)}
    dt = DT_MS * 1_000_000
    checked = moving = 0
    for stamp, chunk in zip(ep.chunk_stamp_ns, ep.chunks):
        ticks = [int(stamp) + i * dt for i in range(DELAY)]
        if not all(t in executed for t in ticks):
            continue  # the episode ended inside the prefix
        ran = np.stack([executed[t] for t in ticks])
        assert np.array_equal(ran, chunk[:DELAY].astype(np.float64)), (stamp, ran, chunk[:DELAY])
        checked += 1
        moving += bool(np.abs(ran).sum())  # the previous chunk's points ran, not a hold of zeros
    assert checked >= 20  # a 200-step episode at h - d = 3 new actions per chunk: ~60 chunks
    assert moving >= checked // 2, (moving, checked)
