"""A fast cascade: one command through decision -> MPC on llama.cpp, end to end, with the deployed scores.

    python benchmarks/fast_cascade.py \\
        --pair reasoned runs/study/decision-dense-0-s0 runs/study/mpc-dense-0-s0 \\
        --pair bare runs/study-bare/decision-dense-0-s0 runs/study-bare/mpc-dense-0-s0

Each ``--pair LABEL DECISION_RUN MPC_RUN`` is a trained decision module and a trained MPC module; the first pair
is the baseline (the study's dense pair, whose modules answer with their reasoning). Both runs of a pair are
exported at ``--quant`` (the study's Q5_K_M by default) into ``--gguf``, once. Then, by ``--parts``:

- ``fp32``: the cascade's end-to-end AvgImprove in transformers (greedy), as ``bpf-train eval MPC_RUN
  --decision-run DECISION_RUN`` computes it;
- ``scores``: the same, deployed: both exports on llama.cpp (one thread, its default F16 KV cache, as
  ``bpf-train eval --gguf``), the decision answers fed to the MPC stage on the MPC run's evaluation episodes;
  and the decision export's accuracy on the decision run's held-out cases (the study's 200);
- ``latency``: ``--cases`` commands (the first evaluation episode of each, as the study times the cascade),
  every pair twice, from a cold KV cache and with llama.cpp's prompt cache (``reuse_prefix``: the KV cache of
  the prefix a prompt shares with its runner's previous call), side by side in one run
  (:func:`bpf_train.deploy.run_cascades`), each of the 2 x pairs variants with runners of its own.

Every part writes its own file under ``benchmarks/results/deployment/fast-cascade/`` (the deployed parts in
``<quant>/``; so parts can run in separate processes) and is skipped when that file exists (``--redo`` recomputes); the report (always
last) writes the tables of whatever is there into docs/deployment.md, block ``fast-cascade:<quant>``. Targets (issue 43): the fastest variant at
most half of the baseline's cold latency, with the deployed decision accuracy and AvgImprove each within 2
points of the baseline's (a score above the baseline's counts as kept).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from bpf_train.config import RunConfig
from bpf_train.pages import write_block

RESULTS = Path("benchmarks/results/deployment/fast-cascade")
PAGE = Path("docs/deployment.md")
BLOCK = "fast-cascade"
PARTS = ("fp32", "scores", "latency")
LATENCY_TARGET = 0.5
"""The fastest variant's latency at most this share of the baseline's cold latency."""
SCORE_TOLERANCE = 2.0
"""... with its deployed decision accuracy and AvgImprove no more than this many points below the baseline's."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--pair", nargs=3, action="append", required=True, metavar=("LABEL", "DECISION_RUN", "MPC_RUN"),
                        help="a decision run and an MPC run (repeat; the first is the baseline)")  # fmt: skip
    parser.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="what to compute")
    parser.add_argument("--quant", default="Q5_K_M", help="llama.cpp quantization of both stages' exports")
    parser.add_argument("--threads", type=int, default=1, help="llama.cpp threads (the study times with 1)")
    parser.add_argument("--cases", type=int, default=20, help="commands timed per variant")
    parser.add_argument("--n-ctx", type=int, default=4096, help="llama.cpp context of each stage's runner")
    parser.add_argument("--gguf", type=Path, default=Path("runs/fast-cascade"), help="folder of the exports")
    parser.add_argument(
        "--results",
        type=Path,
        default=RESULTS,
        help="folder of the result files: fp32 ones there, the others in <quant>/",
    )
    parser.add_argument("--page", type=Path, default=PAGE, help="docs page the tables are written into")
    parser.add_argument("--redo", action="store_true", help="recompute parts whose result files exist")
    return parser


