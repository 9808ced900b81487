"""bpf_prune: structured Taylor pruning that physically shrinks a Hugging Face causal LM during training.

Depends on torch and transformers only. Typical use::

    from bpf_prune import BPFCallback, schedules
    cb = BPFCallback(schedule=schedules.bpf_sft_rl(target=0.3, sft_steps=200, rl_steps=900),
                     stage="rl", loss_fn=my_loss, importance="taylor")
    trainer = GRPOTrainer(model=model, reward_funcs=..., callbacks=[cb])   # or SFTTrainer, or Trainer

Plain loops use :class:`Pruner` directly (``pruner.prune_to(0.2, optimizer=opt)``).
"""

from . import schedules
from .calibration import calibration_batch, next_token_loss, next_token_losses, rollout_nll
from .callbacks import BPFCallback
from .groups import default_prunable_layers
from .io import load_pruned, save_uniform
from .pruner import PruneConfig, Pruner, PruneReport, count_parameters
from .schedules import PruneEvent, Schedule

__all__ = [
    "BPFCallback",
    "PruneConfig",
    "PruneEvent",
    "PruneReport",
    "Pruner",
    "Schedule",
    "calibration_batch",
    "count_parameters",
    "default_prunable_layers",
    "load_pruned",
    "next_token_loss",
    "next_token_losses",
    "rollout_nll",
    "save_uniform",
    "schedules",
]
