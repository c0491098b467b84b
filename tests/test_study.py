"""The study runner and its report on a tiny real study (Pendulum-v1, a few hundred steps, rl-zoo3 on a local Ray).

The driver on a Ray cluster, and its faults, are tested in test_study_ray.py."""

import csv
import json
import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

pytest.importorskip("rl_zoo3")
pytest.importorskip("ray")

import sb3_ersac
from sb3_ersac import ERSAC
from sb3_ersac.common.callbacks import read_csv_log
from sb3_ersac.study.__main__ import main
from sb3_ersac.study.report import write_report
from sb3_ersac.study.runner import (
    LOCK_NAME,
    StudyLock,
    check_same_settings,
    mean_reward_scale,
    parse_seeds,
    parse_variant,
    plan,
    run_study,
    train_command,
)
from sb3_ersac.study.wrappers import ScaleReward

TINY = {"n_timesteps": 400, "eval_freq": 200, "eval_episodes": 2, "bias_freq": 200}
PARAMS = ["learning_starts:100", "buffer_size:2000"]


def test_plan_is_seed_major_and_complete():
    specs = plan(["sac-rscale", "sac", "ersac-eta0.5", "ersac-eta1"], ["Pendulum-v1"], [0, 1], **TINY)
    labels = [spec.label for spec in specs]
    # the control brings its ERSAC run first; eta 0.5 is Pendulum's default, so the ersac run is that point
    assert labels == [
        "ersac Pendulum-v1 seed 0",
        "sac-rscale Pendulum-v1 seed 0",
        "sac Pendulum-v1 seed 0",
        "ersac-eta1 Pendulum-v1 seed 0",
        "ersac Pendulum-v1 seed 1",
        "sac-rscale Pendulum-v1 seed 1",
        "sac Pendulum-v1 seed 1",
        "ersac-eta1 Pendulum-v1 seed 1",
    ]
    assert specs[3].eta == 1.0 and specs[0].eta == 0.5 and specs[2].eta is None
    defaults = plan(["ersac", "td3"], ["InvertedPendulum-v5", "Hopper-v5"], [0])
    budgets = [(spec.n_timesteps, spec.eval_freq, spec.bias_freq) for spec in defaults]
    assert budgets == [(20000, 100, 2000)] * 2 + [(100000, 1000, 10000)] * 2


def test_bad_grid_input_is_refused():
    with pytest.raises(ValueError, match="Unknown variant 'ppo'"):
        parse_variant("ppo")
    with pytest.raises(ValueError, match="Unknown variant 'ersac-etax'"):
        plan(["ersac-etax"], ["Pendulum-v1"], [0])
    assert parse_seeds(["0-2", "7"]) == [0, 1, 2, 7]
    assert parse_seeds(["3-3", " 5 "]) == [3, 5]
    with pytest.raises(ValueError, match=r"eval_envs must be between 1 and eval_episodes \(2\), got 3"):
        plan(["sac"], ["Pendulum-v1"], [0], **TINY, eval_envs=3)


def test_scale_reward_leaves_the_monitored_return_unscaled():
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0, wrapper_class=ScaleReward, wrapper_kwargs={"scale": 2.5})
    env.reset()
    total = 0.0
    for _ in range(200):
        _, reward, done, info = env.step(np.zeros((1, 1), dtype=np.float32))
        total += float(reward[0])
    assert done[0]
    assert info[0]["episode"]["r"] == pytest.approx(total / 2.5, rel=1e-5)
    with pytest.raises(ValueError, match="positive finite number"):
        ScaleReward(env.envs[0], scale=0.0)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    study = tmp_path_factory.mktemp("study")
    specs = plan(["ersac", "sac-rscale", "td3"], ["Pendulum-v1"], [0], **TINY)
    # the default engine: a local Ray of 2 CPUs; models kept, for the test that loads them
    assert run_study(specs, study, workers=2, extra_params=PARAMS, models=True) == []
    return study, specs


