"""``python -m sb3_ersac.study``: the paper's experiments as a resumable grid of rl-zoo3 runs, and their report.

Examples::

    # Table 1 grid with the reward-scale control, 5 seeds, budgets from the packaged configs, on a local Ray
    python -m sb3_ersac.study run --algos ersac sac sac-rscale td3 ddpg emac \\
        --envs Pendulum-v1 InvertedPendulum-v5 --seeds 0-4
    # the same grid on a Ray cluster (started with `ray start`), from any machine of it
    python -m sb3_ersac.study run --envs Hopper-v5 --seeds 0-4 --address auto
    # the eta ablation (the task's default eta is the ersac run itself)
    python -m sb3_ersac.study run --algos ersac --etas 0 0.05 0.25 0.5 0.75 1.0 --envs Pendulum-v1 --seeds 0-2
    python -m sb3_ersac.study status --algos ersac sac --envs Pendulum-v1 --seeds 0-4
    python -m sb3_ersac.study report --out docs/results
    # tune the episodic knobs per task (rl-zoo3 -optimize workers on one optuna journal), then report the studies
    python -m sb3_ersac.study tune --envs Hopper-v5 LunarLanderContinuous-v3 --trials 16 --workers 2
    python -m sb3_ersac.study tuning-report

Run it again with the same arguments to resume: finished runs are skipped, half-finished ones redone.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from sb3_ersac.study.runner import RunSpec, eta_variant, missing, parse_seeds, plan, run_study


def _add_grid_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--algos", nargs="+", default=["ersac", "sac", "sac-rscale", "td3", "ddpg", "emac"], help="variants")
    parser.add_argument("--etas", nargs="*", type=float, default=[], help="add the ablation variants ersac-eta<value>")
    parser.add_argument("--envs", nargs="+", required=True)
    parser.add_argument("--seeds", nargs="+", default=["0-4"], help="e.g. 0-4, or 0 1 2")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="override the packaged budgets")
    parser.add_argument("--eval-freq", type=int, default=None, help="default 1000 (100 on InvertedPendulum), as the paper")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument(
        "--eval-envs", type=int, default=1, help="evaluate the episodes on this many envs at once (same episodes, faster)"
    )
    parser.add_argument("--bias-freq", type=int, default=None, help="Q-bias every this many steps (default: 10 per run)")
    parser.add_argument("--study-dir", default="logs/study")


def _specs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[RunSpec]:
    """The grid of ``run`` and ``status``, or argparse's usage error (exit status 2) for arguments it refuses."""
    workers = getattr(args, "workers", None)
    if workers is not None and workers < 1:
        parser.error(f"--workers takes the number of CPUs of the local Ray, at least 1, got {workers}.")
    if workers is not None and args.address is not None:
        parser.error("--workers sets the CPUs of a local Ray; a cluster's are its nodes' (ray start --num-cpus).")
    variants = list(dict.fromkeys([*args.algos, *(eta_variant(eta) for eta in args.etas)]))
    try:
        return plan(
            variants,
            args.envs,
            parse_seeds(args.seeds),
            args.n_timesteps,
            args.eval_freq,
            args.eval_episodes,
            args.bias_freq,
            args.eval_envs,
        )
    except ValueError as error:
        parser.error(str(error))


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m sb3_ersac.study`` (its sub-commands ``run``, ``status``, ``report``, ``tune``
    and ``tuning-report``)."""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_ersac.study", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="train every missing run of the grid")
    _add_grid_arguments(run)
    run.add_argument(
        "--workers",
        type=int,
        default=None,
        help="CPUs of the local Ray, one run and one torch thread each (default: the CPU count)",
    )
    run.add_argument(
        "--address",
        default=None,
        help="join this Ray cluster instead of starting a local Ray: auto, host:port or ray://host:port",
    )
    run.add_argument("--models", action="store_true", help="also keep rl-zoo3's models (the .zip files of <algo>/<env>_1/)")
    run.add_argument("--dry-run", action="store_true", help="only list the runs to train")
    run.add_argument("--params", nargs="*", default=[], help="more rl-zoo3 -params for every run, e.g. learning_starts:100")
    status = commands.add_parser("status", help="list the runs of the grid that are missing, and the command that trains them")
    _add_grid_arguments(status)
    report = commands.add_parser("report", help="aggregate the finished runs into tables, curves and CSVs")
    report.add_argument("--study-dir", default="logs/study")
    report.add_argument("--out", default="docs/results")
    report.add_argument("--variants", nargs="*", default=None, help="Table 1's columns, in order")
    report.add_argument("--seeds", nargs="+", default=None, help="report only these seeds' runs (default: all)")
    report.add_argument(
        "--matched-seeds",
        action="store_true",
        help="per task, only the seeds every variant of the task has finished (for a study stopped part-way)",
    )
    report.add_argument(
        "--baseline-study",
        default=None,
        help="another study whose runs of the variants this one lacks join the report (e.g. SAC's beside a rerun of ERSAC)",
    )
    compare = commands.add_parser("compare", help="one variant's runs in two studies, seed by seed")
    compare.add_argument("--study-dir", required=True, help="the new runs")
    compare.add_argument("--against", required=True, help="the study they are compared with")
    compare.add_argument("--variant", default="ersac")
    compare.add_argument("--out", default=None, help="write the Markdown table here (default: print it)")
    tune = commands.add_parser("tune", help="fill each task's tuning study up with rl-zoo3 -optimize workers")
    tune.add_argument("--algo", default="ersac")
    tune.add_argument("--envs", nargs="+", required=True)
    tune.add_argument("--trials", type=int, default=16, help="finished (complete or pruned) trials per task")
    tune.add_argument(
        "-n", "--n-timesteps", type=int, default=None, help="steps per trial (default 50 000; 10 000 on InvertedPendulum)"
    )
    tune.add_argument("--n-evaluations", type=int, default=10, help="evaluations per trial, read by the median pruner")
    tune.add_argument("--eval-episodes", type=int, default=10)
    tune.add_argument("--eval-envs", type=int, default=10, help="evaluate the episodes on this many envs at once")
    tune.add_argument("--n-startup-trials", type=int, default=5, help="random trials before TPE and the pruner start")
    tune.add_argument("--workers", type=int, default=2, help="rl-zoo3 worker processes per task, one torch thread each")
    tune.add_argument("--tuning-dir", default="logs/tuning", help="holds the studies' optuna journal (optuna.log)")
    tune.add_argument("--log-folder", default="logs/tuning-workers", help="rl-zoo3's logs and each worker's output")
    tuning_report = commands.add_parser("tuning-report", help="trial tables, plots and best settings of the studies")
    tuning_report.add_argument("--tuning-dir", default="logs/tuning")
    tuning_report.add_argument("--out", default=None, help="default: the tuning folder")
    return parser


def _tune(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from sb3_ersac.study.tuning import tune, tuning_task

    budget = dict(
        n_evaluations=args.n_evaluations,
        eval_episodes=args.eval_episodes,
        eval_envs=args.eval_envs,
        n_startup_trials=args.n_startup_trials,
    )
    try:
        tasks = [tuning_task(args.algo, env, args.trials, args.n_timesteps, **budget) for env in args.envs]
        failed = tune(tasks, args.tuning_dir, args.workers, args.log_folder)
    except (ValueError, RuntimeError) as error:  # a budget it refuses, another tune on the folder
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 1 if failed else 0


def _report(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    # imported here: the report needs the study extra (rliable, scipy, matplotlib), training does not
    from sb3_ersac.study.report import write_report

    seeds = _report_seeds(parser, args.seeds)
    written = write_report(
        args.study_dir,
        args.out,
        args.variants,
        only_seeds=seeds,
        matched_seeds=args.matched_seeds,
        baseline_study=args.baseline_study,
    )
    if not written:
        print(f"{args.study_dir} has no finished runs yet: nothing to report.")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from sb3_ersac.study.report import comparison_rows, format_comparison, load_study

    rows = comparison_rows(load_study(args.study_dir), load_study(args.against), args.variant)
    if not rows:
        print(f"no {args.variant} run of {args.study_dir} has a run of the same task and seed in {args.against}.")
        return 1
    table = format_comparison(rows)
    if args.out is None:
        print(table, end="")
    else:
        Path(args.out).write_text(table)
    return 0


def _tuning_report(args: argparse.Namespace) -> int:
    from sb3_ersac.study.tuning import write_tuning_report

    try:
        written = write_tuning_report(args.tuning_dir, args.out)
    except FileNotFoundError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {len(written)} files to {args.out or args.tuning_dir}")
    return 0


def _report_seeds(parser: argparse.ArgumentParser, text: list[str] | None) -> list[int] | None:
    """``report --seeds``, or argparse's usage error (exit status 2) for a range that names no seed."""
    try:
        return None if text is None else parse_seeds(text)
    except ValueError as error:
        parser.error(str(error))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    handlers = {
        "tune": lambda: _tune(parser, args),
        "tuning-report": lambda: _tuning_report(args),
        "report": lambda: _report(parser, args),
        "compare": lambda: _compare(args),
    }
    if args.command in handlers:
        return handlers[args.command]()
    specs = _specs(parser, args)
    todo = missing(specs, args.study_dir)
    if args.command == "status" or args.dry_run:
        tail = "; missing:" if todo else "; nothing is missing."
        print(f"{len(specs) - len(todo)} of {len(specs)} runs finished in {args.study_dir}{tail}")
        for spec in todo:
            print(f"  {spec.label} ({spec.n_timesteps} steps)")
        if todo and args.command == "status":
            print(
                "train them with:\n  python -m sb3_ersac.study run " + shlex.join(sys.argv[2:] if argv is None else argv[1:])
            )
        return 0
    try:
        failed = run_study(specs, args.study_dir, args.workers, args.params, args.address, args.models)
    except KeyboardInterrupt as stopped:
        print(str(stopped) or "stopped; unfinished runs will be redone next time", flush=True)
        return 130
    except (ValueError, RuntimeError) as error:  # another driver holds the study; a run with other settings
        print(f"error: {error}", file=sys.stderr)
        return 2
    if failed:
        print("failed: " + ", ".join(spec.label for spec in failed))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
