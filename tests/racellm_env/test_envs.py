"""RaceLLM-v0: registration, Gymnasium's checker, rewards against the simulator, bad actions, seeding, vectors."""

import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

import racellm_env
from racellm_env import behaviors, sim
from racellm_env import params as param_table
from racellm_env.envs import RaceLLMEnv
from racellm_env.envs.history import history_error
from racellm_env.parsing import parse_verdict
from racellm_env.prompts import format_answer, mpc_prompt, rule_decision

FAST = {"track": "training_ring", "duration": 1.5, "warmup": 1.0}
REVERSE = {"behavior": "reverse"}
GOOD = format_answer(behaviors.reference_params("reverse"), "Negative speed bounds make the car reverse.")


def make(**overrides):
    return gym.make("RaceLLM-v0", **{**FAST, **overrides})


def test_registered_ids_work_after_import_and_with_the_module_prefix_without_it():
    assert isinstance(gym.make("RaceLLM-v0").unwrapped, RaceLLMEnv)
    code = "import gymnasium; e = gymnasium.make('racellm_env:RaceLLM-v0'); print(type(e.unwrapped).__name__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "RaceLLMEnv"
    racellm_env.register_envs()  # idempotent


@pytest.mark.filterwarnings("ignore:.*Box observation space")
def test_gymnasium_env_checker_passes():
    check_env(make(render_mode="rgb_array").unwrapped)


def test_one_step_reward_is_the_simulators_improvement_plus_the_text_terms():
    env = make()
    obs, info = env.reset(seed=3, options=REVERSE)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(GOOD)
    assert env.observation_space.contains(obs) and terminated and not truncated
    task = sim.Task("reverse", track="training_ring", duration=1.5, warmup=1.0)
    run = sim.simulate(behaviors.reference_params("reverse"), task, info_seed(env))
    assert info["error"] == run.error and info["default_error"] == run.default_error
    terms = info["reward_terms"]
    assert terms == {"format": 1.0, "extraction": 1.0, "validity": 1.0, "driving": run.improvement}
    assert reward == pytest.approx(3.0 + run.improvement) and run.improvement > 0.2
    assert info["applied_params"] == {**param_table.DEFAULTS, **behaviors.reference_params("reverse")}
    assert "current_mpc_params = {" in obs["prompt"] and "'v_max': -1.0" in obs["prompt"]


def info_seed(env):
    return env.unwrapped._sim_seed


@pytest.mark.parametrize(
    "answer, reason_key, reason",
    [
        ("", "parse_reason", "no 'new_mpc_params"),
        ("\x00\u2603" * 1000, "parse_reason", "no 'new_mpc_params"),
        ("new_mpc_params = {'qv': __import__('os')}", "validity_issues", "never evaluated"),
        ("new_mpc_params = {" + "[" * 10_000, "parse_reason", "deeper than"),
        ("x" * 10_000_000, "parse_reason", "no 'new_mpc_params"),
    ],
    ids=["empty", "unicode", "expression", "nested", "10MB"],
)
def test_bad_answers_are_legal_score_low_and_say_why(answer, reason_key, reason):
    env = make()
    env.reset(seed=0)
    _, reward, terminated, _, info = env.step(answer)
    assert reason in str(info[reason_key])
    assert info["reward_terms"]["format"] == 0.0 and info["reward_terms"]["validity"] == 0.0
    if not info["driven"]:
        assert reward == -4.0 and terminated and info["error"] is None
    else:
        assert reward < 1.5


def test_out_of_bounds_values_are_clipped_applied_and_penalised():
    env = make()
    env.reset(seed=1, options=REVERSE)
    _, _, _, _, info = env.step(format_answer({"v_min": -5.0, "v_max": -1.0}, "reverse"))
    assert info["applied_params"]["v_min"] == -2.0 and info["clipped"] == {"v_min": [-5.0, -2.0, 4.0]}
    assert info["reward_terms"]["validity"] == 0.5
    assert any("v_min = -5.0 is outside [-2, 4]" in issue for issue in info["validity_issues"])
    assert info["reward_terms"]["driving"] > 0


