"""Deployment on llama.cpp: GGUF export and quantization, a runner, benchmarks and cascade latency.

The export itself (tensor mapping, alignment pass, tokenizer) lives in :mod:`bpf_prune.export` and needs
no llama.cpp; quantization, the runner, benchmarks and the cascade need the ``deploy`` extra
(llama-cpp-python) and say so when it is missing (:mod:`bpf_train.deploy.llama`).
"""

from bpf_train.deploy.bench import BenchResult, bench_models, format_bench_table
from bpf_train.deploy.cascade import (
    CascadeCase,
    CascadePair,
    CascadeResult,
    cascade_rows,
    evaluation_cases,
    format_cascade_table,
    run_cascade,
    run_cascades,
)
from bpf_train.deploy.commands import ExportResult, bench, export_model, export_once
from bpf_train.deploy.config import BenchConfig, ExportConfig
from bpf_train.deploy.prompts import Prompt, as_messages
from bpf_train.deploy.quantize import COMMON_TYPES, QuantizeResult, quantize, tensor_types
from bpf_train.deploy.runner import Completion, LlamaCppRunner

__all__ = [
    "COMMON_TYPES",
    "BenchConfig",
    "BenchResult",
    "CascadeCase",
    "CascadePair",
    "CascadeResult",
    "Completion",
    "ExportConfig",
    "ExportResult",
    "LlamaCppRunner",
    "Prompt",
    "QuantizeResult",
    "as_messages",
    "bench",
    "bench_models",
    "cascade_rows",
    "evaluation_cases",
    "export_model",
    "export_once",
    "format_bench_table",
    "format_cascade_table",
    "quantize",
    "run_cascade",
    "run_cascades",
    "tensor_types",
]
