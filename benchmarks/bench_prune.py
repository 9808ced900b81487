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
Run: ``python benchmarks/bench_prune.py`` (20-40 minutes on 2 shared cores), or one subcommand. Each subcommand
saves its measurement as ``benchmarks/results/pruning/<subcommand>.json``; ``quality`` over every setting writes
its two tables (every setting; against Torch-Pruning) into docs/pruning.md, and ``quality --from-results`` writes
them again from the saved run (``quality --settings ...`` saves ``quality-subset.json`` and only prints).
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

import bench_results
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
TP_SETTINGS = {
    "uniform": "one query head per KV group + MLP channels",
    "mlp-uniform": "MLP channels, uniform",
    "mlp-global": "MLP channels, global",
}
"""Torch-Pruning settings and how the page names them: one query head per KV group + channels per layer;
channels only, per layer; channels only, ranked across layers."""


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


def bench_quality(args, path, tokenizer) -> dict:
    """Every setting's (and Torch-Pruning's) ratio, parameters, time and held-out perplexity at ``--ratio``."""
    batch, held_out = calibration_and_held_out(tokenizer, args.samples, args.seq_len, args.held_out)
    loss_fn = next_token_loss(batch)
    dense = load(path)
    dense_ppl = perplexity(dense, held_out)
    default = PruneConfig()
    config = dense.config
    results = {
        "ratio": args.ratio, "samples": args.samples, "seq_len": args.seq_len, "held_out": args.held_out,
        "threads": torch.get_num_threads(), "default": [default.attention, default.allocation],
        "dense": {"params": count_parameters(dense), "perplexity": dense_ppl, "mlp_channels": config.intermediate_size,
                  "query_heads": config.num_attention_heads, "kv_groups": config.num_key_value_heads},
        "bpf_prune": [], "torch_pruning_version": torch_pruning_version(), "torch_pruning": [],
    }  # fmt: skip
    print(f"\ndense: {count_parameters(dense):,} params, held-out perplexity {dense_ppl:.2f}")
    print("\n| pruner | attention | allocation | ratio | params | score+surgery s | perplexity | x dense |")
    print("|---|---|---|---|---|---|---|---|")
    for attention, allocation in settings(args):
        model = copy.deepcopy(dense)
        report = Pruner(model, loss_fn, attention=attention, allocation=allocation).prune_to(args.ratio)
        ppl = perplexity(model, held_out)
        removed = {
            str(layer): {kind: len(indices) for kind, indices in kinds.items()}
            for layer, kinds in sorted(report.removed.items())
        }
        results["bpf_prune"].append({
            "attention": attention, "allocation": allocation, "ratio": report.ratio,
            "params": report.params_after, "seconds": report.seconds, "perplexity": ppl, "removed": removed,
        })  # fmt: skip
        mark = " (default)" if [attention, allocation] == results["default"] else ""
        print(
            f"| bpf_prune{mark} | {attention} | {allocation} | {report.ratio:.3f} | {report.params_after:,} "
            f"| {report.seconds:.1f} | {ppl:.2f} | {ppl / dense_ppl:.3f} |",
            flush=True,
        )
        del model
    version = results["torch_pruning_version"]
    for setting in args.tp_settings if version is not None else ():
        model = copy.deepcopy(dense)
        done = torch_pruning_prune(model, loss_fn, batch, setting, args.ratio)
        params = count_parameters(model)
        ppl = perplexity(model, held_out)
        results["torch_pruning"].append({
            "setting": setting, "ratio_of_all": 1 - params / count_parameters(dense), "params": params,
            "seconds": done["seconds"], "perplexity": ppl, "channels": list(done["channels"]),
        })  # fmt: skip
        print(
            f"| Torch-Pruning {version} | {'query_heads' if setting == 'uniform' else 'none'} "
            f"| {setting.removeprefix('mlp-')} | {1 - params / count_parameters(dense):.3f} of all "
            f"| {params:,} | {done['seconds']:.1f} | {ppl:.2f} | {ppl / dense_ppl:.3f} |",
            flush=True,
        )
        del model
    return results


def _default_row(results: dict) -> dict | None:
    return next(
        (row for row in results["bpf_prune"] if [row["attention"], row["allocation"]] == results["default"]),
        None,
    )


