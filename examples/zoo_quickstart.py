"""Quickstart through rl-zoo3: train ERSAC and stock SAC side by side on one task, save a learning-curve PNG.

Both are trained by the literal rl-zoo3 command, at the same time (one CPU thread each), with the
packaged configs (same shared settings; SAC just has no episodic memory)::

    python -m rl_zoo3.train --algo ersac --env Pendulum-v1 --seed 0 --eval-freq 1000 --eval-episodes 5 ...
    python -m rl_zoo3.train --algo sac   --env Pendulum-v1 --seed 0 --eval-freq 1000 --eval-episodes 5 ...

rl-zoo3's EvalCallback logs ``evaluations.npz``; the plot and the table are read from those files.
Pendulum-v1's config has 20 000 steps, about one update per step each (tens of minutes on a
2-core CPU); ``-n`` shortens it::

    python examples/zoo_quickstart.py                          # Pendulum-v1, 20 000 steps
    python examples/zoo_quickstart.py --env InvertedPendulum-v5 --output inverted_pendulum.png
    python examples/zoo_quickstart.py -n 3000 --eval-freq 500  # 3 minutes on a busy 2-core machine
"""

import argparse

from sb3_ersac.zoo.results import plot_learning_curves, results_table, run_commands, train_command


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="default: the config's budget")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("-f", "--log-folder", default="logs/quickstart")
    parser.add_argument("--output", default=None, help="PNG path (default: <log-folder>/ersac_vs_sac_<env>.png)")
    args = parser.parse_args()

    algos = ["ersac", "sac"]
    commands = [
        train_command(
            algo,
            args.env,
            args.seed,
            args.log_folder,
            n_timesteps=args.n_timesteps,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            extra=["--verbose", "0"],
        )
        for algo in algos
    ]
    run_commands(commands, jobs=len(commands))
    output = args.output or f"{args.log_folder}/ersac_vs_sac_{args.env}.png"
    print(
        "learning curves saved to",
        plot_learning_curves(args.log_folder, algos, args.env, output, title=f"{args.env}: ERSAC vs SAC"),
    )
    print(results_table(args.log_folder, algos, [args.env]))


if __name__ == "__main__":
    main()
