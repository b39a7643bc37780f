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
@pytest.mark.parametrize("names", [["a"], ["a", "b"]])
def test_every_row_of_the_screen_table_has_the_headers_cells(tmp_path, names):
    """One trial (no knob differs) or several: the markdown table's rows line up with its header."""
    for name, tau in zip(names, (3.0, 10.0)):
        _trial(tmp_path, name, "preflow", tau, [(10, 0.2), (20, 0.4)])
    out = tmp_path / "md"
    assert main(["screen", str(tmp_path), "--out", str(out)]) == 0
    rows = [line for line in (out / "screen.md").read_text().splitlines() if line.startswith("|")]
    assert len(rows) == 2 + len(names)
    assert {line.count("|") for line in rows} == {rows[0].count("|")}
    assert ("| tau |" in rows[0]) == (len(names) > 1)


@pytest.mark.unit
def test_a_knob_a_method_does_not_read_is_neither_varied_nor_shown_for_it(tmp_path):
    """FEdit has no tau and PReFlow no edit scale: their defaults are not a difference between the trials."""
    from trainer.agents import METHOD_NAMES
    from trainer.agents.knobs import OWN_KNOBS

    assert set(OWN_KNOBS) == set(METHOD_NAMES)
    _trial(tmp_path, "a", "preflow", 3.0, [(10, 0.1), (20, 0.1)])
    _trial(tmp_path, "b", "preflow", 10.0, [(10, 0.2), (20, 0.45)])
    _trial(tmp_path, "d", "editor", 7.0, [(10, 0.0), (20, 0.2)])   # its tau differs and is still no knob of FEdit
    for name, scale in (("a", 0.0), ("b", 0.0), ("d", 0.2)):
        cfg = yaml.safe_load((tmp_path / name / "config.yaml").read_text())
        cfg["agent"]["edit_scale"] = scale
        (tmp_path / name / "config.yaml").write_text(yaml.safe_dump(cfg))
    out = tmp_path / "md"
    assert main(["screen", str(tmp_path), "--out", str(out), "--json", str(tmp_path / "s.json")]) == 0
    assert json.loads((tmp_path / "s.json").read_text())["knobs"] == ["agent.num_proposals", "agent.tau"]
    rows = {line.split(" | ")[0].removeprefix("| "): line.split(" | ")
            for line in (out / "screen.md").read_text().splitlines() if line.startswith("| ")}
    tau = rows["trial"].index("tau")
    assert (rows["a"][tau], rows["b"][tau], rows["d"][tau]) == ("3.0", "10.0", "–")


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
    assert spec["per_value"]["method"]["editor"] == {"agent.num_proposals": 1}  # FEdit reads no tau
    assert spec["screened"]["preflow"]["run"] == str(tmp_path / "b")
    cells = expand_grid(spec["grid"], {}, {k: {str(v): o for v, o in t.items()} for k, t in spec["per_value"].items()})
    assert {"seed": "1", "method": "preflow", "agent.num_proposals": "8", "agent.tau": "10.0"} in cells


def test_screen_scores_finished_trials_on_their_own_validation_episodes(tiny_checkpoint, tmp_path, capsys):
    """`--episodes N`: each finished trial's offline end plays N validation episodes (the same for all), that
    score decides, and the evaluations are cached beside the run: a second screen plays nothing."""
    import shutil

    from trainer.checkpoint import read_config

    steps = int(read_config(tiny_checkpoint)["step"])
    for name, curve in (("lucky", [(steps, 0.9)]), ("plain", [(steps, 0.0)])):
        run = tmp_path / "screen" / name
        shutil.copytree(tiny_checkpoint, run / "checkpoint")
        (run / "config.yaml").write_text(yaml.safe_dump({"env": read_config(tiny_checkpoint)["env"], "steps": steps,
                                                         "online_steps": 0, "seed": 0,
                                                         "agent": {"method": "preflow", "refinement": "flow",
                                                                   "num_proposals": 1, "tau": float(len(name))}}))
        (run / "eval.csv").write_text("step,phase,env_steps,success\n" + "".join(f"{s},offline,0,{v}\n"
                                                                                 for s, v in curve))
        (run / "summary.json").write_text("{}")
    args = ["screen", str(tmp_path / "screen"), "--episodes", "2", "--seed", "10000",
            "--json", str(tmp_path / "s.json")]
    assert main(args) == 0
    result = json.loads((tmp_path / "s.json").read_text())
    assert all(t["evaluated"]["episodes"] == 2 and t["evaluated"]["seed"] == 10000 for t in result["trials"])
    # the same weights on the same episodes: equal scores, whatever the curves said
    assert len({t["score"] for t in result["trials"]}) == 1
    records = sorted((tmp_path / "screen").glob("*/screen-eval/*.json"))
    assert len(records) == 2
    written = [(r.stat().st_ino, r.stat().st_mtime_ns) for r in records]
    assert main(args) == 0
    assert [(r.stat().st_ino, r.stat().st_mtime_ns) for r in records] == written  # read back, not played again