def quality_verdict(results: dict) -> str:
    """The default setting against the targets: perplexity x dense, and against Torch-Pruning's best."""
    default, dense = _default_row(results), results["dense"]["perplexity"]
    if default is None:
        return "the default setting was not run: no verdict"
    attention, allocation = results["default"]
    lines = [
        f"default ({attention}, {allocation}): perplexity {default['perplexity'] / dense:.3f}x dense (target <= 1.3)"
    ]
    if results["torch_pruning"]:
        best = min(results["torch_pruning"], key=lambda row: row["perplexity"])
        lines.append(
            f"best Torch-Pruning setting ({best['setting']}): perplexity {best['perplexity']:.2f}, default "
            f"{default['perplexity']:.2f} (target: no worse); time {default['seconds']:.1f} s vs "
            f"{best['seconds']:.1f} s = {default['seconds'] / best['seconds']:.2f} (target <= 0.5)"
        )
    else:
        lines.append("Torch-Pruning is not installed (pip install torch-pruning): no comparison")
    return "\n".join(lines)


def _perplexity_cell(perplexity: float, dense: float, bold: bool) -> str:
    cell = f"{perplexity:.2f} ({perplexity / dense:.3f}x)"
    return f"**{cell}**" if bold else cell


def _attention_label(attention: str, uniform: dict | None, dense: dict) -> str:
    """The attention setting, with what its uniform cut removes from each prunable layer."""
    if uniform is None:
        return f"`{attention}`"
    removed = next(iter(uniform["removed"].values()), {})
    mlp = (
        f"{removed.get('mlp', 0)} of {dense['mlp_channels']}"
        if attention == "none"
        else removed.get("mlp", 0)
    )
    return {
        "none": f"`none` (MLP channels only: {mlp} per layer under uniform)",
        "query_heads": f"`query_heads` (uniform: {removed.get('query', 0)} of {dense['query_heads']} query heads "
        f"+ {mlp} channels per layer)",
        "kv_groups": f"`kv_groups` (uniform: {removed.get('attention', 0)} of {dense['kv_groups']} KV groups "
        f"+ {mlp} channels per layer)",
    }[attention]


def settings_table(results: dict) -> str:
    """Held-out perplexity (and x dense) of every setting: attention (rows) x allocation (columns)."""
    rows = {(row["attention"], row["allocation"]): row for row in results["bpf_prune"]}
    dense = results["dense"]["perplexity"]
    lines = [f"| attention | {' | '.join(ALLOCATIONS)} |", "|---|" + "---|" * len(ALLOCATIONS)]
    for attention in ATTENTION_UNITS:
        cells = [
            _perplexity_cell(rows[attention, allocation]["perplexity"], dense,
                             [attention, allocation] == results["default"])
            if (attention, allocation) in rows else "not run"
            for allocation in ALLOCATIONS
        ]  # fmt: skip
        label = _attention_label(attention, rows.get((attention, "uniform")), results["dense"])
        lines.append(f"| {label} | {' | '.join(cells)} |")
    return "\n".join(lines)


def torch_pruning_table(results: dict) -> str:
    """The default setting and each Torch-Pruning setting (best perplexity first): perplexity and time."""
    default, dense = _default_row(results), results["dense"]["perplexity"]
    attention, allocation = results["default"]
    lines = [
        f"| pruner, {100 * results['ratio']:.0f}% of the prunable parameters | perplexity | score + surgery |",
        "|---|---:|---:|",
        f"| bpf_prune default (`{attention}`, `{allocation}`) | {_perplexity_cell(default['perplexity'], dense, True)} "
        f"| **{default['seconds']:.1f} s** |",
    ]
    ranked = sorted(results["torch_pruning"], key=lambda row: row["perplexity"])
    for rank, row in enumerate(ranked):
        best = " (its best)" if rank == 0 and len(ranked) > 1 else ""
        lines.append(
            f"| Torch-Pruning, {TP_SETTINGS[row['setting']]}{best} "
            f"| {_perplexity_cell(row['perplexity'], dense, False)} | {row['seconds']:.1f} s |"
        )
    return "\n".join(lines)


def quality_blocks(results: dict) -> dict[str, str]:
    """The page's blocks of a quality run: every setting, and (with a default row and Torch-Pruning's rows)
    the comparison."""
    blocks = {"bench_prune:quality": settings_table(results)}
    if results["torch_pruning"] and _default_row(results) is not None:
        blocks["bench_prune:torch-pruning"] = torch_pruning_table(results)
    return blocks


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


def bench_memory(args, path, tokenizer) -> dict:
    """Peak extra memory of the first prune per pruner (and calibration parts), each in a fresh process."""
    results = {"ratio": args.ratio, "samples": args.samples, "seq_len": args.seq_len, "runs": []}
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
        results["runs"].append({"pruner": pruner, "micro_batch": micro_batch, **result})
    return results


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


