"""The study's command line (``python benchmarks/study.py``); docs/study.md is its guide.

    python benchmarks/study.py plan                        # what is not run yet, with the commands, in order
    python benchmarks/study.py run --module mpc            # dense + every arm at 20% and 45%, seeds 0-2
    python benchmarks/study.py run --module decision --seeds 1 --arms dense bpf-rl@0.2   # some arms, in order
    python benchmarks/study.py reference --module mpc      # the dense SFT model pruned once per ratio (RL gain kept)
    python benchmarks/study.py cascade                     # trained decision -> MPC modules, the paper's pairs
    python benchmarks/study.py deploy                      # llama.cpp Q5_K_M table of the trained models
    python benchmarks/study.py report                      # every table and figure, from --results, into --page

Everything resumes where it stopped: a finished arm, pair or table is kept (its results JSON exists) and
skipped; an interrupted arm resumes from its newest checkpoint (``bpf-train``'s resume).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from bpf_train.models import EMBEDDED
from bpf_train.presets import PRESETS
from bpf_train.study.arms import run_arm
from bpf_train.study.cascade import run_pair, time_pairs
from bpf_train.study.deploy import run_deploy
from bpf_train.study.plan import plan
from bpf_train.study.reference import run_reference
from bpf_train.study.report import report
from bpf_train.study.settings import (
    CASCADE_PAIRS,
    DECISION_CASES,
    DEPLOY_RATIOS,
    MLP_ALIGN,
    MODULES,
    RATIOS,
    RESULTS_DIR,
    Study,
    arms,
    parse_arm,
)

PAGE = Path("docs/study.md")
"""The study's page, which ``report`` writes its tables into."""


def _override(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set takes KEY=VALUE (a RunConfig key), got {text!r}")
    return key, yaml.safe_load(value)


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--preset", default="cpu-study", choices=tuple(PRESETS))
    common.add_argument("--model", default=EMBEDDED)
    common.add_argument(
        "--work", type=Path, default=Path("runs/study"), help="run folders (checkpoints, GGUF)"
    )
    common.add_argument("--results", type=Path, default=RESULTS_DIR, help="results JSONs (committed)")
    common.add_argument(
        "--decision-cases", type=int, default=DECISION_CASES, help="decision evaluation cases"
    )
    common.add_argument("--mlp-align", type=int, default=MLP_ALIGN, help="kept MLP widths a multiple of this")
    common.add_argument("--decision-work", type=Path, help="the decision arms' run folders, if not in --work "
                        "(a study of MPC variants reads another study's decision models)")  # fmt: skip
    common.add_argument("--set", type=_override, action="append", default=[], metavar="KEY=VALUE",
                        help="a RunConfig setting for every arm (repeatable)")  # fmt: skip
    seeded = argparse.ArgumentParser(add_help=False)
    seeded.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="action", required=True)
    train = sub.add_parser("run", parents=[common, seeded], help="train and evaluate arms (resumable)")
    train.add_argument("--module", default="mpc", choices=MODULES)
    train.add_argument("--arms", nargs="*", help="recipe@ratio (or dense), run in this order; default: all")
    train.add_argument("--ratios", type=float, nargs="+", default=list(RATIOS))
    train.add_argument("--rebuild", action="store_true", help="train again the dense and bpf-sft-rl arms whose "
                       "results are in but whose run folders lost their models (the cascade and deployment read "
                       "them); their results files are kept")  # fmt: skip
    train.add_argument(
        "--keep-all", action="store_true", help="keep every checkpoint and model of finished arms"
    )
    reference = sub.add_parser("reference", parents=[common, seeded], help="the dense arm's SFT model pruned "
                               "once to each ratio, no RL: what an arm's RL gain kept is measured against")  # fmt: skip
    reference.add_argument("--module", default="mpc", choices=MODULES)
    reference.add_argument("--ratios", type=float, nargs="+", default=list(RATIOS))
    sub.add_parser("plan", parents=[common, seeded], help="what is not run yet, with its commands")
    llama = argparse.ArgumentParser(add_help=False)
    llama.add_argument("--threads", type=int, default=1, help="llama.cpp threads (1: stable on shared cores)")
    cascade = sub.add_parser("cascade", parents=[common, seeded, llama], help="the decision -> MPC pairs")
    cascade.add_argument("--pairs", nargs="+", metavar="D/M", help="decision/MPC ratios, e.g. 0.3/0.1; "
                         "default: " + " ".join(f"{d:g}/{m:g}" for d, m in CASCADE_PAIRS))  # fmt: skip
    cascade.add_argument("--align-mlp", type=int, default=0, help="export's MLP padding (0: none)")
    cascade.add_argument("--latency-cases", type=int, default=20, help="cascade cases timed on llama.cpp")
    cascade.add_argument("--n-ctx", type=int, default=4096, help="llama.cpp context of each stage")
    deploy = sub.add_parser("deploy", parents=[common, llama], help="llama.cpp table of the trained models")
    deploy.add_argument("--modules", nargs="+", default=list(MODULES), choices=MODULES)
    deploy.add_argument("--seed", type=int, default=0, help="the seed whose trained models are measured")
    deploy.add_argument("--ratios", type=float, nargs="+", default=DEPLOY_RATIOS)
    deploy.add_argument("--align-mlp", type=int, nargs="+", default=[0, 256], help="exports to compare")
    deploy.add_argument("--n-prompt", type=int, default=128)
    deploy.add_argument("--n-gen", type=int, default=64)
    deploy.add_argument("--repetitions", type=int, default=7)
    show = sub.add_parser("report", parents=[common], help="every table and figure from --results, printed "
                          "and written into --page")  # fmt: skip
    show.add_argument("--figures", type=Path, default=Path("docs/figures"), help="folder of the figures")
    show.add_argument("--page", type=Path, default=PAGE, help="Markdown page the tables are written into, each "
                      "between its markers (<!-- <results folder>-report:<section>:begin/end -->; appended "
                      "where the page has none)")  # fmt: skip
    show.add_argument("--no-page", action="store_true", help="print the tables only")
    return parser


