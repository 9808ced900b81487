"""How much the dense model learns from SFT, and whether GRPO keeps it: AvgImprove against SFT examples seen.

    python benchmarks/bench_learning.py run --examples 0 64 128 256 512 --seeds 0    # the SFT sweep
    python benchmarks/bench_learning.py run --examples 256 --seeds 0 1 2 --rl         # + the preset's GRPO
    python benchmarks/bench_learning.py report     # tables into docs/learning.md + docs/figures/learning.png
    python benchmarks/bench_learning.py run --preset cpu-rl --examples 128 --epochs 2 --seeds 0 1 2 --rl \
        --work runs/learning-cpu-rl --results benchmarks/results/learning/cpu-rl       # RL that learns
    python benchmarks/bench_learning.py report --results benchmarks/results/learning/cpu-rl \
        --block learning:cpu-rl --figure none --curve docs/figures/learning-cpu-rl.png

Each point is a dense SFT run of the preset (``cpu-study`` by default) on ``N`` distinct training examples,
``--epochs`` passes over them (``sft_steps = epochs * N / sft_batch_size``; N = 0 is the untrained model),
evaluated on the 20 evaluation commands with ``eval_episodes`` (at least 2) each: AvgImprove with its
standard error over the episodes, the parse rate and the distinct answers per behaviour (1 everywhere:
collapsed onto one answer).
``--rl`` goes on with the preset's GRPO from that SFT and evaluates again, and keeps the within-group
reward spread of every term over the GRPO steps (``spread/<term>``: where the learning signal came from) and,
per step that generated (every step; every ``num_iterations``-th where each generation trains several), the
share of groups whose rewards were all equal (``rl.frac_reward_zero_std``, counted on the groups as
generated) with the mean reward and driving term (``rl.reward``, ``rl.driving_reward``: the reward curve
``report --curve`` draws). The reference-parameters rule (:func:`racellm_env.behaviors.reference_params`) and the
preset's SFT teacher's own answers are evaluated on the same episodes, as the lines a trained model is
compared with.

Results go to ``--results`` (default ``benchmarks/results/learning/``), one JSON per point, with the
command, config and versions; run folders to ``--work`` (not committed). Finished points are skipped.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np
import yaml

from bench_results import DOCS, load, publish
from bpf_train import data
from bpf_train.config import resolve
from bpf_train.evaluate import evaluate_mpc, evaluate_rule
from bpf_train.models import load_model_and_tokenizer, load_tokenizer
from bpf_train.presets import PRESETS
from bpf_train.rewards import ZERO_STD
from bpf_train.run import RESULTS, _versions, run
from bpf_train.stages import FINAL, load_model, stage_seconds
from racellm_env import behaviors

RESULTS_DIR = Path(__file__).parent / "results" / "learning"
WINDOW = 8
"""GRPO steps the reward curve averages over."""
SUMMARY = ("avg_improve", "avg_improve_se", "parse_rate", "tokens_per_answer", "per_behavior")


def _summary(evaluation: dict) -> dict:
    answers = [
        {"command": e["command"], "answer": e["answer"], "improvement": e["improvement"]}
        for e in evaluation["episodes"]
    ]
    return {**{key: evaluation[key] for key in SUMMARY}, "answers": answers}


def point_name(examples: int, seed: int, tag: str) -> str:
    return f"sft-{examples}-s{seed}{'-' + tag if tag else ''}"


def point_config(args, examples: int, seed: int):
    """The preset with ``--set`` overrides, ``--epochs`` epochs over ``examples`` SFT examples."""
    base = resolve(args.preset, overrides=args.set)
    overrides = {
        **args.set,
        "recipe": "dense",
        "seed": seed,
        "sft_examples": max(examples, 1),
        "sft_steps": max(1, args.epochs * examples // base.sft_batch_size),
        "eval_episodes": args.eval_episodes,
        "run_dir": str(args.work / point_name(examples, seed, args.tag)),
    }
    return resolve(args.preset, overrides=overrides)


def run_point(args, examples: int, seed: int) -> None:
    out = args.results / f"{point_name(examples, seed, args.tag)}.json"
    result = json.loads(out.read_text()) if out.is_file() else None
    if result is not None and (not args.rl or "rl" in result):
        print(f"{out.name}: done")
        return
    config = point_config(args, examples, seed)
    if result is None:
        if examples == 0:
            model, tokenizer = load_model_and_tokenizer(config.model, config.dtype)
            seconds = 0.0
        else:
            run(config, until="sft")
            sft = config.folder / "sft"
            model, tokenizer = load_model(sft / FINAL, config), load_tokenizer(str(sft / FINAL))
            seconds = stage_seconds(json.loads((sft / "log.json").read_text())) or math.nan
        result = {
            "examples": examples,
            "seed": seed,
            "preset": args.preset,
            "tag": args.tag,
            "sft": {**_summary(evaluate_mpc(model, tokenizer, config)), "seconds": seconds},
            "config": config.to_dict(),
            "command": " ".join(sys.argv),
            "versions": _versions(),
        }
        _write(out, result)
    if args.rl and examples > 0:
        finished = config.folder / RESULTS  # a run folder that finished: read its results
        outcome = json.loads(finished.read_text()) if finished.is_file() else run(config)
        log = json.loads((config.folder / "rl" / "log.json").read_text())
        steps = [entry for entry in log if "step_time" in entry]
        generated = [entry for entry in steps if "reward" in entry]  # every num_iterations-th step
        spread = {
            key: float(np.mean([entry[key] for entry in steps if key in entry]))
            for key in sorted({k for entry in steps for k in entry if k.startswith("spread/")})
        }
        result["config"] = config.to_dict()  # the RL stage's settings (SFT's are the same)
        result["rl"] = {
            **_summary(outcome["eval"]),
            "seconds": outcome["seconds"]["rl"],
            "spread": spread,
            "frac_reward_zero_std": [entry[ZERO_STD] for entry in generated if ZERO_STD in entry],
            "reward": [entry["reward"] for entry in generated],
            "driving_reward": [entry["rewards/driving/mean"] for entry in generated],
        }
        _write(out, result)


def run_lines(args) -> None:
    """The reference-parameters rule and the SFT teacher on the same evaluation episodes."""
    out = args.results / "lines.json"
    if out.is_file():
        return
    config = point_config(args, 0, 0)
    teacher = data.teacher_rule(config.teacher, config.train_track, config.teacher_budget)
    draws = itertools.count()  # episode i gets the teacher's draw i, as in benchmarks/teachers.py
    lines = {
        "reference": _summary(
            evaluate_rule(config, lambda c: behaviors.reference_params(c.behavior, c.target_speed))
        ),
        "teacher": _summary(evaluate_rule(config, lambda c: teacher(c, next(draws)))),
        "config": config.to_dict(),
    }
    _write(out, lines)


def _setting(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    parsed = yaml.safe_load(value)
    if isinstance(parsed, str):  # YAML 1.1 reads 2e-4 as text
        with contextlib.suppress(ValueError):
            parsed = float(parsed)
    return key.strip(), parsed


def _optional_path(text: str) -> Path | None:
    return None if text == "none" else Path(text)


def _write(path: Path, value: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=1, default=str))


def _groups(points: list[dict]) -> dict[tuple[str, int], list[dict]]:
    """The points by (variant tag, SFT examples), each group sorted by seed."""
    groups: dict[tuple[str, int], list[dict]] = {}
    for point in points:
        groups.setdefault((point.get("tag", ""), point["examples"]), []).append(point)
    for group in groups.values():
        group.sort(key=lambda p: p["seed"])
    return groups


def seed_table(groups: dict[tuple[str, int], list[dict]]) -> str:
    """AvgImprove (± SE of its evaluation) per seed after SFT and after GRPO, one row per variant and stage,
    with the mean ± sd over the seeds; a seed without that stage reads ``-``."""
    seeds = sorted({p["seed"] for group in groups.values() for p in group})
    rows = [
        f"| dense variant | {' | '.join(f'seed {seed}' for seed in seeds)} | mean ± sd |",
        f"|---|{'---:|' * len(seeds)}---:|",
    ]
    for (tag, examples), group in sorted(groups.items()):
        config = group[0]["config"]
        variant = f"`{tag or group[0].get('preset', '')}`"
        if examples == 0:
            labels = {"sft": f"{variant}, untrained (0 SFT examples)"}
        else:
            labels = {
                "sft": f"{variant}, {examples} SFT examples in {config['sft_steps']} steps of "
                f"{config['sft_batch_size']}",
                "rl": f"+ GRPO ({config['rl_steps']} steps of {config['rl_prompts_per_step']} prompt x "
                f"{config['num_generations']}, lr {config['rl_learning_rate']:g}"
                f"{_iterations(config)})",
            }
        for stage, label in labels.items():
            by_seed = {p["seed"]: p[stage] for p in group if stage in p}
            if not by_seed:
                continue
            cells = [
                f"{by_seed[s]['avg_improve']:+.1f} ± {by_seed[s]['avg_improve_se']:.1f}"
                if s in by_seed
                else "-"
                for s in seeds
            ]
            mean = _mean_sd([e["avg_improve"] for e in by_seed.values()])
            rows.append(f"| {label} | {' | '.join(cells)} | {mean} |")
    return "\n".join(rows)


def _iterations(config: dict) -> str:
    """``, each generation trained N times`` where GRPO's ``num_iterations`` is above 1 (older results lack it)."""
    iterations = config.get("num_iterations", 1)
    return f", each generation trained {iterations} times" if iterations > 1 else ""


