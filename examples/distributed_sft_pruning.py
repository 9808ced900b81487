"""SFT with a pruning event under DDP: launch it with ``accelerate launch`` on any number of GPUs or nodes.

TRL's SFTTrainer fine-tunes a causal LM (the embedded SmolLM2-135M-Instruct, a folder given with --model, or
a tiny random Qwen2 with --tiny) on a few sentences; a BPFCallback prunes --ratio of the prunable
parameters after step --prune-step. Every rank scores its own share of the calibration texts, the scores
are averaged over the ranks, so all ranks cut the same groups; the check after the event compares layer
sizes and weight checksums across ranks; the DDP wrapper gets a new reducer and every rank's AdamW state
is carried. With --record DIR each rank writes DIR/rank<N>.json (per step: loss, layer sizes, a hash of all
weights and of one pruned weight), so the ranks can be compared afterwards.

    accelerate launch --multi_gpu --num_processes 4 examples/distributed_sft_pruning.py        # 4 GPUs
    accelerate launch --multi_gpu --num_processes 2 examples/distributed_sft_pruning.py --tiny --cpu

On a machine without GPUs, ``--multi_gpu`` with ``--cpu`` (``use_cpu=True`` in the training arguments)
runs the processes on the CPU over gloo: accelerate's own ``--cpu`` flag starts more than one process only
through ``mpirun``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import torch
from accelerate import PartialState
from transformers import AutoModelForCausalLM, AutoTokenizer, TrainerCallback, set_seed

from bpf_prune import BPFCallback, calibration_batch, next_token_loss, schedules
from bpf_prune.groups import base_linear, decoder_layers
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
    """Per step (after the pruning callback): loss, layer sizes, hashes of all weights and of one pruned weight."""

    def __init__(self, bpf: BPFCallback):
        self.bpf, self.steps, self.losses = bpf, {}, {}

    def on_log(self, args, state, control, logs=None, **kwargs):
        if logs and "loss" in logs:
            self.losses[state.global_step] = logs["loss"]

    def on_step_end(self, args, state, control, model=None, **kwargs):
        layer = self.bpf.pruner.layers[0]
        down = base_linear(decoder_layers(model)[layer].mlp.down_proj).weight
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


def main(options: argparse.Namespace) -> None:
    from datasets import Dataset
    from trl import SFTConfig, SFTTrainer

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
    share = TEXTS[state.process_index :: state.num_processes]
    loss_fn = next_token_loss(calibration_batch(tokenizer, share, num_samples=2, seq_len=32))
    schedule = schedules.custom([("sft", options.prune_step, options.ratio)], sft_steps=options.steps)
    bpf = BPFCallback(schedule, stage="sft", loss_fn=loss_fn, layers="all" if options.tiny else "auto")
    record = RankRecord(bpf)
    cuda = torch.cuda.is_available() and not options.cpu
    args = SFTConfig(
        output_dir=options.output,
        max_steps=options.steps,
        per_device_train_batch_size=2,
        learning_rate=options.learning_rate,
        max_length=48,
        logging_steps=1,
        save_strategy="no",
        report_to="none",
        use_cpu=not cuda,
        bf16=cuda and torch.cuda.is_bf16_supported(),
        activation_checkpointing=False,
        ddp_find_unused_parameters=False,  # every parameter takes part in the loss
        disable_tqdm=True,
    )
    trainer = SFTTrainer(
        model=model,
        args=args,
        train_dataset=Dataset.from_dict({"text": TEXTS}),
        processing_class=tokenizer,
        callbacks=[bpf, record],
    )
    bpf.attach(trainer)  # callbacks get the unwrapped model; the DDP wrapper is reached through the trainer
    trainer.train()
    if state.is_main_process:
        print(bpf.reports[-1].summary())
    if options.record is not None:
        record.write(Path(options.record), state)


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", help="HF folder of a Llama/Qwen2/Mistral/Qwen3 model (default: SmolLM2)")
    parser.add_argument(
        "--tiny", action="store_true", help="train a tiny random Qwen2 (tokenizer of --model)"
    )
    parser.add_argument("--cpu", action="store_true", help="run on the CPU (gloo), even with GPUs present")
    parser.add_argument("--steps", type=int, default=8, help="optimizer steps")
    parser.add_argument("--prune-step", type=int, default=4, help="prune after this many steps")
    parser.add_argument("--ratio", type=float, default=0.2, help="fraction of prunable parameters removed")
    parser.add_argument("--learning-rate", type=float, default=5e-4)
    parser.add_argument("--output", default="runs/distributed_sft_pruning", help="trainer output folder")
    parser.add_argument("--record", help="folder for the per-rank JSON records")
    return parser.parse_args(argv)


if __name__ == "__main__":
    main(parse())
