"""Training data: only training commands, teacher answers that parse back, prompts that rebuild exactly."""

import re

import gymnasium
import numpy as np
import pytest

from bpf_train import data, recipes
from bpf_train.config import resolve
from racellm_env import behaviors, parsing, prompts
from racellm_env.behaviors import normalize_command

ENV = {"split": "train", "track": "training_ring", "history_samples": 3}


@pytest.fixture(scope="module")
def mpc_examples():
    return data.sft_examples("mpc", 12, {**ENV, "prompt_style": "minimal"}, seed=0, teacher_budget=0)


def test_evaluation_phrasings_never_reach_training_data(mpc_examples):
    evaluation = {normalize_command(c.text) for c in behaviors.commands("eval")}
    decision = data.sft_examples("decision", 8, ENV, seed=0)
    rows = data.rl_prompts("mpc", 8, {**ENV, "prompt_style": "minimal"})
    texts = [e["prompt"][0]["content"] for e in mpc_examples + decision] + [
        r["prompt"][0]["content"] for r in rows
    ]
    for text in texts:
        command = re.search(r"(?:## Human command\n|\nCommand: )(.*)", text).group(1)
        assert normalize_command(command) not in evaluation


def test_the_evaluation_split_is_refused_before_any_teacher_search(monkeypatch):
    def search(*args, **kwargs):
        raise AssertionError("the teacher search ran before the split was checked")

    monkeypatch.setattr(data, "search_teacher", search)
    for module in ("mpc", "decision"):
        with pytest.raises(ValueError, match="training commands only"):
            data.sft_examples(module, 2, {**ENV, "split": "eval"})
    with pytest.raises(ValueError, match="training commands only"):
        data.rl_prompts("mpc", 2, {**ENV, "split": "eval"})


def test_teacher_cache_keeps_a_concurrent_runs_teachers_and_skips_a_cut_off_file(tmp_path, monkeypatch):
    monkeypatch.setenv("BPF_CACHE_DIR", str(tmp_path))
    keys = list(behaviors.BEHAVIORS)
    searched = []
    search = data.search_teacher
    monkeypatch.setattr(data, "search_teacher", lambda *a, **k: searched.append(a[0]) or search(*a, **k))

    def first_teacher_only(items, total, description):
        # Another run searches (and caches) the last teacher after this one has started; then this run
        # searches the first teacher and is interrupted.
        data.teacher_params("training_ring", 0, progress=lambda items, total, description: list(items)[-1:])
        yield next(iter(items))

    data.teacher_params("training_ring", 0, progress=first_teacher_only)
    assert searched == [keys[-1], keys[0]]
    assert len(data.teacher_params("training_ring", 0)) == len(keys)
    assert searched[2:] == keys[1:-1]  # both runs' teachers came from the cache
    (folder,) = (data.cache_dir() / "teacher").iterdir()
    (folder / f"{keys[0]}.json").write_text('{"extra": {"v_m')  # cut off mid-write
    data.teacher_params("training_ring", 0)
    assert searched[len(keys) :] == [keys[0]] and not list(folder.glob(".*"))  # no temporary file left


def test_teacher_answers_parse_back_to_the_teacher_parameters(mpc_examples):
    for example in mpc_examples:
        answer = example["completion"][0]["content"]
        assert parsing.check_format(answer) is None
        parsed = parsing.parse_params(answer)
        assert parsed.found and parsing.check_params(parsed).score == 1.0
        assert "The driver wants the car to " in answer


def test_rl_rows_rebuild_the_same_observation():
    kwargs = {**ENV, "prompt_style": "minimal"}
    rows = data.rl_prompts("mpc", 3, kwargs, seed=4)
    env = gymnasium.make("RaceLLM-v0", **kwargs)
    for row in rows:
        observation, _ = env.reset(seed=row["env_seed"], options=data.env_options(row))
        assert observation["prompt"] == row["prompt"][0]["content"]


def test_a_refvel_teacher_is_one_rule_that_follows_the_commanded_speed(tmp_path, monkeypatch):
    monkeypatch.setenv("BPF_CACHE_DIR", str(tmp_path))
    teacher = data.search_teacher("refvel", "training_ring", budget=2, duration=4.0)
    assert teacher.error < 0.5  # mean error over the scored speeds at most half the default's
    for speed in (1.25, 2.0, 3.3):
        params = teacher.params(speed)
        assert params["v_min"] == params["v_max"] == speed
        assert {k: v for k, v in params.items() if k not in ("v_min", "v_max")} == teacher.extra
    assert teacher.params(4.5)["v_min"] == 4.0  # v_min's upper bound


