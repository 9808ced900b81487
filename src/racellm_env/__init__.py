"""RaceLLM: a 1:10 race car whose MPC an LLM tunes with text.

The simulator core: :mod:`racellm_env.tracks` (tracks and racing lines), :mod:`racellm_env.car` (the
plant), :mod:`racellm_env.mpc` (the controller), :mod:`racellm_env.sim` (closed-loop runs) and
:mod:`racellm_env.behaviors` (what a driver can ask for, its commands, and how close a run comes).

The environments an LLM acts in with text: :mod:`racellm_env.envs` (``gymnasium.make("RaceLLM-v0")``
and ``"RaceLLMDecision-v0"`` after ``import racellm_env``, or ``gymnasium.make("racellm_env:RaceLLM-v0")``
without it), their prompts (:mod:`racellm_env.prompts`), answer parser (:mod:`racellm_env.parsing`) and
pictures (:mod:`racellm_env.render`).
"""

from racellm_env.behaviors import BEHAVIORS, Command, avg_improve, commands
from racellm_env.envs import (
    DecisionConfig,
    NumericParams,
    RaceLLMConfig,
    RaceLLMDecisionEnv,
    RaceLLMEnv,
    register_envs,
)
from racellm_env.params import DEFAULTS, PARAMETERS
from racellm_env.sim import Drive, Task, Trajectory, simulate
from racellm_env.tracks import BUILTIN_TRACKS, load_track, read_csv

register_envs()

__all__ = [
    "BEHAVIORS",
    "BUILTIN_TRACKS",
    "DEFAULTS",
    "PARAMETERS",
    "Command",
    "DecisionConfig",
    "Drive",
    "NumericParams",
    "RaceLLMConfig",
    "RaceLLMDecisionEnv",
    "RaceLLMEnv",
    "Task",
    "Trajectory",
    "avg_improve",
    "commands",
    "load_track",
    "read_csv",
    "simulate",
]
