"""Run rl-zoo3 experiments and aggregate their ``evaluations.npz`` (used by ``examples/`` and ``sb3_ersac.study``).

rl-zoo3 already does the logging: ``python -m rl_zoo3.train ... --eval-freq F --eval-episodes E``
writes ``<log-folder>/<algo>/<env>_<id>/evaluations.npz`` (SB3's ``EvalCallback``: ``timesteps`` and
``results``, one row of E episode rewards per evaluation) and ``<env>/args.yml`` with the seed. This
module only builds those commands, reads the files back and reduces them to the paper's Table 1
layout: for every task and algorithm, the best mean evaluation reward of each run, mean ± std over
seeds.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from sb3_ersac.zoo import hyperparams_path


@dataclass
class Run:
    """One rl-zoo3 training run: its folder, seed and evaluations."""

    path: Path
    algo: str
    env: str
    seed: int | None
    timesteps: np.ndarray  # (n_evaluations,)
    results: np.ndarray  # (n_evaluations, n_eval_episodes)

    @property
    def mean_curve(self) -> np.ndarray:
        return self.results.mean(axis=1)

    @property
    def best_mean_reward(self) -> float:
        """Best mean evaluation reward: the highest mean over the evaluation episodes of one evaluation."""
        return float(self.mean_curve.max())


def train_command(
    algo: str,
    env: str,
    seed: int,
    log_folder: str | os.PathLike,
    n_timesteps: int | None = None,
    eval_freq: int = 5000,
    eval_episodes: int = 10,
    conf_file: str | os.PathLike | None = None,
    num_threads: int = 1,
    unique: bool = True,
    extra: Sequence[str] = (),
) -> list[str]:
    """``python -m rl_zoo3.train`` for one run. ``conf_file=None`` uses sb3-ersac's packaged ``<algo>.yml``
    (also for sac/td3/ddpg: the shared settings of a fair comparison). ``unique`` adds rl-zoo3's ``-uuid``
    (folder ``<env>_<id>_<uuid>``): runs started at the same time would otherwise pick the same ``<env>_<id>``."""
    command = [sys.executable, "-m", "rl_zoo3.train", "--algo", algo, "--env", env, "--seed", str(seed)]
    command += ["--eval-freq", str(eval_freq), "--eval-episodes", str(eval_episodes), "-f", str(log_folder)]
    command += ["--conf-file", str(conf_file or hyperparams_path(algo)), "--num-threads", str(num_threads)]
    if n_timesteps is not None:
        command += ["-n", str(n_timesteps)]
    if unique:
        command.append("-uuid")
    return command + list(extra)


def run_commands(commands: Sequence[Sequence[str]], jobs: int = 1, quiet: bool = False) -> None:
    """Run the commands, ``jobs`` at a time (each child with one BLAS/OpenMP thread); raise if one fails."""
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    output = subprocess.DEVNULL if quiet else None
    pending = list(commands)
    running: list[tuple[subprocess.Popen, Sequence[str]]] = []
    failed: list[str] = []
    while pending or running:
        while pending and len(running) < max(jobs, 1):
            command = pending.pop(0)
            print("$", " ".join(command[1:] if command[0] == sys.executable else command), flush=True)
            running.append((subprocess.Popen(command, env=environment, stdout=output), command))
        process, command = running.pop(0)
        if process.wait() != 0:
            failed.append(" ".join(command))
    if failed:
        raise RuntimeError("these runs failed:\n" + "\n".join(failed))


def _run_seed(run_dir: Path, env: str) -> int | None:
    args_file = run_dir / env / "args.yml"
    if not args_file.is_file():
        return None
    with open(args_file) as file:
        # rl-zoo3 writes an OrderedDict: the same loader as its enjoy.py.
        args = yaml.load(file, Loader=yaml.UnsafeLoader)
    seed = dict(args).get("seed")
    return None if seed is None else int(seed)


def find_runs(log_folder: str | os.PathLike, algo: str, env: str, finished_only: bool = True) -> list[Run]:
    """The runs of ``algo`` on ``env`` under ``log_folder`` (rl-zoo3's layout) with evaluations, oldest first.

    ``finished_only``: only runs that saved their final model (``<run>/<env>.zip``), not interrupted ones."""
    algo_dir = Path(log_folder, algo)
    if not algo_dir.is_dir():
        return []
    # <env>_<id>, or <env>_<id>_<uuid> for runs made with -uuid
    pattern = re.compile(rf"^{re.escape(env)}_\d+(_[0-9a-f-]+)?$")
    candidates = []
    for run_dir in algo_dir.iterdir():
        finished = (run_dir / f"{env}.zip").is_file() or not finished_only
        if pattern.match(run_dir.name) and (run_dir / "evaluations.npz").is_file() and finished:
            candidates.append(((run_dir / "evaluations.npz").stat().st_mtime, run_dir.name, run_dir))
    runs = []
    for _, _, run_dir in sorted(candidates):
        evaluations = run_dir / "evaluations.npz"
        with np.load(evaluations) as data:
            timesteps, results = np.asarray(data["timesteps"]), np.asarray(data["results"], dtype=np.float64)
        if results.size == 0:
            continue
        runs.append(Run(run_dir, algo, env, _run_seed(run_dir, env), timesteps, results.reshape(len(timesteps), -1)))
    return runs


def summarize(runs: Sequence[Run]) -> tuple[float, float, int] | None:
    """(mean, std, n) over runs of the best mean evaluation reward; the latest run of each seed counts once."""
    by_seed: dict[object, Run] = {}
    for index, run in enumerate(runs):
        by_seed[run.seed if run.seed is not None else f"unseeded-{index}"] = run
    if not by_seed:
        return None
    best = np.array([run.best_mean_reward for run in by_seed.values()])
    return float(best.mean()), float(best.std()), len(best)


def results_table(log_folder: str | os.PathLike, algos: Sequence[str], envs: Sequence[str]) -> str:
    """The paper's Table 1 layout as Markdown: one row per task, one column per algorithm,
    ``mean ± std (n seeds)`` of the best mean evaluation reward. Written by pytablewriter, as rl-zoo3's ``all_plots``."""
    import pytablewriter

    matrix = []
    for env in envs:
        row = [env]
        for algo in algos:
            summary = summarize(find_runs(log_folder, algo, env))
            row.append("-" if summary is None else f"{summary[0]:.1f} ± {summary[1]:.1f} ({summary[2]})")
        matrix.append(row)
    writer = pytablewriter.MarkdownTableWriter(headers=["Task", *[algo.upper() for algo in algos]], value_matrix=matrix)
    writer.margin = 1
    return writer.dumps().strip()


def plot_learning_curves(
    log_folder: str | os.PathLike, algos: Sequence[str], env: str, output: str | os.PathLike, title: str | None = None
) -> Path:
    """PNG of the evaluation curves of ``algos`` on ``env``: mean over seeds of the mean evaluation reward, ± std."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    figure, axes = plt.subplots(figsize=(6.4, 4.2))
    for algo in algos:
        runs = find_runs(log_folder, algo, env)
        if not runs:
            continue
        length = min(len(run.timesteps) for run in runs)
        curves = np.stack([run.mean_curve[:length] for run in runs])
        timesteps = runs[0].timesteps[:length]
        mean, std = curves.mean(axis=0), curves.std(axis=0)
        label = f"{algo.upper()} ({len(runs)} run{'s' if len(runs) > 1 else ''})"
        (line,) = axes.plot(timesteps, mean, marker="o", markersize=3, label=label)
        if len(runs) > 1:
            axes.fill_between(timesteps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        else:
            per_episode_std = runs[0].results[:length].std(axis=1)
            axes.fill_between(timesteps, mean - per_episode_std, mean + per_episode_std, color=line.get_color(), alpha=0.2)
    axes.set_xlabel("environment steps")
    axes.set_ylabel("mean evaluation reward")
    axes.set_title(title or env)
    axes.grid(alpha=0.3)
    axes.legend()
    figure.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(output, dpi=120)
    plt.close(figure)
    return output
