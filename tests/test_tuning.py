"""``python -m sb3_ersac.study tune`` and ``tuning-report``: rl-zoo3 -optimize workers on one journal, resumed."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
import yaml

from sb3_ersac.study.__main__ import main
from sb3_ersac.study.tuning import (
    JOURNAL,
    TASK_ATTRIBUTE,
    WORKER_SEEDS,
    best_settings,
    tune,
    tuning_task,
    write_tuning_report,
    yaml_block,
)
from sb3_ersac.zoo import open_storage

BUDGET = ["-n", "200", "--n-evaluations", "2", "--eval-episodes", "1", "--eval-envs", "1", "--n-startup-trials", "1"]


def _study(tuning_dir) -> optuna.Study:
    storage = open_storage(str(tuning_dir / "optuna.log"))
    (name,) = optuna.get_all_study_names(storage)
    return optuna.load_study(study_name=name, storage=storage)


@pytest.mark.slow
def test_tune_fills_the_study_resumes_it_and_reports_it(tmp_path):
    tuning_dir, logs = tmp_path / "tuning", tmp_path / "logs"
    common = ["--envs", "Pendulum-v1", *BUDGET, "--tuning-dir", str(tuning_dir), "--log-folder", str(logs)]
    assert main(["tune", "--trials", "2", "--workers", "2", *common]) == 0
    study = _study(tuning_dir)
    assert study.study_name == "ersac_Pendulum-v1_n200_eval2x1_memory"
    finished = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    assert len(study.get_trials(states=finished)) == 2
    assert all(trial.user_attrs["search_space"] == "memory" for trial in study.trials)

    # a worker stopped mid-trial leaves it RUNNING: the next tune marks it failed and fills the study up
    stale = study.ask()
    assert main(["tune", "--trials", "3", "--workers", "1", *common]) == 0
    study = _study(tuning_dir)
    assert study.trials[stale.number].state == optuna.trial.TrialState.FAIL
    assert len(study.get_trials(states=finished)) == 3
    assert study.user_attrs[WORKER_SEEDS] == [100, 101, 102]  # a new seed per worker, never one of 0-4
    assert main(["tune", "--trials", "3", "--workers", "2", *common]) == 0  # full: nothing to do
    assert len(_study(tuning_dir).trials) == 4

    out = tmp_path / "report"
    assert main(["tuning-report", "--tuning-dir", str(tuning_dir), "--out", str(out)]) == 0
    folder = out / study.study_name
    table = (folder / "trials.csv").read_text().splitlines()
    assert table[0].startswith("trial,state,value,evaluations,duration_s,param_")
    assert len(table) == 1 + 4
    assert (folder / "history.png").stat().st_size > 0
    block = (folder / "best.yml").read_text()
    assert block.startswith("# tuned: 3 trials (") and "of 200 steps" in block
    config = yaml.safe_load("default: &shared {learning_rate: 0.001}\n" + block)["Pendulum-v1"]
    expected = {name: value for name, value in best_settings(study).items() if value is not None}
    assert config == {"learning_rate": 0.001, "n_timesteps": 20000, **expected}  # Pendulum's own 20 000 steps kept


def test_tune_refuses_to_resume_a_study_with_another_budget(tmp_path):
    task = tuning_task("ersac", "Pendulum-v1", n_trials=2, n_timesteps=200, n_evaluations=2)
    study = optuna.create_study(
        storage=open_storage(str(tmp_path / "optuna.log")), study_name=task.study_name, direction="maximize"
    )
    study.set_user_attr(TASK_ATTRIBUTE, dataclasses.asdict(dataclasses.replace(task, n_startup_trials=10)))
    with pytest.raises(ValueError, match="give the same budget to resume it"):
        tune([task], tmp_path, workers=1, log_folder=str(tmp_path / "logs"))
    with pytest.raises(ValueError, match="at least one worker process"):
        tune([task], tmp_path, workers=0)


@pytest.mark.slow
def test_tune_keeps_every_worker_busy_across_tasks_and_stops_a_failing_one(tmp_path):
    budget = dict(n_evaluations=2, eval_episodes=1, eval_envs=1, n_startup_trials=1)
    tasks = [
        tuning_task("ersac", "Pendulum-v1", n_trials=3, n_timesteps=200, **budget),
        tuning_task("ersac", "MountainCarContinuous-v0", n_trials=1, n_timesteps=200, **budget),
        tuning_task("ersac", "NoSuchEnv-v0", n_trials=2, n_timesteps=200, **budget),
    ]
    assert tune(tasks, tmp_path, workers=2, log_folder=str(tmp_path / "logs")) == 1  # the task of no env
    storage = open_storage(str(tmp_path / "optuna.log"))
    finished = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    for task, expected in zip(tasks, (3, 1, 0)):
        study = optuna.load_study(study_name=task.study_name, storage=storage)
        assert len(study.get_trials(states=finished)) == expected
    bad = optuna.load_study(study_name=tasks[2].study_name, storage=storage)
    assert len(bad.user_attrs[WORKER_SEEDS]) == 1  # no second worker after the first failed


def test_tuning_task_budgets():
    assert tuning_task("ersac", "Hopper-v5").n_timesteps == 50_000
    assert tuning_task("ersac", "InvertedPendulum-v5").n_timesteps == 10_000
    with pytest.raises(ValueError, match="at least one trial"):
        tuning_task("ersac", "Hopper-v5", n_trials=0)
    assert main(["tuning-report", "--tuning-dir", "/nonexistent-tuning-dir"]) == 2


def test_the_yaml_block_says_when_trials_tie_at_the_best_value():
    task = tuning_task("ersac", "InvertedPendulum-v5", n_trials=3)
    study = optuna.create_study(direction="maximize")
    study.set_user_attr(TASK_ATTRIBUTE, dataclasses.asdict(task))
    for eta, value in ((0.5, 1000.0), (1.0, 1000.0), (1.5, 300.0)):
        study.add_trial(
            optuna.trial.create_trial(
                params={"eta": eta}, distributions={"eta": optuna.distributions.FloatDistribution(0, 2)}, value=value
            )
        )
    block = yaml_block(study)
    assert block.splitlines()[0].endswith("best 1000.0 (trial 0; 2 trials tie, optuna keeps the first)")
    # the packaged block's own 20 000 steps stay; the tuned eta replaces the shared one
    assert yaml.safe_load("default: &shared {}\n" + block)["InvertedPendulum-v5"] == {"n_timesteps": 20000, "eta": 0.5}


def test_the_report_leaves_out_a_study_with_no_trial_yet(tmp_path):
    storage = open_storage(str(tmp_path / JOURNAL))
    reached = optuna.create_study(study_name="reached", storage=storage, direction="maximize")
    reached.ask()  # a trial still running: the table shows it
    optuna.create_study(study_name="not_reached", storage=storage, direction="maximize")
    written = write_tuning_report(tmp_path)
    assert [path.relative_to(tmp_path).as_posix() for path in written] == ["reached/trials.csv", "reached/trials.md"]
    assert not (tmp_path / "not_reached").exists()


def test_the_report_of_the_same_trials_is_the_same_bytes_in_every_process(tmp_path):
    # optuna orders parameters from a set, so without a fixed order those of equal importance (here the six that
    # never change) would swap places with the process's string hashing and importance.png would change
    storage = open_storage(str(tmp_path / JOURNAL))
    study = optuna.create_study(study_name="same", storage=storage, direction="maximize")
    distribution = optuna.distributions.FloatDistribution(0, 2)
    unused = {f"knob_{letter}": 1.0 for letter in "abcdef"}
    for eta in (0.1, 0.5, 0.9, 1.3, 1.7):
        study.add_trial(
            optuna.trial.create_trial(
                params={"eta": eta, **unused},
                distributions={name: distribution for name in ("eta", *unused)},
                value=-abs(eta - 0.5),
            )
        )
    reports = []
    for hash_seed in ("1", "2", "3"):
        out = tmp_path / f"report_{hash_seed}"
        command = [sys.executable, "-m", "sb3_ersac.study", "tuning-report", "--tuning-dir", str(tmp_path)]
        subprocess.run([*command, "--out", str(out)], check=True, env={**os.environ, "PYTHONHASHSEED": hash_seed})
        reports.append({name: (out / "same" / name).read_bytes() for name in ("importance.png", "importance.csv")})
    assert reports[0] == reports[1] == reports[2]
    assert reports[0]["importance.csv"].decode().splitlines()[1].startswith("eta,")


def test_every_tuned_block_of_ersac_yml_is_its_committed_studys_best_trial():
    from sb3_ersac.zoo import hyperparams_path

    config = hyperparams_path("ersac").read_text()
    tuning = Path(__file__).resolve().parents[1] / "docs" / "results" / "tuning"
    blocks = [line for line in config.splitlines() if line.startswith("# tuned:")]
    assert blocks, "ersac.yml has no tuned block"
    storage = open_storage(str(tuning / "optuna.log"))
    for comment in blocks:
        name = comment.split(", study ")[1].split(";")[0]
        best = (tuning / name / "best.yml").read_text()
        assert best in config  # the comment and the block, as tuning-report wrote them
        assert best == yaml_block(optuna.load_study(study_name=name, storage=storage))  # and as the study says now
