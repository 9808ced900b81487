"""What long runs meet: a second launch on a run folder (refused while the first lives, not after it was
killed), an unreadable newest checkpoint (set aside, the run resumes from the one before and ends as an
uninterrupted run), a reward worker killed during GRPO (replaced, the answers unchanged)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from test_run import QUICK, assert_same_model

from bpf_train import cli
from bpf_train.config import resolve
from bpf_train.lock import LOCK, FolderLocked, run_lock
from bpf_train.run import prepare_folder, run
from bpf_train.stages import resume_point
from racellm_env.pool import EnvPool, SimulationCrash

sys.path.append(str(Path(__file__).parents[1] / "racellm_env"))  # the pool's own tests kill its workers
from test_pool import kill_workers

HOLD = """import sys, time
from bpf_train.lock import run_lock
with run_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(600)
"""


def holder(folder) -> subprocess.Popen:
    """Another process that holds ``folder``'s lock (until it is killed)."""
    process = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline() == "held\n"
    return process


def stop(process: subprocess.Popen) -> None:
    process.kill()
    process.wait()


def quick(folder, model, **extra):
    return resolve(overrides={**QUICK, "recipe": "dense", "target": 0.0, "model": str(model),
                              "run_dir": str(folder), **extra})  # fmt: skip


def test_a_second_training_command_on_a_live_runs_folder_is_refused_before_anything_is_deleted(tmp_path, capsys):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "sft").mkdir()
    (folder / "sft" / "weights").write_text("the first run's")
    first = holder(folder)
    try:
        code = cli.main(["run", "--model", "missing-model", "--run-dir", str(folder), "--overwrite"])
        error = capsys.readouterr().err
        assert code == 2 and f"in use by another training process (PID {first.pid} on " in error
        assert f"-c {folder})" in error  # its command line (python -c ... folder)
        assert (folder / "sft" / "weights").read_text() == "the first run's"
        with pytest.raises(FolderLocked, match=f"PID {first.pid}"):
            prepare_folder(quick(folder, "missing-model", overwrite=True))
    finally:
        stop(first)


def test_a_lock_left_by_a_killed_process_does_not_block(tmp_path):
    folder = tmp_path / "run"
    killed = holder(folder)
    stop(killed)  # SIGKILL: its record stays, its flock went with it
    assert json.loads((folder / LOCK).read_text())["pid"] == killed.pid
    config = quick(folder, "missing-model")
    assert prepare_folder(config) == folder and (folder / "config.yaml").is_file()
    assert not (folder / LOCK).exists()  # removed by the process that let go of it


def test_a_process_may_take_its_own_lock_again_and_it_is_gone_once_let_go(tmp_path):
    folder = tmp_path / "run"
    with run_lock(folder):
        with run_lock(folder):
            record = json.loads((folder / LOCK).read_text())
        assert record["pid"] == os.getpid() and (folder / LOCK).exists()
        other = subprocess.run([sys.executable, "-c", HOLD, str(folder)], capture_output=True, text=True)
        assert other.returncode == 1 and f"PID {os.getpid()}" in other.stderr
    assert not (folder / LOCK).exists()


def test_a_stage_whose_checkpoints_are_all_unreadable_starts_over_and_says_so(tmp_path, tiny_model_dir):
    for step in (2, 4, 6):
        checkpoint = tmp_path / f"checkpoint-{step}"
        shutil.copytree(tiny_model_dir, checkpoint)
        (checkpoint / "trainer_state.json").write_text("{}")
    (tmp_path / "checkpoint-6" / "model.safetensors").unlink()
    weights = tmp_path / "checkpoint-4" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    (tmp_path / "checkpoint-2" / "optimizer.pt").write_bytes(b"not a torch file")
    config = quick(tmp_path, tiny_model_dir)
    with pytest.warns(UserWarning) as warned:
        assert resume_point(tmp_path, config) is None
    missing, truncated, optimizer, over = (str(w.message) for w in warned)
    assert missing.startswith(f"{tmp_path / 'checkpoint-6'} cannot be resumed from (OSError: Error no file named")
    assert f"{tmp_path / 'checkpoint-4'} cannot be resumed from (SafetensorError" in truncated
    assert "moved to unreadable-checkpoint-4, trying the checkpoint before it" in truncated
    assert optimizer.startswith(f"{tmp_path / 'checkpoint-2'} cannot be resumed from (RuntimeError: ")
    assert over == f"{tmp_path} has no readable checkpoint: the stage starts over from step 0"
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"unreadable-checkpoint-{n}" for n in (2, 4, 6)]


# ----------------------------------------------------------------- whole runs on the tiny model


