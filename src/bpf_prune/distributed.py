"""Pruning under ``torch.distributed``: every rank removes the same groups, and DDP follows the new shapes.

Contract, when ``torch.distributed`` is initialised with more than one process:

- ``Pruner.prune_to`` is a collective: every rank calls it at the same point with the same ratio. Importance
  scores are averaged over the ranks before the selection (:func:`scores_of_every_rank`), so each rank's
  calibration or rollout batch counts and every rank selects the same groups; a loss closure that raises on
  one rank stops every rank instead of leaving the others waiting.
- Before and after every event :func:`check_ranks_agree` gathers a fingerprint of each rank's model (the
  target ratio; per decoder layer the head, KV-head and intermediate counts and two checksums of the q/k/v/o
  and gate/up/down weights) and raises on every rank, naming the first layer and ranks that differ.
- A :class:`~torch.nn.parallel.DistributedDataParallel` wrapper holds a gradient reducer whose buckets are
  sized for the old parameters and whose hooks sit on autograd's old gradient accumulators (surgery renews
  them); the next forward would fail with "Expected to have finished reduction in the prior iteration".
  :func:`rebuild_ddp` builds a new reducer inside the same wrapper object (the steps DDP takes when it is
  unpickled), so the training loop, ``Trainer.model_wrapped`` and accelerate keep valid references and
  nothing has to be re-prepared. Parameters stay the same objects (see :mod:`bpf_prune.surgery`), so each
  rank's optimizer carries its state in place, with the same kept indices on every rank.
- Engines that shard or flatten parameters (DeepSpeed at any ZeRO stage, FSDP and FSDP2, tensor-parallel
  DTensors, Megatron-LM, XLA) cannot follow a shape change: :func:`check_engine` refuses them up front, as it
  does DDP features with state sized for the old buckets (PowerSGD hooks, DDP's own mixed precision,
  delayed all-reduce, the compiled-autograd reducer).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from .groups import ATTENTION_SLOTS, MLP_SLOTS, base_linear, decoder_layers
from .surgery import SIZE_KEYS, layer_sizes

USE_INSTEAD = (
    "use DDP (accelerate config `distributed_type: MULTI_GPU`, or `accelerate launch --multi_gpu`, with no "
    "deepspeed_config / fsdp_config) or a single GPU"
)
UNSUPPORTED_DISTRIBUTED_TYPES = {
    "DEEPSPEED": "DeepSpeed keeps the parameters in flat partitioned buffers (any ZeRO stage)",
    "FSDP": "FSDP shards the parameters (flat parameters or DTensors)",
    "MEGATRON_LM": "Megatron-LM splits the layers across ranks",
    "XLA": "XLA compiles the graph for fixed shapes",
}
UNSUPPORTED_WRAPPERS = {
    "DeepSpeedEngine": UNSUPPORTED_DISTRIBUTED_TYPES["DEEPSPEED"],
    "FullyShardedDataParallel": UNSUPPORTED_DISTRIBUTED_TYPES["FSDP"],
}
CHECKSUM_RTOL = 1e-5
CHECKSUMS = ("sum |w|", "sum w^2")


def world_size() -> int:
    """Processes in the default group (1 when ``torch.distributed`` is not initialised)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def _collective_device() -> torch.device:
    """Where collectives run: the CPU for gloo/mpi, else the current accelerator (nccl and the like)."""
    backend = str(dist.get_backend())
    if "gloo" in backend or backend == "mpi":
        return torch.device("cpu")
    accelerator = torch.accelerator.current_accelerator()
    return torch.device(accelerator.type, torch.accelerator.current_device_index())


def scores_of_every_rank(score: Callable[[], list[torch.Tensor]]) -> list[torch.Tensor]:
    """``score()`` averaged over the ranks; if it raises on any rank, every rank raises (none is left waiting).

    The rank that failed re-raises its own error; the others raise ``RuntimeError`` naming it.
    """
    error = None
    try:
        scores = score()
    except Exception as caught:
        if world_size() == 1:
            raise
        error, scores = caught, []
    if world_size() > 1:
        device = _collective_device()
        flags = [torch.zeros(1, device=device) for _ in range(world_size())]
        dist.all_gather(flags, torch.tensor([float(error is not None)], device=device))
        if error is not None:
            raise error
        failed = [rank for rank, flag in enumerate(flags) if flag.item()]
        if failed:
            raise RuntimeError(
                f"bpf_prune: scoring the groups failed on rank(s) {failed} (see their error); every rank stops"
            )
    return average_across_ranks(scores)


