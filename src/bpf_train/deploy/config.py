"""Configuration of ``bpf-train export`` and ``bpf-train bench``."""

from __future__ import annotations

from dataclasses import dataclass, field

from bpf_prune.export import DTYPES, KQUANT_BLOCK
from bpf_train.models import EMBEDDED

BLOCK32_TYPES = ("Q8_0", "Q5_1", "Q5_0", "Q4_1", "Q4_0", "IQ4_NL")
"""Quant types whose blocks are 32 wide; the others (k-quants, the other i-quants) store 256-wide blocks."""
TASK_IMATRIX = "task"
"""``ExportConfig.imatrix`` value that computes the importance matrix on the run's task (``bpf-train export``)."""


@dataclass
class ExportConfig:
    """Export a Hugging Face model (dense or pruned) to GGUF and quantize it with llama.cpp."""

    model: str = field(
        default=EMBEDDED,
        metadata={"help": f"Model to export: {EMBEDDED!r}, a local Hugging Face folder or a hub id."},
    )
    output: str = field(default="model.gguf", metadata={"help": "Path of the GGUF file to write."})
    quant: str = field(
        default="Q8_0",
        metadata={
            "help": "F16 or F32 (written directly), or a llama.cpp quant type (Q8_0, Q6_K, Q5_K_M, Q4_K_M, "
            "...): then an F16 export is quantized by llama.cpp's own quantizer. Q8_0 by default: of the types "
            "measured on the project's trained controllers the one nearest fp32 (docs/deployment.md, 'The choice'); "
            "the study's tables keep the paper's Q5_K_M."
        },
    )
    align_mlp: int | None = field(
        default=None,
        metadata={
            "help": "Zero-pad every MLP width to a multiple of this (exact; 256 lets k-quants apply to "
            "ffn_down). 0 turns the pass off; aligned layers are left alone. Default: the quant type's block "
            "width (256 for k- and i-quants, 32 for Q8_0, Q5_1, Q5_0, Q4_1 and Q4_0, 0 for F16 and F32)."
        },
    )
    imatrix: str = field(
        default="",
        metadata={
            "help": "Importance matrix for llama.cpp's quantizer: a file in llama.cpp's imatrix format (GGUF), "
            f"or {TASK_IMATRIX!r}: computed on the run's own training prompts and its model's answers (a run "
            "folder's export only; written beside the output). Empty: none. Q8_0 ignores it."
        },
    )
    embedding_type: str = field(
        default="",
        metadata={
            "help": "Store the token embedding and the output matrix (tied in SmolLM2) in this GGML type "
            "(F16, Q8_0, ...) instead of the quant type's choice, as llama-quantize's --token-embedding-type "
            "and --output-tensor-type do. Empty: the quant type's own."
        },
    )
    threads: int = field(default=2, metadata={"help": "CPU threads for llama.cpp's quantizer."})

    @property
    def mlp_alignment(self) -> int:
        """``align_mlp``, or when it is None the block width of ``quant``: a pruned MLP is padded only as far as
        its quant type needs (Q8_0's 32, not the k-quants' 256)."""
        if self.align_mlp is not None:
            return self.align_mlp
        if self.quant.lower() in DTYPES:
            return 0
        return 32 if self.quant.upper() in BLOCK32_TYPES else KQUANT_BLOCK


@dataclass
class BenchConfig:
    """Benchmark GGUF files on llama.cpp like llama-bench: size, memory, prefill and decode tok/s."""

    models: list[str] = field(
        default_factory=list,
        metadata={"help": "GGUF files to compare; the first is the baseline of the ratios."},
    )
    n_prompt: int = field(
        default=256, metadata={"help": "Prompt length of the prefill test (tokens, one batch)."}
    )
    n_gen: int = field(default=128, metadata={"help": "Tokens decoded one at a time after the prompt."})
    repetitions: int = field(default=5, metadata={"help": "Repetitions per model; the median is reported."})
    threads: int = field(
        default=1,
        metadata={
            "help": "llama.cpp CPU threads (prefill and decode). 1 is stable when other work shares the "
            "cores: llama.cpp's threads spin-wait on each other and slow down many times over."
        },
    )
    seed: int = field(default=0, metadata={"help": "Seed of the random prompt and decode tokens."})
