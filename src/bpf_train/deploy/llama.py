"""llama-cpp-python, the optional ``deploy`` extra: the module, or an error that says how to install it.

Quantization, llama.cpp inference, ``bpf-train bench`` and the cascade's latency need it; training, the
envs, pruning and the F16/F32 GGUF export do not. It compiles llama.cpp from source when installed.
"""

from __future__ import annotations

from types import ModuleType

INSTALL = """pip install "before-parc-ferme[deploy]" (in a checkout: pip install -e ".[deploy]")"""


class MissingExtraError(ImportError):
    """An optional extra of this project is not installed; the message says which and how."""


def require_llama_cpp() -> ModuleType:
    """The ``llama_cpp`` module, or a :class:`MissingExtraError` naming the extra that installs it."""
    try:
        import llama_cpp
    except ImportError as error:
        raise MissingExtraError(
            f"this needs llama.cpp (llama-cpp-python), the 'deploy' extra: {INSTALL}; it compiles llama.cpp, "
            "which takes minutes"
        ) from error
    return llama_cpp
