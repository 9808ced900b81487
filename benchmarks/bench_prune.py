"""Benchmark bpf_prune on the real SmolLM2-135M-Instruct (the embedded model), on CPU.

Subcommands (none = ``quality``, ``memory``, ``sizes`` and ``event`` in turn):

- ``quality``: every setting (what attention loses x how the ratio is spread over the layers) at ``--ratio``
  (default 20% of the prunable parameters), each on a fresh copy of the model: score + surgery time and the
  perplexity on held-out text. Calibration and held-out text are windows of two disjoint halves of the
  Python reference's sections (``pydoc_data.topics``, shipped with every Python): the even sections give 8 x
  128 calibration tokens, the odd ones 30 x 128 held-out tokens. With Torch-Pruning installed (``pip install
  torch-pruning``: an optional dependency of this benchmark only), its Taylor pruner runs in the same process on
  the same batch and layers: uniform (one query head per KV group + MLP channels, 20% of each layer), MLP
  channels only (uniform), and global MLP channels.
- ``memory``: the peak extra memory (RSS sampled every 5 ms) of the first prune in a fresh process (a
  subprocess per pruner: the default setting, and Torch-Pruning's uniform setting if installed).
- ``sizes``: the default setting at several ratios: parameters, time, forward throughput pruned vs dense
  (batch 2 x 128, no grad, best of 8, interleaved) and the greedy answer to "What is the capital of France?".
- ``event``: HF Trainer with AdamW, batch 8 x 128, a BPFCallback event at step 2 of 4: median training step,
  the event's time, and their ratio (target <= 2).
- ``controller --controller DIR``: AvgImprove of a trained MPC controller (e.g. ``runs/<run>/sft/final``)
  pruned to ``--ratio`` with every setting, evaluated with ``bpf_train.evaluate.evaluate_mpc`` under the
  controller's run config (``DIR/../../config.yaml``, else the cpu-quick preset) with ``--eval-episodes``;
  the importance loss is the SFT-stage one (answers of the first ``calibration_samples`` SFT examples).

Targets (issue 14): the default setting's held-out perplexity at most 1.3x the dense model's and no worse than
the best Torch-Pruning setting; score + surgery at most half of Torch-Pruning's time in the same run.
Run: ``python benchmarks/bench_prune.py`` (20-40 minutes on 2 shared cores), or one subcommand.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer, Trainer, TrainerCallback, TrainingArguments

from bpf_prune import (
    BPFCallback,
    PruneConfig,
    Pruner,
    count_parameters,
    load_pruned,
    next_token_loss,
    next_token_losses,
    schedules,
)
from bpf_prune.groups import ATTENTION_UNITS, decoder_layers, default_prunable_layers, head_dim
from bpf_prune.pruner import ALLOCATIONS
from bpf_train.models import embedded_model_dir

QUESTION = "What is the capital of France?"
SETTINGS = [(attention, allocation) for attention in ATTENTION_UNITS for allocation in ALLOCATIONS]
"""Every (attention, allocation) pair of PruneConfig."""
TP_SETTINGS = ("uniform", "mlp-uniform", "mlp-global")
"""Torch-Pruning settings: one query head per KV group + channels per layer; channels only, per layer; global."""


class PeakMemory:
    """Peak resident memory above the level at entry, sampled in a background thread."""

    def __enter__(self):
        self.process = psutil.Process()
        self.start = self.peak = self.process.memory_info().rss
        self.running = True
        self.thread = threading.Thread(target=self._sample, daemon=True)
        self.thread.start()
        return self

    def _sample(self):
        while self.running:
            self.peak = max(self.peak, self.process.memory_info().rss)
            time.sleep(0.005)

    def __exit__(self, *exc):
        self.running = False
        self.thread.join()
        self.extra_mib = (self.peak - self.start) / 2**20


def load(path):
    return AutoModelForCausalLM.from_pretrained(path, dtype=torch.float32).eval()


def text_windows(tokenizer, sections: list[str], count: int, length: int) -> torch.Tensor:
    """``count`` consecutive windows of ``length`` tokens from the sections joined by EOS."""
    ids: list[int] = []
    for text in sections:
        ids += tokenizer(text, add_special_tokens=False)["input_ids"] + [tokenizer.eos_token_id]
        if len(ids) >= count * length:
            return torch.tensor(ids[: count * length]).view(count, length)
    raise ValueError(f"the sections hold {len(ids)} tokens, fewer than {count} x {length}")


def calibration_and_held_out(tokenizer, samples: int, seq_len: int, held_out: int):
    """Calibration windows from the even sections of the Python reference, held-out ones from the odd ones."""
    from pydoc_data.topics import topics

    sections = [topics[key] for key in sorted(topics)]
    calibration = text_windows(tokenizer, sections[0::2], samples, seq_len)
    return {"input_ids": calibration}, text_windows(tokenizer, sections[1::2], held_out, seq_len)


@torch.no_grad()
def perplexity(model, windows: torch.Tensor, chunk: int = 6) -> float:
    """exp(mean next-token NLL) over every window."""
    total, count = 0.0, 0
    for start in range(0, len(windows), chunk):
        ids = windows[start : start + chunk]
        logits = model(ids).logits[:, :-1]
        total += torch.nn.functional.cross_entropy(
            logits.reshape(-1, logits.shape[-1]), ids[:, 1:].reshape(-1), reduction="sum"
        ).item()
        count += ids[:, 1:].numel()
    return math.exp(total / count)


# ------------------------------------------------------------------------------------------ Torch-Pruning
def torch_pruning_prune(model, loss_fn, batch, setting: str, ratio: float) -> dict:
    """Prune ``model`` in place with Torch-Pruning's Taylor pruner: same layers and parameter budget as bpf_prune.

    ``setting``: ``uniform`` (one query head per KV group, KV heads kept, and the MLP channels that make each
    prunable layer lose ``ratio`` of its q/k/v/o/gate/up/down parameters), ``mlp-uniform`` (the same budget
    from the MLP channels of each layer) or ``mlp-global`` (the same total budget, MLP channels ranked across
    layers). Returns ``{"seconds", "removed heads", "channels"}``.
    """
    import torch_pruning as tp

    # transformers' rotary embedding concatenates on dim -1, which autograd saves as 2**64 - 1; Torch-Pruning
    # 1.6 takes any saved dim >= MAX_VALID_DIM (100) for a channel concat, shifts the indices by the other
    # input's width on every lap around q/k -> rotate_half -> cat, and never leaves the dependency walk
    # (VainF/Torch-Pruning#532). A bound above every saved dim makes it read the cat as the non-channel
    # concat it is.
    tp.dependency.constants.MAX_VALID_DIM = 1 << 64
    config = model.config
    dim, hidden = head_dim(config), config.hidden_size
    heads, kv, width = config.num_attention_heads, config.num_key_value_heads, config.intermediate_size
    layers = default_prunable_layers(config.num_hidden_layers)
    layer_params = (2 * heads + 2 * kv) * dim * hidden + 3 * width * hidden
    query_removed = kv if setting == "uniform" else 0  # one query head from each KV group
    channels = round((ratio * layer_params - query_removed * 2 * dim * hidden) / (3 * hidden))
    ignored, num_heads = [model.lm_head], {}
    for index, block in enumerate(decoder_layers(model)):
        attention, mlp = block.self_attn, block.mlp
        ignored += [attention.o_proj, mlp.down_proj]  # never the hidden size
        if index not in layers:
            ignored += [attention.q_proj, attention.k_proj, attention.v_proj, mlp.gate_proj, mlp.up_proj]
        elif setting == "uniform":
            num_heads.update({attention.q_proj: heads, attention.k_proj: kv, attention.v_proj: kv})
        else:
            ignored += [attention.q_proj, attention.k_proj, attention.v_proj]
    norms = [(p, 0) for name, p in model.named_parameters() if "norm" in name]  # hidden size: never pruned
    start = time.perf_counter()
    # Trace with eager attention. Under SDPA, transformers passes the 3 KV heads to sdpa with enable_gqa=True,
    # which Torch-Pruning reads as an element-wise op tying q's out channels 1:1 to k/v's; v_proj comes first
    # in its graph, so the attention group is rooted at v_proj with KV-width (3 x head_dim) indices and
    # `imp.view(num_attention_heads, -1)` fails. Eager's repeat_kv (expand + reshape) keeps k/v in groups of
    # their own and gives q_proj/o_proj a full-width group, in which the GQA branch removes query heads per KV
    # group and leaves k/v alone. The importance backward below runs with the model's own implementation.
    attn_implementation = config._attn_implementation
    model.set_attn_implementation("eager")
    pruner = tp.pruner.MetaPruner(
        model,
        example_inputs=batch["input_ids"][:1],
        output_transform=lambda output: output.logits,
        importance=tp.importance.GroupTaylorImportance(),
        global_pruning=setting == "mlp-global",
        pruning_ratio=(channels - 0.5) / width,  # Torch-Pruning keeps int(width * (1 - ratio)) channels
        ignored_layers=ignored,
        num_heads=num_heads,
        prune_num_heads=setting == "uniform",
        prune_head_dims=False,
        head_pruning_ratio=query_removed / heads if setting == "uniform" else 0.0,
        unwrapped_parameters=norms,
    )
    model.set_attn_implementation(attn_implementation)
    loss_fn(model).mean().backward()
    pruner.step()
    seconds = time.perf_counter() - start
    model.zero_grad(set_to_none=True)
    for block in decoder_layers(model):
        attention = block.self_attn
        attention.num_key_value_groups = attention.q_proj.out_features // attention.k_proj.out_features
    widths = [decoder_layers(model)[i].mlp.gate_proj.out_features for i in layers]
    return {"seconds": seconds, "channels": (min(widths), max(widths))}


def torch_pruning_version() -> str | None:
    """The installed Torch-Pruning distribution's version, or None."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("torch-pruning")
    except PackageNotFoundError:
        return None