class Pair:
    """A labelled (decision run, MPC run) pair and its exports."""

    def __init__(self, label: str, decision: str, mpc: str, args) -> None:
        self.label, self.runs = label, {"decision": Path(decision), "mpc": Path(mpc)}
        self.configs = {module: RunConfig.load(run / "config.yaml") for module, run in self.runs.items()}
        for module, config in self.configs.items():
            if config.module != module:
                raise ValueError(
                    f"--pair {label}: {self.runs[module]} trains the {config.module} module, not {module}"
                )
        self.quant, self.threads, self.args = args.quant, args.threads, args
        self.files: dict[str, Path] = {}

    def export(self) -> None:
        """Both runs' final models at the pair's quant (written once)."""
        from bpf_train.deploy import ExportConfig, export_once
        from bpf_train.run import final_model

        for module, run in self.runs.items():
            output = self.args.gguf / f"{run.parent.name}-{run.name}-{self.quant}.gguf"
            config = ExportConfig(
                model=str(final_model(run)), output=str(output), quant=self.quant, threads=self.threads
            )
            self.files[module] = export_once(config)

    @functools.cached_property
    def tokenizer(self):
        from transformers import AutoTokenizer

        from bpf_train.run import final_model

        return AutoTokenizer.from_pretrained(final_model(self.runs["mpc"]))

    def answerer(self, module: str):
        from bpf_train.deploy.fidelity import llama_answerer

        return llama_answerer(
            self.files[module], self.tokenizer, self.configs[module].completion_tokens, self.threads
        )

    def result(self, part: str) -> Path:
        """A part's result file: the fp32 evaluation's in the results folder, a deployed part's in its quant's."""
        folder = self.args.results if part == "fp32" else self.args.results / self.quant
        return folder / f"{part}-{self.label}.json"


