"""The headroom table of the adaptive benchmark: what reading the state is worth on held-out conditions.

    python benchmarks/headroom.py                      # the full benchmark: seven behaviours (hours on a core)
    python benchmarks/headroom.py --episodes 6 --train-episodes 4 --candidates 12 --sb3-timesteps 256
    python benchmarks/headroom.py --suite paper        # the paper's four behaviours only
    python benchmarks/headroom.py --suite paper --target-speeds grid  # refvel commands name their speed

Every row answers the same held-out episodes: RaceLLM-v0 with ``conditions="held_out"`` (grip, mass,
delay, start speed and track drawn per episode) and the evaluation commands (``split="eval"``), episode
``i`` of behaviour ``b`` being ``reset(seed=HELD_OUT_SEED + i, options={"behavior": b})``. Rows:

- ``default``: the default MPC (improvement 0 by definition; its completion rate is the drivability check);
- ``reference``: :func:`racellm_env.behaviors.reference_params`, the hand-written rule;
- ``single_answer``: per behaviour, the candidate with the best mean improvement on training episodes
  (``conditions="train"``, training commands), then driven on the held-out ones;
- ``oracle``: per held-out episode, the best of the same candidates (one drive each, as in the search);
- ``sb3``: stable-baselines3 PPO trained on the numeric wrapper under the training conditions
  (:mod:`examples.sb3_tune_mpc`), reading the state history and writing all 11 parameters;
- ``llm`` (``--llm RUN [RUN ...]``, one run folder per seed): the runs' final models answer every held-out
  episode's prompt (greedy, in each run's prompt and answer style); the row pools the seeds' episodes, the note
  gives each seed's AvgImprove. ``--llm-only`` adds it to the saved table without driving the other rows again.
  A run's answers are kept in its folder (``headroom-answers.json``) and driven again, not generated again,
  while the prompts and the final model's weights are unchanged. ``--sb3-only`` likewise trains and drives the
  sb3 row again (``--sb3-timesteps``) and keeps the others.

The candidates are the reference rule, the defaults, and ``--candidates - 2`` seeded random edits of
the reference rule (1 to 4 parameters each scaled by a log-uniform factor in [1/3, 3]; for refvel the
speed bounds scale the commanded speed), the same for every behaviour and episode.

``--target-speeds relative`` (the default) makes the refvel commands relative ("Slow down by 20%",
``RaceLLM-v0(target_speeds="relative")``): their target is the change applied to the car's speed when
the command is given, which only the state history shows. A candidate answers a command as a lookup table
would, from the command alone: each carries a *base speed* (seeded, uniform in :data:`BASE_SPEEDS`), its
guess of the current speed, and answers the change applied to it. The single answer is then the best
candidate, base speed included, on the training episodes; the oracle the best one per held-out episode.
The reference row alone applies the rule to the true target (it reads the current speed). With
``grid`` the commands name their speed and every candidate copies it.

The suite (``--suite``) is ``composed`` by default: the paper's four behaviours and the composed ones (two at
once, :data:`racellm_env.behaviors.COMPOSED`); under ``relative`` the two composed ones with a speed ask for a
change of it too, and their candidates carry a base speed as refvel's do. ``paper`` keeps the four.

AvgImprove as in the paper and ``bpf_train.evaluate``: the mean over behaviours of the mean
``(E_default - E) / E_default`` over episodes, in percent, with its standard error over episodes.
Writes ``benchmarks/results/adaptive/headroom.json`` (``headroom-grid.json`` for grid, ``-paper`` added
for the paper's suite; a list of rows
``{name, kind, avg_improve, avg_improve_se, per_behavior}``, ``per_behavior`` in fractions), beside it
``headroom-episodes.json``
(the candidates, the chosen single answers, and every held-out episode's command, track, conditions and
per-candidate improvements), and the table, with the conditions' ranges, into ``docs/adaptive.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

import racellm_env  # noqa: F401  (registers RaceLLM-v0)
from bpf_train.pages import write_block
from racellm_env import behaviors, conditions, parsing
from racellm_env import params as param_table
from racellm_env.prompts import format_answer

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import sb3_tune_mpc

ROOT = Path(__file__).resolve().parents[1]
HELD_OUT_SEED = 100_000
TRAIN_SEED = 0
TARGET_GAP = 15.0
"""The oracle must beat the best single answer by this many AvgImprove points."""
TARGET_COMPLETION = 0.8
"""Share of held-out episodes the default MPC must finish on the track."""
SCALE = 3.0
BASE_SPEEDS = (2.0, 7.5)
"""Range of the candidates' guesses of the current speed for relative commands, m/s (the cars' speeds at
the end of the warm-up lie in about 3.5-7 m/s on the held-out suite)."""
SUITES = {"paper": tuple(behaviors.BEHAVIORS), "composed": tuple(behaviors.ALL_BEHAVIORS)}
"""The behaviours of each held-out suite (``--suite``)."""
EDITABLE = ("qv", "qn", "qalpha", "qac", "qddelta", "alat_max", "a_min", "a_max", "v_min", "v_max", "track_safety_margin")


def candidates(count: int, seed: int = 0) -> list[dict[str, float] | None]:
    """``None`` (the defaults), ``{}`` (the reference rule), then seeded random edits: name -> factor."""
    rng = np.random.default_rng(seed)
    found: list[dict[str, float] | None] = [None, {}]
    while len(found) < count:
        names = rng.choice(EDITABLE, size=int(rng.integers(1, 5)), replace=False)
        found.append({str(n): float(np.exp(rng.uniform(-np.log(SCALE), np.log(SCALE)))) for n in names})
    return found


def base_speeds(count: int, seed: int = 1) -> list[float]:
    """Each candidate's guess of the current speed (for relative commands), seeded, uniform in BASE_SPEEDS."""
    return [round(float(v), 2) for v in np.random.default_rng(seed).uniform(*BASE_SPEEDS, count)]