# ------------------------------------------------------------------------------------------ subcommands
def settings(args) -> list[tuple[str, str]]:
    """The (attention, allocation) pairs of ``--settings``, else every pair."""
    if not args.settings:
        return SETTINGS
    chosen = [tuple(setting.split(",")) for setting in args.settings]
    unknown = [setting for setting in chosen if setting not in SETTINGS]
    if unknown:
        raise SystemExit(f"--settings {unknown}: give attention,allocation pairs among {SETTINGS}")
    return chosen


def bench_quality(args, path, tokenizer):
    batch, held_out = calibration_and_held_out(tokenizer, args.samples, args.seq_len, args.held_out)
    loss_fn = next_token_loss(batch)
    dense = load(path)
    dense_ppl = perplexity(dense, held_out)
    default = PruneConfig()
    print(f"\ndense: {count_parameters(dense):,} params, held-out perplexity {dense_ppl:.2f}")
    print("\n| pruner | attention | allocation | ratio | params | score+surgery s | perplexity | x dense |")
    print("|---|---|---|---|---|---|---|---|")
    results = {}
    for attention, allocation in settings(args):
        model = copy.deepcopy(dense)
        report = Pruner(model, loss_fn, attention=attention, allocation=allocation).prune_to(args.ratio)
        ppl = perplexity(model, held_out)
        results[attention, allocation] = (ppl, report.seconds)
        mark = " (default)" if (attention, allocation) == (default.attention, default.allocation) else ""
        print(
            f"| bpf_prune{mark} | {attention} | {allocation} | {report.ratio:.3f} | {report.params_after:,} "
            f"| {report.seconds:.1f} | {ppl:.2f} | {ppl / dense_ppl:.3f} |",
            flush=True,
        )
        del model
    version = torch_pruning_version()
    tp_results = {}
    if version is not None:
        for setting in args.tp_settings:
            model = copy.deepcopy(dense)
            done = torch_pruning_prune(model, loss_fn, batch, setting, args.ratio)
            params = count_parameters(model)
            ppl = perplexity(model, held_out)
            tp_results[setting] = (ppl, done["seconds"])
            print(
                f"| Torch-Pruning {version} | {'query_heads' if setting == 'uniform' else 'none'} "
                f"| {setting.removeprefix('mlp-')} | {1 - params / count_parameters(dense):.3f} of all "
                f"| {params:,} | {done['seconds']:.1f} | {ppl:.2f} | {ppl / dense_ppl:.3f} |",
                flush=True,
            )
            del model
    ppl, seconds = results[default.attention, default.allocation]
    print(
        f"\ndefault ({default.attention}, {default.allocation}): perplexity {ppl / dense_ppl:.3f}x dense (target <= 1.3)"
    )
    if tp_results:
        best = min(tp_results, key=lambda s: tp_results[s][0])
        print(
            f"best Torch-Pruning setting ({best}): perplexity {tp_results[best][0]:.2f}, default {ppl:.2f} "
            f"(target: no worse); time {seconds:.1f} s vs {tp_results[best][1]:.1f} s = "
            f"{seconds / tp_results[best][1]:.2f} (target <= 0.5)"
        )
    else:
        print("Torch-Pruning is not installed (pip install torch-pruning): no comparison")


