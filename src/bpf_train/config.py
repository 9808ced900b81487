"""Run configuration: one dataclass whose fields are the CLI flags, the YAML keys and the Python arguments.

A run's settings come, each later one overriding, from the field defaults (the paper's setup, but for what
attention loses: see the ``paper`` preset), a preset (:data:`bpf_train.presets.PRESETS`), a YAML file and
command-line flags.
The pruning settings are :class:`bpf_prune.PruneConfig`'s own fields, nested as ``RunConfig.prune`` in
Python and prefixed with ``prune_`` as flags and YAML keys (``--prune-importance magnitude``,
``prune_importance: magnitude``).
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from transformers.integrations import INTEGRATION_TO_CALLBACK

from bpf_prune import PruneConfig
from bpf_train.data import TEACHERS
from bpf_train.models import EMBEDDED
from bpf_train.presets import PRESETS
from racellm_env.behaviors import BEHAVIORS, TARGET_SPEEDS, check_behavior
from racellm_env.prompts import ANSWER_STYLES, PROMPT_STYLES, check_summary_commands

MODULES = ("mpc", "decision")
RECIPES = ("dense", "ptp", "ptp+r", "sft-stage", "bpf-rl", "bpf-sft-rl")
"""The paper's arms: no pruning, prune after RL, prune after RL then recover with RL, prune once during SFT,
prune iteratively during RL, prune half during SFT and the rest during RL."""
CONFIG_VERSION = 1
"""Version of the run-folder layout; a folder written by another version is refused."""

SECTIONS: dict[str, str] = {
    "run": "Parameters that choose what is trained: the module, the pruning recipe and its target, the seed",
    "model": "Parameters that control the model",
    "data": "Parameters that control the prompts and the SFT data",
    "SFT": "Parameters that control the SFT stage",
    "GRPO": "Parameters that control the GRPO stages (RL and ptp+r's recovery)",
    "rewards": "Parameters that control the rewards' closed-loop simulations",
    "training": "Parameters that both training stages share",
    "pruning": "Parameters that control pruning (the --prune-* flags are bpf_prune.PruneConfig's fields)",
    "evaluation": "Parameters that control the evaluation",
    "output": "Parameters that control the run folder and its checkpoints",
    "tracking": "Parameters that control experiment tracking",
}
"""Section -> its title: the headings of :class:`RunConfig`'s fields and of ``bpf-train run --help``."""


def _help(section: str, text: str, choices: tuple | None = None) -> dict:
    """A field's metadata: its ``section`` (a key of :data:`SECTIONS`), help and allowed values."""
    return {"section": section, "help": text, **({"choices": choices} if choices else {})}


