"""How much, where: ``Pruner.prune_to(ratio)`` removes the lowest-scoring groups up to a cumulative ratio.

``ratio`` is the fraction of the *prunable* parameters (q/k/v/o and gate/up/down of the prunable layers)
removed since the dense model, whose sizes ``config.bpf_dense`` records (:mod:`bpf_prune.surgery`): a model
saved and pruned again by a new :class:`Pruner` keeps counting from them. The options are
:class:`PruneConfig`'s: ``importance`` and ``taylor`` (:mod:`bpf_prune.importance`), ``mode``, what
``attention`` loses (:mod:`bpf_prune.groups`), the ``allocation`` of the ratio over the ``layers``
(``uniform``, ``sensitivity``, ``global``) and ``mlp_align``. A ``prune_to`` that ends farther than
:data:`RATIO_TOLERANCE` from its target warns; under ``torch.distributed`` it is a collective
(:mod:`bpf_prune.distributed`). How each option decides, and its measurements: docs/pruning.md.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import torch
from torch import nn

from . import distributed
from . import groups as coupling
from .importance import IMPORTANCE, TAYLOR_VARIANTS, LossFn, family_scores, weight_scores
from .optim import carry_state, check_carriable
from .surgery import slice_family, sync_config

MODES = ("structured", "unstructured")
DENSE_KEYS = ("num_attention_heads", "num_key_value_heads", "intermediate_size")
ALLOCATIONS = ("uniform", "sensitivity", "global")
RATIO_TOLERANCE = 0.01
"""A ``prune_to`` that ends farther than this from its target (as a fraction of the prunable parameters) warns."""


@dataclass
class PruneConfig:
    """What to score and how to spread the ratio (shared by :class:`Pruner` and :class:`BPFCallback`)."""

    importance: str = field(
        default="taylor", metadata={"help": f"Importance criterion, one of {IMPORTANCE}."}
    )
    taylor: str = field(
        default="param_first",
        metadata={
            "help": f"Taylor variant (LLM-Pruner names), one of {TAYLOR_VARIANTS}; param_first = paper."
        },
    )
    mode: str = field(
        default="structured",
        metadata={
            "help": "'structured' removes heads/channels physically; 'unstructured' masks single weights."
        },
    )
    attention: str = field(
        default="none",
        metadata={
            "help": "What attention loses: 'none' (MLP channels only), 'query_heads' (the same number of query "
            "heads from every KV group, KV heads kept), 'kv_groups' (whole KV groups: LLM-Pruner, the paper)."
        },
    )
    allocation: str = field(
        default="uniform",
        metadata={
            "help": "'uniform': same fraction in every prunable layer; 'sensitivity': per-layer fractions from "
            "the Taylor cost of a uniform cut; 'global': rank groups across layers."
        },
    )
    layers: str | list[int] = field(
        default="auto",
        metadata={
            "help": "Prunable decoder layers: 'auto' (the recorded ones, else all but the first 1/8 and last "
            "1/16 of the depth), 'all', or a list of layer indices."
        },
    )
    mlp_align: int = field(
        default=1,
        metadata={"help": "Kept intermediate sizes are multiples of this (256 for llama.cpp k-quants)."},
    )
    seed: int = field(default=0, metadata={"help": "Seed of the 'random' criterion."})

    def __post_init__(self):
        choices = {
            "importance": IMPORTANCE,
            "taylor": TAYLOR_VARIANTS,
            "mode": MODES,
            "attention": coupling.ATTENTION_UNITS,
            "allocation": ALLOCATIONS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r}: choose one of {allowed}")
        if not isinstance(self.mlp_align, int) or self.mlp_align < 1:
            raise ValueError(f"mlp_align={self.mlp_align!r}: must be a positive integer")

    @classmethod
    def from_options(cls, **options) -> PruneConfig:
        """Build from keyword options, naming any unknown one."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise TypeError(f"unknown pruning option(s) {unknown}; valid options are {sorted(known)}")
        return cls(**options)


