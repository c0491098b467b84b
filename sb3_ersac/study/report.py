"""A study's finished runs, aggregated into ``docs/results/``: Table 1, an IQM summary, curves, Q-bias, eta ablation.

The runner writes ``<study>/runs/<variant>/<env>/seed<k>/`` with ``progress.csv`` (SB3's CSV log), rl-zoo3's
``<algo>/<env>_1/evaluations.npz`` and, last, ``run.json``: a run counts only once ``run.json`` exists.
The score of a run is its best mean evaluation reward (max over evaluations of the mean over episodes), the
metric of the paper's Table 1, read from rl-zoo3's ``evaluations.npz`` (:func:`find_runs`). Every PNG gets a
CSV beside it holding exactly the numbers plotted, so a figure can be checked or redrawn without the runs.
"""

from __future__ import annotations

import csv
import json
import os
import re
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from sb3_ersac.common.callbacks import read_csv_log

# Table 1's columns, in this order; the other variants (ablations) only appear in their own figures.
MAIN_VARIANTS = ("ersac", "sac", "sac-rscale", "td3", "ddpg", "emac")
# Final performance is the mean over this many last evaluations (DESIGN.md section 8).
FINAL_EVALUATIONS = 10


@dataclass
class Run:
    """One rl-zoo3 training run: its folder, seed and evaluations (SB3's ``EvalCallback`` log)."""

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

    rl-zoo3's ``--eval-freq F --eval-episodes E`` writes ``<log-folder>/<algo>/<env>_<id>/evaluations.npz``
    (``timesteps``, and ``results`` with one row of E episode rewards per evaluation) and ``<env>/args.yml``
    with the seed. ``finished_only``: only runs that saved their final model (``<run>/<env>.zip``)."""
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


@dataclass
class StudyRun:
    """One finished run of a study: what its ``run.json`` says and its evaluations (rl-zoo3's ``Run``)."""

    path: Path
    variant: str
    algo: str
    env: str
    seed: int
    n_timesteps: int
    eta: float | None
    reward_scale: float | None
    info: dict  # the whole run.json
    evaluations: Run

    @property
    def score(self) -> float:
        """Best mean evaluation reward."""
        return self.evaluations.best_mean_reward

    @property
    def final(self) -> float:
        """Final performance (DESIGN.md section 8): the mean evaluation reward over the last 10 evaluations."""
        return float(self.evaluations.mean_curve[-FINAL_EVALUATIONS:].mean())

    @property
    def curve_mean(self) -> float:
        """Mean evaluation reward over the whole curve (the area under it): it also counts how soon a run got there."""
        return float(self.evaluations.mean_curve.mean())


def sample_std(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Sample standard deviation over seeds (ddof=1); 0 where there is a single seed (no spread to show)."""
    values = np.asarray(values, dtype=float)
    if values.shape[axis] < 2:
        return np.zeros(np.delete(values.shape, axis)) if values.ndim > 1 else np.zeros(())
    return values.std(axis=axis, ddof=1)


def _float_or_none(value) -> float | None:
    return None if value is None else float(value)


def load_study(study_dir: str | os.PathLike) -> list[StudyRun]:
    """The finished runs of ``study_dir`` (those with a ``run.json``), sorted by env, variant and seed."""
    runs = []
    for info_file in Path(study_dir, "runs").glob("*/*/seed*/run.json"):
        info = json.loads(info_file.read_text())
        # run.json is written after training, so find_runs' final-model check is not needed.
        found = find_runs(info_file.parent, info["algo"], info["env"], finished_only=False)
        if not found:
            print(f"skipping {info_file.parent}: run.json but no evaluations.npz")
            continue
        runs.append(
            StudyRun(
                path=info_file.parent,
                variant=info["variant"],
                algo=info["algo"],
                env=info["env"],
                seed=int(info["seed"]),
                n_timesteps=int(info["n_timesteps"]),
                eta=_float_or_none(info.get("eta")),
                reward_scale=_float_or_none(info.get("reward_scale")),
                info=info,
                evaluations=found[-1],
            )
        )
    return sorted(runs, key=lambda run: (run.env, run.variant, run.seed))


def _envs(runs: list[StudyRun]) -> list[str]:
    return sorted({run.env for run in runs})


def _short_steps(n: int) -> str:
    """20000 -> 20k, 1000000 -> 1M."""
    if n >= 1_000_000:
        return f"{n / 1_000_000:g}M"
    return f"{n / 1000:g}k" if n >= 1000 else str(n)


def table_rows(runs: list[StudyRun], variants: list[str]) -> list[dict]:
    """Table 1 in long format: one row per (env, variant) with runs, mean ± sample std (ddof=1) over seeds of the final
    performance (``final_``), the mean over the curve (``curve_``) and the best evaluation (no prefix: the paper's).

    ``n_timesteps`` is the step budget, or ``min-max`` when the runs of a cell had different ones."""
    rows = []
    for env in _envs(runs):
        for variant in variants:
            cell = [run for run in runs if run.env == env and run.variant == variant]
            if not cell:
                continue
            scores = np.array([run.score for run in cell])
            # Where every run reaches the task's ceiling, the best score cannot rank them; the mean over the
            # whole evaluation curve (area under it) also counts how soon they got there.
            curve_means = np.array([run.curve_mean for run in cell])
            finals = np.array([run.final for run in cell])
            steps = sorted({run.n_timesteps for run in cell})
            rows.append(
                {
                    "env": env,
                    "variant": variant,
                    "n_seeds": len(cell),
                    "n_timesteps": str(steps[0]) if len(steps) == 1 else f"{steps[0]}-{steps[-1]}",
                    "final_mean": float(finals.mean()),
                    "final_std": float(sample_std(finals)),
                    "mean": float(scores.mean()),
                    "std": float(sample_std(scores)),
                    "seeds": " ".join(str(run.seed) for run in cell),
                    "values": " ".join(str(float(score)) for score in scores),
                    "curve_mean": float(curve_means.mean()),
                    "curve_std": float(sample_std(curve_means)),
                }
            )
    return rows


def _shared_seeds(runs: list[StudyRun]) -> set[int]:
    """The seeds that every variant among ``runs`` has a finished run of."""
    variants = {run.variant for run in runs}
    return set.intersection(*({run.seed for run in runs if run.variant == variant} for variant in variants))


def matched_seed_runs(runs: list[StudyRun]) -> list[StudyRun]:
    """Per task, the runs of the seeds every variant run on that task has finished, so that a study stopped
    part-way compares its variants on the same seeds in each row (a variant absent from a task does not count)."""
    kept = []
    for env in _envs(runs):
        in_env = [run for run in runs if run.env == env]
        seeds = _shared_seeds(in_env)
        kept += [run for run in in_env if run.seed in seeds]
    return kept


def _spread(std: float, n_seeds: int) -> str:
    """`` ± std``, or nothing for one seed: "± 0.0" would claim a spread one seed cannot show."""
    return f" ± {std:.1f}" if n_seeds > 1 else ""


def _task_grid(
    cells: dict[tuple[str, object], dict],
    columns: list,
    text: Callable[[dict], str],
    heading: Callable[[object], str] = str,
    label: Callable[[str], str] = str,
    first: str = "Task",
) -> str:
    """Markdown with one row per task, one column per ``columns`` entry: ``text(cell)``, or ``–`` where the cell is absent.

    ``heading`` names a column, ``label`` a task's row, ``first`` the task column."""
    lines = [f"| {first} | " + " | ".join(map(heading, columns)) + " |", "|---" * (len(columns) + 1) + "|"]
    for env in sorted({env for env, _ in cells}):
        line = [label(env)] + [text(cells[env, column]) if (env, column) in cells else "–" for column in columns]
        lines.append("| " + " | ".join(line) + " |")
    return "\n".join(lines) + "\n"


def format_table(rows: list[dict], variants: list[str], statistic: str = "") -> str:
    """Markdown of :func:`table_rows`: one row per task, one column per variant, ``–`` where no run finished
    (``statistic`` ``"final_"``: the final performance, the headline).

    ``statistic``: ``""`` for the best mean evaluation reward, ``"curve_"`` for the mean over the curve."""

    def text(row: dict) -> str:
        steps = "-".join(_short_steps(int(n)) for n in row["n_timesteps"].split("-"))
        seeds = _count(row["n_seeds"], "seed")
        spread = _spread(row[statistic + "std"], row["n_seeds"])
        return f"{row[statistic + 'mean']:.1f}{spread} ({seeds}, {steps} steps)"

    return _task_grid({(row["env"], row["variant"]): row for row in rows}, variants, text)


def normalized_scores(runs: list[StudyRun], variants: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """env -> variant -> the runs' scores, min-max normalised per task over all runs of ``variants`` on it.

    Rewards of different tasks have unrelated scales; after this the worst run of a task is 0 and the best 1,
    so tasks can be pooled. A task where every run scored the same gives 0.5 to all."""
    normalized = {}
    for env in _envs(runs):
        cells = {}
        for variant in variants:
            scores = np.array([run.score for run in runs if run.env == env and run.variant == variant])
            if len(scores):
                cells[variant] = scores
        if not cells:
            continue
        every = np.concatenate(list(cells.values()))
        low, high = every.min(), every.max()
        normalized[env] = {
            variant: (scores - low) / (high - low) if high > low else np.full(len(scores), 0.5)
            for variant, scores in cells.items()
        }
    return normalized


def iqm(scores: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean along ``axis``: the mean of the middle 50%, exactly ``scipy.stats.trim_mean(scores, 0.25)``
    (which cuts ``int(0.25 * n)`` values at each end). Written here because scipy is not a dependency."""
    scores = np.sort(np.asarray(scores, dtype=np.float64), axis=axis)
    n = scores.shape[axis]
    cut = int(0.25 * n)
    return np.take(scores, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def bootstrap_ci(scores: np.ndarray, n_resamples: int = 2000, seed: int = 0, confidence: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the IQM over runs; NaN with fewer than 2 runs.

    The same computation as ``scipy.stats.bootstrap((scores,), iqm, method="percentile", rng=seed)``: resampled
    indices from ``default_rng(seed).integers(0, n, (n_resamples, n))``, linear percentiles."""
    scores = np.asarray(scores, dtype=np.float64)
    if len(scores) < 2:
        return float("nan"), float("nan")
    resampled = scores[np.random.default_rng(seed).integers(0, len(scores), (n_resamples, len(scores)))]
    alpha = (1 - confidence) / 2
    low, high = np.percentile(iqm(resampled, axis=-1), [100 * alpha, 100 * (1 - alpha)])
    return float(low), float(high)


def pooled_groups(normalized: dict[str, dict[str, np.ndarray]]) -> list[list[str]]:
    """The tasks that may be pooled together: those run with the same set of variants, several tasks a group.

    A variant pooled over tasks others lack would be ranked on other ground (tranche 2 has no TD3 or DDPG)."""
    groups: dict[frozenset, list[str]] = defaultdict(list)
    for env, cells in normalized.items():
        groups[frozenset(cells)].append(env)
    return [envs for envs in groups.values() if len(envs) > 1]


def aggregate_rows(runs: list[StudyRun], variants: list[str], n_resamples: int = 2000, seed: int = 0) -> list[dict]:
    """IQM and 95% bootstrap CI of the normalised scores per variant: per group of :func:`pooled_groups` (``task``
    is its envs joined by ``+``), then per task."""
    normalized = normalized_scores(runs, variants)
    groups = [
        ("+".join(envs), variant, np.concatenate([normalized[env][variant] for env in envs]))
        for envs in pooled_groups(normalized)
        for variant in variants
        if variant in normalized[envs[0]]
    ]
    groups += [(env, variant, scores) for env, cells in normalized.items() for variant, scores in cells.items()]
    rows = []
    for task, variant, scores in groups:
        low, high = bootstrap_ci(scores, n_resamples, seed)
        rows.append(dict(task=task, variant=variant, n_runs=len(scores), iqm=float(iqm(scores)), ci_low=low, ci_high=high))
    return rows


def _stack(series: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps, values of shape (n_runs, length)) of several runs' (timesteps, values), truncated to the shortest.

    Aligned by position, not by timestep value: evaluations (and bias measurements) follow the same schedule in
    every run, but a value logged at an episode end lands a few steps apart in different seeds. The timesteps
    are the mean over runs (the exact values when they agree)."""
    length = min(len(timesteps) for timesteps, _ in series)
    timesteps = np.stack([timesteps[:length] for timesteps, _ in series]).mean(axis=0).round().astype(int)
    return timesteps, np.stack([values[:length] for _, values in series])


def curve_rows(runs: list[StudyRun], variants: list[str], env: str) -> list[dict]:
    """Learning curves on ``env``: per variant, mean and std over seeds of the mean evaluation reward."""
    rows = []
    for variant in variants:
        cell = [run for run in runs if run.env == env and run.variant == variant]
        if not cell:
            continue
        timesteps, curves = _stack([(run.evaluations.timesteps, run.evaluations.mean_curve) for run in cell])
        for timestep, mean, std in zip(timesteps, curves.mean(axis=0), sample_std(curves, axis=0)):
            rows.append(dict(variant=variant, timestep=int(timestep), mean=float(mean), std=float(std), n_seeds=len(cell)))
    return rows


def read_bias(progress_csv: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(``time/total_timesteps``, ``bias/mean``, ``bias/normalized``) of the rows of an SB3 ``progress.csv`` that have a
    bias value (SB3 leaves the other cells empty); ``bias/normalized`` is NaN where absent. None without any."""
    rows = read_csv_log(progress_csv, ("bias/mean", "time/total_timesteps"))
    if not rows:
        return None
    timesteps = np.array([int(float(row["time/total_timesteps"])) for row in rows])
    bias = np.array([float(row["bias/mean"]) for row in rows])
    normalized = np.array([float(row.get("bias/normalized") or "nan") for row in rows])
    return timesteps, bias, normalized


def qbias_rows(runs: list[StudyRun], variants: list[str]) -> list[dict]:
    """Q-value bias over training per (env, variant): mean and std over the seeds that logged it."""
    rows = []
    for env in _envs(runs):
        for variant in variants:
            read = [read_bias(run.path / "progress.csv") for run in runs if run.env == env and run.variant == variant]
            logs = [log for log in read if log is not None]
            if not logs:
                continue
            timesteps, bias = _stack([(log[0], log[1]) for log in logs])
            _, normalized = _stack([(log[0], log[2]) for log in logs])
            for i, timestep in enumerate(timesteps):
                rows.append(
                    {
                        "env": env,
                        "variant": variant,
                        "timestep": int(timestep),
                        "bias_mean": float(bias[:, i].mean()),
                        "bias_std": float(sample_std(bias[:, i])),
                        "normalized_mean": float(normalized[:, i].mean()),
                        "normalized_std": float(sample_std(normalized[:, i])),
                        "n_seeds": len(logs),
                    }
                )
    return rows


def format_final_bias(rows: list[dict], variants: list[str]) -> str:
    """Markdown of the last Q-bias measurement of each (env, variant) in :func:`qbias_rows`: ``mean ± std (normalised
    mean)`` over seeds, ``–`` where none was logged."""
    last = {}
    for row in rows:
        last[row["env"], row["variant"]] = row  # rows run in timestep order, so the last one stays

    def text(row: dict) -> str:
        spread = _spread(row["bias_std"], row["n_seeds"])
        return f"{row['bias_mean']:+.1f}{spread} ({row['normalized_mean']:+.2f}) at {_short_steps(row['timestep'])}"

    return _task_grid(last, variants, text)


def eta_ablation_rows(runs: list[StudyRun]) -> list[dict]:
    """Score vs. eta per env over the ersac-family runs (``ersac`` and ``ersac-eta*``), grouped by run.json's ``eta``.

    Only envs with an ablation variant, and only the seeds every ersac-family variant of the env has: the
    default-eta ``ersac`` runs usually have more seeds, and points over different seeds would not compare."""
    family = [run for run in runs if (run.variant == "ersac" or run.variant.startswith("ersac-eta")) and run.eta is not None]
    rows = []
    for env in _envs(family):
        in_env = [run for run in family if run.env == env]
        if {run.variant for run in in_env} == {"ersac"}:
            continue
        seeds = _shared_seeds(in_env)
        by_eta: dict[float, dict[int, StudyRun]] = defaultdict(dict)
        for run in in_env:
            if run.seed in seeds and run.eta is not None:  # (family has only runs with an eta)
                by_eta[run.eta].setdefault(run.seed, run)  # one run per seed where two variants share an eta
        for eta, by_seed in sorted(by_eta.items()):
            chosen = [run for _, run in sorted(by_seed.items())]
            scores = np.array([run.score for run in chosen])
            curve_means = np.array([run.curve_mean for run in chosen])
            rows.append(
                {
                    "env": env,
                    "eta": eta,
                    "n_seeds": len(chosen),
                    "mean": float(scores.mean()),
                    "std": float(sample_std(scores)),
                    "seeds": " ".join(str(run.seed) for run in chosen),
                    "curve_mean": float(curve_means.mean()),
                    "curve_std": float(sample_std(curve_means)),
                }
            )
    return rows


def format_eta_ablation(rows: list[dict], statistic: str = "") -> str:
    """Markdown of :func:`eta_ablation_rows`: one row per task (with its seeds), one column per eta.

    ``statistic``: ``""`` for the best mean evaluation reward, ``"curve_"`` for the mean over the curve."""
    seeds = {row["env"]: row["seeds"] for row in rows}
    return _task_grid(
        {(row["env"], row["eta"]): row for row in rows},
        sorted({row["eta"] for row in rows}),
        lambda row: f"{row[statistic + 'mean']:.1f}{_spread(row[statistic + 'std'], row['n_seeds'])}",
        heading=lambda eta: f"eta {eta:g}",
        label=lambda env: f"{env} ({_seeds_label(seeds[env])})",
        first="Task (seeds)",
    )


def _count(n: int, noun: str) -> str:
    """'1 seed', '3 seeds'."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _seeds_label(seeds: str) -> str:
    """'0 1 2' -> '0-2'; seeds that are not a run of consecutive integers stay listed."""
    numbers = [int(seed) for seed in seeds.split()]
    if len(numbers) > 1 and numbers == list(range(numbers[0], numbers[-1] + 1)):
        return f"{numbers[0]}-{numbers[-1]}"
    return " ".join(map(str, numbers))


def _write_csv(path: Path, rows: list[dict]) -> Path:
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


def _pyplot():
    # matplotlib is an optional dependency (the zoo/dev extras): imported only when a report is drawn.
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    return pyplot


def _save(figure, path: Path) -> Path:
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    _pyplot().close(figure)
    return path


def _slug(env: str) -> str:
    return env.replace("/", "_")


def _write_aggregate(rows: list[dict], out_dir: Path) -> list[Path]:
    tasks = list(dict.fromkeys(row["task"] for row in rows))  # the pooled groups first, then each task
    figure, panels = _pyplot().subplots(len(tasks), 1, figsize=(6.4, 0.45 * len(rows) + 1.2 * len(tasks)), squeeze=False)
    for axes, task in zip(panels[:, 0], tasks):
        shown = [row for row in rows if row["task"] == task]
        y = np.arange(len(shown))[::-1]
        centre = np.array([row["iqm"] for row in shown])
        low = np.nan_to_num(centre - np.array([row["ci_low"] for row in shown]))
        high = np.nan_to_num(np.array([row["ci_high"] for row in shown]) - centre)
        axes.errorbar(centre, y, xerr=[low, high], fmt="o", capsize=4)
        axes.set_yticks(y, [f"{row['variant']} ({_count(row['n_runs'], 'run')})" for row in shown])
        axes.set_xlim(-0.05, 1.05)
        axes.set_title(task.replace("+", " + "), fontsize=10)
        axes.grid(alpha=0.3, axis="x")
    panels[-1, 0].set_xlabel("IQM, min-max normalised per task (95% bootstrap CI)")
    figure.suptitle("Best mean evaluation reward")
    return [_write_csv(out_dir / "aggregate.csv", rows), _save(figure, out_dir / "aggregate.png")]


def _write_curves(rows: list[dict], env: str, out_dir: Path) -> list[Path]:
    figure, axes = _pyplot().subplots(figsize=(6.4, 4.2))
    for variant in dict.fromkeys(row["variant"] for row in rows):
        curve = [row for row in rows if row["variant"] == variant]
        timesteps = [row["timestep"] for row in curve]
        mean, std = np.array([row["mean"] for row in curve]), np.array([row["std"] for row in curve])
        label = f"{variant} ({_count(curve[0]['n_seeds'], 'seed')})"
        (line,) = axes.plot(timesteps, mean, marker="o", markersize=3, label=label)
        axes.fill_between(timesteps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    axes.set_xlabel("environment steps")
    axes.set_ylabel("mean evaluation reward (± std over seeds)")
    axes.set_title(env)
    axes.grid(alpha=0.3)
    axes.legend()
    name = f"curves_{_slug(env)}"
    return [_save(figure, out_dir / f"{name}.png"), _write_csv(out_dir / f"{name}.csv", rows)]


def _write_qbias(rows: list[dict], out_dir: Path) -> list[Path]:
    written = []
    for env in dict.fromkeys(row["env"] for row in rows):
        figure, (raw, normalized) = _pyplot().subplots(1, 2, figsize=(10, 4))
        for variant in dict.fromkeys(row["variant"] for row in rows if row["env"] == env):
            curve = [row for row in rows if row["env"] == env and row["variant"] == variant]
            timesteps = [row["timestep"] for row in curve]
            for axes, key in ((raw, "bias"), (normalized, "normalized")):
                mean = np.array([row[f"{key}_mean"] for row in curve])
                std = np.array([row[f"{key}_std"] for row in curve])
                (line,) = axes.plot(timesteps, mean, label=f"{variant} ({_count(curve[0]['n_seeds'], 'seed')})")
                axes.fill_between(timesteps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        raw.set_title(f"{env}: Q(s, a) - Monte-Carlo return")
        normalized.set_title("bias / max(|MC return|, 10)")
        for axes in (raw, normalized):
            axes.axhline(0, color="black", linewidth=0.8)
            axes.set_xlabel("environment steps")
            axes.grid(alpha=0.3)
        raw.legend()
        written.append(_save(figure, out_dir / f"qbias_{_slug(env)}.png"))
    return [*written, _write_csv(out_dir / "qbias.csv", rows)]


def _write_eta_ablation(rows: list[dict], out_dir: Path) -> list[Path]:
    """``eta_ablation.png``: per task (columns), the best score (top) and the curve mean (bottom) against eta."""
    envs = list(dict.fromkeys(row["env"] for row in rows))
    figure, panels = _pyplot().subplots(2, len(envs), figsize=(4.5 * len(envs), 7.2), squeeze=False)
    for column, env in enumerate(envs):
        points = [row for row in rows if row["env"] == env]
        # evenly spaced: on a linear axis the ticks of eta 0 and 0.05 overlap, and a log axis has no 0
        positions = range(len(points))
        for axes, statistic, name in (
            (panels[0, column], "", "best mean eval reward"),
            (panels[1, column], "curve_", "mean over the curve"),
        ):
            means = [row[statistic + "mean"] for row in points]
            spreads = [row[statistic + "std"] for row in points]
            axes.errorbar(positions, means, yerr=spreads, marker="o", capsize=4)
            axes.set_xticks(positions, [f"{row['eta']:g}" for row in points])
            axes.set_xlabel("eta (not to scale)")
            axes.set_ylabel(f"{name} (± std)")
            axes.grid(alpha=0.3)
        seeds = points[0]["seeds"]
        panels[0, column].set_title(f"{env} (seed{'s' if ' ' in seeds else ''} {_seeds_label(seeds)})")
    figure.suptitle("ERSAC: eta ablation, every eta on the same seeds")
    return [_save(figure, out_dir / "eta_ablation.png"), _write_csv(out_dir / "eta_ablation.csv", rows)]


def run_rows(runs: list[StudyRun]) -> list[dict]:
    """One row per finished run: the raw material of every table and figure."""
    keys = ("variant", "env", "seed", "n_timesteps", "eta", "reward_scale", "control_scale", "wall_s", "finished")
    return [{**{key: run.info.get(key) for key in keys}, "score": run.score} for run in runs]


def _write_summary(
    runs: list[StudyRun], aggregate: list[dict], written: list[Path], out_dir: Path, left_out: Sequence[StudyRun] = ()
) -> Path:
    """``summary.md``: the table, the pooled IQM and the figures in one page, with what the runs cost."""
    lines = ["# Study summary", ""]
    lines += [f"{len(runs)} finished runs; {sum(run.info.get('wall_s') or 0 for run in runs) / 3600:.1f} h of run wall time"]
    lines += ["(summed over runs, which ran in parallel). Written by `python -m sb3_ersac.study report`.", ""]
    if left_out:
        named = ", ".join(f"{run.variant} {run.env} seed {run.seed}" for run in left_out)
        lines += [f"Left out of the tables and figures, as not every variant of their task has their seed: {named}.", ""]
    spread = "mean ± sample std over seeds, ddof=1"
    lines += [f"## Final performance: mean evaluation reward over the last {FINAL_EVALUATIONS} evaluations ({spread})", ""]
    lines += [(out_dir / "table_final.md").read_text(), ""]
    lines += [f"## Mean evaluation reward over the whole curve, the area under it ({spread})", ""]
    lines += [(out_dir / "table_curve_mean.md").read_text(), ""]
    lines += [f"## Best mean evaluation reward, the paper's metric ({spread})", "", (out_dir / "table.md").read_text(), ""]
    if out_dir / "qbias_final.md" in written:  # not a stale file of an earlier report
        lines += [f"## Q-value bias at the last measurement: Q - Monte-Carlo return ({spread})", ""]
        lines += ["In brackets: normalised by max(|MC return|, 10).", "", (out_dir / "qbias_final.md").read_text(), ""]
    if out_dir / "eta_ablation.md" in written:
        lines += ["## Eta ablation: best mean evaluation reward (mean ± sample std over the seeds every eta has)", ""]
        lines += [(out_dir / "eta_ablation.md").read_text(), ""]
        lines += ["## Eta ablation: mean evaluation reward over the whole curve (same seeds)", ""]
        lines += [(out_dir / "eta_ablation_curve_mean.md").read_text(), ""]
    lines += ["## IQM of min-max normalised scores (95% bootstrap CI)", ""]
    lines += ["Pooled over the tasks run with the same variants, then per task; no interval from one run.", ""]
    lines += ["| tasks | variant | runs | IQM | 95% CI |", "|---|---|---|---|---|"]
    for row in aggregate:
        interval = "–" if np.isnan(row["ci_low"]) else f"[{row['ci_low']:.2f}, {row['ci_high']:.2f}]"
        task = row["task"].replace("+", " + ")
        lines.append(f"| {task} | {row['variant']} | {row['n_runs']} | {row['iqm']:.2f} | {interval} |")
    lines += ["", "## Figures", ""]
    lines += [f"![{path.stem}]({path.name})" for path in written if path.suffix == ".png"]
    path = out_dir / "summary.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def write_report(
    study_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    main_variants: list[str] | None = None,
    bootstrap_samples: int = 2000,
    seed: int = 0,
    only_seeds: Sequence[int] | None = None,
    matched_seeds: bool = False,
) -> list[Path]:
    """Write the report of ``study_dir`` into ``out_dir`` and return the paths written (a file whose data is absent
    is not written). ``main_variants``: Table 1's columns in order, default :data:`MAIN_VARIANTS` present.
    ``only_seeds``: report these seeds' runs only, e.g. the seeds every variant has finished while a study runs.
    ``matched_seeds``: per task, Table 1, the curves, the Q bias and the IQM use only the seeds every variant of
    the task has (:func:`matched_seed_runs`); the runs left out are named in ``summary.md`` and stay in ``runs.csv``."""
    runs = load_study(study_dir)
    if only_seeds is not None:
        wanted = set(only_seeds)
        runs = [run for run in runs if run.seed in wanted]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    present = {run.variant for run in runs}
    variants = [variant for variant in (main_variants or MAIN_VARIANTS) if variant in present]
    main = [run for run in runs if run.variant in variants]
    left_out: list[StudyRun] = []
    if matched_seeds:
        kept = matched_seed_runs(main)
        # by folder: StudyRun's dataclass equality would compare the evaluation arrays
        kept_folders = {run.path for run in kept}
        left_out = [run for run in main if run.path not in kept_folders]
        main = kept
    for run in left_out:
        print(f"left out of the tables: {run.variant} {run.env} seed {run.seed} (not every variant has this seed)")
    written: list[Path] = []
    aggregate: list[dict] = []
    if main:
        aggregate = aggregate_rows(main, variants, bootstrap_samples, seed)
        written += _write_main(main, variants, aggregate, out_dir)
    written += _write_ablation_files(eta_ablation_rows(runs), out_dir)
    if runs:
        written.append(_write_csv(out_dir / "runs.csv", run_rows(runs)))
    if main:
        written.append(_write_summary(runs, aggregate, written, out_dir, left_out))
    for path in written:
        print(f"wrote {path}")
    return written


def _write_main(main: list[StudyRun], variants: list[str], aggregate: list[dict], out_dir: Path) -> list[Path]:
    """Table 1 (both statistics), the IQM figure, the curves per task and the Q bias of the main variants' runs."""
    rows = table_rows(main, variants)
    (out_dir / "table_final.md").write_text(format_table(rows, variants, "final_"))
    (out_dir / "table.md").write_text(format_table(rows, variants))
    (out_dir / "table_curve_mean.md").write_text(format_table(rows, variants, "curve_"))
    written = [out_dir / "table_final.md", out_dir / "table.md", out_dir / "table_curve_mean.md"]
    written.append(_write_csv(out_dir / "table.csv", rows))
    written += _write_aggregate(aggregate, out_dir)
    for env in _envs(main):
        written += _write_curves(curve_rows(main, variants, env), env, out_dir)
    bias = qbias_rows(main, variants)
    if bias:
        written += _write_qbias(bias, out_dir)
        (out_dir / "qbias_final.md").write_text(format_final_bias(bias, variants))
        written.append(out_dir / "qbias_final.md")
    return written


def _write_ablation_files(ablation: list[dict], out_dir: Path) -> list[Path]:
    """The eta ablation's figure, CSV and both tables; nothing without ablation runs."""
    if not ablation:
        return []
    written = _write_eta_ablation(ablation, out_dir)
    (out_dir / "eta_ablation.md").write_text(format_eta_ablation(ablation))
    (out_dir / "eta_ablation_curve_mean.md").write_text(format_eta_ablation(ablation, "curve_"))
    return [*written, out_dir / "eta_ablation.md", out_dir / "eta_ablation_curve_mean.md"]
