"""A non-LLM baseline: stable-baselines3 learns to tune the MPC through the numeric Box wrapper.

    python examples/sb3_tune_mpc.py                  # PPO, 1024 steps, about 2 minutes on 2 cores
    python examples/sb3_tune_mpc.py --algo sac --timesteps 512
    python examples/sb3_tune_mpc.py --conditions     # train on the training conditions, test on held-out ones

Each step is one closed-loop drive with the parameters the agent picks (0 in every action entry is the
default MPC): on ``training_ring``, or with ``--conditions`` under conditions drawn per episode (grip,
mass, delay, start speed, track; :mod:`racellm_env.conditions`), the training split while learning and
the held-out split when tested. The script prints the mean driving reward,
``clip((E_default - E) / E_default, -4, 4)``, of the default parameters and of the trained policy
on the same held-out seeds, per behaviour. ``benchmarks/headroom.py`` uses :func:`train` for its SB3 row.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
from stable_baselines3 import PPO, SAC

import racellm_env  # noqa: F401  (registers RaceLLM-v0)
from racellm_env.behaviors import BEHAVIORS
from racellm_env.envs import NumericParams

CONFIG = {"track": "training_ring", "duration": 3.0, "warmup": 1.0}


def numeric_env(config: dict) -> NumericParams:
    """RaceLLM-v0 with ``config`` (keyword fields of RaceLLMConfig) behind the numeric wrapper."""
    return NumericParams(gym.make("RaceLLM-v0", **config))


def train(algo: str, timesteps: int, seed: int, config: dict, callback=None):
    """A PPO or SAC model trained for ``timesteps`` one-step episodes of :func:`numeric_env` (``config``);
    ``callback`` is passed to ``learn``."""
    env = numeric_env(config)
    if algo == "ppo":
        model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, learning_rate=1e-3, seed=seed, device="cpu")
    elif algo == "sac":
        model = SAC("MlpPolicy", env, learning_starts=64, batch_size=64, seed=seed, device="cpu")
    else:
        raise ValueError(f"unknown algorithm {algo!r}; choose ppo or sac")
    return model.learn(total_timesteps=timesteps, callback=callback)


def evaluate(policy, seeds: range, config: dict) -> dict[str, float]:
    """Mean driving reward per behaviour of ``policy(observation) -> action`` on ``seeds``."""
    env = numeric_env(config)
    rewards: dict[str, list[float]] = {name: [] for name in BEHAVIORS}
    for seed in seeds:
        for name in BEHAVIORS:
            options = {"behavior": name, **({"target_speed": 2.5} if name == "refvel" else {})}
            observation, _ = env.reset(seed=seed, options=options)
            rewards[name].append(env.step(policy(observation))[1])
    return {name: float(np.mean(values)) for name, values in rewards.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=("ppo", "sac"), default="ppo")
    parser.add_argument("--timesteps", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--conditions", action="store_true", help="train on training conditions, test on held-out ones")
    args = parser.parse_args()

    if args.conditions:
        learn, test = {**CONFIG, "conditions": "train"}, {**CONFIG, "conditions": "held_out"}
        for config in (learn, test):
            del config["track"]  # drawn per episode
    else:
        learn = test = CONFIG
    model = train(args.algo, args.timesteps, args.seed, learn)
    held_out = range(10_000, 10_004)
    shape = model.action_space.shape
    default = evaluate(lambda obs: np.zeros(shape, np.float32), held_out, test)
    trained = evaluate(lambda obs: model.predict(obs, deterministic=True)[0], held_out, test)
    print(f"mean driving reward on held-out seeds after {args.timesteps} {args.algo.upper()} steps")
    print(f"{'behaviour':<12}{'default MPC':>14}{'trained':>10}")
    for name in BEHAVIORS:
        print(f"{name:<12}{default[name]:>14.3f}{trained[name]:>10.3f}")


if __name__ == "__main__":
    main()
