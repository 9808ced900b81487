"""The Box wrapper for classic agents: exact parameter mapping, driving reward, Gymnasium's and SB3's
checkers, re-creation from its spec, a PPO update."""

import gymnasium as gym
import numpy as np
import pytest

from racellm_env import params as param_table
from racellm_env.envs import NumericParams
from racellm_env.envs.wrappers import to_action, to_params

FAST = {"track": "training_ring", "duration": 1.0, "warmup": 1.0}


def make():
    return NumericParams(gym.make("RaceLLM-v0", **FAST))


def test_zero_is_the_default_and_the_corners_are_the_bounds():
    assert to_params(np.zeros(11)) == dict(param_table.DEFAULTS)
    assert list(to_params(-np.ones(11)).values()) == list(param_table.LOW)
    assert list(to_params(np.ones(11) * 5).values()) == list(param_table.HIGH)
    action = np.linspace(-0.9, 0.9, 11)
    assert np.allclose(to_action(to_params(action)), action, atol=1e-6)


def test_observation_and_reward_are_the_wrapped_envs_numbers():
    env = make()
    obs, info = env.reset(seed=3, options={"behavior": "refvel", "target_speed": 2.5})
    assert env.observation_space.contains(obs)
    assert list(obs[:5]) == [0.0, 1.0, 0.0, 0.0, 2.5] and not obs[5:16].any()
    action = to_action({"v_min": 2.5, "v_max": 2.5})
    obs, reward, terminated, _, info = env.step(action)
    assert reward == info["reward_terms"]["driving"] > 0.3 and terminated
    assert info["reward_terms"]["format"] == info["reward_terms"]["validity"] == 1.0
    assert np.allclose(obs[5:16], action, atol=1e-6)
    history = env.unwrapped.observation_space["history"].shape
    assert obs.shape == (16 + history[0] * history[1],)


def test_wrapping_another_env_is_refused():
    with pytest.raises(ValueError, match="wraps a RaceLLMEnv, got CartPoleEnv"):
        NumericParams(gym.make("CartPole-v1"))


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_gymnasium_checker_passes_and_the_spec_rebuilds_the_same_wrapped_env():
    from gymnasium.utils.env_checker import check_env

    env = make()
    check_env(env)
    rebuilt = gym.make(env.spec)
    assert isinstance(rebuilt, NumericParams) and rebuilt.spec == env.spec
    first, _ = env.reset(seed=4)
    again, _ = rebuilt.reset(seed=4)
    assert np.array_equal(first, again)
    action = to_action({"v_max": 3.0})
    assert env.step(action)[1] == rebuilt.step(action)[1]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_stable_baselines3_checker_passes_and_ppo_learns_from_it():
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env

    check_env(make())
    model = PPO("MlpPolicy", make(), n_steps=8, batch_size=8, n_epochs=1, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=8)
    assert any(not np.allclose(a, b.detach()) for a, b in zip(before, model.policy.parameters(), strict=True))