@dataclass(frozen=True)
class PruneReport:
    """What one ``prune_to`` call did.

    ``removed`` maps layer -> ``"attention"`` (KV groups) / ``"query"`` (query heads) / ``"mlp"`` -> removed
    group indices in the numbering before the event (structured mode; empty in unstructured mode, where the
    masks tell). Parameter counts exclude masked
    weights and LoRA factors.
    """

    target: float
    ratio: float
    ratio_of_all: float
    params_before: int
    params_after: int
    removed: dict[int, dict[str, list[int]]]
    seconds: float

    def summary(self) -> str:
        kinds = {}
        for layer in self.removed.values():
            for kind, indices in layer.items():
                kinds[kind] = kinds.get(kind, 0) + len(indices)
        removed = self.params_before - self.params_after
        parts = (
            ", ".join(f"{count} {kind} groups" for kind, count in sorted(kinds.items()))
            or f"{removed:,} weights"
        )
        return (
            f"pruned to {self.ratio:.4f} of prunable params ({self.ratio_of_all:.4f} of all; target "
            f"{self.target:.4f}): removed {parts}; params {self.params_before:,} -> {self.params_after:,} "
            f"in {self.seconds:.2f} s"
        )

    def as_log(self) -> dict[str, float]:
        logs = {
            "prune/target": self.target,
            "prune/ratio": self.ratio,
            "prune/ratio_of_all": self.ratio_of_all,
            "prune/params": float(self.params_after),
            "prune/seconds": self.seconds,
        }
        for layer in self.removed.values():
            for kind, indices in layer.items():
                logs[f"prune/removed_{kind}"] = logs.get(f"prune/removed_{kind}", 0.0) + len(indices)
        return logs


def count_parameters(model: nn.Module) -> int:
    """Parameters of the base model (LoRA factors excluded; tied weights counted once)."""
    return sum(p.numel() for name, p in coupling.base_model(model).named_parameters() if "lora_" not in name)


def _round_half_up(value: float) -> int:
    return math.floor(value + 0.5)


def _attention(pruned: tuple[coupling.Family, ...]) -> coupling.Family | None:
    """The attention-side family among a layer's pruned families, if any."""
    return pruned[0] if len(pruned) == 2 else None


def _keep(family: coupling.Family, score: torch.Tensor, count: int) -> torch.Tensor:
    """Sorted indices of the ``count`` best-scoring groups, the same number from every block of ``family``."""
    per_block = count // family.blocks
    blocks = score.view(family.blocks, -1)
    best = blocks.argsort(dim=1, descending=True, stable=True)[:, :per_block]
    return (best + torch.arange(family.blocks).view(-1, 1) * blocks.shape[1]).view(-1).sort().values


def _unit_scores(family: coupling.Family, score: torch.Tensor) -> torch.Tensor:
    """Scores of the family's removal units, cheapest first: the ``j``-th cheapest group of every block."""
    return score.view(family.blocks, -1).sort(dim=1).values.sum(dim=0)


