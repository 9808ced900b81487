"""Simulator speed and accuracy: MPC step times, closed-loop real-time factor, RTI vs ipopt, rewards/s.

    python benchmarks/bench_sim.py            # ~1 min; pinned to one core

Targets (issue 2): MPC step median <= 0.5 ms and p95 <= 1.5 ms at N = 40 with the lateral-acceleration
limit inactive and active; closed-loop real-time factor >= 100; deviation from the ipopt reference over
a lap <= 10 cm in n and <= 0.1 m/s in v.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from racellm_env import params as param_table
from racellm_env.closed_loop import closed_loop
from racellm_env.sim import Task, simulate, start_state
from racellm_env.tracks import load_track

ALAT_ACTIVE = {"alat_max": 3.0}
"""Below the 5.5 m/s^2 the racing line's speed profile plans for, so the limit binds in every corner."""


def step_times(track: str, params: dict, steps: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-call times of the MPC (warm start + iteration) and of the fused closed-loop step along a lap.

    Each is one call from Python, so both include CasADi's call overhead (inside a rollout there is none).
    """
    loop = closed_loop(track)
    p = param_table.as_vector(param_table.validate(params))
    carry = loop.initial_carry(start_state(track, 0), p)
    mpc, fused, active = [], [], 0
    loop.step(carry, p)
    for _ in range(steps):
        begin = time.perf_counter()
        start, guess = loop.prepare(carry)
        loop.iteration(start, guess, p)
        mpc.append(time.perf_counter() - begin)
        begin = time.perf_counter()
        next_carry, _ = loop.step(carry, p)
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


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--track", default="grand_tour")
    parser.add_argument("--steps", type=int, default=400, help="closed-loop steps timed per case")
    parser.add_argument("--repeats", type=int, default=5, help="reward runs per behaviour")
    args = parser.parse_args()
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    line = load_track(args.track).racing_line
    lap_time = float(np.sum(line.path.length / len(line.speed) / line.speed))
    print(f"track {args.track}: racing line {line.path.length:.1f} m, lap {lap_time:.1f} s; one core, N = 40")
    print("\nMPC step (ms)                 median    p95    max   | fused step median  p95 | alat active")
    for label, params in (("alat limit inactive", {}), ("alat limit active", ALAT_ACTIVE)):
        mpc, fused, active = step_times(args.track, params, args.steps)
        print(
            f"  {label:26s} {np.median(mpc):7.3f} {np.percentile(mpc, 95):6.3f} {mpc.max():6.2f}"
            f"   |      {np.median(fused):6.3f} {np.percentile(fused, 95):6.3f} | {100 * active:4.0f}% of steps"
        )
    print(f"\nclosed-loop real-time factor (one lap, rollout): {real_time_factor(args.track, lap_time):.0f}x")
    for label, params in (("defaults", {}), ("alat active", ALAT_ACTIVE)):
        dn, dv = ipopt_deviation(args.track, params, lap_time)
        print(f"RTI vs ipopt over a lap ({label}): max |dn| = {100 * dn:.1f} cm, max |dv| = {dv:.3f} m/s")
    times = rewards_per_second(args.repeats)
    print("\none reward = warm-up 2 s + one lap time of driving (~19 s simulated), median wall time:")
    for name, seconds in times.items():
        print(f"  {name:10s} {seconds:.3f} s  ->  {1 / seconds:5.1f} rewards/s per core")
    print("(RobotxR1's ROS simulator needed ~7 s of wall time per reward.)")


if __name__ == "__main__":
    main()
