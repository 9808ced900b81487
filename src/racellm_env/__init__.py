"""RaceLLM: a 1:10 race car whose MPC an LLM tunes with text.

The simulator core: :mod:`racellm_env.tracks` (tracks and racing lines), :mod:`racellm_env.car` (the
plant), :mod:`racellm_env.mpc` (the controller), :mod:`racellm_env.sim` (closed-loop runs) and
:mod:`racellm_env.behaviors` (what a driver can ask for, and how close a run comes).
"""

from racellm_env.behaviors import BEHAVIORS, avg_improve
from racellm_env.params import DEFAULTS, PARAMETERS
from racellm_env.sim import Drive, Task, Trajectory, simulate
from racellm_env.tracks import BUILTIN_TRACKS, load_track, read_csv

__all__ = [
    "BEHAVIORS",
    "BUILTIN_TRACKS",
    "DEFAULTS",
    "PARAMETERS",
    "Drive",
    "Task",
    "Trajectory",
    "avg_improve",
    "load_track",
    "read_csv",
    "simulate",
]
