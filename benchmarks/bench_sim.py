"""Simulator speed and accuracy: MPC step times, closed-loop real-time factor, RTI vs ipopt, rewards/s.

    python benchmarks/bench_sim.py                  # ~1 min; pinned to one core
    python benchmarks/bench_sim.py --from-results   # the page's table again from the saved run

Targets (issue 2, the ``TARGET_*`` constants): MPC step median <= 0.5 ms and p95 <= 1.5 ms at N = 40 with the
lateral-acceleration limit inactive and active; closed-loop real-time factor >= 100; deviation from the ipopt
reference over a lap <= 10 cm in n and <= 0.1 m/s in v. Saves benchmarks/results/env/bench_sim.json and writes
its table into docs/env.md.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bench_results import DOCS, RESULTS, add_arguments, measured, publish
from racellm_env import params as param_table
from racellm_env.closed_loop import closed_loop
from racellm_env.mpc.formulation import HORIZON
from racellm_env.sim import Task, simulate, start_state
from racellm_env.tracks import load_track

ALAT_ACTIVE = {"alat_max": 3.0}
"""Below the 5.5 m/s^2 the racing line's speed profile plans for, so the limit binds in every corner."""
CASES = {"inactive": {}, "active": ALAT_ACTIVE}
"""MPC parameters of each lateral-acceleration case."""
TARGET_MEDIAN_MS, TARGET_P95_MS = 0.5, 1.5
TARGET_REAL_TIME_FACTOR = 100
TARGET_DN_M, TARGET_DV_MPS = 0.10, 0.1


