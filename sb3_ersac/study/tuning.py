"""Tuning the episodic knobs: rl-zoo3's ``-optimize`` in worker processes on one optuna journal file, and its report.

``python -m sb3_ersac.study tune`` runs, per task, ``python -m rl_zoo3.train --algo ersac -optimize`` with the
memory-only search space (``-params "search_space:'memory'"``: SAC's settings stay the config's) until the task's
study holds ``--trials`` finished (complete or pruned) trials. Every task gets the same budget: ``-n`` steps per
trial (:data:`TRIAL_STEPS`), ``--n-evaluations`` intermediate evaluations that optuna's median pruner reads,
``--eval-episodes`` episodes each. A trial's value is rl-zoo3's objective, the mean return of its last
evaluation (at its last step), the trial's final performance.

The studies live in ``<tuning-dir>/optuna.log``, one study per task and budget, named as ``-optimize`` names them
(:func:`sb3_ersac.zoo.tuning_study_name`). Run the same command again to resume: trials left ``RUNNING`` by a
stopped worker are marked failed (they are not counted) and new workers fill the study up. A lock file keeps a
second ``tune`` off the same folder. ``python -m sb3_ersac.study tuning-report`` writes each study's trial table,
optuna's history and importance plots, and the best trial's settings as a block of ``ersac.yml``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from sb3_ersac.study.runner import ONE_THREAD, StudyLock
from sb3_ersac.zoo import open_storage, tuning_study_name

# Steps per trial: the same 50 000 on every task but the short one, whose whole run is 20 000 steps.
DEFAULT_TRIAL_STEPS = 50_000
TRIAL_STEPS = {"InvertedPendulum-v5": 10_000}
JOURNAL = "optuna.log"
# The study's user attribute that lists the --seed of every worker started on it: each new worker takes a seed
# none took before, so that TPE's seeded random start-up never proposes the same settings twice.
WORKER_SEEDS = "worker_seeds"
FIRST_WORKER_SEED = 100  # never one of the study's seeds 0-4
OBJECTIVE = "mean return of the last evaluation (at the trial's last step)"
TASK_ATTRIBUTE = "tuning_task"  # the study's user attribute that holds its TuningTask


@dataclasses.dataclass(frozen=True)
class TuningTask:
    """One task's tuning budget: ``n_trials`` finished trials of ``n_timesteps`` steps each."""

    algo: str
    env: str
    n_trials: int = 16
    n_timesteps: int = DEFAULT_TRIAL_STEPS
    n_evaluations: int = 10
    eval_episodes: int = 10
    eval_envs: int = 10
    n_startup_trials: int = 5

    @property
    def study_name(self) -> str:
        return tuning_study_name(self.algo, self.env, self.n_timesteps, self.n_evaluations, self.eval_episodes, None, "memory")

    def command(self, storage: str, log_folder: str, seed: int) -> list[str]:
        """One rl-zoo3 worker on the study; it stops when the study holds ``n_trials`` trials (running included)."""
        return [
            sys.executable, "-m", "rl_zoo3.train", "--algo", self.algo, "--env", self.env, "-optimize",
            "-n", str(self.n_timesteps), "--n-evaluations", str(self.n_evaluations),
            "--eval-episodes", str(self.eval_episodes), "--n-eval-envs", str(self.eval_envs),
            "--sampler", "tpe", "--pruner", "median", "--n-startup-trials", str(self.n_startup_trials),
            "--max-total-trials", str(self.n_trials), "--storage", storage, "--study-name", self.study_name,
            "-params", "search_space:'memory'", "--num-threads", "1", "--seed", str(seed),
            "-f", log_folder, "--no-optim-plots",
        ]  # fmt: skip


def tuning_task(algo: str, env: str, n_trials: int = 16, n_timesteps: int | None = None, **budget: Any) -> TuningTask:
    """The task's budget, with its packaged steps per trial unless ``n_timesteps`` is given."""
    steps = n_timesteps if n_timesteps is not None else TRIAL_STEPS.get(env, DEFAULT_TRIAL_STEPS)
    if n_trials < 1 or steps < 1:
        raise ValueError(f"tune needs at least one trial of at least one step; got {n_trials} trials of {steps} steps.")
    return TuningTask(algo, env, n_trials, steps, **budget)


def _budget(task: dict[str, Any]) -> dict[str, Any]:
    """What makes two trials comparable: all of a task but how many trials it asks for and how many envs evaluate
    at once (the same episodes either way)."""
    return {name: value for name, value in task.items() if name not in ("n_trials", "eval_envs")}


def _finished(study: Any) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


def _fail_stale_trials(study: Any) -> int:
    """Mark the trials left ``RUNNING`` by stopped workers as failed (the caller holds the lock, so no worker of
    this folder runs); returns how many."""
    from optuna.trial import TrialState

    stale = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    for trial in stale:
        study._storage.set_trial_state_values(trial._trial_id, state=TrialState.FAIL)
    return len(stale)


def _new_worker_seed(study: Any) -> int:
    used = list(study.user_attrs.get(WORKER_SEEDS, []))
    seed = max([FIRST_WORKER_SEED - 1, *used]) + 1
    study.set_user_attr(WORKER_SEEDS, [*used, seed])
    return seed


