"""BPFCallback inside real trainers: HF Trainer, TRL SFTTrainer and GRPOTrainer on a tiny model, on CPU."""

from __future__ import annotations

import math

import pytest
import torch
from prune_helpers import tiny_model
from transformers import TrainerCallback

from bpf_prune import BPFCallback, calibration_batch, next_token_loss, schedules
from bpf_prune.callbacks import at_generation_boundary
from bpf_prune.optim import unwrap_optimizer

TEXTS = [
    "The car brakes before the corner and accelerates on the straight.",
    "Stay in the middle of the track and keep a steady speed.",
    "Drive faster on the straight, slow down in tight corners.",
    "Follow the racing line and avoid the walls at all times.",
] * 4
COMMON = dict(
    use_cpu=True, bf16=False, report_to="none", save_strategy="no", logging_steps=1, learning_rate=5e-3
)


@pytest.fixture(scope="module")
def tokenizer(embedded_model_dir):
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(embedded_model_dir)
    tokenizer.pad_token = tokenizer.pad_token or tokenizer.eos_token
    return tokenizer


@pytest.fixture
def small_model(tokenizer):
    return tiny_model("qwen2", layers=2, vocab=len(tokenizer), tie_word_embeddings=True).train()


@pytest.fixture
def calibration_loss(tokenizer):
    return next_token_loss(calibration_batch(tokenizer, TEXTS, num_samples=2, seq_len=16))


class Probe(TrainerCallback):
    """Records a pruned weight after every step (after BPFCallback ran) and checks optimizer state shapes."""

    def __init__(self):
        self.history = {}

    def on_step_end(self, args, state, control, model=None, optimizer=None, **kwargs):
        weight = model.model.layers[1].mlp.down_proj.weight
        self.history[state.global_step] = weight.detach().clone()
        inner = unwrap_optimizer(optimizer)
        assert any(weight is p for group in inner.param_groups for p in group["params"])
        for param, entry in inner.state.items():
            assert all(v.shape == param.shape for v in entry.values() if torch.is_tensor(v) and v.ndim)


def check_run(trainer, bpf, probe, expected_steps):
    """Events at ``expected_steps``; the pruned layer trains on afterwards; losses finite; config updated."""
    trainer.train()
    pruned = [entry for entry in trainer.state.log_history if "prune/ratio" in entry]
    assert [entry["step"] for entry in pruned] == expected_steps
    for step in expected_steps:
        before, after = probe.history[step - 1], probe.history[step]
        assert after.shape[1] < before.shape[1]  # this event removed MLP channels
        following = probe.history[step + 1]
        assert following.shape == after.shape and not torch.equal(following, after)  # ...and training went on
    losses = [entry["loss"] for entry in trainer.state.log_history if "loss" in entry]
    assert losses and all(math.isfinite(loss) for loss in losses)
    assert bpf.reports[-1].ratio == pytest.approx(bpf.reports[-1].target, abs=0.05)
    config = trainer.model.config
    assert config.intermediate_size == trainer.model.model.layers[0].mlp.gate_proj.weight.shape[0] < 64


def lm_dataset(tokenizer):
    encoded = tokenizer(TEXTS, truncation=True, max_length=24)
    return [{"input_ids": ids} for ids in encoded["input_ids"]]


def test_hf_trainer_prunes_on_schedule_and_keeps_training(tmp_path, tokenizer, small_model, calibration_loss):
    from transformers import DataCollatorForLanguageModeling, Trainer, TrainingArguments

    schedule = schedules.custom([("sft", 2, 0.2), ("sft", 4, 0.4)], sft_steps=6)
    bpf = BPFCallback(schedule, stage="sft", loss_fn=calibration_loss, layers="all")
    probe = Probe()
    args = TrainingArguments(tmp_path, max_steps=6, per_device_train_batch_size=4, **COMMON)
    collator = DataCollatorForLanguageModeling(tokenizer, mlm=False)
    trainer = Trainer(
        small_model, args, train_dataset=lm_dataset(tokenizer), data_collator=collator, callbacks=[bpf, probe]
    )
    check_run(trainer, bpf, probe, [2, 4])
    assert trainer.lr_scheduler.last_epoch == 6  # the scheduler kept its position


