"""Choose a run's deployed quantization by measurement: score, file size and decode speed of each export.

    python benchmarks/quant_choice.py runs/study/mpc-dense-0-s0
    python benchmarks/quant_choice.py RUN --quants Q8_0 Q6_K Q5_K_M F16 --align-mlp 0 256 --imatrix none task \
        --embedding-types default F16

For a run folder (a ``bpf-train`` run of the MPC or decision module), every combination of ``--quants``,
``--align-mlp``, ``--imatrix`` (``none``, or ``task``: the importance matrix of the run's final model on its
own training prompts and answers, :func:`bpf_train.deploy.imatrix.task_imatrix`) and ``--embedding-types``
(``default``: the quant type's own; or a GGML type for the token embedding and output matrix, ``bpf-train export
--embedding-type``) is exported once under
``--gguf`` and evaluated on llama.cpp on the run's own held-out evaluation (``bpf-train eval RUN --gguf``, kept
in the run's ``results.json``), beside the fp32 evaluation (computed first if the run has none). Exports whose
files are byte-identical (Q8_0 ignores the importance matrix; an MLP already aligned is not padded) are
evaluated and timed once; F16 and F32 round nothing, so they are exported once, unaligned, as they are. Decode speed: llama-bench style, all files side by side (``bpf_train.deploy.bench_models``).
The choice is the smallest file whose score stays within ``--tolerance`` points of fp32 (issue 43's target).

Writes ``--results/quant_choice-<study>-<run>.json`` (:func:`label`) (with the command and versions) and the tables of every
``quant_choice-*.json`` there into ``--page`` between its ``quant-choice`` markers.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import sys
from pathlib import Path

from bpf_train.cli import main as cli_main
from bpf_train.config import RunConfig
from bpf_train.deploy import ExportConfig, bench_models, export_once
from bpf_train.deploy.fidelity import SCORES, deployed, deployed_results, evaluate_gguf, format_delta, record
from bpf_train.deploy.imatrix import task_imatrix
from bpf_train.pages import write_block
from bpf_train.run import _versions, final_model

ROOT = Path(__file__).resolve().parent.parent
BLOCK = "quant-choice"
DEFAULT = "default"
UNROUNDED = ("F16", "F32")


def label(run: Path) -> str:
    """A run's name with its study's folder (``runs/study-rl/mpc-dense-0-s0`` -> ``study-rl-mpc-dense-0-s0``), so
    that the same arm of two studies keeps exports and a result file of its own."""
    return f"{run.resolve().parent.name}-{run.name}"


def export_all(run: Path, quants, aligns, imatrices, embeddings, gguf_dir: Path, prompts: int) -> list[dict]:
    """Every export of the grid (written once), with its file and the first export of an identical file;
    the importance matrix is computed on ``prompts`` training prompts."""
    model = str(final_model(run))
    matrix = gguf_dir / f"{label(run)}.imatrix.gguf"
    if "task" in imatrices and not matrix.is_file():
        task_imatrix(run, matrix, prompts)
    rows, by_digest = [], {}
    for quant in quants:
        rounds = quant.upper() not in UNROUNDED
        grid = itertools.product(aligns, imatrices, embeddings) if rounds else [(0, "none", DEFAULT)]
        for align, imatrix, embedding in grid:
            suffix = "" if embedding == DEFAULT else f"-emb{embedding}"
            output = gguf_dir / f"{label(run)}-{quant}-align{align}-{imatrix}{suffix}.gguf"
            config = ExportConfig(model=model, output=str(output), quant=quant, align_mlp=align, threads=1,
                                  imatrix=str(matrix) if imatrix == "task" else "",
                                  embedding_type="" if embedding == DEFAULT else embedding)  # fmt: skip
            path = export_once(config)
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            rows.append({"quant": quant, "align_mlp": align, "imatrix": imatrix, "embedding_type": embedding,
                         "file": path.name, "file_mib": path.stat().st_size / 2**20,
                         "same_as": by_digest.get(digest)})  # fmt: skip
            by_digest.setdefault(digest, path.name)
    return rows


def measure(run: Path, rows: list[dict], gguf_dir: Path, threads: int, repetitions: int) -> None:
    """Add each export's deployed score (against fp32) and decode speed to ``rows``."""
    unique = [row["file"] for row in rows if row["same_as"] is None]
    known = deployed_results(run)
    for name in unique:
        if name not in known:
            record(run, evaluate_gguf(run, gguf_dir / name, threads=threads))
    scores = deployed(run, unique)
    same = same_answers(run)
    speeds = bench_models([gguf_dir / name for name in unique], n_prompt=128, n_gen=64,
                          repetitions=repetitions, threads=threads)  # fmt: skip
    speed = {r.name: {"decode_tok_s": r.decode_tok_s, "decode_tok_cpu_s": r.decode_tok_cpu_s} for r in speeds}
    for row in rows:
        source = row["same_as"] or row["file"]
        row.update(scores[source], **speed[source], same_answers=same[source])


def same_answers(run: Path) -> dict[str, str]:
    """Per evaluated file: how many of its answers are the fp32 model's, as "n/N"."""
    results = json.loads((run / "results.json").read_text())
    key = "episodes" if "episodes" in results["eval"] else "cases"
    reference = [row["answer"] for row in results["eval"][key]]
    return {
        name: f"{sum(r['answer'] == a for r, a in zip(result[key], reference, strict=True))}/{len(reference)}"
        for name, result in deployed_results(run).items()
    }


