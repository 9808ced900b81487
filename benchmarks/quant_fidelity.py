"""Do a trained controller's llama.cpp exports answer what the trained model answers?

    python benchmarks/quant_fidelity.py runs/study/mpc-dense-0-s0 runs/study/mpc-bpf-sft-rl-0.1-s0
    python benchmarks/quant_fidelity.py RUN --quants F32 Q8_0 Q6_K Q5_K_M --align-mlp 0 256 --cases 20

For each run folder (a ``bpf-train`` run of the MPC or decision module): the final model's greedy answers in
transformers (fp32) to ``--cases`` evaluation prompts (MPC: one per evaluation command, the first episode of
each, as the study's cascade latency; decision: the first held-out decision cases), then each export's greedy
answers on llama.cpp (its chat template, one thread). Per export it prints how many answers are the
transformers answer, how many keep the format the evaluation scores (MPC: a parameter dict that parses;
decision: one reasoning and one answer block) and the mean generated tokens. The study scores the trained
models in transformers and times their Q5_K_M exports; this says how far the timed models answer alike.

Exports are written once under ``--gguf`` and reused; each run's answers go to
``--results/<run>.json`` with the command and versions.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bpf_train.config import RunConfig
from bpf_train.deploy import ExportConfig, LlamaCppRunner, export_once
from bpf_train.evaluate import decision_cases, evaluation_prompts, generate
from bpf_train.run import _versions, final_model, load_final
from racellm_env.parsing import check_format, parse_params

KEPT = {
    "mpc": ("parameter dict parses", lambda text: parse_params(text).found),
    "decision": ("format kept", lambda text: check_format(text) is None),
}
"""Per module: what the evaluation needs of an answer, in words and as a test."""


def prompts_of(config: RunConfig, n: int) -> list[str]:
    """The first ``n`` evaluation prompts of the run's module (MPC: one per evaluation command)."""
    if config.module == "mpc":
        return [case.mpc for case in evaluation_prompts(config)[:: config.eval_episodes][:n]]
    return [prompt for prompt, _ in decision_cases(config, n)]


def fidelity(run: Path, quants: list[str], aligns: list[int], n: int, gguf_dir: Path) -> dict:
    """Answers of ``run``'s final model in transformers and on every export, with their summary rows."""
    config, model, tokenizer = load_final(run)
    prompts = prompts_of(config, n)
    reference = generate(model, tokenizer, prompts, config.completion_tokens)
    del model
    model_dir = final_model(run)
    answers = {"transformers fp32": reference}
    for quant in quants:
        for align in aligns:
            output = gguf_dir / f"{run.name}-{quant}-align{align}.gguf"
            path = export_once(
                ExportConfig(
                    model=str(model_dir), output=str(output), quant=quant, align_mlp=align, threads=1
                )
            )
            with LlamaCppRunner(path, n_ctx=4096, threads=1) as runner:
                done = [runner.chat(prompt, config.completion_tokens) for prompt in prompts]
            answers[f"{quant} align {align}"] = [(c.text, c.generated_tokens) for c in done]
    _, kept = KEPT[config.module]
    rows = [
        {"export": name, "same": sum(t.strip() == r.strip() for (t, _), (r, _) in zip(got, reference, strict=True)),
         "kept": sum(kept(t) for t, _ in got), "tokens": float(np.mean([k for _, k in got]))}
        for name, got in answers.items()
    ]  # fmt: skip
    return {"run": run.name, "module": config.module, "cases": n, "rows": rows,
            "answers": {name: [t for t, _ in got] for name, got in answers.items()}}  # fmt: skip


def table(results: list[dict]) -> str:
    lines = ["| run | export | answers as in transformers | what the evaluation needs | tokens |",
             "|---|---|---|---|---|"]  # fmt: skip
    for result in results:
        what, _ = KEPT[result["module"]]
        n = result["cases"]
        lines += [f"| {result['run']} | {row['export']} | {row['same']}/{n} | {row['kept']}/{n} {what} | "
                  f"{row['tokens']:.0f} |" for row in result["rows"]]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="bpf-train run folders (with config.yaml)")
    parser.add_argument("--quants", nargs="+", default=["F32", "Q8_0", "Q5_K_M"], help="exports to compare")
    parser.add_argument("--align-mlp", type=int, nargs="+", default=[0], help="export MLP padding (0: none)")
    parser.add_argument("--cases", type=int, default=20, help="evaluation prompts per run")
    parser.add_argument("--gguf", type=Path, default=Path("runs/fidelity"), help="where the exports are kept")
    parser.add_argument("--results", type=Path, default=Path(__file__).parent / "results" / "quant-fidelity")
    args = parser.parse_args(argv)
    for run in args.runs:
        if not (run / "config.yaml").is_file():
            parser.error(f"{run}: not a bpf-train run folder (no config.yaml)")
    args.gguf.mkdir(parents=True, exist_ok=True)
    args.results.mkdir(parents=True, exist_ok=True)
    results = []
    for run in args.runs:
        result = fidelity(run, args.quants, args.align_mlp, args.cases, args.gguf)
        result |= {"command": " ".join(sys.argv), "versions": _versions()}
        (args.results / f"{run.name}.json").write_text(json.dumps(result, indent=1) + "\n")
        results.append(result)
        print(table([result]), flush=True)
    print(table(results))


if __name__ == "__main__":
    main()