def test_an_attached_callback_logs_its_events_to_the_trainers_tensorboard(tmp_path, tokenizer, small_model):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from transformers import DataCollatorForLanguageModeling, Trainer, TrainingArguments

    schedule = schedules.custom([("rl", 2, 0.2), ("post", 0, 0.4)], rl_steps=3)
    bpf = BPFCallback(schedule, stage="rl", importance="magnitude", layers="all")
    options = {**COMMON, "report_to": "tensorboard"}
    args = TrainingArguments(tmp_path, max_steps=3, per_device_train_batch_size=4, **options)
    collator = DataCollatorForLanguageModeling(tokenizer, mlm=False)
    trainer = Trainer(small_model, args, train_dataset=lm_dataset(tokenizer), data_collator=collator)
    bpf.attach(trainer).trainer.train()
    events = EventAccumulator(str(next(tmp_path.glob("runs/*"))))
    events.Reload()
    for name in ("ratio", "params", "seconds"):  # the event at step 2 and the one after training (step 3)
        scalars = events.Scalars(f"train/prune/{name}")
        assert [s.step for s in scalars] == [2, 3]
        logged = [report.as_log()[f"prune/{name}"] for report in bpf.reports]
        assert [s.value for s in scalars] == pytest.approx(logged, rel=1e-6)
    assert [s.step for s in events.Scalars("train/loss")] == [1, 2, 3]


def test_sft_trainer_prunes_the_bpf_sft_share(tmp_path, tokenizer, small_model, calibration_loss):
    from datasets import Dataset
    from trl import SFTConfig, SFTTrainer

    schedule = schedules.bpf_sft_rl(0.4, sft_steps=6, rl_steps=9)
    bpf = BPFCallback(schedule, stage="sft", loss_fn=calibration_loss, layers="all")
    probe = Probe()
    args = SFTConfig(
        tmp_path,
        max_steps=6,
        per_device_train_batch_size=4,
        max_length=24,
        activation_checkpointing=False,
        **COMMON,
    )
    trainer = SFTTrainer(
        small_model,
        args,
        train_dataset=Dataset.from_dict({"text": TEXTS}),
        processing_class=tokenizer,
        callbacks=[bpf, probe],
    )
    check_run(trainer, bpf, probe, [3])  # BPF-SFT/RL: target/2 halfway through SFT
    assert bpf.reports[0].target == pytest.approx(0.2)


def grpo_trainer(folder, tokenizer, model, callbacks, max_steps=6, **overrides):
    """A GRPO run whose rollouts are regenerated every 2 steps (so events wait for even steps)."""
    from datasets import Dataset
    from trl import GRPOConfig, GRPOTrainer

    options = {**COMMON, "save_strategy": "steps", "save_steps": 1, **overrides}
    args = GRPOConfig(
        folder,
        max_steps=max_steps,
        per_device_train_batch_size=4,
        num_generations=2,
        max_completion_length=6,
        num_iterations=2,
        activation_checkpointing=False,
        **options,
    )

    def reward(completions, **kwargs):
        return [len(set(text)) / 10 for text in completions]

    return GRPOTrainer(
        model,
        reward_funcs=reward,
        args=args,
        train_dataset=Dataset.from_dict({"prompt": TEXTS[:8]}),
        processing_class=tokenizer,
        callbacks=callbacks,
    )


def test_grpo_trainer_prunes_only_at_generation_boundaries(tmp_path, tokenizer, small_model):
    prompts = tokenizer(TEXTS[:4], return_tensors="pt", padding=True)
    rollout_loss = next_token_loss(dict(prompts))  # stands in for the NLL of recent high-reward rollouts
    schedule = schedules.custom([("rl", 1, 0.2), ("rl", 3, 0.4)], rl_steps=6)
    bpf = BPFCallback(schedule, stage="rl", loss_fn=rollout_loss, layers="all")
    probe = Probe()
    trainer = grpo_trainer(tmp_path, tokenizer, small_model, [bpf, probe], save_strategy="no")
    # num_iterations=2: rollouts are regenerated every 2 steps, so events at 1 and 3 wait for 2 and 4
    check_run(trainer, bpf, probe, [2, 4])