@dataclass
class RunConfig:
    """Everything a ``bpf-train`` run needs; each field's help is in its metadata (``bpf-train run --help``).

    Parameters:
        > Parameters that choose what is trained: the module, the pruning recipe and its target, the seed

        module, recipe, target, preset, seed

        > Parameters that control the model

        model, dtype, lora, lora_r, lora_alpha

        > Parameters that control the prompts and the SFT data

        train_track, history_samples, prompt_style, answer_style, conditions, behaviors, target_speeds,
        decision_context, decision_style, sft_examples, teacher, teacher_budget

        > Parameters that control the SFT stage

        sft_steps, sft_batch_size, sft_learning_rate, max_length

        > Parameters that control the GRPO stages (RL and ptp+r's recovery)

        rl_steps, rl_prompts_per_step, num_generations, max_completion_length, temperature, rl_learning_rate,
        num_iterations, beta, scale_rewards, recovery_steps

        > Parameters that control the rewards' closed-loop simulations

        reward_workers, reward_duration, graded_form

        > Parameters that both training stages share

        micro_batch_size, max_grad_norm, mixed_precision

        > Parameters that control pruning (the --prune-* flags are bpf_prune.PruneConfig's fields)

        prune, calibration_samples, rl_prune_events, sft_share

        > Parameters that control the evaluation

        eval_track, eval_episodes, eval_decision_cases

        > Parameters that control the run folder and its checkpoints

        run_dir, overwrite, save_steps

        > Parameters that control experiment tracking

        report_to
    """

    # Parameters that choose what is trained
    module: str = field(default="mpc", metadata=_help("run", "Which LLM module to train.", MODULES))
    recipe: str = field(
        default="bpf-sft-rl", metadata=_help("run", "Pruning schedule (the paper's arms).", RECIPES)
    )
    target: float = field(
        default=0.3,
        metadata=_help("run", "Final pruning ratio: fraction of the prunable parameters removed, in [0, 1)."),
    )
    preset: str | None = field(
        default=None,
        metadata=_help(
            "run", "Preset whose settings the run starts from (then YAML, then flags).", tuple(PRESETS)
        ),
    )
    seed: int = field(default=0, metadata=_help("run", "Seed of data, sampling and training."))

    # Parameters that control the model
    model: str = field(
        default=EMBEDDED,
        metadata=_help("model", "Model: 'embedded:smollm2-135m-instruct', a local HF folder or a hub id."),
    )
    dtype: str = field(
        default="float32", metadata=_help("model", "Weights' dtype.", ("float32", "bfloat16", "float16"))
    )
    lora: bool = field(
        default=False,
        metadata=_help("model", "Train LoRA adapters instead of all weights (pruning slices them too)."),
    )
    lora_r: int = field(default=16, metadata=_help("model", "LoRA rank."))
    lora_alpha: int = field(default=32, metadata=_help("model", "LoRA scaling numerator."))

    # Parameters that control the prompts and the SFT data
    train_track: str = field(
        default="training_ring",
        metadata=_help("data", "Track of the training episodes (built-in name or CSV)."),
    )
    history_samples: int = field(default=10, metadata=_help("data", "Rows of state history in the prompts."))
    prompt_style: str = field(
        default="full",
        metadata=_help(
            "data",
            "Prompt variant: 'full' (RobotxR1's), 'compact', 'minimal' (about a quarter of full's tokens) or "
            "'cacheable' (minimal's lines, those every prompt shares first: for llama.cpp's prompt cache).",
            PROMPT_STYLES,
        ),
    )
    answer_style: str = field(
        default="reasoned",
        metadata=_help(
            "data",
            "Answers the module learns to write: 'reasoned' (a reasoning block, then the answer block, as "
            "RobotxR1's), 'brief' (one line of working in the reasoning block) or 'bare' (the answer block "
            "alone: fewer tokens to decode where the module is deployed). The SFT targets, the prompts' "
            "answer format and the format reward follow it.",
            ANSWER_STYLES,
        ),
    )
    conditions: bool = field(
        default=False,
        metadata=_help(
            "data",
            "Draw every episode's conditions (tyre grip, mass, actuation delay, start speed and track; "
            "racellm_env.conditions): training episodes from their train split, evaluation episodes from "
            "the held-out one, so train_track and eval_track are not used. Off: the nominal car on those "
            "tracks (RobotxR1's task).",
        ),
    )
    behaviors: list[str] = field(
        default_factory=lambda: list(BEHAVIORS),
        metadata=_help(
            "data",
            "Behaviours of the training and evaluation commands (RaceLLM-v0's option): the paper's four "
            "(centerline refvel reverse smooth) and the composed ones, two at once (centerline+refvel "
            "smooth+refvel centerline+smooth; racellm_env.behaviors.COMPOSED). Each training command's "
            "behaviour is drawn uniformly; the evaluation gives each one's five held-out commands.",
        ),
    )
    target_speeds: str = field(
        default="grid",
        metadata=_help(
            "data",
            "Target speeds of the refvel commands (RaceLLM-v0's option): 'grid', 'continuous' (training "
            "speeds off the grid) or 'relative' (a change of the current speed, e.g. 'Slow down by 20%', "
            "composed behaviours' too; the evaluation then gives the five held-out relative commands of each "
            "behaviour with a speed; MPC module only).",
            TARGET_SPEEDS,
        ),
    )
    decision_context: bool = field(
        default=False,
        metadata=_help(
            "data",
            "MPC module: every training and evaluation prompt holds the adherence rule's decision answer, so "
            "the module learns with the text a cascade's decision module gives it (the paper's y_D).",
        ),
    )
    decision_style: str | None = field(
        default=None,
        metadata=_help(
            "data",
            "MPC module with decision_context: the answer style of the decision answer in its prompts, that "
            "of the decision module it is deployed beside (default: answer_style); when it is 'bare' a cascade "
            "hands it the decision's answer block alone, whatever the decision module writes before it.",
            ANSWER_STYLES,
        ),
    )
    sft_examples: int = field(
        default=4000, metadata=_help("data", "SFT examples generated (training commands only).")
    )
    teacher: str = field(
        default="search",
        metadata=_help(
            "data",
            "Who writes the SFT answers: the simulator 'search' (near the best; cached), the hand-tuned "
            "'reference' rule, or a 'plausible' teacher (the reference's ideas, mis-sized, with missing and "
            "extra changes, as an LLM's answers are: room for RL to improve).",
            TEACHERS,
        ),
    )
    teacher_budget: int = field(
        default=40,
        metadata=_help(
            "data",
            "Simulator trials of the search teacher per behaviour (cached); 0 = the hand-tuned reference.",
        ),
    )

    # Parameters that control the SFT stage
    sft_steps: int = field(default=200, metadata=_help("SFT", "SFT optimizer steps."))
    sft_batch_size: int = field(default=8, metadata=_help("SFT", "SFT examples per step."))
    sft_learning_rate: float = field(
        default=2e-5, metadata=_help("SFT", "SFT peak learning rate (cosine schedule).")
    )
    max_length: int = field(
        default=4096, metadata=_help("SFT", "Longest tokenized SFT example (prompt + answer).")
    )

    # Parameters that control the GRPO stages
    rl_steps: int = field(default=900, metadata=_help("GRPO", "GRPO optimizer steps."))
    rl_prompts_per_step: int = field(default=2, metadata=_help("GRPO", "Distinct prompts per GRPO step."))
    num_generations: int | None = field(
        default=None,
        metadata=_help("GRPO", "GRPO group size; default 4 (mpc) or 8 (decision), as in the paper."),
    )
    max_completion_length: int | None = field(
        default=None,
        metadata=_help("GRPO", "Longest completion in tokens; default 750 (mpc) or 250 (decision)."),
    )
    temperature: float = field(
        default=1.0, metadata=_help("GRPO", "Sampling temperature of GRPO generations.")
    )
    rl_learning_rate: float = field(
        default=5e-6, metadata=_help("GRPO", "GRPO peak learning rate (cosine schedule).")
    )
    num_iterations: int = field(
        default=1,
        metadata=_help(
            "GRPO",
            "Optimizer steps trained on each generation (TRL's num_iterations, GRPO's mu): above 1, rollouts are "
            "generated every that many steps and reused against their clipped importance ratio; pruning events "
            "wait for the next generation.",
        ),
    )
    beta: float = field(
        default=0.0, metadata=_help("GRPO", "KL coefficient of GRPO (0: no reference model).")
    )
    scale_rewards: str = field(
        default="group",
        metadata=_help(
            "GRPO",
            "GRPO advantage scaling: divide by the group's reward std ('group', the paper's), the batch's, or "
            "not at all ('none': a group of near-equal rewards then moves the policy little).",
            ("group", "batch", "none"),
        ),
    )
    recovery_steps: int | None = field(
        default=None, metadata=_help("GRPO", "ptp+r: RL steps after pruning; default a third of rl_steps.")
    )

    # Parameters that control the rewards' closed-loop simulations
    reward_workers: int = field(
        default=2, metadata=_help("rewards", "Processes that run the closed-loop simulations of the rewards.")
    )
    reward_duration: float | None = field(
        default=None, metadata=_help("rewards", "Seconds driven per reward simulation; default: the env's.")
    )
    graded_form: bool = field(
        default=False,
        metadata=_help(
            "rewards",
            "Partial credit in the env's form terms, so that a group of broken answers still has a reward "
            "spread (False: RobotxR1's all-or-nothing terms).",
        ),
    )

    # Parameters that both training stages share
    micro_batch_size: int = field(
        default=4,
        metadata=_help(
            "training", "Sequences per forward/backward pass (gradient accumulation makes up the batch)."
        ),
    )
    max_grad_norm: float = field(
        default=0.1, metadata=_help("training", "Gradient clipping of both stages.")
    )
    mixed_precision: str = field(
        default="no",
        metadata=_help(
            "training",
            "Matrix products of the training passes: 'no' (the weights' dtype) or 'bf16' (bfloat16 under "
            "torch.autocast: SFT's loss and GRPO's log-probabilities; weights, gradients, optimizer state, "
            "generation, evaluation and pruning's importance stay in the weights' dtype). Not exact: on the "
            "main job it ran SFT 1.64x faster and cost score (docs/performance.md, 'Mixed precision').",
            ("no", "bf16"),
        ),
    )

    # Parameters that control pruning
    prune: PruneConfig = field(
        default_factory=PruneConfig, metadata=_help("pruning", "Pruning settings (flags --prune-*).")
    )
    calibration_samples: int = field(
        default=8,
        metadata=_help(
            "pruning",
            "Importance scores' calibration: SFT examples for SFT-stage events; for RL-stage ones the most "
            "recent GRPO batches, the best completion of each prompt group in them.",
        ),
    )
    rl_prune_events: int = field(
        default=3, metadata=_help("pruning", "Pruning events during RL (BPF-RL, BPF-SFT/RL).")
    )
    sft_share: float = field(
        default=0.5,
        metadata=_help("pruning", "BPF-SFT/RL: part of the target pruned during SFT (the paper: 0.5)."),
    )

    # Parameters that control the evaluation
    eval_track: str = field(
        default="grand_tour", metadata=_help("evaluation", "Track of the evaluation episodes.")
    )
    eval_episodes: int = field(
        default=2, metadata=_help("evaluation", "Episodes (seeds) per evaluation command.")
    )
    eval_decision_cases: int = field(
        default=80, metadata=_help("evaluation", "Decision cases in the decision evaluation.")
    )

    # Parameters that control the run folder and its checkpoints
    run_dir: str | None = field(
        default=None,
        metadata=_help("output", "Run folder; default runs/<module>-<recipe>-<target>-s<seed>."),
    )
    overwrite: bool = field(
        default=False, metadata=_help("output", "Replace a finished run in run_dir instead of refusing.")
    )
    save_steps: int = field(
        default=50, metadata=_help("output", "Checkpoint every this many steps (resumable).")
    )

    # Parameters that control experiment tracking
    report_to: str = field(
        default="none",
        metadata=_help(
            "tracking",
            "Experiment tracker of losses, reward terms, pruning events and evaluation scores, as transformers "
            "names them (TensorBoard: the tensorboard extra, logs under the stage folders' runs/).",
            ("none", "all", *INTEGRATION_TO_CALLBACK),
        ),
    )

    def __post_init__(self):
        if isinstance(self.prune, dict):
            self.prune = PruneConfig(**self.prune)
        for f in dataclasses.fields(self):
            choices = f.metadata.get("choices")
            value = getattr(self, f.name)
            if choices and value is not None and value not in choices:
                raise ValueError(
                    f"{f.name}={value!r} is not allowed; choose one of {', '.join(map(str, choices))}"
                )
        if not (isinstance(self.target, int | float) and 0 <= self.target < 1):
            raise ValueError(
                f"target={self.target!r} must be in [0, 1) (a fraction of the prunable parameters)"
            )
        if self.recipe == "dense" and self.target:
            self.target = 0.0
        if self.recipe != "dense" and self.target == 0:
            raise ValueError(f"recipe {self.recipe!r} prunes: give a target in (0, 1), or use recipe 'dense'")
        positive = ("sft_steps", "sft_batch_size", "sft_examples", "rl_steps", "rl_prompts_per_step", "reward_workers",
                    "calibration_samples", "rl_prune_events", "eval_episodes", "save_steps", "max_length",
                    "micro_batch_size", "history_samples", "num_iterations")  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} must be a positive integer")
        if (
            isinstance(self.teacher_budget, bool)
            or not isinstance(self.teacher_budget, int)
            or self.teacher_budget < 0
        ):
            raise ValueError(f"teacher_budget={self.teacher_budget!r} must be a non-negative integer")
        for name in ("sft_learning_rate", "rl_learning_rate", "max_grad_norm", "temperature"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value!r} must be a positive number")
        if isinstance(self.behaviors, str | tuple):
            self.behaviors = [self.behaviors] if isinstance(self.behaviors, str) else list(self.behaviors)
        if not self.behaviors or len(set(self.behaviors)) != len(self.behaviors):
            raise ValueError(f"behaviors={self.behaviors!r} must name at least one behaviour, each once")
        for name in self.behaviors:
            check_behavior(name)
        check_summary_commands(self.prompt_style, self.behaviors, self.target_speeds)
        if self.target_speeds == "relative" and self.module != "mpc":
            raise ValueError(
                "target_speeds='relative' is for the mpc module: the decision env draws a case's parameters "
                "before the car drives, when a relative command has no target yet"
            )
        if not 0 < self.sft_share < 1:
            raise ValueError(f"sft_share={self.sft_share!r} must be in (0, 1)")
        group = self.group_size
        if group < 2:
            raise ValueError(
                f"num_generations={group} must be at least 2 (GRPO compares completions in a group)"
            )

    @property
    def group_size(self) -> int:
        """GRPO completions per prompt."""
        return self.num_generations or (4 if self.module == "mpc" else 8)

    @property
    def completion_tokens(self) -> int:
        """Longest completion, tokens."""
        return self.max_completion_length or (750 if self.module == "mpc" else 250)

    @property
    def recovery(self) -> int:
        """RL steps of the ptp+r recovery run."""
        return self.recovery_steps or max(1, self.rl_steps // 3)

    def grpo_steps(self, stage: str) -> int:
        """GRPO steps of the ``rl`` or ``recovery`` stage."""
        return self.rl_steps if stage == "rl" else self.recovery

    @property
    def folder(self) -> Path:
        """The run folder."""
        if self.run_dir:
            return Path(self.run_dir)
        return Path("runs") / f"{self.module}-{self.recipe}-{self.target:g}-s{self.seed}"

    def env_kwargs(self, split: str, track: str | None = None, module: str | None = None) -> dict[str, Any]:
        """Keyword arguments of ``gymnasium.make`` for ``module``'s env (default: this run's module) on ``track``
        (default: the training track)."""
        kwargs: dict[str, Any] = {
            "split": split,
            "track": track or self.train_track,
            "history_samples": self.history_samples,
            "prompt_style": self.prompt_style,
            "answer_style": self.answer_style,
            "graded_form": self.graded_form,
            "conditions": ("train" if split == "train" else "held_out") if self.conditions else "off",
            "behaviors": tuple(self.behaviors),
            "target_speeds": self.target_speeds,
        }
        if (module or self.module) == "mpc":
            kwargs["decision_context"] = self.decision_context
            kwargs["decision_style"] = self.decision_style
            if self.reward_duration and split == "train":
                kwargs["duration"] = self.reward_duration
        return kwargs

    def to_dict(self) -> dict[str, Any]:
        """Flat mapping (pruning fields prefixed), as written to ``config.yaml``."""
        flat = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "prune"}
        flat.update({f"prune_{f.name}": getattr(self.prune, f.name) for f in dataclasses.fields(PruneConfig)})
        return flat

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "configuration") -> RunConfig:
        """Build from a flat mapping; an unknown key is an error naming it and the closest valid keys."""
        valid = _flat_fields()
        unknown = [key for key in values if key not in valid]
        if unknown:
            key = unknown[0]
            near = difflib.get_close_matches(key, list(valid), n=3)
            hint = f"; did you mean {', '.join(near)}?" if near else f"; valid keys: {', '.join(valid)}"
            raise ValueError(f"{source}: unknown key {key!r}{hint}")
        prune = {k[len("prune_") :]: v for k, v in values.items() if k.startswith("prune_")}
        own = {k: v for k, v in values.items() if not k.startswith("prune_")}
        return cls(**own, prune=PruneConfig(**prune))

    def save(self, path: Path) -> None:
        path.write_text(yaml.safe_dump({"version": CONFIG_VERSION, **self.to_dict()}, sort_keys=False))

    @classmethod
    def load(cls, path: Path) -> RunConfig:
        """A config from YAML (a run's ``config.yaml`` or a user file)."""
        values = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(values, dict):
            raise ValueError(f"{path}: a config file is a mapping of keys to values")
        version = values.pop("version", CONFIG_VERSION)
        if version != CONFIG_VERSION:
            raise ValueError(
                f"{path} was written by config version {version}; this bpf-train reads version {CONFIG_VERSION}"
            )
        return cls.from_dict(values, source=str(path))


