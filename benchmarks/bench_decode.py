"""What fast CPU decoding (``bpf_train.speedups.decoding``) saves: GEMM shapes, then a GRPO group's
generation.

    python benchmarks/bench_decode.py                           # the embedded SmolLM2-135M, 2 threads
    python benchmarks/bench_decode.py --model runs/x/sft/final  # a (pruned) run's model

First ``x @ W.T`` (``nn.Linear``) against ``(W @ x.T).T`` (and the same with ``x`` stored transposed, as the
output of a previous such product is) for the model's MLP up-projection shape at several row counts (60
copies of the weight, so that it is read from memory as in a forward pass); then one GRPO group's generation,
``--rows`` copies of a training prompt sampled for ``--tokens`` tokens: plain ``generate``, with the shared
prompt prefill (``bpf_train.speedups.generation``), and with fast decoding on top.
Each variant runs ``--repeats`` times from the same seed (the tokens must be the same); figures are the lower
quartile of the repeats' times (the best of 3), and that per decoded token, prefill included.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import torch
from torch.nn import functional as F

import racellm_env  # noqa: F401  (registers the envs)
from bpf_prune import load_pruned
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


def gemm_table(out_features: int, in_features: int) -> None:
    weights = [torch.randn(out_features, in_features) for _ in range(60)]
    print(f"\n{out_features} x {in_features} weight, microseconds per product")
    print(f"{'rows':>5} {'x @ W.T':>9} {'(W @ x.T).T':>12} {'ratio':>6} {'x stored transposed':>20}")
    for rows in (1, 4, 8, 16, 32, 64):
        x = torch.randn(rows, in_features)
        stored_transposed = x.t().contiguous().t()
        plain = _seconds(lambda x=x: [F.linear(x, w) for w in weights], 20) / 60
        skinny = _seconds(lambda x=x: [torch.mm(w, x.t()).t() for w in weights], 20) / 60
        slow = _seconds(lambda x=stored_transposed: [torch.mm(w, x.t()).t() for w in weights], 20) / 60
        print(
            f"{rows:>5} {plain * 1e6:>9.0f} {skinny * 1e6:>12.0f} {plain / skinny:>6.2f} {slow * 1e6:>20.0f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--model", default=EMBEDDED, help="a model spec, or a folder saved by bpf_prune / a run"
    )
    parser.add_argument("--rows", type=int, default=4, help="completions per prompt (GRPO's group)")
    parser.add_argument("--tokens", type=int, default=82, help="tokens decoded per completion")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    model, tokenizer = load_model(args.model)
    model.eval()
    up = next(m for name, m in model.named_modules() if name.endswith("mlp.up_proj"))
    print(
        f"{args.model}: {sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters, {args.threads} threads"
    )
    gemm_table(up.out_features, up.in_features)

    ids = torch.tensor([training_prompt_ids(tokenizer)])
    prompt = {"input_ids": ids, "attention_mask": torch.ones_like(ids)}
    batch = {key: value.repeat(args.rows, 1) for key, value in prompt.items()}
    options = {
        "max_new_tokens": args.tokens,
        "min_new_tokens": args.tokens,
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
    print(
        f"\none group: {args.rows} rows x {args.tokens} tokens, prompt {prompt['input_ids'].shape[1]} tokens"
    )
    tokens = {}
    with torch.no_grad():
        for name, generate in variants.items():

            def once(generate=generate, name=name):
                torch.manual_seed(0)
                tokens[name] = generate(**batch, **options)

            seconds = _seconds(once, args.repeats)
            same = torch.equal(tokens[name], tokens["generate"])
            print(
                f"{name:>18}: {seconds:6.2f} s, {seconds / args.tokens * 1e3:5.0f} ms per token, same tokens: {same}"
            )


if __name__ == "__main__":
    main()