@pytest.mark.unit
def test_equal_successes_are_decided_by_the_mean_return_of_the_same_episodes(tmp_path):
    from trainer.studies.screen import choose, load

    for name in ("a", "b"):
        _trial(tmp_path, name, "preflow", 3.0, [(10, 0.0), (20, 0.0)])
    a, b = load(tmp_path / "a"), load(tmp_path / "b")
    a.evaluated = {"success": 0.0, "mean_return": -900.0, "ci95": [0.0, 0.04]}
    b.evaluated = {"success": 0.0, "mean_return": -700.0, "ci95": [0.0, 0.04]}   # one cube placed for longer
    assert choose([a, b], last=2)["PReFlow (K=8)"] is b
    b.evaluated = {"success": 0.0, "ci95": [0.0, 0.04]}                          # an older record: no return
    assert choose([a, b], last=2)["PReFlow (K=8)"] is a


@pytest.mark.unit
def test_each_finished_trial_is_set_against_its_methods_choice_on_the_same_episodes(tmp_path):
    """The table says how clear the choice is: each other trial's success minus the chosen one's, paired by episode."""
    from trainer.studies.screen import choose, load, markdown, versus_chosen

    for name in ("a", "b", "c"):
        _trial(tmp_path, name, "preflow", {"a": 3.0, "b": 10.0, "c": 30.0}[name], [(10, 0.0), (20, 0.0)])
    a, b, c = (load(tmp_path / n) for n in "abc")
    for t, successes in ((a, [1, 1, 0, 0]), (b, [1, 0, 0, 0]), (c, [1, 1, 1, 1])):
        t.evaluated = {"success": sum(successes) / 4, "successes": successes, "ci95": [0.0, 1.0], "episodes": 4,
                       "seed": 10000}
    c.curve = c.curve[:1]                          # still training: it is neither chosen nor set against the choice
    best = choose([a, b, c], last=2)
    assert best["PReFlow (K=8)"] is a and versus_chosen(a, best) is None and versus_chosen(c, best) is None
    assert versus_chosen(b, best)["mean"] == -0.25
    rows = {line.split(" | ")[0].removeprefix("| "): line.split(" | ")
            for line in markdown([a, b, c], last=2).splitlines() if line.startswith("| ")}
    column = rows["trial"].index("− chosen (paired)")
    assert rows["b"][column].startswith("-0.25 [") and rows["a"][column] == ""


