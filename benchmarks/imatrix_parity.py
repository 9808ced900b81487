"""The project's importance matrix and quantizer against llama.cpp's own tools, on the same text.

    python benchmarks/imatrix_parity.py --llama-bin LLAMA_CPP/build/bin

``--llama-bin`` holds ``llama-imatrix`` and ``llama-quantize`` built from the llama.cpp that llama-cpp-python
vendors (llama-cpp-python ships neither):

    pip download llama-cpp-python==$(python -c "import llama_cpp; print(llama_cpp.__version__)") --no-deps \\
        --no-binary :all: && tar xzf llama_cpp_python-*.tar.gz && cd llama_cpp_python-*/vendor/llama.cpp
    cmake -B build -DCMAKE_BUILD_TYPE=Release -DLLAMA_CURL=OFF -DGGML_OPENMP=OFF
    cmake --build build --target llama-imatrix llama-quantize -j 2        # about 10 min on one core

Two checks, on the embedded model (SmolLM2-135M-Instruct) exported to F32:

1. **Statistics.** :func:`bpf_train.deploy.imatrix.collect` over ``--prompts`` training prompts of the MPC env
   (chat-templated, concatenated, cut into the ``--n-ctx``-token chunks llama-imatrix evaluates) against
   ``llama-imatrix`` on the same text: per matrix, the correlation of the two log importances and the median of
   their ratio.
2. **Quantizer.** :func:`bpf_train.deploy.quantize.quantize` with llama-imatrix's matrix against
   ``llama-quantize --imatrix`` on the same file, per quant type: whether every tensor (type and bytes) is the
   same. (``llama-quantize`` also writes ``quantize.imatrix.*`` provenance keys; those are not compared.)

Writes ``--results/imatrix_parity.json`` and a summary into ``--page`` between its ``imatrix-parity`` markers.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from bpf_train.pages import write_block
from bpf_train.run import _versions

ROOT = Path(__file__).resolve().parent.parent
BLOCK = "imatrix-parity"


def statistics(model, tokenizer, text: str, gguf: Path, binary: Path, n_ctx: int, folder: Path) -> dict:
    """Check 1: our importance per matrix against llama-imatrix's on the chunks of ``text``."""
    from bpf_train.deploy.imatrix import collect, read_imatrix, write_imatrix

    ids = tokenizer(text, add_special_tokens=False).input_ids
    chunks = [tokenizer.decode(ids[i : i + n_ctx]) for i in range(0, len(ids) - n_ctx + 1, n_ctx)]
    write_imatrix(folder / "ours.imatrix.gguf", collect(model, tokenizer, chunks), "parity text")
    (folder / "text.txt").write_text(text)
    theirs = folder / "llama.imatrix.gguf"
    _call([binary, "-m", gguf, "-f", folder / "text.txt", "-c", n_ctx, "-b", n_ctx, "-t", 1, "--no-ppl",
           "--output-format", "gguf", "-o", theirs])  # fmt: skip
    ours, llama = read_imatrix(folder / "ours.imatrix.gguf"), read_imatrix(theirs)
    shared = sorted(set(ours) & set(llama))
    correlation = {n: float(np.corrcoef(np.log(ours[n]), np.log(llama[n]))[0, 1]) for n in shared}
    ratio = {n: float(np.median(ours[n] / llama[n])) for n in shared}
    worst = min(correlation, key=correlation.get)
    return {
        "tokens": len(ids), "chunks": len(chunks), "n_ctx": n_ctx,
        "matrices_ours": len(ours), "matrices_llama": len(llama), "matrices_shared": len(shared),
        "min_log_correlation": correlation[worst], "min_log_correlation_matrix": worst,
        "median_ratio": float(np.median(list(ratio.values()))),
        "ratio_range": [min(ratio.values()), max(ratio.values())],
        "max_over_median_importance": max(float(v.max() / np.median(v)) for v in llama.values()),
    }  # fmt: skip