def test_runs_finish_with_their_record(tiny_study):
    study, specs = tiny_study
    infos = {spec.variant: json.loads((spec.folder(study) / "run.json").read_text()) for spec in specs}
    ersac, control = infos["ersac"], infos["sac-rscale"]
    assert ersac["reward_scale"] == pytest.approx(mean_reward_scale(specs[0].folder(study) / "progress.csv"))
    assert ersac["reward_scale"] > 1.0  # r^e = r + 0.5 r^p on Pendulum's negative rewards
    assert control["control_scale"] == ersac["reward_scale"]
    assert f"'scale': {ersac['reward_scale']!r}" in " ".join(control["command"])
    # the control's Q bias is measured against the return of the reward its critic learns, c r
    assert f"'reward_scale': {ersac['reward_scale']!r}" in " ".join(control["command"])
    factors = read_csv_log(specs[1].folder(study) / "progress.csv", ("bias/reward_factor",))
    assert [float(row["bias/reward_factor"]) for row in factors] == pytest.approx([ersac["reward_scale"]] * 2)
    for info in infos.values():
        assert info["versions"]["stable-baselines3"] and info["versions"]["torch"] and "cores" in info["machine"]
        # the children train with the sb3_ersac the tests import, and the record names it
        assert Path(info["code"]["root"]) == Path(sb3_ersac.__file__).resolve().parents[1]
        assert info["code"]["commit"] is None or len(info["code"]["commit"]) == 40
        with np.load(next(study.glob(f"runs/{info['variant']}/Pendulum-v1/seed0/*/Pendulum-v1_1/evaluations.npz"))) as data:
            assert list(data["timesteps"]) == [200, 400]
            assert info["best_mean_reward"] == pytest.approx(data["results"].mean(axis=1).max())


def test_a_control_run_starts_as_soon_as_its_ersac_run_has_finished(tmp_path, capsys):
    """On one CPU the grid's order is ERSAC, its control, TD3: the control, ready once ERSAC has finished,
    starts before TD3, which was ready all along, so a study stopped early has whole pairs."""
    specs = plan(["ersac", "sac-rscale", "td3"], ["Pendulum-v1"], [0], **TINY)
    assert run_study(specs, tmp_path, workers=1, extra_params=PARAMS) == []
    lines = [line for line in capsys.readouterr().out.splitlines() if ": final reward " in line]
    assert [line.split("] ")[1].split(":")[0] for line in lines] == [spec.label for spec in specs]
    assert [line.split("; ")[1].split(" left")[0] for line in lines] == ["1 running, 1", "1 running, 0", "0 running, 0"]
    infos = [json.loads((spec.folder(tmp_path) / "run.json").read_text()) for spec in specs]
    assert infos[1]["control_scale"] == infos[0]["reward_scale"] > 1.0


def test_finished_runs_are_skipped(tiny_study, capsys):
    study, specs = tiny_study
    stamps = [(spec.folder(study) / "run.json").stat().st_mtime_ns for spec in specs]
    assert run_study(specs, study, workers=2, extra_params=PARAMS) == []
    assert "3 already finished, 0 to train" in capsys.readouterr().out
    assert [(spec.folder(study) / "run.json").stat().st_mtime_ns for spec in specs] == stamps


def test_status_lists_what_is_missing(tiny_study, capsys):
    study, _ = tiny_study
    grid = ["--algos", "td3", "--envs", "Pendulum-v1", "-n", "400", "--eval-freq", "200", "--eval-episodes", "2"]
    grid += ["--bias-freq", "200", "--study-dir", str(study)]
    assert main(["status", *grid, "--seeds", "0"]) == 0
    assert capsys.readouterr().out.strip().endswith("1 of 1 runs finished in " + str(study) + "; nothing is missing.")
    assert main(["status", *grid, "--seeds", "0-1"]) == 0
    out = capsys.readouterr().out
    assert "1 of 2 runs finished" in out and "td3 Pendulum-v1 seed 1 (400 steps)" in out and "Pendulum-v1 seed 0" not in out


def test_finished_runs_with_other_settings_are_refused(tiny_study):
    study, _ = tiny_study
    other = plan(["td3"], ["Pendulum-v1"], [0], **{**TINY, "eval_freq": 100})
    with pytest.raises(ValueError, match=r"trained with eval_freq=200 \(asked: 100\)"):
        run_study(other, study, workers=1, extra_params=PARAMS)


def test_finished_runs_with_other_params_are_refused(tiny_study):
    """Defect: a resume with other --params silently reused the runs trained with the old ones."""
    study, specs = tiny_study
    td3 = [spec for spec in specs if spec.variant == "td3"]
    asked = ["learning_starts:1", "buffer_size:2000"]
    with pytest.raises(ValueError, match=r"--params learning_starts:100 buffer_size:2000 \(asked: learning_starts:1 "):
        run_study(td3, study, workers=1, extra_params=asked)
    with pytest.raises(ValueError, match=r"\(asked: \(none\)\)"):
        run_study(td3, study, workers=1, extra_params=[])


