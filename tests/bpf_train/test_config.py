"""RunConfig: presets, YAML and flags are one thing; bad input names the key and the allowed values."""

import argparse
import dataclasses
import inspect

import pytest
import yaml

from bpf_prune import PruneConfig
from bpf_train.cli import main
from bpf_train.config import SECTIONS, RunConfig, add_arguments, resolve
from bpf_train.presets import PRESETS


def test_sources_override_in_order(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump({"sft_steps": 7, "prune_importance": "magnitude", "target": 0.2}))
    config = resolve("cpu-quick", str(path), {"target": 0.45})
    assert config.preset == "cpu-quick" and config.rl_steps == PRESETS["cpu-quick"]["rl_steps"]
    assert config.sft_steps == 7 and config.prune.importance == "magnitude"
    assert config.target == 0.45


def test_yaml_round_trip_and_flag_names(tmp_path):
    config = resolve("cpu-quick", overrides={"recipe": "ptp+r", "target": 0.1, "prune_mlp_align": 32})
    config.save(tmp_path / "config.yaml")
    assert RunConfig.load(tmp_path / "config.yaml") == config
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    flags = vars(parser.parse_args(["--rl-steps", "5", "--prune-layers", "1,2", "--prompt-style", "minimal"]))
    assert flags == {"rl_steps": 5, "prune_layers": [1, 2], "prompt_style": "minimal"}
    assert set(flags) <= set(config.to_dict())


@pytest.mark.parametrize(
    "values, message",
    [
        ({"recipe": "magic"}, "recipe='magic' is not allowed; choose one of dense, ptp"),
        ({"target": 1.0}, r"target=1.0 must be in \[0, 1\)"),
        ({"targte": 0.3}, "unknown key 'targte'; did you mean target"),
        ({"recipe": "bpf-rl", "target": 0.0}, "prunes: give a target"),
        ({"sft_steps": 0}, "sft_steps=0 must be a positive integer"),
        ({"num_generations": 1}, "at least 2"),
        ({"prune_importance": "hessian"}, "importance='hessian'"),
        ({"target_speeds": "fast"}, "target_speeds='fast' is not allowed; choose one of grid, continuous, relative"),
        ({"module": "decision", "target_speeds": "relative"}, "target_speeds='relative' is for the mpc module"),
        ({"behaviors": ["fly"]}, "unknown behaviour 'fly'; choose one of centerline, refvel"),
        ({"behaviors": ["smooth", "smooth"]}, "must name at least one behaviour, each once"),
        ({"behaviors": []}, "must name at least one behaviour, each once"),
        ({"prompt_style": "summary", "target_speeds": "relative"}, "summary' does not show the current speed"),
    ],
)
def test_bad_values_name_the_key(values, message):
    with pytest.raises(ValueError, match=message):
        resolve(overrides=values)


def test_report_to_takes_the_trackers_transformers_knows_and_reaches_the_trainers(tmp_path):
    from bpf_train.stages import _common

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert vars(parser.parse_args(["--report-to", "tensorboard"])) == {"report_to": "tensorboard"}
    assert resolve().report_to == "none"
    assert _common(resolve(overrides={"report_to": "wandb"}), tmp_path, 10, 1e-5)["report_to"] == "wandb"
    with pytest.raises(ValueError, match="report_to='tensorbored' is not allowed; choose one of none, all, "):
        resolve(overrides={"report_to": "tensorbored"})


def test_unknown_yaml_key_and_version(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("sft_stepz: 3\n")
    with pytest.raises(ValueError, match="unknown key 'sft_stepz'; did you mean sft_steps"):
        resolve(yaml_path=str(path))
    path.write_text("version: 99\nsft_steps: 3\n")
    with pytest.raises(ValueError, match="config version 99"):
        RunConfig.load(path)


def test_cli_reports_errors_without_a_traceback(capsys, tmp_path):
    assert main(["run", "--preset", "cpu-quick", "--target", "1.5"]) == 2
    assert "target=1.5 must be in [0, 1)" in capsys.readouterr().err
    assert main(["eval", str(tmp_path)]) == 2
    assert "config.yaml" in capsys.readouterr().err
    assert main(["run", "--model", str(tmp_path / "missing"), "--run-dir", str(tmp_path / "r")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["run", "--recipe", "magic"])


@pytest.mark.parametrize("command", ["run", "sft", "rl", "eval", "plot", "export", "bench"])
def test_every_subcommand_prints_its_help(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    assert "usage: " in capsys.readouterr().out


def test_every_field_is_documented_and_listed_under_its_section():
    sections = {
        title: [f.name for f in dataclasses.fields(RunConfig) if f.metadata["section"] == section]
        for section, title in SECTIONS.items()
    }
    documented = {}
    for part in inspect.getdoc(RunConfig).split("> ")[1:]:
        title, _, names = part.partition("\n")
        documented[title] = [name.strip() for name in names.split(",") if name.strip()]
    assert documented == sections
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    groups = {group.title: [action.dest for action in group._group_actions] for group in parser._action_groups}
    for section, title in SECTIONS.items():
        own = [name for name in sections[title] if name != "prune"]
        expected = own + [f"prune_{f.name}" for f in dataclasses.fields(PruneConfig)] * (section == "pruning")
        assert groups[section] == expected


def test_conditions_draw_training_episodes_from_the_train_split_and_evaluation_from_the_held_out_one():
    config = resolve("cpu-quick", overrides={"conditions": True, "target_speeds": "relative"})
    assert config.env_kwargs("train")["conditions"] == "train"
    assert config.env_kwargs("eval", config.eval_track)["conditions"] == "held_out"
    assert {config.env_kwargs(split)["target_speeds"] for split in ("train", "eval")} == {"relative"}
    assert resolve("cpu-quick").env_kwargs("train")["conditions"] == "off"


def test_behaviors_reach_the_envs_and_round_trip_through_yaml_and_flags(tmp_path):
    assert resolve("cpu-quick").env_kwargs("train")["behaviors"] == ("centerline", "refvel", "reverse", "smooth")
    config = resolve("cpu-quick", overrides={"behaviors": ["centerline+refvel", "smooth"]})
    assert config.env_kwargs("eval", config.eval_track)["behaviors"] == ("centerline+refvel", "smooth")
    config.save(tmp_path / "config.yaml")
    assert RunConfig.load(tmp_path / "config.yaml") == config
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert vars(parser.parse_args(["--behaviors", "smooth+refvel", "reverse"])) == {
        "behaviors": ["smooth+refvel", "reverse"]
    }