def step_times(track: str, params: dict, steps: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-call times of the MPC (warm start + iteration) and of the fused closed-loop step along a lap.

    Each is one call from Python, so both include CasADi's call overhead (inside a rollout there is none).
    """
    loop = closed_loop(track)
    p = param_table.as_vector(param_table.validate(params))
    carry = loop.initial_carry(start_state(track, 0), p)
    nominal = np.zeros(3)  # the condition vector, which the nominal loop ignores
    mpc, fused, active = [], [], 0
    loop.step(carry, p, nominal)
    for _ in range(steps):
        begin = time.perf_counter()
        start, guess = loop.prepare(carry)
        loop.iteration(start, guess, p)
        mpc.append(time.perf_counter() - begin)
        begin = time.perf_counter()
        next_carry, _ = loop.step(carry, p, nominal)
        fused.append(time.perf_counter() - begin)
        carry = np.asarray(next_carry).ravel()
        v, delta = carry[3], carry[6]
        active += abs(v**2 * np.tan(delta) / loop.car.wheelbase) >= params.get("alat_max", 10.0) - 0.2
    return np.array(mpc) * 1e3, np.array(fused) * 1e3, active / steps


def real_time_factor(track: str, seconds: float) -> float:
    loop = closed_loop(track)
    p = param_table.as_vector(param_table.DEFAULTS)
    carry = loop.initial_carry(start_state(track, 0), p)
    steps = int(seconds * 20)
    loop.advance(carry, p, steps)  # build the rollout once
    begin = time.perf_counter()
    loop.advance(carry, p, steps)
    return seconds / (time.perf_counter() - begin)


def ipopt_deviation(track: str, params: dict, seconds: float) -> tuple[float, float]:
    task = Task("centerline", track=track, duration=seconds, warmup=0.0)
    rti = simulate(params, task, seed=0, with_default=False)
    ref = simulate(params, task, seed=0, solver="ipopt", with_default=False)
    m = min(len(rti.t), len(ref.t))
    return float(np.max(np.abs(rti.n[:m] - ref.n[:m]))), float(np.max(np.abs(rti.v[:m] - ref.v[:m])))


def rewards_per_second(repeats: int) -> dict[str, float]:
    tasks = {
        "centerline": (Task("centerline"), {"track_safety_margin": 0.6}),
        "refvel": (Task("refvel", target_speed=2.2), {"v_max": 2.2}),
        "reverse": (Task("reverse"), {"v_min": -2.0, "v_max": -1.0}),
        "smooth": (Task("smooth"), {"v_max": 3.0, "qac": 1.0}),
    }
    out = {}
    for name, (task, params) in tasks.items():
        simulate(params, task, 0)  # default run cached, functions built
        times = []
        for seed in range(repeats):
            begin = time.perf_counter()
            simulate(params, task, seed, with_default=False)
            times.append(time.perf_counter() - begin)
        out[name] = float(np.median(times))
    return out


def measure(track: str, steps: int, repeats: int) -> dict:
    """Every figure of the benchmark on ``track``, pinned to one core."""
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    line = load_track(track).racing_line
    lap_time = float(np.sum(line.path.length / len(line.speed) / line.speed))
    mpc_step, ipopt = {}, {}
    for case, params in CASES.items():
        mpc, fused, active = step_times(track, params, steps)
        mpc_step[case] = {
            "params": params,
            "mpc_ms": {"median": float(np.median(mpc)), "p95": float(np.percentile(mpc, 95)), "max": float(mpc.max())},
            "fused_ms": {"median": float(np.median(fused)), "p95": float(np.percentile(fused, 95))},
            "limit_active": float(active),
        }  # fmt: skip
    real_time = real_time_factor(track, lap_time)
    for case, params in CASES.items():
        dn, dv = ipopt_deviation(track, params, lap_time)
        ipopt[case] = {"params": params, "max_dn_m": dn, "max_dv_mps": dv}
    return {
        "track": track, "steps": steps, "repeats": repeats, "horizon": HORIZON,
        "racing_line_m": float(line.path.length), "lap_s": lap_time,
        "mpc_step": mpc_step, "real_time_factor": real_time, "ipopt": ipopt,
        "reward_seconds": rewards_per_second(repeats),
    }  # fmt: skip


def summary(results: dict) -> str:
    """The run's setting, its MPC and fused step times, and its rewards per second, as plain text."""
    lines = [
        f"track {results['track']}: racing line {results['racing_line_m']:.1f} m, lap {results['lap_s']:.1f} s; "
        f"one core, N = {results['horizon']}",
        "",
        "MPC step (ms)                 median    p95    max   | fused step median  p95 | alat active",
    ]
    for case, step in results["mpc_step"].items():
        mpc, fused = step["mpc_ms"], step["fused_ms"]
        lines.append(
            f"  {'alat limit ' + case:26s} {mpc['median']:7.3f} {mpc['p95']:6.3f} {mpc['max']:6.2f}"
            f"   |      {fused['median']:6.3f} {fused['p95']:6.3f} | {100 * step['limit_active']:4.0f}% of steps"
        )
    lines.append("\none reward = warm-up 2 s + one lap time of driving (~19 s simulated), median wall time:")
    for name, seconds in results["reward_seconds"].items():
        lines.append(f"  {name:10s} {seconds:.3f} s  ->  {1 / seconds:5.1f} rewards/s per core")
    lines.append("(RobotxR1's ROS simulator needed ~7 s of wall time per reward.)")
    return "\n".join(lines)


def page_table(results: dict) -> str:
    """The MPC step times, the real-time factor and the deviation from ipopt against their targets."""
    target_step = f"{TARGET_MEDIAN_MS:g} / {TARGET_P95_MS:g} ms"
    target_ipopt = f"{100 * TARGET_DN_M:.0f} cm, {TARGET_DV_MPS:g} m/s"
    inactive, active = results["mpc_step"]["inactive"], results["mpc_step"]["active"]
    alat = ", ".join(f"`{name}` {value:g}" for name, value in active["params"].items())
    rows = [
        ("MPC step, lateral-acceleration limit inactive", inactive),
        (f"MPC step, limit active ({alat}, active in {100 * active['limit_active']:.0f}% of steps)", active),
    ]
    lines = ["| | median | p95 | target |", "|---|---|---|---|"]
    for label, step in rows:
        lines.append(
            f"| {label} | {step['mpc_ms']['median']:.3f} ms | {step['mpc_ms']['p95']:.3f} ms | {target_step} |"
        )
    lines.append(
        f"| closed-loop real-time factor (a lap, fused rollout) | {results['real_time_factor']:.0f}x | "
        f"| >= {TARGET_REAL_TIME_FACTOR}x |"
    )
    for case, label in (("inactive", "defaults"), ("active", "limit active")):
        deviation = results["ipopt"][case]
        lines.append(
            f"| RTI vs ipopt over a lap, {label} | {100 * deviation['max_dn_m']:.1f} cm in n, "
            f"{deviation['max_dv_mps']:.3f} m/s in v | | {target_ipopt} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--track", default="grand_tour")
    parser.add_argument("--steps", type=int, default=400, help="closed-loop steps timed per case")
    parser.add_argument("--repeats", type=int, default=5, help="reward runs per behaviour")
    add_arguments(parser, RESULTS / "env" / "bench_sim.json", DOCS / "env.md")
    args = parser.parse_args(argv)
    results = measured(args, lambda: measure(args.track, args.steps, args.repeats))
    print(summary(results))
    publish(args, {"bench_sim": page_table(results)})


if __name__ == "__main__":
    main()
