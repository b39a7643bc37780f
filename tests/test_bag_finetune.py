"""Episode bags -> chunk transitions -> a fine-tuned checkpoint (`preflow finetune --checkpoint --bags`),
and the deploy/record/fine-tune loop (`preflow improve`) over real ROS."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bag_helpers import record_inprocess
from ros_helpers import ENV, tiny_checkpoint

from trainer.data.episodes import RecordedEpisode, decision_transitions

DT = 50_000_000
GAMMA = 0.9


def episode(steps: int, decisions: list[int], terminated: bool, ended: bool = True, executed=None, h: int = 3):
    rng = np.random.default_rng(0)
    return RecordedEpisode(decision_obs=rng.standard_normal((len(decisions), 4)),
                           decision_stamp_ns=np.asarray(decisions) * DT + 10 ** 9,
                           chunks=rng.uniform(-1, 1, (len(decisions), h, 2)), rewards=-np.ones(steps),
                           dt_ns=DT, executed=executed, ended=ended, terminated=terminated)


@pytest.mark.unit
def test_lockstep_transitions_follow_the_online_buffer_semantics():
    ep = episode(8, [0, 3, 6], terminated=True)  # 3 + 3 + 2 steps, terminated at the last
    t, stats = decision_transitions(ep, horizon=3, discount=GAMMA)
    assert stats.transitions == 3 and stats.executed_from == "action_chunk"
    assert np.allclose(t["rewards"], [-(1 + GAMMA + GAMMA ** 2)] * 2 + [-(1 + GAMMA)])
    assert t["valid"].tolist() == [1, 1, 0] and t["masks"].tolist() == [1, 1, 0]
    assert t["terminals"].tolist() == [0, 0, 1]
    assert np.allclose(t["next_observations"][:2], ep.decision_obs[1:])
    assert np.allclose(t["actions"][2].reshape(3, 2)[:2], ep.chunks[2][:2]) and not t["actions"][2][4:].any()


@pytest.mark.unit
def test_a_truncated_episode_drops_its_last_decision_and_keeps_bootstrapping():
    t, stats = decision_transitions(episode(9, [0, 3, 6], terminated=False), horizon=3, discount=GAMMA)
    assert stats.transitions == 2 and stats.no_next_observation == 1
    assert t["masks"].tolist() == [1, 1] and t["valid"].tolist() == [1, 1]


@pytest.mark.unit
def test_realtime_transitions_use_what_was_executed_not_what_was_proposed():
    executed = np.zeros((6, 2))
    executed[1] = [0.5, -0.5]           # a held zero at step 0, a skipped point after it
    ep = episode(6, [0, 3], terminated=True, executed=executed)
    t, stats = decision_transitions(ep, horizon=3, discount=GAMMA)
    assert stats.executed_from == "executed_action"
    assert np.allclose(t["actions"][0].reshape(3, 2), executed[:3])


@pytest.mark.unit
def test_a_decision_answered_early_has_no_next_observation_and_is_dropped():
    t, stats = decision_transitions(episode(9, [0, 2, 5], terminated=False), horizon=3, discount=GAMMA)
    assert stats.no_next_observation >= 1 and stats.transitions <= 1


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two real episodes (tiny policy, real env) recorded the way the nodes record them."""
    from preflow_ros.bags.writer import EpisodeRecorder, make_run_meta
    from preflow_ros.policy_runtime import PolicyRuntime
    from sim_bridge.episode import EpisodeRunner
    from trainer.policy import Policy

    root = tmp_path_factory.mktemp("bags")
    ckpt = tiny_checkpoint(root / "ckpt")
    rec = EpisodeRecorder(root / "bags", make_run_meta(ckpt, {}))
    runtime, runner = PolicyRuntime(Policy.load(ckpt), warn=lambda _: None), EpisodeRunner(ENV, 0)
    for _ in range(2):
        record_inprocess(rec, runtime, runner, max_steps=60)
    rec.close()
    return ckpt, root / "bags"


def _expect(ckpt, **kw):
    from preflow_ros.bags.transitions import FAMILY_KEYS, Expectation
    from trainer.checkpoint import read_config

    cfg = read_config(ckpt)
    return Expectation(ENV, 28, 5, {k: cfg[k] for k in FAMILY_KEYS}, **kw)


def test_real_bags_become_transitions_from_the_executed_actions(recorded):
    from preflow_ros.bags.transitions import load_bag_transitions

    ckpt, bags = recorded
    arrays, report = load_bag_transitions(bags, _expect(ckpt), horizon=5, discount=0.99, include_incomplete=True)
    assert {u["actions_from"] for u in report.used} == {"executed_action"}
    assert report.transitions == len(arrays["observations"]) > 0
    assert arrays["actions"].shape[1] == 25 and np.isfinite(arrays["actions"]).all()


