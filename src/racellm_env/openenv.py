"""RaceLLM-v0 as an OpenEnv environment: a server (``openenv-core``'s ``create_app``) and its client.

Needs the ``openenv`` extra (``pip install ".[openenv]"``). Serve, then drive episodes over HTTP/WebSocket::

    python -m racellm_env.openenv --port 8000 --env-config '{"track": "training_ring"}'

    from racellm_env.openenv import RaceLLMAction, RaceLLMClient
    with RaceLLMClient(base_url="http://127.0.0.1:8000").sync() as client:
        result = client.reset(seed=0, command="Drive at 3 m/s", behavior="refvel", target_speed=3.0)
        result = client.step(RaceLLMAction(text="<reasoning>...</reasoning><answer>...</answer>"))
        result.reward, result.done, result.observation.info["reward_terms"]

Each WebSocket session has its own env (``SUPPORTS_CONCURRENT_SESSIONS``), so sessions share no state.
Rewards equal the in-process env's for the same seed, options and answers. Bad input never ends the server
or the session: any text is a legal answer (the env scores it); a ``reset`` the env refuses (an unknown
behaviour, a bad seed) and a ``step`` without a running episode return ``done=True``, the env's lowest
driving reward and the reason in ``observation.error``.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
from typing import Any

import gymnasium
import numpy as np
from openenv.core.client_types import StepResult
from openenv.core.env_client import EnvClient
from openenv.core.env_server import Action, Environment, Observation, State, create_app
from pydantic import Field

import racellm_env  # noqa: F401  (registers the envs)
from racellm_env.envs.racellm import DRIVING_CLIP

RESET_OPTIONS = ("command", "behavior", "target_speed", "track", "params")
"""The env's reset options a ``reset`` request may carry as keywords (JSON values)."""


class RaceLLMAction(Action):
    text: str = Field(description="The LLM's answer: a <reasoning> block, then an <answer> block with "
                      "new_mpc_params = {'name': value, ...}; any text is legal and scored.")  # fmt: skip


class RaceLLMObservation(Observation):
    prompt: str = Field(default="", description="The observation's prompt (empty when there is no episode).")
    history: list[list[float]] = Field(default_factory=list, description="The state history as numbers.")
    info: dict[str, Any] = Field(default_factory=dict, description="The env's info of the reset or step.")
    error: str | None = Field(default=None, description="Why a request could not be served as asked.")


class RaceLLMState(State):
    command: str | None = Field(default=None, description="The episode's command.")
    behavior: str | None = Field(default=None, description="The behaviour the command asks for.")
    done: bool = Field(default=True, description="Whether the episode has ended (or none was started).")


def _plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays, tuples and non-finite floats made JSON-friendly."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class RaceLLMEnvironment(Environment[RaceLLMAction, RaceLLMObservation, RaceLLMState]):
    """One session's RaceLLM-v0 env (``env_config``: ``gymnasium.make`` keywords, e.g. ``max_turns``)."""

    SUPPORTS_CONCURRENT_SESSIONS = True

    def __init__(self, **env_config):
        super().__init__()
        self.env = gymnasium.make("RaceLLM-v0", **env_config)
        self._state = RaceLLMState()

    @property
    def lowest_reward(self) -> float:
        """What a request that drives nothing earns: the env's lowest driving reward."""
        return -DRIVING_CLIP * self.env.unwrapped.config.driving_weight

    def _refused(self, reason: str) -> RaceLLMObservation:
        self._state = RaceLLMState(episode_id=self._state.episode_id, step_count=self._state.step_count)
        return RaceLLMObservation(done=True, reward=self.lowest_reward, error=reason)

    def reset(self, seed: int | None = None, episode_id: str | None = None, **options: Any) -> RaceLLMObservation:
        """Reset with ``seed`` and the env's reset options (:data:`RESET_OPTIONS`; a NaN or null
        ``target_speed`` means none, as in :func:`racellm_env.trl.dataset` rows)."""
        try:
            speed = options.get("target_speed")
            if isinstance(speed, float) and math.isnan(speed):
                options["target_speed"] = None
            options = {k: v for k, v in options.items() if v is not None}
            if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
                raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
            unknown = sorted(set(options) - set(RESET_OPTIONS))
            if unknown:
                raise ValueError(f"unknown reset option(s) {unknown}; options: {', '.join(RESET_OPTIONS)}")
            observation, info = self.env.reset(seed=seed, options=options)
        except (ValueError, TypeError) as error:
            return self._refused(f"reset refused: {error}")
        self._state = RaceLLMState(
            episode_id=episode_id, step_count=0, command=info["command"], behavior=info["behavior"], done=False
        )
        return self._observation(observation, info, reward=None, done=False)

    def step(self, action: RaceLLMAction, timeout_s: float | None = None, **_: Any) -> RaceLLMObservation:
        if self._state.done:
            return self._refused("no episode is running: call reset() first (the last one ended or none began)")
        observation, reward, terminated, truncated, info = self.env.step(action.text)
        done = terminated or truncated
        self._state = self._state.model_copy(update={"step_count": self._state.step_count + 1, "done": done})
        return self._observation(observation, info, reward=float(reward), done=done)

    @staticmethod
    def _observation(observation: dict, info: dict, reward: float | None, done: bool) -> RaceLLMObservation:
        return RaceLLMObservation(
            prompt=observation["prompt"],
            history=_plain(observation["history"]),
            info=_plain(info),
            reward=reward,
            done=done,
        )

    @property
    def state(self) -> RaceLLMState:
        return self._state

    def close(self) -> None:
        self.env.close()