def answered_speed(start: dict, base: float | None) -> float | None:
    """The target speed a candidate answers: the command's own, or for a relative command (``base`` given)
    its change applied to the candidate's base speed, the command alone being known."""
    change = start["speed_change"]
    if change is None or base is None:
        return start["target_speed"]
    return behaviors.SpeedChange(**change).target(base)


def answer(candidate: dict[str, float] | None, behavior: str, speed: float | None) -> dict[str, float]:
    """The parameters a candidate answers for a command."""
    if candidate is None:
        return dict(param_table.DEFAULTS)
    base = {**param_table.DEFAULTS, **behaviors.reference_params(behavior, speed)}
    edited = {n: base[n] * f for n, f in candidate.items()}
    clipped = {
        n: float(np.clip(v, param_table.BY_NAME[n].low, param_table.BY_NAME[n].high)) for n, v in edited.items()
    }
    return {**behaviors.reference_params(behavior, speed), **clipped}


def drive(env, seed: int, behavior: str, params_of) -> tuple[float, bool, dict]:
    """Improvement, completion and the episode (command, track, conditions) answered by
    ``params_of(start_info)``."""
    _, start = env.reset(seed=seed, options={"behavior": behavior})
    _, _, _, _, info = env.step(format_answer(params_of(start), "headroom search"))
    events = info["events"]
    episode = {k: start[k] for k in ("command", "target_speed", "speed_change", "track", "conditions")}
    return float(info["improvement"]), events["left_track_at"] is None and events["crashed_at"] is None, episode