def test_unfit_bags_are_refused_by_name_or_skipped_when_asked(recorded, tmp_path):
    from bag_helpers import observation_msg, scalar_msg

    from preflow_ros.bags.layout import BagError
    from preflow_ros.bags.transitions import load_bag_transitions
    from preflow_ros.bags.writer import EpisodeRecorder

    ckpt, bags = recorded
    other = _expect(ckpt)
    other.env = "cube-single-play-singletask-task2-v0"
    with pytest.raises(BagError, match="recorded on task cube-single-play-singletask-task1-v0"):
        load_bag_transitions(bags, other, 5, 0.99, include_incomplete=True)
    family = _expect(ckpt)
    family.family = {**family.family, "horizon": 4}
    with pytest.raises(BagError, match="another family"):
        load_bag_transitions(bags, family, 5, 0.99, include_incomplete=True)
    family.accept_other_checkpoints = True
    assert load_bag_transitions(bags, family, 5, 0.99, include_incomplete=True)[1].transitions > 0

    bad_dir = tmp_path / "bad"
    rec = EpisodeRecorder(bad_dir, {"params": {}})
    rec.start_episode({"episode": 0, "seed": 0, "task": ENV})
    rec.write("observation", observation_msg(np.full(28, np.nan), 10 ** 9), 1)
    rec.write("reward", scalar_msg(-1.0), 2)
    rec.end_episode({"success": False, "length": 1, "reason": "truncated"})
    before = {p.name: p.read_bytes() for p in bad_dir.iterdir()}
    with pytest.raises(BagError, match="episode_0000.mcap.*observation holds NaN/inf"):
        load_bag_transitions(bad_dir, _expect(ckpt), 5, 0.99)
    arrays, report = load_bag_transitions(f"{bad_dir},{bags}", _expect(ckpt), 5, 0.99, skip_bad=True,
                                          include_incomplete=True)
    assert len(report.skipped) == 1 and report.transitions > 0
    assert {p.name: p.read_bytes() for p in bad_dir.iterdir()} == before  # nothing recorded is touched


def test_finetune_from_bags_records_the_bags_and_resumes(recorded, tiny_dataset, tmp_path):
    from preflow_ros.bags.writer import sha256_file

    ckpt, bags = recorded
    hashes = {p.name: sha256_file(p) for p in bags.iterdir()}
    out = tmp_path / "ft"
    base = [sys.executable, "-m", "preflow_ros.cli", "finetune", "--checkpoint", str(ckpt), "--bags", str(bags),
            "--bags-incomplete", "--dataset-path", str(tiny_dataset), "--out", str(out), "--no-progress",
            "--eval_episodes", "0", "--threads", "1", "--save_interval", "5", "--log_interval", "5"]
    r = subprocess.run(base + ["--steps", "10"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run(base + ["--steps", "20", "--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    config = json.loads((out / "checkpoint" / "config.json").read_text())
    assert config["step"] == 20 and config["agent"]["hidden"] == [32, 32]
    used = config["provenance"]["bags"]["used"]
    assert {Path(u["file"]).name: u["sha256"] for u in used}.items() <= hashes.items()
    assert {p.name: sha256_file(p) for p in bags.iterdir()} == hashes


def test_finetune_refuses_to_change_the_networks(recorded, tmp_path):
    ckpt, bags = recorded
    r = subprocess.run([sys.executable, "-m", "preflow_ros.cli", "finetune", "--checkpoint", str(ckpt), "--bags",
                        str(bags), "--bags-incomplete", "--out", str(tmp_path / "x"), "--steps", "1",
                        "--agent.hidden", "64,64"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "changes the networks" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("argv,message", [
    (["finetune", "--bags", "bags/sample", "--steps", "5"], "needs --checkpoint"),
    (["train", "--bags", "bags/sample", "--steps", "5"], "unknown config key 'bags'"),
])
def test_bags_without_a_checkpoint_are_one_error_line(tmp_path, argv, message):
    """Once an UnboundLocalError traceback (no dataset, no checkpoint): now one line, exit 2, no run dir."""
    out = tmp_path / "x"
    r = subprocess.run([sys.executable, "-m", "preflow_ros.cli", *argv, "--out", str(out)], capture_output=True,
                       text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not out.exists()


@pytest.mark.ros
def test_improve_runs_rounds_over_ros_and_resumes(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    cmd = [sys.executable, "-m", "preflow_ros.cli", "improve", "--checkpoint", str(ckpt), "--rounds", "2",
           "--episodes", "1", "--steps", "3", "--eval-episodes", "1", "--out", str(tmp_path / "imp")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rounds = (tmp_path / "imp" / "rounds.csv").read_text().splitlines()
    assert len(rounds) == 4 and rounds[2].startswith("1,improve,") and rounds[3].startswith("2,improve,")
    assert (tmp_path / "imp" / "rounds.png").stat().st_size > 5000
    bag = next((tmp_path / "imp" / "round_00" / "serve" / "bags").glob("episode_*.mcap"))
    mtime = bag.stat().st_mtime_ns
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)  # finished rounds are not redone
    assert r.returncode == 0 and bag.stat().st_mtime_ns == mtime
    final = json.loads((tmp_path / "imp" / "round_01" / "train" / "checkpoint" / "config.json").read_text())
    assert len(final["provenance"]["bags"]["used"]) == 2  # both rounds' episodes


def test_union_sampler_uniform_or_with_a_fixed_recorded_share(tiny_dataset):
    import torch

    from trainer.data.dataset import ChunkSampler, load_task_datasets
    from trainer.data.episodes import DecisionBuffer, UnionSampler

    offline = ChunkSampler.from_arrays(load_task_datasets(ENV, str(tiny_dataset))[0], 5, 0.99)
    t, _ = decision_transitions(episode(30, list(range(0, 30, 5)), terminated=True, h=5), 5, 0.99)
    t = {**t, "observations": np.full((len(t["rewards"]), 28), 7.0, np.float32),
         "next_observations": np.full((len(t["rewards"]), 28), 7.0, np.float32),
         "actions": np.zeros((len(t["rewards"]), 25), np.float32)}  # the offline data's shapes
    recorded = DecisionBuffer(t)
    share = UnionSampler(offline, recorded, recorded_share=0.5).sample(400, torch.Generator().manual_seed(0))
    assert (share["observations"][:, 0] == 7.0).sum() == 200
    uniform = UnionSampler(offline, recorded).sample(4000, torch.Generator().manual_seed(0))
    expected = 4000 * recorded.size / (offline.size - 4 + recorded.size)
    assert abs(int((uniform["observations"][:, 0] == 7.0).sum()) - expected) < 5 * expected ** 0.5 + 5
