"""SFT or GRPO with a pruning event under DDP: launch it with ``accelerate launch`` on any GPUs or nodes.

TRL's SFTTrainer (``--stage sft``) or GRPOTrainer (``--stage rl``, a toy reward) trains a causal LM (the
embedded SmolLM2-135M-Instruct, a folder given with --model, or a tiny random Qwen2 with --tiny), all
weights or LoRA adapters (--lora); a BPFCallback prunes --ratio of the prunable parameters after step
--prune-step (under GRPO at the next generation boundary). Every rank scores its own share of the
calibration texts and the scores are averaged over the ranks, so all ranks cut the same groups; the
ranks' layer sizes and weight checksums are compared around the event; the DDP wrapper gets a new reducer
and every rank's optimizer state is carried. With --record DIR each rank writes DIR/rank<N>.json (per step:
layer sizes, a hash of all weights and of one pruned weight; losses; what was removed) to compare the ranks.

    accelerate launch --multi_gpu --num_processes 4 examples/distributed_sft_pruning.py        # 4 GPUs
    accelerate launch --multi_gpu --num_processes 2 examples/distributed_sft_pruning.py --tiny --cpu

On a machine without GPUs, ``--multi_gpu`` with the script's ``--cpu`` (``use_cpu=True`` in the training
arguments) runs the processes on the CPU over gloo: accelerate's own ``--cpu`` flag starts more than one
process only through ``mpirun``.
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
from pathlib import Path

import torch
from accelerate import PartialState
from transformers import AutoModelForCausalLM, AutoTokenizer, TrainerCallback, set_seed

from bpf_prune import BPFCallback, calibration_batch, next_token_loss, schedules
from bpf_prune.groups import base_linear, decoder_layers, lora_adapters
from bpf_prune.surgery import layer_sizes

TEXTS = [
    "Brake before the corner, turn in at the apex and accelerate on the exit.",
    "Keep the car in the middle of the track when the grip is low.",
    "On a long straight, use the full width of the track and the top speed.",
    "Lift off the throttle early when the next corner is tight.",
    "A late apex gives a faster exit onto the following straight.",
    "Smooth steering keeps the tyres inside their grip limit.",
    "Carry more speed through fast corners when the track is dry.",
    "Leave room for the car alongside when two cars enter a corner.",
] * 4


def digest(tensors) -> str:
    """SHA-256 of the bytes of ``tensors`` (equal on two ranks only if the weights are bit-identical)."""
    sha = hashlib.sha256()
    for tensor in tensors:
        sha.update(tensor.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return sha.hexdigest()


class RankRecord(TrainerCallback):
    """Per step (after the pruning callback): layer sizes, hashes of all weights and of one pruned trainable weight."""

    def __init__(self, bpf: BPFCallback):
        self.bpf, self.steps, self.losses = bpf, {}, {}

    def on_log(self, args, state, control, logs=None, **kwargs):
        if logs and "loss" in logs:
            self.losses[state.global_step] = logs["loss"]

    def on_step_end(self, args, state, control, model=None, **kwargs):
        down = decoder_layers(model)[self.bpf.pruner.layers[0]].mlp.down_proj
        adapters = lora_adapters(down)  # with LoRA the base weight is frozen: follow the adapter's A factor
        down = down.lora_A[adapters[0]].weight if adapters else base_linear(down).weight
        self.steps[state.global_step] = {
            "layer_sizes": layer_sizes(model),
            "weights": digest(p for _, p in sorted(model.named_parameters())),
            "pruned_weight": digest([down]),
            "pruned_weight_shape": list(down.shape),
        }

    def write(self, folder: Path, state: PartialState) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        record = {
            "rank": state.process_index,
            "world_size": state.num_processes,
            "distributed_type": str(state.distributed_type),
            "losses": self.losses,
            "steps": self.steps,
            "prune_log": [e for e in self.bpf.trainer.state.log_history if "prune/ratio" in e],
            "removed": [report.removed for report in self.bpf.reports],
        }
        (folder / f"rank{state.process_index}.json").write_text(json.dumps(record, indent=1))


def tiny_qwen2(vocab_size: int):
    from transformers import Qwen2Config

    config = Qwen2Config(
        hidden_size=32,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=8,
        intermediate_size=64,
        num_hidden_layers=2,
        vocab_size=vocab_size,
        tie_word_embeddings=True,
    )
    return AutoModelForCausalLM.from_config(config, dtype=torch.float32)


def distinct_characters(completions, **kwargs) -> list[float]:
    """A toy GRPO reward (bpf_train uses the racing env's reward terms instead)."""
    return [len(set(text)) / 20 for text in completions]


def build_trainer(options, model, tokenizer, callbacks):
    """TRL's SFTTrainer (stage sft) or GRPOTrainer (stage rl) with the options shared by both."""
    from datasets import Dataset
    from trl import GRPOConfig, GRPOTrainer, SFTConfig, SFTTrainer

    cuda = torch.cuda.is_available() and not options.cpu
    common = dict(
        output_dir=options.output,
        max_steps=options.steps,
        learning_rate=options.learning_rate,
        logging_steps=1,
        save_strategy="no",
        report_to="none",
        use_cpu=not cuda,
        bf16=cuda and torch.cuda.is_bf16_supported(),
        activation_checkpointing=False,
        ddp_find_unused_parameters=False,  # every trainable parameter takes part in the loss
        disable_tqdm=True,
    )
    peft_config = None
    if options.lora:
        from peft import LoraConfig

        targets = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
        peft_config = LoraConfig(r=8, lora_alpha=16, target_modules=targets, task_type="CAUSAL_LM")
    if options.stage == "sft":
        args = SFTConfig(per_device_train_batch_size=2, max_length=48, **common)
        dataset = Dataset.from_dict({"text": TEXTS})
        return SFTTrainer(
            model=model,
            args=args,
            train_dataset=dataset,
            processing_class=tokenizer,
            callbacks=callbacks,
            peft_config=peft_config,
        )
    # GRPO regenerates rollouts every num_iterations steps: pruning events wait for that boundary
    args = GRPOConfig(
        per_device_train_batch_size=4, num_generations=4, max_completion_length=8, num_iterations=2, **common
    )
    return GRPOTrainer(
        model=model,
        reward_funcs=distinct_characters,
        args=args,
        train_dataset=Dataset.from_dict({"prompt": TEXTS}),
        processing_class=tokenizer,
        callbacks=callbacks,
        peft_config=peft_config,
    )


def main(options: argparse.Namespace) -> None:
    state = PartialState(cpu=options.cpu)
    set_seed(0)
    with state.main_process_first():  # the embedded model is converted once, by the main process
        if options.model is None:
            from bpf_train.models import embedded_model_dir

            options.model = str(embedded_model_dir())
        tokenizer = AutoTokenizer.from_pretrained(options.model)
    tokenizer.pad_token = tokenizer.pad_token or tokenizer.eos_token
    if options.tiny:
        model = tiny_qwen2(len(tokenizer))
    else:
        model = AutoModelForCausalLM.from_pretrained(options.model, dtype=torch.float32)

    # each rank scores its own share of the calibration texts; BPFCallback averages the scores over the ranks
    # (in RL this would be the likelihood of each rank's recent high-reward rollouts)
    share = TEXTS[state.process_index :: state.num_processes]
    loss_fn = next_token_loss(calibration_batch(tokenizer, share, num_samples=2, seq_len=32))
    event = (options.stage, options.prune_step, options.ratio)
    schedule = schedules.custom([event], **{f"{options.stage}_steps": options.steps})
    bpf = BPFCallback(
        schedule, stage=options.stage, loss_fn=loss_fn, layers="all" if options.tiny else "auto"
    )
    record = RankRecord(bpf)
    trainer = build_trainer(options, model, tokenizer, [bpf, record])
    bpf.attach(trainer)  # callbacks get the unwrapped model; the DDP wrapper is reached through the trainer
    trainer.train()
    if state.is_main_process:
        print(bpf.reports[-1].summary())
    if options.record is not None:
        record.write(Path(options.record), state)
    # Free the process group while the interpreter is whole: the DDP wrapper holds it, and the trainer sits in a
    # reference cycle (the callback reaches it), so it would otherwise be freed at exit, and gloo's worker threads
    # freed then abort the process (SIGABRT, "terminate called without an active exception").
    del trainer, bpf, record
    gc.collect()
    state.destroy_process_group()


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", help="HF folder of a Llama/Qwen2/Mistral/Qwen3 model (default: SmolLM2)")
    parser.add_argument(
        "--tiny", action="store_true", help="train a tiny random Qwen2 (tokenizer of --model)"
    )
    parser.add_argument("--cpu", action="store_true", help="run on the CPU (gloo), even with GPUs present")
    parser.add_argument("--stage", choices=("sft", "rl"), default="sft", help="SFTTrainer or GRPOTrainer")
    parser.add_argument("--lora", action="store_true", help="train LoRA adapters instead of all weights")
    parser.add_argument("--steps", type=int, default=8, help="optimizer steps")
    parser.add_argument("--prune-step", type=int, default=4, help="prune after this many steps")
    parser.add_argument("--ratio", type=float, default=0.2, help="fraction of prunable parameters removed")
    parser.add_argument("--learning-rate", type=float, default=5e-4)
    parser.add_argument("--output", default="runs/distributed_sft_pruning", help="trainer output folder")
    parser.add_argument("--record", help="folder for the per-rank JSON records")
    return parser.parse_args(argv)


if __name__ == "__main__":
    main(parse())
