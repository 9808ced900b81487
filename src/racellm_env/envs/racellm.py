"""RaceLLM-v0: an LLM tunes a race car's MPC with text, and is rewarded for how well the car then drives."""

from __future__ import annotations

import dataclasses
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
from racellm_env.mpc.formulation import DT

DRIVING_CLIP = 4.0
"""The driving reward is ``clip((E_default - E) / E_default, -DRIVING_CLIP, DRIVING_CLIP)``."""


@dataclass(frozen=True)
class RaceLLMConfig(common.SharedConfig):
    """Configuration of :class:`RaceLLMEnv` (every field can also be passed to ``gymnasium.make``)."""

    duration: float | None = field(
        default=None,
        metadata=_help(
            "Seconds each turn drives with the new parameters; None = one lap of the racing line."
        ),
    )
    max_turns: int = field(
        default=1, metadata=_help("Answers per episode (1 = one-step episodes, as in GRPO).")
    )
    driving_weight: float = field(default=1.0, metadata=_help("Weight of the driving reward."))
    format_weight: float = field(
        default=1.0, metadata=_help("Weight of the format reward (one reasoning, one answer block).")
    )
    extraction_weight: float = field(
        default=1.0, metadata=_help("Weight of the extraction reward (a non-empty dict).")
    )
    validity_weight: float = field(
        default=1.0, metadata=_help("Weight of the validity reward (known names, in bounds).")
    )
    decision_context: bool = field(
        default=False,
        metadata=_help(
            "Put a decision module's answer into the prompt: the adherence rule's verdict on the history "
            "shown (racellm_env.prompts.rule_decision), the text a cascade's decision module writes."
        ),
    )
    decision_style: str | None = field(
        default=None,
        metadata=_help(
            "Answer style of that decision answer (racellm_env.prompts.ANSWER_STYLES), the one the cascade's "
            "decision module writes; None: the env's answer_style."
        ),
    )

    def __post_init__(self):
        super().__post_init__()
        if self.duration is not None:
            common.check_seconds("duration", self.duration, positive=True)
        if not (isinstance(self.max_turns, int) and 1 <= self.max_turns <= 1000):
            raise ValueError(f"config.max_turns must be an integer in [1, 1000], got {self.max_turns!r}")
        for name in ("driving_weight", "format_weight", "extraction_weight", "validity_weight"):
            common.check_weight(name, getattr(self, name))
        if self.decision_style is not None:
            prompts.check_answer_style(self.decision_style)

    @property
    def decision_answer_style(self) -> str:
        """The answer style of the decision text in the prompts: ``decision_style``, else ``answer_style``."""
        return self.decision_style or self.answer_style


