"""A 2-trial sweep on a local Ray instance, a retry of a failed trial, and `preflow report` on it;
the report's intervals and learning-curve plots on hand-made runs (unit)."""
import json
import subprocess
import sys

import pytest
from conftest import TINY_AGENT, TINY_ENV

# Ray binds its servers to the machine's IP (it resolves 127.0.0.1 to it), so the sweep runs in a
# private network namespace that has only a loopback interface: nothing it opens is reachable.
LOOPBACK_ONLY = ["unshare", "--net", "sh", "-c", 'ip link set lo up && exec "$@"', "sh"]


def _netns_available() -> bool:
    try:
        return subprocess.run([*LOOPBACK_ONLY, "true"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _cli(*args, isolated=False):
    prefix = LOOPBACK_ONLY if isolated else []
    return subprocess.run([*prefix, sys.executable, "-m", "preflow_ros.cli", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def netns():
    if not _netns_available():
        pytest.skip("needs `unshare --net` (root) to keep Ray's servers off the network")


def test_sweep_on_local_ray_then_report(netns, tiny_dataset, tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--out", str(out), "--workers", "2", "--grid", "seed=0,1",
            "--set", f"env={TINY_ENV}", "--set", f"dataset_path={tiny_dataset}", "--set", "steps=6",
            "--set", "eval_interval=6", "--set", "eval_episodes=1", "--set", "log_interval=3",
            "--set", "save_interval=3", "--set", "threads=1"]
    args += [x for k, v in TINY_AGENT.items() for x in ("--set", f"{k}={v}")]
    r = _cli(*args, "--json", str(tmp_path / "sweep.json"), isolated=True)
    assert r.returncode == 0, r.stderr[-2000:]
    result = json.loads((tmp_path / "sweep.json").read_text())
    assert [t["status"] for t in result["trials"]] == ["done", "done"] and result["failed"] == []
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["seed=0", "seed=1"]

    # a trial that lost its summary (killed) is rerun, the finished one is skipped
    (out / "seed=1" / "summary.json").unlink()
    r = _cli(*args, "--json", str(tmp_path / "retry.json"), isolated=True)
    assert r.returncode == 0, r.stderr[-2000:]
    retry = {t["name"]: t for t in json.loads((tmp_path / "retry.json").read_text())["trials"]}
    assert retry["seed=0"].get("skipped") and retry["seed=1"]["status"] == "done"
    assert retry["seed=1"]["resumed"] and (out / "seed=1" / "summary.json").exists()  # continued, not restarted

    r = _cli("report", str(out), "--out", str(tmp_path / "report"), "--json", str(tmp_path / "report.json"))
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["runs"] == 2
    task = report["tasks"][0]
    assert task["domain"] == "cube-single" and len(task["offline"]) == 2
    assert len(task["wall_time_s"]) == 2 and all(w > 0 for w in task["wall_time_s"])
    # the time over every segment (train_seconds), not the last --resume's: seed=1's was only the rerun's
    seconds = [json.loads((out / s / "summary.json").read_text())["train_seconds"] for s in ("seed=0", "seed=1")]
    assert sorted(task["wall_time_s"]) == pytest.approx(sorted(seconds))
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| cube-single | task1 | PReFlow" in text and "n=2" in text
    assert (tmp_path / "report" / "curve_cube-single.png").read_bytes()[:4] == b"\x89PNG"


def _fake_run(root, name, method_cfg, seed, evals):
    import csv

    import yaml

    run = root / name
    run.mkdir(parents=True)
    (run / "config.yaml").write_text(yaml.safe_dump({"env": "cube-single-play-singletask-task1-v0", "seed": seed,
                                                     "agent": method_cfg}))
    with open(run / "eval.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["step", "success", "phase"])
        w.writeheader()
        w.writerows({"step": s, "success": v, "phase": "offline"} for s, v in evals)
    return run


@pytest.mark.unit
def test_curves_draw_every_run_and_evaluation(tmp_path):
    """Three evaluations over two seeds (a band), a method evaluated once on one seed (a visible
    marker, no CI): every evaluation a marker, the legend lists exactly the drawn methods, x from 0."""
    from matplotlib.collections import PolyCollection

    from trainer.studies.report import curve_figure, find_runs, learning_curves

    preflow = {"method": "preflow", "refinement": "flow", "num_proposals": 8}
    for seed, vals in ((0, (0.1, 0.4, 0.6)), (1, (0.2, 0.5, 0.8))):
        _fake_run(tmp_path, f"preflow-{seed}", preflow, seed, zip((1000, 2000, 3000), vals))
    _fake_run(tmp_path, "qam-0", {"method": "qam", "edit_scale": 0}, 0, [(3000, 0.3)])
    runs = find_runs([str(tmp_path)])
    fig = curve_figure(runs, "cube-single")
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["PReFlow (K=8), 2 seeds", "QAM, 1 seed (no CI)"]
    lines = {line.get_label(): line for line in ax.get_lines() if not line.get_label().startswith("_")}
    band_run = lines["PReFlow (K=8), 2 seeds"]
    assert band_run.get_marker() == "o" and list(band_run.get_xdata()) == [1000, 2000, 3000]
    assert list(band_run.get_ydata()) == pytest.approx([15.0, 45.0, 70.0])
    single = next(c for c in ax.containers if c.get_label() == "QAM, 1 seed (no CI)")[0]  # the errorbar's points
    assert single.get_marker() == "o" and list(single.get_xdata()) == [3000] and single.get_markersize() >= 6
    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 1   # the two-seed method's 95% band; the one-seed run has no interval to draw
    lo, hi = bands[0].get_paths()[0].vertices[:, 1].min(), bands[0].get_paths()[0].vertices[:, 1].max()
    assert lo < 15.0 and hi > 70.0
    assert ax.get_xlim()[0] == 0 and ax.get_ylim() == (-2, 102)
    (tmp_path / "out").mkdir()
    assert [p.name for p in learning_curves(runs, tmp_path / "out")] == ["curve_cube-single.png"]


@pytest.mark.unit
def test_grid_values_carry_their_own_settings_and_the_comparison_grid_parses(tmp_path):
    """`per_value` gives each method its own published settings inside a method x seed grid; the shipped
    cube-double comparison grid gives QAM and FEdit their K = 1 and squared TD loss, PReFlow its c2 settings."""
    import yaml

    from trainer.studies.sweep import expand_grid, trial_name

    trials = expand_grid({"seed": [0, 1], "method": ["preflow", "qam"]}, {"steps": 5},
                         {"method": {"qam": {"agent.kappa": 0.5}}})
    assert [trial_name(t, ["seed", "method"]) for t in trials] == [
        "seed=0__method=preflow", "seed=0__method=qam", "seed=1__method=preflow", "seed=1__method=qam"]
    assert [t.get("agent.kappa") for t in trials] == [None, "0.5", None, "0.5"]
    assert all(t["steps"] == "5" for t in trials)

    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "trainer" / "configs" / "embedded"
    spec = yaml.safe_load((root / "cube-double-task1-grid.yaml").read_text())
    grid = expand_grid(spec["grid"], spec["base"], spec["per_value"])
    by_method = {t["method"]: t for t in grid if t["seed"] == "0"}
    assert set(by_method) == {"preflow", "qam", "editor"} and len(grid) == 6
    for baseline in ("qam", "editor"):
        assert by_method[baseline]["agent.num_proposals"] == "1" and by_method[baseline]["agent.kappa"] == "0.5"
    assert "agent.kappa" not in by_method["preflow"]  # the recipe's kappa 0.7 and K = 8
    recipe = yaml.safe_load((root / spec["base"]["config"].split("/")[-1]).read_text())
    assert recipe["agent"]["kappa"] == 0.7 and recipe["agent"]["num_proposals"] == 8


@pytest.mark.unit
def test_the_embedded_rerun_grid_is_the_grid_the_screen_wrote_for_the_rerun():
    # Issue 32's recipe as a config a user reruns, and the file `preflow screen --rerun-grid` wrote and the rerun ran.
    from pathlib import Path

    import yaml

    from trainer.studies.sweep import expand_grid

    repo = Path(__file__).resolve().parents[1]
    embedded = yaml.safe_load((repo / "trainer/configs/embedded/cube-double-task1-rerun-grid.yaml").read_text())
    written = yaml.safe_load((repo / "docs/results/cube-double/rerun/grid.yaml").read_text())
    assert embedded["grid"] == written["grid"]
    assert embedded["per_value"] == written["per_value"]
    assert (repo / embedded["base"]["config"]).is_file()
    trials = expand_grid(embedded["grid"], embedded["base"], embedded["per_value"])
    assert len(trials) == 4 and {t["method"] for t in trials} == {"preflow", "editor"}


@pytest.mark.unit
def test_a_trial_another_process_trains_is_left_to_it_and_the_status_file_merged(tmp_path):
    # Two sweeps on one folder (two lanes): what a trial needs is decided as its worker starts it.
    from trainer import run_lock
    from trainer.studies.sweep import ELSEWHERE, _write_status, run_trial

    (tmp_path / "seed=0").mkdir()
    (tmp_path / "seed=0" / "summary.json").write_text("{}")
    (tmp_path / "seed=1").mkdir()
    lane = run_lock.hold(tmp_path / "seed=1")  # the other lane's trainer
    try:
        assert run_trial("seed=1", {"seed": "1"}, str(tmp_path / "seed=1")) == {"name": "seed=1", "status": ELSEWHERE}
    finally:
        lane.close()
    assert not run_lock.busy(tmp_path / "seed=1")
    finished = run_trial("seed=0", {"seed": "0"}, str(tmp_path / "seed=0"))
    assert finished == {"name": "seed=0", "status": "done", "skipped": True}
    # The other lane wrote its records after this sweep read the status file (previous): they survive, and
    # neither this sweep's left-alone trial nor its bare "finished" record replaces them.
    theirs = [{"name": "seed=0", "status": "done", "wall_time_s": 9.0}, {"name": "seed=1", "status": "done"}]
    (tmp_path / "sweep.json").write_text(json.dumps(theirs))
    _write_status(tmp_path / "sweep.json", [finished, {"name": "seed=1", "status": ELSEWHERE},
                                            {"name": "seed=3", "status": "failed"}], previous={})
    assert json.loads((tmp_path / "sweep.json").read_text()) == [*theirs, {"name": "seed=3", "status": "failed"}]


def test_a_set_value_keeps_its_commas_while_a_grid_value_splits_on_them():
    """`--set agent.hidden=32,32` is one value for every trial (it used to keep only the `32` before the comma)."""
    from trainer.errors import ConfigError
    from trainer.studies.sweep import parse_grid, parse_settings

    assert parse_settings(["agent.hidden=32,32"]) == {"agent.hidden": "32,32"}
    assert parse_grid(["seed=0,1"]) == {"seed": ["0", "1"]}
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_settings(["agent.hidden"])