def score_matrix(env, seeds, behavior: str, pool, bases) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Improvements and completions, shape (candidates, episodes), and the episodes; candidate ``k``
    answers at ``answered_speed(start, bases[k])``."""
    gains, done = np.zeros((len(pool), len(seeds))), np.zeros((len(pool), len(seeds)), bool)
    episodes = []
    for j, seed in enumerate(seeds):
        for k, candidate in enumerate(pool):
            gains[k, j], done[k, j], episode = drive(
                env, seed, behavior, lambda s, c=candidate, b=bases[k]: answer(c, behavior, answered_speed(s, b))
            )
        episodes.append({"seed": seed, **episode})
    return gains, done, episodes


def row(name: str, kind: str, gains: dict[str, np.ndarray], done: dict[str, np.ndarray] | None = None) -> dict:
    """A table row: per behaviour mean, SE and (if known) completion share; AvgImprove as bpf_train.evaluate."""
    per = {}
    for b, g in gains.items():
        per[b] = {"improvement": float(np.mean(g)), "improvement_se": float(np.std(g, ddof=1) / np.sqrt(len(g)))}
        if done is not None:
            per[b]["completed"] = float(np.mean(done[b]))
    spread = [v["improvement_se"] for v in per.values()]
    return {
        "name": name,
        "kind": kind,
        "avg_improve": behaviors.avg_improve({b: v["improvement"] for b, v in per.items()}),
        "avg_improve_se": 100 * float(np.sqrt(np.sum(np.square(spread)))) / len(spread),
        "per_behavior": per,
    }


ANSWERS = "headroom-answers.json"
"""The run-folder file that keeps a run's held-out answers, so that pooling seeds drives them again without
generating them again."""


def answers_key(run: Path, prompts: list[str], completion_tokens: int) -> dict:
    """What the saved answers depend on: the prompts, the generation limit and the final model's weights."""
    from bpf_train.run import final_model

    weights = sorted(final_model(run).glob("*.safetensors"))
    return {
        "prompts": prompts,
        "completion_tokens": completion_tokens,
        "weights": [[w.name, w.stat().st_size, w.stat().st_mtime_ns] for w in weights],
    }


def saved_answers(run: Path, prompts: list[str], completion_tokens: int) -> list | None:
    """The answers :func:`save_answers` kept for exactly these prompts and this model, else ``None``."""
    path = run / ANSWERS
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    if saved["key"] != answers_key(run, prompts, completion_tokens):
        return None
    return [tuple(a) for a in saved["answers"]]


def save_answers(run: Path, prompts: list[str], completion_tokens: int, answers: list) -> None:
    (run / ANSWERS).write_text(json.dumps({"key": answers_key(run, prompts, completion_tokens), "answers": answers}))


def llm_gains(run: Path, names, seeds, common: dict) -> tuple[dict[str, np.ndarray], dict[str, list]]:
    """A trained run's improvement on every held-out episode (per behaviour): its final model answers the
    episode's prompt as the run's own evaluation does (greedy, its prompt and answer styles, its history rows).
    Also, for every episode with a target speed, the ``v_max`` the model wrote and the one its SFT teacher
    writes for the true target (``None`` where an answer sets none): how well it reads the speed."""
    from bpf_train.config import RunConfig
    from bpf_train.data import teacher_rule
    from bpf_train.evaluate import generate
    from bpf_train.run import load_final

    config = RunConfig.load(run / "config.yaml")
    styles = {"prompt_style": config.prompt_style, "answer_style": config.answer_style,
              "history_samples": config.history_samples}  # fmt: skip
    env = gym.make("RaceLLM-v0", conditions="held_out", split="eval", **common, **styles)
    episodes = [(b, seed) for b in names for seed in seeds]
    texts = [env.reset(seed=seed, options={"behavior": b})[0]["prompt"] for b, seed in episodes]
    answers = saved_answers(run, texts, config.completion_tokens)
    if answers is None:
        _, model, tokenizer = load_final(run)
        answers = generate(model, tokenizer, texts, config.completion_tokens)
        save_answers(run, texts, config.completion_tokens, answers)
    teacher = teacher_rule(config.teacher, config.train_track, config.teacher_budget)
    gains: dict[str, list[float]] = {b: [] for b in names}
    speeds: dict[str, list] = {"target": [], "written": [], "teacher": []}
    for (b, seed), (answer, _) in zip(episodes, answers, strict=True):
        _, start = env.reset(seed=seed, options={"behavior": b})
        info = env.step(answer)[4]
        gains[b].append(info["improvement"] if info["driven"] else -4.0)  # no dict: the evaluation's floor
        if start["target_speed"] is not None:
            command = behaviors.Command(start["command"], b, start["target_speed"])
            speeds["target"].append(start["target_speed"])
            speeds["written"].append(parsing.parse_params(answer).values.get("v_max"))
            speeds["teacher"].append(teacher(command, seed).get("v_max"))
    env.close()
    return {b: np.array(v) for b, v in gains.items()}, speeds