@pytest.mark.parametrize("recipe", ["dense", "ptp", "ptp+r", "sft-stage", "bpf-rl", "bpf-sft-rl"])
def test_every_recipe_maps_to_the_papers_schedule(recipe):
    config = resolve("paper", overrides={"recipe": recipe, "target": 0.3 if recipe != "dense" else 0.0})
    schedule = recipes.schedule(config)
    expected = {
        "dense": None,
        "ptp": [("post", 0, 0.3)],
        "ptp+r": [("post", 0, 0.3)],
        "sft-stage": [("sft", 100, 0.3)],
        "bpf-rl": [("rl", 400, 0.1), ("rl", 500, 0.2), ("rl", 600, 0.3)],
        "bpf-sft-rl": [("sft", 100, 0.15), ("rl", 400, 0.2), ("rl", 500, 0.25), ("rl", 600, 0.3)],
    }[recipe]
    if expected is None:
        assert schedule is None
    else:
        assert [(e.stage, e.step, pytest.approx(e.ratio)) for e in schedule.events] == expected
    assert recipes.stages(config) == (("sft", "rl", "recovery") if recipe == "ptp+r" else ("sft", "rl"))


def test_a_plausible_teacher_answers_like_an_llm_right_in_direction_wrong_in_size():
    answers = {name: [] for name in behaviors.BEHAVIORS}
    for draw, command in enumerate(behaviors.commands("train")):
        params = data.plausible_params(command, draw)
        text = prompts.format_answer(params, data.reasoning(command, params))
        parsed = parsing.parse_params(text)
        assert (
            parsing.check_format(text) is None and parsed.found and parsing.check_params(parsed).score == 1.0
        )
        assert params == data.plausible_params(command, draw)  # seeded by the draw
        answers[command.behavior].append((command, params))
    for name, pairs in answers.items():
        reference = [behaviors.reference_params(c.behavior, c.target_speed) for c, _ in pairs]
        assert len({tuple(sorted(p.items())) for _, p in pairs}) >= 3, name
        assert np.mean([data.moves_key_parameters(c, p) for c, p in pairs]) >= 0.8, name
        assert any(set(p) - set(r) for (_, p), r in zip(pairs, reference, strict=True)), (
            f"{name}: no extra change"
        )
        assert sum(p != r for (_, p), r in zip(pairs, reference, strict=True)) > len(pairs) / 2, name


def test_the_reference_teacher_answers_the_hand_tuned_rule_and_an_unknown_teacher_is_named():
    kwargs = {**ENV, "prompt_style": "minimal"}
    rows = data.rl_prompts("mpc", 4, kwargs, seed=0)  # the SFT rows of the same seed
    for row, example in zip(
        rows, data.sft_examples("mpc", 4, kwargs, seed=0, teacher="reference"), strict=True
    ):
        command = data.env_options(row)["command"]
        answer = parsing.parse_params(example["completion"][0]["content"]).values
        assert answer == behaviors.reference_params(command.behavior, command.target_speed)
    plausible = data.sft_examples("mpc", 4, kwargs, seed=0, teacher="plausible")
    assert plausible == data.sft_examples("mpc", 4, kwargs, seed=0, teacher="plausible")
    with pytest.raises(ValueError, match="unknown teacher 'gpt'; choose one of search, reference, plausible"):
        data.sft_examples("mpc", 2, kwargs, teacher="gpt")


def test_bare_sft_examples_are_the_reasoned_ones_without_their_reasoning():
    for module in ("mpc", "decision"):
        kwargs = {**ENV, "prompt_style": "minimal"}
        reasoned = data.sft_examples(module, 4, kwargs, seed=0, teacher="reference")
        bare = data.sft_examples(module, 4, {**kwargs, "answer_style": "bare"}, seed=0, teacher="reference")
        for r, b in zip(reasoned, bare, strict=True):
            answer, bare_answer = r["completion"][0]["content"], b["completion"][0]["content"]
            assert bare_answer == answer[answer.index("<answer>") :]
            assert parsing.check_format(bare_answer, "bare") is None
            assert (
                "<reasoning>" not in b["prompt"][0]["content"] and "<reasoning>" in r["prompt"][0]["content"]
            )
    with pytest.raises(
        ValueError, match="answer_style='none' is not allowed; choose one of reasoned, brief, bare"
    ):
        resolve("cpu-quick", overrides={"answer_style": "none"})


def test_brief_sft_examples_keep_one_line_of_working_before_the_same_answer():
    kwargs = {**ENV, "prompt_style": "minimal"}
    for module in ("mpc", "decision"):
        bare = data.sft_examples(module, 4, {**kwargs, "answer_style": "bare"}, seed=0, teacher="reference")
        brief = data.sft_examples(module, 4, {**kwargs, "answer_style": "brief"}, seed=0, teacher="reference")
        for b, r in zip(bare, brief, strict=True):
            answer = r["completion"][0]["content"]
            assert parsing.check_format(answer, "brief") is None and answer.endswith(
                b["completion"][0]["content"]
            )
            working = answer[len("<reasoning>\n") : answer.index("\n</reasoning>")]
            assert "\n" not in working and len(working) < 80, working
            assert "your working, in one line" in r["prompt"][0]["content"]
    decision = prompts.rule_decision("refvel", 0.412, 3.5, "brief")
    assert decision.startswith("<reasoning>\nrefvel: rms(v - 3.5) = 0.412 m/s > 0.3 m/s\n</reasoning>")
    assert "centerline: rms(centre_offset) = 0.100 m <= 0.15 m" in prompts.rule_decision(
        "centerline", 0.1, None, "brief"
    )
    summary = prompts.rule_decision("refvel", 0.412, 3.5, "brief", "summary")  # the prompt shows the value
    assert summary.startswith("<reasoning>\nrefvel: 0.412 m/s > 0.3 m/s\n</reasoning>")
    assert (
        data.reasoning(behaviors.Command("Go at 2 m/s", "refvel", 2.0), {"v_max": 2.0}, "brief")
        == "refvel 2 m/s"
    )