def summary_table(groups: dict[tuple[str, int], list[dict]], lines: dict) -> str:
    """One row per variant and SFT examples: the means over seeds, the parse rate, the distinct answers per
    behaviour and the SFT minutes; then the reference and teacher rules' AvgImprove on the same episodes."""
    rows = [
        "| variant | SFT examples | seeds | after SFT % (mean ± sd) | SE of one eval | parse % "
        "| distinct answers c/v/r/s | SFT min | after GRPO % (mean ± sd) | GRPO - SFT per seed |",
        "|---|---:|---:|---|---:|---:|---|---:|---|---|",
    ]
    for (tag, examples), group in sorted(groups.items()):
        sft = [p["sft"]["avg_improve"] for p in group]
        distinct = "/".join(
            f"{np.mean([p['sft']['per_behavior'][b]['distinct_answers'] for p in group]):.0f}"
            for b in behaviors.BEHAVIORS
        )
        rl = [p["rl"]["avg_improve"] for p in group if "rl" in p]
        deltas = ", ".join(
            f"{p['rl']['avg_improve'] - p['sft']['avg_improve']:+.1f}" for p in group if "rl" in p
        )
        rows.append(
            f"| {tag or group[0].get('preset', '')} | {examples} | {len(group)} | {_mean_sd(sft)} "
            f"| {np.mean([p['sft']['avg_improve_se'] for p in group]):.1f} "
            f"| {100 * np.mean([p['sft']['parse_rate'] for p in group]):.0f} | {distinct} "
            f"| {np.mean([p['sft']['seconds'] for p in group]) / 60:.1f} | {_mean_sd(rl) if rl else '-'} "
            f"| {deltas or '-'} |"
        )
    rules = ", ".join(
        f"{name} {lines[name]['avg_improve']:+.1f} ± {lines[name]['avg_improve_se']:.1f}"
        for name in ("reference", "teacher")
    )
    return "\n".join(rows) + f"\n\nThe rules on the same episodes (AvgImprove ± SE): {rules}."