class Pruner:
    """Score and remove groups of a causal LM; works in any training loop.

    ``loss_fn(model)`` returns the loss to score with (needed for ``importance='taylor'``). Pass the training
    optimizer to :meth:`prune_to` so its state follows the weights; in unstructured mode call
    :meth:`apply_masks` after every optimizer step. Under DDP pass the ``DistributedDataParallel`` wrapper as
    ``model``: the pruner works on its module (``loss_fn`` gets the module) and rebuilds the wrapper's
    reducer after every cut.
    """

    def __init__(
        self, model: nn.Module, loss_fn: LossFn | None = None, config: PruneConfig | None = None, **options
    ):
        if config is not None and options:
            raise TypeError("pass either config=PruneConfig(...) or keyword options, not both")
        self.config = config or PruneConfig.from_options(**options)
        if self.config.importance == "taylor" and loss_fn is None:
            raise ValueError("importance='taylor' needs loss_fn(model) -> loss tensor")
        distributed.check_engine(model)
        self.wrapper, model = distributed.unwrap_ddp(model)
        self.model = model
        self.loss_fn = loss_fn
        self.generator = torch.Generator().manual_seed(self.config.seed)
        self.model_config = coupling.base_model(model).config
        num_layers = len(coupling.decoder_layers(model))
        record = getattr(self.model_config, "bpf_dense", None)
        if self.config.mode == "structured" and record is not None:
            recorded = record["prunable_layers"]
            if self.config.layers != "auto" and coupling.resolve_layers(self.config.layers, num_layers) != list(
                recorded
            ):
                raise ValueError(
                    f"layers={self.config.layers!r}, but this model was pruned with prunable layers {recorded}: "
                    "pass layers='auto' to continue counting from its dense sizes"
                )
            self.layers = list(recorded)
            self.dense = {key: record[key] for key in DENSE_KEYS}
        else:
            self.layers = coupling.resolve_layers(self.config.layers, num_layers)
            self.dense = {key: getattr(self.model_config, key) for key in DENSE_KEYS}
        self.masks: dict[nn.Module, torch.Tensor] = {}
        if self.config.mode == "unstructured":
            self.modules = [
                slot.module for family in coupling.families(model, self.layers, "kv_groups") for slot in family.slots
            ]
            if any(coupling.lora_adapters(module) for module in self.modules):
                raise ValueError(
                    "unstructured mode needs full fine-tuning: LoRA deltas would refill the masked weights "
                    "(merge the adapters first or use mode='structured')"
                )
            # Exact zeros count as already pruned, so an SFT-stage mask survives save/load into RL.
            self.masks = {m: coupling.base_linear(m).weight.detach() != 0 for m in self.modules}

    # ----------------------------------------------------------------- accounting
    def _layer_families(self) -> list[coupling.LayerFamilies]:
        return [coupling.layer_families(self.model, index) for index in self.layers]

    def _dense_params(self, layer: coupling.LayerFamilies) -> tuple[int, int]:
        """``(attention, mlp)`` prunable parameters of ``layer`` at the dense sizes."""
        dim = coupling.head_dim(self.model_config)
        rows = {
            "q_proj": self.dense["num_attention_heads"] * dim,
            "o_proj": self.dense["num_attention_heads"] * dim,
            "k_proj": self.dense["num_key_value_heads"] * dim,
            "v_proj": self.dense["num_key_value_heads"] * dim,
        }
        attention = sum(slot.params_per_element() * rows[slot.name] for slot in layer.attention.slots)
        mlp = sum(slot.params_per_element() * self.dense["intermediate_size"] for slot in layer.mlp.slots)
        return attention, mlp

    @staticmethod
    def _params(family: coupling.Family) -> int:
        return family.count * family.params_per_group()

    def prunable_counts(self) -> tuple[int, int]:
        """``(dense, current)`` number of prunable parameters."""
        if self.config.mode == "unstructured":
            dense = sum(mask.numel() for mask in self.masks.values())
            return dense, sum(int(mask.sum()) for mask in self.masks.values())
        layers = self._layer_families()
        dense = sum(sum(self._dense_params(layer)) for layer in layers)
        return dense, sum(self._params(layer.attention) + self._params(layer.mlp) for layer in layers)

    @property
    def ratio(self) -> float:
        """Cumulative fraction of prunable parameters removed so far."""
        dense, current = self.prunable_counts()
        return 1 - current / dense

    def _remaining_parameters(self) -> int:
        if self.config.mode == "unstructured":
            masked = sum(int((~mask).sum()) for mask in self.masks.values())
            return count_parameters(self.model) - masked
        return count_parameters(self.model)

    # ----------------------------------------------------------------- pruning
    def prune_to(self, ratio: float, optimizer: torch.optim.Optimizer | None = None) -> PruneReport:
        """Remove the lowest-scoring groups until ``ratio`` of the prunable parameters is gone (cumulative)."""
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0 <= ratio < 1:
            raise ValueError(
                f"ratio={ratio!r}: must be a number in [0, 1) (the fraction of prunable params removed)"
            )
        start = time.perf_counter()
        distributed.check_ranks_agree(self.model, ratio, "before")
        before = self._remaining_parameters()
        dense_prunable, _ = self.prunable_counts()
        removed = {}
        if self.config.mode == "unstructured":
            self._mask_to(ratio)
        else:
            removed = self._remove_to(ratio, optimizer)
        distributed.check_ranks_agree(self.model, ratio, "after")
        if removed and self.wrapper is not None:
            distributed.rebuild_ddp(self.wrapper)
        after = self._remaining_parameters()
        reached = self.ratio
        if after == before and ratio < reached - 1e-6:
            warnings.warn(
                f"prune_to({ratio}): the model is already pruned to {reached:.4f}; nothing removed",
                stacklevel=2,
            )
        elif abs(reached - ratio) > RATIO_TOLERANCE:
            warnings.warn(
                f"prune_to({ratio}) reached {reached:.4f} of the prunable parameters, "
                f"{'short of' if reached < ratio else 'past'} the target by more than {RATIO_TOLERANCE}: "
                f"attention={self.config.attention!r} cuts attention in whole units (or not at all), every "
                "pruned layer keeps at least one unit and one MLP block, and kept MLP sizes are multiples of "
                f"mlp_align={self.config.mlp_align}",
                stacklevel=2,
            )
        dense_all = after + dense_prunable - self.prunable_counts()[1]
        return PruneReport(
            target=float(ratio),
            ratio=self.ratio,
            ratio_of_all=1 - after / dense_all,
            params_before=before,
            params_after=after,
            removed=removed,
            seconds=time.perf_counter() - start,
        )

    def _layer_counts(self, layer: coupling.LayerFamilies, attention: coupling.Family | None, ratio: float) -> list[int]:
        """Kept groups of ``[attention (if pruned), mlp]`` for ``layer`` to lose ``ratio`` of its dense params.

        Attention keeps whole units (one group per block), the count nearest to the ratio, at least one, and
        never so few that the MLP, which cannot grow back after an earlier event, would have to exceed its
        current size: that would overshoot the ratio. The MLP makes up the rest.
        """
        dense_attention, dense_mlp = self._dense_params(layer)
        budget = (1 - ratio) * (dense_attention + dense_mlp)
        mlp, mlp_pp = layer.mlp, layer.mlp.params_per_group()
        kept = self._params(layer.attention)
        counts = []
        if attention is not None:
            unit = attention.blocks * attention.params_per_group()
            fixed = kept - self._params(attention)  # k/v rows when query heads go
            nearest = _round_half_up(((1 - ratio) * dense_attention - fixed) / unit)
            least = math.ceil((budget - self._params(mlp) - fixed) / unit - 1e-9)
            units = min(max(nearest, least, 1), attention.count // attention.blocks)
            kept = fixed + units * unit
            counts.append(units * attention.blocks)
        return [*counts, self._align(max(budget - kept, 0) / mlp_pp, mlp.count)]

    def _align(self, keep: float, current: int) -> int:
        """Round a kept MLP size to the nearest multiple of ``mlp_align``, within ``[align, current]``."""
        align = self.config.mlp_align
        return min(max(_round_half_up(keep / align) * align, min(align, current)), current)

    def _least_params(self, layer: coupling.LayerFamilies, pruned: tuple[coupling.Family, ...]) -> int:
        """Prunable parameters ``layer`` keeps with every pruned family at its minimum."""
        kept = self._params(layer.attention) + self._params(layer.mlp)
        for family in pruned:
            least = family.blocks if family.kind != "mlp" else min(self.config.mlp_align, family.count)
            kept -= (family.count - least) * family.params_per_group()
        return kept

    def _sensitivity_ratios(self, layers, chosen, scores, ratio: float) -> list[float]:
        """Per-layer ratios ``r_l ~ 1 / (Taylor cost of a uniform cut)``, scaled to lose ``ratio`` in total."""
        weights, floors, ceilings, sizes = [], [], [], []
        for layer, pruned, layer_scores in zip(layers, chosen, scores, strict=True):
            dense = sum(self._dense_params(layer))
            current = self._params(layer.attention) + self._params(layer.mlp)
            # price the cut of `ratio` of what the layer has now
            counts = self._layer_counts(layer, _attention(pruned), 1 - (1 - ratio) * current / dense)
            cost = sum(
                float(score.sum() - score[_keep(family, score, count)].sum())
                for family, score, count in zip(pruned, layer_scores, counts, strict=True)
            )
            weights.append(1 / max(cost, 1e-30))
            floors.append(1 - current / dense)
            ceilings.append(1 - self._least_params(layer, pruned) / dense)
            sizes.append(dense)
        weights, floors, ceilings, sizes = (
            torch.tensor(v, dtype=torch.float64) for v in (weights, floors, ceilings, sizes)
        )

        def ratios(scale: float) -> torch.Tensor:
            return torch.minimum(torch.maximum(scale * weights, floors), ceilings)

        low, high = 0.0, float((ceilings / weights).max())
        for _ in range(100):  # bisection: the total removed grows with the scale
            middle = (low + high) / 2
            low, high = (
                (middle, high) if (ratios(middle) * sizes).sum() < ratio * sizes.sum() else (low, middle)
            )
        return ratios(high).tolist()

    def _global_counts(self, families: list[coupling.Family], scores: list[torch.Tensor], ratio: float) -> list[int]:
        dense = sum(sum(self._dense_params(layer)) for layer in self._layer_families())
        excess = self.prunable_counts()[1] - (1 - ratio) * dense
        units = [f.count // f.blocks for f in families]
        minimum = [1 if f.kind != "mlp" else min(self.config.mlp_align, f.count) for f in families]
        sizes = [f.blocks * f.params_per_group() for f in families]
        density = torch.cat(
            [_unit_scores(f, s) / size for f, s, size in zip(families, scores, sizes, strict=True)]
        )
        owner = torch.cat([torch.full((n,), i) for i, n in enumerate(units)])
        for index in density.argsort(stable=True).tolist():
            if excess <= 0:
                break
            family = int(owner[index])
            # skip a unit at its family's minimum, or one that would overshoot more than it closes
            if units[family] > minimum[family] and sizes[family] - excess <= excess:
                units[family] -= 1
                excess -= sizes[family]
        return [
            self._align(count, family.count) if family.kind == "mlp" else count * family.blocks
            for count, family in zip(units, families, strict=True)
        ]

    def _remove_to(self, ratio: float, optimizer) -> dict[int, dict[str, list[int]]]:
        layers = self._layer_families()
        chosen = [coupling.pruned_families(layer, self.config.attention) for layer in layers]
        families = [family for group in chosen for family in group]
        if optimizer is not None:  # an event is all or nothing: refuse before any weight is cut
            check_carriable(optimizer, [p for f in families for s in f.slots for p in s.module.parameters()])
        if self.config.allocation == "uniform":
            counts = [
                count
                for layer, group in zip(layers, chosen, strict=True)
                for count in self._layer_counts(layer, _attention(group), ratio)
            ]
            if counts == [f.count for f in families]:
                return {}
            scores = self._family_scores(families)
        else:
            dense, current = self.prunable_counts()
            if current <= (1 - ratio) * dense:
                return {}
            scores = self._family_scores(families)
            if self.config.allocation == "global":
                counts = self._global_counts(families, scores, ratio)
            else:
                grouped, start = [], 0
                for group in chosen:
                    grouped.append(scores[start : start + len(group)])
                    start += len(group)
                ratios = self._sensitivity_ratios(layers, chosen, grouped, ratio)
                counts = [
                    count
                    for layer, group, layer_ratio in zip(layers, chosen, ratios, strict=True)
                    for count in self._layer_counts(layer, _attention(group), layer_ratio)
                ]
        removed: dict[int, dict[str, list[int]]] = {}
        cuts = []
        for family, score, count in zip(families, scores, counts, strict=True):
            if count == family.count:
                continue
            keep = _keep(family, score, count)
            drop = torch.ones(family.count, dtype=torch.bool)
            drop[keep] = False
            removed.setdefault(family.layer, {})[family.kind] = drop.nonzero().view(-1).tolist()
            cuts += slice_family(family, keep)
        if optimizer is not None:
            carry_state(optimizer, cuts)
        if not hasattr(self.model_config, "bpf_dense"):
            self.model_config.bpf_dense = {**self.dense, "prunable_layers": self.layers}
        sync_config(self.model)
        return removed

    def _family_scores(self, families: Sequence[coupling.Family]) -> list[torch.Tensor]:
        c = self.config
        return distributed.scores_of_every_rank(
            lambda: family_scores(self.model, families, self.loss_fn, c.importance, c.taylor, self.generator)
        )

    # ----------------------------------------------------------------- unstructured
    def _mask_to(self, ratio: float) -> None:
        masks = list(self.masks.values())
        zeros = [int((~mask).sum()) for mask in masks]
        total = _round_half_up(ratio * sum(mask.numel() for mask in masks))
        targets = [_round_half_up(ratio * mask.numel()) for mask in masks]
        if self.config.allocation == "global" and total <= sum(zeros):
            return
        if self.config.allocation == "uniform" and all(t <= z for t, z in zip(targets, zeros, strict=True)):
            return
        c = self.config
        scores = distributed.scores_of_every_rank(
            lambda: weight_scores(
                self.model, self.modules, self.loss_fn, c.importance, c.taylor, self.generator
            )
        )
        # Already-masked weights sort first, so masks only ever grow.
        scores = [
            s.float().masked_fill(~m, -math.inf).flatten().cpu() for s, m in zip(scores, masks, strict=True)
        ]
        if self.config.allocation == "uniform":
            for mask, score, target in zip(masks, scores, targets, strict=True):
                mask.view(-1)[score.argsort(stable=True)[:target].to(mask.device)] = False
        else:
            chosen = torch.cat(scores).argsort(stable=True)[:total]
            offset = 0
            for mask in masks:
                mine = chosen[(chosen >= offset) & (chosen < offset + mask.numel())] - offset
                mask.view(-1)[mine.to(mask.device)] = False
                offset += mask.numel()
        self.apply_masks()

    def apply_masks(self) -> None:
        """Zero the masked weights again (unstructured mode; call after every optimizer step)."""
        with torch.no_grad():
            for module, mask in self.masks.items():
                coupling.base_linear(module).weight.masked_fill_(~mask, 0)