def choose(rows: list[dict], tolerance: float, fp32_format_rate: float) -> dict | None:
    """The smallest export whose score is within ``tolerance`` points of fp32 (None if none is, or if no fp32
    answer keeps the format: then every export scores the floor and there is nothing to keep)."""
    if fp32_format_rate == 0:
        return None
    kept = [r for r in rows if r["delta"] is not None and abs(r["delta"]) <= tolerance]
    return min(kept, key=lambda r: (r["file_mib"], -r["delta"]), default=None)


def table(result: dict) -> str:
    """Markdown: one row per export, the choice marked."""
    name = result["score_name"]
    fp32 = result["fp32"]
    shown = f"{fp32:+.1f}" if name == "AvgImprove" else f"{fp32:.1%}"
    lines = [
        f"**{result['run']}** ({result['module']}, fp32 {name} {shown}; `{result['command']}`)",
        "",
        f"| quant | align-mlp | imatrix | embedding | file MiB | decode tok/CPU-s | {name} | vs fp32 (points) "
        "| format kept | tokens/answer | answers as fp32 |",
        "|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    chosen = result["chosen"]
    for r in result["rows"]:
        score = f"{r['score']:+.1f}" if name == "AvgImprove" else f"{r['score']:.1%}"
        mark = " **(chosen)**" if chosen and r["file"] == chosen["file"] else ""
        same = f" (= {r['same_as']})" if r["same_as"] else ""
        lines.append(
            f"| {r['quant']}{mark} | {r['align_mlp']} | {r['imatrix']}{same} | {r.get('embedding_type', DEFAULT)} "
            f"| {r['file_mib']:.1f} "
            f"| {r['decode_tok_cpu_s']:.1f} | {score} | {format_delta(r['delta'], r.get('delta_se'))} "
            f"| {r['format_rate']:.1%} "
            f"| {r['tokens_per_answer']:.1f} | {r['same_answers']} |"
        )
    if result["fp32_format_rate"] == 0:
        verdict = "No fp32 answer keeps the format (an untrained model): the table checks the exports, it chooses none."
    elif chosen:
        verdict = f"Smallest file within {result['tolerance']} points of fp32: {chosen['file']} ({chosen['file_mib']:.1f} MiB)."
    else:
        verdict = f"No export stays within {result['tolerance']} points of fp32."
    return "\n".join([*lines, "", verdict])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a bpf-train run folder (with config.yaml)")
    parser.add_argument("--quants", nargs="+", default=["Q8_0", "Q6_K", "Q5_K_M", "F16"])
    parser.add_argument("--align-mlp", type=int, nargs="+", default=[0, 256], help="export MLP padding (0: none)")
    parser.add_argument("--imatrix", nargs="+", default=["none", "task"], choices=["none", "task"])
    parser.add_argument("--embedding-types", nargs="+", default=[DEFAULT, "F16"],
                        help="token embedding / output types ('default': the quant type's own)")
    parser.add_argument("--imatrix-prompts", type=int, default=32, help="training prompts of the matrix")
    parser.add_argument("--tolerance", type=float, default=2.0, help="points of fp32 a choice may lose")
    parser.add_argument("--threads", type=int, default=1, help="llama.cpp threads (evaluation and speed)")
    parser.add_argument("--repetitions", type=int, default=3, help="decode-speed repetitions (median)")
    parser.add_argument("--gguf", type=Path, default=Path("runs/quant-choice"), help="where the exports are kept")
    parser.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "deployment")
    parser.add_argument("--page", type=Path, default=ROOT / "docs" / "deployment.md")
    args = parser.parse_args(argv)
    if not (args.run / "config.yaml").is_file():
        parser.error(f"{args.run}: not a bpf-train run folder (no config.yaml)")
    config = RunConfig.load(args.run / "config.yaml")
    score, score_name, kept = SCORES[config.module]
    results_file = args.run / "results.json"
    if score not in (json.loads(results_file.read_text()) if results_file.is_file() else {}).get("eval", {}):
        cli_main(["eval", str(args.run)])  # the fp32 line every export is compared with
    args.gguf.mkdir(parents=True, exist_ok=True)
    rows = export_all(args.run, args.quants, args.align_mlp, args.imatrix, args.embedding_types, args.gguf,
                      args.imatrix_prompts)  # fmt: skip
    measure(args.run, rows, args.gguf, args.threads, args.repetitions)
    fp32 = json.loads(results_file.read_text())["eval"]
    result = {
        "run": label(args.run),
        "module": config.module,
        "score_name": score_name,
        "fp32": fp32[score],
        "fp32_format_rate": fp32[kept],
        "tolerance": args.tolerance,
        "rows": rows,
        "chosen": choose(rows, args.tolerance, fp32[kept]),
        "command": " ".join(["python benchmarks/quant_choice.py", *sys.argv[1:]]),
        "versions": _versions(),
    }
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / f"quant_choice-{label(args.run)}.json").write_text(json.dumps(result, indent=1) + "\n")
    print(table(result))
    tables = [table(json.loads(p.read_text())) for p in sorted(args.results.glob("quant_choice-*.json"))]
    write_block(args.page, BLOCK, "\n\n".join(tables))


if __name__ == "__main__":
    main()
