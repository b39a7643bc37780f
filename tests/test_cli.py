"""The `preflow` command line: the help is built without importing the commands (and so without torch), every
command gets the shared arguments once, and a command's result goes to `--json`."""
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from preflow_ros.cli import ROS_COMMANDS
from preflow_ros.cli import main as preflow
from trainer.cli import TRAINER_COMMANDS
from trainer.command_runner import standalone

ROOT = Path(__file__).resolve().parents[1]

# Runs `preflow ARGS` in a fresh interpreter and reports what it loaded.
HELP_PROBE = """
import sys, time
t = time.perf_counter()
from preflow_ros.cli import ROS_COMMANDS, main
from trainer.cli import TRAINER_COMMANDS
try:
    main({argv!r})
except SystemExit:
    pass
commands = sorted(c.module for c in [*TRAINER_COMMANDS.values(), *ROS_COMMANDS.values()])
print(repr(('torch' in sys.modules, [m for m in commands if m in sys.modules], time.perf_counter() - t)))
"""


def _probe(argv: list[str]) -> tuple[bool, list[str], float]:
    out = subprocess.run([sys.executable, "-c", HELP_PROBE.format(argv=argv)], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    return eval(out.stdout.strip().splitlines()[-1])


@pytest.mark.unit
@pytest.mark.parametrize("argv, imported", [(["--help"], []), (["eval", "--help"], ["trainer.commands.eval"])])
def test_help_loads_no_torch_and_only_the_chosen_command(argv, imported):
    """`preflow --help` lists every command from the tables alone; `preflow eval --help` imports the eval command
    and only torch-free modules (the configs, the knobs, the device flags)."""
    t0 = time.perf_counter()
    torch_loaded, commands_loaded, in_process_s = _probe(argv)
    wall_s = time.perf_counter() - t0
    print(f"preflow {' '.join(argv)}: {in_process_s:.2f} s in process, {wall_s:.2f} s with the interpreter")
    assert not torch_loaded, f"preflow {' '.join(argv)} imported torch"
    assert commands_loaded == imported
    assert wall_s < 5.0  # under a second on an idle machine; loose so a loaded one does not flake


@pytest.mark.unit
def test_every_command_has_its_help_line_and_one_json_option(capsys):
    """Each command's parser builds (a second `--json` would be an argparse conflict) and has `--json` once."""
    with pytest.raises(SystemExit):
        preflow(["--help"])
    top = capsys.readouterr().out
    for name, command in {**TRAINER_COMMANDS, **ROS_COMMANDS}.items():
        assert name in top and command.help.split()[0] in top
    for name in TRAINER_COMMANDS:
        with pytest.raises(SystemExit) as done:
            preflow([name, "--help"])
        assert done.value.code == 0
        assert capsys.readouterr().out.count("--json PATH") == 2, name  # usage line and option list


@pytest.mark.unit
def test_the_result_goes_to_json_and_a_user_error_is_one_line(tmp_path, capsys):
    out = tmp_path / "sub" / "policies.json"
    assert preflow(["eval", "--list-policies", "--json", str(out)]) == 0
    assert "cube-single-task1" in json.loads(out.read_text())["policies"]
    assert preflow(["eval", "--checkpoint", str(tmp_path / "none"), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("preflow eval: error:")


@pytest.mark.unit
def test_data_takes_json_after_its_action(tmp_path, monkeypatch):
    """`preflow data generate ... --json PATH`: the action is a word on the data parser, so the shared options
    may follow it."""
    import trainer.commands.data as data

    monkeypatch.setattr(data, "generate", lambda args: {"domain": args.domain, "episodes": args.episodes})
    out = tmp_path / "generated.json"
    assert preflow(["data", "generate", "--domain", "scene", "--episodes", "3", "--json", str(out)]) == 0
    assert json.loads(out.read_text()) == {"domain": "scene", "episodes": 3}


@pytest.mark.unit
def test_a_benchmark_run_alone_gets_the_same_parser(capsys):
    with pytest.raises(SystemExit):
        standalone("trainer.studies.compare_runs")(["--help"])
    assert "python -m trainer.studies.compare_runs" in capsys.readouterr().out


@pytest.mark.unit
def test_the_design_doc_lists_every_command():
    import re

    text = (ROOT / "docs" / "design.md").read_text()
    section = text[text.index("## Command line"):]
    section = section[:section.index("\n## ", 1)]
    listed = set(re.findall(r"[`|]\s*([a-z][a-z-]*)(?: generate)?\s*(?=[|`])", section))
    missing = sorted((set(TRAINER_COMMANDS) | set(ROS_COMMANDS)) - listed)
    assert not missing, f"docs/design.md's command line lacks {missing}"