def speed_reading(speeds: dict[str, list], key: str) -> str:
    """How the ``key`` answers' ``v_max`` follows the target: correlation and mean absolute error."""
    pairs = np.array([(t, w) for t, w in zip(speeds["target"], speeds[key], strict=True) if w is not None])
    if len(pairs) < 3 or np.std(pairs[:, 1]) == 0:
        return f"{len(pairs)} of {len(speeds['target'])} set v_max" + (f", all {pairs[0, 1]:g}" if len(pairs) else "")
    r = np.corrcoef(pairs.T)[0, 1]
    error = np.abs(pairs[:, 1] - pairs[:, 0]).mean()
    return f"r = {r:.2f}, mean |v_max - target| {error:.2f} m/s ({len(pairs)} of {len(speeds['target'])} set v_max)"


def llm_row(runs: list[Path], names, seeds, common: dict) -> tuple[dict, str, dict]:
    """The ``llm`` row over ``runs`` (their episodes pooled), a sentence with each run's AvgImprove and how its
    answers' ``v_max`` follows the target speed (beside its teacher's for the true target), and those speeds."""
    measured = [llm_gains(run, names, seeds, common) for run in runs]
    per_run = [gains for gains, _ in measured]
    pooled = {b: np.concatenate([g[b] for g in per_run]) for b in names}
    scores = [behaviors.avg_improve({b: g[b].mean() for b in g}) for g in per_run]
    spread = f" ({np.mean(scores):+.1f} ± {np.std(scores, ddof=1):.1f} over runs)" if len(runs) > 1 else ""
    reading = "; ".join(
        f"`{run}` {speed_reading(speeds, 'written')} (its teacher given the target: {speed_reading(speeds, 'teacher')})"
        for run, (_, speeds) in zip(runs, measured, strict=True)
        if speeds["target"]
    )
    names = ", ".join(f"`{run}` {score:+.1f}" for run, score in zip(runs, scores, strict=True))
    sentence = f"LLM row: {names}{spread}." + (f" Speeds written on the commands with a target: {reading}." if reading else "")
    speeds = {str(run): s for run, (_, s) in zip(runs, measured, strict=True)}
    return row(f"LLM: {', '.join(run.name for run in runs)}", "llm", pooled), sentence, speeds


class RolloutRewards(BaseCallback):
    """PPO's training curve: each rollout's mean reward (every step is one episode)."""

    def __init__(self):
        super().__init__()
        self.means: list[float] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.means.append(float(self.model.rollout_buffer.rewards.mean()))


def sb3_row(timesteps: int, names, seeds, common: dict) -> tuple[dict, str, list[float]]:
    """The ``sb3`` row: PPO (:func:`sb3_tune_mpc.train`, seed 0) trained for ``timesteps`` one-episode steps
    under the training conditions, then acting deterministically on the held-out episodes; a sentence with
    its budget, training curve and time; and the curve (each rollout's mean training reward)."""
    started = time.time()
    curve = RolloutRewards()
    model = sb3_tune_mpc.train("ppo", timesteps, seed=0, config={"conditions": "train", **common}, callback=curve)
    numeric = sb3_tune_mpc.numeric_env({"conditions": "held_out", "split": "eval", **common})
    gains: dict[str, list[float]] = {b: [] for b in names}
    for b in names:
        for seed in seeds:
            observation, _ = numeric.reset(seed=seed, options={"behavior": b})
            gains[b].append(numeric.step(model.predict(observation, deterministic=True)[0])[4]["improvement"])
    numeric.close()
    sentence = (
        f"PPO trained for {timesteps} steps (one episode each) under the training conditions, seed 0; its mean "
        f"training reward per rollout of {model.n_steps} episodes (the "
        f"driving term, stochastic actions) {curve.means[0]:+.2f} in the first, {curve.means[-1]:+.2f} in the "
        f"last, {max(curve.means):+.2f} at best; trained and driven in {time.time() - started:.0f} s."
    )
    gains = {b: np.array(v) for b, v in gains.items()}
    return row(f"SB3 PPO, {timesteps} steps", "sb3", gains), sentence, curve.means


KINDS = ("default", "reference", "single_answer", "oracle", "sb3", "llm")
"""The rows' order in the table."""


def replace_row(rows: list[dict], new: dict) -> list[dict]:
    """``rows`` with ``new`` in place of the row of its kind (added if there is none), in :data:`KINDS` order."""
    return sorted([*(r for r in rows if r["kind"] != new["kind"]), new], key=lambda r: KINDS.index(r["kind"]))


def command_line() -> str:
    return " ".join(["python benchmarks/headroom.py", *sys.argv[1:]])