def test_unstructured_masks_are_kept_through_training(tmp_path, tokenizer, small_model, calibration_loss):
    from transformers import DataCollatorForLanguageModeling, Trainer, TrainingArguments

    bpf = BPFCallback(
        schedules.sft_stage(0.5, sft_steps=4),
        stage="sft",
        loss_fn=calibration_loss,
        layers="all",
        mode="unstructured",
    )
    args = TrainingArguments(tmp_path, max_steps=4, per_device_train_batch_size=4, **COMMON)
    trainer = Trainer(
        small_model,
        args,
        train_dataset=lm_dataset(tokenizer),
        data_collator=DataCollatorForLanguageModeling(tokenizer, mlm=False),
        callbacks=[bpf],
    )
    trainer.train()
    assert bpf.pruner.ratio == pytest.approx(0.5, abs=1e-3)
    zeros = sum(int((p == 0).sum()) for n, p in small_model.named_parameters() if "proj" in n)
    assert zeros == sum(int((~mask).sum()) for mask in bpf.pruner.masks.values())


def test_callback_errors_are_specific(tmp_path, tokenizer, small_model, calibration_loss):
    from transformers import Trainer, TrainingArguments

    with pytest.raises(ValueError, match="has no events in stage 'sft'"):
        BPFCallback(schedules.bpf_rl(0.3), stage="sft", loss_fn=calibration_loss)
    with pytest.raises(ValueError, match="stage='post'"):
        BPFCallback(schedules.post_training(0.3), stage="post", loss_fn=calibration_loss)
    with pytest.raises(ValueError, match="needs loss_fn"):
        BPFCallback(schedules.bpf_rl(0.3), stage="rl")
    with pytest.raises(TypeError, match="must be a bpf_prune Schedule"):
        BPFCallback([("rl", 1, 0.3)], stage="rl", loss_fn=calibration_loss)
    bpf = BPFCallback(schedules.bpf_rl(0.3), stage="rl", loss_fn=calibration_loss)
    args = TrainingArguments(tmp_path, max_steps=4, **COMMON)
    trainer = Trainer(small_model, args, train_dataset=lm_dataset(tokenizer), callbacks=[bpf])
    with pytest.raises(ValueError, match=r"rl step 400 -> 0.1.* is after the last step \(4\)"):
        trainer.train()


def test_post_training_events_run_when_the_rl_stage_ends(tmp_path, tokenizer, small_model):
    from transformers import DataCollatorForLanguageModeling, Trainer, TrainingArguments

    bpf = BPFCallback(schedules.post_training(0.3), stage="rl", importance="magnitude", layers="all")
    args = TrainingArguments(tmp_path, max_steps=2, per_device_train_batch_size=4, **COMMON)
    trainer = Trainer(
        small_model,
        args,
        train_dataset=lm_dataset(tokenizer),
        data_collator=DataCollatorForLanguageModeling(tokenizer, mlm=False),
        callbacks=[bpf],
    )
    trainer.train()
    assert len(bpf.reports) == 1 and bpf.reports[0].ratio == pytest.approx(0.3, abs=0.05)
    assert trainer.state.log_history[-1]["step"] == 2 and "prune/ratio" in trainer.state.log_history[-1]


def test_generation_boundaries_follow_grpo_buffering():
    from types import SimpleNamespace

    grpo = SimpleNamespace(steps_per_generation=4, num_iterations=2, gradient_accumulation_steps=4)
    assert [s for s in range(1, 9) if at_generation_boundary(grpo, s)] == [2, 4, 6, 8]
    grpo = SimpleNamespace(steps_per_generation=2, num_iterations=1, gradient_accumulation_steps=1)
    assert [s for s in range(1, 7) if at_generation_boundary(grpo, s)] == [2, 4, 6]
    assert at_generation_boundary(SimpleNamespace(gradient_accumulation_steps=3), 5)  # not GRPO: any step


def test_a_resumed_run_skips_the_events_its_model_holds(tmp_path, small_model, calibration_loss):
    from transformers import TrainerControl, TrainerState, TrainingArguments

    from bpf_prune import Pruner

    schedule = schedules.custom([("rl", 2, 0.1), ("rl", 3, 0.15), ("rl", 4, 0.2)])
    args, state = TrainingArguments(tmp_path, **COMMON), TrainerState(global_step=3, max_steps=6)
    Pruner(small_model, calibration_loss).prune_to(0.1)  # the checkpoint holds step 2's event, not step 3's
    bpf = BPFCallback(schedule, stage="rl", loss_fn=calibration_loss)
    bpf.on_train_begin(args, state, TrainerControl(), model=small_model)
    assert [event.step for event in bpf.pending] == [3, 4]  # step 3 is due: it applies at the next boundary