def first_prune(args, path, tokenizer):
    """In this (fresh) process: load, then prune once with ``args.pruner``; print the peak extra memory.

    The model runs once on 8 tokens first: its weights are memory-mapped from the safetensors file, and the
    pages its first forward pass reads in (~515 MiB for SmolLM2) are the model's, not the pruner's.
    """
    batch, _ = calibration_and_held_out(tokenizer, args.samples, args.seq_len, 1)
    loss_fn = next_token_losses(batch, args.micro_batch) if args.micro_batch else next_token_loss(batch)
    model = load(path)
    with torch.no_grad():
        model(batch["input_ids"][:1, :8])
    with PeakMemory() as memory:
        if args.pruner == "bpf_prune":
            Pruner(model, loss_fn).prune_to(args.ratio)
        else:
            torch_pruning_prune(model, loss_fn, batch, "uniform", args.ratio)
    print(json.dumps({"pruner": args.pruner, "peak_extra_mib": memory.extra_mib}))


def bench_memory(args, path, tokenizer):
    runs = [("bpf_prune", 0), ("bpf_prune", args.micro_batch or 1)]
    runs += [("torch_pruning", 0)] if torch_pruning_version() else []
    print(
        "\nfirst prune in a fresh process (model loaded and run once, calibration batch built; RSS every 5 ms):"
    )
    for pruner, micro_batch in runs:
        command = [sys.executable, __file__, "first-prune", "--pruner", pruner, "--ratio", str(args.ratio)]
        command += ["--samples", str(args.samples), "--seq-len", str(args.seq_len)]
        command += ["--micro-batch", str(micro_batch)]
        env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
        out = subprocess.run(command, capture_output=True, text=True, check=True, env=env).stdout
        result = json.loads(out.strip().splitlines()[-1])
        parts = f"in parts of {micro_batch} rows" if micro_batch else "whole batch"
        print(f"  {pruner} ({parts}): peak extra {result['peak_extra_mib']:.0f} MiB")


