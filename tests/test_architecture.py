"""The module graph stays a tree of owners: no import cycle anywhere in the project (function-level imports
included), the import directions of docs/design.md#rooms-and-import-directions hold, and the trainer, which owns
the policy math, imports no ROS (it runs on a machine without it)."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("trainer", "preflow_ros", "sim_bridge")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return mods


def _imports(path: Path) -> set[str]:
    """Every absolute module name an import statement in the file names (at any depth)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
    return names


def _named_commands(path: Path) -> set[str]:
    """The modules a command table names, `Command("trainer.studies.bench", ...)`: imported when that command
    runs (trainer/command_runner.py), so at run time an edge like any import."""
    return {node.args[0].value for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Command" and node.args
            and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)}


@pytest.mark.unit
def test_no_import_cycle_between_project_modules():
    """Command tables count: a command that imported the table naming it would be a loop at run time."""
    mods = _modules()
    graph = {m: {d for d in _imports(p) | _named_commands(p) if d in mods and d != m and d not in PACKAGES}
             for m, p in mods.items()}
    done, cycles = set(), []

    def visit(m, stack):
        for d in graph[m]:
            if d in stack:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in done:
                visit(d, stack + [d])
        done.add(m)

    for m in graph:
        if m not in done:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


@pytest.mark.unit
def test_the_trainer_imports_nothing_of_preflow_ros_or_sim_bridge():
    """The trainer owns the method and learns from any sampler (`trainer.train.TrainingData`); turning
    bags into transitions is preflow_ros's job. No trainer module imports the ROS side, lazily or not."""
    mods = _modules()
    up = sorted(f"{m} -> {d}" for m in mods if m.startswith("trainer") for d in _imports(mods[m])
                if d.split(".")[0] in ("preflow_ros", "sim_bridge"))
    assert not up, "the trainer imports the ROS side: " + "; ".join(up)


@pytest.mark.unit
def test_the_trainer_runs_without_ros():
    """Importing every trainer module loads no rclpy or message package, so `preflow train` works on a
    machine without ROS."""
    trainer_mods = sorted(m for m in _modules() if m.startswith("trainer"))
    code = ("import importlib, sys\n"
            f"for m in {trainer_mods!r}: importlib.import_module(m)\n"
            "print(sorted({n.split('.')[0] for n in sys.modules} & {'rclpy', 'std_msgs', 'diagnostic_msgs', "
            "'rosidl_runtime_py', 'preflow_ros', 'sim_bridge'}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]", f"importing the trainer loaded ROS or the ROS side: {out.stdout}"


# The rooms of docs/design.md and what each may import (function-level imports included). A module's room is
# the longest prefix listed. No module is exempt: the two `cli` modules import only the command runner (and the
# trainer's table); the commands they name are checked below.
ROOMS = {
    "trainer": {"trainer"},                                  # the algorithm: never a study, never the ROS side
    "trainer.studies": {"trainer", "trainer.studies"},
    "trainer.commands": {"trainer", "trainer.studies", "trainer.commands"},
    "preflow_ros.interface": {"trainer", "preflow_ros.interface"},
    "preflow_ros.bags": {"trainer", "preflow_ros.interface", "preflow_ros.bags"},
    "preflow_ros.viz": {"trainer", "preflow_ros.interface", "preflow_ros.viz"},
    "preflow_ros": {"trainer", "preflow_ros.interface", "preflow_ros.bags", "preflow_ros.viz", "preflow_ros"},
    "preflow_ros.graph": {"trainer", "preflow_ros.interface", "preflow_ros.bags", "preflow_ros.viz", "preflow_ros",
                          "preflow_ros.graph", "sim_bridge"},
    "preflow_ros.bench": {"trainer", "trainer.studies", "trainer.commands", "preflow_ros.interface", "preflow_ros.bags",
                          "preflow_ros.viz", "preflow_ros", "preflow_ros.graph", "preflow_ros.bench", "sim_bridge"},
    "sim_bridge": {"trainer", "preflow_ros.interface", "sim_bridge"},
}
ENTRY_POINTS = {"trainer.cli", "preflow_ros.cli"}  # the command tables: what `preflow` can run


def room(module: str) -> str:
    return max((r for r in ROOMS if module == r or module.startswith(r + ".")), key=len)


@pytest.mark.unit
def test_every_import_goes_in_an_allowed_direction():
    mods = _modules()
    wrong = []
    for m, path in mods.items():
        for d in _imports(path):
            if d in mods and d not in PACKAGES and room(d) not in ROOMS[room(m)]:
                wrong.append(f"{m} ({room(m)}) -> {d} ({room(d)})")
    assert not wrong, "imports against docs/design.md's directions:\n" + "\n".join(sorted(set(wrong)))


@pytest.mark.unit
def test_every_module_lives_in_a_room_the_design_names():
    design = (ROOT / "docs" / "design.md").read_text()
    assert all(f"`{r.replace('.', '/')}/`" in design for r in ROOMS), "docs/design.md must name every room"


@pytest.mark.unit
def test_nothing_imports_a_command_table_and_every_named_command_has_the_one_shape():
    """The tables name commands as strings and nothing imports a table (a benchmark's `standalone` is in
    trainer/command_runner.py), so the table is the top of the graph; each name is a module with
    `add_arguments` and `run`."""
    mods = _modules()
    importers = sorted(f"{m} -> {d}" for m, p in mods.items() for d in _imports(p) & ENTRY_POINTS
                       if m not in ENTRY_POINTS)
    assert not importers, "a module imports a command table: " + "; ".join(importers)
    named = set().union(*(_named_commands(mods[m]) for m in ENTRY_POINTS))
    assert len(named) >= 19 and named <= set(mods), sorted(named - set(mods))
    for m in named:
        functions = {n.name for n in ast.parse(mods[m].read_text()).body if isinstance(n, ast.FunctionDef)}
        assert {"add_arguments", "run"} <= functions, f"{m} is named as a command but lacks add_arguments/run"


@pytest.mark.unit
def test_configs_knobs_and_the_method_registry_load_no_torch():
    """A config is read, validated and given to argparse without torch: the agent classes load through the
    registry (`trainer.agents.agent_class`) when an agent is built, and only then."""
    code = ("import sys\n"
            "from trainer.config import build_config\n"
            "import trainer.agents, trainer.agents.knobs, trainer.device, trainer.command_runner\n"
            "build_config('cube-double-play-singletask-task1-v0', overrides={'agent.method': 'editor', "
            "'agent.edit_scale': '0.2'})\n"
            "before = 'torch' in sys.modules\n"
            "from trainer.agents import AGENT_CLASSES, agent_class\n"
            "named = all(agent_class(m).method == m for m in AGENT_CLASSES)\n"
            "print(before, 'torch' in sys.modules, named)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False", "True", "True"], out.stdout
