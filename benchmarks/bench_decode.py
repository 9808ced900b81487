"""What fast CPU decoding (``bpf_train.speedups.decoding``) saves: GEMM shapes, then a GRPO group's
generation.

    python benchmarks/bench_decode.py                           # the embedded SmolLM2-135M, 2 threads
    python benchmarks/bench_decode.py --model runs/x/sft/final --no-page --results /tmp/x.json  # a run's model
    python benchmarks/bench_decode.py --from-results            # the page's tables again from the saved run

First ``x @ W.T`` (``nn.Linear``) against ``(W @ x.T).T`` (and the same with ``x`` stored transposed, as the
output of a previous such product is) for the model's MLP up-projection shape at several row counts (60
copies of the weight, so that it is read from memory as in a forward pass); then one GRPO group's generation,
``--rows`` copies of a training prompt sampled for ``--tokens`` tokens: plain ``generate``, with the shared
prompt prefill (``bpf_train.speedups.generation``), and with fast decoding on top. ``--llama-cpp FILE ...``
adds the same group sampled by llama.cpp from GGUF exports of the same model (``bpf-train export MODEL --quant
F32``; the ``deploy`` extra), the prompt prefilled once and its KV cache copied to every row, all rows decoded
in one batch per step, at the same thread count: the generator an RL stage could use in place of
``generate`` (its samples come from another implementation, so "same tokens" does not apply).
Each variant runs ``--repeats`` times from the same seed (the tokens must be the same); figures are the lower
quartile of the repeats' times (the best of 3), and that per decoded token, prefill included. Saves
benchmarks/results/performance/bench_decode.json (``--results``) and writes its tables into docs/performance.md,
in the block named as the results file (``bench_decode``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium
import numpy as np
import torch
from torch.nn import functional as F

import racellm_env  # noqa: F401  (registers the envs)
from bench_results import DOCS, RESULTS, add_arguments, add_model_arguments, measured, publish
from bpf_prune import load_pruned
from bpf_train.deploy.llama import require_llama_cpp
from bpf_train.models import EMBEDDED, load_model_and_tokenizer, load_tokenizer
from bpf_train.speedups.decoding import fast_decoding
from bpf_train.speedups.generation import share_prompt_prefill


def _seconds(fn, repeats: int) -> float:
    """Lower quartile of ``repeats`` timings."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 4]


def load_model(spec: str):
    """``(model, tokenizer)`` of a model spec, or of a folder saved by bpf_prune or a run (the embedded
    model's tokenizer)."""
    if spec.startswith("embedded:"):
        return load_model_and_tokenizer(spec)
    return load_pruned(spec), load_tokenizer(EMBEDDED)


def training_prompt_ids(tokenizer, seed: int = 0) -> list[int]:
    """Token ids of a GRPO training prompt as the CPU presets build it, chat template included."""
    env = gymnasium.make("RaceLLM-v0", track="grand_tour", history_samples=3, prompt_style="minimal")
    observation, _ = env.reset(seed=seed)
    text = tokenizer.apply_chat_template(
        [{"role": "user", "content": observation["prompt"]}], tokenize=False, add_generation_prompt=True
    )
    return tokenizer(text, add_special_tokens=False)["input_ids"]


GEMM_ROWS = (1, 4, 8, 16, 32, 64)
VARIANT_NAMES = {
    "generate": "plain `generate`",
    "+ shared prefill": "+ shared prompt prefill",
    "+ fast decoding": "+ fast decoding",
}
"""How the page names each generation variant (a llama.cpp row is named by its file)."""
SAME = {True: "yes", False: "**no**", None: "another sampler"}