def average_across_ranks(tensors: list[torch.Tensor]) -> list[torch.Tensor]:
    """The mean over the ranks of each tensor (one all-reduce); shapes, dtypes and devices are kept.

    Every rank must call it with tensors of the same shapes. Returns ``tensors`` as they are in one process.
    """
    if world_size() == 1 or not tensors:
        return tensors
    device = _collective_device()
    flat = torch.cat([t.detach().reshape(-1).to(device, torch.float32) for t in tensors])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= world_size()
    pieces = flat.split([t.numel() for t in tensors])
    return [p.view(t.shape).to(t.device, t.dtype) for p, t in zip(pieces, tensors, strict=True)]


def fingerprint(model: nn.Module, ratio: float) -> torch.Tensor:
    """``[ratio, then per decoder layer: heads, KV heads, intermediate size, sum |w|, sum w^2]`` (float64).

    The checksums run over the weights and biases of the layer's q/k/v/o and gate/up/down projections.
    """
    rows = []
    for block, sizes in zip(decoder_layers(model), layer_sizes(model), strict=True):
        linears = [
            base_linear(getattr(parent, name))
            for parent, slots in ((block.self_attn, ATTENTION_SLOTS), (block.mlp, MLP_SLOTS))
            for name, _ in slots
        ]
        tensors = [t.detach() for linear in linears for t in (linear.weight, linear.bias) if t is not None]
        norms = torch.stack(  # float32 reductions: 10x faster than float64 and within CHECKSUM_RTOL
            [torch.linalg.vector_norm(t, order, dtype=torch.float32) for t in tensors for order in (1, 2)]
        )
        absolute, norm = norms.double().cpu().view(-1, 2).T
        sums = torch.stack([absolute.sum(), norm.square().sum()])
        rows.append(torch.cat([torch.tensor([sizes[key] for key in SIZE_KEYS], dtype=torch.float64), sums]))
    return torch.cat([torch.tensor([float(ratio)], dtype=torch.float64), *rows])