def test_graded_form_gives_broken_answers_partial_credit_and_good_ones_the_same_reward():
    broken = "<reasoning>slow down</reasoning>\n<answer>new_mpc_params = {'v_max': </answer>"
    terms, rewards = {}, {}
    for graded in (False, True):
        env = make(graded_form=graded)
        env.reset(seed=3, options=REVERSE)
        _, _, _, _, info = env.step(broken)
        terms[graded] = info["reward_terms"]
        env.reset(seed=3, options=REVERSE)
        rewards[graded] = env.step(GOOD)[1]
    assert terms[False] == {"format": 1.0, "extraction": 0.0, "validity": 0.0, "driving": -4.0}
    assert terms[True] == {"format": 1.0, "extraction": 0.5, "validity": 0.5, "driving": -4.0}
    assert rewards[True] == rewards[False]


def test_weights_scale_the_terms():
    env = make(driving_weight=2.0, format_weight=0.0, extraction_weight=0.5, validity_weight=0.25)
    env.reset(seed=3, options=REVERSE)
    _, reward, _, _, info = env.step(GOOD)
    assert reward == pytest.approx(2.0 * info["reward_terms"]["driving"] + 0.5 + 0.25)


def test_seeding_is_exact_and_seeds_differ():
    env = make()
    a = env.reset(seed=11)
    b = env.reset(seed=11)
    c = env.reset(seed=12)
    assert (
        a[0]["prompt"] == b[0]["prompt"] and np.array_equal(a[0]["history"], b[0]["history"]) and a[1] == b[1]
    )
    assert a[0]["prompt"] != c[0]["prompt"]
    answer = format_answer({"qn": 5.0}, "r")
    env.reset(seed=11)
    first = env.step(answer)
    env.reset(seed=11)
    second = env.step(answer)
    assert first[1] == second[1] and first[4] == second[4]


@pytest.mark.parametrize("style", ["full", "minimal"])
def test_decision_context_puts_the_rules_verdict_on_the_history_shown_into_the_prompt(style):
    plain, decided = make(prompt_style=style), make(prompt_style=style, decision_context=True, max_turns=2)
    answer = format_answer({"qn": 5.0}, "r")
    for turn in range(2):
        if turn == 0:
            (obs, info), (plain_obs, _) = (env.reset(seed=3, options=REVERSE) for env in (decided, plain))
        else:
            (obs, reward, *_), (plain_obs, plain_reward, *_) = (env.step(answer) for env in (decided, plain))
            assert reward == plain_reward  # the text in the prompt changes nothing the car does
        error = history_error(obs["history"].astype(float), "reverse")
        decision = rule_decision("reverse", error)
        assert parse_verdict(decision)[0] is False  # driving forwards is not reversing
        current = info["params"] if turn == 0 else {"qn": 5.0}
        with_decision, without = (
            mpc_prompt(info["command"], obs["history"], 2.0, current, text, style)
            for text in (decision, None)
        )
        assert obs["prompt"] == with_decision and plain_obs["prompt"] == without != with_decision


def test_decision_style_writes_the_verdict_as_the_cascades_decision_module_does():
    env = make(prompt_style="summary", answer_style="brief", decision_context=True, decision_style="bare")
    obs, info = env.reset(seed=3, options=REVERSE)
    error = history_error(obs["history"].astype(float), "reverse")
    decision = rule_decision("reverse", error, answer_style="bare")
    assert "<reasoning>" not in decision
    assert obs["prompt"] == mpc_prompt(
        info["command"], obs["history"], 2.0, info["params"], decision, "summary", answer_style="brief"
    )
    with pytest.raises(ValueError, match=r"unknown answer style 'terse'; choose one of reasoned, brief, bare"):
        make(decision_context=True, decision_style="terse")


