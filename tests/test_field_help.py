"""Help written once: each config field's description lives on its dataclass field (trainer/field_help.py), and
`preflow train --help`, the flags that set a field and the policy node's ROS parameters all show that text."""
import argparse
import dataclasses

import pytest

from preflow_ros.policy_params import PARAMS
from trainer.agents.knobs import EditorKnobs, PReFlowKnobs, QAMKnobs
from trainer.config import AgentConfig, TrainConfig, overrides_help
from trainer.field_help import add_field_argument, choices_of, described, help_of

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("cls", [AgentConfig, TrainConfig])
def test_every_config_field_is_described(cls):
    missing = [f.name for f in dataclasses.fields(cls) if f.name != "agent" and not f.metadata.get("help")]
    assert not missing, f"{cls.__name__} fields without a description: {missing}"


def test_train_help_lists_every_field_with_its_description_once():
    text = overrides_help()
    for cls, prefix in ((TrainConfig, "--"), (AgentConfig, "--agent.")):
        for f in dataclasses.fields(cls):
            if f.name == "agent":
                continue
            assert text.count(f"{prefix}{f.name} (default") == 1, f.name
    # each knob under its method's heading: the inherited knobs are not repeated under "every method"
    every_method = text.split("agent, every method")[1].split("agent, PReFlow")[0]
    for cls in (PReFlowKnobs, QAMKnobs, EditorKnobs):
        for f in dataclasses.fields(cls):
            assert f"--agent.{f.name} " not in every_method


def test_a_flag_takes_its_help_type_and_choices_from_the_field():
    @dataclasses.dataclass
    class Knobs:
        rate: float = described(0.5, "how fast 100% of it goes")
        mode: str = described("a", "which way", ("a", "b"))

    p = argparse.ArgumentParser()
    add_field_argument(p, Knobs, "rate", unset="default: the checkpoint's")
    add_field_argument(p, Knobs, "mode", "--mode", "-m")
    assert p.parse_args(["--rate", "2", "-m", "b"]) == argparse.Namespace(rate=2.0, mode="b")
    assert p.parse_args([]) == argparse.Namespace(rate=None, mode=None)  # unset: the caller's default applies
    with pytest.raises(SystemExit):
        p.parse_args(["-m", "c"])
    text = p.format_help()  # a % in the text must not break argparse's formatting
    assert "how fast 100% of it goes; default: the checkpoint's" in " ".join(text.split())
    assert help_of(Knobs, "mode") == "which way" and choices_of(Knobs, "mode") == ("a", "b")


def test_eval_flags_and_node_parameters_show_the_fields_text(capsys):
    from preflow_ros.cli import main as preflow

    with pytest.raises(SystemExit):
        preflow(["eval", "--help"])
    eval_help = " ".join(capsys.readouterr().out.split())
    by_name = {spec.name: spec for spec in PARAMS}
    for name in ("num_proposals", "delta", "selection", "precision", "action_noise"):
        assert help_of(AgentConfig, name) in eval_help, name
    for name in ("num_proposals", "delta", "selection", "precision"):
        assert by_name[name].description.startswith(help_of(AgentConfig, name)), name
    assert set(choices_of(AgentConfig, "selection")) <= set(by_name["selection"].choices)
    assert by_name["device"].description.startswith(help_of(TrainConfig, "device"))
    assert by_name["torch_threads"].description.startswith(help_of(TrainConfig, "threads"))
