"""A study's finished runs, aggregated into ``docs/results/``: Table 1, rliable's aggregates, curves, Q-bias, eta ablation.

The runner writes ``<study>/runs/<variant>/<env>/seed<k>/`` with ``progress.csv`` (SB3's CSV log), rl-zoo3's
``<algo>/<env>_1/evaluations.npz`` and, last, ``run.json``: a run counts only once ``run.json`` exists.
The headline of a run is its final performance, the mean evaluation reward over the last 10% of its training
(DESIGN.md section 8: the last 10 evaluations where a run evaluates every 1% of its budget); beside it the mean over
the whole curve and, labelled as the paper's metric, the best mean evaluation reward (its ``score``), all read from
rl-zoo3's ``evaluations.npz`` (:func:`find_runs`). The aggregates over tasks and the per-task tests are rliable's
and scipy's (:mod:`sb3_ersac.study.stats`). Every PNG gets a CSV beside it
holding exactly the numbers plotted, so a figure can be checked or redrawn without the runs.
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
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from sb3_ersac.common.callbacks import read_csv_log

if TYPE_CHECKING:  # rliable is imported only when the statistics are written
    from sb3_ersac.study.stats import ScorePool

# Table 1's columns, in this order; the other variants (ablations) only appear in their own figures.
MAIN_VARIANTS = ("ersac", "sac", "sac-rscale", "td3", "ddpg", "emac", "ertd3", "tqc", "ertqc", "crossq", "ercrossq")
# Final performance is the mean over the evaluations in this last fraction of training (DESIGN.md section 8: the
# last 10 evaluations of a 100k-step run evaluated every 1000 steps).
FINAL_FRACTION = 0.1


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
        """Final performance (DESIGN.md section 8): the mean evaluation reward over the evaluations after
        ``(1 - FINAL_FRACTION) * n_timesteps``, the last 10% of training.

        A window of steps, not a count of evaluations, so that runs evaluated at different frequencies are
        compared on the same steps (on InvertedPendulum the committed SAC runs evaluate every 1000 steps,
        ERSAC's every 100: the last 10 evaluations would be the last half of SAC's training and the last
        twentieth of ERSAC's). Every 1000 steps of 100 000, the window holds the last 10 evaluations."""
        timesteps = self.evaluations.timesteps
        in_window = timesteps > (1 - FINAL_FRACTION) * self.n_timesteps
        if not in_window.any():  # a run evaluated more sparsely than the window: its last evaluation
            in_window = timesteps == timesteps.max()
        return float(self.evaluations.mean_curve[in_window].mean())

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


def _spread(std: float, n_seeds: int, spec: str = ".1f") -> str:
    """`` ± std``, or nothing for one seed: "± 0.0" would claim a spread one seed cannot show."""
    return f" ± {std:{spec}}" if n_seeds > 1 else ""


def _decimals(mean: float, std: float, n_seeds: int) -> int:
    """Decimals of a ``mean ± std`` cell: as many as give the std two significant digits, at most one (none
    from a std of 10 up, where a tenth is far inside the spread). Where there is no spread to go by (one seed,
    or seeds that all score the same), none from a mean of 100 up, else one."""
    if n_seeds < 2 or not np.isfinite(std) or std <= 0:
        return 0 if abs(mean) >= 100 else 1
    return int(min(1, max(0, 1 - np.floor(np.log10(std)))))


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


def _usual_count(counts: list[int]) -> int:
    """The number of seeds most cells of a column have (the larger on a tie): the one its heading states."""
    return max(set(counts), key=lambda n: (counts.count(n), n))


def _steps_range(steps: list[int]) -> str:
    """``100k``, or ``20k-1M`` where the cells of a row differ."""
    low, high = min(steps), max(steps)
    return _short_steps(low) if low == high else f"{_short_steps(low)}-{_short_steps(high)}"


def _compact_grid(
    cells: dict[tuple[str, str], dict],
    columns: list[str],
    text: Callable[[dict], str],
    n_of: Callable[[dict], int],
    steps_of: Callable[[dict], list[int]],
    steps_heading: str = "steps",
) -> str:
    """Markdown with one row per task and one column per variant, the number of seeds in the column's heading
    rather than in every cell, and the task's steps in a column of their own; ``–`` where a cell is absent.

    A column's heading states the number of seeds most of its cells have; a cell with another number says its
    own, ``(n=3)``. ``text`` writes a cell's value, ``n_of`` its seeds, ``steps_of`` its steps."""
    usual = {}
    for column in columns:
        counts = [n_of(cell) for (_, name), cell in cells.items() if name == column]
        if counts:
            usual[column] = _usual_count(counts)
    headings = [f"{column} (n={usual[column]})" if column in usual else column for column in columns]
    lines = ["| Task | " + steps_heading + " | " + " | ".join(headings) + " |", "|---" * (len(columns) + 2) + "|"]
    for env in sorted({env for env, _ in cells}):
        in_row = [cells[env, column] for column in columns if (env, column) in cells]
        line = [env, _steps_range([step for cell in in_row for step in steps_of(cell)])]
        for column in columns:
            if (env, column) not in cells:
                line.append("–")
                continue
            cell = cells[env, column]
            own = "" if n_of(cell) == usual[column] else f" (n={n_of(cell)})"
            line.append(text(cell) + own)
        lines.append("| " + " | ".join(line) + " |")
    return "\n".join(lines) + "\n"


def format_table(rows: list[dict], variants: list[str], statistic: str = "") -> str:
    """Markdown of :func:`table_rows`: one row per task with its steps, one column per variant headed by its
    number of seeds, mean ± sample std over seeds to the decimals the std supports (:func:`_decimals`), ``–`` where
    no run finished (``statistic`` ``"final_"``: the final performance, the headline).

    ``statistic``: ``""`` for the best mean evaluation reward, ``"curve_"`` for the mean over the curve."""

    def text(row: dict) -> str:
        mean, std, n = row[statistic + "mean"], row[statistic + "std"], int(row["n_seeds"])
        decimals = _decimals(mean, std, n)
        return f"{mean:.{decimals}f}{_spread(std, n, f'.{decimals}f')}"

    return _compact_grid(
        {(row["env"], row["variant"]): row for row in rows},
        variants,
        text,
        n_of=lambda row: int(row["n_seeds"]),
        steps_of=lambda row: [int(n) for n in row["n_timesteps"].split("-")],
    )


def _stack(series: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps, values of shape (n_runs, length)) of several runs' (timesteps, values), truncated to the shortest.

    Aligned by position, not by timestep value: evaluations (and bias measurements) follow the same schedule in
    every run, but a value logged at an episode end lands a few steps apart in different seeds. The timesteps
    are the mean over runs (the exact values when they agree)."""
    length = min(len(timesteps) for timesteps, _ in series)
    timesteps = np.stack([timesteps[:length] for timesteps, _ in series]).mean(axis=0).round().astype(int)
    return timesteps, np.stack([values[:length] for _, values in series])


def bootstrap_band(values: np.ndarray, reps: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """The percentile bootstrap interval of the mean over seeds, at every point: ``values`` (n_seeds, length)
    resampled ``reps`` times over seeds with replacement (the same resampled seeds at every point, so a band is
    one curve's worth of draws). One seed: the interval is the curve itself."""
    values = np.asarray(values, dtype=float)
    draws = np.random.default_rng(seed).integers(0, len(values), size=(reps, len(values)))
    means = values[draws].mean(axis=1)  # (reps, length)
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(means, [tail, 100 - tail], axis=0)
    return low, high


def curve_rows(runs: list[StudyRun], variants: list[str], env: str, reps: int = 2000, seed: int = 0) -> list[dict]:
    """Learning curves on ``env``: per variant, mean, sample std and the 95% bootstrap interval of the mean
    (:func:`bootstrap_band`, ``reps`` resamples from ``seed``) over seeds of the mean evaluation reward."""
    rows = []
    for variant in variants:
        cell = [run for run in runs if run.env == env and run.variant == variant]
        if not cell:
            continue
        timesteps, curves = _stack([(run.evaluations.timesteps, run.evaluations.mean_curve) for run in cell])
        low, high = bootstrap_band(curves, reps, seed)
        for i, timestep in enumerate(timesteps):
            row = dict(env=env, variant=variant, timestep=int(timestep), mean=float(curves[:, i].mean()))
            row |= dict(std=float(sample_std(curves[:, i])), ci_low=float(low[i]), ci_high=float(high[i]), n_seeds=len(cell))
            rows.append(row)
    return rows


@dataclass
class BiasLog:
    """The Q-bias measurements of one run (:class:`~sb3_ersac.common.callbacks.QBiasCallback`'s rows)."""

    timesteps: np.ndarray
    # Q - G in the critic's own units, REDQ-normalised, and the per-state std of that; None where the log
    # cannot give them (an ERSAC or control run logged before the callback measured in the critic's units)
    critic: np.ndarray | None
    redq: np.ndarray | None
    redq_state_std: np.ndarray | None
    task_units: np.ndarray  # Q / reward factor - G of the task's reward


def _learns_the_task_reward(run: StudyRun) -> bool:
    return not run.info.get("control_scale") and not (run.algo == "ersac" and (run.eta or 0.0) != 0.0)


def read_bias(run: StudyRun) -> BiasLog | None:
    """The Q-bias rows of ``run``'s ``progress.csv`` (SB3 leaves the other rows' bias cells empty); None without any.

    A log with ``bias/reward_factor`` was measured in the critic's units. An older one measured every critic
    against the task's return: its bias is the critic's own only where the critic learns the task's reward, and
    its task-units bias is ``q_mean / factor - mc_return_mean`` with the run's recorded reward factor."""
    rows = read_csv_log(run.path / "progress.csv", ("bias/mean", "time/total_timesteps"))
    if not rows:
        return None

    def column(name: str) -> np.ndarray:
        return np.array([float(row.get(name) or "nan") for row in rows])

    timesteps = column("time/total_timesteps").astype(int)
    critic = column("bias/mean"), column("bias/redq_normalized"), column("bias/redq_normalized_std")
    if rows[0].get("bias/reward_factor"):
        return BiasLog(timesteps, *critic, column("bias/task_units_mean"))
    factor = run.reward_scale or run.info.get("control_scale") or 1.0
    task_units = column("bias/q_mean") / factor - column("bias/mc_return_mean")
    if _learns_the_task_reward(run):
        return BiasLog(timesteps, *critic, task_units)
    return BiasLog(timesteps, None, None, None, task_units)


def _seed_stats(prefix: str, values: np.ndarray) -> dict[str, float]:
    """``<prefix>_mean``, ``<prefix>_std`` (sample std, ddof=1) and ``n_<prefix>`` over the seeds that have a finite
    value in ``values`` (one per seed; NaN where a run's log lacks the column)."""
    finite = values[np.isfinite(values)]
    if not finite.size:
        return {f"{prefix}_mean": float("nan"), f"{prefix}_std": float("nan"), f"n_{prefix}": 0}
    return {f"{prefix}_mean": float(finite.mean()), f"{prefix}_std": float(sample_std(finite)), f"n_{prefix}": finite.size}


def qbias_rows(runs: list[StudyRun], variants: list[str]) -> list[dict]:
    """Q-value bias over training per (env, variant, measurement), each statistic over the seeds whose log gives it
    (``n_<statistic>``): in the critic's units (``critic``; REDQ-normalised, ``redq``; ``redq_state_std``, the
    per-state std of the REDQ-normalised bias) and in the task's units (``task_units``)."""
    rows = []
    for env in _envs(runs):
        for variant in variants:
            read = [read_bias(run) for run in runs if run.env == env and run.variant == variant]
            logs = [log for log in read if log is not None]
            if not logs:
                continue
            columns = {}
            for name in ("critic", "redq", "redq_state_std", "task_units"):
                series = [(log.timesteps, _or_nan(getattr(log, name), log.timesteps)) for log in logs]
                timesteps, columns[name] = _stack(series)
            for i, timestep in enumerate(timesteps):
                row: dict = {"env": env, "variant": variant, "timestep": int(timestep), "n_seeds": len(logs)}
                for name, values in columns.items():
                    row |= _seed_stats(name, values[:, i])
                rows.append(row)
    return rows


def _or_nan(values: np.ndarray | None, timesteps: np.ndarray) -> np.ndarray:
    return np.full(len(timesteps), np.nan) if values is None else values


def format_final_bias(rows: list[dict], variants: list[str], units: str = "critic") -> str:
    """Markdown of the last Q-bias measurement of each (env, variant) in :func:`qbias_rows`, ``–`` where none,
    the seeds in the column's heading and the step of the measurement in its own column.

    ``units="critic"``: REDQ-normalised bias in the critic's units, ``mean ± sample std over seeds [mean per-state
    std]``; ``"task"``: the task-units bias ``Q / factor - G_task``, ``mean ± sample std``."""
    key = "redq" if units == "critic" else "task_units"
    last = {}
    for row in rows:
        if row[f"n_{key}"]:
            last[row["env"], row["variant"]] = row  # rows run in timestep order, so the last one stays

    def text(row: dict) -> str:
        n = row[f"n_{key}"]
        if units == "task":
            return f"{row['task_units_mean']:+.1f}{_spread(row['task_units_std'], n)}"
        per_state = "–" if not row["n_redq_state_std"] else f"{row['redq_state_std_mean']:.2f}"
        return f"{row['redq_mean']:+.3f}{_spread(row['redq_std'], n, '.3f')} [{per_state}]"

    return _compact_grid(
        last, variants, text, n_of=lambda row: int(row[f"n_{key}"]), steps_of=lambda row: [row["timestep"]],
        steps_heading="at step",
    )  # fmt: skip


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
            rows.append({"env": env, "eta": eta, **_arm_statistics(chosen)})
    return rows


def _arm_statistics(runs: list[StudyRun]) -> dict[str, Any]:
    """Seeds, and mean ± sample std over them of final performance (``final_``), the best evaluation (no prefix)
    and the mean over the curve (``curve_``), with the run folders: one point of an ablation."""
    finals = np.array([run.final for run in runs])
    scores = np.array([run.score for run in runs])
    curve_means = np.array([run.curve_mean for run in runs])
    return {
        "n_seeds": len(runs),
        "final_mean": float(finals.mean()),
        "final_std": float(sample_std(finals)),
        "mean": float(scores.mean()),
        "std": float(sample_std(scores)),
        "seeds": " ".join(str(run.seed) for run in runs),
        "curve_mean": float(curve_means.mean()),
        "curve_std": float(sample_std(curve_means)),
        "finals": " ".join(str(value) for value in finals),
    }


# The component ablation's arms beside full ERSAC: (label, which runs). "Past state only" is the eta 0 run of the
# eta ablation; "past reward only" the reward-only variant.
COMPONENT_ARMS: tuple[tuple[str, Callable[[StudyRun], bool]], ...] = (
    ("ERSAC", lambda run: run.variant == "ersac"),
    ("past state only (eta 0)", lambda run: run.variant.startswith("ersac-eta") and run.eta == 0.0),
    ("past reward only", lambda run: run.variant == "ersac-reward-only"),
)


def component_ablation_rows(runs: list[StudyRun]) -> list[dict]:
    """Per task with ``ersac-reward-only`` runs, one row per arm of :data:`COMPONENT_ARMS` that has runs: its
    statistics (:func:`_arm_statistics`) on the seeds every present arm of the task has."""
    rows = []
    for env in _envs([run for run in runs if run.variant == "ersac-reward-only"]):
        arms = [(label, [run for run in runs if run.env == env and chooses(run)]) for label, chooses in COMPONENT_ARMS]
        arms = [(label, arm) for label, arm in arms if arm]
        seeds = set.intersection(*({run.seed for run in arm} for _, arm in arms))
        for label, arm in arms:
            by_seed = {run.seed: run for run in sorted(arm, key=lambda run: run.variant, reverse=True)}
            chosen = [by_seed[seed] for seed in sorted(seeds)]
            if chosen:
                rows.append({"env": env, "arm": label, "variant": chosen[0].variant, **_arm_statistics(chosen)})
    return rows


def sac_reference_rows(runs: list[StudyRun], envs: Sequence[str], reps: int = 2000, seed: int = 0) -> list[dict]:
    """Per task of ``envs`` with SAC runs: the mean over all of SAC's seeds of its final performance and of its mean
    over the curve, each with the 95% percentile-bootstrap interval of that mean (``reps`` resamples of the seeds,
    random state ``seed``): the line an ablation is read against."""
    rows = []
    for env in envs:
        sac = [run for run in runs if run.env == env and run.variant == "sac"]
        if not sac:
            continue
        row: dict[str, Any] = {"env": env, "variant": "sac", "n_seeds": len(sac)}
        row["seeds"] = " ".join(str(run.seed) for run in sac)
        for prefix, values in (("final_", [run.final for run in sac]), ("curve_", [run.curve_mean for run in sac])):
            low, high = bootstrap_band(np.array(values)[:, None], reps, seed)
            row[prefix + "mean"] = float(np.mean(values))
            row[prefix + "ci_low"], row[prefix + "ci_high"] = float(low[0]), float(high[0])
        row["finals"] = " ".join(str(run.final) for run in sac)
        rows.append(row)
    return rows


def ablation_difference_rows(eta_rows: list[dict], component_rows: list[dict], sac_rows: list[dict]) -> list[dict]:
    """Each ablation point minus SAC on its task, final performance (:func:`~sb3_ersac.study.stats.difference_row`:
    Welch's t-test and a permutation test; the point's seeds against all of SAC's)."""
    from sb3_ersac.study import stats

    sac = {row["env"]: np.array(row["finals"].split(), dtype=float) for row in sac_rows}
    points = [(row["env"], f"eta {row['eta']:g}", row) for row in eta_rows]
    with_eta_zero = {row["env"] for row in eta_rows if row["eta"] == 0.0}
    # full ERSAC is an eta point, and so is "past state only" where the eta ablation has eta 0
    points += [
        (row["env"], row["arm"], row)
        for row in component_rows
        if row["arm"] == "past reward only" or (row["arm"] != "ERSAC" and row["env"] not in with_eta_zero)
    ]
    return [
        stats.difference_row(env, label, "sac", np.array(row["finals"].split(), dtype=float), sac[env])
        for env, label, row in sorted(points, key=lambda point: point[0])
        if env in sac
    ]


def format_eta_ablation(rows: list[dict], statistic: str = "final_", sac_rows: Sequence[dict] = ()) -> str:
    """Markdown of :func:`eta_ablation_rows`: one row per task (with its seeds), one column per eta, and SAC's mean
    with its 95% bootstrap interval where ``sac_rows`` (:func:`sac_reference_rows`) has the task.

    ``statistic``: ``"final_"`` for the final performance (the headline), ``""`` for the best mean evaluation
    reward, ``"curve_"`` for the mean over the curve (SAC's column for the first and the last)."""
    etas: list[object] = sorted({row["eta"] for row in rows})
    return _ablation_table(rows, "eta", etas, lambda eta: f"eta {eta:g}", statistic, sac_rows if statistic else ())


def format_component_ablation(rows: list[dict], sac_rows: Sequence[dict] = ()) -> str:
    """Markdown of :func:`component_ablation_rows`: one row per task (with its seeds), one column per arm, final
    performance mean ± sample std, and SAC's mean with its 95% bootstrap interval."""
    arms: list[object] = [label for label, _ in COMPONENT_ARMS if any(row["arm"] == label for row in rows)]
    return _ablation_table(rows, "arm", arms, str, "final_", sac_rows)


def _ablation_table(
    rows: list[dict],
    point: str,
    columns: list[object],
    heading: Callable[[object], str],
    statistic: str,
    sac_rows: Sequence[dict],
) -> str:
    """An ablation's grid: one row per task (with its seeds), one column per value of ``point`` in ``columns``
    (mean ± sample std of ``statistic``), then SAC's mean with its 95% bootstrap interval where ``sac_rows`` has
    the task."""
    seeds = {row["env"]: row["seeds"] for row in rows}
    cells: dict[tuple[str, object], dict] = {(row["env"], row[point]): row for row in rows}
    sac = {row["env"]: row for row in sac_rows if row["env"] in seeds}
    cells |= {(env, "sac"): row for env, row in sac.items()}
    columns = [*columns, "sac"] if sac else columns

    def text(row: dict) -> str:
        if row.get("variant") == "sac":  # the reference
            low, high = row[statistic + "ci_low"], row[statistic + "ci_high"]
            return f"{row[statistic + 'mean']:.1f} [{low:.1f}, {high:.1f}] (n={row['n_seeds']})"
        return f"{row[statistic + 'mean']:.1f}{_spread(row[statistic + 'std'], row['n_seeds'])}"

    return _task_grid(
        cells,
        columns,
        text,
        heading=lambda column: "SAC, mean [95% CI]" if column == "sac" else heading(column),
        label=lambda env: f"{env} ({_seeds_label(seeds[env])})",
        first="Task (seeds)",
    )


def _seeds_title(env: str, seeds: str) -> str:
    """A panel's title: the task and its seeds ('0 1 2' -> 'seeds 0-2')."""
    return f"{env} (seed{'s' if ' ' in seeds else ''} {_seeds_label(seeds)})"


def _seeds_label(seeds: str) -> str:
    """'0 1 2' -> '0-2'; seeds that are not a run of consecutive integers stay listed."""
    numbers = [int(seed) for seed in seeds.split()]
    if len(numbers) > 1 and numbers == list(range(numbers[0], numbers[-1] + 1)):
        return f"{numbers[0]}-{numbers[-1]}"
    return " ".join(map(str, numbers))


def write_csv(path: Path, rows: list[dict]) -> Path:
    """``rows`` as a CSV file; its columns are every key of the rows, in the order they first come."""
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(dict.fromkeys(key for row in rows for key in row)))
        writer.writeheader()
        writer.writerows(rows)
    return path


def _pyplot():
    # matplotlib is an optional dependency (the zoo/dev extras): imported only when a report is drawn.
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    return pyplot


def _save(figure, path: Path, top_space: float = 0.0) -> Path:
    """Lay out and write ``figure``; ``top_space``: the figure's top fraction kept for a figure legend."""
    figure.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - top_space))
    figure.savefig(path, dpi=120)
    _pyplot().close(figure)
    return path


