"""The study's plan: what is not run yet, part by part, with the commands that run it and its hours."""

from __future__ import annotations

import shutil

import numpy as np

from bpf_train.study.arms import lost_models, rebuild_commands
from bpf_train.study.cascade import cascade_result, pair_label
from bpf_train.study.deploy import deploy_result
from bpf_train.study.results import load_results, own_seconds
from bpf_train.study.settings import (
    CASCADE_PAIRS,
    CASCADE_RECIPE,
    DEPLOY_RATIOS,
    LATER_RATIOS,
    MODULES,
    RATIOS,
    SCRIPT,
    SHARED_SFT,
    Study,
    arm_label,
    arms,
    cascade_recipe,
)


def plan(study: Study, seeds: list[int]) -> str:
    """What is not run yet, part by part in the issue's order, with the exact commands that run it and its
    hours estimated from the arms already measured (mean own seconds of the same module and recipe)."""
    found = load_results(study.results)
    measured: dict[tuple[str, str], list[float]] = {}
    for r in found["arm"]:
        if r["model"] == study.model:
            measured.setdefault((r["module"], r["recipe"]), []).append(sum(own_seconds(r).values()))
    flags = study.flags()
    lines, number = [], 0

    def arms_part(title: str, module: str, chosen: list[tuple[str, float]]) -> None:
        nonlocal number
        number += 1
        todo = {s: [a for a in chosen if not study.result(module, *a, s).is_file()] for s in seeds}
        count = sum(map(len, todo.values()))
        known = [
            np.mean(measured[(module, a[0])]) for s in seeds for a in todo[s] if (module, a[0]) in measured
        ]
        hours = (
            f"about {sum(known) / 3600:.1f} h for {len(known)} of them at the measured times"
            if known
            else "no arm of these kinds measured yet"
        )
        lines.append(f"{number}. {title}: {len(chosen) * len(seeds) - count} of {len(chosen) * len(seeds)} arms done"
                     + (f"; {count} to run ({hours})" if count else ""))  # fmt: skip
        # ptp, ptp+r and bpf-rl copy the dense arm's steps; without its models each would train them alone.
        rebuild_part([(module, "dense", 0.0, s) for s in seeds if any(r in SHARED_SFT for r, _ in todo[s])])
        for s in seeds:
            if todo[s]:
                names = " ".join(arm_label(*a) for a in todo[s])
                lines.append(f"   {SCRIPT} run --module {module} --seeds {s} --arms {names}{flags}")

    def rebuild_part(wanted: list[tuple[str, str, float, int]]) -> None:
        lost = lost_models(study, wanted)
        if lost:
            hours = sum(np.mean(measured[(m, r)]) for m, r, _, _ in lost) / 3600  # their results are measured
            lines.append(f"   first, {len(lost)} arm(s) whose results are in but whose models {study.work} no "
                         f"longer holds (about {hours:.1f} h):")  # fmt: skip
            lines.extend(f"   {command}" for command in rebuild_commands(study, lost))

    seeds_flag = " ".join(map(str, seeds))
    arms_part("MPC module at 20% and 45%, every arm", "mpc", arms(RATIOS))
    arms_part("decision module at 20% and 45%, every arm", "decision", arms(RATIOS))
    for module, index in (("mpc", 1), ("decision", 0)):
        ratios = sorted({pair[index] for pair in CASCADE_PAIRS} - {0.0, *RATIOS})
        arms_part(f"the cascade's other {module} models", module,
                  arms(ratios, with_dense=False, recipes_=(CASCADE_RECIPE,)))  # fmt: skip
    pairs = [
        (d, m, s) for d, m in CASCADE_PAIRS for s in seeds if not cascade_result(study, d, m, s).is_file()
    ]
    number += 1
    lines.append(f"{number}. the cascade: {len(CASCADE_PAIRS) * len(seeds) - len(pairs)} of "
                 f"{len(CASCADE_PAIRS) * len(seeds)} pairs done"
                 + (f"; {', '.join(sorted({pair_label(d, m) for d, m, _ in pairs}))} to run" if pairs else ""))  # fmt: skip
    if pairs:
        rebuild_part(
            [(m, cascade_recipe(r), r, s) for d, mpc, s in pairs for m, r in (("mpc", mpc), ("decision", d))]
        )
        lines.append(f"   {SCRIPT} cascade --seeds {seeds_flag}{flags}")
    rest = [a for a in arms(LATER_RATIOS, with_dense=False) if a[0] != CASCADE_RECIPE]
    arms_part("MPC module at 10% and 30%, the other arms", "mpc", rest)
    number += 1
    left = [m for m in MODULES if not deploy_result(study, m, seeds[0]).is_file()]
    lines.append(f"{number}. deployment of the trained models (seed {seeds[0]}): "
                 + (f"{', '.join(left)} to run" if left else "done"))  # fmt: skip
    if left:
        rebuild_part([(m, cascade_recipe(r), r, seeds[0]) for m in left for r in (0.0, *DEPLOY_RATIOS)])
        lines.append(f"   {SCRIPT} deploy --modules {' '.join(left)} --seed {seeds[0]}{flags}")
    held = sum(f.stat().st_size for f in study.work.rglob("*") if f.is_file()) if study.work.is_dir() else 0
    disk = next(p for p in (study.work, *study.work.absolute().parents) if p.exists())
    lines.append(f"{study.work} holds {held / 1e9:.1f} GB; {shutil.disk_usage(disk).free / 1e9:.1f} GB free on its disk "
                 "(the whole study ends near 23 GB: see docs/study.md)")  # fmt: skip
    return "\n".join(lines)
