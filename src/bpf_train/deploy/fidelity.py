"""Deployed fidelity: a run's exported GGUF file scored on the run's own held-out evaluation, on llama.cpp.

The file answers the same evaluation prompts as the trained model (:func:`bpf_train.evaluate.score_mpc`: the same
episodes; :func:`bpf_train.evaluate.score_decision`: the same held-out decision cases) with greedy chat
completions in llama.cpp (the chat template stored in the file), and is scored by the same code. The result has
the keys of the fp32 one (``results.json["eval"]``) and is kept beside it, in
``results.json["eval_gguf"][<file name>]`` (``<file name>@f32-kv`` with an F32 KV cache), without touching it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from bpf_train.config import RunConfig
from bpf_train.deploy.runner import LlamaCppRunner
from bpf_train.evaluate import Answerer, combined_se, episode_gain, score_decision, score_mpc, standard_error
from bpf_train.progress import track

RESULTS = "results.json"
KEY = "eval_gguf"
"""The key of ``results.json`` under which each evaluated GGUF file's result is kept, by file name."""

SCORES = {"mpc": ("avg_improve", "AvgImprove", "parse_rate"), "decision": ("accuracy", "accuracy", "format_rate")}
"""Per module: the key of its score, the score's name in tables, and the key of the share of answers that keep
the format the score needs."""