def rl_lines(groups: dict[tuple[str, int], list[dict]]) -> str:
    """Per variant with GRPO runs: the gain over seeds, the SFT parse rate, the median share of groups with
    no reward spread and the RL stage's minutes, each per seed."""
    lines = []
    for (tag, examples), group in sorted(groups.items()):
        trained = [p for p in group if "rl" in p]
        if not trained:
            continue
        gains = [p["rl"]["avg_improve"] - p["sft"]["avg_improve"] for p in trained]
        zero = ", ".join(
            f"{np.median(p['rl']['frac_reward_zero_std']):.2f}"
            if p["rl"].get("frac_reward_zero_std")
            else "-"
            for p in trained
        )  # older results did not log it
        parse = ", ".join(f"{100 * p['sft']['parse_rate']:.0f}%" for p in trained)
        minutes = ", ".join(f"{p['rl']['seconds'] / 60:.0f}" for p in trained)
        seeds = ", ".join(str(p["seed"]) for p in trained)
        lines.append(
            f"`{tag or group[0].get('preset', '')}`, {examples} examples: GRPO gain {_mean_sd(gains)} points "
            f"(lowest seed {min(gains):+.1f}); SFT parse rate {parse}; median share of groups with no reward "
            f"spread {zero}; RL stage {minutes} min (seeds {seeds})."
        )
    return "\n\n".join(lines)


