"""Training data from the simulator itself: teacher parameters, SFT pairs and RL prompts.

- :func:`teacher_rule`: what an SFT teacher answers a command with, one of :data:`TEACHERS`: ``search``
  (:func:`teacher_params`: for each behaviour a search over the 11 MPC parameters in the closed-loop
  simulator, started from :func:`racellm_env.behaviors.reference_params`; for ``refvel`` the speed bounds
  follow the command's target speed and the rest is searched; cached on disk per simulator version),
  ``reference`` (the hand-tuned rule itself) or ``plausible`` (:func:`plausible_params`: the reference's
  ideas with mis-sized, missing and extra changes, as an LLM's answers, GPT-4o's in RobotxR1, are).
- :func:`sft_examples`: prompt/completion pairs. MPC prompts are RaceLLM-v0 observations for training
  commands; completions are :func:`racellm_env.prompts.format_answer` of the teacher's parameters with a
  short reasoning built from the parameter table. Decision prompts are RaceLLMDecision-v0 observations,
  completions :func:`racellm_env.prompts.format_verdict` of the rule-based label.
- :func:`rl_prompts`: GRPO prompts with the env seed and options that rebuild each observation exactly,
  so a reward can drive the very situation the model saw (the rows of :mod:`racellm_env.episodes`,
  which ``racellm_env.trl.dataset`` makes too).

Only the ``train`` command split is used here; the evaluation phrasings never reach any training set.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

import racellm_env  # noqa: F401  (registers the envs)
from bpf_train.models import cache_dir
from racellm_env import behaviors, episodes, prompts, sim
from racellm_env import params as param_table
from racellm_env.envs.history import COLUMNS as HISTORY_COLUMNS
from racellm_env.envs.history import NAMES as HISTORY_NAMES
from racellm_env.episodes import Progress, env_options  # noqa: F401  (data.env_options(row): a row's reset options)

TEACHER_SEEDS = (0, 1, 2)
"""Simulator seeds a teacher candidate is scored on."""
TEACHER_SPEEDS = (1.0, 2.0, 3.0, 4.0, 5.0)
"""Target speeds a ``refvel`` teacher candidate is scored on (its changes hold for every speed)."""
PARSIMONY = 0.02
"""Each changed parameter costs this fraction of a candidate's error, so teachers change few parameters
and SFT answers stay short."""
TEACHER_VERSION = 2
"""Version of the teacher's design, part of the cache's file name (2: one rule per behaviour)."""
TEACHERS = ("search", "reference", "plausible")
"""The SFT teachers :func:`teacher_rule` knows."""


@dataclass(frozen=True)
class Teacher:
    """The parameter changes found for one behaviour: a function of the target speed for ``refvel``.

    ``extra`` holds the changes beyond :func:`racellm_env.behaviors.reference_params`'s speed bounds
    (``refvel``) or all the changes (other behaviours); ``error`` is the mean ratio of the error to the
    default parameters' error over the scored seeds (and speeds), NaN for an unsearched reference.
    """

    behavior: str
    extra: dict[str, float]
    error: float

    def params(self, target_speed: float | None = None) -> dict[str, float]:
        """The changes the teacher makes for a command (``target_speed`` for ``refvel`` only)."""
        if self.behavior != "refvel":
            return dict(self.extra)
        speed_rule = behaviors.reference_params("refvel", target_speed)
        return _rounded({**self.extra, **speed_rule}, keep=tuple(speed_rule))


NOT_SIMULATOR = frozenset({"envs", "episodes.py", "pool.py", "trl.py", "openenv.py", "verifiers.py"})
"""The parts of racellm_env outside the simulator (the text envs, and the rows, worker pool and adapters
trainers use): :func:`simulator_fingerprint` leaves them out."""


def simulator_fingerprint() -> str:
    """A hash of the simulator's code and track data: cached teacher results are valid for one version."""
    digest = hashlib.sha256()
    root = resources.files("racellm_env")
    for path in sorted(Path(str(root)).rglob("*")):
        if path.suffix in (".py", ".csv") and not NOT_SIMULATOR.intersection(path.parts):
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def _relative_error(teacher: Teacher, track: str, duration: float) -> float:
    """Mean of error / default error over the seeds (and, for refvel, the speeds) a teacher is scored on."""
    speeds = TEACHER_SPEEDS if teacher.behavior == "refvel" else (None,)
    ratios = []
    for speed in speeds:
        task = sim.Task(teacher.behavior, speed, track, duration)
        for seed in TEACHER_SEEDS:
            run = sim.simulate(teacher.params(speed), task, seed)
            ratios.append(run.error / max(run.default_error, 1e-9))
    return float(np.mean(ratios))