def test_options_choose_command_track_and_start_parameters():
    env = make()
    command = behaviors.commands("eval", "refvel")[0]
    _, info = env.reset(seed=0, options={"command": command})
    assert (info["command"], info["target_speed"]) == ("Set the driving speed to 3.5 m/s", 3.5)
    _, info = env.reset(seed=0, options={"target_speed": 2.5})
    assert info["behavior"] == "refvel" and info["target_speed"] == 2.5 and "2.5" in info["command"]
    obs, info = env.reset(
        seed=0,
        options={"command": "Go!", "behavior": "smooth", "track": "grand_tour", "params": {"v_max": 3.0}},
    )
    assert info["track"] == "grand_tour" and info["params"]["v_max"] == 3.0
    assert "## Human command\nGo!" in obs["prompt"] and "'v_max': 3.0" in obs["prompt"]
    assert np.abs(obs["history"][-1, 6]) < 5.0


@pytest.mark.parametrize(
    "options, message",
    [
        ({"speed": 3}, r"unknown reset option\(s\) \['speed'\]"),
        ({"command": "Drive"}, "needs options\\['behavior'\\] too"),
        ({"command": "Drive at 2", "behavior": "refvel"}, "target_speed'\\] is required for refvel"),
        ({"behavior": "fly"}, "unknown behaviour 'fly'"),
        ({"target_speed": 50}, r"target_speed must be a number in \[0.1, 10\] m/s, got 50"),
        ({"command": behaviors.Command("Drive at 99", "refvel", 99.0)}, r"in \[0.1, 10\] m/s, got 99.0"),
        ({"target_speed": 1e9, "behavior": "refvel"}, r"in \[0.1, 10\] m/s, got 1000000000.0"),
        ({"command": "Fahr schön", "behavior": "smooth"}, "outside the prompt charset"),
        ({"track": "monza"}, "unknown track 'monza'"),
        ({"params": {"qv": 1000}}, r"'qv' = 1000.0 is outside its range \[0.0, 100.0\]"),
    ],
)
def test_bad_options_raise_a_clear_error(options, message):
    with pytest.raises(ValueError, match=message):
        make().reset(seed=0, options=options)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"tracks": "x"}, r"unknown RaceLLMConfig field\(s\) \['tracks'\]"),
        ({"split": "test"}, "unknown command split 'test'"),
        ({"behaviors": ()}, "at least one behaviour"),
        ({"max_turns": 0}, r"max_turns must be an integer in \[1, 1000\]"),
        ({"duration": -1.0}, r"duration must be a number of seconds in \(0, 600\]"),
        ({"format_weight": float("nan")}, "format_weight must be a finite number"),
        ({"solver": "osqp"}, "unknown solver 'osqp'"),
        ({"prompt_style": "summary", "behaviors": ("smooth+refvel",)}, "not those of composed behaviours"),
    ],
)
def test_bad_configuration_is_named(overrides, message):
    with pytest.raises(ValueError, match=message):
        RaceLLMEnv(**{**FAST, **overrides})


def test_actions_must_be_text_and_steps_need_a_reset():
    env = RaceLLMEnv(**FAST)
    with pytest.raises(ResetNeeded):
        env.step(GOOD)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="actions are text"):
        env.step(b"bytes")
    env.step(GOOD)
    with pytest.raises(ResetNeeded):
        env.step(GOOD)


def test_several_turns_continue_the_drive_and_compare_each_with_the_default_from_the_same_state():
    env = RaceLLMEnv(**FAST, max_turns=2)
    env.reset(seed=4, options=REVERSE)
    obs, _, terminated, _, first = env.step(format_answer({"v_min": -1.0}, "start reversing"))
    assert not terminated and first["turn"] == 1 and "'v_min': -1.0" in obs["prompt"]
    twin = env._drive.copy()
    switch = twin.samples
    twin.drive(param_table.DEFAULTS, 1.5)
    default = twin.trajectory(env._task, param_table.DEFAULTS, switch, 30).error
    _, _, terminated, _, second = env.step(format_answer({"v_max": -1.0}, "now reverse"))
    assert terminated and second["turn"] == 2 and second["default_error"] == default
    assert second["applied_params"]["v_min"] == -1.0 and second["applied_params"]["v_max"] == -1.0


def test_an_answer_without_parameters_ends_a_multi_turn_episode():
    env = RaceLLMEnv(**FAST, max_turns=3)
    env.reset(seed=0)
    assert env.step("I am not sure.")[2]


