"""`preflow screen`: each method's configuration chosen from offline validation curves."""
import json

import pytest
import yaml

from trainer.cli import main


def _trial(root, name, method, tau, curve, steps=20):
    run = root / name
    run.mkdir(parents=True)
    agent = {"method": method, "refinement": "flow", "num_proposals": 8 if method == "preflow" else 1, "tau": tau}
    (run / "config.yaml").write_text(yaml.safe_dump({"env": "cube-double-play-singletask-task1-v0", "steps": steps,
                                                      "seed": 0, "agent": agent}))
    rows = ["step,phase,env_steps,success"] + [f"{s},offline,0,{v}" for s, v in curve]
    (run / "eval.csv").write_text("\n".join(rows) + "\n")


@pytest.mark.unit
def test_screen_scores_the_end_of_each_curve_and_chooses_per_method(tmp_path, capsys):
    _trial(tmp_path, "a", "preflow", 3.0, [(10, 0.5), (20, 0.1)])          # lucky early, ends low: 0.30
    _trial(tmp_path, "b", "preflow", 10.0, [(10, 0.2), (20, 0.45)])        # 0.325: chosen
    _trial(tmp_path, "c", "preflow", 30.0, [(10, 0.9)])                    # still running: never chosen
    _trial(tmp_path, "d", "editor", 3.0, [(10, 0.0), (20, 0.2)])
    out = tmp_path / "md"
    assert main(["screen", str(tmp_path), "--out", str(out), "--json", str(tmp_path / "s.json")]) == 0
    result = json.loads((tmp_path / "s.json").read_text())
    assert result["chosen"] == {"PReFlow (K=8)": str(tmp_path / "b"), "FEdit": str(tmp_path / "d")}
    assert "agent.tau" in result["knobs"] and "agent.method" not in result["knobs"]
    text = (out / "screen.md").read_text()
    assert "0.90 (running)" in text and text.count("**yes**") == 2
    assert main(["screen", str(tmp_path), "--last", "0"]) == 2


@pytest.mark.unit
def test_the_rerun_grid_carries_each_chosen_configuration(tmp_path):
    """`--rerun-grid`: a sweep grid of seeds x the chosen methods, each with its chosen trial's screened knobs, which
    the sweep's grid expansion turns into one train command per cell."""
    from trainer.studies.sweep import expand_grid

    _trial(tmp_path, "a", "preflow", 3.0, [(10, 0.1), (20, 0.1)])
    _trial(tmp_path, "b", "preflow", 10.0, [(10, 0.2), (20, 0.45)])
    _trial(tmp_path, "d", "editor", 3.0, [(10, 0.0), (20, 0.2)])
    grid_file = tmp_path / "rerun" / "grid.yaml"
    assert main(["screen", str(tmp_path), "--rerun-grid", str(grid_file), "--seeds", "0,1"]) == 0
    spec = yaml.safe_load(grid_file.read_text())
    assert spec["grid"] == {"seed": [0, 1], "method": ["preflow", "editor"]}
    assert spec["per_value"]["method"]["preflow"] == {"agent.num_proposals": 8, "agent.tau": 10.0}
    assert spec["per_value"]["method"]["editor"] == {"agent.num_proposals": 1, "agent.tau": 3.0}
    assert spec["screened"]["preflow"]["run"] == str(tmp_path / "b")
    cells = expand_grid(spec["grid"], {}, {k: {str(v): o for v, o in t.items()} for k, t in spec["per_value"].items()})
    assert {"seed": "1", "method": "preflow", "agent.num_proposals": "8", "agent.tau": "10.0"} in cells