def bench_sizes(args, path, tokenizer) -> dict:
    """The default setting at every ``--ratios``: size, time, forward throughput and greedy answer."""
    batch, _ = calibration_and_held_out(tokenizer, args.samples, args.seq_len, 1)
    dense = load(path)
    loss_fn = next_token_loss(batch)
    dense_answer = answer(dense, tokenizer)
    results = {
        "samples": args.samples, "seq_len": args.seq_len, "throughput_batch": args.throughput_batch,
        "repeats": args.repeats, "dense": {"params": count_parameters(dense), "answer": dense_answer}, "rows": [],
    }  # fmt: skip
    print(f"\ndense: {count_parameters(dense):,} params, answer {dense_answer!r}")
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
        pruned_answer = answer(model, tokenizer)
        results["rows"].append({
            "target": ratio, "ratio": report.ratio, "ratio_of_all": report.ratio_of_all,
            "params": report.params_after, "seconds": report.seconds, "tokens_per_s": tps,
            "dense_tokens_per_s": dense_tps, "answer": pruned_answer,
        })  # fmt: skip
        print(
            f"| {report.ratio:.3f} | {report.ratio_of_all:.3f} | {report.params_after:,} | {report.seconds:.1f} "
            f"| {tps:,.0f} / {dense_tps:,.0f} | {tps / dense_tps:.2f}x | {pruned_answer!r} |",
            flush=True,
        )
        del model
    return results


class StepTimer(TrainerCallback):
    """Wall time of each optimizer step, from on_step_begin to on_step_end (before pruning callbacks run)."""

    def __init__(self):
        self.times = {}

    def on_step_begin(self, args, state, control, **kwargs):
        self.start = time.perf_counter()

    def on_step_end(self, args, state, control, **kwargs):
        self.times[state.global_step] = time.perf_counter() - self.start


def bench_event(args, path, tokenizer) -> dict:
    """Median training step and the pruning event's time inside HF Trainer."""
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
    return {
        "batch": list(batch["input_ids"].shape), "train_steps": args.train_steps, "event_step": event_step,
        "step_seconds": list(timer.times.values()), "median_step_s": step, "event_s": event,
        "event": bpf.reports[0].summary(), "event_per_step": event / step,
    }  # fmt: skip


def controller_config(folder: Path, eval_episodes: int):
    """The controller's run config (two folders up from ``<run>/<stage>/final``), else the cpu-quick preset."""
    from bpf_train.config import RunConfig, resolve

    run_config = folder.parent.parent / "config.yaml"
    if run_config.is_file():
        config = RunConfig.load(run_config)
        config.eval_episodes = eval_episodes
        return config, str(run_config)
    return resolve("cpu-quick", overrides={"eval_episodes": eval_episodes}), "preset cpu-quick"


def bench_controller(args, path, tokenizer) -> dict:
    """AvgImprove, parse rate and tokens per answer of the controller, dense and pruned with every setting."""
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
    results = {
        "controller": str(folder), "config": source, "eval_episodes": config.eval_episodes, "ratio": args.ratio,
        "rows": [],
    }  # fmt: skip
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
        results["rows"].append({
            "attention": name[0], "allocation": name[1], "ratio": ratio, "params": count_parameters(model),
            **{key: result[key] for key in ("avg_improve", "parse_rate", "tokens_per_answer")},
        })  # fmt: skip
        print(
            f"| {name[0]} | {name[1]} | {ratio:.3f} | {count_parameters(model):,} | {result['avg_improve']:.1f} "
            f"| {100 * result['parse_rate']:.0f} | {result['tokens_per_answer']:.0f} |",
            flush=True,
        )
        del model
    return results


def main(argv: list[str] | None = None):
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
    bench_results.add_arguments(
        parser, bench_results.RESULTS / "pruning", bench_results.DOCS / "pruning.md",
        results_help="folder each subcommand saves <subcommand>.json in, and quality --from-results reads",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.from_results:
        if args.command not in (None, "quality"):
            parser.error(
                "--from-results writes quality's tables; the other subcommands have none on the page"
            )
        return bench_results.publish(args, quality_blocks(bench_results.load(args.results / "quality.json")))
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
        return bench_results.save(args.results / "controller.json", bench_controller(args, path, tokenizer))
    commands = {"quality": bench_quality, "memory": bench_memory, "sizes": bench_sizes, "event": bench_event}
    for name, command in commands.items():
        if args.command in (None, name):
            subset = name == "quality" and args.settings is not None
            saved = args.results / f"{name}{'-subset' if subset else ''}.json"
            record = bench_results.save(saved, command(args, path, tokenizer))
            if name == "quality":
                print(f"\n{quality_verdict(record)}")
                if subset:
                    print("\n--settings: a subset of the settings, so its tables are printed, not written")
                    args.no_page = True
                bench_results.publish(args, quality_blocks(record))


if __name__ == "__main__":
    main()
