"""Quantize a GGUF file with llama.cpp's own quantizer (``llama_model_quantize``)."""

from __future__ import annotations

import ctypes
import os
import re
import sys
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, redirect_stderr
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bpf_train.deploy.llama import require_llama_cpp

COMMON_TYPES = (
    "Q4_0",
    "Q4_1",
    "Q5_0",
    "Q5_1",
    "Q8_0",
    "Q2_K",
    "Q3_K_M",
    "Q4_K_S",
    "Q4_K_M",
    "Q5_K_S",
    "Q5_K_M",
    "Q6_K",
    "F16",
    "BF16",
)
"""Quant types most used with llama.cpp (any other ``LLAMA_FTYPE_MOSTLY_*`` name is accepted too)."""


@dataclass
class QuantizeResult:
    """The quantized file and what llama.cpp stored in it."""

    path: Path
    qtype: str
    tensor_types: dict[str, str]
    """Tensor -> stored GGML type (read back from the file)."""
    log: str = ""
    """What llama.cpp's quantizer wrote while quantizing."""

    @property
    def imatrix_entries(self) -> int:
        """Entries of the importance matrix llama.cpp says it quantized with (0: none)."""
        found = re.search(r"have importance matrix data with (\d+) entries", self.log)
        return int(found.group(1)) if found else 0

    @property
    def imatrix_missing(self) -> list[str]:
        """Tensors llama.cpp found no importance-matrix entry for (quantized without one)."""
        return re.findall(r"did not find weights for (\S+)", self.log)

    @property
    def fallbacks(self) -> dict[str, str]:
        """Matrices stored in a non-k-quant type although ``qtype`` is a k-quant mix (row length not % 256)."""
        if "_K" not in self.qtype:
            return {}
        return {
            name: kind
            for name, kind in self.tensor_types.items()
            if kind != "F32" and not kind.endswith("_K")
        }

    def type_counts(self) -> dict[str, int]:
        """How many tensors have each stored type."""
        counts: dict[str, int] = {}
        for kind in self.tensor_types.values():
            counts[kind] = counts.get(kind, 0) + 1
        return dict(sorted(counts.items()))


def file_type(qtype: str) -> int:
    """llama.cpp's ``LLAMA_FTYPE_*`` value for a quant type name such as ``Q5_K_M``."""
    llama_cpp = require_llama_cpp()

    value = getattr(llama_cpp, f"LLAMA_FTYPE_MOSTLY_{qtype.upper()}", None)
    if value is None:
        raise ValueError(f"unknown quant type {qtype!r}; common ones: {', '.join(COMMON_TYPES)}")
    return int(value)


def tensor_type(name: str) -> int:
    """llama.cpp's ``GGML_TYPE_*`` value for a tensor type name such as ``F16`` or ``Q8_0``."""
    llama_cpp = require_llama_cpp()

    value = getattr(llama_cpp, f"GGML_TYPE_{name.upper()}", None)
    if value is None or name.upper() == "COUNT":
        raise ValueError(f"unknown tensor type {name!r}; for example F32, F16, BF16, Q8_0, Q6_K")
    return int(value)


def quantize(
    source: str | Path,
    target: str | Path,
    qtype: str = "Q5_K_M",
    *,
    threads: int = 2,
    imatrix: Mapping[str, np.ndarray] | None = None,
    embedding_type: str = "",
) -> QuantizeResult:
    """Quantize the GGUF file ``source`` (F32/F16/BF16) into ``target`` as ``qtype`` with llama.cpp's quantizer,
    weighting each matrix's rounding error by ``imatrix`` (tensor name -> importance per input column, as
    :func:`bpf_train.deploy.imatrix.read_imatrix` gives it) when given. ``embedding_type`` (a GGML type such as
    ``F16`` or ``Q8_0``; empty: ``qtype``'s own choice) stores the token embedding and the output matrix in that
    type instead, as ``llama-quantize --token-embedding-type T --output-tensor-type T`` does."""
    llama_cpp = require_llama_cpp()

    source, target = Path(source), Path(target)
    if not source.is_file():
        raise FileNotFoundError(f"GGUF file {source} does not exist")
    params = llama_cpp.llama_model_quantize_default_params()
    params.ftype = file_type(qtype)
    params.nthread = threads
    if embedding_type:
        params.token_embedding_type = params.output_tensor_type = tensor_type(embedding_type)
    if imatrix:
        entries, _keep = _imatrix_entries(llama_cpp, imatrix)
        params.imatrix = entries
    with tempfile.TemporaryFile(mode="w+") as log:
        with _stderr_to(log), _llama_info_logged():  # a line (and a fallback warning) per tensor
            status = llama_cpp.llama_model_quantize(
                str(source).encode(), str(target).encode(), ctypes.byref(params)
            )
        log.seek(0)
        text = log.read()
    if status != 0:
        raise RuntimeError(
            f"llama.cpp could not quantize {source} to {qtype} (status {status}): is it a complete GGUF "
            f"model file in F32, F16 or BF16? llama.cpp said: {text.strip()[-400:]}"
        )
    return QuantizeResult(path=target, qtype=qtype.upper(), tensor_types=tensor_types(target), log=text)


def _imatrix_entries(llama_cpp, imatrix: Mapping[str, np.ndarray]):
    """``llama_model_quantize_params.imatrix``: an array of (name, data, size) ended by a null name, and the
    buffers it points into (keep them alive while the quantizer runs)."""
    entry = llama_cpp.llama_model_imatrix_data
    entries = (entry * (len(imatrix) + 1))()
    keep = []
    for slot, (name, values) in zip(entries, imatrix.items(), strict=False):
        array = np.ascontiguousarray(values, dtype=np.float32)
        keep += [name.encode(), array]
        slot.name, slot.size = keep[-2], array.size
        slot.data = array.ctypes.data_as(ctypes.POINTER(ctypes.c_float))
    entries[len(imatrix)].name = None
    return ctypes.cast(entries, ctypes.POINTER(entry)), (entries, keep)


@contextmanager
def _llama_info_logged() -> Iterator[None]:
    """Let llama-cpp-python pass llama.cpp's info lines to stderr meanwhile (a model loaded quietly mutes them)."""
    from llama_cpp._logger import logger

    level = logger.level
    logger.setLevel("INFO")
    try:
        yield
    finally:
        logger.setLevel(level)


@contextmanager
def _stderr_to(file) -> Iterator[None]:
    """Send this process's file descriptor 2 (where C code writes its stderr) and ``sys.stderr`` (where
    llama-cpp-python's log callback writes llama.cpp's log) to ``file`` meanwhile."""
    sys.stderr.flush()
    saved = os.dup(2)
    os.dup2(file.fileno(), 2)
    try:
        with redirect_stderr(file):
            yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


def tensor_types(path: str | Path) -> dict[str, str]:
    """Tensor name -> GGML type name, read from a GGUF file."""
    from gguf import GGUFReader

    return {tensor.name: tensor.tensor_type.name for tensor in GGUFReader(path).tensors}


def tensor_shapes(path: str | Path) -> dict[str, tuple[int, ...]]:
    """Tensor name -> shape in GGML order (row length first), read from a GGUF file."""
    from gguf import GGUFReader

    return {tensor.name: tuple(int(n) for n in tensor.shape) for tensor in GGUFReader(path).tensors}
