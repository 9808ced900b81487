"""The study's results files: written whole or not at all, read back by kind, scored."""

from __future__ import annotations

import json
from pathlib import Path

V1_NOTE = (
    "**Study v1** (results files without a 'kind', as in benchmarks/results/study-v1/): the first study, MPC module "
    "only, trained with the recipe before issue 13's prompts, teachers and presets (its `cpu-study` then: SFT 12 "
    "steps of 4 examples, compact prompts, teachers of budget 8, RL on training_ring at temperature 1, 20 "
    "evaluation episodes). Not comparable with a later "
    "study's results."
)
"""What the report says of results an earlier study wrote (arm files with no 'kind')."""


def write(path: Path, content: dict) -> None:
    """Write ``content`` as JSON to ``path``; the file appears complete or not at all."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(content, indent=1, default=str))
    partial.rename(path)


def without_lists(mapping: dict) -> dict:
    """``mapping`` without its list values (an evaluation without its per-case answers)."""
    return {k: v for k, v in mapping.items() if not isinstance(v, list)}


def load_results(folder: Path) -> dict[str, list[dict]]:
    """The results JSONs of ``folder`` by kind ('arm', 'reference', 'cascade', 'deploy'); an arm file with no kind is from
    study v1 (:data:`V1_NOTE`, marked ``"v1": True``), an MPC arm."""
    found: dict[str, list[dict]] = {"arm": [], "reference": [], "cascade": [], "deploy": []}
    for path in sorted(Path(folder).glob("*.json")):
        result = json.loads(path.read_text())
        if "kind" not in result:
            result.update(kind="arm", v1=True, module=result.get("module", "mpc"))
        result["path"] = path
        found[result["kind"]].append(result)
    return found


def score(result: dict) -> float:
    """AvgImprove % (MPC) or accuracy % (decision)."""
    evaluation = result["eval"]
    return evaluation["avg_improve"] if result["module"] == "mpc" else 100 * evaluation["accuracy"]


def own_seconds(result: dict) -> dict[str, float]:
    """Seconds per stage this study spent on an arm (its shared stages not counted)."""
    return result["own_seconds"] if "own_seconds" in result else result["seconds"]
