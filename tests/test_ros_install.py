"""The installed layout: what `ros2 run preflow_ros policy_node` resolves after `colcon build`, and
the console scripts after `pip install`. ros2cli is not on PyPI, so the test does what
`ros2 run` does: ament index -> <prefix>/lib/preflow_ros/<executable>, then runs it."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from ros_helpers import RosGraph, tiny_checkpoint

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("setup.py", "setup.cfg", "package.xml", "resource", "config", "preflow_ros", "trainer", "sim_bridge")
PYVER = f"python{sys.version_info.major}.{sys.version_info.minor}"


def copy_sources(dst: Path) -> Path:
    """The package sources alone (no egg-info, build dirs or caches), so installs never touch the repo."""
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    dst.mkdir(parents=True, exist_ok=True)
    for name in SOURCES:
        src = REPO / name
        (shutil.copytree(src, dst / name, ignore=ignore) if src.is_dir() else shutil.copy2(src, dst / name))
    return dst


def ros2_run_executables(package: str, prefix: Path) -> dict[str, Path]:
    """ros2run's lookup: the package prefix from the ament index, executables in lib/<package>."""
    from ament_index_python.packages import get_package_prefix

    old = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = str(prefix)
    try:
        found = Path(get_package_prefix(package))
    finally:
        os.environ.pop("AMENT_PREFIX_PATH") if old is None else os.environ.__setitem__("AMENT_PREFIX_PATH", old)
    assert found == prefix
    lib = found / "lib" / package
    return {p.name: p for p in lib.iterdir() if p.is_file() and os.access(p, os.X_OK)}


@pytest.fixture(scope="module")
def colcon_prefix(tmp_path_factory):
    """`colcon build --packages-select preflow_ros` in a fresh workspace whose src/ holds the sources,
    with colcon from PyPI (the test extras), exactly as a ROS user builds it."""
    root = tmp_path_factory.mktemp("colcon")
    copy_sources(root / "src" / "preflow_ros")
    colcon = Path(sys.executable).with_name("colcon")
    listed = subprocess.run([str(colcon), "list"], cwd=root, capture_output=True, text=True, timeout=120)
    assert listed.returncode == 0, listed.stderr
    name, _, kind = listed.stdout.split()[:3]
    assert (name, kind) == ("preflow_ros", "(ros.ament_python)"), listed.stdout  # a ROS package, not plain Python
    build = subprocess.run([str(colcon), "build", "--packages-select", "preflow_ros"], cwd=root,
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, (build.stdout + build.stderr)[-3000:]
    return root / "install" / "preflow_ros"


def test_the_manifest_parses_as_a_ros_package():
    """catkin_pkg is what colcon, rosdep and bloom parse package.xml with."""
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / "package.xml"))
    pkg.validate()
    assert pkg.name == "preflow_ros" and pkg.get_build_type() == "ament_python"
    assert pkg.maintainers and "@" in pkg.maintainers[0].email and pkg.licenses == ["Apache-2.0"]


def ros_packages_imported() -> set[str]:
    """The ROS packages the product's code imports (at any depth): rclpy and the interface packages (`*_msgs`,
    `*_srvs`, `*_interfaces`), the names rosdep resolves."""
    import ast

    names = set()
    for room in ("preflow_ros", "sim_bridge", "trainer"):
        for path in (REPO / room).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names.add(node.module.split(".")[0])
                elif isinstance(node, ast.Import):
                    names |= {a.name.split(".")[0] for a in node.names}
    return {n for n in names if n == "rclpy" or n.endswith(("_msgs", "_srvs", "_interfaces"))}


def test_the_manifest_lists_every_ros_package_the_code_imports():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / "package.xml"))
    listed = {d.name for d in pkg.exec_depends}
    imported = ros_packages_imported()
    assert {"rclpy", "geometry_msgs", "rosgraph_msgs", "lifecycle_msgs"} <= imported  # the scan sees them
    assert imported <= listed, f"imported but not in package.xml: {sorted(imported - listed)}"


