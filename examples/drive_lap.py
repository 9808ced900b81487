"""Drive a lap of the evaluation track twice, with the default MPC parameters and with parameters for
"drive smoothly", and draw both trajectories (coloured by speed) into one picture.

    python examples/drive_lap.py [--out out/lap.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from racellm_env import Task, simulate
from racellm_env.render import save_trajectory_png

SMOOTH = {"v_max": 3.0, "qac": 1.0, "alat_max": 3.0}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("out/lap.png"))
    args = parser.parse_args()
    task = Task("smooth")
    for label, params in (("default", {}), ("smooth", SMOOTH)):
        run = simulate(params, task, seed=0)
        path = args.out.with_name(f"{args.out.stem}_{label}{args.out.suffix}")
        save_trajectory_png(run, path, title=f"{label} parameters: E_s = {run.error:.2f} m/s^2")
        print(
            f"{label:8s} E_s = {run.error:.2f} m/s^2 (default {run.default_error:.2f}), events {run.events} -> {path}"
        )


if __name__ == "__main__":
    main()
