"""What both text envs share: configuration fields, spaces, commands from ``reset`` options, rendering."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from racellm_env import behaviors
from racellm_env import conditions as episode_conditions
from racellm_env import params as param_table
from racellm_env.envs.history import COLUMNS
from racellm_env.envs.text_space import PromptText
from racellm_env.mpc import SOLVERS
from racellm_env.prompts import CHARSET, check_answer_style, check_style, check_summary_commands
from racellm_env.tracks import BUILTIN_TRACKS, generator

MAX_COMMAND_CHARS = 1000
MAX_ANSWER_CHARS = 4096
"""Length of the action space's samples; any longer string is accepted as an action too."""
RENDER_MODES = ("rgb_array", "ansi")
RESET_OPTIONS = ("command", "behavior", "target_speed", "track", "params", "conditions")
"""The ``reset`` options both envs take."""


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass(frozen=True)
class SharedConfig:
    """Fields both envs have (see each env's config for the rest)."""

    track: str = field(default="grand_tour", metadata=_help("Built-in track name or TUMFTM CSV path."))
    split: str = field(
        default="train", metadata=_help("Which commands to sample: 'train' or 'eval' (never overlapping).")
    )
    behaviors: tuple[str, ...] = field(
        default=tuple(behaviors.BEHAVIORS),
        metadata=_help(
            "Behaviours to sample commands of (uniformly), from centerline/refvel/reverse/smooth and the "
            "composed centerline+refvel/smooth+refvel/centerline+smooth (two at once; "
            "racellm_env.behaviors.COMPOSED)."
        ),
    )
    target_speeds: str = field(
        default="grid",
        metadata=_help(
            "Target speeds of sampled commands: 'grid' (the split's own: 1.0-5.0 m/s in 0.1 steps for "
            "train, the paper's five for eval), 'continuous' (0.5-6.0 m/s at 0.01 m/s, never on the "
            "training grid) or 'relative' (refvel commands, alone or composed, ask for a change of the "
            "current speed, e.g. 'Slow down by 20%': the target is the change applied to the car's speed when the command is "
            "given, so only the state history tells it; racellm_env.behaviors.relative_commands)."
        ),
    )
    warmup: float = field(
        default=2.0, metadata=_help("Seconds driven with the start parameters before the first prompt.")
    )
    history_seconds: float = field(default=2.0, metadata=_help("Seconds of state history shown."))
    history_samples: int = field(default=10, metadata=_help("Rows of state history shown (evenly spaced)."))
    solver: str = field(default="rti", metadata=_help("MPC solver: 'rti' (SQP-RTI with HPIPM) or 'ipopt'."))
    graded_form: bool = field(
        default=False,
        metadata=_help(
            "Partial credit in the form terms (tags, a parameter dict, known names; see "
            "racellm_env.parsing.format_credit), so that answers which all miss the format still differ "
            "in reward; False = RobotxR1's all-or-nothing terms."
        ),
    )
    conditions: str = field(
        default="off",
        metadata=_help(
            "Episode conditions (racellm_env.conditions): 'off' = the nominal car on `track` (RobotxR1's "
            "task); 'train' or 'held_out' = each reset draws tyre grip, mass, actuation delay, start speed "
            "and a track (built-in or generated) from that split, and `track` is not used."
        ),
    )
    informed: bool = field(
        default=False,
        metadata=_help(
            "Name the episode's conditions in the prompt (the numeric wrapper appends them to its "
            "observation); needs conditions on. Uninformed, they show only in the state history."
        ),
    )
    prompt_style: str = field(
        default="full",
        metadata=_help(
            "Prompt variant: 'full' (RobotxR1's content), 'compact' (no MPC formulation, column legend or "
            "parameter meanings), 'minimal' (command, judged state series, current parameters, answer "
            "format: for small models on CPUs), 'cacheable' (minimal's lines, those every prompt shares "
            "first, so that a deployed model's prompt cache serves them) or 'summary' (cacheable's lines with "
            "each adherence rule's value over the samples in place of the state series); see "
            "racellm_env.prompts."
        ),
    )
    answer_style: str = field(
        default="reasoned",
        metadata=_help(
            "Answer format the prompt asks for and the format term scores: 'reasoned' (RobotxR1's: a "
            "<reasoning> block, then the <answer> block), 'brief' (the same with one line of working in the "
            "reasoning block) or 'bare' (the <answer> block alone: fewer tokens to decode, for deployment); "
            "see racellm_env.prompts.ANSWER_STYLES."
        ),
    )

    def __post_init__(self):
        behaviors.check_split(self.split)
        if not self.behaviors:
            raise ValueError("config.behaviors must name at least one behaviour")
        for name in self.behaviors:
            behaviors.check_behavior(name)
        check_track(self.track)
        check_style(self.prompt_style)
        check_answer_style(self.answer_style)
        behaviors.check_target_speeds(self.target_speeds, "config.target_speeds")
        check_summary_commands(self.prompt_style, self.behaviors, self.target_speeds)
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; choose one of {', '.join(SOLVERS)}")
        if not (isinstance(self.history_samples, int) and 1 <= self.history_samples <= 200):
            raise ValueError(
                f"config.history_samples must be an integer in [1, 200], got {self.history_samples!r}"
            )
        check_seconds("history_seconds", self.history_seconds, positive=True)
        check_seconds("warmup", self.warmup)
        if self.conditions != "off" and self.conditions not in episode_conditions.SPLITS:
            raise ValueError(
                f"config.conditions must be 'off' or one of {', '.join(episode_conditions.SPLITS)}, "
                f"got {self.conditions!r}"
            )
        if not isinstance(self.informed, bool):
            raise ValueError(f"config.informed must be True or False, got {self.informed!r}")
        if self.informed and self.conditions == "off":
            raise ValueError("config.informed names the episode's conditions: it needs conditions='train' or 'held_out'")


