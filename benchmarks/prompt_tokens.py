"""Tokens of every prompt style, with the chat template, and of the answers of every answer style, as the
embedded model's tokenizer counts them.

    python benchmarks/prompt_tokens.py                  # history of 3 and 10 samples, all modules
    python benchmarks/prompt_tokens.py --samples 3 --model <folder> --no-page
    python benchmarks/prompt_tokens.py --from-results   # the page's table again from the saved counts

Every SFT example and every GRPO completion pays for its prompt's tokens in the forward and backward
pass, so on CPUs the prompt style sets most of the cost of a training step. Figures are the median over
training prompts of 20 seeded resets on the training track (the command and state vary, the length barely).
Answers are the SFT targets of the same 20 training episodes (minimal prompts, 3 history rows; the MPC
module's from the reference teacher, the decision module's from the adherence rule): what a module trained on
them decodes per call, the cost of a deployed cascade (``answer_style``). Saves benchmarks/results/env/prompt_tokens.json and writes the MPC prompt's table into docs/env.md.
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np

import racellm_env  # noqa: F401  (registers the envs)
from bench_results import DOCS, RESULTS, add_arguments, measured, publish
from bpf_train import data
from bpf_train.models import EMBEDDED, load_tokenizer
from racellm_env.prompts import ANSWER_STYLES, PROMPT_STYLES

RESETS = 20
TRACK = "training_ring"
MODULES = (
    ("RaceLLM-v0", "mpc", {}),
    ("RaceLLM-v0", "mpc, decision_context", {"decision_context": True}),
    ("RaceLLMDecision-v0", "decision", {}),
)
"""(env id, module name in the table, env options) of every prompt counted."""
STYLE_NAMES = {"full": "`full` (RobotxR1's)"}
"""How the page names a style, where it says more than the style's name."""


def prompt_tokens(tokenizer, env_id: str, style: str, samples: int, **options) -> int:
    """Median tokens of ``env_id``'s prompts in ``style`` with ``samples`` history rows (and any other config
    ``options``), chat template included."""
    env = gymnasium.make(env_id, track=TRACK, history_samples=samples, prompt_style=style, **options)
    counts = []
    for seed in range(RESETS):
        observation, _ = env.reset(seed=seed)
        messages = [{"role": "user", "content": observation["prompt"]}]
        text = tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        counts.append(len(tokenizer(text, add_special_tokens=False)["input_ids"]))
    env.close()
    return int(np.median(counts))


def answer_tokens(tokenizer, module: str, answer_style: str) -> int:
    """Median tokens of ``module``'s SFT targets in ``answer_style`` on :data:`RESETS` training episodes."""
    env = {"split": "train", "track": TRACK, "history_samples": 3, "prompt_style": "minimal",
           "answer_style": answer_style}  # fmt: skip
    examples = data.sft_examples(module, RESETS, env, seed=0, teacher="reference")
    texts = [example["completion"][0]["content"] for example in examples]
    return int(np.median([len(tokenizer(text, add_special_tokens=False)["input_ids"]) for text in texts]))


def measure(model: str, samples: list[int]) -> dict:
    """``{"model", "resets", "track", "styles", "rows": [{"module", "env_id", "options", "history_rows",
    "tokens": {style: count}}], "answers": {module: {answer style: count}}}``."""
    tokenizer = load_tokenizer(model)
    rows = [
        {
            "module": module,
            "env_id": env_id,
            "options": options,
            "history_rows": count,
            "tokens": {style: prompt_tokens(tokenizer, env_id, style, count, **options) for style in PROMPT_STYLES},
        }
        for env_id, module, options in MODULES
        for count in samples
    ]  # fmt: skip
    answers = {m: {a: answer_tokens(tokenizer, m, a) for a in ANSWER_STYLES} for m in ("mpc", "decision")}
    return {"model": model, "resets": RESETS, "track": TRACK, "styles": list(PROMPT_STYLES), "rows": rows,
            "answers": answers}  # fmt: skip


def full_table(results: dict) -> str:
    """Every module, history length and style, one row per (module, history rows)."""
    styles = results["styles"]
    lines = [f"| module | history rows | {' | '.join(styles)} |", "|---|---:|" + "---:|" * len(styles)]
    for row in results["rows"]:
        counts = " | ".join(str(row["tokens"][style]) for style in styles)
        lines.append(f"| {row['module']} | {row['history_rows']} | {counts} |")
    return "\n".join(lines)


def page_table(results: dict) -> str:
    """The MPC prompt's tokens per style (rows) and history length (columns), then what the decision
    context adds."""
    rows = {(row["module"], row["history_rows"]): row["tokens"] for row in results["rows"]}
    samples = sorted({count for module, count in rows if module == "mpc"})
    lines = [
        "| `prompt_style` | " + " | ".join(f"{count} history rows" for count in samples) + " |",
        "|---|" + "---:|" * len(samples),
    ]
    for style in results["styles"]:
        name = STYLE_NAMES.get(style, f"`{style}`")
        lines.append(f"| {name} | " + " | ".join(str(rows["mpc", count][style]) for count in samples) + " |")
    added = [
        rows["mpc, decision_context", count][style] - rows["mpc", count][style]
        for count in samples
        if ("mpc, decision_context", count) in rows
        for style in results["styles"]
    ]
    if added:
        span = f"{min(added)}" if min(added) == max(added) else f"{min(added)} to {max(added)}"
        lines += ["", f"`decision_context=True` adds {span} tokens."]
    if "answers" in results:
        counts = "; ".join(
            f"{module} {', '.join(f'`{style}` {n}' for style, n in styles.items())}"
            for module, styles in results["answers"].items()
        )
        lines += ["", f"Answers (the SFT targets, median tokens per answer, by `answer_style`): {counts}."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--model", default=EMBEDDED, help="model spec whose tokenizer counts")
    parser.add_argument("--samples", type=int, nargs="+", default=[3, 10], help="history rows")
    add_arguments(parser, RESULTS / "env" / "prompt_tokens.json", DOCS / "env.md")
    args = parser.parse_args(argv)
    results = measured(args, lambda: measure(args.model, args.samples))
    print(full_table(results))
    publish(args, {"prompt_tokens": page_table(results)})


if __name__ == "__main__":
    main()
