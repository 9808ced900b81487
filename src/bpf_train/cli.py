"""``bpf-train``: train, evaluate, plot, export and benchmark embodied LLM controllers pruned with BPF.

    bpf-train run --preset cpu-quick --recipe bpf-sft-rl --target 0.3   # the whole pipeline
    bpf-train sft ... / bpf-train rl ...                                # stop after SFT / after RL
    bpf-train eval runs/<name> [--decision-run runs/<decision>]         # AvgImprove (and the cascade)
    bpf-train eval runs/<name> --gguf model.gguf                        # the same, of an export on llama.cpp
    bpf-train plot runs/* --out pareto.png                              # Pareto figure + reward curves
    bpf-train export runs/<name> [--quant Q8_0]                         # GGUF for llama.cpp
    bpf-train bench a.gguf b.gguf [--run runs/<name>]                   # tok/s, memory (and the score)

Every flag of run/sft/rl is a field of :class:`bpf_train.config.RunConfig` (and a YAML key of --config).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bpf_train.config import add_arguments, add_dataclass_arguments, resolve
from bpf_train.deploy.llama import MissingExtraError


def _training_parser(sub, name: str, help_text: str) -> None:
    parser = sub.add_parser(name, help=help_text, description=help_text)
    parser.add_argument("--config", dest="config_file", metavar="YAML", help="YAML file of RunConfig keys.")
    add_arguments(parser)


def _parser() -> argparse.ArgumentParser:
    from bpf_train.deploy.config import BenchConfig, ExportConfig

    parser = argparse.ArgumentParser(
        prog="bpf-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _training_parser(sub, "run", "Data, SFT, RL with the recipe's pruning events, evaluation.")
    _training_parser(sub, "sft", "Run (or resume) the SFT stage only.")
    _training_parser(sub, "rl", "Run (or resume) SFT if needed, then the RL stage(s); no evaluation.")
    evaluate = sub.add_parser("eval", help="Evaluate a run's final model and update its results.json.")
    evaluate.add_argument("run_dir", type=Path)
    evaluate.add_argument(
        "--decision-run", type=Path, help="A decision run whose model feeds the MPC run (the cascade)."
    )
    evaluate.add_argument(
        "--gguf", type=Path, nargs="+", metavar="FILE",
        help="Evaluate these GGUF exports of the run on llama.cpp instead (the same episodes or cases); each "
        "result goes to results.json's eval_gguf under its file name, the fp32 eval stays as it is.",
    )  # fmt: skip
    evaluate.add_argument("--threads", type=int, default=1, help="llama.cpp threads of --gguf evaluations.")
    evaluate.add_argument(
        "--exact-kv", action="store_true",
        help="Keep llama.cpp's KV cache in F32 instead of its default F16 (--gguf); the result is kept under "
        "'<file name>@f32-kv', beside the default one.",
    )  # fmt: skip
    plot = sub.add_parser(
        "plot", help="Pareto figure of runs (parameters vs AvgImprove) and their reward curves."
    )
    plot.add_argument("run_dirs", type=Path, nargs="+")
    plot.add_argument("--out", type=Path, default=Path("pareto.png"))
    export = sub.add_parser("export", help="Export a run's final model (or any model) to GGUF.")
    export.add_argument("source", help="A run folder, or a model spec (embedded:..., HF folder, hub id).")
    add_dataclass_arguments(export, ExportConfig, skip=("model",))
    export.add_argument(
        "--eval", action="store_true",
        help="Then evaluate the written file as bpf-train eval RUN --gguf does (a run folder's export only).",
    )  # fmt: skip
    bench = sub.add_parser(
        "bench", help="llama.cpp benchmark of GGUF files: size, memory, prefill and decode tok/s."
    )
    bench.add_argument("models", nargs="+", help="GGUF files; the first is the baseline of the ratios.")
    add_dataclass_arguments(bench, BenchConfig, skip=("models",))
    bench.add_argument(
        "--run", type=Path,
        help="The run these files export: its deployed score beside the speeds (files not yet evaluated are "
        "evaluated first, as bpf-train eval RUN --gguf does).",
    )  # fmt: skip
    return parser


def _evaluate(run_dir: Path, decision_run: Path | None) -> None:
    from bpf_train.evaluate import evaluate_decision, evaluate_mpc
    from bpf_train.progress import console
    from bpf_train.run import load_final

    config, model, tokenizer = load_final(run_dir)
    if config.module == "decision":
        result = evaluate_decision(model, tokenizer, config)
        key = "eval"
    else:
        decision_config, decision, _ = load_final(decision_run) if decision_run else (None, None, None)
        result = evaluate_mpc(
            model, tokenizer, config, decision_model=decision, decision_config=decision_config
        )
        key = "eval_cascade" if decision_run else "eval"
    results_path = run_dir / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    results[key] = result
    results_path.write_text(json.dumps(results, indent=1, default=str))
    shown = {k: v for k, v in result.items() if not isinstance(v, list)}
    console.print_json(json.dumps(shown, default=str))


def _evaluate_gguf(run_dir: Path, files: list[Path], threads: int, exact_kv: bool = False) -> None:
    """Evaluate each GGUF export of the run on llama.cpp, keep it in results.json and print the table."""
    from bpf_train.deploy.fidelity import evaluate_gguf, format_fidelity_table, record, result_name

    for path in files:
        record(run_dir, evaluate_gguf(run_dir, path, threads=threads, exact_kv=exact_kv))
    print(format_fidelity_table(run_dir, [result_name(path, exact_kv) for path in files]))


def _deployed_columns(run_dir: Path, models: list[str]) -> dict[str, dict[str, str]]:
    """The run's deployed score of each file, by file name (files not yet evaluated are evaluated first)."""
    from bpf_train.deploy.fidelity import deployed_results, evaluate_gguf, fidelity_columns, record

    known = deployed_results(run_dir)
    for model in models:
        if Path(model).name not in known:
            record(run_dir, evaluate_gguf(run_dir, model, threads=1))
    return fidelity_columns(run_dir, [Path(model).name for model in models])