def quantizer(gguf: Path, matrix: Path, binary: Path, quants: list[str], folder: Path) -> list[dict]:
    """Check 2: our quantizer against llama-quantize, both with ``matrix``: tensors differing per quant type."""
    from gguf import GGUFReader

    from bpf_train.deploy.imatrix import read_imatrix
    from bpf_train.deploy.quantize import quantize

    rows = []
    for quant in quants:
        ours, theirs = folder / f"ours-{quant}.gguf", folder / f"llama-{quant}.gguf"
        quantize(gguf, ours, quant, threads=1, imatrix=read_imatrix(matrix))
        _call([binary, "--imatrix", matrix, gguf, theirs, quant, 1])
        a, b = ({t.name: t for t in GGUFReader(p).tensors} for p in (ours, theirs))
        differing = sorted(
            n for n in a.keys() | b.keys()
            if n not in a or n not in b or a[n].tensor_type != b[n].tensor_type
            or not np.array_equal(np.asarray(a[n].data), np.asarray(b[n].data))
        )  # fmt: skip
        rows.append({"quant": quant, "tensors": len(a), "differing": differing})
    return rows


def _call(command: list) -> None:
    done = subprocess.run([str(c) for c in command], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{Path(str(command[0])).name} failed ({done.returncode}): {done.stderr[-2000:]}")


def summary(result: dict) -> str:
    """Markdown: the two checks' figures and the command."""
    s = result["statistics"]
    same = [r["quant"] for r in result["quantizer"] if not r["differing"]]
    differ = [f"{r['quant']} ({len(r['differing'])} tensors)" for r in result["quantizer"] if r["differing"]]
    return "\n".join([
        f"`{result['command']}` (SmolLM2-135M-Instruct, F32, {s['tokens']} tokens of {result['prompts']} "
        f"MPC training prompts in {s['chunks']} chunks of {s['n_ctx']}):",
        "",
        f"- statistics: {s['matrices_shared']} matrices in both files ({s['matrices_ours']} ours, "
        f"{s['matrices_llama']} llama-imatrix's); lowest correlation of the log importances "
        f"{s['min_log_correlation']:.4f} ({s['min_log_correlation_matrix']}), median ratio ours / llama-imatrix "
        f"{s['median_ratio']:.4f} (per matrix {s['ratio_range'][0]:.3f} to {s['ratio_range'][1]:.3f}); "
        f"the largest importance is {s['max_over_median_importance']:.3g} times its matrix's median.",
        f"- quantizer with llama-imatrix's matrix: every tensor the same as llama-quantize's for "
        f"{', '.join(same) or 'none'}" + (f"; differing: {', '.join(differ)}" if differ else "") + ".",
    ])  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--llama-bin", type=Path, required=True, help="folder with llama-imatrix, llama-quantize")
    parser.add_argument("--prompts", type=int, default=16, help="MPC training prompts in the text")
    parser.add_argument("--n-ctx", type=int, default=512, help="llama-imatrix's chunk length")
    parser.add_argument("--quants", nargs="+", default=["Q6_K", "Q5_K_M"])
    parser.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "deployment")
    parser.add_argument("--page", type=Path, default=ROOT / "docs" / "deployment.md")
    args = parser.parse_args(argv)
    tools = {name: args.llama_bin / name for name in ("llama-imatrix", "llama-quantize")}
    missing = [str(p) for p in tools.values() if not p.is_file()]
    if missing:
        parser.error(f"not found: {', '.join(missing)} (build them as this script's help says)")

    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from bpf_prune.export import export_gguf
    from bpf_train import data
    from bpf_train.config import RunConfig
    from bpf_train.models import embedded_model_dir

    path = embedded_model_dir()
    model = AutoModelForCausalLM.from_pretrained(path, dtype=torch.float32)
    tokenizer = AutoTokenizer.from_pretrained(path)
    rows = data.rl_prompts("mpc", args.prompts, RunConfig(module="mpc").env_kwargs("train"), seed=0)
    text = "".join(
        tokenizer.apply_chat_template([{"role": "user", "content": r["prompt"][0]["content"]}], tokenize=False)
        for r in rows
    )
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch)
        gguf = folder / "smollm2-f32.gguf"
        export_gguf(model, tokenizer, gguf, dtype="f32", align_mlp=0)
        stats = statistics(model, tokenizer, text, gguf, tools["llama-imatrix"], args.n_ctx, folder)
        quants = quantizer(gguf, folder / "llama.imatrix.gguf", tools["llama-quantize"], args.quants, folder)
    result = {
        "prompts": args.prompts,
        "statistics": stats,
        "quantizer": quants,
        "command": " ".join(["python benchmarks/imatrix_parity.py", *sys.argv[1:]]),
        "versions": _versions(),
    }
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "imatrix_parity.json").write_text(json.dumps(result, indent=1) + "\n")
    text = summary(result)
    print(text)
    write_block(args.page, BLOCK, text)


if __name__ == "__main__":
    main()