def test_finished_runs_with_other_eval_envs_are_kept_with_a_note(tiny_study, tmp_path, capsys):
    """The evaluation's envs do not train the run (next test), so a finished run is kept, and said so."""
    study, specs = tiny_study
    td3 = plan(["td3"], ["Pendulum-v1"], [0], **TINY, eval_envs=2)
    assert run_study(td3, study, workers=1, extra_params=PARAMS) == []
    out = capsys.readouterr().out
    assert "note: td3 Pendulum-v1 seed 0 was evaluated on 1 env(s), not 2; kept" in out and "0 to train" in out
    # a run.json from before eval_envs was recorded was evaluated on one env
    old = tmp_path / "old"
    shutil.copytree(td3[0].folder(study), td3[0].folder(old))
    record = td3[0].folder(old) / "run.json"
    info = json.loads(record.read_text())
    del info["eval_envs"]
    record.write_text(json.dumps(info))
    assert check_same_settings(td3[0], old, PARAMS) == check_same_settings(td3[0], study, PARAMS)
    assert check_same_settings(specs[2], old, PARAMS) is None


def test_evaluating_on_more_envs_trains_the_same_model(tiny_study, tmp_path):
    """The evaluation's envs change which episodes are evaluated, never what ERSAC learns: its act-time
    retrieval only reads the memory."""
    study, specs = tiny_study
    batched = plan(["ersac"], ["Pendulum-v1"], [0], **TINY, eval_envs=2)
    assert run_study(batched, tmp_path, workers=1, extra_params=PARAMS, models=True) == []
    info = json.loads((batched[0].folder(tmp_path) / "run.json").read_text())
    assert info["eval_envs"] == 2 and info["command"][info["command"].index("--n-eval-envs") + 1] == "2"
    models = [
        next(spec.folder(where).glob("ersac/Pendulum-v1_1/Pendulum-v1.zip"))
        for spec, where in ((specs[0], study), (batched[0], tmp_path))
    ]
    one, two = (ERSAC.load(model, device="cpu").policy.state_dict() for model in models)
    assert one.keys() == two.keys() and all(th.equal(one[name], two[name]) for name in one)
    for spec, where in ((specs[0], study), (batched[0], tmp_path)):
        with np.load(next(spec.folder(where).glob("*/Pendulum-v1_1/evaluations.npz"))) as data:
            assert data["results"].shape == (2, 2)


def test_report_of_a_tiny_real_study(tiny_study, tmp_path):
    study, specs = tiny_study
    written = {path.name for path in write_report(study, tmp_path)}
    assert {"table.md", "table.csv", "table_final.md", "curves.png", "curves.csv", "runs.csv", "summary.md"} <= written
    with open(tmp_path / "runs.csv") as runs_file, open(tmp_path / "table.csv") as table_file:
        runs, cells = list(csv.DictReader(runs_file)), list(csv.DictReader(table_file))
    assert [row["eval_envs"] for row in runs] == ["1"] * 3
    # one seed a cell: each run's final performance is its cell's mean
    finals = {(row["env"], row["variant"]): float(row["final_mean"]) for row in cells}
    assert all(float(row["final"]) == pytest.approx(finals[row["env"], row["variant"]]) for row in runs)
    assert {"qbias.png", "qbias.csv", "qbias_final.md", "qbias_final_task.md", "table_curve_mean.md"} <= written
    # today's callback: every variant's bias in its critic's units, REDQ-normalised, and in the task's units
    final_bias = (tmp_path / "qbias_final.md").read_text()
    # the seeds in each column's heading, the step in a column of its own
    assert final_bias.count("(n=1)") == 3 and "| Pendulum-v1 | 400 |" in final_bias, final_bias
    table = (tmp_path / "table.md").read_text()
    heading, _, row = table.splitlines()[:3]
    best_cells = dict(
        zip(*([cell.strip() for cell in line.strip().strip("|").split("|")] for line in (heading, row)), strict=True)
    )
    assert best_cells["Task"] == "Pendulum-v1" and best_cells["steps"] == "400", table
    for spec in specs:
        with np.load(next(spec.folder(study).glob("*/Pendulum-v1_1/evaluations.npz"))) as data:
            best = data["results"].mean(axis=1).max()
        cell = best_cells[f"{spec.variant} (n=1)"]
        assert "±" not in cell and float(cell) == pytest.approx(best, abs=0.5), table  # one seed: no spread