def _write(path: Path, content: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    content = {**content, "command": " ".join(sys.argv), "load_average": os.getloadavg()[0]}
    path.write_text(json.dumps(content, indent=1, default=str) + "\n")
    print(f"wrote {path}", flush=True)


def fp32(pair: Pair) -> None:
    """The cascade's end-to-end AvgImprove in transformers."""
    from bpf_train.evaluate import evaluate_mpc
    from bpf_train.run import final_model
    from bpf_train.stages import load_model

    config = pair.configs["mpc"]
    started = time.perf_counter()
    models = {module: load_model(final_model(run), pair.configs[module]) for module, run in pair.runs.items()}
    result = evaluate_mpc(
        models["mpc"], pair.tokenizer, config, models["decision"], pair.configs["decision"]
    )
    _write(pair.result("fp32"), {"label": pair.label, "runs": pair.runs, "cascade": result,
                                 "seconds": time.perf_counter() - started})  # fmt: skip


def scores(pair: Pair) -> None:
    """The deployed cascade's AvgImprove and the deployed decision module's accuracy, beside each module's own
    fp32 evaluation (its run's) and its styles."""
    from bpf_train.evaluate import score_decision, score_mpc

    started = time.perf_counter()
    cascade = score_mpc(
        pair.configs["mpc"], pair.answerer("mpc"), pair.answerer("decision"), pair.configs["decision"]
    )
    decision = score_decision(pair.configs["decision"], pair.answerer("decision"))
    alone = {}
    for module, run in pair.runs.items():
        trained = json.loads((run / "results.json").read_text())["eval"]
        config = pair.configs[module]
        alone[module] = {"answer_style": config.answer_style, "prompt_style": config.prompt_style,
                         **{k: v for k, v in trained.items() if not isinstance(v, list)}}  # fmt: skip
    _write(pair.result("scores"), {
        "label": pair.label, "runs": pair.runs, "files": pair.files, "quant": pair.quant, "threads": pair.threads,
        "alone": alone, "cascade": cascade, "decision": decision, "seconds": time.perf_counter() - started,
    })  # fmt: skip


def latency(pairs: list[Pair], args) -> None:
    """Every pair cold and with the prompt cache, side by side."""
    from bpf_train.deploy import CascadePair, LlamaCppRunner, cascade_rows, evaluation_cases, run_cascades

    def cases(pair: Pair):
        return evaluation_cases(pair.configs["mpc"], pair.configs["decision"], args.cases)

    variants = {
        (pair, reuse): pair.label + (" + prompt cache" if reuse else "")
        for pair in pairs
        for reuse in (False, True)
    }
    started, load = time.perf_counter(), os.getloadavg()[0]
    with ExitStack() as stack:

        def runner(path: Path) -> LlamaCppRunner:
            return stack.enter_context(LlamaCppRunner(path, n_ctx=args.n_ctx, threads=args.threads))

        setups = {name: CascadePair(runner(pair.files["decision"]), runner(pair.files["mpc"]), cases(pair), reuse)
                  for (pair, reuse), name in variants.items()}  # fmt: skip
        print(f"timing {', '.join(setups)} side by side, {args.cases} commands each", flush=True)
        done = run_cascades(
            setups,
            decision_max_tokens=max(p.configs["decision"].completion_tokens for p in pairs),
            mpc_max_tokens=max(p.configs["mpc"].completion_tokens for p in pairs),
        )
    timed = {}
    for (pair, reuse), name in variants.items():
        means, rows = cascade_rows(done[name])
        timed[name] = {"pair": pair.label, "reuse_prefix": reuse, "files": pair.files, **means, "cases": rows}
    _write(args.results / args.quant / "latency.json", {
        "quant": args.quant, "threads": args.threads, "n_ctx": args.n_ctx, "timed_with": list(timed),
        "run_seconds": time.perf_counter() - started, "load_average_start": load, "variants": timed,
    })  # fmt: skip


def report(pairs: list[Pair], args) -> str:
    """The latency and score tables of the result files there are, and the targets' verdict."""
    from bpf_train.deploy.fidelity import paired_se

    def load(path: Path) -> dict | None:
        return json.loads(path.read_text()) if path.is_file() else None

    base = pairs[0]
    got = {p.label: {part: load(p.result(part)) for part in ("fp32", "scores")} for p in pairs}
    timing = load(args.results / args.quant / "latency.json")
    command = " ".join(["python benchmarks/fast_cascade.py", *(f"--pair {p.label} {p.runs['decision']} {p.runs['mpc']}" for p in pairs),
                        f"--quant {args.quant}", f"--threads {args.threads}", f"--cases {args.cases}"])  # fmt: skip
    lines = [f"`{command}`", ""]
    if timing:
        variants = timing["variants"]
        cold = variants[base.label]["seconds"]
        lines += [
            f"Latency per command ({len(variants[base.label]['cases'])} evaluation commands, {timing['quant']}, llama.cpp {timing['threads']} "
            f"thread(s), every variant side by side in one run of {timing['run_seconds'] / 60:.0f} min):", "",
            "| variant | decision prompt (reused) | decision tokens | decision s | MPC prompt (reused) | MPC tokens "
            "| MPC s | total s | of baseline |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]  # fmt: skip
        for name, v in variants.items():
            lines.append(
                f"| {name} | {v['decision_prompt_tokens']:.0f} ({v['decision_reused_tokens']:.0f}) "
                f"| {v['decision_tokens']:.1f} | {v['decision_seconds']:.2f} | {v['mpc_prompt_tokens']:.0f} "
                f"({v['mpc_reused_tokens']:.0f}) | {v['mpc_tokens']:.1f} | {v['mpc_seconds']:.2f} "
                f"| {v['seconds']:.2f} | {v['seconds'] / cold:.2f} |"
            )
        lines.append("")
    scored = {label: parts["scores"] for label, parts in got.items() if parts["scores"]}
    if scored:
        lines += [
            "Each module alone (fp32, transformers: its run's own evaluation):", "",
            "| pair | decision answers, prompt | accuracy | tokens/answer | MPC answers, prompt | AvgImprove "
            "| tokens/answer |",
            "|---|---|---:|---:|---|---:|---:|",
        ]  # fmt: skip
        for label, s in scored.items():
            d, m = s["alone"]["decision"], s["alone"]["mpc"]
            lines.append(
                f"| {label} | {d['answer_style']}, {d['prompt_style']} | {100 * d['accuracy']:.1f}% "
                f"| {d['tokens_per_answer']:.1f} | {m['answer_style']}, {m['prompt_style']} "
                f"| {m['avg_improve']:+.1f} ± {m['avg_improve_se']:.1f} | {m['tokens_per_answer']:.1f} |"
            )
        lines.append("")
        lines += [
            "Scores (deployed: both stages' exports on llama.cpp; fp32: transformers; decision accuracy on the "
            "decision run's held-out cases; differences paired by episode or case):", "",
            "| pair | decision accuracy fp32 | deployed | vs baseline | cascade AvgImprove fp32 | deployed "
            "| vs baseline | MPC parse (deployed) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]  # fmt: skip
        reference = scored.get(base.label)
        for label, s in scored.items():
            fp32_cascade = got[label]["fp32"]
            delta = {"decision": "", "mpc": ""}
            if reference and label != base.label:
                delta["decision"] = (f"{100 * (s['decision']['accuracy'] - reference['decision']['accuracy']):+.1f} "
                                     f"± {paired_se('decision', reference['decision'], s['decision']):.1f}")  # fmt: skip
                delta["mpc"] = (f"{s['cascade']['avg_improve'] - reference['cascade']['avg_improve']:+.1f} "
                                f"± {paired_se('mpc', reference['cascade'], s['cascade']):.1f}")  # fmt: skip
            lines.append(
                f"| {label} | {100 * s['alone']['decision']['accuracy']:.1f}% | {100 * s['decision']['accuracy']:.1f}% "
                f"| {delta['decision']} | "
                + (f"{fp32_cascade['cascade']['avg_improve']:+.1f}" if fp32_cascade else "n/a")
                + f" | {s['cascade']['avg_improve']:+.1f} ± {s['cascade']['avg_improve_se']:.1f} | {delta['mpc']} "
                f"| {100 * s['cascade']['parse_rate']:.1f}% |"
            )
        lines.append("")
    if timing and base.label in scored:
        lines.append(verdict(timing["variants"], scored, base.label))
    return "\n".join(lines)


def verdict(variants: dict, scored: dict, baseline: str) -> str:
    """The fastest variant whose pair keeps both deployed scores no more than the tolerance below the baseline's,
    against the target."""
    ref, cold = scored[baseline], variants[baseline]["seconds"]

    def keeps(label: str) -> bool:
        s = scored.get(label)
        return s is not None and all((
            100 * (s["decision"]["accuracy"] - ref["decision"]["accuracy"]) >= -SCORE_TOLERANCE,
            s["cascade"]["avg_improve"] - ref["cascade"]["avg_improve"] >= -SCORE_TOLERANCE,
        ))  # fmt: skip

    kept = {name: v for name, v in variants.items() if keeps(v["pair"])}
    if not kept:
        return f"No variant keeps both deployed scores at most {SCORE_TOLERANCE:g} points below {baseline}'s."
    name, v = min(kept.items(), key=lambda item: item[1]["seconds"])
    share = v["seconds"] / cold
    met = "met" if share <= LATENCY_TARGET else "not met"
    return (f"Fastest variant at most {SCORE_TOLERANCE:g} points below the baseline on both scores: **{name}**, "
            f"{v['seconds']:.2f} s per command against {cold:.2f} s, {share:.2f} of the baseline "
            f"(target <= {LATENCY_TARGET}: {met}).")  # fmt: skip


def main() -> None:
    args = _parser().parse_args()
    pairs = [Pair(*spec, args) for spec in args.pair]
    if len({p.label for p in pairs}) < len(pairs):
        raise SystemExit("--pair labels must differ")
    for pair in pairs:
        pair.export()
    for part in args.parts:
        if part == "latency":
            if args.redo or not (args.results / args.quant / "latency.json").is_file():
                latency(pairs, args)
            continue
        for pair in pairs:
            if args.redo or not pair.result(part).is_file():
                print(f"{part}: {pair.label}", flush=True)
                (fp32 if part == "fp32" else scores)(pair)
    markdown = report(pairs, args)
    print(markdown)
    write_block(args.page, f"{BLOCK}:{args.quant}", markdown)


if __name__ == "__main__":
    main()
