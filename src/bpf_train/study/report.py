"""The study's report: every table (Markdown) and figure from its results JSONs, and the ordering rule."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np

from bpf_train.config import RECIPES
from bpf_train.pages import write_block
from bpf_train.plots import Efficiency, cascade_pareto, pareto, removed_per_lost_point
from bpf_train.study.cascade import pair_label
from bpf_train.study.reference import gain_kept
from bpf_train.study.results import V1_NOTE, load_results, own_seconds, score
from bpf_train.study.settings import BEHAVIORS, ERRORS, MODULES, PRUNED, short
from racellm_env.parsing import check_format, parse_params


def _mean_sd(values, digits: int = 1) -> str:
    values = [v for v in values if not (isinstance(v, float) and math.isnan(v))]
    if not values:
        return "-"
    spread = f"{np.std(values, ddof=1):.{digits}f}" if len(values) > 1 else "-"
    return f"{np.mean(values):.{digits}f} ± {spread}"


def _percent(shares) -> str:
    """The mean of the recorded shares in percent, or - when none was recorded."""
    shares = [s for s in shares if s is not None]
    return f"{100 * np.mean(shares):.0f}" if shares else "-"


def _sd(values) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def paired(a: list[dict], b: list[dict]) -> dict[int, float]:
    """Per seed both arms have: score(a) - score(b)."""
    first, second = {r["seed"]: score(r) for r in a}, {r["seed"]: score(r) for r in b}
    return {seed: first[seed] - second[seed] for seed in sorted(first.keys() & second.keys())}


def link(a: list[dict] | None, b: list[dict] | None, strict: bool) -> bool | None:
    """Whether ``A > B`` (strict) or ``A >= B`` holds on the paired differences; None when undecided."""
    if not a or not b:
        return None
    d = list(paired(a, b).values())
    if len(d) < 2:
        return None
    mean, sd = float(np.mean(d)), float(np.std(d, ddof=1))
    return mean > sd if strict else mean >= -sd


def ordering(group: dict[str, list[dict]]) -> str:
    """The sentence on the paper's ordering at one ratio (``group``: recipe -> results), by :func:`link`."""
    links = [("bpf-sft-rl", "bpf-rl", False), ("bpf-rl", "ptp+r", True), ("ptp+r", "ptp", False)]
    links += [(other, "sft-stage", False) for other in ("ptp", "ptp+r", "bpf-rl", "bpf-sft-rl")]
    missing = [r for r in PRUNED if r not in group]
    if missing:
        return f"cannot be decided yet: no {', '.join(missing)} result"
    verdicts = {(a, b): link(group[a], group[b], strict) for a, b, strict in links}
    if any(v is None for v in verdicts.values()):
        return "cannot be decided yet: fewer than 2 seeds paired for some arms"

    def text(a, b, strict):
        d = list(paired(group[a], group[b]).values())
        return f"{a} {'>' if strict else '>='} {b} ({np.mean(d):+.1f} ± {np.std(d, ddof=1):.1f})"

    failed = [text(a, b, strict) for a, b, strict in links if not verdicts[(a, b)]]
    if not failed:
        return "holds: " + ", ".join(text(a, b, s) for a, b, s in links[:3]) + ", and sft-stage is lowest"
    return "does not hold; failing: " + "; ".join(failed)


