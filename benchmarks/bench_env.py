"""Reward evaluations per second of RaceLLM-v0: one process and an async vector env on both cores.

    python benchmarks/bench_env.py [--repeats 3] [--track grand_tour] [--only-conditions]
    python benchmarks/bench_env.py --from-results     # the table into docs/env.md again, from the saved JSON

The measurement is saved to ``benchmarks/results/env/bench_env.json`` and its table written into docs/env.md
(block ``bench_env``).

One reward evaluation is ``env.step(answer)`` for an evaluation command: a full lap (``duration=None``)
driven with the reference parameters of the command's behaviour, at every behaviour's speeds (refvel at
each of the paper's five targets). "warm" steps find the default parameters' error of their
(task, seed) cached, as the members of a GRPO group do after the first; "cold" steps drive the default
lap too. Target: warm median <= 0.3 s on one core (wall and CPU time are printed: on a
busy machine the CPU time is the one core's share). The side columns compare reset + warm step with
the bare simulator (``sim.simulate`` of the same warm-up and lap: the env's own overhead), with a
2-worker ``AsyncVectorEnv`` and with RobotxR1's ~7 s per reward in its ROS simulator.

The conditions table measures the same evaluations per second on one core with conditions off and
with ``conditions="held_out"`` (grip, mass, delay and start speed drawn per seed, the varied closed
loop) on the same track, side by side in one run, interleaved seed by seed so that load changes hit
both alike; target: on / off >= 0.9. A last column gives the rate on the held-out split's own drawn
tracks (laps of other lengths, so not a like-for-like ratio).
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym

import racellm_env  # noqa: F401  (registers RaceLLM-v0)
from bench_results import DOCS, RESULTS, add_arguments, load, publish, save
from racellm_env import sim
from racellm_env.behaviors import commands, reference_params
from racellm_env.conditions import TRACKS
from racellm_env.parsing import parse_params
from racellm_env.prompts import format_answer

ROBOTXR1_SECONDS = 7.0
TARGET_SECONDS = 0.3
CONDITIONS_TARGET = 0.9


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


def _warm_rate(env, command, seed: int, options: dict) -> float:
    """Reward evaluations per second of reset + warm step (the default lap cached by a first step)."""
    options = {"command": command, **options}
    env.reset(seed=seed, options=options)
    env.step(answer(command))
    start = time.process_time()
    env.reset(seed=seed, options=options)
    env.step(answer(command))
    return 1.0 / (time.process_time() - start)


def conditions_rates(track: str, repeats: int) -> dict:
    """Per command: median CPU-time rates with conditions off, on (same track) and on (drawn tracks)."""
    off = gym.make("RaceLLM-v0", track=track, split="eval")
    on = gym.make("RaceLLM-v0", conditions="held_out", split="eval")
    results = {}
    for command in commands("eval"):
        if command.behavior == "refvel" or command.text == commands("eval", command.behavior)[0].text:
            rates = [[], [], []]
            for seed in range(repeats):
                rates[0].append(_warm_rate(off, command, seed, {}))
                rates[1].append(_warm_rate(on, command, seed, {"track": track}))
                rates[2].append(_warm_rate(on, command, seed, {}))
            results[command] = tuple(statistics.median(r) for r in rates)
    return results


def conditions_record(track: str, repeats: int) -> list[dict]:
    """The conditions rates per command, as saved."""
    return [
        {"command": command.text, "off": off, "on": on, "on_drawn_tracks": drawn}
        for command, (off, on, drawn) in conditions_rates(track, repeats).items()
    ]


def print_conditions(rows: list[dict], repeats: int) -> None:
    print(f"\nconditions off vs held-out conditions, evals/s per core (CPU time), median of {repeats} seeds")
    print(f"{'command':<42}{'off':>9}{'on':>9}{'on/off':>9}{'on, drawn tracks':>18}")
    for row in rows:
        off, on = row["off"], row["on"]
        print(f"{row['command'][:41]:<42}{off:>9.2f}{on:>9.2f}{on / off:>9.2f}{row['on_drawn_tracks']:>18.2f}")
    ratio = statistics.median(row["on"] / row["off"] for row in rows)
    verdict = "meets" if ratio >= CONDITIONS_TARGET else "misses"
    print(f"median on/off over all commands: {ratio:.3f} ({verdict} the {CONDITIONS_TARGET}x target)")


def measure(track: str, repeats: int) -> dict:
    """Per command the medians of the single-process timings and the async rate, the 10 MB parse time and the
    conditions rates."""
    single = single_process(track, repeats)
    vector = async_vector(track, repeats, list(single))
    rows = [
        {"command": command.text, "reset_s": reset, "cold_s": cold, "warm_s": warm, "warm_cpu_s": cpu,
         "simulate_s": bare, "async_evals_per_s": vector[command]}
        for command, (reset, cold, warm, cpu, bare) in single.items()
    ]  # fmt: skip
    text = "x" * 10_000_000 + answer(commands("eval")[0])
    start = time.perf_counter()
    parse_params(text)
    parse_seconds = time.perf_counter() - start
    return {"track": track, "repeats": repeats, "commands": rows, "parse_10mb_s": parse_seconds,
            "conditions": conditions_record(track, repeats)}  # fmt: skip


def _rate(row: dict) -> float:
    """Reward evaluations per second on one core: reset + warm step."""
    return 1.0 / (row["reset_s"] + row["warm_s"])


def print_record(record: dict) -> None:
    """The full console table, the medians against the target, the parse time and the conditions table."""
    print(f"RaceLLM-v0 on {record['track']}, one full lap per reward evaluation, median of {record['repeats']} seeds")
    print(
        f"{'command':<42}{'reset s':>9}{'cold s':>9}{'warm s':>9}{'warm cpu s':>12}{'simulate s':>12}{'env/sim':>9}"
        f"{'evals/s 1 core':>16}{'evals/s async x2':>18}{'async/1':>9}{'RobotxR1/warm':>15}"
    )
    for row in record["commands"]:
        reset, warm, vector = row["reset_s"], row["warm_s"], row["async_evals_per_s"]
        print(
            f"{row['command'][:41]:<42}{reset:>9.3f}{row['cold_s']:>9.3f}{warm:>9.3f}{row['warm_cpu_s']:>12.3f}"
            f"{row['simulate_s']:>12.3f}{(reset + warm) / row['simulate_s']:>9.2f}{_rate(row):>16.2f}"
            f"{vector:>18.2f}{vector / _rate(row):>9.2f}{ROBOTXR1_SECONDS / warm:>15.1f}"
        )
    for label, key in (("wall", "warm_s"), ("CPU", "warm_cpu_s")):
        median = statistics.median(row[key] for row in record["commands"])
        verdict = "meets" if median <= TARGET_SECONDS else "misses"
        print(
            f"median warm step ({label} time) over all behaviours and speeds: {median:.3f} s ({verdict} the {TARGET_SECONDS} s target)"
        )
    print(f"parsing a 10 MB answer: {record['parse_10mb_s']:.3f} s")
    print_conditions(record["conditions"], record["repeats"])


def page_table(record: dict) -> str:
    """The page's table: per command reset, warm step, env / simulate and the rates on one core and async x2;
    then the median warm step against the target and the 10 MB parse time."""
    rows = [
        "| command | reset s | warm step s | env / simulate | evals/s, 1 core | evals/s, async x2 |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for row in record["commands"]:
        env_over_sim = (row["reset_s"] + row["warm_s"]) / row["simulate_s"]
        rows.append(
            f"| {row['command']} | {row['reset_s']:.3f} | {row['warm_s']:.3f} | {env_over_sim:.2f} "
            f"| {_rate(row):.1f} | {row['async_evals_per_s']:.1f} |"
        )
    median = statistics.median(row["warm_s"] for row in record["commands"])
    return (
        "\n".join(rows)
        + f"\n\nMedian warm step over all evaluation behaviours and speeds: **{median:.3f} s** (target "
        f"{TARGET_SECONDS} s); parsing a 10 MB answer: {record['parse_10mb_s']:.2f} s."
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="seeds per command")
    parser.add_argument("--track", default="grand_tour")
    parser.add_argument(
        "--only-conditions", action="store_true", help="measure and print the conditions table only (saves nothing)"
    )
    add_arguments(parser, RESULTS / "env" / "bench_env.json", DOCS / "env.md")
    args = parser.parse_args(argv)
    if args.from_results:
        record = load(args.results)
    else:
        gym.make("RaceLLM-v0", track=args.track).reset(seed=0)  # build the closed loop once, outside the timings
        on = gym.make("RaceLLM-v0", conditions="held_out")
        for track in {args.track, *TRACKS["held_out"]}:  # and the varied loops
            on.reset(seed=0, options={"track": track})
        if args.only_conditions:
            print_conditions(conditions_record(args.track, args.repeats), args.repeats)
            return
        record = save(args.results, measure(args.track, args.repeats))
    print_record(record)
    publish(args, {"bench_env": page_table(record)})


if __name__ == "__main__":
    main()
