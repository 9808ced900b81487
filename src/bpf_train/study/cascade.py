"""The study's cascade: trained decision -> MPC pairs scored end to end and timed side by side on llama.cpp."""

from __future__ import annotations

import json
import os
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from bpf_train.config import RunConfig
from bpf_train.run import RESULTS, _versions
from bpf_train.study.arms import holds_models, ready
from bpf_train.study.deploy import gguf
from bpf_train.study.results import without_lists, write
from bpf_train.study.settings import QUANT, Study, cascade_recipe


def pair_label(decision: float, mpc: float) -> str:
    return f"{decision:.0%}/{mpc:.0%}"


def cascade_result(study: Study, decision: float, mpc: float, seed: int) -> Path:
    return study.results / f"{study.tag}cascade-d{decision:g}-m{mpc:g}-s{seed}.json"


def run_pair(study: Study, decision: float, mpc: float, seed: int, args) -> Path | None:
    """One cascade pair's end-to-end AvgImprove (transformers, greedy) and both GGUF exports; its latency is
    left to :func:`time_pairs`. None if a run it needs is not finished."""
    from transformers import AutoTokenizer

    from bpf_train.evaluate import evaluate_mpc
    from bpf_train.run import final_model
    from bpf_train.stages import load_model

    out = cascade_result(study, decision, mpc, seed)
    if out.is_file():
        print(f"{out.name}: done")
        return out
    runs = pair_runs(study, decision, mpc, seed)
    if not ready(study, f"cascade {pair_label(decision, mpc)} seed {seed}", pair_arms(decision, mpc, seed)):
        return None
    configs = {m: RunConfig.load(folder / "config.yaml") for m, folder in runs.items()}
    trained = {m: json.loads((folder / RESULTS).read_text()) for m, folder in runs.items()}
    seconds, load = {}, [os.getloadavg()[0]]

    started = time.perf_counter()
    models = {m: load_model(final_model(folder), configs[m]) for m, folder in runs.items()}
    tokenizer = AutoTokenizer.from_pretrained(final_model(runs["mpc"]))
    evaluation = evaluate_mpc(
        models["mpc"], tokenizer, configs["mpc"], models["decision"], configs["decision"]
    )
    seconds["eval"] = time.perf_counter() - started

    started = time.perf_counter()
    for folder in runs.values():
        gguf(study, folder, args.align_mlp, args.threads)
    seconds["export"] = time.perf_counter() - started
    load.append(os.getloadavg()[0])
    summary = {
        "kind": "cascade", "decision_target": decision, "mpc_target": mpc, "seed": seed, "model": study.model,
        "runs": {m: folder.name for m, folder in runs.items()},
        "params": {m: trained[m]["params"] for m in runs},
        "alone": {"mpc_avg_improve": trained["mpc"]["eval"]["avg_improve"],
                  "decision_accuracy": trained["decision"]["eval"]["accuracy"]},
        "eval": without_lists(evaluation), "latency": None,
        "seconds": seconds, "load_average": load, "command": " ".join(sys.argv),
        "versions": _versions(),
    }  # fmt: skip
    write(out, summary)
    return out


def pair_arms(decision: float, mpc: float, seed: int) -> list[tuple[str, str, float, int]]:
    """The arms (module, recipe, ratio, seed) a cascade pair reads: decision first."""
    return [(m, cascade_recipe(r), r, seed) for m, r in (("decision", decision), ("mpc", mpc))]


def pair_runs(study: Study, decision: float, mpc: float, seed: int) -> dict[str, Path]:
    """The run folders a cascade pair reads, by module."""
    return {arm[0]: study.folder(*arm) for arm in pair_arms(decision, mpc, seed)}


def time_pairs(study: Study, seed: int, args) -> None:
    """Times, side by side in one llama.cpp run (:func:`bpf_train.deploy.run_cascades`), every cascade pair of
    ``seed`` whose results are in and whose run folders hold their models, and writes each pair's latency
    with the pairs it was timed with (``timed_with``); skipped where those pairs were timed together already.
    Pairs whose models are gone keep their latency."""
    from bpf_train.deploy import CascadePair, LlamaCppRunner, cascade_rows, evaluation_cases, run_cascades

    pairs = {}
    for path in sorted(study.results.glob(f"{study.tag}cascade-d*-m*-s{seed}.json")):
        content = json.loads(path.read_text())
        d, m = content["decision_target"], content["mpc_target"]
        if all(holds_models(study.folder(*arm), arm[1]) for arm in pair_arms(d, m, seed)):
            pairs[pair_label(d, m)] = (path, content, pair_runs(study, d, m, seed))
    labels = list(pairs)
    if not labels:
        print(f"seed {seed}: no finished cascade pair whose models {study.work} holds: nothing to time")
        return
    if all((c["latency"] or {}).get("timed_with") == labels for _, c, _ in pairs.values()):
        print(f"seed {seed}: latency of {', '.join(labels)} timed together: done")
        return
    print(f"seed {seed}: timing {', '.join(labels)} side by side on llama.cpp", flush=True)
    _, _, first_runs = pairs[labels[0]]
    configs = {m: RunConfig.load(folder / "config.yaml") for m, folder in first_runs.items()}
    cases = evaluation_cases(configs["mpc"], configs["decision"], args.latency_cases)
    files = {label: [gguf(study, f, args.align_mlp, args.threads) for f in runs.values()]
             for label, (_, _, runs) in pairs.items()}  # fmt: skip
    load, started = [os.getloadavg()[0]], time.perf_counter()
    with ExitStack() as stack:
        runners = {f: stack.enter_context(LlamaCppRunner(f, n_ctx=args.n_ctx, threads=args.threads))
                   for f in dict.fromkeys(f for both in files.values() for f in both)}  # fmt: skip
        done = run_cascades(
            {label: CascadePair(runners[d], runners[m], cases) for label, (d, m) in files.items()},
            decision_max_tokens=configs["decision"].completion_tokens,
            mpc_max_tokens=configs["mpc"].completion_tokens,
        )  # fmt: skip
    run_seconds = time.perf_counter() - started
    load.append(os.getloadavg()[0])
    for label, (path, content, _) in pairs.items():
        means, rows = cascade_rows(done[label])
        content["latency"] = {
            **means,
            "quant": QUANT, "align_mlp": args.align_mlp, "threads": args.threads, "timed_with": labels,
            "run_seconds": run_seconds, "load_average": load, "command": " ".join(sys.argv), "cases": rows,
        }  # fmt: skip
        content["seconds"]["latency"] = float(sum(row["seconds"] for row in rows))
        write(path, content)
    print(f"seed {seed}: {len(labels)} pairs timed in {run_seconds:.0f} s", flush=True)
