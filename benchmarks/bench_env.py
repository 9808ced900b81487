"""Reward evaluations per second of RaceLLM-v0: one process and an async vector env on both cores.

    python benchmarks/bench_env.py [--repeats 3] [--track grand_tour]

One reward evaluation is ``env.step(answer)`` for an evaluation command: a full lap (``duration=None``)
driven with the reference parameters of the command's behaviour, at every behaviour's speeds (refvel at
each of the paper's five targets). "warm" steps find the default parameters' error of their
(task, seed) cached, as the members of a GRPO group do after the first; "cold" steps drive the default
lap too. Target: warm median <= 0.3 s on one core (wall and CPU time are printed: on a
busy machine the CPU time is the one core's share). The side columns compare reset + warm step with
the bare simulator (``sim.simulate`` of the same warm-up and lap: the env's own overhead), with a
2-worker ``AsyncVectorEnv`` and with RobotxR1's ~7 s per reward in its ROS simulator.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym

import racellm_env  # noqa: F401  (registers RaceLLM-v0)
from racellm_env import sim
from racellm_env.behaviors import commands, reference_params
from racellm_env.parsing import parse_params
from racellm_env.prompts import format_answer

ROBOTXR1_SECONDS = 7.0
TARGET_SECONDS = 0.3


def answer(command) -> str:
    return format_answer(reference_params(command.behavior, command.target_speed), "reference parameters")


def single_process(track: str, repeats: int) -> dict:
    env = gym.make("RaceLLM-v0", track=track, split="eval")
    results = {}
    for command in commands("eval"):
        if command.behavior == "refvel" or command.text == commands("eval", command.behavior)[0].text:
            resets, cold, warm, warm_cpu, bare = [], [], [], [], []
            for seed in range(repeats):
                start = time.perf_counter()
                env.reset(seed=seed, options={"command": command})
                resets.append(time.perf_counter() - start)
                start = time.perf_counter()
                env.step(answer(command))
                cold.append(time.perf_counter() - start)
                env.reset(seed=seed, options={"command": command})
                start, start_cpu = time.perf_counter(), time.process_time()
                _, _, _, _, info = env.step(answer(command))
                warm.append(time.perf_counter() - start)
                warm_cpu.append(time.process_time() - start_cpu)
                task = sim.Task(command.behavior, command.target_speed, track)
                start = time.perf_counter()
                run = sim.simulate(
                    reference_params(command.behavior, command.target_speed),
                    task,
                    env.unwrapped._sim_seed,
                    with_default=False,
                )
                bare.append(time.perf_counter() - start)
                assert run.error == info["error"]
            results[command] = tuple(statistics.median(x) for x in (resets, cold, warm, warm_cpu, bare))
    return results


def async_vector(track: str, repeats: int, chosen: list) -> dict:
    envs = gym.make_vec(
        "RaceLLM-v0",
        num_envs=2,
        vectorization_mode="async",
        vector_kwargs={"shared_memory": False},
        track=track,
        split="eval",
    )
    results = {}
    try:
        for command in chosen:
            options = {"command": command}
            seeds = [[2 * i, 2 * i + 1] for i in range(repeats)]
            for seed in seeds:  # warm the default-error cache of each worker
                envs.reset(seed=seed, options=options)
                envs.step((answer(command),) * 2)
            start = time.perf_counter()
            for seed in seeds:
                envs.reset(seed=seed, options=options)
                envs.step((answer(command),) * 2)
            results[command] = 2 * repeats / (time.perf_counter() - start)
    finally:
        envs.close()
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="seeds per command")
    parser.add_argument("--track", default="grand_tour")
    args = parser.parse_args()

    gym.make("RaceLLM-v0", track=args.track).reset(seed=0)  # build the closed loop once, outside the timings
    single = single_process(args.track, args.repeats)
    vector = async_vector(args.track, args.repeats, list(single))

    print(f"RaceLLM-v0 on {args.track}, one full lap per reward evaluation, median of {args.repeats} seeds")
    header = (
        f"{'command':<42}{'reset s':>9}{'cold s':>9}{'warm s':>9}{'warm cpu s':>12}{'simulate s':>12}{'env/sim':>9}"
        f"{'evals/s 1 core':>16}{'evals/s async x2':>18}{'async/1':>9}{'RobotxR1/warm':>15}"
    )
    print(header)
    warm_all, cpu_all = [], []
    for command, (reset, cold, warm, cpu, bare) in single.items():
        warm_all.append(warm)
        cpu_all.append(cpu)
        rate = 1.0 / (reset + warm)
        print(
            f"{command.text[:41]:<42}{reset:>9.3f}{cold:>9.3f}{warm:>9.3f}{cpu:>12.3f}{bare:>12.3f}"
            f"{(reset + warm) / bare:>9.2f}"
            f"{rate:>16.2f}"
            f"{vector[command]:>18.2f}{vector[command] / rate:>9.2f}{ROBOTXR1_SECONDS / warm:>15.1f}"
        )
    for label, values in (("wall", warm_all), ("CPU", cpu_all)):
        median = statistics.median(values)
        verdict = "meets" if median <= TARGET_SECONDS else "misses"
        print(
            f"median warm step ({label} time) over all behaviours and speeds: {median:.3f} s ({verdict} the {TARGET_SECONDS} s target)"
        )

    text = "x" * 10_000_000 + answer(commands("eval")[0])
    start = time.perf_counter()
    parse_params(text)
    print(f"parsing a 10 MB answer: {time.perf_counter() - start:.3f} s")


if __name__ == "__main__":
    main()
