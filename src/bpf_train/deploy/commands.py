"""What ``bpf-train export`` and ``bpf-train bench`` run: plain functions over their configs."""

from __future__ import annotations

import dataclasses
import tempfile
from dataclasses import dataclass
from pathlib import Path

from bpf_prune.export import DTYPES, ExportReport, export_gguf
from bpf_train.deploy.bench import BenchResult, bench_models
from bpf_train.deploy.config import BenchConfig, ExportConfig
from bpf_train.deploy.imatrix import pad_to, read_imatrix
from bpf_train.deploy.quantize import QuantizeResult, file_type, quantize, tensor_shapes, tensor_type


@dataclass
class ExportResult:
    """The written GGUF file, the export's report (of the F16 file a quantized export starts from) and, when
    quantized, what llama.cpp stored."""

    path: Path
    export: ExportReport
    quantized: QuantizeResult | None

    def summary(self) -> str:
        lines = [self.export.summary()]
        if self.quantized is not None:
            q = self.quantized
            lines.append(f"  quantized by llama.cpp to {q.qtype}: stored types {q.type_counts()}")
            if q.imatrix_entries:
                lines.append(
                    f"  with an importance matrix of {q.imatrix_entries} entries ({len(q.imatrix_missing)} "
                    "tensors had none)"
                )
            if q.fallbacks:
                kinds = sorted(set(q.fallbacks.values()))
                lines.append(f"  {len(q.fallbacks)} matrices fell back from k-quants (to {', '.join(kinds)})")
        return "\n".join(lines)


def export_model(config: ExportConfig, model=None, tokenizer=None) -> ExportResult:
    """Export ``model``/``tokenizer`` (or, when not given, the model ``config.model`` names) as ``config`` says."""
    if model is None or tokenizer is None:
        model, tokenizer = load_for_export(config.model)
    output = Path(config.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    dtype = config.quant.lower()
    if dtype in DTYPES:
        if config.imatrix or config.embedding_type:
            option = "--imatrix weighs" if config.imatrix else "--embedding-type sets"
            raise ValueError(f"{option} a quantizer's rounding; a {config.quant} export rounds nothing")
        report = export_gguf(model, tokenizer, output, dtype=dtype, align_mlp=config.mlp_alignment)
        return ExportResult(path=output, export=report, quantized=None)
    file_type(config.quant)  # an unknown quant or tensor type fails before the export, not after it
    if config.embedding_type:
        tensor_type(config.embedding_type)
    importance = read_imatrix(config.imatrix) if config.imatrix else None
    with tempfile.TemporaryDirectory(dir=output.parent, prefix=".export-") as scratch:
        report = export_gguf(
            model, tokenizer, Path(scratch) / "f16.gguf", dtype="f16", align_mlp=config.mlp_alignment
        )
        if importance is not None:
            rows = {name: shape[0] for name, shape in tensor_shapes(report.path).items()}
            importance = pad_to(importance, rows, report.padded)
        quantized = quantize(report.path, output, config.quant, threads=config.threads, imatrix=importance,
                             embedding_type=config.embedding_type)  # fmt: skip
    return ExportResult(path=output, export=dataclasses.replace(report, path=output), quantized=quantized)


def export_once(config: ExportConfig) -> Path:
    """``config.output``, exported as ``config`` says unless it is already there. The export is written
    under a ``.partial`` name and renamed, so a file at ``config.output`` is always a complete export."""
    output = Path(config.output)
    if not output.is_file():
        partial = output.with_name(output.name + ".partial")
        print(export_model(dataclasses.replace(config, output=str(partial))).summary(), flush=True)
        partial.rename(output)
    return output


def load_for_export(spec: str):
    """Model and tokenizer of a model spec (see :func:`bpf_train.models.resolve_model`); a pruned folder with
    per-layer sizes loads through :func:`bpf_prune.load_pruned`."""
    import torch
    from transformers import AutoTokenizer

    from bpf_prune import load_pruned
    from bpf_train.models import resolve_model

    source = resolve_model(spec)
    return load_pruned(source, dtype=torch.float32), AutoTokenizer.from_pretrained(source)


def bench(config: BenchConfig) -> list[BenchResult]:
    """Benchmark ``config.models`` side by side (see :func:`bpf_train.deploy.bench.bench_models`)."""
    return bench_models(
        config.models,
        n_prompt=config.n_prompt,
        n_gen=config.n_gen,
        repetitions=config.repetitions,
        threads=config.threads,
        seed=config.seed,
    )