def test_an_empty_or_reversed_seed_range_is_an_error(tmp_path, capsys):
    """`--seeds 3-1` names no seed: an error with a nonzero exit, not an empty grid reported as complete."""
    with pytest.raises(ValueError, match=r"^--seeds 3-1 is an empty range: put the lower seed first, as in 1-3\.$"):
        parse_seeds(["3-1"])
    for bad in ("0-4-5", "-1", "a"):
        refusal = rf"^--seeds takes seeds \(integers from 0\) and ranges such as 0-4, got '{bad}'\.$"
        with pytest.raises(ValueError, match=refusal):
            parse_seeds([bad])
    with pytest.raises(ValueError, match=r"^--seeds names no seed"):
        parse_seeds([])
    grid = ["--algos", "sac", "--envs", "Pendulum-v1", "--seeds", "3-1", "--study-dir", str(tmp_path)]
    for command in (["run", *grid], ["status", *grid], ["report", "--seeds", "3-1", "--study-dir", str(tmp_path)]):
        with pytest.raises(SystemExit) as stopped:
            main(command)
        assert stopped.value.code == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert last.endswith("error: --seeds 3-1 is an empty range: put the lower seed first, as in 1-3."), last
    assert not list(tmp_path.iterdir())


def test_workers_are_a_positive_count_of_a_local_ray(tmp_path, capsys):
    grid = ["run", "--algos", "sac", "--envs", "Pendulum-v1", "--seeds", "0", "--study-dir", str(tmp_path)]
    for extra, refusal in (
        (["--workers", "0"], "--workers takes the number of CPUs of the local Ray, at least 1, got 0."),
        (["--workers", "2", "--address", "auto"], "--workers sets the CPUs of a local Ray; a cluster's are its nodes'"),
    ):
        with pytest.raises(SystemExit) as stopped:
            main([*grid, *extra])
        assert stopped.value.code == 2
        assert refusal in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def _lock_file(study: Path, **holder) -> None:
    study.mkdir(parents=True, exist_ok=True)
    (study / LOCK_NAME).write_text(json.dumps(holder))


def test_a_study_held_by_a_live_driver_is_refused(tmp_path):
    # this test's parent process stands for a driver that runs on this host
    _lock_file(tmp_path, host=socket.gethostname(), pid=os.getppid(), since="2026-01-01T00:00:00+00:00")
    with pytest.raises(RuntimeError) as refused:
        StudyLock(tmp_path).__enter__()
    assert str(refused.value) == (
        f"Another driver (pid {os.getppid()} on this host, since 2026-01-01T00:00:00+00:00) is running the study in"
        f" {tmp_path}: wait for it or stop it, or use another --study-dir."
    )
    # on another host the pid cannot be checked from here: refused, with what to do if that driver is gone
    _lock_file(tmp_path, host="node-7", pid=12, since="2026-01-01T00:00:00+00:00")
    lock = re.escape(str(tmp_path / LOCK_NAME))
    refusal = rf"^Another driver \(pid 12 on host node-7, .* if no driver runs on node-7 any more, delete {lock}\.$"
    with pytest.raises(RuntimeError, match=refusal):
        StudyLock(tmp_path).__enter__()
    assert json.loads((tmp_path / LOCK_NAME).read_text())["host"] == "node-7"  # left as it was


def test_the_lock_of_a_dead_driver_on_this_host_is_taken_over(tmp_path, capsys):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _lock_file(tmp_path, host=socket.gethostname(), pid=dead.pid, since="2026-01-01T00:00:00+00:00")
    with StudyLock(tmp_path):
        holder = json.loads((tmp_path / LOCK_NAME).read_text())
        assert (holder["host"], holder["pid"]) == (socket.gethostname(), os.getpid())
        with pytest.raises(RuntimeError, match=rf"^Another driver \(pid {os.getpid()} on this host"):
            StudyLock(tmp_path).__enter__()
    assert f"its driver, pid {dead.pid} on this host, no longer runs" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []  # released, and nothing set aside is left
    # a live pid that is not the process which took the lock (the pid was reused after the driver died)
    _lock_file(tmp_path, host=socket.gethostname(), pid=os.getppid(), pid_start="0", since="2026-01-01T00:00:00+00:00")
    with StudyLock(tmp_path):
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_the_reward_only_variant_trains_ersac_without_the_past_state_block(tmp_path):
    (spec,) = plan(["ersac-reward-only"], ["Pendulum-v1"], [0], **TINY)
    assert spec.algo == "ersac" and spec.eta == 0.5  # the task's eta: only the past-state block goes
    command = train_command(spec, tmp_path, PARAMS, None)
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    model = ERSAC.load(tmp_path / "ersac" / "Pendulum-v1_1" / "Pendulum-v1.zip")
    assert model.use_past_state is False and model.eta == 0.5
    assert model.policy.observation_space.shape == model.observation_space.shape == (3,)