@pytest.mark.unit
def test_a_trial_acts_at_its_best_k_and_the_rerun_grid_acts_there_too(tmp_path):
    """`--proposals`: a trial is scored at its best K (the shared record rule: success, then mean return), the table
    shows every K, and the rerun grid sets the chosen trial's K, which its resumed online phase then acts at."""
    from trainer.studies.screen import best_record, choose, load, markdown, rerun_grid

    _trial(tmp_path, "a", "preflow", 3.0, [(10, 0.0), (20, 0.0)])
    _trial(tmp_path, "b", "preflow", 10.0, [(10, 0.0), (20, 0.0)])
    a, b = load(tmp_path / "a"), load(tmp_path / "b")
    record = {"ci95": [0.0, 1.0], "episodes": 4, "seed": 10000, "successes": [0, 1, 0, 0]}
    a.by_k = {1: {**record, "K": 1, "success": 0.25, "mean_return": -500.0},
              8: {**record, "K": 8, "success": 0.25, "mean_return": -400.0}}
    b.by_k = {1: {**record, "K": 1, "success": 0.5, "mean_return": -600.0},
              8: {**record, "K": 8, "success": 0.0, "mean_return": -300.0}}
    for t in (a, b):
        t.evaluated = best_record(t.by_k.values())
    assert a.evaluated["K"] == 8 and b.evaluated["K"] == 1  # a tie on success goes to the return
    assert choose([a, b], last=2)["PReFlow (K=8)"] is b
    grid = rerun_grid([a, b], last=2, seeds=[0, 1])
    assert grid["per_value"]["method"]["preflow"] == {"agent.tau": 10.0, "agent.num_proposals": 1}
    rows = {line.split(" | ")[0].removeprefix("| "): line.split(" | ")
            for line in markdown([a, b], last=2).splitlines() if line.startswith("| ")}
    assert rows["b"][rows["trial"].index("by K")] == "K 1: 0.50 · K 8: 0.00"
    assert rows["b"][rows["trial"].index("acting K")] == "1"


def test_screen_plays_each_k_of_the_list_once_and_caches_each(tiny_checkpoint, tmp_path):
    import shutil

    from trainer.checkpoint import read_config

    steps = int(read_config(tiny_checkpoint)["step"])
    run = tmp_path / "screen" / "only"
    shutil.copytree(tiny_checkpoint, run / "checkpoint")
    (run / "config.yaml").write_text(yaml.safe_dump({"env": read_config(tiny_checkpoint)["env"], "steps": steps,
                                                     "online_steps": 0, "seed": 0,
                                                     "agent": {"method": "preflow", "refinement": "flow",
                                                               "num_proposals": 4}}))
    (run / "eval.csv").write_text(f"step,phase,env_steps,success\n{steps},offline,0,0.0\n")
    (run / "summary.json").write_text("{}")
    out = tmp_path / "s.json"
    assert main(["screen", str(tmp_path / "screen"), "--episodes", "1", "--proposals", "1,2", "--json", str(out)]) == 0
    (trial,) = json.loads(out.read_text())["trials"]
    assert sorted(trial["by_k"]) == ["1", "2"] and trial["acting_k"] in (1, 2)
    assert sorted(p.name.split("_K")[1].split("_")[0] for p in (run / "screen-eval").glob("*.json")) == ["1", "2"]
    assert main(["screen", str(tmp_path / "screen"), "--proposals", "1,2"]) == 2  # K needs episodes to play


@pytest.mark.unit
def test_each_trial_says_what_it_cost_and_where_it_changed_precision(tmp_path):
    _trial(tmp_path, "moved", "editor", 3.0, [(10, 0.0)])
    _trial(tmp_path, "done", "editor", 3.0, [(10, 0.0), (20, 0.1)])
    moved, done = tmp_path / "moved", tmp_path / "done"
    (moved / "checkpoint").mkdir()
    (moved / "checkpoint" / "train_state.json").write_text(json.dumps({"step": 10, "train_seconds": 5400.0}))
    (moved / "segments.jsonl").write_text("\n".join(json.dumps({"step": s, "precision": p})
                                                    for s, p in ((0, "fp32"), (7500, "fp32"), (20000, "bf16"))))
    (done / "summary.json").write_text(json.dumps({"train_seconds": 1800.0}))
    assert main(["screen", str(tmp_path), "--out", str(tmp_path / "md"), "--json", str(tmp_path / "s.json")]) == 0
    text = (tmp_path / "md" / "screen.md").read_text()
    assert "| 1.5 h, fp32, bf16 from 20k |" in text and "| 0.5 h |" in text
    assert "Training: 2.0 core-hours over 2 trials" in text
    trials = {t["run"]: t for t in json.loads((tmp_path / "s.json").read_text())["trials"]}
    assert trials[str(moved)]["precisions"] == [[0, "fp32"], [20000, "bf16"]]
