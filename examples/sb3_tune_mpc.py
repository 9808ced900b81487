"""A non-LLM baseline: stable-baselines3 learns to tune the MPC through the numeric Box wrapper.

    python examples/sb3_tune_mpc.py                  # PPO, 1024 steps, about 2 minutes on 2 cores
    python examples/sb3_tune_mpc.py --algo sac --timesteps 512

Each step is one closed-loop drive on ``training_ring`` with the parameters the agent picks (0 in
every action entry is the default MPC). The script prints the mean driving reward,
``clip((E_default - E) / E_default, -4, 4)``, of the default parameters and of the trained policy
on the same held-out seeds, per behaviour.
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


def evaluate(policy, seeds: range) -> dict[str, float]:
    """Mean driving reward per behaviour of ``policy(observation) -> action`` on ``seeds``."""
    env = NumericParams(gym.make("RaceLLM-v0", **CONFIG))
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
    args = parser.parse_args()

    env = NumericParams(gym.make("RaceLLM-v0", **CONFIG))
    if args.algo == "ppo":
        model = PPO(
            "MlpPolicy", env, n_steps=128, batch_size=64, learning_rate=1e-3, seed=args.seed, device="cpu"
        )
    else:
        model = SAC("MlpPolicy", env, learning_starts=64, batch_size=64, seed=args.seed, device="cpu")
    model.learn(total_timesteps=args.timesteps)

    held_out = range(10_000, 10_004)
    default = evaluate(lambda obs: np.zeros(env.action_space.shape, np.float32), held_out)
    trained = evaluate(lambda obs: model.predict(obs, deterministic=True)[0], held_out)
    print(f"mean driving reward on held-out seeds after {args.timesteps} {args.algo.upper()} steps")
    print(f"{'behaviour':<12}{'default MPC':>14}{'trained':>10}")
    for name in BEHAVIORS:
        print(f"{name:<12}{default[name]:>14.3f}{trained[name]:>10.3f}")


if __name__ == "__main__":
    main()