def _flat_fields() -> dict[str, dataclasses.Field]:
    own = {f.name: f for f in dataclasses.fields(RunConfig) if f.name != "prune"}
    own.update({f"prune_{f.name}": f for f in dataclasses.fields(PruneConfig)})
    return own


def resolve(
    preset: str | None = None, yaml_path: str | None = None, overrides: dict[str, Any] | None = None
) -> RunConfig:
    """Defaults, then ``preset``, then the YAML file, then ``overrides`` (e.g. CLI flags)."""
    values: dict[str, Any] = {}
    if preset is not None:
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        values.update(PRESETS[preset], preset=preset)
    if yaml_path is not None:
        loaded = yaml.safe_load(Path(yaml_path).read_text()) or {}
        if not isinstance(loaded, dict):
            raise ValueError(f"{yaml_path}: a config file is a mapping of keys to values")
        loaded.pop("version", None)
        RunConfig.from_dict({**values, **loaded}, source=str(yaml_path))  # validate keys early
        values.update(loaded)
    values.update(overrides or {})
    return RunConfig.from_dict(values, source="command line" if overrides else "configuration")


def add_dataclass_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls,
    prefix: str = "",
    skip: tuple[str, ...] = (),
    groups: dict[str, argparse._ArgumentGroup] | None = None,
) -> None:
    """One flag per field of dataclass ``cls`` (``--<prefix><name>``, dashes for underscores), help from the
    field's metadata. Flags default to 'not given', so what a preset or YAML file set is kept. With ``groups``
    (section -> argument group), each flag goes in the group of its field's ``section``."""
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        target = groups[f.metadata["section"]] if groups else parser
        name = prefix + f.name
        kind = _base_type(f.type)
        kwargs: dict[str, Any] = {
            "dest": name,
            "default": argparse.SUPPRESS,
            "help": f.metadata.get("help", "").replace("%", "%%"),  # argparse formats help with %
        }
        if kind is bool:
            target.add_argument(
                "--" + name.replace("_", "-"), action=argparse.BooleanOptionalAction, **kwargs
            )
            continue
        if f.metadata.get("choices"):
            kwargs["choices"] = f.metadata["choices"]
        if f.name == "layers":
            kwargs["type"] = _layers
        elif kind is list:
            kwargs.update(nargs="+", type=str)
        else:
            kwargs["type"] = kind
        target.add_argument("--" + name.replace("_", "-"), **kwargs)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of :class:`RunConfig` in one argument group per section, with the pruning fields as
    ``--prune-*`` in the pruning group."""
    groups = {section: parser.add_argument_group(section, title) for section, title in SECTIONS.items()}
    add_dataclass_arguments(parser, RunConfig, skip=("prune",), groups=groups)
    add_dataclass_arguments(groups["pruning"], PruneConfig, prefix="prune_")


def _layers(text: str):
    if text in ("auto", "all"):
        return text
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"layers: 'auto', 'all' or comma-separated indices, got {text!r}"
        ) from None


def _base_type(annotation) -> type:
    """The concrete type of a field annotation (``int | None`` -> int)."""
    hints = {"str": str, "int": int, "float": float, "bool": bool}
    if isinstance(annotation, str):
        head = annotation.split("|")[0].strip()
        return hints.get(head, list if head.startswith("list") else str)
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return next(a for a in typing.get_args(annotation) if a is not type(None))
    return annotation