def make_app(max_sessions: int = 8, **env_config):
    """The FastAPI app serving :class:`RaceLLMEnvironment` (``max_sessions`` concurrent WebSocket sessions,
    each with its own env made with ``env_config``)."""
    return create_app(
        functools.partial(RaceLLMEnvironment, **env_config),
        RaceLLMAction,
        RaceLLMObservation,
        env_name="racellm",
        max_concurrent_envs=max_sessions,
    )


class RaceLLMClient(EnvClient[RaceLLMAction, RaceLLMObservation, RaceLLMState]):
    """A client of the server (one session per client); ``.sync()`` gives the blocking form."""

    def _step_payload(self, action: RaceLLMAction) -> dict[str, Any]:
        return action.model_dump(exclude={"metadata"})

    def _parse_result(self, payload: dict[str, Any]) -> StepResult[RaceLLMObservation]:
        reward, done = payload.get("reward"), payload.get("done", False)
        observation = RaceLLMObservation(**payload.get("observation", {}), reward=reward, done=done)
        return StepResult(observation=observation, reward=reward, done=done)

    def _parse_state(self, payload: dict[str, Any]) -> RaceLLMState:
        return RaceLLMState(**payload)


def run_episode(base_url: str, answers: list[str], seed: int | None = None, **options) -> list[StepResult]:
    """Reset with ``seed`` and ``options``, then step with ``answers`` until the episode ends; the results
    (the reset's first)."""
    with RaceLLMClient(base_url=base_url).sync() as client:
        results = [client.reset(seed=seed, **options)]
        for answer in answers:
            if results[-1].done:
                break
            results.append(client.step(RaceLLMAction(text=answer)))
    return results


def main(argv: list[str] | None = None) -> None:
    """``python -m racellm_env.openenv``: serve RaceLLM-v0 with uvicorn."""
    import uvicorn

    parser = argparse.ArgumentParser(prog="python -m racellm_env.openenv", description=main.__doc__)
    parser.add_argument("--host", default="127.0.0.1", help="Address to listen on.")
    parser.add_argument("--port", type=int, default=8000, help="Port to listen on.")
    parser.add_argument("--max-sessions", type=int, default=8, help="Concurrent sessions (one env each).")
    parser.add_argument("--env-config", default="{}", help="gymnasium.make keywords as a JSON object.")
    args = parser.parse_args(argv)
    env_config = json.loads(args.env_config)
    if not isinstance(env_config, dict):
        parser.error("--env-config must be a JSON object")
    gymnasium.make("RaceLLM-v0", **env_config).close()  # a bad config fails here, before serving
    uvicorn.run(make_app(args.max_sessions, **env_config), host=args.host, port=args.port, log_level="warning")


if __name__ == "__main__":
    main()