def _open_study(storage: Any, storage_path: str, task: TuningTask) -> Any:
    """The task's study, created if new; refuses one recorded with another budget, and marks its stale trials
    failed."""
    import optuna

    study = optuna.create_study(storage=storage, study_name=task.study_name, direction="maximize", load_if_exists=True)
    recorded = study.user_attrs.get(TASK_ATTRIBUTE)
    if recorded is not None and _budget(recorded) != _budget(dataclasses.asdict(task)):
        raise ValueError(
            f"{task.study_name} in {storage_path} was tuned with {_budget(recorded)}, not "
            f"{_budget(dataclasses.asdict(task))}: give the same budget to resume it (--trials may grow), or "
            "another --tuning-dir for a new study."
        )
    study.set_user_attr(TASK_ATTRIBUTE, dataclasses.asdict(task))
    stale = _fail_stale_trials(study)
    print(
        f"{task.study_name}: {_finished(study)} of {task.n_trials} trials finished"
        + (f", {stale} left running by a stopped worker marked failed" if stale else ""),
        flush=True,
    )
    return study


def tune(
    tasks: Sequence[TuningTask], tuning_dir: str | Path, workers: int = 2, log_folder: str = "logs/tuning-workers"
) -> int:
    """Fill each task's study up to its trials with ``workers`` rl-zoo3 processes at a time (one torch thread
    each), in the order given: a process that ends is replaced by one on the first task whose study still needs
    trials beyond those its other workers are running, so no core idles at a task's end. A task whose worker
    fails gets no new worker. Returns the number of tasks whose worker failed."""
    tuning_dir = Path(tuning_dir)
    if workers < 1:
        raise ValueError(f"tune needs at least one worker process, got {workers}.")
    failed: set[TuningTask] = set()
    with StudyLock(tuning_dir, folder_option="--tuning-dir"):
        storage_path = str((tuning_dir / JOURNAL).resolve())
        storage = open_storage(storage_path)
        studies = {task: _open_study(storage, storage_path, task) for task in tasks}
        environment = {**os.environ, **ONE_THREAD}
        running: list[tuple[TuningTask, int, subprocess.Popen]] = []

        def next_task() -> TuningTask | None:
            for task in tasks:
                busy = sum(1 for other, _, _ in running if other == task)
                if task not in failed and _finished(studies[task]) + busy < task.n_trials:
                    return task
            return None

        while True:
            while len(running) < workers and (task := next_task()) is not None:
                seed = _new_worker_seed(studies[task])
                logs = Path(log_folder, task.study_name)
                logs.mkdir(parents=True, exist_ok=True)
                with open(logs / f"worker-{seed}.log", "w") as output:
                    command = task.command(storage_path, str(logs), seed)
                    process = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT, env=environment)
                running.append((task, seed, process))
            if not running:
                break
            time.sleep(1.0)
            for entry in [entry for entry in running if entry[2].poll() is not None]:
                running.remove(entry)
                task, seed, process = entry
                if process.returncode != 0:
                    failed.add(task)
                    print(
                        f"{task.study_name}: worker {seed} failed (exit {process.returncode}); see "
                        f"{Path(log_folder, task.study_name)}/worker-{seed}.log",
                        flush=True,
                    )
                print(f"{task.study_name}: {_finished(studies[task])} of {task.n_trials} trials finished", flush=True)
    return len(failed)


# ----------------------------------------------------------------------------------------------------- report
def trial_table(study: Any) -> list[dict[str, Any]]:
    """One row per trial: number, state, value (a pruned trial's: its last evaluation), how many evaluations it
    reached, its duration and the sampled parameters."""
    rows = []
    for trial in study.get_trials(deepcopy=False):
        duration = trial.duration.total_seconds() if trial.duration is not None else None
        rows.append(
            {
                "trial": trial.number,
                "state": trial.state.name.lower(),
                "value": trial.value,
                "evaluations": len(trial.intermediate_values),
                "duration_s": None if duration is None else round(duration, 1),
                **{f"param_{name}": value for name, value in sorted(trial.params.items())},
            }
        )
    return rows


def best_settings(study: Any) -> dict[str, Any]:
    """The best complete trial's parameters as model kwargs (what ``--trial-id`` trains with)."""
    from sb3_ersac.zoo.hyperparams_opt import convert_params

    return convert_params(dict(study.best_trial.params))


def _own_settings(algo: str, env: str) -> dict[str, Any]:
    """The settings the packaged ``<algo>.yml`` gives ``env`` beyond its shared ``default`` block, other than the
    episodic knobs that tuning searches (the task's own ``n_timesteps``, say): a tuned block keeps them."""
    import yaml

    from sb3_ersac.zoo import hyperparams_path
    from sb3_ersac.zoo.hyperparams_opt import EPISODIC_PARAMETERS

    with open(hyperparams_path(algo)) as file:
        config = yaml.safe_load(file)
    shared, block = config.get("default", {}), config.get(env, {})
    searched = {*EPISODIC_PARAMETERS, "replay_buffer_kwargs"}
    return {name: value for name, value in block.items() if shared.get(name) != value and name not in searched}