def test_a_relative_commands_reasoning_works_its_target_out_from_the_speed_the_prompt_shows():
    kwargs = {**ENV, "prompt_style": "minimal", "target_speeds": "relative", "behaviors": ("refvel",)}
    for style in ("reasoned", "brief"):
        for example in data.sft_examples(
            "mpc", 3, {**kwargs, "answer_style": style}, seed=0, teacher="reference"
        ):
            prompt, answer = example["prompt"][0]["content"], example["completion"][0]["content"]
            shown = re.search(r"; v ([-\d., ]+) m/s", prompt).group(1).split(", ")[-1]
            command = re.search(r"\nCommand: (.*)", prompt).group(1)
            change = dict(behaviors.RELATIVE_PHRASINGS["train"])[command]
            working, target = data.speed_working(change, float(shown))
            assert working.startswith(shown) or working.startswith(f"{change.factor:g} x {shown}")
            expected = (
                f"The car drives at {shown} m/s now: {working}."
                if style == "reasoned"
                else f"refvel {working}"
            )
            assert expected in answer
            written = parsing.parse_params(answer).values["v_max"]  # the env's target: the unrounded speed's
            assert abs(written - target) <= 0.011
    change = behaviors.SpeedChange
    assert data.speed_working(change(0.75), 5.0225) == ("0.75 x 5.02 = 3.76 m/s", 3.76)
    assert data.speed_working(change(1.0, -0.75), 5.0225) == ("5.02 - 0.75 = 4.27 m/s", 4.27)
    assert data.speed_working(change(), 5.0225) == ("5.02 m/s kept", 5.02)
    assert data.speed_working(change(1.5), 5.0225) == ("1.5 x 5.02 = 7.53, capped at 6 m/s", 6.0)
    assert data.speed_working(change(1.0, -2.0), 1.2) == ("1.20 - 2 = -0.80, raised to 0.5 m/s", 0.5)
    command = behaviors.Command("Slow down by 25%", "refvel", 3.77, change(0.75))
    assert data.reasoning(command, {"v_max": 3.77}) == (  # no speed given: the target as the row keeps it
        "The driver wants the car to drive at a commanded reference speed of 3.77 m/s."
    )


def test_teachers_answer_composed_commands_by_merging_their_parts(monkeypatch):
    searched = {
        "centerline": data.Teacher("centerline", {"track_safety_margin": 0.5, "qn": 2.0}, 0.3),
        "refvel": data.Teacher("refvel", {"qv": 3.0}, 0.2),
        "smooth": data.Teacher("smooth", {"a_max": 1.5}, 0.4),
        "reverse": data.Teacher("reverse", {}, 0.1),
    }
    monkeypatch.setattr(data, "teacher_params", lambda track, budget, progress: searched)
    rule = data.teacher_rule("search", "training_ring")
    command = behaviors.Command("Keep to the centre and hold 2.5 m/s", "centerline+refvel", 2.5)
    assert rule(command, 0) == {"track_safety_margin": 0.5, "qn": 2.0, "qv": 3.0, "v_min": 2.5, "v_max": 2.5}
    kwargs = {**ENV, "behaviors": ("smooth+refvel", "centerline+smooth"), "target_speeds": "relative"}
    for example in data.sft_examples("mpc", 6, kwargs, seed=0, teacher="plausible"):
        text = example["completion"][0]["content"]
        assert parsing.check_format(text) is None
        reasoning = text.split("</reasoning>")[0]
        with_speed = behaviors.ALL_BEHAVIORS["smooth+refvel"].description in reasoning
        assert with_speed or behaviors.ALL_BEHAVIORS["centerline+smooth"].description in reasoning
        assert with_speed == (" m/s." in reasoning)  # a resolved relative target, in the reasoning


def test_sft_answers_longer_than_generation_allows_are_warned_of(mpc_examples, embedded_model_dir):
    import warnings

    from bpf_train.models import load_tokenizer
    from bpf_train.stages import warn_long_answers

    tokenizer = load_tokenizer(str(embedded_model_dir))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert warn_long_answers(tokenizer, mpc_examples, 750) == 0
    with pytest.warns(UserWarning, match=r"^12 of 12 SFT answers are longer than max_completion_length=8 tokens"):
        assert warn_long_answers(tokenizer, mpc_examples, 8) == 12
