"""`preflow q-gain`: the policy's chunk against its behavior flow under its own critic, on real tiny runs."""
import json

import numpy as np
import pytest
import torch

from trainer.cli import main


@pytest.mark.unit
def test_tilted_rank_goes_from_a_random_chunk_to_the_best_one():
    q = torch.randn(50, 16, generator=torch.Generator().manual_seed(0))
    from trainer.studies.q_gain import tilted_rank

    assert torch.allclose(tilted_rank(q, 0.0), torch.full((50,), 15 / 32))   # uniform: the mean rank (M-1)/2M
    assert torch.allclose(tilted_rank(q, 1e4), torch.full((50,), 15 / 16))   # all weight on the best chunk
    assert (tilted_rank(q, 1.0) > 15 / 32).all()


@pytest.mark.slow
def test_best_of_k_beats_its_behavior_flow_and_k1_does_not(tiny_dataset, tiny_checkpoint):
    """Whatever the tiny critic learned, the best of 32 proposals by Q outranks most behavior chunks, and the
    behavior flow alone (K 1, delta 0) is one of them: rank near (M-1)/2M. A gain measured against the wrong
    critic, the wrong states or a different draw would break one side."""
    from trainer.policy import Policy
    from trainer.studies.q_gain import gain_per_state

    policy = Policy.load(tiny_checkpoint, num_proposals=32, delta=0.0)
    val = tiny_dataset.with_name(tiny_dataset.name.replace(".npz", "-val.npz"))
    states = np.load(val)["observations"][::10][:40].astype(np.float32)
    best = gain_per_state(policy, states, behavior_samples=32, seed=0)
    alone = gain_per_state(Policy.load(tiny_checkpoint, num_proposals=1, delta=0.0), states, 32, seed=0)
    assert best["rank"].mean() > 0.8 and (best["gain"] > 0).mean() > 0.9
    assert abs(alone["rank"].mean() - 31 / 64) < 0.12
    assert (best["spread"] > 0).all() and (best["grad"] > 0).all() and "target_rank" not in best


@pytest.mark.slow
def test_q_gain_over_a_sweep_writes_one_row_per_trial_end(tiny_dataset, tmp_path):
    from test_compare import _train

    sweep = tmp_path / "sweep"
    _train(tiny_dataset, sweep / "seed=0__method=preflow")
    _train(tiny_dataset, sweep / "seed=0__method=qam", **{"agent.method": "qam", "agent.num_proposals": 1})
    out, result = tmp_path / "gain", tmp_path / "gain.json"
    assert main(["q-gain", str(sweep), "--states", "16", "--behavior-samples", "8", "--out", str(out),
                 "--json", str(result)]) == 0
    rows = json.loads(result.read_text())["rows"]
    assert [(r["method"], r["end"]) for r in rows] == [("PReFlow (K=8)", "offline"), ("PReFlow (K=8)", "online"),
                                                       ("QAM", "offline"), ("QAM", "online")]
    assert all(r["states"] == 16 for r in rows)
    qam = [r for r in rows if r["method"] == "QAM"]
    assert all(0 <= r["target_rank"]["mean"] <= 1 for r in qam)
    assert "| QAM, seed 0 | online" in (out / "q_gain.md").read_text()
    assert main(["q-gain", str(sweep), "--states", "1"]) == 2


@pytest.mark.unit
def test_q_gain_says_clearly_when_no_trial_has_an_end(tmp_path, capsys):
    import yaml

    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "config.yaml").write_text(yaml.safe_dump({"env": "cube-double-play-singletask-task1-v0",
                                                                "steps": 4, "agent": {"method": "qam"}}))
    assert main(["q-gain", str(tmp_path)]) == 2
    assert "nothing to measure" in capsys.readouterr().err