def _rounded(params: dict[str, float], keep: tuple[str, ...] = ()) -> dict[str, float]:
    """Values at 2 significant digits (exact for ``keep``) inside their bounds, and only those that differ
    from the default."""
    out = {}
    for name, value in params.items():
        spec = param_table.BY_NAME[name]
        short = _bounded(name, value) if name in keep else _two_digits(name, value)
        if name in keep or abs(short - spec.default) > 0.01 * (spec.high - spec.low):
            out[name] = short
    return out


def _bounded(name: str, value: float) -> float:
    spec = param_table.BY_NAME[name]
    return min(max(value, spec.low), spec.high)


def _two_digits(name: str, value: float) -> float:
    """``value`` at 2 significant digits, inside the parameter's bounds."""
    return _bounded(name, float(f"{value:.2g}") if value else 0.0)


def evolve(
    start: dict[str, float],
    cost: Callable[[dict[str, float]], float],
    budget: int,
    seed: int = 0,
    pinned: tuple[str, ...] = (),
) -> tuple[dict[str, float], float]:
    """(1+1) evolution strategy over the parameter changes ``start``, in normalised coordinates: the best
    changes found in ``budget`` trials, and their cost.

    Each trial perturbs one to three parameters (not ``pinned``) of the best set so far (step size adapted by
    the 1/5th rule), rounds it (:func:`_rounded`, ``pinned`` left out) and keeps it if ``cost`` drops.
    """
    rng = np.random.default_rng(seed)
    free = [i for i, name in enumerate(param_table.NAMES) if name not in pinned]
    best, best_cost = start, cost(start)
    step = 0.15
    for _ in range(budget):
        candidate = dict(param_table.validate(best))
        for i in rng.choice(free, size=int(rng.integers(1, 4)), replace=False):
            spec = param_table.PARAMETERS[i]
            unit = (candidate[spec.name] - spec.low) / (spec.high - spec.low)
            unit = float(np.clip(unit + step * rng.standard_normal(), 0.0, 1.0))
            candidate[spec.name] = spec.low + unit * (spec.high - spec.low)
        trial = _rounded({k: v for k, v in candidate.items() if k not in pinned})
        trial_cost = cost(trial)
        if trial_cost < best_cost:
            best, best_cost, step = trial, trial_cost, min(step * 1.5, 0.5)
        else:
            step = max(step * 0.85, 0.02)
    return best, best_cost


def search_teacher(behavior: str, track: str, budget: int, duration: float = 8.0, seed: int = 0) -> Teacher:
    """:func:`evolve` from the reference, scored by the mean relative error (:func:`_relative_error`) plus
    :data:`PARSIMONY` per changed parameter.

    ``budget`` is the number of trials; 0 returns the hand-tuned reference unchanged (no simulation).
    For ``refvel`` the speed bounds follow the command's target (the reference's rule) and the search
    changes the other parameters, scored over :data:`TEACHER_SPEEDS`: a teacher is one regular rule per
    behaviour, which a model can learn from a few examples, not a table of unrelated answers per speed.
    """
    behaviors.check_behavior(behavior)
    pinned = ("v_min", "v_max") if behavior == "refvel" else ()
    start = _rounded({} if pinned else behaviors.reference_params(behavior))
    if budget == 0:
        return Teacher(behavior, start, math.nan)

    def changes(extra: dict[str, float]) -> int:
        return len(Teacher(behavior, extra, math.nan).params(TEACHER_SPEEDS[0]))

    def cost(extra: dict[str, float]) -> float:
        error = _relative_error(Teacher(behavior, extra, math.nan), track, duration)
        return error * (1 + PARSIMONY * changes(extra))

    best, best_cost = evolve(start, cost, budget, seed, pinned)
    return Teacher(behavior, best, best_cost / (1 + PARSIMONY * changes(best)))


