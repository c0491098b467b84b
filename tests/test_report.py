"""sb3_ersac.study.report on a tiny study written by hand in the runner's layout."""

import csv
import itertools
import json

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from sb3_ersac.study import report

ENVS = ("Pendulum-v1", "MountainCarContinuous-v0")
TIMESTEPS = np.array([500, 1000, 1500, 2000])
BIAS_HEADER = ["time/total_timesteps", "rollout/ep_rew_mean", "bias/mean", "bias/normalized", "bias/q_mean"]
BIAS_HEADER += ["bias/mc_return_mean"]
CRITIC_BIAS_HEADER = ["bias/mean", "bias/redq_normalized", "bias/redq_normalized_std", "bias/task_units_mean"]
CRITIC_BIAS_HEADER += ["bias/reward_factor"]


def write_run(
    root, variant, algo, env, seed, results, eta=None, bias=None, finished=True, critic_bias=None, timesteps=TIMESTEPS
):
    """One run dir; ``bias``: values of bias/mean at TIMESTEPS (rows in between have empty bias cells), as an
    older callback logged them, against the task's return only; None for a progress.csv without bias columns.
    ``critic_bias``: rows ``(mean, redq, redq_std, task_units, factor)`` per measurement as the callback logs them."""
    run_dir = root / "runs" / variant / env / f"seed{seed}"
    eval_dir = run_dir / algo / f"{env}_1"
    eval_dir.mkdir(parents=True)
    np.savez(eval_dir / "evaluations.npz", timesteps=timesteps[: len(results)], results=results)
    with open(run_dir / "progress.csv", "w", newline="") as file:
        writer = csv.writer(file)
        if critic_bias is not None:
            writer.writerow(["time/total_timesteps", *CRITIC_BIAS_HEADER])
            writer.writerows([[step, *values] for step, values in zip(TIMESTEPS, critic_bias)])
        elif bias is None:
            writer.writerow(["time/total_timesteps", "rollout/ep_rew_mean"])
            writer.writerows([[step, -1.0] for step in TIMESTEPS])
        else:
            writer.writerow(BIAS_HEADER)
            for step, value in zip(TIMESTEPS, bias):
                writer.writerow([step - 250, -1.0, "", "", "", ""])
                writer.writerow([step, -1.0, value, value / 10, value - 5, -5.0])
    if finished:
        info = dict(variant=variant, algo=algo, env=env, seed=seed, n_timesteps=2000, eval_freq=500)
        info |= dict(eval_episodes=results.shape[1], eta=eta, reward_scale=None, wall_s=1.0, finished="2025-01-01T00:00:00")
        (run_dir / "run.json").write_text(json.dumps(info))
    return run_dir


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """Scores kept per (env, variant, seed) for the direct numpy checks."""
    root = tmp_path_factory.mktemp("study")
    rng = np.random.default_rng(0)
    results = {}
    plan = [("ersac", "ersac", 0.1, (0, 1, 2)), ("sac-rscale", "sac", None, (0, 1)), ("ersac-eta0.25", "ersac", 0.25, (0, 1))]
    for env in ENVS:
        for variant, algo, eta, seeds in plan:
            if variant == "ersac-eta0.25" and env != "Pendulum-v1":
                continue  # an env without ablation: absent from eta_ablation.csv
            for seed in seeds:
                rewards = rng.normal(-100.0 * (seed + 1), 10.0, size=(4, 3))
                bias = None if variant == "sac-rscale" else rng.normal(0, 3, size=4)
                write_run(root, variant, algo, env, seed, rewards, eta=eta, bias=bias)
                results[env, variant, seed] = rewards
    # Interrupted: no run.json. Its huge rewards would show in every number if it were read.
    write_run(root, "ersac", "ersac", "Pendulum-v1", 3, np.full((4, 3), 1e6), eta=0.1, bias=np.full(4, 1e6), finished=False)
    out = root / "results"
    written = report.write_report(root, out, bootstrap_samples=200)
    return root, out, written, results


EXPECTED_CELLS = [(env, variant) for env in sorted(ENVS) for variant in ("ersac", "sac-rscale")]