def test_a_grpo_run_resumed_while_an_event_waits_for_its_boundary_still_applies_it(tmp_path, tokenizer):
    from bpf_prune import count_parameters, load_pruned

    schedule = schedules.custom([("rl", 2, 0.2), ("rl", 5, 0.4)], rl_steps=6)

    def callback():
        return BPFCallback(schedule, stage="rl", importance="magnitude", layers="all")

    def model():
        return tiny_model("qwen2", layers=2, vocab=len(tokenizer), tie_word_embeddings=True).train()

    whole = callback()
    grpo_trainer(tmp_path / "whole", tokenizer, model(), [whole]).train()
    assert [report.target for report in whole.reports] == [0.2, 0.4]
    # The event due at step 5 waits for the generation boundary at step 6: checkpoint-5 holds the model at 0.2.
    checkpoint = tmp_path / "whole" / "checkpoint-5"
    resumed = callback()
    trainer = grpo_trainer(tmp_path / "whole", tokenizer, load_pruned(checkpoint).train(), [resumed])
    trainer.train(resume_from_checkpoint=str(checkpoint))
    assert [report.target for report in resumed.reports] == [0.4]
    assert count_parameters(trainer.model) == count_parameters(whole.pruner.model)
    assert [e["step"] for e in trainer.state.log_history if "prune/ratio" in e] == [2, 6]


def test_the_readme_example_runs_as_written(tmp_path, monkeypatch, tokenizer):
    from pathlib import Path

    from datasets import Dataset

    readme = (Path(__file__).parents[2] / "README.md").read_text()
    section = readme[readme.index("## bpf_prune") :]
    code = section[section.index("```python\n") + 10 : section.index("\n```\n")]
    budget = "sft_steps, rl_steps = 200, 900"
    assert budget in code
    namespace = {
        "model": tiny_model(
            "qwen2", layers=2, vocab=len(tokenizer), tie_word_embeddings=True, max_position_embeddings=1024
        ).train(),
        "tokenizer": tokenizer,
        "sft_data": Dataset.from_dict({"text": TEXTS * 5}),
        "prompts": Dataset.from_dict({"prompt": TEXTS[:8]}),
        "options": {**COMMON, "activation_checkpointing": False},
    }
    monkeypatch.chdir(tmp_path)
    exec(code.replace(budget, "sft_steps, rl_steps = 4, 9"), namespace)  # the paper's budget, scaled down
    assert [report.target for report in namespace["sft_cb"].reports] == [pytest.approx(0.15)]
    assert [report.target for report in namespace["rl_cb"].reports] == pytest.approx([0.2, 0.25, 0.3])
    assert namespace["rl_cb"].reports[-1].ratio == pytest.approx(0.3, abs=0.01)


def test_grpo_with_a_kl_term_trains_a_per_layer_model_against_its_uniform_copy(tmp_path, tokenizer):
    from bpf_prune import Pruner, load_pruned, save_uniform

    model = tiny_model("qwen2", layers=2, vocab=len(tokenizer), tie_word_embeddings=True)
    Pruner(model, importance="magnitude", layers=[1]).prune_to(0.3)
    model.save_pretrained(tmp_path / "pruned")
    model = load_pruned(tmp_path / "pruned").train()
    with pytest.raises(RuntimeError, match="ignore_mismatched_sizes"):  # TRL loads the reference stock
        grpo_trainer(tmp_path / "run", tokenizer, model, [], beta=0.1)
    model.config.name_or_path = str(save_uniform(model, tmp_path / "reference"))  # README's recipe
    trainer = grpo_trainer(tmp_path / "run", tokenizer, model, [], max_steps=2, beta=0.1, save_strategy="no")
    tokens = torch.tensor([[5, 9, 3, 7]])
    with torch.no_grad():
        torch.testing.assert_close(trainer.ref_model(tokens).logits, model.eval()(tokens).logits)
    trainer.train()
    kl = [entry["kl"] for entry in trainer.state.log_history if "kl" in entry]
    assert len(kl) == 2 and all(math.isfinite(value) for value in kl)