def forward_throughput(models, tokens: torch.Tensor, repeats: int) -> list[float]:
    """Tokens/s of a no-grad forward pass for each model: best of ``repeats``, the models interleaved."""
    best = [math.inf] * len(models)
    with torch.no_grad():
        for model in models:  # warm-up
            model(tokens)
        for _ in range(repeats):
            for index, model in enumerate(models):
                start = time.perf_counter()
                model(tokens)
                best[index] = min(best[index], time.perf_counter() - start)
    return [tokens.numel() / seconds for seconds in best]


def answer(model, tokenizer) -> str:
    inputs = tokenizer.apply_chat_template(
        [{"role": "user", "content": QUESTION}],
        add_generation_prompt=True,
        return_tensors="pt",
        return_dict=True,
    )
    with torch.no_grad():
        output = model.generate(**inputs, max_new_tokens=16, do_sample=False)
    return tokenizer.decode(output[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True).strip()


def bench_sizes(args, path, tokenizer):
    batch, _ = calibration_and_held_out(tokenizer, args.samples, args.seq_len, 1)
    dense = load(path)
    loss_fn = next_token_loss(batch)
    print(f"\ndense: {count_parameters(dense):,} params, answer {answer(dense, tokenizer)!r}")
    print(
        "\n| ratio (prunable) | of all params | params after | score+surgery s "
        "| forward tok/s pruned / dense | speed-up | greedy answer |"
    )
    print("|---|---|---|---|---|---|---|")
    for ratio in args.ratios:
        model = copy.deepcopy(dense)
        report = Pruner(model, loss_fn).prune_to(ratio)
        tps, dense_tps = forward_throughput(
            [model, dense], batch["input_ids"][: args.throughput_batch], args.repeats
        )
        print(
            f"| {report.ratio:.3f} | {report.ratio_of_all:.3f} | {report.params_after:,} | {report.seconds:.1f} "
            f"| {tps:,.0f} / {dense_tps:,.0f} | {tps / dense_tps:.2f}x | {answer(model, tokenizer)!r} |",
            flush=True,
        )
        del model


class StepTimer(TrainerCallback):
    """Wall time of each optimizer step, from on_step_begin to on_step_end (before pruning callbacks run)."""

    def __init__(self):
        self.times = {}

    def on_step_begin(self, args, state, control, **kwargs):
        self.start = time.perf_counter()

    def on_step_end(self, args, state, control, **kwargs):
        self.times[state.global_step] = time.perf_counter() - self.start


def bench_event(args, path, tokenizer):
    batch, _ = calibration_and_held_out(tokenizer, args.samples, args.seq_len, 1)
    model = load(path).train()
    rows = [{"input_ids": ids, "labels": ids} for ids in batch["input_ids"]]
    timer = StepTimer()
    event_step = args.train_steps // 2
    bpf = BPFCallback(
        schedules.custom([("sft", event_step, 0.1)], sft_steps=args.train_steps),
        stage="sft",
        loss_fn=next_token_loss(batch),
    )
    training = TrainingArguments(
        args.output_dir,
        max_steps=args.train_steps,
        per_device_train_batch_size=len(rows),
        learning_rate=1e-5,
        use_cpu=True,
        bf16=False,
        report_to="none",
        save_strategy="no",
        logging_steps=1,
        disable_tqdm=True,
    )
    Trainer(model, training, train_dataset=rows, callbacks=[timer, bpf]).train()
    step = statistics.median(timer.times.values())
    event = bpf.reports[0].seconds
    print(
        f"\ntraining step (AdamW, batch {tuple(batch['input_ids'].shape)}): median {step:.1f} s over "
        f"{args.train_steps} steps ({', '.join(f'{t:.1f}' for t in timer.times.values())})"
    )
    print(f"pruning event at step {event_step} ({bpf.reports[0].summary()})")
    print(f"event / training step = {event / step:.2f} (target <= 2)")


def controller_config(folder: Path, eval_episodes: int):
    """The controller's run config (two folders up from ``<run>/<stage>/final``), else the cpu-quick preset."""
    from bpf_train.config import RunConfig, resolve

    run_config = folder.parent.parent / "config.yaml"
    if run_config.is_file():
        config = RunConfig.load(run_config)
        config.eval_episodes = eval_episodes
        return config, str(run_config)
    return resolve("cpu-quick", overrides={"eval_episodes": eval_episodes}), "preset cpu-quick"


def bench_controller(args, path, tokenizer):
    from bpf_train import data
    from bpf_train.evaluate import evaluate_mpc
    from bpf_train.stages import completion_loss

    folder = Path(args.controller)
    config, source = controller_config(folder, args.eval_episodes)
    tokenizer = AutoTokenizer.from_pretrained(folder)
    examples = data.sft_examples(
        "mpc",
        config.sft_examples,
        config.env_kwargs("train", module="mpc"),
        config.seed,
        config.teacher_budget,
    )
    loss_fn = completion_loss(tokenizer, examples[: config.calibration_samples], config.max_length)
    print(f"controller {folder} ({source}, eval_episodes {config.eval_episodes}), ratio {args.ratio}")
    print("\n| attention | allocation | ratio | params | AvgImprove % | parse % | tokens |")
    print("|---|---|---|---|---|---|---|")
    for setting in [None, *settings(args)]:
        model = load_pruned(folder, dtype=getattr(torch, config.dtype))
        ratio = 0.0
        if setting is not None:
            ratio = (
                Pruner(model, loss_fn, attention=setting[0], allocation=setting[1]).prune_to(args.ratio).ratio
            )
        result = evaluate_mpc(model, tokenizer, config)
        name = setting or ("dense", "-")
        print(
            f"| {name[0]} | {name[1]} | {ratio:.3f} | {count_parameters(model):,} | {result['avg_improve']:.1f} "
            f"| {100 * result['parse_rate']:.0f} | {result['tokens_per_answer']:.0f} |",
            flush=True,
        )
        del model


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "command", nargs="?", choices=["quality", "memory", "sizes", "event", "controller", "first-prune"]
    )
    parser.add_argument("--ratio", type=float, default=0.2, help="quality, memory, controller: the ratio")
    parser.add_argument("--ratios", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.45], help="sizes")
    parser.add_argument("--samples", type=int, default=8, help="calibration windows")
    parser.add_argument("--seq-len", type=int, default=128)
    parser.add_argument("--held-out", type=int, default=30, help="held-out windows of seq-len tokens")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--repeats", type=int, default=8, help="timed forward passes per model (best counts)")
    parser.add_argument(
        "--throughput-batch", type=int, default=2, help="sequences of seq-len per forward pass"
    )
    parser.add_argument("--train-steps", type=int, default=4)
    parser.add_argument("--output-dir", default="/tmp/bench_prune")
    parser.add_argument("--controller", help="controller: a trained model folder, e.g. runs/<run>/sft/final")
    parser.add_argument(
        "--eval-episodes", type=int, default=2, help="controller: seeds per evaluation command"
    )
    parser.add_argument(
        "--settings", nargs="+", help="quality, controller: attention,allocation pairs (default: all)"
    )
    parser.add_argument(
        "--tp-settings", nargs="*", default=list(TP_SETTINGS), help="quality: Torch-Pruning's"
    )
    parser.add_argument("--pruner", default="bpf_prune", choices=["bpf_prune", "torch_pruning"])
    parser.add_argument(
        "--micro-batch", type=int, default=0,
        help="memory, first-prune: bpf_prune scores the calibration in parts of this many rows (0: whole; "
        "memory measures both, with 1 by default)",
    )  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    path = embedded_model_dir()
    tokenizer = AutoTokenizer.from_pretrained(path)
    if args.command == "first-prune":
        return first_prune(args, path, tokenizer)
    print(
        f"SmolLM2-135M-Instruct, calibration {args.samples} x {args.seq_len} tokens, {torch.get_num_threads()} "
        f"threads, torch {torch.__version__}, Torch-Pruning {torch_pruning_version()}, load average "
        f"{os.getloadavg()[0]:.1f}"
    )
    if args.command == "controller":
        if not args.controller:
            parser.error("controller needs --controller <trained model folder>")
        return bench_controller(args, path, tokenizer)
    commands = {"quality": bench_quality, "memory": bench_memory, "sizes": bench_sizes, "event": bench_event}
    for name, command in commands.items():
        if args.command in (None, name):
            command(args, path, tokenizer)


if __name__ == "__main__":
    main()