def check_seconds(name: str, value: object, positive: bool = False) -> None:
    """A duration in [0, 600] s (or (0, 600] if ``positive``), else a ``ValueError`` naming it."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0) or value > 600:
        bound = "(0, 600]" if positive else "[0, 600]"
        raise ValueError(f"config.{name} must be a number of seconds in {bound}, got {value!r}")


def check_weight(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"reward weight {name} must be a finite number, got {value!r}")


def check_track(track: object) -> str:
    """A built-in track name, ``generated-<seed>`` or an existing ``.csv`` path, else a ``ValueError``."""
    if not isinstance(track, str) or not (
        track in BUILTIN_TRACKS
        or generator.seed_of(track) is not None
        or (track.endswith(".csv") and Path(track).is_file())
    ):
        raise ValueError(
            f"unknown track {track!r}: use one of {', '.join(BUILTIN_TRACKS)}, generated-<seed> or a "
            "TUMFTM .csv file"
        )
    return track


def choose_conditions(
    rng: np.random.Generator, config: SharedConfig, options: Mapping[str, Any]
) -> tuple[episode_conditions.Conditions, str]:
    """The episode's conditions and track: ``options["conditions"]`` (a
    :class:`~racellm_env.conditions.Conditions` or a partial dict) and ``options["track"]`` where given,
    else drawn from ``config.conditions``'s split (nominal on ``config.track`` when it is off). With
    conditions off nothing is drawn, so the episode is RobotxR1's, bit for bit."""
    if config.conditions == "off":
        drawn, track = episode_conditions.NOMINAL, config.track
    else:
        drawn, track = episode_conditions.draw(rng, config.conditions)
    if "conditions" in options:
        drawn = episode_conditions.Conditions.of(options["conditions"])
    return drawn, check_track(options.get("track", track))


def conditions_text(config: SharedConfig, conditions: episode_conditions.Conditions, track: str) -> str | None:
    """What an informed prompt says about the conditions (None when not informed)."""
    return episode_conditions.describe(conditions, track) if config.informed else None


