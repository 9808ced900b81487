"""TRL's fused LM head on a CPU: project only the positions that are scored.

TRL (1.20 and later) trains SFT and GRPO through a fused LM head (``trl.trainer.utils.add_fused_lm_head``)
that projects only the labelled positions where Triton runs (CUDA, XPU) and every position elsewhere.
:func:`labelled_positions_only` makes it project only the labelled positions on a CPU too: log-probabilities,
entropies and gradients are the same to float rounding (``tests/bpf_train/speedups/test_lm_head.py``);
``benchmarks/bench_lm_head.py`` measures the saving.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def labelled_positions_only() -> Iterator[None]:
    """For the duration, TRL's fused LM head projects only the labelled positions on a CPU too.

    TRL decides this with ``trl.trainer.utils._use_triton`` (whether the positions are compacted; the
    kernels keep their own copy of the function, so the CPU still folds its tiles with torch ops). With a
    TRL that has no fused head, nothing changes.
    """
    try:
        from trl.kernels import chunked_logprob
        from trl.trainer import utils
    except ImportError:
        yield
        return
    decides = getattr(utils, "_use_triton", None)
    if decides is None or decides is not getattr(chunked_logprob, "_use_triton", None):
        yield
        return
    utils._use_triton = lambda device: device.type == "cpu" or decides(device)
    try:
        yield
    finally:
        utils._use_triton = decides
