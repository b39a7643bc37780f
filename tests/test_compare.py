"""`preflow compare`: real tiny runs (two PReFlow seeds, one QAM, one still running), each evaluated at the end of
offline and of online on the same test episodes; the paper-form table, paired differences, curves, the cache."""
import csv
import json

import pytest

from trainer.cli import main


def _train(dataset, out, **overrides):
    from conftest import tiny_config

    from trainer.train import train

    common = dict(steps=4, snapshot_interval=4, save_interval=4, online_steps=20, online_warmup=10,
                  eval_interval=10, eval_episodes=1, log_interval=2)
    train(tiny_config(dataset, out, **{**common, **overrides}), progress=False)


@pytest.mark.slow
def test_compare_a_sweep_of_methods_offline_to_online(tiny_dataset, tmp_path):
    sweep = tmp_path / "sweep"
    for seed in (0, 1):
        _train(tiny_dataset, sweep / f"seed={seed}__method=preflow", seed=seed)
    _train(tiny_dataset, sweep / "seed=0__method=qam", **{"agent.method": "qam", "agent.num_proposals": 1})
    _train(tiny_dataset, sweep / "seed=0__method=editor", **{"agent.method": "editor", "agent.edit_scale": 0.2})
    (sweep / "seed=0__method=editor" / "summary.json").unlink()   # as if still training: no online end yet

    out, result_path = tmp_path / "cmp", tmp_path / "cmp.json"
    args = ["compare", str(sweep), "--episodes", "2", "--seed", "0", "--out", str(out), "--no-progress",
            "--json", str(result_path)]
    assert main(args) == 0
    result = json.loads(result_path.read_text())
    trials = {(t["method"], t["seed"]): t for t in result["trials"]}
    assert set(trials) == {("PReFlow (K=8)", 0), ("PReFlow (K=8)", 1), ("QAM", 0), ("FEdit (K=8)", 0)}
    for key in [("PReFlow (K=8)", 0), ("PReFlow (K=8)", 1), ("QAM", 0)]:
        t = trials[key]
        assert t["status"] == "finished" and t["offline"]["step"] == 4 and t["online"]["step"] > 4
        assert len(t["online"]["successes"]) == 2
    running = trials[("FEdit (K=8)", 0)]
    assert running["online"] is None and running["offline"]["step"] == 4   # its offline snapshot is evaluated
    diffs = {(d["phase"], d["other"]) for d in result["paired_differences"]}
    assert diffs == {("offline", "QAM"), ("offline", "FEdit (K=8)"), ("online", "QAM")}
    text = (out / "comparison.md").read_text()
    assert "| PReFlow (K=8) | 2 |" in text and "(n=2)" in text and "PReFlow (K=8) − QAM" in text
    fedit_row = next(line for line in text.splitlines() if line.startswith("| FEdit (K=8) | 1 |"))
    assert "(n=1) | – |" in fedit_row   # offline measured on its one seed, online not reached yet
    assert (out / "online_curves.png").read_bytes()[:4] == b"\x89PNG"
    with open(out / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["phase"] for r in rows} == {"offline", "online"}
    assert {r["trial"] for r in rows} == {p.name for p in sweep.iterdir()}

    # a rerun plays nothing again: every record is read back from RUN/test-eval/
    records = sorted(sweep.glob("*/test-eval/*.json"))
    assert len(records) == 3 * 2 + 1
    stamps = [p.stat().st_mtime_ns for p in records]
    assert main(args) == 0
    assert [p.stat().st_mtime_ns for p in records] == stamps
    assert json.loads(result_path.read_text())["trials"] == result["trials"]


@pytest.mark.unit
def test_compare_says_clearly_when_there_is_nothing_to_compare(tmp_path, capsys):
    assert main(["compare", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no run directories" in capsys.readouterr().err


@pytest.mark.unit
def test_compare_refuses_runs_of_different_tasks_or_budgets(tmp_path, capsys):
    import yaml

    task = "cube-double-play-singletask-task{}-v0".format
    for name, env, steps in (("a", task(1), 4), ("b", task(2), 4), ("c", task(1), 8)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.yaml").write_text(yaml.safe_dump({"env": env, "steps": steps, "seed": 0,
                                                                     "agent": {"method": "qam"}}))
    assert main(["compare", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "differ in task or budget" in err and "task2" in err
    assert main(["compare", str(tmp_path / "a"), "--episodes", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--episodes must be at least 1" in capsys.readouterr().err


@pytest.mark.unit
def test_online_curves_leave_out_a_trial_that_is_still_offline(tmp_path, monkeypatch):
    """Its latest offline evaluation is not the end of offline, so it gets no point at env step 0."""
    import matplotlib.figure

    from trainer.studies.compare import Trial, plot_online

    def row(phase, env_steps, success):
        return {"step": "1", "phase": phase, "env_steps": str(env_steps), "success": str(success)}

    done = Trial(tmp_path, "e", "PReFlow (K=8)", 0, 4, 20, [row("offline", 0, 0.1), row("online", 20, 0.9)], True)
    offline = Trial(tmp_path, "e", "FEdit", 0, 4, 20, [row("offline", 0, 0.3)], False)
    saved = []
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, *a, **k: saved.append(fig))
    plot_online([done, offline], tmp_path / "curves.png")
    ax = saved[0].axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["PReFlow (K=8), seed 0"]
    assert list(ax.get_lines()[0].get_xdata()) == [0, 20]
