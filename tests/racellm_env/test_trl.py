"""racellm_env.trl: the dataset's rows rebuild their episodes, the reward functions score as the env does,
and the multi-turn tool environment steps the env as its text protocol does."""

from __future__ import annotations

import math

import gymnasium
import pytest

from racellm_env import behaviors, prompts
from racellm_env import trl as racellm
from racellm_env.episodes import ROW_KEYS, env_options

ENV = {"track": "training_ring", "history_samples": 2, "duration": 1.0, "prompt_style": "minimal"}
GOOD = prompts.format_answer({"v_max": 3.0, "track_safety_margin": 0.5}, "Slower and safer.")
ANSWERS = [GOOD, "no parameters here", "new_mpc_params = {'v_max': 'fast', 'bogus': 1.0}"]


def test_dataset_rows_rebuild_their_observations_on_the_split_asked_for():
    rows = racellm.dataset("eval", count=4, **ENV)
    assert rows.column_names == ["prompt", *ROW_KEYS]
    env = gymnasium.make("RaceLLM-v0", split="eval", **ENV)
    held_out = {command.text for command in behaviors.commands("eval")}
    for row in rows:
        observation, info = env.reset(seed=row["env_seed"], options=env_options(row))
        assert row["prompt"] == [{"role": "user", "content": observation["prompt"]}]
        assert info["command"] in held_out
        assert math.isnan(row["target_speed"]) == (row["behavior"] != "refvel")
    assert set(racellm.dataset("train", count=4, **ENV)["command"]).isdisjoint(held_out)


def test_reward_functions_give_each_term_of_the_env_step_for_the_rows_episode():
    row = racellm.dataset("train", count=1, **ENV)[0]
    functions = racellm.reward_functions(workers=1, **ENV)
    columns = {key: [row[key]] * len(ANSWERS) for key in ROW_KEYS}
    conversational = [[{"role": "assistant", "content": text}] for text in ANSWERS]
    scored = {f.__name__: f([row["prompt"]] * len(ANSWERS), conversational, **columns) for f in functions}
    assert list(scored) == ["driving", "format", "extraction", "validity"]

    env = gymnasium.make("RaceLLM-v0", **ENV)
    for i, text in enumerate(ANSWERS):
        env.reset(seed=row["env_seed"], options=env_options(row))
        _, _, _, _, info = env.step(text)
        assert {term: values[i] for term, values in scored.items()} == info["reward_terms"]
    assert scored["driving"][1] == -4.0  # no dict: the env's floor
    assert scored["validity"][2] == 0.0 < scored["validity"][0]  # no known name with a number
    with pytest.raises(ValueError, match="unknown module 'steering'"):
        racellm.reward_functions("steering", **ENV)


def test_tool_env_steps_the_env_as_the_text_protocol_and_returns_the_episode_return():
    row = racellm.dataset("train", count=1, **ENV)[0]
    tool_env = racellm.RaceLLMToolEnv.factory(max_turns=2, **ENV)()
    assert "set_mpc_params" in tool_env.reset(**row)
    first = tool_env.set_mpc_params({"v_max": 3.0, "track_safety_margin": 0.5})
    second = tool_env.set_mpc_params({"v_max": 3.5})
    assert tool_env.set_mpc_params({"v_max": 1.0}).startswith("The episode is over")

    env = gymnasium.make("RaceLLM-v0", max_turns=2, **ENV)
    env.reset(seed=row["env_seed"], options=env_options(row))
    rewards = []
    for params in ({"v_max": 3.0, "track_safety_margin": 0.5}, {"v_max": 3.5}):
        _, reward, done, _, _ = env.step(prompts.format_answer(params, "set_mpc_params"))
        rewards.append(reward)
    assert tool_env.rewards == rewards and tool_env.get_reward() == sum(rewards)
    assert done and "Turn 2:" in second and second.endswith("The episode is over.")
    assert first.startswith("Turn 1:") and "Command:" in first  # the next observation follows the report


@pytest.mark.parametrize("params", ["fast", ["v_max", 3.0], {"v_max": "fast"}, {"steering": 1.0}, {}])
def test_tool_env_scores_bad_parameters_low_and_says_why(params):
    row = racellm.dataset("train", count=1, **ENV)[0]
    tool_env = racellm.RaceLLMToolEnv(max_turns=2, **ENV)
    tool_env.reset(**row)
    report = tool_env.set_mpc_params(params)
    info = tool_env.infos[0]
    assert info["reward_terms"]["validity"] == 0.0
    if not info["driven"]:  # no usable dict: the driving floor, and the episode ends
        assert info["reward_terms"]["driving"] == -4.0 and tool_env.done
    reason = info["parse_reason"] if not info["driven"] else info["validity_issues"][0]
    assert reason in report


def test_tool_env_without_a_tool_call_scores_an_answer_without_parameters():
    row = racellm.dataset("train", count=1, **ENV)[0]
    tool_env = racellm.RaceLLMToolEnv(max_turns=3, graded_form=True, **ENV)
    tool_env.reset(**row)
    env = gymnasium.make("RaceLLM-v0", graded_form=True, **ENV)
    env.reset(seed=row["env_seed"], options=env_options(row))
    assert tool_env.get_reward() == env.step("")[1]


@pytest.mark.slow  # a real GRPOTrainer step (generation and backward) on a tiny model
def test_trl_runs_tool_env_episodes_and_takes_their_reward(tmp_path, embedded_model_dir, monkeypatch):
    from pathlib import Path

    import torch
    import trl
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM

    monkeypatch.setenv("TRL_EXPERIMENTAL_SILENCE", "1")
    tokenizer = AutoTokenizer.from_pretrained(embedded_model_dir)
    # SmolLM2's own template has no tools; TRL's Qwen2.5 template (the same ChatML tokens) has.
    tokenizer.chat_template = (Path(trl.__file__).parent / "chat_templates" / "qwen2_5.jinja").read_text()
    torch.manual_seed(0)
    model = LlamaForCausalLM(
        LlamaConfig(
            vocab_size=len(tokenizer), hidden_size=16, num_attention_heads=2, num_key_value_heads=1,
            num_hidden_layers=1, intermediate_size=32, eos_token_id=tokenizer.eos_token_id,
            pad_token_id=tokenizer.pad_token_id,
        )
    )  # fmt: skip
    args = trl.GRPOConfig(
        output_dir=str(tmp_path), use_cpu=True, bf16=False, gradient_checkpointing=False, max_steps=1,
        per_device_train_batch_size=4, num_generations=4, max_completion_length=8, report_to="none",
        logging_steps=1, save_strategy="no",
    )  # fmt: skip
    trainer = trl.GRPOTrainer(
        model=model,
        args=args,
        processing_class=tokenizer,
        train_dataset=racellm.dataset("train", count=2, **ENV),
        reward_funcs=[],
        environment_factory=racellm.RaceLLMToolEnv.factory(max_turns=2, **ENV),
    )
    trainer.train()
    logged = trainer.state.log_history[0]
    environments = trainer._environment_pool[None]
    assert len(environments) == 4 and all(env.env.unwrapped._command is not None for env in environments)
    # An untrained model calls no tool: every episode scores the env's answer without parameters.
    assert logged["rewards/RaceLLMToolEnv/mean"] == -4.0 == environments[0].get_reward()