def read_csv(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def final_of(results, timesteps=TIMESTEPS, n_timesteps=2000):
    """Final performance by hand: the mean evaluation reward over the evaluations after 90% of training."""
    return results.mean(axis=1)[timesteps[: len(results)] > 0.9 * n_timesteps].mean()


def best(rewards):
    return rewards.mean(axis=1).max()


def test_every_expected_file_is_written(study):
    _, out, written, _ = study
    expected = {
        "table.md",
        "table.csv",
        "curves.csv",
        "curves.png",
        "qbias.csv",
        "qbias.png",
        "qbias_final.md",
        "qbias_final_task.md",
        "statistics.md",
        "eta_ablation.csv",
        "eta_ablation.png",
        "eta_ablation.md",
        "eta_ablation_best.md",
        "eta_ablation_curve_mean.md",
        "runs.csv",
        "summary.md",
        "table_curve_mean.md",
        "table_final.md",
    }
    # no paper task among ENVS: no aggregates (see test_statistics_of_a_study_on_paper_tasks)
    assert sorted(path.name for path in written) == sorted(expected)
    assert sorted(path.name for path in out.iterdir()) == sorted(expected)
    assert all(path.stat().st_size > 0 for path in written)


def test_final_performance_covers_the_same_steps_whatever_the_evaluation_frequency(tmp_path):
    """Two runs of 2000 steps, one evaluated every 100 steps and one every 500, rewards rising with the step: both
    finals average the evaluations after step 1800 (the last 10% of training), not their last 10 evaluations."""
    often, rarely = np.arange(100, 2001, 100), TIMESTEPS
    write_run(tmp_path, "ersac", "ersac", "Pendulum-v1", 0, np.repeat(often[:, None], 2, 1).astype(float), timesteps=often)
    write_run(tmp_path, "sac", "sac", "Pendulum-v1", 0, np.repeat(rarely[:, None], 2, 1).astype(float), timesteps=rarely)
    finals = {run.variant: run.final for run in report.load_study(tmp_path)}
    assert finals == {"ersac": pytest.approx((1900 + 2000) / 2), "sac": pytest.approx(2000.0)}
    assert finals["ersac"] != often[-10:].mean()  # the count rule would reach back to step 1100


def test_load_study_ignores_the_run_without_run_json(study):
    root, _, _, results = study
    runs = report.load_study(root)
    assert sorted((run.env, run.variant, run.seed) for run in runs) == sorted(results)
    assert not any(run.path.name == "seed3" for run in runs)


def cell(mean: float, std: float) -> str:
    """A table cell as the report writes it: one decimal, none from a std of 10 up."""
    decimals = 0 if std >= 10 else 1
    return f"{mean:.{decimals}f} ± {std:.{decimals}f}"


def test_table_numbers_equal_numpy_on_the_npz_files(study):
    _, out, _, results = study
    rows = read_csv(out / "table.csv")
    # Main variants only (ersac, sac-rscale), in MAIN_VARIANTS order; the eta ablation is not a column.
    assert [(row["env"], row["variant"]) for row in rows] == EXPECTED_CELLS
    table = (out / "table.md").read_text()
    final = (out / "table_final.md").read_text()
    for row in rows:
        seeds = [int(seed) for seed in row["seeds"].split()]
        scores = np.array([best(results[row["env"], row["variant"], seed]) for seed in seeds])
        assert seeds == ([0, 1, 2] if row["variant"] == "ersac" else [0, 1])
        assert int(row["n_seeds"]) == len(seeds) and row["n_timesteps"] == "2000"
        np.testing.assert_allclose([float(value) for value in row["values"].split()], scores)
        np.testing.assert_allclose([float(row["mean"]), float(row["std"])], [scores.mean(), scores.std(ddof=1)])
        curve_means = np.array([results[row["env"], row["variant"], seed].mean() for seed in seeds])
        np.testing.assert_allclose(
            [float(row["curve_mean"]), float(row["curve_std"])], [curve_means.mean(), curve_means.std(ddof=1)]
        )
        assert f" {cell(scores.mean(), scores.std(ddof=1))} |" in table
        # final performance: the mean over the last 10 evaluations of each run, then over seeds
        finals = np.array([final_of(results[row["env"], row["variant"], seed]) for seed in seeds])
        np.testing.assert_allclose([float(row["final_mean"]), float(row["final_std"])], [finals.mean(), finals.std(ddof=1)])
        assert f" {cell(finals.mean(), finals.std(ddof=1))} |" in final
    # the seeds in the heading, the steps in their own column, not in every cell
    assert table.splitlines()[0] == "| Task | steps | ersac (n=3) | sac-rscale (n=2) |"
    assert all(line.split(" | ")[1] == "2k" for line in final.splitlines()[2:])


def test_format_table_marks_missing_cells_and_step_ranges():
    rows = [{"env": "A-v0", "variant": "ersac", "n_seeds": 1, "n_timesteps": "20000-1000000", "mean": -1.25, "std": 0.0}]
    last_line = report.format_table(rows, ["ersac", "sac"]).strip().splitlines()[-1]
    assert last_line == "| A-v0 | 20k-1M | -1.2 | – |"  # no spread claimed from one seed


def test_a_cell_has_the_decimals_its_spread_supports():
    def row(env, mean, std):
        return {"env": env, "variant": "sac", "n_seeds": 5, "n_timesteps": "1000", "mean": mean, "std": std}

    rows = [row("A-v0", 2372.46, 1665.54), row("B-v0", 980.04, 40.6), row("C-v0", -35.44, 1.23), row("D-v0", 1000.0, 0.0)]
    rows += [row("E-v0", -34.23, 0.91), row("F-v0", 88.8, 9.96)]
    cells = [line.strip("| ").split(" | ")[2] for line in report.format_table(rows, ["sac"]).splitlines()[2:]]
    assert cells == ["2372 ± 1666", "980 ± 41", "-35.4 ± 1.2", "1000 ± 0", "-34.2 ± 0.9", "88.8 ± 10.0"]


def test_a_cell_with_another_number_of_seeds_than_its_column_says_its_own():
    def row(env, n_seeds):
        return {"env": env, "variant": "emac", "n_seeds": n_seeds, "n_timesteps": "1000", "mean": 1.0, "std": 0.5}

    lines = report.format_table([row("A-v0", 3), row("B-v0", 5), row("C-v0", 3)], ["emac"]).splitlines()
    assert lines[0] == "| Task | steps | emac (n=3) |"
    assert lines[2:] == ["| A-v0 | 1k | 1.0 ± 0.5 |", "| B-v0 | 1k | 1.0 ± 0.5 (n=5) |", "| C-v0 | 1k | 1.0 ± 0.5 |"]


def test_curves_are_mean_and_std_over_seeds(study):
    _, out, _, results = study
    for env in ENVS:
        rows = [row for row in read_csv(out / "curves.csv") if row["variant"] == "ersac" and row["env"] == env]
        curves = np.stack([results[env, "ersac", seed].mean(axis=1) for seed in (0, 1, 2)])
        assert [int(row["timestep"]) for row in rows] == TIMESTEPS.tolist()
        np.testing.assert_allclose([float(row["mean"]) for row in rows], curves.mean(axis=0))
        np.testing.assert_allclose([float(row["std"]) for row in rows], curves.std(axis=0, ddof=1))
        assert {row["n_seeds"] for row in rows} == {"3"}
        # The 95% bootstrap band of the mean of 3 seeds is their range: the resample that draws the lowest (or
        # highest) seed three times has probability 1/27, more than the 2.5% in each tail.
        np.testing.assert_allclose([float(row["ci_low"]) for row in rows], curves.min(axis=0))
        np.testing.assert_allclose([float(row["ci_high"]) for row in rows], curves.max(axis=0))


def test_the_bootstrap_band_of_many_seeds_is_near_the_normal_interval_of_the_mean():
    values = np.random.default_rng(3).normal(0.0, 1.0, size=(400, 2))
    low, high = report.bootstrap_band(values, reps=4000, seed=1)
    half_width = 1.96 * values.std(axis=0, ddof=1) / np.sqrt(len(values))
    np.testing.assert_allclose(low, values.mean(axis=0) - half_width, atol=0.1 * half_width.max())
    np.testing.assert_allclose(high, values.mean(axis=0) + half_width, atol=0.1 * half_width.max())
    assert report.bootstrap_band(values[:1])[0].tolist() == values[0].tolist()  # one seed: the curve itself


def test_qbias_of_an_older_log_is_in_task_units_only(study):
    """The fixture's logs are of the older callback: an ERSAC critic (eta 0.1) was measured against the
    task's return, so only its task-units bias, q_mean / factor - mc_return_mean, can be read."""
    root, out, _, _ = study
    rows = read_csv(out / "qbias.csv")
    assert {(row["env"], row["variant"]) for row in rows} == {(env, "ersac") for env in ENVS}
    runs = {(run.env, run.variant, run.seed): run for run in report.load_study(root)}
    assert report.read_bias(runs["Pendulum-v1", "sac-rscale", 0]) is None
    logs = [report.read_bias(runs["Pendulum-v1", "ersac", seed]) for seed in (0, 1, 2)]
    assert logs[0].timesteps.tolist() == TIMESTEPS.tolist()  # the rows with empty bias cells are dropped
    assert all(log.critic is None and log.redq is None for log in logs)
    pendulum = [row for row in rows if row["env"] == "Pendulum-v1"]
    task_units = np.array([log.task_units for log in logs])
    # the fixture logs bias/mean b, q_mean b - 5 and mc_return_mean -5, and the run has no reward factor (1)
    progress = [read_csv(root / f"runs/ersac/Pendulum-v1/seed{seed}/progress.csv") for seed in (0, 1, 2)]
    biases = np.array([[float(row["bias/mean"]) for row in log if row["bias/mean"]] for log in progress])
    np.testing.assert_allclose(task_units, biases)
    np.testing.assert_allclose([float(row["task_units_mean"]) for row in pendulum], biases.mean(axis=0))
    np.testing.assert_allclose([float(row["task_units_std"]) for row in pendulum], biases.std(axis=0, ddof=1))
    assert {row["n_redq"] for row in pendulum} == {"0"}
    final = (out / "qbias_final_task.md").read_text().splitlines()
    last = biases[:, -1]
    assert final[0] == "| Task | at step | ersac (n=3) | sac-rscale |"
    assert f"| Pendulum-v1 | 2k | {last.mean():+.1f} ± {last.std(ddof=1):.1f} | – |" in final
    # nothing in the critic's units: an empty table
    assert (out / "qbias_final.md").read_text().splitlines()[2:] == []


def test_eta_ablation_uses_only_the_seeds_the_ablation_has(study):
    _, out, _, results = study
    rows = read_csv(out / "eta_ablation.csv")
    assert [(row["env"], float(row["eta"])) for row in rows] == [("Pendulum-v1", 0.1), ("Pendulum-v1", 0.25)]
    for row, variant in zip(rows, ("ersac", "ersac-eta0.25")):
        scores = [best(results["Pendulum-v1", variant, seed]) for seed in (0, 1)]  # not ersac's seed 2
        finals = [final_of(results["Pendulum-v1", variant, seed]) for seed in (0, 1)]
        curve_means = [results["Pendulum-v1", variant, seed].mean() for seed in (0, 1)]
        assert row["seeds"] == "0 1" and row["n_seeds"] == "2"
        np.testing.assert_allclose([float(row["mean"]), float(row["std"])], [np.mean(scores), np.std(scores, ddof=1)])
        np.testing.assert_allclose(
            [float(row["final_mean"]), float(row["final_std"])], [np.mean(finals), np.std(finals, ddof=1)]
        )
        np.testing.assert_allclose(
            [float(row["curve_mean"]), float(row["curve_std"])], [np.mean(curve_means), np.std(curve_means, ddof=1)]
        )
    # no SAC runs in this study: no SAC column
    table = (out / "eta_ablation.md").read_text().splitlines()
    assert table[0] == "| Task (seeds) | eta 0.1 | eta 0.25 |"
    cells = " | ".join(f"{float(row['final_mean']):.1f} ± {float(row['final_std']):.1f}" for row in rows)
    assert table[2] == f"| Pendulum-v1 (0-1) | {cells} |"
    best_table = (out / "eta_ablation_best.md").read_text().splitlines()
    assert (
        best_table[2]
        == "| Pendulum-v1 (0-1) | " + " | ".join(f"{float(row['mean']):.1f} ± {float(row['std']):.1f}" for row in rows) + " |"
    )
    curve_table = (out / "eta_ablation_curve_mean.md").read_text().splitlines()
    assert (
        curve_table[2]
        == "| Pendulum-v1 (0-1) | "
        + " | ".join(f"{float(row['curve_mean']):.1f} ± {float(row['curve_std']):.1f}" for row in rows)
        + " |"
    )


@pytest.fixture(scope="module")
def ablation_study(tmp_path_factory):
    """Pendulum with both ablations and SAC; MountainCar with ERSAC and SAC only (no ablation)."""
    root = tmp_path_factory.mktemp("ablation")
    rng = np.random.default_rng(1)
    results = {}
    plan = [("ersac", "ersac", 0.5, (0, 1, 2)), ("ersac-eta0", "ersac", 0.0, (0, 1)), ("ersac-eta0.25", "ersac", 0.25, (0, 1))]
    plan += [("ersac-reward-only", "ersac", 0.5, (0, 1, 2)), ("sac", "sac", None, (0, 1, 2, 3, 4))]
    for env in ENVS:
        for variant, algo, eta, seeds in plan:
            if env != "Pendulum-v1" and variant not in ("ersac", "sac"):
                continue
            for seed in seeds:
                rewards = rng.normal(-300.0 + 40 * seed + (variant == "sac") * 25, 10.0, size=(4, 3))
                write_run(root, variant, algo, env, seed, rewards, eta=eta)
                results[env, variant, seed] = rewards
    out = root / "results"
    written = report.write_report(root, out, bootstrap_samples=200)
    return out, written, results


def test_eta_ablation_reads_final_performance_against_sacs_line(ablation_study):
    out, written, results = ablation_study
    rows = read_csv(out / "eta_ablation.csv")
    assert [(row["env"], float(row["eta"]), row["seeds"]) for row in rows] == [
        ("Pendulum-v1", 0.0, "0 1"), ("Pendulum-v1", 0.25, "0 1"), ("Pendulum-v1", 0.5, "0 1"),
    ]  # fmt: skip
    sac_finals = np.array([final_of(results["Pendulum-v1", "sac", seed]) for seed in range(5)])
    (reference,) = read_csv(out / "ablation_sac_reference.csv")  # only the task with an ablation
    assert (reference["env"], reference["n_seeds"], reference["seeds"]) == ("Pendulum-v1", "5", "0 1 2 3 4")
    low, high = float(reference["final_ci_low"]), float(reference["final_ci_high"])
    assert float(reference["final_mean"]) == pytest.approx(sac_finals.mean())
    assert sac_finals.min() <= low < sac_finals.mean() < high <= sac_finals.max()
    table = (out / "eta_ablation.md").read_text().splitlines()
    assert table[0] == "| Task (seeds) | eta 0 | eta 0.25 | eta 0.5 | SAC, mean [95% CI] |"
    assert table[2].endswith(f" | {sac_finals.mean():.1f} [{low:.1f}, {high:.1f}] (n=5) |")
    # the best evaluation has no SAC column: the line is drawn for final performance and the curve mean
    assert "SAC" not in (out / "eta_ablation_best.md").read_text()
    assert out / "eta_ablation.png" in written


def test_component_ablation_puts_each_arm_on_the_shared_seeds_beside_sac(ablation_study):
    out, written, results = ablation_study
    rows = read_csv(out / "component_ablation.csv")
    arms = [("ERSAC", "ersac"), ("past state only (eta 0)", "ersac-eta0"), ("past reward only", "ersac-reward-only")]
    assert [(row["env"], row["arm"], row["variant"]) for row in rows] == [("Pendulum-v1", *arm) for arm in arms]
    for row, (_, variant) in zip(rows, arms):
        finals = [final_of(results["Pendulum-v1", variant, seed]) for seed in (0, 1)]  # eta 0 has seeds 0-1 only
        assert row["seeds"] == "0 1"
        np.testing.assert_allclose(
            [float(row["final_mean"]), float(row["final_std"])], [np.mean(finals), np.std(finals, ddof=1)]
        )
    table = (out / "component_ablation.md").read_text().splitlines()
    assert table[0] == "| Task (seeds) | ERSAC | past state only (eta 0) | past reward only | SAC, mean [95% CI] |"
    assert out / "component_ablation.png" in written


def test_each_ablation_point_is_tested_against_sac(ablation_study):
    from scipy import stats

    out, _, results = ablation_study
    rows = read_csv(out / "ablation_differences.csv")
    labels = ["eta 0", "eta 0.25", "eta 0.5", "past reward only"]  # past state only is the eta 0 point
    assert [(row["env"], row["x"], row["y"]) for row in rows] == [("Pendulum-v1", label, "sac") for label in labels]
    sac_finals = [final_of(results["Pendulum-v1", "sac", seed]) for seed in range(5)]
    reward_only = [final_of(results["Pendulum-v1", "ersac-reward-only", seed]) for seed in (0, 1)]
    last = rows[-1]
    assert (last["n_x"], last["n_y"]) == ("2", "5")
    assert float(last["difference"]) == pytest.approx(np.mean(reward_only) - np.mean(sac_finals))
    assert float(last["p_value"]) == pytest.approx(stats.ttest_ind(reward_only, sac_finals, equal_var=False).pvalue)
    summary = (out / "summary.md").read_text()
    assert "## Component ablation: final performance" in summary
    assert "## Ablations: each point minus SAC" in summary


def test_a_rerun_study_borrows_the_variants_it_lacks_from_its_baseline_study(tmp_path):
    new, old = tmp_path / "tuned", tmp_path / "study"
    rewards = {("ersac", "new"): -100.0, ("sac-rscale", "new"): -200.0, ("ersac", "old"): -900.0}
    rewards |= {("sac", "old"): -300.0, ("sac-rscale", "old"): -800.0}
    for (variant, study), value in rewards.items():
        for seed in (0, 1):
            algo = "ersac" if variant == "ersac" else "sac"
            write_run(new if study == "new" else old, variant, algo, "Pendulum-v1", seed, np.full((4, 3), value + seed))
    out = tmp_path / "results"
    report.write_report(new, out, bootstrap_samples=10, baseline_study=old)
    finals = {row["variant"]: float(row["final_mean"]) for row in read_csv(out / "table.csv")}
    # ERSAC and the control are the rerun's; SAC, which the rerun lacks, is the baseline study's
    assert finals == {"ersac": -99.5, "sac": -299.5, "sac-rscale": -199.5}
    assert f"The runs of sac are those of the study in `{old}`." in (out / "summary.md").read_text()


def test_a_study_without_finished_runs_writes_nothing(tmp_path):
    write_run(tmp_path, "sac", "sac", "Pendulum-v1", 0, np.zeros((2, 2)), finished=False)
    assert report.write_report(tmp_path, tmp_path / "results") == []
    assert list((tmp_path / "results").iterdir()) == []


def test_summary_leaves_out_tables_of_an_earlier_report(tmp_path):
    write_run(tmp_path, "sac", "sac", "Pendulum-v1", 0, np.zeros((2, 2)))
    out = tmp_path / "results"
    out.mkdir()
    (out / "eta_ablation.md").write_text("| stale |\n")
    (out / "eta_ablation_curve_mean.md").write_text("| stale |\n")
    (out / "qbias_final.md").write_text("| stale |\n")
    report.write_report(tmp_path, out, bootstrap_samples=10)
    assert "stale" not in (out / "summary.md").read_text()


def test_report_command_with_seeds_reports_only_those_seeds(study, tmp_path):
    from sb3_ersac.study.__main__ import main

    root, _, _, results = study
    assert main(["report", "--study-dir", str(root), "--out", str(tmp_path), "--seeds", "1-2"]) == 0
    rows = read_csv(tmp_path / "table.csv")
    assert {row["seeds"] for row in rows if row["variant"] == "ersac"} == {"1 2"}
    assert {row["seeds"] for row in rows if row["variant"] == "sac-rscale"} == {"1"}
    row = next(row for row in rows if row["env"] == "Pendulum-v1" and row["variant"] == "ersac")
    assert float(row["mean"]) == pytest.approx(np.mean([best(results["Pendulum-v1", "ersac", seed]) for seed in (1, 2)]))
    assert {int(row["seed"]) for row in read_csv(tmp_path / "runs.csv")} == {1, 2}


def test_matched_seeds_compares_each_task_on_the_seeds_every_variant_has(study, tmp_path):
    from sb3_ersac.study.__main__ import main

    root, _, _, results = study
    assert main(["report", "--study-dir", str(root), "--out", str(tmp_path), "--matched-seeds"]) == 0
    rows = read_csv(tmp_path / "table.csv")
    assert {row["seeds"] for row in rows} == {"0 1"}  # ersac's seed 2 has no sac-rscale run
    for row in rows:
        scores = [best(results[row["env"], row["variant"], seed]) for seed in (0, 1)]
        np.testing.assert_allclose([float(row["mean"]), float(row["std"])], [np.mean(scores), np.std(scores, ddof=1)])
    assert {int(row["seed"]) for row in read_csv(tmp_path / "runs.csv")} == {0, 1, 2}
    summary = (tmp_path / "summary.md").read_text()
    assert "Left out of the tables and figures" in summary
    assert "ersac MountainCarContinuous-v0 seed 2, ersac Pendulum-v1 seed 2." in summary


PAPER_ENVS = ("Hopper-v5", "Walker2d-v5")


@pytest.fixture(scope="module")
def paper_study(tmp_path_factory):
    """ERSAC, SAC and the control on two of the paper's tasks, logged by today's Q-bias callback; final
    performance kept per (env, variant, seed)."""
    root = tmp_path_factory.mktemp("paper_study")
    rng = np.random.default_rng(5)
    finals, biases = {}, {}
    seeds = {"ersac": (0, 1, 2, 3), "sac": (0, 1, 2), "sac-rscale": (0, 1, 2, 3)}
    for env in PAPER_ENVS:
        for variant, variant_seeds in seeds.items():
            for seed in variant_seeds:
                results = rng.normal(1000.0 + 300 * (variant == "ersac"), 200.0, size=(4, 2))
                critic_bias = rng.normal(0.0, 1.0, size=(4, 5))
                critic_bias[:, 4] = 1.5  # the reward factor
                write_run(root, variant, variant.split("-")[0], env, seed, results, critic_bias=critic_bias)
                finals[env, variant, seed] = final_of(results)
                biases[env, variant, seed] = critic_bias
    out = root / "results"
    report.write_report(root, out, bootstrap_samples=300)
    return root, out, finals, biases


def test_statistics_of_a_study_on_paper_tasks(paper_study):
    from scipy import stats as scipy_stats

    _, out, finals, _ = paper_study
    # the pool: both tasks, the seeds every variant has (0-2); min-max per task over the pool's runs
    normalized = {}
    for env in PAPER_ENVS:
        cell = {variant: [finals[env, variant, seed] for seed in (0, 1, 2)] for variant in ("ersac", "sac", "sac-rscale")}
        low, high = min(map(min, cell.values())), max(map(max, cell.values()))
        for variant, values in cell.items():
            normalized.setdefault(variant, []).append((np.array(values) - low) / (high - low))
    iqm = {row["variant"]: row for row in read_csv(out / "aggregate.csv")}
    for variant, columns in normalized.items():
        scores = np.stack(columns, axis=1)  # (seeds, tasks)
        row = iqm[variant]
        assert float(row["iqm"]) == pytest.approx(scipy_stats.trim_mean(scores.ravel(), 0.25))
        assert float(row["ci_low"]) <= float(row["iqm"]) <= float(row["ci_high"])
        assert (row["n_tasks"], row["n_seeds"]) == ("2", "3")
    improvement = {(row["x"], row["y"]): row for row in read_csv(out / "improvement.csv")}
    x, y = np.stack(normalized["ersac"], axis=1), np.stack(normalized["sac"], axis=1)
    by_hand = np.mean([np.mean(x[:, task, None] > y[None, :, task]) for task in range(2)])  # no ties in normal draws
    assert float(improvement["ersac", "sac"]["probability"]) == pytest.approx(by_hand)
    profiles = [row for row in read_csv(out / "profiles.csv") if row["variant"] == "ersac"]
    assert float(profiles[10]["tau"]) == pytest.approx(0.5)
    assert float(profiles[10]["fraction"]) == pytest.approx(np.mean(x > 0.5))

    # per task: every run of each side (ersac 4 seeds, sac 3), Welch's t-test computed by hand
    differences = {(row["env"], row["x"], row["y"]): row for row in read_csv(out / "differences.csv")}
    for env in PAPER_ENVS:
        a = np.array([finals[env, "ersac", seed] for seed in range(4)])
        b = np.array([finals[env, "sac", seed] for seed in range(3)])
        va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
        t = (a.mean() - b.mean()) / np.sqrt(va + vb)
        df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
        row = differences[env, "ersac", "sac"]
        assert (row["n_x"], row["n_y"]) == ("4", "3") and row["test"] == "Welch's t-test, two-sided"
        assert float(row["difference"]) == pytest.approx(a.mean() - b.mean())
        assert float(row["p_value"]) == pytest.approx(2 * scipy_stats.t.sf(abs(t), df))
        half_width = scipy_stats.t.ppf(0.975, df) * np.sqrt(va + vb)
        assert float(row["ci_low"]) == pytest.approx(a.mean() - b.mean() - half_width)
        assert float(row["ci_high"]) == pytest.approx(a.mean() - b.mean() + half_width)
        # the permutation test by enumeration: all 35 ways to split the 7 runs 4 / 3, twice the smaller tail
        pooled = np.concatenate([a, b])
        splits = [np.isin(np.arange(7), chosen) for chosen in itertools.combinations(range(7), 4)]
        null = np.array([pooled[split].mean() - pooled[~split].mean() for split in splits])
        observed = a.mean() - b.mean()
        tails = min(np.mean(null <= observed + 1e-9), np.mean(null >= observed - 1e-9))
        assert float(row["p_permutation"]) == pytest.approx(min(1.0, 2 * tails))
        assert (env, "ersac", "sac-rscale") in differences
    summary = (out / "summary.md").read_text()
    assert "Welch's t-test" in summary and "Pool: Hopper-v5, Walker2d-v5; seeds 0-2" in summary
    assert {"aggregate.png", "profiles.png"} <= {path.name for path in out.iterdir()}


def test_qbias_in_the_critic_units_of_todays_log(paper_study):
    _, out, _, biases = paper_study
    rows = {(row["env"], row["variant"], int(row["timestep"])): row for row in read_csv(out / "qbias.csv")}
    for variant, seeds in (("ersac", range(4)), ("sac", range(3))):
        logs = np.stack([biases["Hopper-v5", variant, seed] for seed in seeds])  # (seeds, measurements, 5)
        row = rows["Hopper-v5", variant, 2000]
        assert float(row["critic_mean"]) == pytest.approx(logs[:, -1, 0].mean())
        assert float(row["redq_mean"]) == pytest.approx(logs[:, -1, 1].mean())
        assert float(row["redq_std"]) == pytest.approx(logs[:, -1, 1].std(ddof=1))
        assert float(row["redq_state_std_mean"]) == pytest.approx(logs[:, -1, 2].mean())
        assert float(row["task_units_mean"]) == pytest.approx(logs[:, -1, 3].mean())
    last = np.stack([biases["Hopper-v5", "ersac", seed] for seed in range(4)])[:, -1]
    cell = f"{last[:, 1].mean():+.3f} ± {last[:, 1].std(ddof=1):.3f} [{last[:, 2].mean():.2f}]"
    table = (out / "qbias_final.md").read_text()
    assert f"| Hopper-v5 | 2k | {cell} |" in table and table.startswith("| Task | at step | ersac (n=4) | sac (n=3) |")


def test_no_aggregate_from_one_shared_seed(tmp_path):
    for variant in ("ersac", "sac"):
        for env in PAPER_ENVS:
            write_run(tmp_path, variant, variant, env, 0, np.random.default_rng(0).normal(size=(10, 2)))
    written = {path.name for path in report.write_report(tmp_path, tmp_path / "out", bootstrap_samples=10)}
    assert "aggregate.csv" not in written and "differences.csv" in written
    assert {row["p_value"] for row in read_csv(tmp_path / "out" / "differences.csv")} == {"nan"}


def test_a_task_with_fewer_seeds_stays_out_of_the_pool():
    """Under way: Hopper has seeds 0-2 of every pooled variant, Walker2d seed 0 only; pooling Walker2d would leave
    one seed, so the pool is Hopper's three."""
    from sb3_ersac.study import stats

    variants = stats.POOLED_VARIANTS
    finals = {("Hopper-v5", variant, seed): float(seed + i) for i, variant in enumerate(variants) for seed in range(3)}
    finals |= {("Walker2d-v5", variant, 0): 1.0 for variant in variants}
    pool = stats.score_pool(finals, variants, stats.PAPER_TASKS)
    assert pool.envs == ["Hopper-v5"] and pool.seeds == [0, 1, 2]
    seed_zero = {key: value for key, value in finals.items() if key[2] == 0}
    assert stats.score_pool(seed_zero, variants, stats.PAPER_TASKS) is None


def test_the_intervals_are_the_same_whatever_numpys_global_state():
    """rliable's bootstrap of pairs draws from NumPy's global generator; the report's intervals must not depend
    on what ran before, and the global generator is left as it was."""
    from sb3_ersac.study import stats

    rng = np.random.default_rng(5)
    finals = {("Hopper-v5", variant, seed): float(rng.normal()) for variant in stats.POOLED_VARIANTS for seed in range(5)}
    pool = stats.score_pool(finals, stats.POOLED_VARIANTS, stats.PAPER_TASKS)
    results = []
    for global_seed in (0, 1):
        np.random.seed(global_seed)
        results.append((stats.improvement_rows(pool, reps=200), stats.iqm_rows(pool, reps=200)))
        assert np.array_equal(np.random.get_state()[1], np.random.RandomState(global_seed).get_state()[1])
    assert results[0] == results[1]


def test_compare_puts_one_variants_runs_of_two_studies_side_by_side(study, tmp_path):
    from sb3_ersac.study.__main__ import main

    root, _, _, results = study
    new = tmp_path / "new"
    rng = np.random.default_rng(1)
    fresh = {seed: rng.normal(-50.0, 5.0, size=(4, 3)) for seed in (0, 1, 5)}  # seed 5: not in the old study
    for seed, rewards in fresh.items():
        write_run(new, "ersac", "ersac", "Pendulum-v1", seed, rewards, eta=0.1)
    write_run(new, "ersac", "ersac", "MountainCarContinuous-v0", 2, rng.normal(5.0, 1.0, size=(4, 3)), eta=0.1)
    rows = report.comparison_rows(report.load_study(new), report.load_study(root), "ersac")
    assert [(row["env"], row["seed"]) for row in rows] == [
        ("MountainCarContinuous-v0", "2"),
        ("Pendulum-v1", "0"),
        ("Pendulum-v1", "1"),
        ("Pendulum-v1", "mean of 2"),
    ]
    rows = rows[1:]
    for row, seed in zip(rows, (0, 1)):
        assert row["new_final"] == pytest.approx(final_of(fresh[seed]))
        assert row["old_final"] == pytest.approx(final_of(results["Pendulum-v1", "ersac", seed]))
        assert row["new_auc"] == pytest.approx(fresh[seed].mean())
    assert rows[2]["old_final"] == pytest.approx((rows[0]["old_final"] + rows[1]["old_final"]) / 2)
    out = tmp_path / "comparison.md"
    assert main(["compare", "--study-dir", str(new), "--against", str(root), "--out", str(out)]) == 0
    assert out.read_text().splitlines()[3].startswith(f"| Pendulum-v1 | 0 | 2k | {rows[0]['new_final']:.1f} |")
    assert main(["compare", "--study-dir", str(new), "--against", str(root), "--variant", "sac"]) == 1