@pytest.fixture(scope="module")
def whole(tmp_path_factory, tiny_model_dir):
    """An undisturbed run with a checkpoint after every step."""
    config = quick(tmp_path_factory.mktemp("whole") / "run", tiny_model_dir, save_steps=1)
    return config, run(config)


def kill_a_worker_during_the_second_scoring(monkeypatch) -> list[EnvPool]:
    """SIGKILL one reward worker 10 ms into the scoring of the second GRPO step (during it, or right after
    it: the next step then finds the pool broken); returns the pools."""
    score, pools = EnvPool.score, []

    def score_and_kill(pool, groups, prompts=None):
        pools.append(pool)
        if len(pools) == 2:
            threading.Timer(0.01, os.kill, (pool.pids()[0], signal.SIGKILL)).start()
        return score(pool, groups, prompts)

    monkeypatch.setattr(EnvPool, "score", score_and_kill)
    return pools


@pytest.mark.slow
def test_a_reward_worker_killed_during_grpo_leaves_the_answers_unchanged(whole, tmp_path, monkeypatch):
    config, undisturbed = whole
    pools = kill_a_worker_during_the_second_scoring(monkeypatch)
    disturbed = run(resolve(overrides={**config.to_dict(), "run_dir": str(tmp_path / "killed")}))
    assert pools[-1].restarts == 1  # the killed worker was replaced (during that call or at the next)
    assert disturbed["eval"]["episodes"] == undisturbed["eval"]["episodes"]
    rewards = [[e.get("reward") for e in json.loads((f / "rl" / "log.json").read_text())]
               for f in (config.folder, tmp_path / "killed")]  # fmt: skip
    assert rewards[0] == rewards[1]


@pytest.mark.slow
def test_an_answer_that_crashes_its_workers_stops_the_run_which_then_resumes_exactly(whole, tmp_path, monkeypatch):
    config, undisturbed = whole
    crashed = resolve(overrides={**config.to_dict(), "run_dir": str(tmp_path / "crashed")})
    score, calls = EnvPool.score, []

    def crash_the_third_step(pool, groups, prompts=None):
        calls.append(pool)
        if len(calls) == 3:  # every worker that scores RL step 3's answers dies, three in a row
            kill_workers(pool, 3)
        return score(pool, groups, prompts)

    with monkeypatch.context() as patch:
        patch.setattr(EnvPool, "score", crash_the_third_step)
        with pytest.raises(SimulationCrash, match=r"3 times in a row(.|\n)*prompt: (.|\n)*seed: \d+(.|\n)*answer: "):
            run(crashed)
    assert not (crashed.folder / "rl" / "final").exists() and not (crashed.folder / LOCK).exists()
    resumed = run(crashed)  # the same command again, the cause gone: resumes from RL step 2's checkpoint
    assert resumed["eval"]["episodes"] == undisturbed["eval"]["episodes"]


@pytest.mark.slow
def test_a_truncated_newest_checkpoint_is_set_aside_and_the_run_ends_as_an_uninterrupted_one(whole, tmp_path):
    config, undisturbed = whole
    cut = tmp_path / "cut"
    shutil.copytree(config.folder, cut)
    # Stopped after RL step 3's checkpoint, whose weights were then cut to half their size.
    shutil.rmtree(cut / "rl" / "final")
    for name in ("rl/log.json", "results.json"):
        (cut / name).unlink()
    weights = cut / "rl" / "checkpoint-3" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.warns(UserWarning, match=r"checkpoint-3 cannot be resumed from \(SafetensorError"):
        resumed = run(resolve(overrides={**config.to_dict(), "run_dir": str(cut)}))
    assert (cut / "rl" / "unreadable-checkpoint-3").is_dir()
    assert_same_model(cut / "rl" / "final", config.folder / "rl" / "final")
    assert resumed["eval"]["episodes"] == undisturbed["eval"]["episodes"]
    assert resumed["params"] == undisturbed["params"]


@pytest.mark.slow
def test_read_only_commands_need_no_lock(whole, tmp_path, capsys):
    config, undisturbed = whole
    folder = tmp_path / "finished"
    shutil.copytree(config.folder, folder)
    training = holder(folder)
    try:
        assert cli.main(["plot", str(folder), "--out", str(tmp_path / "pareto.png")]) == 0
        assert cli.main(["eval", str(folder)]) == 0
        capsys.readouterr()
    finally:
        stop(training)
    evaluated = json.loads((folder / "results.json").read_text())["eval"]
    assert evaluated["episodes"] == undisturbed["eval"]["episodes"] and (tmp_path / "pareto.png").is_file()