def teacher_params(track: str, budget: int = 40, progress: Progress = None) -> dict[str, Teacher]:
    """One teacher per behaviour on ``track``, cached on disk per simulator version and budget.

    The cache holds one JSON file per teacher, written to a temporary file and renamed into place: a reader
    never sees a half-written file, and runs searching at the same time keep each other's teachers (the
    search is deterministic, so two runs that find the same one write the same file). An unreadable file
    (e.g. cut off by a crash) is searched again.
    """
    folder = (
        cache_dir() / "teacher" / f"{Path(track).stem}-{simulator_fingerprint()}-v{TEACHER_VERSION}-b{budget}"
    )
    found = {}
    names = list(behaviors.BEHAVIORS)
    todo = names if progress is None else progress(names, len(names), "teacher search")
    for behavior in todo:
        path = folder / f"{behavior}.json"
        try:
            entry = json.loads(path.read_text())
        except (OSError, ValueError):
            teacher = search_teacher(behavior, track, budget)
            entry = {"extra": teacher.extra, "error": teacher.error}
            _write_atomically(path, json.dumps(entry, indent=1))
        found[behavior] = Teacher(behavior, entry["extra"], entry["error"])
    return found


@dataclass(frozen=True)
class PlausibleNoise:
    """How far a plausible teacher's answers stray from :func:`racellm_env.behaviors.reference_params`.

    Each of the reference's changes (the behaviour's key parameters) is kept, with probability ``resize`` at
    its value times a log-normal factor (``size``: the standard deviation of its log), so it is mis-sized and,
    past the default, moved the wrong way; with probability ``miss`` one of them is left out (of two or
    more); every other parameter is changed too with probability ``extra``, its default times a log-normal
    factor (``extra_size``).
    """

    resize: float = 0.5
    size: float = 0.5
    miss: float = 0.05
    extra: float = 0.65
    extra_size: float = 1.8


PLAUSIBLE = PlausibleNoise()
"""The ``plausible`` teacher's noise: its answers score about +34% AvgImprove on the evaluation episodes (mean
of five draw sets, +17 to +48; benchmarks/teachers.py measures it), against the reference rule's +70."""


def plausible_params(
    command: behaviors.Command, draw: int, noise: PlausibleNoise = PLAUSIBLE
) -> dict[str, float]:
    """One plausible answer to ``command`` (see :class:`PlausibleNoise`), the same for the same ``draw``.

    Values have two significant digits and stay inside their bounds; ``v_min <= v_max``
    (an answer asking for a minimum speed above its maximum is not plausible).
    """
    rng = np.random.default_rng([draw, list(behaviors.ALL_BEHAVIORS).index(command.behavior)])
    reference = behaviors.reference_params(command.behavior, command.target_speed)
    keys = list(reference)
    if rng.random() < noise.miss and len(keys) > 1:  # an answer changes at least one parameter
        keys.pop(int(rng.integers(len(keys))))
    answer = {
        name: reference[name]
        * (math.exp(noise.size * rng.standard_normal()) if rng.random() < noise.resize else 1)
        for name in keys
    }
    for name in param_table.NAMES:
        if name not in reference and rng.random() < noise.extra:
            answer[name] = param_table.DEFAULTS[name] * math.exp(noise.extra_size * rng.standard_normal())
    answer = {
        name: short
        for name, value in answer.items()
        if (short := _two_digits(name, value)) != param_table.DEFAULTS[name]
    }
    low, high = (answer.get(name, param_table.DEFAULTS[name]) for name in ("v_min", "v_max"))
    if low > high:
        answer.update(v_min=high, v_max=low)
    return answer