def yaml_block(study: Any) -> str:
    """The task's block of ``ersac.yml``: the packaged block's own settings with the best trial's settings over
    them, and a one-line provenance comment."""
    from optuna.trial import TrialState

    task = study.user_attrs[TASK_ATTRIBUTE]
    env, n_timesteps = task["env"], task["n_timesteps"]
    states = [trial.state for trial in study.get_trials(deepcopy=False)]
    best = study.best_trial
    comment = (
        f"# tuned: {states.count(TrialState.COMPLETE) + states.count(TrialState.PRUNED)} trials "
        f"({states.count(TrialState.PRUNED)} pruned) of {n_timesteps} steps, study {study.study_name}; "
        f"objective: {OBJECTIVE}; best {best.value:.1f} (trial {best.number}"
    )
    ties = sum(1 for trial in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)) if trial.value == best.value)
    comment += f"; {ties} trials tie, optuna keeps the first)" if ties > 1 else ")"
    lines = [comment, f"{env}:", "  <<: *shared"]
    settings = {**_own_settings(task["algo"], env), **best_settings(study)}
    for name, value in settings.items():
        if name == "replay_buffer_kwargs":
            value = "dict(" + ", ".join(f"{key}={item!r}" for key, item in value.items()) + ")"
            lines.append(f'  {name}: "{value}"')
        elif value is None:
            continue  # the constructor's default (return_horizon None: trajectory_length steps)
        else:
            lines.append(f"  {name}: {value!r}" if isinstance(value, str) else f"  {name}: {value}")
    return "\n".join(lines) + "\n"


def _markdown(rows: list[dict[str, Any]]) -> str:
    columns = list(dict.fromkeys(name for row in rows for name in row))

    def cell(value: Any) -> str:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return ""
        return f"{value:.4g}" if isinstance(value, float) else str(value)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(row.get(name)) for name in columns) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _param_names(study: Any) -> list[str]:
    """The complete trials' parameters, sorted. Left to itself optuna lists them from a set, whose order follows
    the process's string hashing, so parameters of equal importance would swap places from one report to the next
    and the same trials would give a different importance.png."""
    from optuna.trial import TrialState

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return sorted({name for trial in complete for name in trial.distributions})


def param_importances(study: Any) -> list[dict[str, Any]]:
    """optuna's parameter importances (its default evaluator, PED-ANOVA), largest first."""
    import optuna

    importances = optuna.importance.get_param_importances(study, params=_param_names(study))
    return [{"parameter": name, "importance": round(value, 4)} for name, value in importances.items()]


def _save_plots(study: Any, folder: Path, with_importance: bool) -> list[Path]:
    """optuna's optimization history and, from two complete trials on, its parameter importances, as PNG files."""
    import functools

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.visualization.matplotlib import plot_optimization_history, plot_param_importances

    plots: list[tuple[str, Callable[[Any], Any]]] = [("history.png", plot_optimization_history)]
    if with_importance:
        plots.append(("importance.png", functools.partial(plot_param_importances, params=_param_names(study))))
    written = []
    for file_name, plot in plots:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            figure = plot(study).get_figure(root=True)
        figure.set_size_inches(8, 4.5)
        figure.tight_layout()
        figure.savefig(folder / file_name, dpi=100)
        plt.close(figure)
        written.append(folder / file_name)
    return written


def write_tuning_report(tuning_dir: str | Path, out: str | Path | None = None) -> list[Path]:
    """Per study of ``<tuning_dir>/optuna.log``, in ``<out>/<study name>/``: ``trials.csv``, ``trials.md``,
    ``history.png``, ``importance.png`` and ``importance.csv`` (from two complete trials on) and, for a study that
    :func:`tune` ran, ``best.yml``; a study with no trial yet (a task :func:`tune` has not reached) gets no folder. Returns the
    files written."""
    import optuna
    from optuna.trial import TrialState

    from sb3_ersac.study.report import write_csv

    journal = Path(tuning_dir) / JOURNAL
    if not journal.exists():
        raise FileNotFoundError(f"{journal} does not exist: run python -m sb3_ersac.study tune first.")
    storage = open_storage(str(journal))
    written = []
    for name in sorted(optuna.get_all_study_names(storage)):
        study = optuna.load_study(study_name=name, storage=storage)
        rows = trial_table(study)
        if not rows:
            continue
        folder = Path(out or tuning_dir, name)
        folder.mkdir(parents=True, exist_ok=True)
        written.append(write_csv(folder / "trials.csv", rows))
        (folder / "trials.md").write_text(_markdown(rows))
        written.append(folder / "trials.md")
        complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        if not complete:
            continue
        written += _save_plots(study, folder, with_importance=len(complete) > 1)
        if len(complete) > 1:
            written.append(write_csv(folder / "importance.csv", param_importances(study)))
        if TASK_ATTRIBUTE in study.user_attrs:  # a study that tune ran: its budget is known
            (folder / "best.yml").write_text(yaml_block(study))
            written.append(folder / "best.yml")
    return written
