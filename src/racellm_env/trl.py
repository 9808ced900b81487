"""RaceLLM for stock TRL: a prompt dataset, reward functions, and a multi-turn ``environment_factory``.

Single-turn GRPO in a few lines (``examples/trl_grpo.py`` is the whole script)::

    from trl import GRPOConfig, GRPOTrainer
    from racellm_env import trl as racellm

    env = {"track": "training_ring", "prompt_style": "minimal"}
    trainer = GRPOTrainer(
        model=model, args=GRPOConfig(...), train_dataset=racellm.dataset("train", count=64, **env),
        reward_funcs=racellm.reward_functions(**env),
    )

- :func:`dataset`: a ``datasets.Dataset`` of conversational prompts with the columns that rebuild each
  episode (:data:`racellm_env.episodes.ROW_KEYS`); TRL hands those columns to the reward functions.
- :func:`reward_functions`: one function per reward term (TRL's signature), on the env worker pool
  ``bpf_train`` trains with (:class:`racellm_env.pool.RewardFunctions`: a dead worker is replaced).
- :class:`RaceLLMToolEnv`: an ``environment_factory`` over ``max_turns`` episodes. Its tool
  ``set_mpc_params`` drives the car with the parameters the model passes and returns the driving report
  (:func:`driving_report`); ``get_reward`` returns the episode's return.
- Models without tool calling use the plain text protocol of the env itself: the answer block, then
  :func:`driving_report` as the next user turn (``benchmarks/multi_turn.py`` drives it).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium

from racellm_env import prompts
from racellm_env.episodes import env_options, prompt_rows
from racellm_env.pool import RewardFunctions

DATASET_SEEDS = {"train": 1, "eval": 2}
"""The default row seed of each split's :func:`dataset` (its env seeds start at ``seed * 1_000_003``)."""


def dataset(split: str = "train", module: str = "mpc", count: int = 64, seed: int | None = None, **env_config):
    """``count`` prompts of ``module``'s env (``"mpc"``: RaceLLM-v0, ``"decision"``: RaceLLMDecision-v0) with
    commands of ``split`` (``"train"`` or the held-out ``"eval"`` phrasings), as a ``datasets.Dataset``.

    Columns: ``prompt`` (one user message) and ``env_seed``, ``command``, ``behavior``, ``target_speed`` (NaN
    without one), which rebuild the observation (:func:`racellm_env.episodes.env_options`). ``env_config``
    are ``gymnasium.make`` keywords (``track``, ``prompt_style``, ...); give the reward functions the same.
    """
    from datasets import Dataset

    seed = DATASET_SEEDS.get(split, 0) if seed is None else seed
    return Dataset.from_list(prompt_rows(module, count, {**env_config, "split": split}, seed))


def reward_functions(module: str = "mpc", workers: int = 2, **env_config) -> list[Callable]:
    """TRL reward functions of ``module``'s env, one per reward term, each named after its term.

    Each is ``f(prompts, completions, env_seed, command, behavior, target_speed, **kwargs) -> list[float]``:
    every completion is driven in the episode its row rebuilds, by ``workers`` env processes that live as
    long as the functions (:class:`racellm_env.pool.RewardFunctions`; use it directly to close them
    earlier). Any text is a legal answer: one without a parameter dict earns the env's driving floor (-4).
    ``env_config`` must be the one :func:`dataset` made the prompts with.
    """
    return RewardFunctions(module, workers, **env_config).functions


TOOL_INSTRUCTIONS = (
    "\n\nInstead of writing the answer block, call the tool set_mpc_params with the parameter changes as a "
    "dict. Each call drives the car with them for one turn and returns how it went and the car's new state; "
    "you may call it up to {turns} times to correct your parameters."
)
"""What :meth:`RaceLLMToolEnv.reset` adds to the prompt (``{turns}``: the episode's ``max_turns``)."""


