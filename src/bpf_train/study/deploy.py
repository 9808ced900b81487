"""The deployment table of the study's trained models (the paper's Table 1) and their GGUF exports."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from bpf_train.run import RESULTS, _versions
from bpf_train.study.arms import ready
from bpf_train.study.results import write
from bpf_train.study.settings import QUANT, Study, cascade_recipe


def gguf(study: Study, run_dir: Path, align_mlp: int, threads: int) -> Path:
    """The run's final model exported to Q5_K_M (kept in ``<work>/gguf``; written once)."""
    from bpf_train.deploy import ExportConfig, export_once
    from bpf_train.run import final_model

    output = study.work / "gguf" / f"{run_dir.name}-{QUANT}-align{align_mlp}.gguf"
    model = str(final_model(run_dir))
    return export_once(
        ExportConfig(model=model, output=str(output), quant=QUANT, align_mlp=align_mlp, threads=threads)
    )


def deploy_result(study: Study, module: str, seed: int) -> Path:
    return study.results / f"{study.tag}deploy-{module}-s{seed}.json"


def run_deploy(study: Study, module: str, seed: int, args) -> Path | None:
    """The deployment table of one module's trained models (dense and ``bpf-sft-rl`` at every ratio)."""
    from bpf_train.deploy import bench_models

    out = deploy_result(study, module, seed)
    if out.is_file():
        print(f"{out.name}: done")
        return out
    arms_ = [(cascade_recipe(r), r) for r in (0.0, *args.ratios)]
    runs = {(recipe, r): study.folder(module, recipe, r, seed) for recipe, r in arms_}
    if not ready(study, f"deploy {module} seed {seed}", [(module, *arm, seed) for arm in arms_]):
        return None
    load, started = [os.getloadavg()[0]], time.perf_counter()
    rows, files = [], []
    for (recipe, ratio), folder in runs.items():
        for align in args.align_mlp:
            files.append(gguf(study, folder, align, args.threads))
            trained = json.loads((folder / RESULTS).read_text())
            rows.append({"recipe": recipe, "target": ratio, "align_mlp": align, "run": folder.name,
                         "params": trained["params"]})  # fmt: skip
    export_seconds = time.perf_counter() - started
    started = time.perf_counter()
    measured = bench_models(
        files, n_prompt=args.n_prompt, n_gen=args.n_gen, repetitions=args.repetitions, threads=args.threads
    )
    for row, result in zip(rows, measured, strict=True):
        row.update(dataclasses.asdict(result))
    load.append(os.getloadavg()[0])
    summary = {
        "kind": "deploy", "module": module, "seed": seed, "model": study.model, "quant": QUANT,
        "settings": {"n_prompt": args.n_prompt, "n_gen": args.n_gen, "repetitions": args.repetitions,
                     "threads": args.threads},
        "rows": rows, "seconds": {"export": export_seconds, "bench": time.perf_counter() - started},
        "load_average": load, "command": " ".join(sys.argv), "versions": _versions(),
    }  # fmt: skip
    write(out, summary)
    return out