def gemm_times(out_features: int, in_features: int) -> list[dict]:
    """Microseconds per product of each layout at each of ``GEMM_ROWS`` row counts."""
    weights = [torch.randn(out_features, in_features) for _ in range(60)]
    rows = []
    for count in GEMM_ROWS:
        x = torch.randn(count, in_features)
        stored_transposed = x.t().contiguous().t()
        plain = _seconds(lambda x=x: [F.linear(x, w) for w in weights], 20) / 60
        skinny = _seconds(lambda x=x: [torch.mm(w, x.t()).t() for w in weights], 20) / 60
        slow = _seconds(lambda x=stored_transposed: [torch.mm(w, x.t()).t() for w in weights], 20) / 60
        rows.append(
            {
                "rows": count,
                "plain_us": plain * 1e6,
                "skinny_us": skinny * 1e6,
                "stored_transposed_us": slow * 1e6,
            }
        )
    return rows


def llama_cpp_group(
    gguf: str, prompt: list[int], rows: int, tokens: int, temperature: float, threads: int, seed: int = 0
) -> list[list[int]]:
    """``rows`` samples of ``tokens`` tokens after ``prompt`` from a GGUF file in llama.cpp: one prefill, the
    prompt's KV cache copied to every row's sequence, then one batched decode per step (F32 KV cache, so
    that only the weights' format differs from transformers)."""
    llama_cpp = require_llama_cpp()
    from llama_cpp import _internals

    model_params = llama_cpp.llama_model_default_params()
    model_params.use_extra_bufts = False  # see LlamaCppRunner: the AMX layouts crash on this machine
    model = _internals.LlamaModel(path_model=gguf, params=model_params, verbose=False)
    context_params = llama_cpp.llama_context_default_params()
    context_params.n_ctx = rows * (len(prompt) + tokens + 1)
    context_params.n_batch = context_params.n_ubatch = max(len(prompt), rows)
    context_params.n_seq_max = rows
    context_params.n_threads = context_params.n_threads_batch = threads
    context_params.type_k = context_params.type_v = llama_cpp.GGML_TYPE_F32
    context = _internals.LlamaContext(model=model, params=context_params, verbose=False)
    batch = _internals.LlamaBatch(n_tokens=max(len(prompt), rows), embd=0, n_seq_max=rows, verbose=False)
    rng, vocabulary = np.random.default_rng(seed), model.n_vocab()
    try:
        batch.reset()
        batch.add_sequence(prompt, 0, False)
        context.decode(batch)
        for row in range(1, rows):
            llama_cpp.llama_memory_seq_cp(context.memory, 0, row, -1, -1)
        logits = np.ctypeslib.as_array(context.get_logits_ith(len(prompt) - 1), shape=(1, vocabulary))
        logits = np.repeat(logits, rows, axis=0)
        samples = []
        for step in range(tokens):
            gumbel = rng.gumbel(size=logits.shape)  # argmax of logits / T + Gumbel noise: a softmax sample
            drawn = (logits / temperature + gumbel).argmax(axis=1).tolist()
            samples.append(drawn)
            batch.batch.n_tokens = rows
            for row, token in enumerate(drawn):
                batch.batch.token[row], batch.batch.pos[row] = token, len(prompt) + step
                batch.batch.seq_id[row][0], batch.batch.n_seq_id[row], batch.batch.logits[row] = row, 1, True
            context.decode(batch)
            logits = np.ctypeslib.as_array(llama_cpp.llama_get_logits(context.ctx), shape=(rows, vocabulary))
        return np.array(samples).T.tolist()
    finally:
        batch.close()
        context.close()
        model.close()


