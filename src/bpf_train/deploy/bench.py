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
    """Prefill tok/s (wall clock), one value per repetition."""
    decode: list[float] = field(default_factory=list)
    """Decode tok/s (wall clock), one value per repetition."""
    decode_cpu: list[float] = field(default_factory=list)
    """Decoded tokens per CPU-second of this process, one value per repetition. With one llama.cpp thread
    this is what the wall clock would show on idle cores, and it barely moves when other work shares them."""

    @property
    def prefill_tok_s(self) -> float:
        return statistics.median(self.prefill)

    @property
    def decode_tok_s(self) -> float:
        return statistics.median(self.decode)

    @property
    def decode_tok_cpu_s(self) -> float:
        return statistics.median(self.decode_cpu)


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
                (prefill_s, _), (decode_s, decode_cpu_s) = _run(
                    runner, _tokens(runner.n_vocab, n_prompt + n_gen, seed), n_prompt
                )
                result.prefill.append(n_prompt / prefill_s)
                result.decode.append(n_gen / decode_s)
                result.decode_cpu.append(n_gen / decode_cpu_s)
    finally:
        for runner in runners:
            runner.close()
    return results


def format_bench_table(results: list[BenchResult], extra: dict[str, dict[str, str]] | None = None) -> str:
    """A Markdown table; ratios are against the first result (the dense baseline).

    ``bytes ratio`` = baseline weight bytes / these weight bytes (the ideal decode speedup if decode is
    memory-bound); ``speedup`` = decode rate / baseline decode rate, by wall clock and by CPU time;
    ``of ideal`` = CPU-time speedup / bytes ratio (target >= 0.9). ``extra`` adds columns: model name ->
    {column: cell} (e.g. the deployed score, :func:`bpf_train.deploy.fidelity.fidelity_columns`).
    """
    base = results[0]
    columns = list(next(iter(extra.values()))) if extra else []
    lines = [
        "| model | file MiB | weights MiB | RSS MiB | prefill tok/s | decode tok/s | decode tok/CPU-s "
        "| bytes ratio | speedup (wall) | speedup (CPU) | of ideal |" + "".join(f" {c} |" for c in columns),
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|" + "---:|" * len(columns),
    ]
    for r in results:
        ratio = base.weights_mib / r.weights_mib
        wall = r.decode_tok_s / base.decode_tok_s
        cpu = r.decode_tok_cpu_s / base.decode_tok_cpu_s
        cells = (extra or {}).get(r.name, {})
        lines.append(
            f"| {r.name} | {r.file_mib:.1f} | {r.weights_mib:.1f} | {r.rss_mib:.0f} | {r.prefill_tok_s:.0f} "
            f"| {r.decode_tok_s:.1f} | {r.decode_tok_cpu_s:.1f} | {ratio:.3f} | {wall:.3f} | {cpu:.3f} "
            f"| {cpu / ratio:.2f} |" + "".join(f" {cells.get(c, '')} |" for c in columns)
        )
    return "\n".join(lines)


def _run(runner: LlamaCppRunner, tokens: list[int], n_prompt: int):
    """((wall, CPU) seconds of the prefill, (wall, CPU) seconds of the decode)."""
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
