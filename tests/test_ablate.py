"""`preflow ablate`: four (K, delta) rows of one checkpoint on the same seeded episodes, paired differences."""
import json

import numpy as np
import pytest

from trainer.cli import main
from trainer.intervals import paired_difference
from trainer.policy import Policy
from trainer.studies.ablate import settings


@pytest.mark.unit
def test_paired_difference_and_the_four_settings():
    assert paired_difference([1, 1, 1, 1], [1, 1, 1, 1]) == (0.0, 0.0, 0.0)
    mean, lo, hi = paired_difference([1, 1, 0, 1, 1, 0, 1, 1], [0, 1, 0, 0, 1, 0, 1, 0])
    assert mean == pytest.approx(3 / 8) and lo < mean < hi and hi <= 1.0
    assert [(k, d) for _, k, d in settings(8, 0.1)] == [(1, 0.0), (1, 0.1), (8, 0.0), (8, 0.1)]
    assert [label for label, _, _ in settings(1, 0.2, "edit")][1] == "edit alone"


@pytest.mark.unit
def test_the_rows_really_switch_selection_and_refinement_off():
    obs = np.zeros(Policy.load().obs_dim, dtype=np.float32)
    flow_only = Policy.load(num_proposals=1, delta=0.0).decide(obs)
    assert not flow_only.refinement.any() and flow_only.proposals.shape[0] == 1
    assert np.array_equal(flow_only.chunk, flow_only.proposals[0])
    both = Policy.load(num_proposals=4, delta=0.1).decide(obs)
    assert both.proposals.shape[0] == 4 and np.abs(both.refinement).max() > 0


@pytest.mark.slow  # a whole command end to end
def test_ablate_command_writes_rows_differences_and_table(tmp_path):
    out, table = tmp_path / "ablation.json", tmp_path / "ablation.md"
    rc = main(["ablate", "--episodes", "2", "--seed", "7", "--num-proposals", "3", "--also", "2:0,3:0", "--no-progress",
               "--json", str(out), "--markdown", str(table)])
    assert rc == 0
    result = json.loads(out.read_text())
    assert [(r["K"], r["delta"]) for r in result["rows"]] == [(1, 0.0), (1, result["delta"]), (3, 0.0), (2, 0.0),
                                                               (3, result["delta"])]  # 3:0 is already a row
    assert all(len(r["successes"]) == 2 and 0 <= r["success"] <= 1 for r in result["rows"])
    assert len(result["paired_differences"]) == 3
    assert "| 3 | 0 |" in table.read_text() and "--seed 7 --also 2:0" in table.read_text()


@pytest.mark.slow  # a tiny run's snapshots through the whole command
def test_ablate_over_training_writes_a_row_per_snapshot_and_setting(tiny_dataset, tmp_path):
    import csv

    from conftest import tiny_config

    from trainer.train import train

    run = tmp_path / "run"
    train(tiny_config(tiny_dataset, run, steps=4, save_interval=4, snapshot_interval=2, eval_episodes=0),
          progress=False)
    out = tmp_path / "curve"
    assert main(["ablate", "--checkpoint", str(run), "--all-snapshots", "--min-step", "3", "--episodes", "1",
                 "-K", "2", "--delta", "0.1", "--no-progress", "--out", str(out)]) == 0
    with open(out / "ablation.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["step"], r["K"], r["delta"]) for r in rows] == [("4", "1", "0.0"), ("4", "1", "0.1"),
                                                              ("4", "2", "0.0"), ("4", "2", "0.1")]
    assert (out / "ablation.png").stat().st_size > 0