def disagreement(fingerprints: list[torch.Tensor]) -> str | None:
    """What differs between the ranks' fingerprints (rank = list position), or None when they agree."""
    reference = fingerprints[0]
    width = len(SIZE_KEYS) + len(CHECKSUMS)
    for rank, other in enumerate(fingerprints[1:], start=1):
        if other[0] != reference[0]:
            return (
                f"rank 0 prunes to {reference[0].item():g} but rank {rank} to {other[0].item():g}: every "
                "rank must call prune_to with the same ratio at the same step"
            )
    for layer in range((len(reference) - 1) // width):
        start = 1 + layer * width
        for offset, key in enumerate(SIZE_KEYS):
            column = [int(f[start + offset]) for f in fingerprints]
            if len(set(column)) > 1:
                found = ", ".join(f"{value} on rank {rank}" for rank, value in enumerate(column))
                return f"decoder layer {layer} has {key} {found}"
        for offset, name in enumerate(CHECKSUMS, start=len(SIZE_KEYS)):
            column = torch.stack([f[start + offset] for f in fingerprints])
            if column.max() - column.min() > CHECKSUM_RTOL * column.abs().max():
                found = ", ".join(f"{value:.9g} on rank {rank}" for rank, value in enumerate(column.tolist()))
                return (
                    f"decoder layer {layer} has different kept weights ({name} = {found}): the replicas "
                    "diverged (is every rank's model wrapped in DDP and started from the same weights?)"
                )
    return None


def check_ranks_agree(model: nn.Module, ratio: float, when: str) -> None:
    """Raise ``RuntimeError`` on every rank if the ranks' models differ in sizes or kept weights (one all-gather).

    ``when`` ("before" / "after") names the event boundary in the message. No-op in one process.
    """
    if world_size() == 1:
        return
    local = fingerprint(model, ratio).to(_collective_device())
    gathered = [torch.empty_like(local) for _ in range(world_size())]
    dist.all_gather(gathered, local)
    problem = disagreement([f.cpu() for f in gathered])
    if problem is not None:
        raise RuntimeError(f"bpf_prune: the ranks disagree {when} pruning to {ratio:g}: {problem}")


def check_engine(module: nn.Module) -> None:
    """Raise ``NotImplementedError`` if ``module`` runs under an engine that cannot follow shape changes.

    Checks accelerate's distributed type (when accelerate is initialised), DTensor parameters, the wrapper's
    type, and DDP features whose state is sized for the old buckets; the message says what to use instead.
    """
    reason = _unsupported_distributed_type() or _unsupported_wrapper(module)
    if reason is not None:
        raise NotImplementedError(
            f"bpf_prune cannot prune during training here: {reason}, and pruning changes parameter shapes "
            f"after the model was wrapped; {USE_INSTEAD}"
        )


def _unsupported_distributed_type() -> str | None:
    try:
        from accelerate.state import AcceleratorState, is_initialized
    except ImportError:
        return None
    if not is_initialized():
        return None
    kind = AcceleratorState().distributed_type.name
    reason = UNSUPPORTED_DISTRIBUTED_TYPES.get(kind)
    return f"accelerate runs {kind}: {reason}" if reason else None


def _unsupported_wrapper(module: nn.Module) -> str | None:
    name = type(module).__name__
    if name in UNSUPPORTED_WRAPPERS:
        return f"the model is wrapped in {name}: {UNSUPPORTED_WRAPPERS[name]}"
    if not dist.is_available():
        return None
    from torch.distributed.tensor import DTensor

    if any(isinstance(p, DTensor) for p in module.parameters()):
        return "the parameters are DTensors (FSDP2 fully_shard or tensor parallelism), sharded across ranks"
    if not isinstance(module, DistributedDataParallel):
        return None
    stateful = [
        getattr(hook, "__qualname__", repr(hook))
        for hook, state in getattr(module, "_comm_hooks", [])
        if state is not None and not isinstance(state, dist.ProcessGroup)
    ]
    features = {
        f"DDP communication hook {', '.join(stateful)} keeps per-bucket state (use no hook or fp16/bf16)": stateful,
        "DDP's own mixed_precision casts into per-bucket buffers": module.mixed_precision is not None,
        "DDP's delay_all_reduce_named_params holds a flat gradient buffer": module._delay_all_reduce_params,
        "DDP's compiled-autograd python reducer registers its own hooks": module._use_python_reducer,
    }
    return next((feature for feature, used in features.items() if used), None)


def unwrap_ddp(model: nn.Module) -> tuple[DistributedDataParallel | None, nn.Module]:
    """``(wrapper, module)`` for a DDP-wrapped model, ``(None, model)`` otherwise."""
    if isinstance(model, DistributedDataParallel):
        return model, model.module
    return None, model


def rebuild_ddp(wrapper: DistributedDataParallel) -> None:
    """Give ``wrapper`` a new gradient reducer for its module's current parameters, in place.

    Takes the steps ``DistributedDataParallel.__setstate__`` takes (build the parameter list, bucket it, make
    the reducer and logger) after removing the old reducer's autograd hooks, sets ``static_graph`` up as
    from new (the first iteration records the graph again), and registers the stateless communication hooks
    (allreduce, fp16/bf16 compression) on the new reducer.
    Options (bucket sizes, ``find_unused_parameters``, ``gradient_as_bucket_view``, process group) are kept.
    Call it on every rank at the same point, with no backward pass in flight.
    """
    check_engine(wrapper)
    hooks = list(getattr(wrapper, "_comm_hooks", []))
    wrapper._remove_autograd_hooks()
    parameters, expect_sparse_gradient = wrapper._build_params_for_reducer()
    static_graph, wrapper.static_graph = wrapper.static_graph, False
    wrapper._ddp_init_helper(
        parameters,
        expect_sparse_gradient,
        wrapper._build_debug_param_to_name_mapping(parameters),
        static_graph,
    )
    if static_graph:  # also re-arms the delayed all-reduce of the first (graph-recording) iteration
        wrapper._set_static_graph()
    wrapper._has_rebuilt_buckets = False
    wrapper._comm_hooks = []
    for hook, state in hooks:
        wrapper.register_comm_hook(state, hook)
