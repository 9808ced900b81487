"""RaceLLMDecision-v0: does the car currently do what the human asked? Answer True or False."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.error import ResetNeeded

from racellm_env import behaviors, parsing, prompts, render, sim
from racellm_env import params as param_table
from racellm_env.envs import common
from racellm_env.envs.common import _help
from racellm_env.envs.history import history_error, state_history

STYLES = ("reference", "default", "other", "random")
JITTER = 0.15
"""Relative jitter of the reference parameters of the ``reference`` style."""


@dataclass(frozen=True)
class DecisionConfig(common.SharedConfig):
    """Configuration of :class:`RaceLLMDecisionEnv` (every field can also be passed to ``gymnasium.make``)."""

    settle: float = field(
        default=3.0, metadata=_help("Seconds driven with the sampled parameters before the history window.")
    )
    style_weights: tuple[float, float, float, float] = field(
        default=(0.5, 0.2, 0.2, 0.1),
        metadata=_help(
            "Probabilities of how the observed run is driven: the command's reference parameters (jittered), "
            "the defaults, another behaviour's reference, or 1-3 random parameter changes."
        ),
    )
    correctness_weight: float = field(default=1.0, metadata=_help("Weight of the correctness reward."))
    format_weight: float = field(default=1.0, metadata=_help("Weight of the format reward."))

    def __post_init__(self):
        super().__post_init__()
        if self.target_speeds == "relative":
            raise ValueError(
                "target_speeds='relative' is a RaceLLM-v0 option: a decision case draws its parameters before "
                "the car drives, when a relative command has no target yet; use 'grid' or 'continuous'"
            )
        common.check_seconds("settle", self.settle)
        weights = np.asarray(self.style_weights, dtype=float)
        if (
            weights.shape != (len(STYLES),)
            or not np.all(np.isfinite(weights))
            or weights.min() < 0
            or weights.sum() <= 0
        ):
            raise ValueError(
                f"config.style_weights must be {len(STYLES)} non-negative numbers for {STYLES}, not all zero"
            )
        for name in ("correctness_weight", "format_weight"):
            common.check_weight(name, getattr(self, name))


class RaceLLMDecisionEnv(gym.Env):
    """The decision task of RobotxR1: read a command and the car's recent state, say whether it adheres.

    **Action**: any ``str``, the LLM's answer, ending in ``Adhering to Human: True`` or ``... False`` in an
    ``<answer>`` block after a ``<reasoning>`` block (none with ``answer_style="bare"``;
    :func:`racellm_env.prompts.format_verdict`). The last
    verdict in the text counts; garbage is legal and scores low.

    **Observation**: ``{"prompt": str, "history": float32 array (history_samples, 9)}``: the prompt of
    :func:`racellm_env.prompts.decision_prompt` (command, state history, the adherence rules, answer
    format) and the history as numbers.

    **Reward**: ``correctness_weight * (verdict == label) + format_weight * format`` (a missing verdict is
    wrong; format as in RaceLLM-v0).

    **Label**: the car adheres iff the commanded behaviour's error over the history rows shown,
    ``behaviors.rms_error(behaviors.residuals(behavior, ...))`` (the very residuals and RMS of the
    simulator's ``E_c``/``E_v``/``E_r``/``E_s``, see :func:`racellm_env.envs.history.history_error`), is at most
    the behaviour's ``tolerance`` (0.15 m, 0.3 m/s, 0.3 m/s, 2 m/s^2). So a label is a fact about the
    numbers in the prompt, and the prompt states the rule.

    **Start**: ``reset`` picks a command, then drives the car ``warmup`` seconds with the defaults and
    ``settle + history_seconds`` seconds with parameters of a sampled style (``style_weights``): the
    command's own reference parameters (:func:`racellm_env.behaviors.reference_params`, each value
    jittered by up to 15%), the defaults, another behaviour's reference, or 1-3 random parameter values,
    so that some runs match the command and some do not. Options: ``command``, ``behavior``,
    ``target_speed``, ``track``, ``conditions`` (as in RaceLLM-v0) and ``params`` (drive with these
    instead of a style).

    **Conditions**: ``conditions="train"`` or ``"held_out"`` draws the car's grip, mass, delay, start
    speed and track per episode exactly as RaceLLM-v0 does (its docstring has the ranges), and
    ``informed=True`` names them in the prompt; off by default.

    **End**: every episode is one step (terminated). **Info**: the command, behaviour, target speed,
    track, conditions, style, driven params, ``label``, ``history_error``, ``tolerance``; after the step also ``verdict``,
    ``correct``, ``reward_terms``, ``format_reason`` and ``verdict_reason``.

    **Arguments**: a :class:`DecisionConfig` or its fields as keywords, and ``render_mode``
    (``"rgb_array"`` or ``"ansi"``). Vector envs as for RaceLLM-v0.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": list(common.RENDER_MODES), "render_fps": 1}

    def __init__(
        self, config: DecisionConfig | None = None, render_mode: str | None = None, **overrides: Any
    ):
        common.init_text_env(self, DecisionConfig, config, overrides, render_mode)
        self._trajectory: sim.Trajectory | None = None
        self._done = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = common.check_options(options, common.RESET_OPTIONS)
        config, rng = self.config, self.np_random
        self._command = command = common.choose_command(rng, config, options)
        self._conditions, track = common.choose_conditions(rng, config, options)
        if "params" in options:
            style, params = "given", common.check_params(options["params"])
        else:
            style, params = self._style_params(rng, command)
        sim_seed = int(rng.integers(2**31 - 1))
        drive = sim.Drive(track, sim_seed, config.solver, conditions=self._conditions)
        drive.drive({}, config.warmup)
        switch = drive.samples
        drive.drive(params, config.settle + config.history_seconds)
        task = sim.Task(
            command.behavior, command.target_speed, track, config.settle + config.history_seconds, 0.0
        )
        self._trajectory = drive.trajectory(task, params, switch, drive.samples - switch)
        self._history = state_history(self._trajectory, config.history_seconds, config.history_samples)
        error = history_error(self._history, command.behavior, task.target_speed)
        behavior = behaviors.check_behavior(command.behavior)
        self._done = False
        self._info = {
            "command": command.text,
            "behavior": command.behavior,
            "target_speed": command.target_speed,
            "track": track,
            "conditions": dataclasses.asdict(self._conditions),
            "sim_seed": sim_seed,
            "style": style,
            "params": dict(params),
            "history_error": error,
            "tolerance": behavior.tolerance,
            "label": behavior.adheres(error),
            "ended_early": drive.ended is not None,
        }
        return self._observation(), copy.deepcopy(self._info)

    def _style_params(
        self, rng: np.random.Generator, command: behaviors.Command
    ) -> tuple[str, dict[str, float]]:
        weights = np.asarray(self.config.style_weights, dtype=float)
        style = STYLES[int(rng.choice(len(STYLES), p=weights / weights.sum()))]
        if style == "reference":
            reference = behaviors.reference_params(command.behavior, command.target_speed)
            return style, _clip({k: v * rng.uniform(1 - JITTER, 1 + JITTER) for k, v in reference.items()})
        if style == "other":
            others = [b for b in behaviors.BEHAVIORS if b != command.behavior]
            other = others[int(rng.integers(len(others)))]
            speed = (
                behaviors.sample_command(rng, self.config.split, "refvel").target_speed
                if other == "refvel"
                else None
            )
            return f"other:{other}", behaviors.reference_params(other, speed)
        if style == "random":
            names = rng.choice(len(param_table.NAMES), size=int(rng.integers(1, 4)), replace=False)
            return style, {param_table.NAMES[i]: float(rng.uniform(param_table.LOW[i], param_table.HIGH[i])) for i in sorted(names)}
        return style, {}

    def step(self, action: str):
        if self._trajectory is None or self._done:
            raise ResetNeeded("call reset() before step() (the episode has ended)")
        if not isinstance(action, str):
            raise ValueError(f"RaceLLMDecision-v0 actions are text (str), got {type(action).__name__}")
        judged = judge(action, self._info["label"], self.config.answer_style)
        form = (
            parsing.format_credit(action, self.config.answer_style)
            if self.config.graded_form
            else float(judged["format_reason"] is None)
        )
        terms = {"correctness": float(judged["correct"]), "format": form}
        reward = (
            self.config.correctness_weight * terms["correctness"]
            + self.config.format_weight * terms["format"]
        )
        self._done = True
        self._info.update(judged, reward_terms=terms)
        return self._observation(), float(reward), True, False, copy.deepcopy(self._info)

    def _observation(self) -> dict[str, Any]:
        prompt = prompts.decision_prompt(
            self._command.text,
            self._history,
            self.config.history_seconds,
            self.config.prompt_style,
            common.conditions_text(self.config, self._conditions, self._info["track"]),
            self.config.answer_style,
            self._command.target_speed,
        )
        return {"prompt": prompt, "history": self._history.astype(np.float32)}

    def render(self):
        if self.render_mode is None or self._trajectory is None:
            return None
        if self.render_mode == "rgb_array":
            return render.render_rgb(self._trajectory, f"{self._command.text} ({self._info['style']})")
        keys = ("command", "behavior", "style", "history_error", "tolerance", "label", "verdict")
        return render.ansi_summary(self._trajectory, {k: self._info[k] for k in keys if k in self._info})


def judge(answer: str, label: bool, answer_style: str = "reasoned") -> dict[str, Any]:
    """An answer scored against a label, as ``step`` adds it to ``info``: ``verdict`` (the last one in the
    text, or None), ``correct`` (a verdict equal to ``label``), ``format_reason`` (None when the format of
    ``answer_style`` holds) and ``verdict_reason`` (why no verdict was read, or None). Needs no episode."""
    verdict, verdict_reason = parsing.parse_verdict(answer)
    return {
        "verdict": verdict,
        "correct": verdict is not None and verdict == label,
        "format_reason": parsing.check_format(answer, answer_style),
        "verdict_reason": verdict_reason,
    }


def _clip(params: Mapping[str, float]) -> dict[str, float]:
    return {
        name: float(np.clip(value, param_table.BY_NAME[name].low, param_table.BY_NAME[name].high))
        for name, value in params.items()
    }
