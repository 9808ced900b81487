"""llama-bench-like throughput of GGUF models on llama.cpp: prefill and decode tok/s, size and memory."""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bpf_train.deploy.runner import LlamaCppRunner

MIB = 1024 * 1024


@dataclass
class BenchResult:
    """Size, memory and throughput of one model; tok/s per repetition, medians as properties."""

    name: str
    file_mib: float
    weights_mib: float
    """Bytes of the weight tensors as llama.cpp holds them (llama_model_size)."""
    rss_mib: float
    """Resident memory the process gained by loading the model and running it once (weights, KV cache, buffers)."""
    n_params: int
    prefill: list[float] = field(default_factory=list)
    decode: list[float] = field(default_factory=list)

    @property
    def prefill_tok_s(self) -> float:
        return statistics.median(self.prefill)

    @property
    def decode_tok_s(self) -> float:
        return statistics.median(self.decode)


def bench_models(
    paths: list[str | Path], *, n_prompt: int, n_gen: int, repetitions: int, threads: int, seed: int = 0
) -> list[BenchResult]:
    """Benchmark GGUF files side by side, like llama-bench's ``pp``/``tg`` tests.

    Each repetition runs every model in turn (so load from other processes spreads evenly): prefill of
    ``n_prompt`` random tokens in one batch, then ``n_gen`` tokens decoded one at a time after it. One warm-up
    run per model first. Reports the median over repetitions.
    """
    for name, value in (
        ("n_prompt", n_prompt),
        ("n_gen", n_gen),
        ("repetitions", repetitions),
        ("threads", threads),
    ):
        if value < 1:
            raise ValueError(f"{name}={value} must be >= 1")
    if not paths:
        raise ValueError("bench_models needs at least one GGUF file")
    runners, results = [], []
    try:
        for path in paths:
            before = _rss_bytes()
            runner = LlamaCppRunner(path, n_ctx=n_prompt + n_gen, threads=threads)
            runners.append(runner)
            tokens = _tokens(runner.n_vocab, n_prompt + n_gen, seed)
            _run(runner, tokens, n_prompt)
            results.append(
                BenchResult(
                    name=Path(path).name,
                    file_mib=Path(path).stat().st_size / MIB,
                    weights_mib=runner.weight_bytes() / MIB,
                    rss_mib=(_rss_bytes() - before) / MIB,
                    n_params=runner.n_params(),
                )
            )
        for _ in range(repetitions):
            for runner, result in zip(runners, results, strict=True):
                prefill_s, decode_s = _run(runner, _tokens(runner.n_vocab, n_prompt + n_gen, seed), n_prompt)
                result.prefill.append(n_prompt / prefill_s)
                result.decode.append(n_gen / decode_s)
    finally:
        for runner in runners:
            runner.close()
    return results


def format_bench_table(results: list[BenchResult]) -> str:
    """A Markdown table; ratios are against the first result (the dense baseline).

    ``bytes ratio`` = baseline weight bytes / these weight bytes (decode is memory-bound: the ideal speedup);
    ``speedup`` = decode tok/s / baseline decode tok/s; ``of ideal`` = speedup / bytes ratio (target >= 0.9).
    """
    base = results[0]
    lines = [
        "| model | file MiB | weights MiB | RSS MiB | prefill tok/s | decode tok/s | bytes ratio | decode speedup "
        "| of ideal |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        ratio = base.weights_mib / r.weights_mib
        speedup = r.decode_tok_s / base.decode_tok_s
        lines.append(
            f"| {r.name} | {r.file_mib:.1f} | {r.weights_mib:.1f} | {r.rss_mib:.0f} | {r.prefill_tok_s:.0f} "
            f"| {r.decode_tok_s:.1f} | {ratio:.3f} | {speedup:.3f} | {speedup / ratio:.2f} |"
        )
    return "\n".join(lines)


def _run(runner: LlamaCppRunner, tokens: list[int], n_prompt: int) -> tuple[float, float]:
    runner.reset()
    prefill = runner.timed_eval(tokens[:n_prompt], one_by_one=False)
    decode = runner.timed_eval(tokens[n_prompt:], one_by_one=True)
    return prefill, decode


def _tokens(n_vocab: int, n: int, seed: int) -> list[int]:
    return np.random.default_rng(seed).integers(0, n_vocab, n).tolist()


def _rss_bytes() -> int:
    """Resident set size of this process (Linux ``/proc/self/statm``)."""
    import os

    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
