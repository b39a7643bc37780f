"""A 2-trial sweep on a local Ray instance, a retry of a failed trial, and `preflow report` on it."""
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
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| cube-single | task1 | PReFlow" in text and "n=2" in text
    assert (tmp_path / "report" / "curve_cube-single.png").read_bytes()[:4] == b"\x89PNG"


def test_mean_ci95():
    from trainer.report import mean_ci95
    m, hw = mean_ci95([0.2, 0.4, 0.6])
    assert abs(m - 0.4) < 1e-12 and abs(hw - 4.303 * 0.2 / 3 ** 0.5) < 1e-9