def _panels(n: int, columns: int, width: float, height: float):
    """A figure with ``n`` panels in rows of ``columns``; the unused panels of the last row are hidden."""
    columns = min(columns, n)
    rows = -(-n // columns)
    figure, axes = _pyplot().subplots(rows, columns, figsize=(width * columns, height * rows), squeeze=False)
    for extra in axes.flat[n:]:
        extra.set_visible(False)
    return figure, list(axes.flat[:n])


# One colour per variant, the same on every figure of the report and of the docs site (matplotlib's tab10 first).
VARIANT_COLOURS = {
    "ersac": "#1f77b4",
    "sac": "#ff7f0e",
    "sac-rscale": "#2ca02c",
    "td3": "#d62728",
    "ddpg": "#9467bd",
    "emac": "#8c564b",
    "ertd3": "#e377c2",
    "tqc": "#7f7f7f",
    "ertqc": "#bcbd22",
    "crossq": "#17becf",
    "ercrossq": "#393b79",
}
# for a variant outside the table above (an ablation), in the order they come
OTHER_COLOURS = ("#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#e6550d")


def _colours(variants: list[str]) -> dict[str, str]:
    """The colour of each variant: :data:`VARIANT_COLOURS`, others from :data:`OTHER_COLOURS` in their order."""
    others = [variant for variant in variants if variant not in VARIANT_COLOURS]
    extra = {variant: OTHER_COLOURS[i % len(OTHER_COLOURS)] for i, variant in enumerate(others)}
    return {variant: VARIANT_COLOURS.get(variant) or extra[variant] for variant in variants}


def _seed_counts(rows: list[dict], key: str = "n_seeds") -> str:
    counts = {row["variant"]: row[key] for row in rows}
    return ", ".join(f"{variant} {n}" for variant, n in counts.items())


def _legend_above(figure, variants: list[str], colours: dict[str, str], rows: list[dict], fontsize: int = 12) -> None:
    """One legend above the panels, for the variants that have rows, in the report's order."""
    from matplotlib.lines import Line2D

    variants = [variant for variant in variants if any(row["variant"] == variant for row in rows)]
    handles = [Line2D([], [], color=colours[variant], linewidth=3) for variant in variants]
    figure.legend(handles, variants, loc="upper center", ncol=len(variants), frameon=False, fontsize=fontsize)


def _seeds_line(rows: list[dict]) -> str:
    """'5 seeds', or '5 seeds (emac 3)' where a variant of the panel has another number."""
    counts = {row["variant"]: row["n_seeds"] for row in rows}
    usual = _usual_count(list(counts.values()))
    others = ", ".join(f"{variant} {n}" for variant, n in counts.items() if n != usual)
    return f"{usual} seed{'s' if usual != 1 else ''}" + (f" ({others})" if others else "")


def _write_curves(rows: list[dict], variants: list[str], out_dir: Path) -> list[Path]:
    """``curves.png``: a panel per task, two to a row, with the mean over seeds of the mean evaluation reward and
    the 95% bootstrap interval of that mean as a band; one legend above the panels."""
    from matplotlib.ticker import FuncFormatter

    envs = list(dict.fromkeys(row["env"] for row in rows))
    colours = _colours(variants)
    figure, panels = _panels(len(envs), 2, 5.2, 3.9)
    for axes, env in zip(panels, envs):
        in_env = [row for row in rows if row["env"] == env]
        for variant in dict.fromkeys(row["variant"] for row in in_env):
            curve = [row for row in in_env if row["variant"] == variant]
            timesteps = [row["timestep"] for row in curve]
            axes.plot(timesteps, [row["mean"] for row in curve], color=colours[variant], linewidth=2)
            band = [row["ci_low"] for row in curve], [row["ci_high"] for row in curve]
            axes.fill_between(timesteps, *band, color=colours[variant], alpha=0.2, linewidth=0)
        axes.set_title(f"{env}\n{_seeds_line(in_env)}", fontsize=13)
        axes.set_xlabel("environment steps", fontsize=13)
        axes.set_ylabel("evaluation return", fontsize=13)
        axes.tick_params(labelsize=12)
        axes.xaxis.set_major_formatter(FuncFormatter(lambda x, _: _short_steps(int(x)) if x >= 0 else ""))
        axes.grid(alpha=0.3)
    _legend_above(figure, variants, colours, rows, fontsize=14)
    height = figure.get_size_inches()[1]
    return [_save(figure, out_dir / "curves.png", top_space=0.55 / height), write_csv(out_dir / "curves.csv", rows)]


def _compress_early_outliers(axes, series: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """A symlog y axis, linear within the largest |mean| of the second half of training, where an earlier mean
    lies beyond three times that: an untrained critic's early bias (Pendulum's at 2k and 4k steps) would
    otherwise flatten every later point. ``series``: (timesteps, means) of the plotted lines."""
    if not series:
        return
    end = max(float(np.max(timesteps)) for timesteps, _ in series)
    late = np.concatenate([np.abs(means[np.asarray(timesteps) >= end / 2]) for timesteps, means in series])
    every = np.concatenate([np.abs(means) for _, means in series])
    late, every = late[np.isfinite(late)], every[np.isfinite(every)]
    if late.size and every.size and every.max() > 3 * max(late.max(), 1e-9):
        axes.set_yscale("symlog", linthresh=float(late.max()))
        axes.annotate(f"symlog axis, linear within ±{late.max():.3g}", (0.02, 0.02), xycoords="axes fraction", fontsize=7)


def _write_qbias(rows: list[dict], variants: list[str], out_dir: Path) -> list[Path]:
    """``qbias.png``: per task (rows), the REDQ-normalised bias in the critic's units (left) and the bias in the
    task's units (right), mean ± sample std over seeds."""
    envs = list(dict.fromkeys(row["env"] for row in rows))
    colours = _colours(variants)
    figure, panels = _pyplot().subplots(len(envs), 2, figsize=(11, 3.0 * len(envs)), squeeze=False)
    for (critic, task), env in zip(panels, envs):
        in_env = [row for row in rows if row["env"] == env]
        for axes, key, n_key in ((critic, "redq", "n_redq"), (task, "task_units", "n_task_units")):
            shown: list[tuple[np.ndarray, np.ndarray]] = []
            for variant in dict.fromkeys(row["variant"] for row in in_env):
                curve = [row for row in in_env if row["variant"] == variant and row[n_key]]
                if not curve:
                    continue
                timesteps = [row["timestep"] for row in curve]
                mean = np.array([row[f"{key}_mean"] for row in curve])
                std = np.nan_to_num(np.array([row[f"{key}_std"] for row in curve]))
                axes.plot(timesteps, mean, color=colours[variant], marker="o", markersize=3)
                axes.fill_between(timesteps, mean - std, mean + std, color=colours[variant], alpha=0.15)
                shown.append((np.array(timesteps), mean))
            _compress_early_outliers(axes, shown)
            if not shown:
                axes.text(0.5, 0.5, "no run logged this measure", ha="center", va="center", transform=axes.transAxes)
                axes.set_yticks([])
            axes.axhline(0, color="black", linewidth=0.8)
            axes.grid(alpha=0.3)
            axes.tick_params(labelsize=7)
            counts = _seed_counts([row for row in in_env if row[n_key]], n_key)
            axes.set_title(f"{env}\nseeds: {counts or 'none'}", fontsize=8)
        critic.set_ylabel("(Q - G) / mean |G|, critic's units", fontsize=8)
        task.set_ylabel("Q / factor - G_task, task's units", fontsize=8)
    for axes in panels[-1]:
        axes.set_xlabel("environment steps", fontsize=8)
    _legend_above(figure, variants, colours, rows)
    height = figure.get_size_inches()[1]
    return [_save(figure, out_dir / "qbias.png", top_space=0.5 / height), write_csv(out_dir / "qbias.csv", rows)]


def _interval_panel(
    axes, labels: list[str], centre: list[float], low: list[float], high: list[float], title: str, colours: list[str]
) -> None:
    y = np.arange(len(labels))[::-1]
    centre_array = np.array(centre)
    errors = [np.nan_to_num(centre_array - np.array(low)), np.nan_to_num(np.array(high) - centre_array)]
    for i, colour in enumerate(colours):
        axes.errorbar(centre_array[i], y[i], xerr=[[errors[0][i]], [errors[1][i]]], fmt="o", capsize=4, color=colour)
    axes.set_yticks(y, labels)
    axes.set_xlim(-0.05, 1.05)
    axes.set_title(title, fontsize=10)
    axes.grid(alpha=0.3, axis="x")


def _write_statistics(finals: dict, variants: list[str], out_dir: Path, reps: int, seed: int) -> tuple[list[Path], str]:
    """rliable's IQM, probability of improvement and performance profiles over the pool of the paper's tasks, and
    the per-task differences (:mod:`sb3_ersac.study.stats`); returns the files and the summary's section."""
    from sb3_ersac.study import stats

    envs = [env for env in stats.PAPER_TASKS if any(key[0] == env for key in finals)]
    written, lines = _write_differences(stats.difference_rows(finals, envs), out_dir)
    pool = stats.score_pool(finals, [variant for variant in stats.POOLED_VARIANTS if variant in variants], envs)
    if pool is None:
        lines += ["### Aggregates over tasks", ""]
        lines += ["None yet: ERSAC, SAC and the control share fewer than 2 seeds on any of the paper's tasks.", ""]
    else:
        aggregate_files, aggregate_lines = _write_aggregates(pool, variants, out_dir, reps, seed)
        written += aggregate_files
        lines += aggregate_lines
    (out_dir / "statistics.md").write_text("\n".join(lines))
    return [*written, out_dir / "statistics.md"], "\n".join(lines)


def format_differences(differences: list[dict]) -> str:
    """Markdown of :func:`~sb3_ersac.study.stats.difference_row` rows: one line per task and pair."""
    table = ["| Task | difference | runs | mean difference | 95% CI | p (Welch) | p (permutation) |"]
    table.append("|---|---|---|---|---|---|---|")
    for row in differences:
        interval = "–" if np.isnan(row["ci_low"]) else f"[{row['ci_low']:+.1f}, {row['ci_high']:+.1f}]"
        p_values = ["–" if np.isnan(row[key]) else f"{row[key]:.3f}" for key in ("p_value", "p_permutation")]
        pair, runs = f"{row['x']} - {row['y']}", f"{row['n_x']} vs {row['n_y']}"
        table.append(f"| {row['env']} | {pair} | {runs} | {row['difference']:+.1f} | {interval} | {' | '.join(p_values)} |")
    return "\n".join(table) + "\n"


def _write_differences(differences: list[dict], out_dir: Path) -> tuple[list[Path], list[str]]:
    """``differences.csv`` and ``differences.md``: per task, ERSAC minus SAC and minus the control."""
    if not differences:
        return [], []
    text = format_differences(differences)
    (out_dir / "differences.md").write_text(text)
    lines = ["### Per task: differences of final performance (Welch's t-test, two-sided; CI of the difference)", ""]
    lines += [
        "Beside Welch's p, a permutation test's (two-sided, exact over every split of the pooled runs), which does not"
        " assume normal scores. No interval or p-value where a side has fewer than 2 runs.", "", text,
    ]  # fmt: skip
    return [write_csv(out_dir / "differences.csv", differences), out_dir / "differences.md"], lines


def _write_aggregates(
    pool: ScorePool, variants: list[str], out_dir: Path, reps: int, seed: int
) -> tuple[list[Path], list[str]]:
    """rliable over the pool: ``aggregate.csv/png``, ``improvement.csv``, ``profiles.csv/png`` and their section."""
    from sb3_ersac.study import stats

    iqm = stats.iqm_rows(pool, reps, seed)
    improvement = stats.improvement_rows(pool, reps=reps, seed=seed)
    profiles = stats.profile_rows(pool, reps=reps, seed=seed)
    written = [write_csv(out_dir / "aggregate.csv", iqm), write_csv(out_dir / "profiles.csv", profiles)]
    if improvement:
        written.append(write_csv(out_dir / "improvement.csv", improvement))
    pool_text = f"{', '.join(pool.envs)}; seeds {_seeds_label(' '.join(map(str, pool.seeds)))}"
    lines = ["### Aggregates over tasks (rliable: stratified bootstrap, 95% percentile CIs)", ""]
    lines += [f"Pool: {pool_text}. Final performance min-max normalised per task over the pool's runs.", ""]
    lines += ["| variant | IQM | 95% CI |", "|---|---|---|"]
    lines += [f"| {row['variant']} | {row['iqm']:.2f} | [{row['ci_low']:.2f}, {row['ci_high']:.2f}] |" for row in iqm]
    if improvement:
        lines += ["", "| P(X > Y) | probability | 95% CI |", "|---|---|---|"]
        lines += [
            f"| {row['x']} > {row['y']} | {row['probability']:.2f} | [{row['ci_low']:.2f}, {row['ci_high']:.2f}] |"
            for row in improvement
        ]
    lines.append("")

    colours = _colours(variants)
    figure, (left, right) = _pyplot().subplots(1, 2, figsize=(10, 0.5 * max(len(iqm), len(improvement), 2) + 1.6))
    _interval_panel(left, [row["variant"] for row in iqm], [row["iqm"] for row in iqm], [row["ci_low"] for row in iqm],
                    [row["ci_high"] for row in iqm], "IQM of normalised final performance",
                    [colours[row["variant"]] for row in iqm])  # fmt: skip
    left.set_xlabel(f"pool: {len(pool.envs)} tasks x {len(pool.seeds)} seeds", fontsize=8)
    if improvement:
        _interval_panel(right, [f"{row['x']} > {row['y']}" for row in improvement],
                        [row["probability"] for row in improvement], [row["ci_low"] for row in improvement],
                        [row["ci_high"] for row in improvement], "Probability of improvement",
                        [colours[row["x"]] for row in improvement])  # fmt: skip
        right.axvline(0.5, color="black", linewidth=0.8)
    else:
        right.set_visible(False)
    written.append(_save(figure, out_dir / "aggregate.png"))

    figure, axes = _pyplot().subplots(figsize=(6.4, 4.2))
    for variant in pool.scores:
        curve = [row for row in profiles if row["variant"] == variant]
        taus = [row["tau"] for row in curve]
        axes.plot(taus, [row["fraction"] for row in curve], color=colours[variant], label=variant)
        axes.fill_between(taus, [row["ci_low"] for row in curve], [row["ci_high"] for row in curve],
                          color=colours[variant], alpha=0.15)  # fmt: skip
    axes.set_xlabel("normalised final performance tau")
    axes.set_ylabel("fraction of runs with score > tau")
    axes.set_title(f"Performance profiles ({len(pool.envs)} tasks x {len(pool.seeds)} seeds)", fontsize=10)
    axes.grid(alpha=0.3)
    axes.legend(loc="lower left")
    written.append(_save(figure, out_dir / "profiles.png"))
    return written, lines


def _sac_line(axes, reference: dict | None, prefix: str) -> None:
    """SAC's mean as a line across the panel and its 95% interval as a band, where the task has SAC runs."""
    if reference is None:
        return
    colour = VARIANT_COLOURS["sac"]
    axes.axhspan(reference[prefix + "ci_low"], reference[prefix + "ci_high"], color=colour, alpha=0.2, linewidth=0)
    axes.axhline(reference[prefix + "mean"], color=colour, linestyle="--", label=f"SAC, 95% CI (n={reference['n_seeds']})")
    axes.legend(fontsize=8, loc="best")


def _write_eta_ablation(rows: list[dict], sac_rows: list[dict], out_dir: Path) -> list[Path]:
    """``eta_ablation.png``: per task (columns), final performance (top) and the mean over the curve (bottom)
    against eta, with SAC's line and its 95% interval."""
    envs = list(dict.fromkeys(row["env"] for row in rows))
    sac = {row["env"]: row for row in sac_rows}
    figure, panels = _pyplot().subplots(2, len(envs), figsize=(4.5 * len(envs), 7.2), squeeze=False)
    for column, env in enumerate(envs):
        points = [row for row in rows if row["env"] == env]
        # evenly spaced: on a linear axis the ticks of eta 0 and 0.05 overlap, and a log axis has no 0
        positions = range(len(points))
        for axes, statistic, name in (
            (panels[0, column], "final_", "final performance"),
            (panels[1, column], "curve_", "mean over the curve"),
        ):
            means = [row[statistic + "mean"] for row in points]
            spreads = [row[statistic + "std"] for row in points]
            axes.errorbar(positions, means, yerr=spreads, marker="o", capsize=4, color=VARIANT_COLOURS["ersac"])
            _sac_line(axes, sac.get(env), statistic)
            axes.set_xticks(positions, [f"{row['eta']:g}" for row in points])
            axes.set_xlabel("eta (not to scale)")
            axes.set_ylabel(f"{name} (± std)")
            axes.grid(alpha=0.3)
        panels[0, column].set_title(_seeds_title(env, points[0]["seeds"]))
    figure.suptitle("ERSAC: eta ablation, every eta on the same seeds")
    return [_save(figure, out_dir / "eta_ablation.png"), write_csv(out_dir / "eta_ablation.csv", rows)]


def _write_component_ablation(rows: list[dict], sac_rows: list[dict], out_dir: Path) -> list[Path]:
    """``component_ablation.png``: per task, final performance of each arm (mean ± std over the shared seeds),
    with SAC's line and its 95% interval."""
    envs = list(dict.fromkeys(row["env"] for row in rows))
    sac = {row["env"]: row for row in sac_rows}
    figure, panels = _panels(len(envs), 3, 4.8, 3.8)
    for axes, env in zip(panels, envs):
        points = [row for row in rows if row["env"] == env]
        positions = range(len(points))
        axes.errorbar(
            positions, [row["final_mean"] for row in points], yerr=[row["final_std"] for row in points],
            marker="o", linestyle="none", capsize=4, color=VARIANT_COLOURS["ersac"],
        )  # fmt: skip
        _sac_line(axes, sac.get(env), "final_")
        axes.set_xticks(positions, [row["arm"].replace(" (", "\n(") for row in points], fontsize=8)
        axes.set_xlim(-0.5, len(points) - 0.5)
        axes.set_ylabel("final performance (± std)")
        axes.grid(alpha=0.3, axis="y")
        axes.set_title(_seeds_title(env, points[0]["seeds"]), fontsize=10)
    figure.suptitle("ERSAC: component ablation, every arm on the same seeds")
    return [_save(figure, out_dir / "component_ablation.png"), write_csv(out_dir / "component_ablation.csv", rows)]


def recorded_eval_envs(info: dict) -> int:
    """The evaluation envs of a finished run; a ``run.json`` from before the runner recorded them: one."""
    return int(info.get("eval_envs", 1))


def run_rows(runs: list[StudyRun]) -> list[dict]:
    """One row per finished run: the raw material of every table and figure (``score`` is the best evaluation,
    ``final`` the final performance)."""
    keys = ("variant", "env", "seed", "n_timesteps", "eta", "reward_scale", "control_scale", "wall_s", "finished")
    rows = []
    for run in runs:
        row = {key: run.info.get(key) for key in keys}
        rows.append({**row, "eval_envs": recorded_eval_envs(run.info), "score": run.score, "final": run.final})
    return rows


def with_baseline_runs(runs: list[StudyRun], baseline: list[StudyRun]) -> tuple[list[StudyRun], list[str]]:
    """``runs`` and the runs of ``baseline`` whose variant ``runs`` has none of (a variant comes whole from one
    study, never seed by seed from both); returns them sorted as :func:`load_study` does, and the borrowed variants."""
    present = {run.variant for run in runs}
    borrowed = [run for run in baseline if run.variant not in present]
    joined = sorted([*runs, *borrowed], key=lambda run: (run.env, run.variant, run.seed))
    return joined, sorted({run.variant for run in borrowed})


def _write_summary(
    runs: list[StudyRun],
    statistics: str,
    written: list[Path],
    out_dir: Path,
    left_out: Sequence[StudyRun] = (),
    baselines: tuple[str | os.PathLike, list[str]] | None = None,
) -> Path:
    """``summary.md``: the tables, the aggregates and the figures in one page, with what the runs cost.
    ``baselines``: the other study and the variants whose runs came from it."""
    lines = ["# Study summary", ""]
    lines += [f"{len(runs)} finished runs; {sum(run.info.get('wall_s') or 0 for run in runs) / 3600:.1f} h of run wall time"]
    lines += ["(summed over runs, which ran in parallel). Written by `python -m sb3_ersac.study report`.", ""]
    if baselines is not None:
        folder, variants = baselines
        lines += [f"The runs of {', '.join(variants) or 'no variant'} are those of the study in `{folder}`.", ""]
    if left_out:
        named = ", ".join(f"{run.variant} {run.env} seed {run.seed}" for run in left_out)
        lines += [f"Left out of the tables and figures, as not every variant of their task has their seed: {named}.", ""]
    spread = "mean ± sample std over seeds, ddof=1"
    window = f"the last {FINAL_FRACTION:.0%} of training, the last 10 evaluations of a 100k-step run"
    lines += [f"## Final performance: mean evaluation reward over {window} ({spread})", ""]
    lines += [(out_dir / "table_final.md").read_text(), ""]
    if statistics:
        lines += [statistics, ""]
    lines += [f"## Mean evaluation reward over the whole curve, the area under it ({spread})", ""]
    lines += [(out_dir / "table_curve_mean.md").read_text(), ""]
    lines += [f"## Best mean evaluation reward, the paper's metric ({spread})", "", (out_dir / "table.md").read_text(), ""]
    if out_dir / "qbias_final.md" in written:  # not a stale file of an earlier report
        lines += ["## Q-value bias at the last measurement, in the critic's units (REDQ-normalised)", ""]
        lines += ["`(Q - G) / mean |G|`, G the return of the reward the critic learns: mean ± sample std over seeds;"]
        lines += ["in brackets the mean over seeds of the per-state std.", ""]
        lines += [(out_dir / "qbias_final.md").read_text(), ""]
        lines += ["## Q-value bias at the last measurement, in the task's units (labelled: mostly the reward factor)", ""]
        lines += ["`Q / factor - G_task`: mean ± sample std over seeds.", ""]
        lines += [(out_dir / "qbias_final_task.md").read_text(), ""]
    sac_line = "SAC: the mean over all its seeds, with the 95% bootstrap interval of that mean"
    if out_dir / "eta_ablation.md" in written:
        lines += ["## Eta ablation: final performance (mean ± sample std over the seeds every eta has)", ""]
        lines += [f"{sac_line}.", "", (out_dir / "eta_ablation.md").read_text(), ""]
        lines += ["## Eta ablation: mean evaluation reward over the whole curve (same seeds)", ""]
        lines += [(out_dir / "eta_ablation_curve_mean.md").read_text(), ""]
        lines += ["## Eta ablation: best mean evaluation reward (same seeds)", ""]
        lines += [(out_dir / "eta_ablation_best.md").read_text(), ""]
    if out_dir / "component_ablation.md" in written:
        lines += ["## Component ablation: final performance (mean ± sample std over the seeds every arm has)", ""]
        lines += [f"{sac_line}.", "", (out_dir / "component_ablation.md").read_text(), ""]
    if out_dir / "ablation_differences.md" in written:
        lines += ["## Ablations: each point minus SAC, final performance (the point's seeds against all of SAC's)", ""]
        lines += [(out_dir / "ablation_differences.md").read_text(), ""]
    lines += ["## Figures", ""]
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
    baseline_study: str | os.PathLike | None = None,
) -> list[Path]:
    """Write the report of ``study_dir`` into ``out_dir`` and return the paths written (a file whose data is absent
    is not written). ``main_variants``: Table 1's columns in order, default :data:`MAIN_VARIANTS` present.
    ``bootstrap_samples`` and ``seed``: rliable's bootstrap replications and their random state.
    ``only_seeds``: report these seeds' runs only, e.g. the seeds every variant has finished while a study runs.
    ``matched_seeds``: per task, Table 1, the curves, the Q bias and the aggregates use only the seeds every variant
    of the task has (:func:`matched_seed_runs`); the runs left out are named in ``summary.md`` and stay in ``runs.csv``.
    ``baseline_study``: another study whose runs of the variants ``study_dir`` lacks join the report (a rerun of
    some variants, e.g. ERSAC on tuned settings, beside the runs of the others it keeps)."""
    runs = load_study(study_dir)
    borrowed: list[str] = []
    if baseline_study is not None:
        runs, borrowed = with_baseline_runs(runs, load_study(baseline_study))
        print(f"from {baseline_study}: the runs of {', '.join(borrowed) or 'no variant'}")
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
    statistics = ""
    if main:
        written += _write_main(main, variants, out_dir, bootstrap_samples, seed)
        finals = {(run.env, run.variant, run.seed): run.final for run in main}
        stats_written, statistics = _write_statistics(finals, variants, out_dir, bootstrap_samples, seed)
        written += stats_written
    written += _write_ablation_files(runs, out_dir, bootstrap_samples, seed)
    if runs:
        written.append(write_csv(out_dir / "runs.csv", run_rows(runs)))
    if main:
        baselines = (baseline_study, borrowed) if baseline_study is not None else None
        written.append(_write_summary(runs, statistics, written, out_dir, left_out, baselines))
    for path in written:
        print(f"wrote {path}")
    return written


def _write_main(main: list[StudyRun], variants: list[str], out_dir: Path, reps: int = 2000, seed: int = 0) -> list[Path]:
    """Table 1 (the three statistics), the curves and the Q bias of the main variants' runs; ``reps`` and ``seed``:
    the curves' bootstrap."""
    rows = table_rows(main, variants)
    (out_dir / "table_final.md").write_text(format_table(rows, variants, "final_"))
    (out_dir / "table.md").write_text(format_table(rows, variants))
    (out_dir / "table_curve_mean.md").write_text(format_table(rows, variants, "curve_"))
    written = [out_dir / "table_final.md", out_dir / "table.md", out_dir / "table_curve_mean.md"]
    written.append(write_csv(out_dir / "table.csv", rows))
    curves = [row for env in _envs(main) for row in curve_rows(main, variants, env, reps, seed)]
    written += _write_curves(curves, variants, out_dir)
    bias = qbias_rows(main, variants)
    if bias:
        written += _write_qbias(bias, variants, out_dir)
        (out_dir / "qbias_final.md").write_text(format_final_bias(bias, variants))
        (out_dir / "qbias_final_task.md").write_text(format_final_bias(bias, variants, units="task"))
        written += [out_dir / "qbias_final.md", out_dir / "qbias_final_task.md"]
    return written


def _write_ablation_files(runs: list[StudyRun], out_dir: Path, reps: int = 2000, seed: int = 0) -> list[Path]:
    """The eta ablation's and the component ablation's figures, CSVs and tables, each point's difference from SAC,
    and SAC's reference line (``reps`` and ``seed``: its bootstrap); nothing without ablation runs."""
    eta_rows, component_rows = eta_ablation_rows(runs), component_ablation_rows(runs)
    if not (eta_rows or component_rows):
        return []
    envs = sorted({row["env"] for row in eta_rows + component_rows})
    sac_rows = sac_reference_rows(runs, envs, reps, seed)
    written = []
    if eta_rows:
        written += _write_eta_ablation(eta_rows, sac_rows, out_dir)
        for name, statistic in (("eta_ablation", "final_"), ("eta_ablation_best", ""), ("eta_ablation_curve_mean", "curve_")):
            (out_dir / f"{name}.md").write_text(format_eta_ablation(eta_rows, statistic, sac_rows))
            written.append(out_dir / f"{name}.md")
    if component_rows:
        written += _write_component_ablation(component_rows, sac_rows, out_dir)
        (out_dir / "component_ablation.md").write_text(format_component_ablation(component_rows, sac_rows))
        written.append(out_dir / "component_ablation.md")
    if sac_rows:
        written.append(write_csv(out_dir / "ablation_sac_reference.csv", sac_rows))
    differences = ablation_difference_rows(eta_rows, component_rows, sac_rows)
    if differences:
        (out_dir / "ablation_differences.md").write_text(format_differences(differences))
        written += [write_csv(out_dir / "ablation_differences.csv", differences), out_dir / "ablation_differences.md"]
    return written


def comparison_rows(new: list[StudyRun], old: list[StudyRun], variant: str) -> list[dict[str, Any]]:
    """Per task and seed that both studies finished for ``variant``: final performance, mean over the curve (AUC)
    and wall time of each, then one mean row per task over those seeds."""
    older = {(run.env, run.seed): run for run in old if run.variant == variant}
    rows: list[dict[str, Any]] = []
    for env in _envs(new):
        mine = [run for run in new if run.variant == variant and run.env == env and (env, run.seed) in older]
        pairs = [(run, older[env, run.seed]) for run in mine]
        task_rows: list[dict[str, Any]] = [
            {
                "env": env, "seed": str(a.seed), "n_timesteps": a.n_timesteps,
                "new_final": a.final, "old_final": b.final, "new_auc": a.curve_mean, "old_auc": b.curve_mean,
                "new_wall_s": a.info.get("wall_s"), "old_wall_s": b.info.get("wall_s"),
            }
            for a, b in pairs
        ]  # fmt: skip
        rows += task_rows
        if len(task_rows) > 1:
            means: dict[str, Any] = {"env": env, "seed": f"mean of {len(task_rows)}", "n_timesteps": pairs[0][0].n_timesteps}
            for key in ("new_final", "old_final", "new_auc", "old_auc", "new_wall_s", "old_wall_s"):
                values = [row[key] for row in task_rows]
                means[key] = None if None in values else float(np.mean(values))
            rows.append(means)
    return rows


def format_comparison(rows: list[dict]) -> str:
    """:func:`comparison_rows` as a Markdown table."""
    lines = [
        "| task | seed | steps | final (new) | final (old) | AUC (new) | AUC (old) | wall h (new) | wall h (old) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        wall = [f"{row[key] / 3600:.2f}" if row.get(key) is not None else "" for key in ("new_wall_s", "old_wall_s")]
        values = [f"{row[key]:.1f}" for key in ("new_final", "old_final", "new_auc", "old_auc")]
        cells = [row["env"], row["seed"], _short_steps(int(row["n_timesteps"])), *values, *wall]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
