"""A GGUF model loaded in llama.cpp (through llama-cpp-python) on the CPU."""

from __future__ import annotations

import itertools
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bpf_train.deploy.llama import require_llama_cpp
from bpf_train.deploy.prompts import Prompt, as_messages


@dataclass(frozen=True)
class Completion:
    """One chat completion: its text, token counts and wall-clock seconds (prompt processing included)."""

    text: str
    prompt_tokens: int
    generated_tokens: int
    """Tokens of the text; an end-of-sequence token that ended it is not counted (see ``ended``)."""
    seconds: float
    ended: bool = False
    """The model ended the answer itself (an end-of-sequence token), rather than reaching ``max_tokens``."""
    reused_tokens: int = 0
    """Prompt tokens whose KV cache was kept from the runner's previous call (``chat(..., reuse_prefix=True)``)."""


class LlamaCppRunner:
    """One GGUF file in llama.cpp: logits, greedy decoding, chat completions and raw decode steps.

    ``logits_all`` keeps the logits of every position (needed by :meth:`logits`); ``exact_kv`` keeps the KV
    cache in F32 instead of llama.cpp's default F16, for comparisons against transformers. ``extra_buffers``
    lets llama.cpp move weights into its extra CPU layouts (AMX tiles, repacked blocks); it is off by default
    because on some of this project's machines (a Xeon with AMX, in a VM) the AMX kernels crash the process
    with a segmentation fault for Q8_0 and k-quant models. Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        n_ctx: int = 2048,
        threads: int = 2,
        logits_all: bool = False,
        exact_kv: bool = False,
        extra_buffers: bool = False,
    ):
        llama_cpp = require_llama_cpp()
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"GGUF file {path} does not exist")
        kv_type = {"type_k": llama_cpp.GGML_TYPE_F32, "type_v": llama_cpp.GGML_TYPE_F32} if exact_kv else {}
        self.path = path
        self.logits_all = logits_all
        try:
            with _model_params(use_extra_bufts=extra_buffers):
                self.llm = llama_cpp.Llama(
                    str(path),
                    n_ctx=n_ctx,
                    n_batch=n_ctx,
                    n_ubatch=n_ctx,
                    n_threads=threads,
                    n_threads_batch=threads,
                    logits_all=logits_all,
                    verbose=False,
                    **kv_type,
                )
        except ValueError as err:
            raise ValueError(
                f"llama.cpp could not load {path}: not a complete GGUF model, or an architecture this llama.cpp "
                "build lacks"
            ) from err

    @property
    def n_vocab(self) -> int:
        return self.llm.n_vocab()

    def tokenize(self, text: str) -> list[int]:
        """Token ids of ``text`` as llama.cpp's tokenizer splits it (special tokens parsed, no BOS added)."""
        return self.llm.tokenize(text.encode(), add_bos=False, special=True)

    def logits(self, tokens: list[int]) -> np.ndarray:
        """Logits of every position of ``tokens`` (shape ``[len(tokens), n_vocab]``); needs ``logits_all``."""
        if not self.logits_all:
            raise RuntimeError("logits() needs a runner built with logits_all=True")
        self.llm.reset()
        self.llm.eval(tokens)
        return np.array(self.llm.scores[: len(tokens)])

    def greedy(self, tokens: list[int], n_new: int) -> list[int]:
        """The next ``n_new`` tokens by greedy decoding with llama.cpp's sampler (EOS does not stop it)."""
        self.llm.reset()
        return list(itertools.islice(self.llm.generate(tokens, temp=0.0, reset=True), n_new))

    def chat(self, prompt: Prompt, max_tokens: int, *, reuse_prefix: bool = False) -> Completion:
        """Greedy chat completion with the chat template stored in the GGUF file, from a cold KV cache; with
        ``reuse_prefix``, llama.cpp's prompt cache: the KV cache of the tokens the prompt shares with the previous
        call's prompt and answer is kept, and only the rest of the prompt is processed."""
        before = list(self.llm._input_ids[: self.llm.n_tokens]) if reuse_prefix else []
        if not reuse_prefix:
            self.llm.reset()
        start = time.perf_counter()
        response = self.llm.create_chat_completion(
            as_messages(prompt), temperature=0.0, max_tokens=max_tokens
        )
        seconds = time.perf_counter() - start
        usage = response["usage"]
        prompt_ids = list(self.llm._input_ids[: usage["prompt_tokens"]])
        shared = self.llm.longest_token_prefix(before, prompt_ids)
        return Completion(
            text=response["choices"][0]["message"]["content"] or "",
            prompt_tokens=usage["prompt_tokens"],
            generated_tokens=usage["completion_tokens"],
            seconds=seconds,
            ended=response["choices"][0]["finish_reason"] == "stop",
            reused_tokens=min(shared, usage["prompt_tokens"] - 1),  # llama.cpp decodes one token at least
        )

    def timed_eval(self, tokens: list[int], *, one_by_one: bool) -> tuple[float, float]:
        """Wall-clock and CPU seconds (this process, all threads) to decode ``tokens`` after the current
        context: as one batch (prefill) or one at a time (decode)."""
        wall, cpu = time.perf_counter(), time.process_time()
        for chunk in ([t] for t in tokens) if one_by_one else [tokens]:
            self.llm.eval(chunk)
        return time.perf_counter() - wall, time.process_time() - cpu

    def reset(self) -> None:
        """Forget the context (the KV cache is overwritten from position 0 on the next eval)."""
        self.llm.reset()

    def weight_bytes(self) -> int:
        """Bytes of all weight tensors as llama.cpp holds them (llama_model_size)."""
        import llama_cpp

        return int(llama_cpp.llama_model_size(self.llm.model))

    def n_params(self) -> int:
        import llama_cpp

        return int(llama_cpp.llama_model_n_params(self.llm.model))

    def close(self) -> None:
        self.llm.close()

    def __enter__(self) -> LlamaCppRunner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextmanager
def _model_params(**fields):
    """Set ``llama_model_params`` fields that ``llama_cpp.Llama`` has no argument for, while a model loads."""
    from llama_cpp import llama_cpp as library

    defaults = library.llama_model_default_params

    def params():
        value = defaults()
        for name, setting in fields.items():
            setattr(value, name, setting)
        return value

    library.llama_model_default_params = params
    try:
        yield
    finally:
        library.llama_model_default_params = defaults