def moves_key_parameters(command: behaviors.Command, answer: dict[str, float]) -> bool:
    """Whether ``answer`` moves every key parameter of the command's behaviour (those the reference rule
    changes) from its default towards the reference's value."""
    reference = behaviors.reference_params(command.behavior, command.target_speed)
    for name, target in reference.items():
        default = param_table.DEFAULTS[name]
        if target != default and np.sign(answer.get(name, default) - default) != np.sign(target - default):
            return False
    return True


Rule = Callable[[behaviors.Command, int], dict[str, float]]
"""A teacher: ``rule(command, draw)`` gives its parameter changes for ``command``; ``draw`` numbers the
answer (a plausible teacher answers each draw differently, the others ignore it)."""


def teacher_rule(teacher: str, track: str, budget: int = 40, progress: Progress = None) -> Rule:
    """The SFT teacher called ``teacher`` (one of :data:`TEACHERS`) for training on ``track``; ``budget``
    is the search teacher's (see :func:`teacher_params`)."""
    if teacher == "search":
        found = teacher_params(track, budget, progress)
        return lambda command, draw: behaviors.merge_parts(
            {part: found[part].params(command.target_speed) for part in behaviors.parts(command.behavior)}
        )
    if teacher == "reference":
        return lambda command, draw: behaviors.reference_params(command.behavior, command.target_speed)
    if teacher == "plausible":
        return plausible_params
    raise ValueError(f"unknown teacher {teacher!r}; choose one of {', '.join(TEACHERS)}")