def driving_report(info: Mapping[str, Any], observation: Mapping[str, Any], done: bool) -> str:
    """What the model reads after an answer (a tool's result, or the text protocol's next user turn): how its
    parameters drove against the defaults over the same stretch, what went wrong, and, unless the episode is
    over, the next observation's prompt (the car's state after the drive)."""
    if not info["driven"]:
        lines = [f"Your answer drove nothing: {info['parse_reason']}."]
    else:
        lines = [
            f"Turn {info['turn']}: with your parameters the error was {info['error']:.4g}; the default "
            f"parameters, driven over the same stretch from the same state, scored {info['default_error']:.4g} "
            f"(improvement {100 * info['improvement']:+.1f}%)."
        ]
        events = info["events"]
        if events["crashed_at"] is not None:
            lines.append(f"The car crashed after {events['crashed_at']:.2f} s.")
        if events["left_track_at"] is not None:
            lines.append(f"The car left the track after {events['left_track_at']:.2f} s.")
        lines += [f"Note: {issue}." for issue in info["validity_issues"]]
    if done:
        lines.append("The episode is over.")
    else:
        lines += ["", observation["prompt"]]
    return "\n".join(lines)


class RaceLLMToolEnv:
    """A TRL ``environment_factory`` over RaceLLM-v0 episodes of ``max_turns`` answers.

    ``GRPOTrainer(..., environment_factory=functools.partial(RaceLLMToolEnv, max_turns=2, **env_config))``
    with :func:`dataset` rows (made with the same ``env_config``); or :meth:`factory`. TRL builds one
    instance per rollout and calls:

    - ``reset(**row) -> str``: resets the env to the row's episode (the observation the prompt shows) and
      returns :data:`TOOL_INSTRUCTIONS`, which TRL appends to the prompt;
    - the tool :meth:`set_mpc_params`: one env step with the parameters, returning :func:`driving_report`;
    - ``get_reward() -> float``: the episode's return, the sum of its turns' rewards (an episode without a
      tool call scores what the env gives an answer without parameters).

    Bad input is scored as the env scores it: a ``params`` that is no dict, unknown names or values that are
    no numbers earn a low reward, and the reason is in the report; a call after the episode ended changes
    nothing and says so. The tool's answer always has the answer format, so its format term is 1.
    """

    def __init__(self, max_turns: int = 2, **env_config):
        self.env = gymnasium.make("RaceLLM-v0", max_turns=max_turns, **env_config)
        self.max_turns = max_turns
        self.rewards: list[float] = []
        self.infos: list[dict] = []
        self.done = True

    @classmethod
    def factory(cls, max_turns: int = 2, **env_config) -> Callable[[], RaceLLMToolEnv]:
        """A no-argument factory for ``environment_factory`` (``functools.partial`` of the class)."""
        return functools.partial(cls, max_turns=max_turns, **env_config)

    def reset(self, env_seed: int, command: str, behavior: str, target_speed: float, **_) -> str:
        row = {"command": command, "behavior": behavior, "target_speed": target_speed}
        self.env.reset(seed=int(env_seed), options=env_options(row))
        self.rewards, self.infos, self.done = [], [], False
        return TOOL_INSTRUCTIONS.format(turns=self.max_turns)

    def set_mpc_params(self, params: dict) -> str:
        """Drive the race car with new MPC parameters for one turn and report how it went.

        Args:
            params: The MPC parameters to change, by name, e.g. {"v_max": 3.5, "qn": 20.0}. Parameters left
                out keep their current values.

        Returns:
            The driving report: the error of the drive against the default parameters' over the same
            stretch, any crash or clipped value, then the car's new state (unless the episode is over).
        """
        if self.done:
            return "The episode is over: no more parameter changes are driven."
        return self._step(prompts._blocks("set_mpc_params", f"{prompts.PARAMS_NAME} = {params!r}"))

    def _step(self, answer: str) -> str:
        observation, reward, terminated, truncated, info = self.env.step(answer)
        self.rewards.append(float(reward))
        self.infos.append(info)
        self.done = terminated or truncated
        return driving_report(info, observation, self.done)

    def get_reward(self) -> float:
        """The episode's return: the sum of the rewards of its turns (an episode without a tool call is
        stepped once with an empty answer, which the env scores as an answer without parameters)."""
        if not self.rewards and not self.done:
            self._step("")
        return float(sum(self.rewards))