def module_report(module: str, results: list[dict], figures: Path) -> str:
    """Per model and ratio: the arms' table, the paired differences and the ordering sentence; the module's
    Pareto and removed-per-lost-point figures."""
    groups: dict[tuple[str, str, float], list[dict]] = {}
    for r in results:
        groups.setdefault((r["model"], r["recipe"], r["target"]), []).append(r)
    params = {arm: float(np.mean([r["params"] for r in group])) for arm, group in groups.items()}
    mean = {arm: float(np.mean([score(r) for r in group])) for arm, group in groups.items()}
    dense = {arm[0]: arm for arm in groups if arm[1] == "dense"}
    largest = max(dense, key=lambda model: params[dense[model]], default=None)

    def removed_per_point(arm) -> float | None:
        model, recipe, _ = arm
        reference = dense.get(largest if recipe == "dense" else model)
        if reference is None or reference == arm:
            return None
        return _per_point(params[reference] - params[arm], mean[reference] - mean[arm])

    def efficiency_bar(arm, label: str) -> Efficiency:
        """The figure's bar: the table's value, its range at the loss ± the sd of the per-seed losses, and
        each seed's value against the dense run of that seed."""
        reference = dense[largest if arm[1] == "dense" else arm[0]]
        removed, lost = params[reference] - params[arm], mean[reference] - mean[arm]
        losses = list(paired(groups[reference], groups[arm]).values())
        spread = _sd(losses)
        return Efficiency(label, arm[1], _per_point(removed, lost), _per_point(removed, lost + spread),
                          _per_point(removed, lost - spread), [_per_point(removed, x) for x in losses])  # fmt: skip

    what = "AvgImprove %" if module == "mpc" else "accuracy %"
    columns = ["model", "arm", "target", "seeds", "parameters (M)", f"{what} (mean ± sd)"]
    columns += [
        "M removed per lost point",
        *((*ERRORS, "parse %") if module == "mpc" else ("format %",)),
        "tokens",
        *(() if module == "mpc" else ("answers 'adhering' %",)),
    ]

    def row(arm) -> str:
        group, efficiency = groups[arm], removed_per_point(arm)
        cells = [short(arm[0]), arm[1], f"{arm[2]:g}", str(len(group)), f"{params[arm] / 1e6:.1f}"]
        cells.append(_mean_sd([score(r) for r in group]))
        cells.append(
            "-" if efficiency is None else "no loss" if math.isinf(efficiency) else f"{efficiency:.2f}"
        )
        if module == "mpc":
            cells += [_mean_sd([r["eval"]["per_behavior"][b]["error"] for r in group], 3) for b in BEHAVIORS]
            cells.append(_percent([r["eval"]["parse_rate"] for r in group]))
        else:
            cells.append(_percent([r["eval"]["format_rate"] for r in group]))
        cells.append(f"{np.mean([r['eval']['tokens_per_answer'] for r in group]):.0f}")
        if module == "decision":
            cells.append(_percent([r["eval"].get("answers_adhering") for r in group]))
        return "| " + " | ".join(cells) + " |"

    order = {recipe: i for i, recipe in enumerate(RECIPES)}
    lines = [f"## {'MPC' if module == 'mpc' else 'Decision'} module ({what})"]
    if module == "decision":
        cases = sorted({r["config"]["eval_decision_cases"] for r in results})
        lines.append(f"\nAccuracy on {' or '.join(map(str, cases))} held-out decision cases per run.")
        adhering = sorted({r["eval"]["labels_adhering"] for r in results if "labels_adhering" in r["eval"]})
        if len(adhering) == 1:
            lines[-1] += (
                f" {100 * adhering[0]:.1f}% of them adhere, so one verdict given to every case scores "
                f'{100 * adhering[0]:.1f}% ("adhering") or {100 - 100 * adhering[0]:.1f}% ("not adhering"); '
                'the last column says how often an arm answers "adhering" (- where its run did not record it).'
            )
    bars = []
    for model in sorted({arm[0] for arm in groups}, key=lambda m: -params.get(dense.get(m), 0)):
        mine = sorted((a for a in groups if a[0] == model), key=lambda a: (a[2], order[a[1]]))
        for target in sorted({a[2] for a in mine if a[1] != "dense"}) or [None]:
            shown = [a for a in mine if a[1] == "dense" or a[2] == target]
            title = short(model) + (f", {target:.0%}" if target else "")
            lines += ["", f"### {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
            lines += [row(arm) for arm in shown]
            if target is None:
                continue
            at = {a[1]: groups[a] for a in shown if a[1] != "dense"}
            lines.append("")
            for a in ("bpf-sft-rl", "bpf-rl"):
                if a in at and "ptp+r" in at:
                    d = paired(at[a], at["ptp+r"])
                    each = ", ".join(f"s{seed} {v:+.1f}" for seed, v in d.items())
                    lines.append(f"- paired {a} - ptp+r: {_mean_sd(list(d.values()))} points ({each})")
            lines.append(f"- at {target:.0%}, the paper's ordering (bpf-sft-rl >= bpf-rl > ptp+r >= ptp, "
                         f"sft-stage lowest) {ordering(at)}.")  # fmt: skip
        for arm in mine:
            efficiency = removed_per_point(arm)
            if efficiency is not None:
                label = f"{arm[1]}\n{arm[2]:.0%}"
                bars.append(efficiency_bar(arm, f"{short(model)}\n{label}" if len(dense) > 1 else label))
    figures.mkdir(parents=True, exist_ok=True)
    name = "AvgImprove" if module == "mpc" else "decision accuracy"
    pareto([r["path"] for r in results], figures / f"study_{module}_pareto.png",
           title=f"Schedule study: parameters vs {name} ({module} module)")  # fmt: skip
    if bars:
        removed_per_lost_point(bars, figures / f"study_{module}_efficiency.png")
    return "\n".join(lines)


def gain_report(module: str, results: list[dict], references: list[dict]) -> str | None:
    """Per model, pruned arm and ratio: the RL gain kept (:func:`bpf_train.study.reference.gain_kept`) per seed
    and its mean ± sd, beside the dense SFT and RL scores and the one-shot pruned SFT model's; None without
    references."""
    reference = {
        (r["config"]["model"], r["ratio"], r["seed"]): score(r) for r in references if r["module"] == module
    }
    dense = {(r["model"], r["seed"]): score(r) for r in results if r["recipe"] == "dense"}
    rows = []
    for model in sorted({r["model"] for r in results}):
        seeds = sorted(s for m, s in dense if m == model and (model, 0.0, s) in reference)
        if not seeds:
            continue
        sft = [reference[(model, 0.0, s)] for s in seeds]
        rl = [dense[(model, s)] for s in seeds]
        rows.append(f"| {short(model)} | dense | 0 | {_mean_sd(sft)} | {_mean_sd(rl)} | | "
                    f"RL gain {_mean_sd(np.subtract(rl, sft))} points |")  # fmt: skip
        for recipe in PRUNED:
            for ratio in sorted(
                {r["target"] for r in results if r["model"] == model and r["recipe"] == recipe}
            ):
                kept = {
                    r["seed"]: 100 * gain_kept(score(r), reference[(model, ratio, r["seed"])],
                                               dense[(model, r["seed"])], reference[(model, 0.0, r["seed"])])
                    for r in results
                    if r["model"] == model and r["recipe"] == recipe and r["target"] == ratio
                    and r["seed"] in seeds and (model, ratio, r["seed"]) in reference
                }  # fmt: skip
                if not kept:
                    continue
                pruned = [reference[(model, ratio, s)] for s in kept]
                arm = [score(r) for r in results if r["model"] == model and r["recipe"] == recipe
                       and r["target"] == ratio and r["seed"] in kept]  # fmt: skip
                per_seed = ", ".join(f"s{s} {v:+.0f}%" for s, v in sorted(kept.items()))
                rows.append(f"| {short(model)} | {recipe} | {ratio:g} | {_mean_sd(pruned)} | {_mean_sd(arm)} "
                            f"| {per_seed} | {_mean_sd(list(kept.values()), 0)}% |")  # fmt: skip
    if not rows:
        return None
    metric = "AvgImprove %" if module == "mpc" else "accuracy %"
    return "\n".join([
        f"### RL gain kept, {module} module",
        "",
        "(arm - the dense SFT model pruned once to the arm's ratio, no RL) / (dense arm - dense SFT model), per "
        f"seed. Columns: the pruned SFT model's {metric} (dense: the SFT model's), the arm's (dense: after RL).",
        "",
        "| model | arm | ratio | SFT model pruned once | arm | RL gain kept per seed | mean ± sd |",
        "|---|---|---:|---:|---:|---|---:|",
        *rows,
    ])  # fmt: skip


def _per_point(removed: float, lost: float) -> float:
    """Millions of parameters removed per point lost; a loss under the table's 0.05 points (float noise of the
    same answers) or a gain is no loss (infinite)."""
    return removed / 1e6 / lost if lost >= 0.05 else math.inf


def cascade_report(results: list[dict], figures: Path) -> str:
    groups: dict[tuple[float, float], list[dict]] = {}
    for r in results:
        groups.setdefault((r["decision_target"], r["mpc_target"]), []).append(r)
    lines = ["## The cascade (decision -> MPC, BPF-SFT/RL; latency on llama.cpp Q5_K_M)", "",
             "| pair (decision/MPC) | seeds | parameters decision + MPC (M) | end-to-end AvgImprove % | "
             "MPC alone % | decision accuracy % | decision tokens | MPC tokens | latency s | decision s | MPC s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    points = {}
    for (d, m), group in sorted(groups.items()):
        timed = [r["latency"] for r in group if r["latency"]]
        scores = [r["eval"]["avg_improve"] for r in group]
        lines.append(
            f"| {pair_label(d, m)} | {len(group)} | {_pair_params(group[0]):.1f} | {_mean_sd(scores)} | "
            f"{_mean_sd([r['alone']['mpc_avg_improve'] for r in group])} | "
            f"{_mean_sd([100 * r['alone']['decision_accuracy'] for r in group])} | {_latency_cells(timed)} |"
        )
        points[pair_label(d, m)] = {"label": f"{pair_label(d, m)} n={len(group)}", "params": _pair_params(group[0]),
                                    "score": float(np.mean(scores)), "score_sd": _sd(scores), "seeds": scores}  # fmt: skip
    runs: dict[tuple[int, tuple[str, ...]], list[dict]] = {}
    for r in results:
        if r["latency"]:
            label = pair_label(r["decision_target"], r["mpc_target"])
            runs.setdefault((r["seed"], tuple(r["latency"].get("timed_with", [label]))), []).append(r)
    together = {key: group for key, group in runs.items() if len(key[1]) > 1}
    alone = sorted((pair_label(r["decision_target"], r["mpc_target"]), seed)
                   for (seed, labels), group in runs.items() if len(labels) == 1 for r in group)  # fmt: skip
    latency_label = "end-to-end latency on llama.cpp (s)"
    if together:
        lines += ["", "Latency timed side by side (one llama.cpp run per seed, the pairs interleaved case by case, so "
                  "that a slow spell of the machine falls on every pair alike: these compare):"]  # fmt: skip
        for (seed, _), group in sorted(together.items()):
            lines += ["", f"Seed {seed}:", "",
                      "| pair (decision/MPC) | parameters (M) | end-to-end AvgImprove % | decision tokens | "
                      "MPC tokens | latency s | decision s | MPC s | decision format on llama.cpp % | "
                      "MPC answers parse on llama.cpp % |", "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
            for r in sorted(group, key=lambda r: (r["decision_target"], r["mpc_target"])):
                lines.append(f"| {pair_label(r['decision_target'], r['mpc_target'])} | {_pair_params(r):.1f} | "
                             f"{r['eval']['avg_improve']:.1f} | {_latency_cells([r['latency']])} | "
                             f"{_deployed_format(r['latency'])} |")  # fmt: skip
        (seed, _), group = max(together.items(), key=lambda item: (len(item[0][1]), -item[0][0]))
        for r in group:
            points[pair_label(r["decision_target"], r["mpc_target"])]["latency"] = r["latency"]["seconds"]
        latency_label = f"end-to-end latency on llama.cpp (s), seed {seed}, one run"
    else:
        for (d, m), group in groups.items():
            timed = [r["latency"]["seconds"] for r in group if r["latency"]]
            if timed:
                points[pair_label(d, m)] |= {"latency": float(np.mean(timed)), "latency_sd": _sd(timed)}
    if alone:
        lines += ["", "Timed alone, one run each (these compare only within a run): "
                  + ", ".join(f"{label} seed {seed}" for label, seed in alone) + "."]  # fmt: skip
    cascade_pareto(list(points.values()), figures / "study_cascade.png", latency_label=latency_label)
    return "\n".join(lines)


def _pair_params(result: dict) -> float:
    return (result["params"]["decision"] + result["params"]["mpc"]) / 1e6


def _latency_cells(timed: list[dict]) -> str:
    """Tokens and seconds per stage of a pair's llama.cpp latency (means over ``timed``; '-' if untimed)."""
    if not timed:
        return " | ".join(["-"] * 5)
    tokens = [f"{np.mean([t[key] for t in timed]):.0f}" for key in ("decision_tokens", "mpc_tokens")]
    seconds = [f"{np.mean([t[key] for t in timed]):.2f}" for key in ("decision_seconds", "mpc_seconds")]
    return " | ".join([*tokens, _mean_sd([t["seconds"] for t in timed], 2), *seconds])


def _deployed_format(latency: dict) -> str:
    """How often the timed llama.cpp answers keep the format the evaluation scores (a decision answer's one
    reasoning and one answer block, an MPC parameter dict that parses), in percent: decision | MPC."""
    cases = latency["cases"]
    decision = np.mean([check_format(case["decision_text"]) is None for case in cases])
    mpc = np.mean([parse_params(case["mpc_text"]).found for case in cases])
    return f"{100 * decision:.0f} | {100 * mpc:.0f}"


def deploy_report(results: list[dict]) -> str:
    from bpf_train.deploy import BenchResult, format_bench_table

    lines = ["## Deployment of the trained models (llama.cpp Q5_K_M)"]
    names = [f.name for f in dataclasses.fields(BenchResult)]
    for r in sorted(results, key=lambda r: (r["module"], r["seed"])):
        s = r["settings"]
        lines += ["", f"### {r['module']} module, seed {r['seed']} ({s['threads']} thread(s), pp{s['n_prompt']} + "
                  f"tg{s['n_gen']}, median of {s['repetitions']}; load average {r['load_average'][0]:.1f} -> "
                  f"{r['load_average'][-1]:.1f})", ""]  # fmt: skip
        rows = []
        for row in r["rows"]:
            name = "dense" if row["recipe"] == "dense" else f"{row['recipe']} {row['target']:.0%}"
            label = f"{name} ({row['params'] / 1e6:.1f} M, align {row['align_mlp']})"
            rows.append(BenchResult(**{**{k: row[k] for k in names}, "name": label}))
        lines.append(format_bench_table(rows))
    return "\n".join(lines)


def time_report(found: dict[str, list[dict]]) -> str:
    """Measured own seconds per module, recipe and stage (mean over runs), and the hours of what ran."""
    lines = ["## Time on 2 cores (mean own seconds per arm; shared steps counted once)", "",
             "| module | arm | runs | SFT s | RL s | recovery s | eval s | total h |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    by_arm: dict[tuple[str, str], list[dict]] = {}
    for r in found["arm"]:
        by_arm.setdefault((r["module"], r["recipe"]), []).append(own_seconds(r))
    for (module, recipe), runs in sorted(by_arm.items(), key=lambda x: (x[0][0], RECIPES.index(x[0][1]))):
        cells = [
            f"{np.mean([s.get(stage, 0.0) for s in runs]):.0f}" for stage in ("sft", "rl", "recovery", "eval")
        ]
        lines.append(f"| {module} | {recipe} | {len(runs)} | {' | '.join(cells)} | "
                     f"{np.mean([sum(s.values()) for s in runs]) / 3600:.2f} |")  # fmt: skip
    parts = [("arms", sum(sum(own_seconds(r).values()) for r in found["arm"]))]
    parts.append(("cascade pairs", sum(sum(r["seconds"].values()) for r in found["cascade"])))
    parts.append(("deployment tables", sum(sum(r["seconds"].values()) for r in found["deploy"])))
    lines += ["", "So far: " + ", ".join(f"{name} {seconds / 3600:.1f} h" for name, seconds in parts) + "."]
    return "\n".join(lines)


def sections(results_dir: Path, figures: Path) -> dict[str, str]:
    """The report's sections (Markdown) by name ('v1', 'mpc', 'mpc-gain-kept', 'decision', ..., 'cascade', 'deploy',
    'time'), those
    the results JSONs in ``results_dir`` have, in order; writes their figures into ``figures``."""
    found = load_results(results_dir)
    parts = {"v1": V1_NOTE} if any(r.get("v1") for r in found["arm"]) else {}
    for module in MODULES:
        results = [r for r in found["arm"] if r["module"] == module]
        if results:
            parts[module] = module_report(module, results, figures)
            gains = gain_report(module, results, found["reference"])
            if gains:
                parts[f"{module}-gain-kept"] = gains
    if found["cascade"]:
        parts["cascade"] = cascade_report(found["cascade"], figures)
    if found["deploy"]:
        parts["deploy"] = deploy_report(found["deploy"])
    if found["arm"]:
        parts["time"] = time_report(found)
    return parts


def report(results_dir: Path, figures: Path, page: Path | None = None) -> str:
    """Every table (Markdown) and figure of the study from the results JSONs in ``results_dir``; with ``page``,
    each section is also written into that page between its markers (:func:`block_name`), its headings one
    level down (the page's own ``##`` headings hold them)."""
    parts = sections(results_dir, figures)
    for section, markdown in parts.items() if page else ():
        write_block(page, block_name(results_dir, section), re.sub(r"^(#+) ", r"#\1 ", markdown, flags=re.M))
    return "\n\n".join(parts.values()) or f"no results in {results_dir}"


def block_name(results_dir: Path, section: str) -> str:
    """The name of a section's marked block in the study's page: ``<results folder>-report:<section>``."""
    return f"{Path(results_dir).name}-report:{section}"