class RaceLLMEnv(gym.Env):
    """The MPC-tuning task of RobotxR1: read a command and the car's state, answer with MPC parameters.

    **Action**: any ``str``, the LLM's answer. It should hold a ``<reasoning>`` block (none with
    ``answer_style="bare"``) and an ``<answer>`` block with ``new_mpc_params = {'name': value, ...}`` (see
    :mod:`racellm_env.prompts`); anything else,
    including garbage, is legal and earns a low reward. ``action_space`` is a
    ``Text(4096, charset=CHARSET)`` for sampling; longer or other strings are accepted too.

    **Observation**: ``{"prompt": str, "history": float32 array (history_samples, 9)}``: the prompt of
    :func:`racellm_env.prompts.mpc_prompt` (command, state history, current parameters, parameter table,
    MPC formulation, answer format; with ``decision_context`` also the adherence rule's verdict on the
    history, as a cascade's decision module gives it) and the same history as numbers (columns
    :data:`racellm_env.envs.history.COLUMNS`).

    **Reward**: ``driving_weight * driving + format_weight * format + extraction_weight * extraction +
    validity_weight * validity``, where

    - driving = ``clip((E_default - E) / E_default, -4, 4)``: ``E`` is the commanded behaviour's error
      (:mod:`racellm_env.behaviors`) over the turn driven with the answer's parameters, ``E_default`` the
      error of the default parameters driven over the same turn from the same state. A crash or leaving
      the track is scored by the simulator's penalty for every sample not driven (so it is a large
      ``E``); an answer without a parameter dict scores the floor, -4, without driving;
    - format = 1 if the answer is exactly one reasoning block then one answer block (the answer block
      alone with ``answer_style="bare"``), else 0;
    - extraction = 1 if a non-empty ``new_mpc_params`` dict was found, else 0;
    - validity = mean over the dict's entries of 1 (exact name, finite number in bounds), 0.5 (alias) or 0;
      out-of-bounds values are clipped and applied, not rejected (:func:`racellm_env.parsing.check_params`).

    With ``graded_form=True`` the three form terms give partial credit instead
    (:func:`~racellm_env.parsing.format_credit`, :func:`~racellm_env.parsing.extraction_credit`,
    :func:`~racellm_env.parsing.names_credit`), so a group of answers that all miss the format still has
    a reward spread for GRPO to learn from; a well-formed answer scores the same either way.

    **Start**: ``reset`` picks a command (from the config's split and behaviours, or from ``options``),
    places the car on the racing line at a seeded position and speed, and drives ``warmup`` seconds with
    the start parameters (the defaults, or ``options["params"]``). Options: ``command`` (a
    :class:`~racellm_env.behaviors.Command`, or text with ``behavior`` and, for refvel, ``target_speed``),
    ``behavior``, ``target_speed``, ``track``, ``params``, ``conditions`` (a
    :class:`~racellm_env.conditions.Conditions` or a partial dict of them).

    **Commands** beyond the paper's four (off by default): ``behaviors`` may name composed behaviours,
    two at once (``"centerline+refvel"``, ``"smooth+refvel"``, ``"centerline+smooth"``; their combined
    error is ``sqrt(((E_a / tol_a)^2 + (E_b / tol_b)^2) / 2)``, see :mod:`racellm_env.behaviors`), with
    their own train and held-out phrasings; ``target_speeds="continuous"`` draws target speeds from
    0.5-6.0 m/s at 0.01 m/s, never on the 0.1 m/s training grid; ``target_speeds="relative"`` makes
    the commands with a speed (``refvel``, alone or composed) ask for a change of the current speed
    ("Slow down by 20%", "Stay in the middle of the track and slow down by 20%"): the target is the
    change applied to the car's speed at the end of the warm-up (the last row of the state history),
    rounded to 0.01 m/s and clipped to 0.5-6.0 m/s, and ``info["target_speed"]`` reports it.

    **Conditions** (``conditions="train"`` or ``"held_out"``; off by default, which is RobotxR1's task
    bit for bit): each reset draws the car's tyre grip, mass, actuation delay and start speed and the
    track from that split (:mod:`racellm_env.conditions`; built-in and generated tracks, never shared
    between the splits). The MPC keeps its nominal model, so the conditions show only in how the car
    drives, i.e. in the state history; ``informed=True`` also names them in the prompt. Ranges:

    ============  =======  ==============  ==========================  =====
    condition     nominal  train           held_out                    unit
    ============  =======  ==============  ==========================  =====
    grip          1        [0.75, 1]       [0.65, 0.75], [1, 1.1]      x
    mass          1        [0.9, 1.25]     [0.8, 0.9], [1.25, 1.4]     x
    delay         0.125    [0.075, 0.15]   [0.05, 0.075], [0.15, 0.175] s
    start_speed   1        [0.5, 1]        [0.3, 0.5]                  x
    track         -        training_ring,  grand_tour, generated-101,  -
                           generated-1..4  generated-102
    ============  =======  ==============  ==========================  =====

    **Step**: the answer's parameters (missing names keep their current values) drive ``duration`` seconds
    (one lap by default) from where the car is; the next observation shows the end of that drive.

    **End**: terminated after ``max_turns`` answers, when the car leaves the track or crashes, or when an
    answer has no parameter dict. Never truncated.

    **Info**: at reset the command, behaviour, target speed, track, conditions (a dict), simulator seed
    and start parameters;
    at each step also ``error``, ``default_error``, ``improvement`` (``None`` when not driven), ``reward_terms``,
    ``parsed_params``, ``applied_params`` (the full set now in force), ``clipped``, ``parse_reason``,
    ``format_reason``, ``validity_issues``, ``events`` and ``driven``.

    **Arguments**: ``gymnasium.make("RaceLLM-v0", config=RaceLLMConfig(...), render_mode=...)`` or any
    config field as a keyword, e.g. ``gymnasium.make("RaceLLM-v0", track="training_ring", duration=5.0)``.
    ``render_mode``: ``"rgb_array"`` (track, racing line and the drive coloured by speed) or ``"ansi"``.

    **Vector envs**: ``gymnasium.make_vec("RaceLLM-v0", num_envs=n)`` runs ``n`` envs in processes with
    same-step autoreset, so every step scores ``n`` answers (:mod:`racellm_env.envs.vector`); with
    ``vectorization_mode="sync"`` or ``"async"`` pass
    ``vector_kwargs={"autoreset_mode": gymnasium.vector.AutoresetMode.SAME_STEP}`` for the same.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": list(common.RENDER_MODES), "render_fps": 1}

    def __init__(self, config: RaceLLMConfig | None = None, render_mode: str | None = None, **overrides: Any):
        common.init_text_env(self, RaceLLMConfig, config, overrides, render_mode)
        self._drive: sim.Drive | None = None
        self._done = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = common.check_options(options, common.RESET_OPTIONS)
        config = self.config
        command = common.choose_command(self.np_random, config, options)
        self._conditions, track = common.choose_conditions(self.np_random, config, options)
        self._start = common.check_params(options.get("params", {}))
        self._sim_seed = int(self.np_random.integers(2**31 - 1))
        self._drive = sim.Drive(track, self._sim_seed, config.solver, self._start, self._conditions)
        self._drive.drive(self._start, config.warmup)
        self._command = command.resolved(self._drive.speed)  # a relative command's target: from now
        self._task = sim.Task(
            self._command.behavior, self._command.target_speed, track, config.duration, config.warmup
        )
        self._params, self._turn, self._done = dict(self._start), 0, False
        self._trajectory = self._whole_drive(self._drive.samples, 1)
        self._last: dict[str, Any] = {}
        info = {
            "command": self._command.text,
            "behavior": self._command.behavior,
            "target_speed": self._command.target_speed,
            "speed_change": None if command.change is None else dataclasses.asdict(command.change),
            "track": track,
            "conditions": dataclasses.asdict(self._conditions),
            "sim_seed": self._sim_seed,
            "turn": 0,
            "params": dict(self._params),
        }
        return self._observation(), info

    def step(self, action: str):
        if self._drive is None or self._done:
            raise ResetNeeded("call reset() before step() (the episode has ended)")
        if not isinstance(action, str):
            raise ValueError(f"RaceLLM-v0 actions are text (str), got {type(action).__name__}")
        config = self.config
        format_reason = parsing.check_format(action, config.answer_style)
        parsed = parsing.parse_params(action)
        validity = parsing.check_params(parsed)
        if config.graded_form:
            terms = {
                "format": parsing.format_credit(action, config.answer_style),
                "extraction": parsing.extraction_credit(action, parsed),
                "validity": validity.score if parsed.found else parsing.names_credit(action),
            }
        else:
            terms = {
                "format": float(format_reason is None),
                "extraction": float(parsed.found),
                "validity": validity.score,
            }
        error = default_error = None
        if parsed.found:
            seconds = self._task.tested_seconds
            expected = max(round(seconds / DT), 1)
            default_error = self._default_error(seconds, expected)
            applied = {**self._params, **validity.applied}
            switch = self._drive.samples
            self._drive.drive(applied, seconds)
            self._params = applied
            self._trajectory = self._whole_drive(switch, expected)
            error = self._trajectory.error
            terms["driving"] = float(
                np.clip(behaviors.improvement(error, default_error), -DRIVING_CLIP, DRIVING_CLIP)
            )
        else:
            terms["driving"] = -DRIVING_CLIP
        self._turn += 1
        self._done = not parsed.found or self._drive.ended is not None or self._turn >= config.max_turns
        reward = sum(getattr(config, f"{name}_weight") * value for name, value in terms.items())
        events = self._trajectory.events
        info = {
            "command": self._command.text,
            "behavior": self._command.behavior,
            "target_speed": self._command.target_speed,
            "turn": self._turn,
            "error": error,
            "default_error": default_error,
            "improvement": behaviors.improvement(error, default_error) if parsed.found else None,
            "reward_terms": terms,
            "parsed_params": parsed.values,
            "applied_params": dict(self._params),
            "clipped": {name: list(bounds) for name, bounds in validity.clipped.items()},
            "parse_reason": parsed.reason,
            "format_reason": format_reason,
            "validity_issues": list(validity.issues),
            "events": {
                "left_track_at": events.left_track_at,
                "crashed_at": events.crashed_at,
                "lap_completed_at": events.lap_completed_at,
                "solver_fallbacks": events.solver_fallbacks,
            },
            "driven": parsed.found,
        }
        self._last = info
        return self._observation(), float(reward), self._done, False, info

    def _default_error(self, seconds: float, expected: int) -> float:
        """The default parameters' error over this turn, from the same state (cached for a fresh start)."""
        if self._turn == 0 and self._start == param_table.DEFAULTS:
            return sim.default_error(self._task, self._sim_seed, self.config.solver, self._conditions)
        twin = self._drive.copy()
        switch = twin.samples
        twin.drive(param_table.DEFAULTS, seconds)
        return twin.trajectory(self._task, param_table.DEFAULTS, switch, expected).error

    def _whole_drive(self, switch: int, expected: int) -> sim.Trajectory:
        return self._drive.trajectory(self._task, self._params, switch, expected)

    def _observation(self) -> dict[str, Any]:
        config = self.config
        history = state_history(self._trajectory, config.history_seconds, config.history_samples)
        command = self._command
        decision = None
        if config.decision_context:
            error = history_error(history, command.behavior, command.target_speed)
            decision = prompts.rule_decision(
                command.behavior, error, command.target_speed, config.decision_answer_style, config.prompt_style
            )
        prompt = prompts.mpc_prompt(
            command.text,
            history,
            config.history_seconds,
            self._params,
            decision,
            config.prompt_style,
            common.conditions_text(config, self._conditions, self._task.track),
            config.answer_style,
            command.target_speed,
        )
        return {"prompt": prompt, "history": history.astype(np.float32)}

    def render(self):
        if self.render_mode is None or self._drive is None:
            return None
        title = f"{self._command.text} ({self._command.behavior})"
        if self.render_mode == "rgb_array":
            return render.render_rgb(self._trajectory, title)
        header = {"command": self._command.text, "behavior": self._command.behavior, "turn": self._turn}
        header.update(
            {k: self._last[k] for k in ("error", "default_error", "reward_terms") if k in self._last}
        )
        return render.ansi_summary(self._trajectory, header)