def markdown(rows: list[dict], note: str) -> str:
    names = list(rows[0]["per_behavior"])
    lines = [
        "| row | kind | AvgImprove % | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    for r in rows:
        cells = [
            f"{100 * r['per_behavior'][b]['improvement']:+.1f} ± {100 * r['per_behavior'][b]['improvement_se']:.1f}"
            for b in names
        ]
        lines.append(f"| {r['name']} | {r['kind']} | {r['avg_improve']:+.1f} ± {r['avg_improve_se']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n" + note


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=25, help="held-out episodes per behaviour")
    parser.add_argument("--train-episodes", type=int, default=25, help="training episodes per behaviour for the single-answer search")
    parser.add_argument("--candidates", type=int, default=48, help="candidates per behaviour (defaults and reference included)")
    parser.add_argument(
        "--duration", type=float, default=None, help="seconds driven with the answer (default: one lap, as the env)"
    )
    parser.add_argument("--warmup", type=float, default=2.0, help="seconds driven with the defaults before the prompt")
    parser.add_argument("--sb3-timesteps", type=int, default=8192, help="PPO training steps (0 skips the row)")
    parser.add_argument(
        "--target-speeds", choices=("relative", "grid"), default="relative",
        help="refvel commands: 'relative' (a change of the current speed) or 'grid' (they name their speed)",
    )
    parser.add_argument(
        "--suite", choices=tuple(SUITES), default="composed",
        help="behaviours: 'composed' (the paper's four and the composed ones, two at once) or 'paper' (the four)",
    )
    parser.add_argument("--llm", type=Path, nargs="+", default=[], help="trained run folders (one per seed): the llm row")
    parser.add_argument("--llm-only", action="store_true", help="add the llm row to the saved table, driving nothing else")
    parser.add_argument(
        "--sb3-only", action="store_true", help="train and drive the sb3 row again into the saved table, nothing else"
    )
    parser.add_argument(
        "--out", type=Path, default=None,
        help="default: headroom.json, with -grid for grid and -paper for the paper's suite",
    )
    parser.add_argument("--page", type=Path, default=ROOT / "docs/adaptive.md")
    args = parser.parse_args()
    started = time.time()
    relative = args.target_speeds == "relative"
    names = SUITES[args.suite]
    suffix = ("" if relative else "-grid") + ("" if args.suite == "composed" else f"-{args.suite}")
    out = args.out or ROOT / f"benchmarks/results/adaptive/headroom{suffix}.json"
    common = {"duration": args.duration, "warmup": args.warmup, "target_speeds": args.target_speeds, "behaviors": names}
    held_seeds = range(HELD_OUT_SEED, HELD_OUT_SEED + args.episodes)
    details_path = out.with_name(out.stem + "-episodes.json")
    if args.llm_only or args.sb3_only:  # the saved table and note, one row measured again
        if args.llm_only and not args.llm:
            parser.error("--llm-only needs --llm RUN [RUN ...]")
        if args.sb3_only and not args.sb3_timesteps:
            parser.error("--sb3-only needs --sb3-timesteps N with N > 0")
        rows = json.loads(out.read_text())
        details = json.loads(details_path.read_text())
        seeds = sorted({episode["seed"] for episode in details["held_out_episodes"]})  # the saved table's
        if args.sb3_only:
            sb3, sentence, details["sb3_training_reward"] = sb3_row(args.sb3_timesteps, names, seeds, common)
            rows = replace_row(rows, sb3)
            details["sb3_note"] = f"The SB3 row measured again by `{command_line()}`: {sentence}"
        if args.llm_only:
            llm, details["llm_note"], details["llm_speeds"] = llm_row(args.llm, names, seeds, common)
            rows = replace_row(rows, llm)
        publish(args, out, details_path, suffix, rows, details)
        return
    held_out = gym.make("RaceLLM-v0", conditions="held_out", split="eval", **common)
    train = gym.make("RaceLLM-v0", conditions="train", split="train", **common)
    pool = candidates(args.candidates)
    # relative: every candidate but the defaults guesses the current speed; the reference reads it (last)
    bases = base_speeds(len(pool)) if relative else [None] * len(pool)
    if relative:
        pool, bases = [*pool, {}], [None, *bases[1:], None]
    searched = len(pool) - relative  # the reference reading the state is not a search candidate
    train_seeds = range(TRAIN_SEED, TRAIN_SEED + args.train_episodes)

    gains: dict[str, dict[str, np.ndarray]] = {k: {} for k in ("default", "reference", "single", "oracle")}
    done: dict[str, dict[str, np.ndarray]] = {k: {} for k in gains}
    chosen, record = {}, []
    for b in names:
        train_gains, _, _ = score_matrix(train, train_seeds, b, pool[:searched], bases)
        best = int(np.argmax(train_gains.mean(axis=1)))
        chosen[b] = pool[best]
        if relative and behaviors.needs_speed(b) and bases[best] is not None:
            chosen[b] = {**pool[best], "base_speed": bases[best]}
        test_gains, test_done, episodes = score_matrix(held_out, held_seeds, b, pool, bases)
        for j, episode in enumerate(episodes):
            record.append({"behavior": b, **episode, "gains": test_gains[:, j].tolist(), "completed": test_done[:, j].tolist()})
        oracle = np.argmax(test_gains[:searched], axis=0)
        columns = np.arange(len(held_seeds))
        for key, k in (("default", 0), ("reference", len(pool) - 1 if relative else 1), ("single", best)):
            gains[key][b], done[key][b] = test_gains[k], test_done[k]
        gains["oracle"][b], done["oracle"][b] = test_gains[oracle, columns], test_done[oracle, columns]
        print(f"{b}: single answer {chosen[b]} (train mean {train_gains[best].mean():+.3f}); "
              f"held-out default completes {test_done[0].mean():.0%} ({time.time() - started:.0f} s)", flush=True)

    rows = [
        row("default MPC", "default", gains["default"], done["default"]),
        row("reference rule", "reference", gains["reference"], done["reference"]),
        row("best single answer per behaviour", "single_answer", gains["single"], done["single"]),
        row("per-situation oracle", "oracle", gains["oracle"], done["oracle"]),
    ]
    details = {"candidates": pool, "base_speeds": bases, "single_answers": chosen, "held_out_episodes": record}
    if args.sb3_timesteps:
        sb3, sentence, details["sb3_training_reward"] = sb3_row(args.sb3_timesteps, names, held_seeds, common)
        rows.append(sb3)
        details["sb3_note"] = f"SB3 row: {sentence}"
    if args.llm:
        llm, details["llm_note"], details["llm_speeds"] = llm_row(args.llm, names, held_seeds, common)
        rows.append(llm)
    completion = float(np.mean([done["default"][b].mean() for b in names]))
    gap = rows[3]["avg_improve"] - rows[2]["avg_improve"]
    details["note"] = (
        f"`{command_line()}`: commands with a speed {'relative to the current speed' if relative else 'naming it'}, "
        f"{args.episodes} held-out episodes per behaviour, {args.train_episodes} training episodes "
        f"per behaviour for the single-answer search, {args.candidates} candidates, "
        f"{'one lap' if args.duration is None else f'{args.duration:g} s'} driven after a {args.warmup:g} s "
        f"warm-up; {time.time() - started:.0f} s. "
        f"Oracle - best single answer: {gap:+.1f} points (target >= {TARGET_GAP:g}: "
        f"{'met' if gap >= TARGET_GAP else 'missed'}). The default MPC finishes {completion:.0%} of the held-out "
        f"episodes on the track (target >= {TARGET_COMPLETION:.0%}: {'met' if completion >= TARGET_COMPLETION else 'missed'}). "
        "Single answers chosen: " + "; ".join(f"{b} {chosen[b]}" for b in names) + "."
    )
    publish(args, out, details_path, suffix, rows, details)


def publish(args, out: Path, details_path: Path, suffix: str, rows: list[dict], details: dict) -> None:
    """Write the rows, the episodes' details and the page's table (its note, then the llm row's sentence)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1) + "\n")
    details_path.write_text(json.dumps(details, indent=1) + "\n")
    note = " ".join(filter(None, (details["note"], details.get("sb3_note"), details.get("llm_note"))))
    write_block(args.page, "conditions", conditions.markdown_table())
    write_block(args.page, f"headroom{suffix}", markdown(rows, note))
    print(markdown(rows, note))


if __name__ == "__main__":
    main()