def report(args) -> None:
    """Render the tables from the saved points into ``--page`` (block ``learning:dense``) and draw the figure."""
    points = [json.loads(p.read_text()) for p in sorted(args.results.glob("sft-*.json"))]
    if not points:
        raise SystemExit(f"{args.results}: no sft-*.json points; run `bench_learning.py run` first")
    lines = load(args.results / "lines.json")
    groups = _groups(points)
    tables = f"{seed_table(groups)}\n\n{summary_table(groups, lines)}"
    publish(args, {args.block: "\n\n".join(filter(None, (tables, rl_lines(groups))))})
    if args.figure is not None:
        _figure(groups, lines, args.figure)
        print(f"\nfigure: {args.figure}")
    if args.curve is not None:
        _curve(groups, lines, args.curve)
        print(f"reward curve: {args.curve}")


def _mean_sd(values: list[float]) -> str:
    sd = f"{np.std(values, ddof=1):.1f}" if len(values) > 1 else "-"
    return f"{np.mean(values):+.1f} ± {sd}"


def _figure(groups: dict[tuple[str, int], list[dict]], lines: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    tags = sorted({tag for tag, _ in groups})
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for number, tag in enumerate(tags):
        xs = sorted(x for t, x in groups if t == tag)
        for stage, marker, style in (("sft", "o", "-"), ("rl", "s", "--")):
            colour = colours[(2 * number + (stage == "rl")) % len(colours)]
            done = [x for x in xs if all(stage in p for p in groups[(tag, x)])]
            for x in done:
                for point in groups[(tag, x)]:
                    ax.errorbar(x, point[stage]["avg_improve"], yerr=point[stage]["avg_improve_se"],
                                fmt=marker, color=colour, alpha=0.5, capsize=3)  # fmt: skip
            if done:
                means = [np.mean([p[stage]["avg_improve"] for p in groups[(tag, x)]]) for x in done]
                label = f"{tag + ': ' if tag else ''}after SFT{' + GRPO' if stage == 'rl' else ''}"
                ax.plot(done, means, marker, linestyle=style, color=colour, label=label)
    for name, style in (("reference", ":"), ("teacher", "--")):
        ax.axhline(
            lines[name]["avg_improve"], color="0.3", linestyle=style, linewidth=1, label=f"{name} rule"
        )
    ax.axhline(0, color="0.7", linewidth=0.8)
    xs = sorted({x for _, x in groups})
    ax.set_xscale("symlog", linthresh=max(1, min(x for x in xs if x > 0) if any(xs) else 1))
    ax.set_xticks(xs, [str(x) for x in xs])
    ax.set_ylim(max(-110, ax.get_ylim()[0]), 100)
    ax.set_xlabel("distinct SFT examples (variants name their batch size and epochs)")
    ax.set_ylabel("AvgImprove % (eval commands, ± SE)")
    ax.set_title("Dense SmolLM2-135M: what SFT teaches, and what GRPO keeps")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def _curve(groups: dict[tuple[str, int], list[dict]], lines: dict, path: Path) -> None:
    """Left: the driving term of the GRPO training reward per step (faint) and over the last :data:`WINDOW`
    steps, mean ± SE over seeds, per variant (each step scores two commands, so one step is noisy). Right: held-out AvgImprove
    after SFT and after GRPO per seed, with the SFT teacher's own level, the search teacher's and the
    per-episode ceiling (``teacher-search.json`` beside the dense results)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    search = load(RESULTS_DIR / "teacher-search.json")
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": (3, 2)})
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    trained = {
        key: [p for p in group if "reward" in p.get("rl", {})] for key, group in sorted(groups.items())
    }
    trained = {key: group for key, group in trained.items() if group}
    for number, ((tag, _), group) in enumerate(trained.items()):
        colour = colours[number % len(colours)]
        steps = min(len(p["rl"]["driving_reward"]) for p in group)  # the steps that generated
        every = group[0]["config"].get("num_iterations", 1)
        curves = np.array([p["rl"]["driving_reward"][:steps] for p in group])
        window = min(WINDOW, steps)
        smooth = np.array([np.convolve(c, np.ones(window) / window, "valid") for c in curves])
        x = np.arange(window, steps + 1) * every
        mean = smooth.mean(axis=0)
        se = smooth.std(axis=0, ddof=1) / np.sqrt(len(group)) if len(group) > 1 else 0 * mean
        label = f"{tag or group[0]['preset']} ({len(group)} seed{'s' if len(group) > 1 else ''})"
        left.plot(np.arange(1, steps + 1) * every, curves.mean(axis=0), color=colour, alpha=0.25, linewidth=0.8)
        unit = "generations" if every > 1 else "steps"
        left.plot(x, mean, color=colour, label=f"{label}: mean of the last {window} {unit}")
        left.fill_between(x, mean - se, mean + se, color=colour, alpha=0.2)
        for offset, stage in ((-0.1, "sft"), (0.1, "rl")):
            ys = [p[stage]["avg_improve"] for p in group]
            right.plot(
                [number + offset] * len(ys), ys, "o" if stage == "sft" else "s", color=colour, alpha=0.6
            )
        for p in group:
            right.plot([number - 0.1, number + 0.1], [p["sft"]["avg_improve"], p["rl"]["avg_improve"]],
                       color=colour, alpha=0.4)  # fmt: skip
    left.set_xlabel("GRPO step")
    left.set_ylabel("driving reward of the step's completions")
    left.set_title("GRPO training reward, driving term (mean ± SE over seeds)")
    left.legend(fontsize=8, loc="lower right")
    for value, style, label in (
        (lines["teacher"]["avg_improve"], "--", "SFT teacher's own answers"),
        (search["eval"]["avg_improve"], "-.", "search teacher"),
        (search["ceiling"]["avg_improve"], ":", "per-episode ceiling"),
    ):
        right.axhline(value, color="0.3", linestyle=style, linewidth=1, label=f"{label} {value:+.1f}")
    right.set_xticks(range(len(trained)), [tag or group[0]["preset"] for (tag, _), group in trained.items()])
    right.set_ylabel("held-out AvgImprove %")
    right.set_title("Per seed: SFT (circles) -> GRPO (squares)")
    right.set_xlim(-0.6, len(trained) - 0.4)
    right.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1))  # below: the points use the whole height
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)
    run_parser = commands.add_parser("run", help="SFT (and GRPO) points; resumable")
    run_parser.add_argument("--examples", type=int, nargs="+", default=[0, 64, 128, 256, 512])
    run_parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    run_parser.add_argument("--preset", default="cpu-study", choices=tuple(PRESETS))
    run_parser.add_argument(
        "--rl", action="store_true", help="go on with the preset's GRPO and evaluate again"
    )
    run_parser.add_argument("--eval-episodes", type=int, default=2)
    run_parser.add_argument("--epochs", type=int, default=1, help="SFT passes over the examples")
    run_parser.add_argument(
        "--set", type=_setting, action="append", default=[], metavar="KEY=VALUE",
        help="override a RunConfig field of the preset (YAML value), e.g. --set sft_learning_rate=2e-4",
    )  # fmt: skip
    run_parser.add_argument("--tag", default="", help="name of the variant (results file suffix)")
    run_parser.add_argument("--work", type=Path, default=Path("runs/learning"))
    report_parser = commands.add_parser("report", help="table and figure")
    report_parser.add_argument(
        "--figure", type=_optional_path, default=Path("docs/figures/learning.png"),
        help="AvgImprove against SFT examples ('none': no figure)",
    )  # fmt: skip
    report_parser.add_argument(
        "--curve",
        type=Path,
        help="also draw the GRPO reward curve over seeds and the levels it is measured against",
    )
    report_parser.add_argument(
        "--block", default="learning:dense", help="the page's block the tables go into"
    )
    for sub in (run_parser, report_parser):
        sub.add_argument("--results", type=Path, default=RESULTS_DIR)
    report_parser.add_argument(
        "--page", type=Path, default=DOCS / "learning.md",
        help="Markdown page the tables are written into, between their <!-- name:begin/end --> markers",
    )  # fmt: skip
    report_parser.add_argument("--no-page", action="store_true", help="print the tables only")
    args = parser.parse_args(argv)
    if args.command == "report":
        report(args)
        return
    args.set = dict(args.set)
    if args.epochs < 1:
        parser.error("--epochs must be at least 1")
    if args.eval_episodes < 2:
        parser.error("--eval-episodes must be at least 2 (a standard error needs two)")
    run_lines(args)
    for seed in args.seeds:
        for examples in args.examples:
            run_point(args, examples, seed)


if __name__ == "__main__":
    main()