def _write_atomically(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, scratch = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(descriptor, "w") as file:
            file.write(text)
        os.replace(scratch, path)
    except BaseException:
        Path(scratch).unlink(missing_ok=True)
        raise


def reasoning(
    command: behaviors.Command,
    params: dict[str, float],
    answer_style: str = "reasoned",
    speed_now: float | None = None,
) -> str | None:
    """The teacher's reasoning in ``answer_style``: which behaviour the command asks for (and its target
    speed), the step the answer's parameters follow from, in one sentence (``reasoned``: every token of an
    answer costs the robot decode time) or as the behaviour's name (``brief``: ``refvel 3.5 m/s``); None for
    ``bare``. A relative command (``command.change``) given at ``speed_now`` (the state history's last speed)
    is worked out from the speed the prompt shows (:func:`speed_working`): ``The car drives at 5.02 m/s now:
    0.75 x 5.02 = 3.77 m/s.`` before the goal (``brief``: ``refvel 0.75 x 5.02 = 3.77 m/s``)."""
    style = prompts.check_answer_style(answer_style)
    if style == "bare":
        return None
    working, target = None, command.target_speed
    if command.change is not None and speed_now is not None:
        working, target = speed_working(command.change, speed_now)
    speed = f" {target:g} m/s" if behaviors.needs_speed(command.behavior) else ""
    if style == "brief":
        return f"{command.behavior} {working}" if working else command.behavior + speed
    goal = f"The driver wants the car to {behaviors.ALL_BEHAVIORS[command.behavior].description}"
    goal += f" of{speed}" if speed else ""
    if working:
        goal = f"The car drives at {shown_speed(speed_now)} m/s now: {working}. {goal}"
    return f"{goal}." if params else f"{goal}. The defaults already do it."


def shown_speed(speed: float) -> str:
    """A speed as the prompts' state history prints it (the ``v`` column's digits)."""
    return f"{speed:.{HISTORY_COLUMNS[HISTORY_NAMES.index('v')].digits}f}"


def speed_working(change: behaviors.SpeedChange, speed_now: float) -> tuple[str, float]:
    """The working of a relative command's target from the speed the prompt shows, and that target:
    ``("0.75 x 5.02 = 3.77 m/s", 3.77)``, ``("5.02 - 0.75 = 4.27 m/s", 4.27)``, ``("5.02 m/s kept", 5.02)``;
    a target outside the commandable speeds says so (``1.5 x 5.02 = 7.53, capped at 6 m/s``). It can differ
    by 0.01 m/s from the env's target, which applies the change to the unrounded speed."""
    shown = shown_speed(speed_now)
    target = change.target(float(shown))
    if change.factor == 1.0 and change.delta == 0.0:
        return f"{shown} m/s kept", target
    if change.delta == 0.0:
        term = f"{change.factor:g} x {shown}"
    else:
        term = f"{shown} {'+' if change.delta > 0 else '-'} {abs(change.delta):g}"
        term = term if change.factor == 1.0 else f"{change.factor:g} x {term}"
    unclipped = round(change.factor * float(shown) + change.delta, 2)
    if abs(unclipped - target) > 1e-9:
        bound = "capped at" if unclipped > target else "raised to"
        return f"{term} = {unclipped:.2f}, {bound} {target:g} m/s", target
    return f"{term} = {target:.2f} m/s", target


def _check_training_split(env_kwargs: dict) -> None:
    if env_kwargs.get("split") != "train":
        raise ValueError(
            "training data comes from training commands only: env_kwargs['split'] must be 'train'"
        )


def _rows(
    env_id: str, count: int, seed: int, env_kwargs: dict, progress: Progress
) -> list[tuple[int, dict, dict]]:
    """``(env_seed, observation, info)`` of ``count`` resets with explicit training commands
    (:func:`racellm_env.episodes.resets`)."""
    _check_training_split(env_kwargs)
    return episodes.resets(env_id, count, seed, env_kwargs, progress)


def sft_examples(
    module: str,
    count: int,
    env_kwargs: dict,
    seed: int = 0,
    teacher_budget: int = 40,
    progress: Progress = None,
    teacher: str = "search",
) -> list[dict]:
    """``count`` conversational prompt/completion pairs for SFT of ``module`` ('mpc' or 'decision').

    ``env_kwargs`` configure the env that makes the prompts (``split`` must be ``"train"``) and the answers'
    ``answer_style``; MPC answers come from ``teacher`` (see :func:`teacher_rule`), each example's env seed
    its draw.
    """
    _check_training_split(env_kwargs)  # before the teacher search, which can take minutes
    if teacher not in TEACHERS:
        raise ValueError(f"unknown teacher {teacher!r}; choose one of {', '.join(TEACHERS)}")
    examples = []
    style = prompts.check_answer_style(env_kwargs.get("answer_style", "reasoned"))
    if module == "mpc":
        rule = teacher_rule(teacher, env_kwargs["track"], teacher_budget, progress)
        for env_seed, observation, info in _rows("RaceLLM-v0", count, seed, env_kwargs, progress):
            change = info["speed_change"] and behaviors.SpeedChange(**info["speed_change"])
            command = behaviors.Command(info["command"], info["behavior"], info["target_speed"], change)
            params = rule(command, env_seed)
            speed_now = float(observation["history"][-1, HISTORY_NAMES.index("v")])
            answer = prompts.format_answer(params, reasoning(command, params, style, speed_now))
            examples.append(_pair(observation["prompt"], answer))
    elif module == "decision":
        for _, observation, info in _rows("RaceLLMDecision-v0", count, seed, env_kwargs, progress):
            verdict = prompts.rule_decision(info["behavior"], info["history_error"], info["target_speed"], style,
                                            env_kwargs.get("prompt_style", "full"))  # fmt: skip
            examples.append(_pair(observation["prompt"], verdict))
    else:
        raise ValueError(f"unknown module {module!r}; choose 'mpc' or 'decision'")
    return examples


def _pair(prompt: str, completion: str) -> dict:
    return {
        "prompt": [{"role": "user", "content": prompt}],
        "completion": [{"role": "assistant", "content": completion}],
    }


def rl_prompts(
    module: str, count: int, env_kwargs: dict, seed: int = 1, progress: Progress = None
) -> list[dict]:
    """GRPO rows of training commands: the conversational prompt plus the env seed and command that rebuild
    its observation (:func:`racellm_env.episodes.prompt_rows`; :func:`racellm_env.episodes.env_options`
    turns a row into its reset options)."""
    _check_training_split(env_kwargs)
    return episodes.prompt_rows(module, count, env_kwargs, seed, progress)