def _pairs(texts: list[str] | None, parser) -> list[tuple[float, float]]:
    if not texts:
        return list(CASCADE_PAIRS)
    pairs = []
    for text in texts:
        try:
            d, m = (float(v) for v in text.split("/"))
        except ValueError:
            d = m = -1.0
        if not (0 <= d < 1 and 0 <= m < 1):
            parser.error(f"pair {text!r}: expected decision/MPC ratios in [0, 1), e.g. 0.3/0.1")
        pairs.append((d, m))
    return pairs


def main(argv: list[str] | None = None) -> None:
    parser = _parser()
    args = parser.parse_args(argv)
    study = Study(args.preset, args.model, args.work, args.results, args.decision_cases, args.mlp_align,
                  dict(args.set), getattr(args, "keep_all", False), args.decision_work)  # fmt: skip
    if args.action == "report":
        print(report(study.results, args.figures, page=None if args.no_page else args.page))
        return
    try:
        study.config("mpc", "bpf-sft-rl", 0.2, 0)  # bad settings fail here, before any work
    except ValueError as error:
        parser.error(str(error))
    if study.decision_cases < DECISION_CASES:
        print(f"warning: {study.decision_cases} decision cases, fewer than the study's {DECISION_CASES}")
    if args.action == "plan":
        print(plan(study, args.seeds))
    elif args.action == "run":
        chosen = [parse_arm(arm, parser) for arm in args.arms] if args.arms else arms(args.ratios)
        for seed in args.seeds:
            for recipe, ratio in chosen:
                print(run_arm(study, args.module, recipe, ratio, seed, args.rebuild))
    elif args.action == "reference":
        for seed in args.seeds:
            for ratio in dict.fromkeys((0.0, *args.ratios)):
                run_reference(study, args.module, ratio, seed)
    elif args.action == "cascade":
        for seed in args.seeds:
            for d, m in _pairs(args.pairs, parser):
                run_pair(study, d, m, seed, args)
            time_pairs(study, seed, args)
    elif args.action == "deploy":
        for module in args.modules:
            run_deploy(study, module, args.seed, args)