def test_ros2_run_finds_the_executables_after_a_colcon_build(colcon_prefix):
    exes = ros2_run_executables("preflow_ros", colcon_prefix)
    assert {"policy_node", "sim_bridge", "recorder_node"} <= set(exes)
    share = colcon_prefix / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / "preflow_ros").is_file()
    assert (share / "preflow_ros" / "package.xml").is_file()
    assert {"policy_node.yaml", "sim_bridge.yaml"} <= {p.name for p in (share / "preflow_ros" / "config").iterdir()}
    site = colcon_prefix / "lib" / PYVER / "site-packages"
    assert (site / "preflow_ros" / "graph" / "fastdds_localhost.xml").is_file()  # the localhost-only DDS profile


def test_installed_executables_serve_an_episode(colcon_prefix, tmp_path):
    """Both installed executables, the policy node with the installed YAML, run a lockstep episode."""
    exes = ros2_run_executables("preflow_ros", colcon_prefix)
    site = colcon_prefix / "lib" / PYVER / "site-packages"
    env = {"PYTHONPATH": str(site), "AMENT_PREFIX_PATH": str(colcon_prefix)}
    where = subprocess.run([sys.executable, "-c", "import preflow_ros, sim_bridge; print(preflow_ros.__file__, "
                            "sim_bridge.__file__)"], env={**os.environ, **env}, capture_output=True, text=True,
                           cwd=tmp_path)  # not the repo: python -c puts the working directory first
    assert where.stdout.split() and all(p.startswith(str(site)) for p in where.stdout.split())
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    installed_yaml = colcon_prefix / "share" / "preflow_ros" / "config" / "policy_node.yaml"
    with RosGraph(tmp_path) as g:
        g.start_executable("policy_node", exes["policy_node"], {"checkpoint": str(ckpt), "torch_threads": 1},
                           env, ros_args=("--params-file", str(installed_yaml)))
        g.start_executable("sim_bridge", exes["sim_bridge"], {"episodes": 1}, env)
        assert g.observer.spin_until(g.observer.finished, timeout=120), g.log("policy_node")[-2000:]
        assert g.observer.ends()[0]["length"] == 200
        assert g.stop("policy_node") == 0 and g.stop("sim_bridge") == 0


def test_pip_install_puts_console_scripts_on_path_and_the_ament_marker_in_share(tmp_path):
    src = copy_sources(tmp_path / "src")
    prefix = tmp_path / "pip"
    own_script = Path(sys.executable).with_name("policy_node")
    had_own_script = own_script.exists()
    # --ignore-installed: without it pip first uninstalls the venv's own (editable) preflow_ros.
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
                    "--ignore-installed", "--prefix", str(prefix), str(src)], check=True, capture_output=True)
    for exe in ("policy_node", "sim_bridge", "preflow"):
        assert os.access(prefix / "bin" / exe, os.X_OK), exe
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "preflow_ros").is_file()
    assert (prefix / "share" / "preflow_ros" / "config" / "policy_node.yaml").is_file()
    # The script runs the installed code: a bad checkpoint fails configure with one clear line and the
    # node stays up, unconfigured (a lifecycle node is fixed and reconfigured, not restarted); a bad
    # start-up parameter is one clear line and exit code 2.
    from preflow_ros.graph.processes import DomainLease, localhost_env

    lease = DomainLease()  # localhost only, on a domain of its own
    env = {**localhost_env(lease.domain_id), "PYTHONPATH": str(prefix / "lib" / PYVER / "site-packages")}
    exe = str(prefix / "bin" / "policy_node")
    node = subprocess.Popen([exe, "--ros-args", "-p", "checkpoint:=/nonexistent/ckpt"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:  # never leave it running: a stray node on a leased domain would answer later tests' calls
        lines = []
        for line in node.stdout:
            lines.append(line)
            if "configure failed" in line:
                break
        node.send_signal(signal.SIGINT)
        rest, _ = node.communicate(timeout=60)
    finally:
        node.kill()
    log = "".join(lines) + rest
    assert "configure failed, staying unconfigured: not a checkpoint: /nonexistent/ckpt" in log, log
    assert node.returncode == 0 and "Traceback" not in log, log
    run = subprocess.run([exe, "--ros-args", "-p", "diagnostics_period:=0.0"], env=env, capture_output=True,
                         text=True, timeout=120)
    lease.close()
    assert run.returncode == 2 and "policy_node: error:" in run.stderr and "Traceback" not in run.stderr
    assert own_script.exists() == had_own_script  # the venv's own install is intact