def make_config(cls: type, config: Any, overrides: Mapping[str, Any]):
    """``config`` (an instance of ``cls`` or ``None`` for the defaults) with ``overrides`` replaced."""
    if config is None:
        config = cls()
    elif not isinstance(config, cls):
        raise ValueError(f"config must be a {cls.__name__}, got {type(config).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {unknown}; fields: {', '.join(sorted(names))}")
    if "behaviors" in overrides:
        overrides = {**overrides, "behaviors": tuple(overrides["behaviors"])}
    return dataclasses.replace(config, **overrides)


def observation_space(config: SharedConfig) -> spaces.Dict:
    """``{"prompt": Text, "history": Box(history_samples, len(COLUMNS))}`` (the Text is a
    :class:`~racellm_env.envs.text_space.PromptText`, so that async vector envs read it right)."""
    prompt_chars = 16384 + 160 * config.history_samples + MAX_COMMAND_CHARS
    return spaces.Dict(
        {
            "prompt": PromptText(prompt_chars, min_length=1, charset=CHARSET),
            "history": spaces.Box(-np.inf, np.inf, (config.history_samples, len(COLUMNS)), np.float32),
        }
    )


def action_space() -> spaces.Text:
    return spaces.Text(MAX_ANSWER_CHARS, min_length=0, charset=CHARSET)


def check_options(options: Mapping[str, Any] | None, allowed: tuple[str, ...]) -> dict[str, Any]:
    options = dict(options or {})
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; options: {', '.join(allowed)}")
    return options


def choose_command(
    rng: np.random.Generator, config: SharedConfig, options: Mapping[str, Any]
) -> behaviors.Command:
    """The episode's command: ``options["command"]`` (a :class:`~racellm_env.behaviors.Command`, or text
    together with ``behavior`` and, for ``refvel``, ``target_speed``), else one sampled from the split."""
    command, behavior, speed = options.get("command"), options.get("behavior"), options.get("target_speed")
    if speed is not None:
        speed = behaviors.check_target_speed(speed)
    if isinstance(command, behaviors.Command):
        if behavior is not None or speed is not None:
            raise ValueError("give either a Command or behavior/target_speed, not both")
        chosen = command
    elif isinstance(command, str):
        if behavior is None:
            raise ValueError("a command given as text needs options['behavior'] too")
        behaviors.check_behavior(behavior)
        if behaviors.needs_speed(behavior) != (speed is not None):
            raise ValueError(
                "options['target_speed'] is required for refvel commands (alone or composed) and only for them"
            )
        chosen = behaviors.Command(command, behavior, speed)
    elif command is not None:
        raise ValueError(f"options['command'] must be a Command or text, got {type(command).__name__}")
    else:
        if behavior is None:
            behavior = (
                "refvel" if speed is not None else config.behaviors[int(rng.integers(len(config.behaviors)))]
            )
        chosen = behaviors.sample_command(rng, config.split, behavior, speed, config.target_speeds)
    return check_command(chosen)


def check_command(command: behaviors.Command) -> behaviors.Command:
    if behaviors.needs_speed(command.behavior) and command.change is None:
        behaviors.check_target_speed(command.target_speed)
    text = command.text
    if not text.strip() or len(text) > MAX_COMMAND_CHARS:
        raise ValueError(f"a command must be 1 to {MAX_COMMAND_CHARS} characters, got {len(text)}")
    bad = sorted(set(text) - CHARSET)
    if bad:
        raise ValueError(
            f"command {text!r} has characters outside the prompt charset (printable ASCII): {bad}"
        )
    return command


def check_params(params: object) -> dict[str, float]:
    """Start parameters from ``reset`` options, validated (a ``ValueError`` names a bad entry)."""
    if not isinstance(params, Mapping):
        raise ValueError(f"options['params'] must be a dict of MPC parameters, got {type(params).__name__}")
    return param_table.validate(params)


def init_text_env(env, config_class, config, overrides: dict, render_mode: str | None) -> None:
    """What both envs' ``__init__`` do: the config from a dataclass and/or keywords, the render mode, the spaces."""
    env.config = make_config(config_class, config, overrides)
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"unknown render_mode {render_mode!r}; choose one of {', '.join(RENDER_MODES)}")
    env.render_mode = render_mode
    env.observation_space = observation_space(env.config)
    env.action_space = action_space()
