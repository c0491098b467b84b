"""Rerun the paper's comparison through rl-zoo3 and print its Table 1: best mean evaluation reward, mean ± std over seeds.

Every run is the literal rl-zoo3 command, with sb3-ersac's packaged config of its algorithm (shared
settings of the paper's Table 2, also for SAC/TD3/DDPG)::

    python -m rl_zoo3.train --algo ALGO --env TASK --seed S --eval-freq F --eval-episodes 10 \\
        --conf-file <sb3_ersac hyperparams>/ALGO.yml -f LOG_FOLDER

Runs whose seed already has an ``evaluations.npz`` in LOG_FOLDER are kept, so an interrupted
comparison resumes. Examples::

    python examples/paper_comparison.py --envs Hopper-v5 Walker2d-v5 --algos ersac sac td3 --seeds 0 1 2 3 4
    python examples/paper_comparison.py --envs Pendulum-v1 --algos ersac sac --seeds 0 1 -n 2000 --eval-freq 500
    python examples/paper_comparison.py --aggregate-only -f logs/paper --envs Hopper-v5 --algos ersac sac

Arguments after ``--`` go to every rl-zoo3 command (e.g. ``-- -params learning_starts:500``).
"""

import argparse
import sys
from pathlib import Path

from sb3_ersac.zoo.results import completed_seeds, plot_learning_curves, results_table, run_commands, train_command

PAPER_TASKS = ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "InvertedPendulum-v5", "Pusher-v5", "LunarLanderContinuous-v3"]


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=PAPER_TASKS, help="tasks (default: the paper's six)")
    parser.add_argument("--algos", nargs="+", default=["ersac", "sac", "td3", "ddpg"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="override the configs' step budgets")
    parser.add_argument("--eval-freq", type=int, default=5000, help="evaluate every this many env steps")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("-f", "--log-folder", default="logs/paper")
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time (one CPU thread each)")
    parser.add_argument("--force", action="store_true", help="train again even where a seed already has results")
    parser.add_argument("--aggregate-only", action="store_true", help="only print the table of the runs in --log-folder")
    parser.add_argument("--plot", action="store_true", help="also save <log-folder>/<task>.png with the learning curves")
    parser.add_argument("--quiet", action="store_true", help="hide rl-zoo3's output")
    args = parser.parse_args(argv)

    if not args.aggregate_only:
        commands = []
        for env in args.envs:
            for algo in args.algos:
                done = set() if args.force else completed_seeds(args.log_folder, algo, env)
                for seed in args.seeds:
                    if seed not in done:
                        commands.append(
                            train_command(
                                algo,
                                env,
                                seed,
                                args.log_folder,
                                n_timesteps=args.n_timesteps,
                                eval_freq=args.eval_freq,
                                eval_episodes=args.eval_episodes,
                                extra=extra,
                            )
                        )
        run_commands(commands, jobs=args.jobs, quiet=args.quiet)

    table = results_table(args.log_folder, args.algos, args.envs)
    print("\nBest mean evaluation reward (mean ± std over seeds, number of seeds in brackets):\n")
    print(table)
    Path(args.log_folder).mkdir(parents=True, exist_ok=True)
    (Path(args.log_folder) / "table.md").write_text(table + "\n")
    print(f"\nsaved to {Path(args.log_folder) / 'table.md'}")
    if args.plot:
        for env in args.envs:
            print("saved", plot_learning_curves(args.log_folder, args.algos, env, Path(args.log_folder) / f"{env}.png"))


if __name__ == "__main__":
    main()