def measure(
    model_spec: str, rows: int, tokens: int, repeats: int, threads: int, ggufs: list[str] = ()
) -> dict:
    """The GEMM timings at the model's MLP up-projection shape and one GRPO group's generation per variant
    (and per GGUF file in llama.cpp)."""
    torch.set_num_threads(threads)
    model, tokenizer = load_model(model_spec)
    model.eval()
    up = next(m for name, m in model.named_modules() if name.endswith("mlp.up_proj"))
    ids = torch.tensor([training_prompt_ids(tokenizer)])
    prompt = {"input_ids": ids, "attention_mask": torch.ones_like(ids)}
    batch = {key: value.repeat(rows, 1) for key, value in prompt.items()}
    options = {
        "max_new_tokens": tokens,
        "min_new_tokens": tokens,
        "do_sample": True,
        "temperature": 0.7,
        "top_k": 0,
        "top_p": 1.0,
        "pad_token_id": tokenizer.pad_token_id,
    }
    variants = {
        "generate": model.generate,
        "+ shared prefill": share_prompt_prefill(model, model.generate),
        "+ fast decoding": share_prompt_prefill(model, fast_decoding(model, model.generate)),
    }
    results = {
        "model": model_spec, "params": sum(p.numel() for p in model.parameters()), "threads": threads,
        "rows": rows, "tokens": tokens, "repeats": repeats, "prompt_tokens": ids.shape[1],
        "weight": [up.out_features, up.in_features], "gemm": gemm_times(up.out_features, up.in_features),
    }  # fmt: skip
    generated, results["generation"] = {}, []
    with torch.no_grad():
        for name, generate in variants.items():

            def once(generate=generate, name=name):
                torch.manual_seed(0)
                generated[name] = generate(**batch, **options)

            seconds = _seconds(once, repeats)
            same = torch.equal(generated[name], generated["generate"])
            results["generation"].append({"variant": name, "seconds": seconds, "same_tokens": same})
    prompt_ids, temperature = ids[0].tolist(), options["temperature"]
    for gguf in ggufs:
        seconds = _seconds(
            lambda gguf=gguf: llama_cpp_group(gguf, prompt_ids, rows, tokens, temperature, threads), repeats
        )
        results["generation"].append({"variant": f"llama.cpp {Path(gguf).name}", "seconds": seconds})
    return results


def page_tables(results: dict) -> str:
    """The GEMM layouts' times, then the group's generation per variant."""
    out_features, in_features = results["weight"]
    lines = [
        f"`{results['model']}`, {results['params'] / 1e6:.1f} M parameters, {results['threads']} threads; "
        f"lower quartile of {results['repeats']} runs.",
        "",
        f"A {out_features} x {in_features} weight (the MLP up-projection), microseconds per product:",
        "",
        "| rows | `x @ W.T` | `(W @ x.T).T` | ratio | `x` stored transposed |",
        "|---:|---:|---:|---:|---:|",
    ]
    for row in results["gemm"]:
        lines.append(
            f"| {row['rows']} | {row['plain_us']:.0f} us | {row['skinny_us']:.0f} us "
            f"| {row['plain_us'] / row['skinny_us']:.2f} | {row['stored_transposed_us']:.0f} us |"
        )
    lines += [
        "",
        f"| one group: {results['rows']} rows x {results['tokens']} tokens, a {results['prompt_tokens']}-token "
        "prompt | seconds | ms per token | same tokens |",
        "|---|---:|---:|---|",
    ]
    for row in results["generation"]:
        lines.append(
            f"| {VARIANT_NAMES.get(row['variant'], row['variant'])} | {row['seconds']:.2f} | "
            f"{row['seconds'] / results['tokens'] * 1e3:.0f} | {SAME.get(row.get('same_tokens'))} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_model_arguments(
        parser, rows_help="completions per prompt (GRPO's group)", tokens_help="tokens decoded per completion"
    )
    add_arguments(parser, RESULTS / "performance" / "bench_decode.json", DOCS / "performance.md")
    parser.add_argument(
        "--llama-cpp", nargs="+", default=[], metavar="GGUF",
        help="GGUF exports of --model to sample the same group with in llama.cpp (the deploy extra)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    results = measured(
        args,
        lambda: measure(args.model, args.rows, args.tokens, args.repeats, args.threads, args.llama_cpp),
    )
    publish(args, {args.results.stem: page_tables(results)})  # each saved measurement has its own block


if __name__ == "__main__":
    main()
