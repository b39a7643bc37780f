"""Every shipped policy loads by name (eval, policy_node over ROS, demo); names win over paths."""
from __future__ import annotations

import json

import pytest
from ros_helpers import RosGraph

from trainer.checkpoint import SHIPPED_POLICIES, read_config
from trainer.cli import main
from trainer.envs import parse_env_name


@pytest.mark.unit
def test_every_shipped_policy_is_a_complete_checkpoint_for_the_task_it_is_named_after():
    assert list(SHIPPED_POLICIES)[0] == "cube-single-task1"  # the embedded default
    for name, path in SHIPPED_POLICIES.items():
        cfg = read_config(name)
        spec = parse_env_name(cfg["env"])
        assert name == f"{spec.domain}-task{spec.task}", (name, cfg["env"])
        assert {p.name for p in path.iterdir()} == {"config.json", "model.safetensors"}  # policy only
        assert sum(p.stat().st_size for p in path.iterdir()) < 20_000_000
        assert cfg["num_proposals"] > 1 and cfg["delta"] > 0   # both mechanisms on by default


@pytest.mark.ros
@pytest.mark.parametrize("name", [n for n in SHIPPED_POLICIES if n != "cube-single-task1"])
def test_a_second_shipped_policy_by_name_in_eval_and_over_ros(name, tmp_path):
    out = tmp_path / "eval.json"
    assert main(["eval", "--checkpoint", name, "--episodes", "1", "--seed", "3", "--no-progress",
                 "--json", str(out)]) == 0
    env = read_config(name)["env"]
    assert json.loads(out.read_text())["env"] == env
    with RosGraph(tmp_path) as g:
        g.start("policy_node", checkpoint=name, record_dir=str(tmp_path / "bags"))
        g.start("sim_bridge", env=env, episodes=1, seed=3)
        assert g.observer.spin_until(g.observer.finished, timeout=180), g.log("policy_node")[-2000:]
        assert g.stop("policy_node") == 0 and g.stop("sim_bridge") == 0
    from preflow_ros.bags.reader import episode_files, read_episode

    ep = read_episode(episode_files(tmp_path / "bags")[0])
    assert ep.complete and ep.run["checkpoint"]["config"]["env"] == env