def llama_answerer(
    path: str | Path, tokenizer, max_tokens: int, threads: int = 1, exact_kv: bool = False
) -> Answerer:
    """Greedy chat completions of the GGUF file ``path`` on llama.cpp, at most ``max_tokens`` tokens each,
    counted as :func:`bpf_train.evaluate.generate` counts them (an end-of-sequence token included).

    ``tokenizer`` (the run's) only sizes the context: the longest prompt plus ``max_tokens``. ``exact_kv`` keeps
    llama.cpp's KV cache in F32 instead of its default F16 (see :class:`LlamaCppRunner`)."""

    def answer(prompts: list[str]) -> list[tuple[str, int]]:
        longest = max(
            len(tokenizer(text, add_special_tokens=False).input_ids)
            for text in (
                tokenizer.apply_chat_template(
                    [{"role": "user", "content": p}], tokenize=False, add_generation_prompt=True
                )
                for p in prompts
            )
        )
        n_ctx = -(-(longest + max_tokens + 16) // 256) * 256  # 16: room for a BOS token and rounding
        with LlamaCppRunner(path, n_ctx=n_ctx, threads=threads, exact_kv=exact_kv) as runner:
            done = [
                runner.chat(p, max_tokens)
                for p in track(prompts, len(prompts), f"llama.cpp answering {len(prompts)} prompts")
            ]
        return [(c.text, c.generated_tokens + c.ended) for c in done]

    return answer


def evaluate_gguf(run_dir: str | Path, gguf: str | Path, *, threads: int = 1, exact_kv: bool = False) -> dict:
    """The run's evaluation (its module's, on its own held-out episodes or cases) of the GGUF file ``gguf``,
    run as deployed (llama.cpp's default F16 KV cache) unless ``exact_kv``.

    The keys are those of ``results.json["eval"]``, plus ``file``, ``file_mib``, ``threads`` and ``exact_kv``."""
    from transformers import AutoTokenizer

    from bpf_train.run import final_model

    run_dir, gguf = Path(run_dir), Path(gguf)
    if not gguf.is_file():
        raise FileNotFoundError(f"GGUF file {gguf} does not exist")
    config = RunConfig.load(run_dir / "config.yaml")
    tokenizer = AutoTokenizer.from_pretrained(final_model(run_dir))
    answer = llama_answerer(gguf, tokenizer, config.completion_tokens, threads, exact_kv)
    result = score_mpc(config, answer) if config.module == "mpc" else score_decision(config, answer)
    size = gguf.stat().st_size / 2**20
    return {"file": str(gguf), "file_mib": size, "threads": threads, "exact_kv": exact_kv, **result}


def result_name(gguf: str | Path, exact_kv: bool = False) -> str:
    """The name a GGUF file's evaluation is kept under: its file name, with ``@f32-kv`` when llama.cpp kept its
    KV cache in F32."""
    return Path(gguf).name + ("@f32-kv" if exact_kv else "")


def record(run_dir: str | Path, result: dict) -> None:
    """Keep ``result`` (of :func:`evaluate_gguf`) in the run's ``results.json`` under ``eval_gguf``, by
    :func:`result_name`; every other entry (the fp32 ``eval`` among them) stays as it is."""
    path = Path(run_dir) / RESULTS
    results = json.loads(path.read_text()) if path.is_file() else {}
    results.setdefault(KEY, {})[result_name(result["file"], result.get("exact_kv", False))] = result
    path.write_text(json.dumps(results, indent=1, default=str))


def deployed_results(run_dir: str | Path) -> dict[str, dict]:
    """The run's GGUF evaluations kept by :func:`record`, by file name (empty when none)."""
    path = Path(run_dir) / RESULTS
    return json.loads(path.read_text()).get(KEY, {}) if path.is_file() else {}


def deployed(run_dir: str | Path, names: list[str]) -> dict[str, dict]:
    """Per GGUF file name evaluated for the run: its score, the score's difference from the fp32 evaluation
    (``None`` when the run has none), its format rate and tokens per answer."""
    run_dir = Path(run_dir)
    config = RunConfig.load(run_dir / "config.yaml")
    score, _, kept = SCORES[config.module]
    path = run_dir / RESULTS
    results = json.loads(path.read_text()) if path.is_file() else {}
    fp32 = results.get("eval", {}).get(score)
    rows = {}
    for name in names:
        result = results.get(KEY, {}).get(name)
        if result is None:
            raise ValueError(f"{run_dir} has no evaluation of {name}: run bpf-train eval {run_dir} --gguf FILE")
        rows[name] = {
            "score": result[score],
            "delta": None if fp32 is None else _points(config.module, result[score] - fp32),
            "delta_se": None if fp32 is None else paired_se(config.module, results["eval"], result),
            "format_rate": result[kept],
            "tokens_per_answer": result["tokens_per_answer"],
        }
    return rows


def paired_se(module: str, fp32: dict, deployed: dict) -> float:
    """The standard error, in points, of the deployed score's difference from fp32, paired by episode or case
    (both answer the same ones): MPC, per behaviour over each episode's gain difference
    (:func:`bpf_train.evaluate.combined_se`); decision, over each case's difference in correctness."""
    if module == "mpc":
        groups: dict[str, list[float]] = {}
        for ours, theirs in zip(fp32["episodes"], deployed["episodes"], strict=True):
            groups.setdefault(ours["behavior"], []).append(episode_gain(theirs) - episode_gain(ours))
        return combined_se(groups)
    differences = [float(t["correct"]) - float(o["correct"]) for o, t in zip(fp32["cases"], deployed["cases"], strict=True)]
    return 100 * standard_error(differences)


def format_delta(delta: float | None, se: float | None = None) -> str:
    """A difference from fp32 in points as a table cell, with its paired standard error where there is one."""
    if delta is None:
        return "n/a"
    return f"{delta:+.1f}" + (f" ± {se:.1f}" if se is not None and math.isfinite(se) else "")


def _points(module: str, difference: float) -> float:
    """A score difference in points: AvgImprove is in percent already, accuracy is a share."""
    return difference if module == "mpc" else 100 * difference


def fidelity_columns(run_dir: str | Path, names: list[str]) -> dict[str, dict[str, str]]:
    """:func:`deployed` as table cells, by file name and column: the score (AvgImprove in percent, accuracy as
    a share), its difference from fp32 in points, the format rate and tokens per answer."""
    config = RunConfig.load(Path(run_dir) / "config.yaml")
    _, name, _ = SCORES[config.module]
    return {
        file: {
            name: f"{row['score']:+.1f}" if config.module == "mpc" else f"{row['score']:.1%}",
            "vs fp32 (points)": format_delta(row["delta"], row["delta_se"]),
            "format kept": f"{row['format_rate']:.1%}",
            "tokens/answer": f"{row['tokens_per_answer']:.1f}",
        }
        for file, row in deployed(run_dir, names).items()
    }


def format_fidelity_table(run_dir: str | Path, names: list[str]) -> str:
    """A Markdown table of :func:`fidelity_columns`, a row per file."""
    cells = fidelity_columns(run_dir, names)
    columns = list(next(iter(cells.values())))
    lines = ["| file | " + " | ".join(columns) + " |", "|---|" + "---:|" * len(columns)]
    lines += [f"| {file} | " + " | ".join(row.values()) + " |" for file, row in cells.items()]
    return "\n".join(lines)
