"""Quickstart through rl-zoo3: train ERSAC and stock SAC side by side on one task, then the study's report.

This is the study (``python -m sb3_ersac.study``) on one task and one seed, the same as::

    python -m sb3_ersac.study run --algos ersac sac --envs Pendulum-v1 --seeds 0 --eval-episodes 5 \\
        --workers 2 --study-dir logs/quickstart
    python -m sb3_ersac.study report --study-dir logs/quickstart --out logs/quickstart/report

Each run is the literal ``python -m rl_zoo3.train --algo ersac|sac ...`` with the packaged configs (same
shared settings; SAC just has no episodic memory), one CPU thread each, both at the same time. The report
writes ``table.md`` (best mean evaluation reward) and ``curves_<env>.png`` (the learning curves). Pendulum-v1's
config has 20 000 steps, about one update per step each (tens of minutes on a 2-core CPU); ``-n`` shortens
it. Run it again to resume: finished runs are skipped::

    python examples/zoo_quickstart.py                          # Pendulum-v1, 20 000 steps
    python examples/zoo_quickstart.py --env InvertedPendulum-v5
    python examples/zoo_quickstart.py -n 3000 --eval-freq 500  # a few minutes on a busy 2-core machine
"""

import argparse
import sys
from pathlib import Path

from sb3_ersac.study.__main__ import main as study


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="default: the config's budget")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-freq", type=int, default=None, help="default: the study's (1000; 100 on InvertedPendulum)")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("-f", "--log-folder", default="logs/quickstart", help="the study folder")
    args = parser.parse_args()

    grid = ["--algos", "ersac", "sac", "--envs", args.env, "--seeds", str(args.seed)]
    grid += ["--eval-episodes", str(args.eval_episodes), "--study-dir", args.log_folder]
    if args.n_timesteps is not None:
        grid += ["-n", str(args.n_timesteps)]
    if args.eval_freq is not None:
        grid += ["--eval-freq", str(args.eval_freq)]
    failed = study(["run", *grid, "--workers", "2"])
    if failed:
        return failed
    report = Path(args.log_folder, "report")
    study(["report", "--study-dir", args.log_folder, "--out", str(report)])
    print((report / "table.md").read_text())
    print("learning curves:", report / f"curves_{args.env}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