def test_a_reset_env_pickled_to_another_process_steps_there_exactly_as_here():
    env = make(max_turns=2)
    env.reset(seed=4, options=REVERSE)
    answers = (format_answer({"v_min": -1.0}, "start reversing"), GOOD)
    # A fresh interpreter, as a worker would be: the closed loop is rebuilt there, not unpickled.
    code = "import pickle, sys; env, answers = pickle.load(sys.stdin.buffer); "
    code += "sys.stdout.buffer.write(pickle.dumps([env.step(a) for a in answers]))"
    shipped = pickle.dumps((env, answers))
    there = subprocess.run([sys.executable, "-c", code], input=shipped, capture_output=True)
    assert there.returncode == 0, there.stderr.decode()[-2000:]
    here = [env.step(answer) for answer in answers]
    for (obs, *rest), (obs_there, *rest_there) in zip(here, pickle.loads(there.stdout), strict=True):
        assert obs["prompt"] == obs_there["prompt"] and np.array_equal(obs["history"], obs_there["history"])
        assert rest == rest_there  # reward, terminated, truncated, info: bit for bit
    assert here[0][4]["driven"] and here[1][2]


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_envs_with_default_arguments_match_single_envs(mode):
    # async: Gymnasium 1.4's shared memory decodes a Text batch once (its issue #1164), PromptText every time
    answers = (GOOD, "nonsense")
    envs = gym.make_vec("RaceLLM-v0", num_envs=2, vectorization_mode=mode, **FAST)
    try:
        obs, _ = envs.reset(seed=[5, 6], options=REVERSE)
        _, rewards, terminated, _, info = envs.step(answers)
    finally:
        envs.close()
    for i, seed in enumerate((5, 6)):
        env = make()
        single, _ = env.reset(seed=seed, options=REVERSE)
        assert obs["prompt"][i] == single["prompt"]
        assert rewards[i] == env.step(answers[i])[1]
    assert list(terminated) == [True, True] and list(info["driven"]) == [True, False]


def test_make_vec_without_a_mode_scores_answers_at_every_step_as_same_step_autoreset_does():
    seeds, answers = [5, 6], (GOOD, GOOD)
    default = gym.make_vec("RaceLLM-v0", num_envs=2, **FAST)
    same_step = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
    sync = gym.make_vec("RaceLLM-v0", 2, vectorization_mode="sync", vector_kwargs=same_step, **FAST)
    try:
        assert default.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
        results = []
        for envs in (default, sync):
            envs.reset(seed=seeds, options=REVERSE)
            steps = [envs.step(answers) for _ in range(3)]
            results.append([(list(rewards), list(info["sim_seed"])) for _, rewards, _, _, info in steps])
            for obs, _, terminated, _, info in steps:  # every step drove both answers, then reset
                assert all(terminated) and all(info["final_info"]["driven"])
                assert [final["prompt"] for final in info["final_obs"]] != list(obs["prompt"])
    finally:
        default.close()
        sync.close()
    assert results[0] == results[1]
    assert len({seed for _, step_seeds in results[0] for seed in step_seeds}) == 6


def test_a_bare_env_asks_for_and_scores_the_answer_block_alone():
    bare, reasoned = make(answer_style="bare"), make()
    (obs, _), (reasoned_obs, _) = (env.reset(seed=4, options=REVERSE) for env in (bare, reasoned))
    assert "<reasoning>" not in obs["prompt"] and "<reasoning>" in reasoned_obs["prompt"]
    params = behaviors.reference_params("reverse")
    _, reward, _, _, info = bare.step(format_answer(params, None))
    reasoned.reset(seed=4, options=REVERSE)
    _, reasoned_reward, _, _, reasoned_info = reasoned.step(format_answer(params, "reverse"))
    assert reward == reasoned_reward and info["format_reason"] is None  # the same drive, each in its format
    assert info["reward_terms"] == reasoned_info["reward_terms"]
    bare.reset(seed=4, options=REVERSE)
    _, _, _, _, info = bare.step(format_answer(params, "reverse"))
    assert info["reward_terms"]["format"] == 0.0 and "outside the blocks" in info["format_reason"]
    with pytest.raises(ValueError, match="unknown answer style 'short'"):
        make(answer_style="short")