def _task_imatrix(source: Path, is_run: bool, output: Path) -> Path:
    """The importance matrix of a run's final model on its own training prompts, beside ``output``."""
    from bpf_train.deploy.config import TASK_IMATRIX
    from bpf_train.deploy.imatrix import task_imatrix

    if not is_run:
        raise ValueError(f"--imatrix {TASK_IMATRIX} needs a run folder (with config.yaml); {source} is not one")
    return task_imatrix(source, output.with_name(output.name + ".imatrix.gguf"))


def main(argv: list[str] | None = None) -> int:
    args = vars(_parser().parse_args(argv))
    command = args.pop("command")
    try:
        if command in ("run", "sft", "rl"):
            from accelerate import PartialState

            from bpf_train.run import run

            config_file, preset = args.pop("config_file", None), args.pop("preset", None)
            config = resolve(preset, config_file, args)
            run(
                config,
                until={"run": "eval", "sft": "sft", "rl": "recovery" if config.recipe == "ptp+r" else "rl"}[
                    command
                ],
            )
            # under `accelerate launch`: gloo's worker threads outliving the interpreter abort the process
            PartialState().destroy_process_group()
        elif command == "eval" and args["gguf"]:
            if args["decision_run"]:
                raise ValueError("--gguf evaluates one module's files; it takes no --decision-run")
            _evaluate_gguf(args["run_dir"], args["gguf"], args["threads"], args["exact_kv"])
        elif command == "eval":
            _evaluate(args["run_dir"], args["decision_run"])
        elif command == "plot":
            from bpf_train.plots import pareto, reward_curve

            results = [d / "results.json" for d in args["run_dirs"] if (d / "results.json").is_file()]
            if not results:
                raise FileNotFoundError("none of the given folders has a results.json (evaluate them first)")
            for folder in args["run_dirs"]:
                reward_curve(folder)
            print(pareto(results, args["out"]))
        elif command == "export":
            from bpf_train.deploy.commands import export_model
            from bpf_train.deploy.config import TASK_IMATRIX, ExportConfig
            from bpf_train.run import final_model

            source, evaluate = Path(args.pop("source")), args.pop("eval")
            is_run = (source / "config.yaml").is_file()
            if evaluate and not is_run:
                raise ValueError(f"--eval needs a run folder (with config.yaml) to evaluate on; {source} is not one")
            config = ExportConfig(model=str(final_model(source)) if is_run else str(source), **args)
            if config.imatrix == TASK_IMATRIX:
                config.imatrix = str(_task_imatrix(source, is_run, Path(config.output)))
            print(export_model(config).summary())
            if evaluate:
                _evaluate_gguf(source, [Path(config.output)], threads=1)
        elif command == "bench":
            from bpf_train.deploy.bench import format_bench_table
            from bpf_train.deploy.commands import bench
            from bpf_train.deploy.config import BenchConfig

            run_dir = args.pop("run")
            results = bench(BenchConfig(**args))
            print(format_bench_table(results, _deployed_columns(run_dir, args["models"]) if run_dir else None))
    except (ValueError, FileNotFoundError, TypeError, MissingExtraError) as error:
        print(f"bpf-train {command}: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
