"""Pruning under torch.distributed: two real gloo processes (fast), and an SFT job under accelerate launch (slow).

The fast tests share one pair of processes spawned by torch.multiprocessing; every rank runs the scenarios
below and saves what it saw, and the tests compare the ranks' records.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from datetime import timedelta
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

WORLD = 2
REPO = Path(__file__).resolve().parents[2]


def _tokens(seed: int) -> torch.Tensor:
    return torch.randint(0, 128, (2, 12), generator=torch.Generator().manual_seed(seed))


def _train_step(ddp, optimizer, tokens) -> float:
    loss = ddp(input_ids=tokens, labels=tokens).loss
    loss.backward()
    optimizer.step()
    optimizer.zero_grad()
    return loss.item()


def _error(call) -> str | None:
    try:
        call()
    except (RuntimeError, NotImplementedError, ValueError) as error:
        return f"{type(error).__name__}: {error}"
    return None


def scenario_averaging(rank):
    from bpf_prune.distributed import average_across_ranks

    first, second = torch.full((2, 3), rank + 1.0), torch.arange(4, dtype=torch.float64) * (rank + 1)
    return {"mean": average_across_ranks([first, second]), "input_kept": bool((first == rank + 1).all())}


def scenario_agreement(rank):
    from prune_helpers import tiny_model

    from bpf_prune.distributed import check_ranks_agree
    from bpf_prune.groups import layer_families
    from bpf_prune.surgery import slice_family

    model = tiny_model("qwen2", layers=2)
    errors = {
        "same": _error(lambda: check_ranks_agree(model, 0.2, "after")),
        "ratio": _error(lambda: check_ranks_agree(model, 0.2 if rank == 0 else 0.3, "before")),
    }
    drifted = tiny_model("qwen2", layers=2)
    if rank == 1:
        with torch.no_grad():
            drifted.model.layers[1].mlp.up_proj.weight[0, 0] += 0.1
    errors["weights"] = _error(lambda: check_ranks_agree(drifted, 0.2, "after"))
    cut = tiny_model("qwen2", layers=2)
    if rank == 1:
        slice_family(layer_families(cut, 0).mlp, torch.arange(63))
    errors["sizes"] = _error(lambda: check_ranks_agree(cut, 0.2, "after"))
    return errors


def scenario_one_rank_fails_to_score(rank):
    from prune_helpers import tiny_model

    from bpf_prune import Pruner, next_token_loss

    healthy = next_token_loss({"input_ids": _tokens(rank)})

    def loss_fn(model):
        if rank == 1:
            raise RuntimeError("no batch has been scored yet")
        return healthy(model)

    pruner = Pruner(tiny_model("qwen2", layers=2), loss_fn, layers="all")
    return _error(lambda: pruner.prune_to(0.3))


def scenario_ddp_pruning(rank):
    """Each rank scores its own calibration batch and trains on its own data, through DDP."""
    from prune_helpers import tiny_model
    from torch.nn.parallel import DistributedDataParallel

    from bpf_prune import Pruner, next_token_loss
    from bpf_prune.distributed import fingerprint
    from bpf_prune.groups import families
    from bpf_prune.importance import family_scores

    model = tiny_model("qwen2", layers=2).train()
    ddp = DistributedDataParallel(model)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    _train_step(ddp, optimizer, _tokens(100 + rank))
    calibration = next_token_loss({"input_ids": _tokens(rank)})
    pruner = Pruner(ddp, calibration, layers="all", attention="query_heads")
    local = family_scores(model, families(model, pruner.layers, "query_heads"), calibration)
    report = pruner.prune_to(0.3, optimizer=optimizer)
    weight = model.model.layers[1].mlp.down_proj.weight
    after_event = weight.detach().clone()
    losses = [_train_step(ddp, optimizer, _tokens(200 + 10 * step + rank)) for step in range(2)]
    state_shapes = [
        (tuple(param.shape), tuple(entry["exp_avg"].shape)) for param, entry in optimizer.state.items()
    ]
    return {
        "local_scores": local,
        "removed": report.removed,
        "ratio": report.ratio,
        "after_event": after_event,
        "end": weight.detach().clone(),
        "losses": losses,
        "fingerprint": fingerprint(model, 0.3),
        "state_shapes": state_shapes,
        "same_wrapper_trains": ddp.module is model,
    }


def scenario_ddp_options(rank):
    from prune_helpers import tiny_model
    from torch.distributed.algorithms.ddp_comm_hooks import default_hooks, powerSGD_hook
    from torch.nn.parallel import DistributedDataParallel

    from bpf_prune import Pruner
    from bpf_prune.distributed import fingerprint

    def prune_and_train(ddp, optimizer):
        _train_step(ddp, optimizer, _tokens(300 + rank))
        Pruner(ddp, importance="magnitude", layers="all").prune_to(0.25, optimizer=optimizer)
        weight = ddp.module.model.layers[0].mlp.up_proj.weight
        cut = weight.detach().clone()
        _train_step(ddp, optimizer, _tokens(310 + rank))
        return {"fingerprint": fingerprint(ddp.module, 0.25), "trained": not torch.equal(cut, weight)}

    hooked = DistributedDataParallel(tiny_model("llama", layers=2).train())
    hooked.register_comm_hook(None, default_hooks.fp16_compress_hook)
    hooked_run = prune_and_train(hooked, torch.optim.SGD(hooked.parameters(), lr=0.05, momentum=0.9))
    static = DistributedDataParallel(
        tiny_model("mistral", layers=2).train(), static_graph=True, gradient_as_bucket_view=True
    )
    static_run = prune_and_train(static, torch.optim.AdamW(static.parameters(), lr=1e-2))
    powersgd = DistributedDataParallel(tiny_model("llama", layers=2))
    powersgd.register_comm_hook(powerSGD_hook.PowerSGDState(None), powerSGD_hook.powerSGD_hook)
    return {
        "hook_after_rebuild": hooked._get_ddp_logging_data().get("comm_hook"),
        "fp16_hook": hooked_run,
        "static_graph": static_run,
        "powersgd": _error(lambda: Pruner(powersgd, importance="magnitude")),
    }


def scenario_sharded_engines(rank):
    from prune_helpers import tiny_model
    from torch.distributed.fsdp import fully_shard
    from transformers import TrainerControl, TrainerState, TrainingArguments

    from bpf_prune import BPFCallback, Pruner, schedules

    sharded = tiny_model("qwen2", layers=2)
    for layer in sharded.model.layers:
        fully_shard(layer)
    fully_shard(sharded)
    bpf = BPFCallback(schedules.sft_stage(0.2, sft_steps=10), stage="sft", importance="magnitude")
    # TrainingArguments reads the world from the environment that accelerate launch / torchrun would set
    os.environ.update(
        RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD), LOCAL_WORLD_SIZE=str(WORLD)
    )
    args = TrainingArguments("unused", use_cpu=True, report_to="none")
    begin = lambda model: bpf.on_train_begin(args, TrainerState(max_steps=10), TrainerControl(), model=model)  # noqa: E731
    return {
        "pruner_fsdp2": _error(lambda: Pruner(sharded, importance="magnitude")),
        "callback_fsdp2": _error(lambda: begin(sharded)),
        "callback_unattached": _error(lambda: begin(tiny_model("qwen2", layers=2))),
        "world_size": args.world_size,
    }


SCENARIOS = {
    "averaging": scenario_averaging,
    "agreement": scenario_agreement,
    "one_rank_fails": scenario_one_rank_fails_to_score,
    "ddp_pruning": scenario_ddp_pruning,
    "ddp_options": scenario_ddp_options,
    "sharded_engines": scenario_sharded_engines,
}


def _rank_main(rank: int, store: str, out: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"file://{store}", rank=rank, world_size=WORLD, timeout=timedelta(seconds=60)
    )
    try:
        results = {name: scenario(rank) for name, scenario in SCENARIOS.items()}
    finally:
        dist.destroy_process_group()
    torch.save(results, f"{out}/rank{rank}.pt")


@pytest.fixture(scope="module")
def ranks(tmp_path_factory):
    """What each of two gloo ranks recorded in the scenarios (list index = rank)."""
    folder = tmp_path_factory.mktemp("gloo")
    mp.start_processes(
        _rank_main, args=(str(folder / "store"), str(folder)), nprocs=WORLD, start_method="spawn"
    )
    return [torch.load(folder / f"rank{rank}.pt", weights_only=False) for rank in range(WORLD)]


def test_average_across_ranks_is_the_mean_with_shapes_and_dtypes_kept(ranks):
    for record in ranks:
        first, second = record["averaging"]["mean"]
        assert first.shape == (2, 3) and torch.equal(first, torch.full((2, 3), 1.5))
        assert second.dtype == torch.float64 and torch.equal(second, torch.arange(4) * 1.5)
        assert record["averaging"]["input_kept"]


def test_agreement_check_names_what_differs_on_every_rank(ranks):
    for record in ranks:
        errors = record["agreement"]
        assert errors["same"] is None
        assert errors["ratio"] == (
            "RuntimeError: bpf_prune: the ranks disagree before pruning to "
            f"{0.2 if record is ranks[0] else 0.3:g}: rank 0 prunes to 0.2 but rank 1 to 0.3: every rank must "
            "call prune_to with the same ratio at the same step"
        )
        assert "decoder layer 1 has different kept weights (sum |w| = " in errors["weights"]
        assert "the replicas diverged" in errors["weights"]
        assert errors["sizes"].endswith("decoder layer 0 has intermediate_size 64 on rank 0, 63 on rank 1")


def test_a_loss_that_fails_on_one_rank_stops_every_rank(ranks):
    assert ranks[1]["one_rank_fails"] == "RuntimeError: no batch has been scored yet"
    assert ranks[0]["one_rank_fails"] == (
        "RuntimeError: bpf_prune: scoring the groups failed on rank(s) [1] (see their error); every rank stops"
    )


def _lowest(scores: torch.Tensor, count: int, blocks: int = 1) -> list[int]:
    """The ``count`` lowest scores, the same number from each of ``blocks`` equal blocks."""
    size = len(scores) // blocks
    per_block = [
        scores[b * size : (b + 1) * size].argsort(stable=True)[: count // blocks] for b in range(blocks)
    ]
    return sorted(int(i) + b * size for b, chosen in enumerate(per_block) for i in chosen)


def test_ranks_remove_the_groups_of_their_averaged_scores(ranks):
    first, second = (record["ddp_pruning"] for record in ranks)
    assert first["removed"] == second["removed"] and first["removed"]
    layers = sorted(first["removed"])
    kinds = [(layer, kind) for layer in layers for kind in ("query", "mlp")]
    assert all(set(first["removed"][layer]) == {"query", "mlp"} for layer in layers)
    alone = []  # what each rank would have removed from its own scores
    for (layer, kind), mine, theirs in zip(kinds, first["local_scores"], second["local_scores"], strict=True):
        removed = first["removed"][layer][kind]
        blocks = 2 if kind == "query" else 1  # query heads go evenly from the 2 KV groups
        assert _lowest((mine + theirs) / 2, len(removed), blocks) == removed
        alone.append(_lowest(mine, len(removed), blocks) != _lowest(theirs, len(removed), blocks))
    assert any(alone)


def test_ddp_keeps_the_ranks_in_sync_after_the_cut_and_the_pruned_weights_train(ranks):
    first, second = (record["ddp_pruning"] for record in ranks)
    # different data on each rank and identical weights afterwards: the rebuilt reducer averaged the gradients
    assert torch.equal(first["fingerprint"], second["fingerprint"])
    assert torch.equal(first["end"], second["end"])
    for record in (first, second):
        assert record["after_event"].shape[1] < 64 and record["ratio"] == pytest.approx(0.3, abs=0.05)
        assert record["end"].shape == record["after_event"].shape
        assert not torch.equal(record["end"], record["after_event"])
        assert all(math.isfinite(loss) for loss in record["losses"])
        assert all(param == state for param, state in record["state_shapes"])
        assert record["same_wrapper_trains"]


def test_rebuilt_ddp_keeps_its_options_and_refuses_stateful_comm_hooks(ranks):
    first, second = (record["ddp_options"] for record in ranks)
    assert first["hook_after_rebuild"] == "fp16_compress_hook"
    for run in ("fp16_hook", "static_graph"):
        assert torch.equal(first[run]["fingerprint"], second[run]["fingerprint"])
        assert first[run]["trained"] and second[run]["trained"]
    assert "DDP communication hook powerSGD_hook keeps per-bucket state" in first["powersgd"]
    assert first["powersgd"].startswith("NotImplementedError") and "use DDP" in first["powersgd"]


def test_sharded_engines_and_an_unattached_callback_fail_at_the_start(ranks):
    for record in ranks:
        errors = record["sharded_engines"]
        assert record["sharded_engines"]["world_size"] == WORLD
        for key in ("pruner_fsdp2", "callback_fsdp2"):
            assert errors[key].startswith("NotImplementedError: bpf_prune cannot prune during training here")
            assert "DTensors (FSDP2 fully_shard or tensor parallelism)" in errors[key]
            assert "use DDP" in errors[key] and "or a single GPU" in errors[key]
        assert errors["callback_unattached"] == (
            "ValueError: BPFCallback with 2 processes needs the trainer's DDP wrapper, which callbacks do not "
            "receive: call callback.attach(trainer) before trainer.train()"
        )


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("options", "event_step"),
    [(("--stage", "sft"), 3), (("--stage", "rl", "--lora"), 4)],  # GRPO: the next generation boundary
    ids=["sft", "grpo-lora"],
)
def test_training_under_accelerate_launch_prunes_the_same_groups_on_both_ranks(tmp_path, options, event_step):
    record = tmp_path / "ranks"
    command = [
        *(sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", str(WORLD)),
        *("--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no"),
        *("--main_process_port", str(_free_port())),
        str(REPO / "examples" / "distributed_sft_pruning.py"),
        *("--tiny", "--cpu", "--steps", "6", "--prune-step", "3", "--ratio", "0.3", *options),
        *("--learning-rate", "5e-3", "--output", str(tmp_path / "run"), "--record", str(record)),
    ]
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    done = subprocess.run(command, env=environment, capture_output=True, text=True, timeout=240)
    written = sorted(path.name for path in record.glob("*.json")) if record.is_dir() else []
    # an abort after both records are written is a teardown failure, before it a training one
    assert done.returncode == 0, (
        f"exit {done.returncode}; records written: {written}\n"
        f"stdout (end):\n{done.stdout[-3000:]}\nstderr (end):\n{done.stderr[-8000:]}"
    )
    ranks = [json.loads((record / f"rank{rank}.json").read_text()) for rank in range(WORLD)]
    assert [r["distributed_type"] for r in ranks] == ["DistributedType.MULTI_CPU"] * WORLD
    assert [r["world_size"] for r in ranks] == [WORLD] * WORLD
    first, second = ranks
    assert [e["step"] for e in first["prune_log"]] == [event_step] == [e["step"] for e in second["prune_log"]]
    assert first["removed"] == second["removed"] and first["removed"][0]
    for step in map(str, range(1, 7)):  # every step: same sizes and bit-identical weights on both ranks
        assert first["steps"][step] == second["steps"][step]
    steps = first["steps"]
    before, at = steps[str(event_step - 1)], steps[str(event_step)]
    assert at["pruned_weight_shape"][1] < before["pruned_weight_shape"][1] == 64
    after = [steps[str(step)]["pruned_weight"] for step in range(event_step, 7)]
    assert len(set(after)) == len(after)  # the pruned weights keep training after the event
    losses = [first["losses"][str(step)] for step in range(event_step + 1, 7)]
    assert all(math.isfinite(loss) for loss in losses)
