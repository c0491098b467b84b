"""sb3_ersac.study.report on a tiny study written by hand in the runner's layout."""

import csv
import importlib.util
import json

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from sb3_ersac.study import report

ENVS = ("Pendulum-v1", "MountainCarContinuous-v0")
TIMESTEPS = np.array([500, 1000, 1500, 2000])
BIAS_HEADER = ["time/total_timesteps", "rollout/ep_rew_mean", "bias/mean", "bias/normalized", "bias/q_mean"]
BIAS_HEADER += ["bias/mc_return_mean"]


def write_run(root, variant, algo, env, seed, results, eta=None, bias=None, finished=True):
    """One run dir; ``bias``: values of bias/mean at TIMESTEPS (rows in between have empty bias cells), None for
    a progress.csv without bias columns."""
    run_dir = root / "runs" / variant / env / f"seed{seed}"
    eval_dir = run_dir / algo / f"{env}_1"
    eval_dir.mkdir(parents=True)
    np.savez(eval_dir / "evaluations.npz", timesteps=TIMESTEPS[: len(results)], results=results)
    with open(run_dir / "progress.csv", "w", newline="") as file:
        writer = csv.writer(file)
        if bias is None:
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


def best(rewards):
    return rewards.mean(axis=1).max()


def test_every_expected_file_is_written(study):
    _, out, written, _ = study
    expected = {
        "table.md",
        "table.csv",
        "aggregate.csv",
        "aggregate.png",
        "qbias.csv",
        "qbias_final.md",
        "eta_ablation.csv",
        "eta_ablation.png",
        "eta_ablation.md",
        "eta_ablation_curve_mean.md",
        "runs.csv",
        "summary.md",
        "table_curve_mean.md",
        "table_final.md",
    }
    for env in ENVS:
        expected |= {f"curves_{env}.png", f"curves_{env}.csv", f"qbias_{env}.png"}
    assert sorted(path.name for path in written) == sorted(expected)
    assert sorted(path.name for path in out.iterdir()) == sorted(expected)
    assert all(path.stat().st_size > 0 for path in written)


def test_load_study_ignores_the_run_without_run_json(study):
    root, _, _, results = study
    runs = report.load_study(root)
    assert sorted((run.env, run.variant, run.seed) for run in runs) == sorted(results)
    assert not any(run.path.name == "seed3" for run in runs)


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
        assert f"{scores.mean():.1f} ± {scores.std(ddof=1):.1f} ({len(seeds)} seeds, 2k steps)" in table
        # final performance: the mean over the last 10 evaluations of each run, then over seeds
        finals = np.array([results[row["env"], row["variant"], seed].mean(axis=1)[-10:].mean() for seed in seeds])
        np.testing.assert_allclose([float(row["final_mean"]), float(row["final_std"])], [finals.mean(), finals.std(ddof=1)])
        assert f"{finals.mean():.1f} ± {finals.std(ddof=1):.1f} ({len(seeds)} seeds, 2k steps)" in final
    assert table.splitlines()[0] == "| Task | ersac | sac-rscale |"


def test_format_table_marks_missing_cells_and_step_ranges():
    rows = [{"env": "A-v0", "variant": "ersac", "n_seeds": 1, "n_timesteps": "20000-1000000", "mean": -1.25, "std": 0.0}]
    last_line = report.format_table(rows, ["ersac", "sac"]).strip().splitlines()[-1]
    assert last_line == "| A-v0 | -1.2 (1 seed, 20k-1M steps) | – |"  # no spread claimed from one seed


def test_iqm_is_scipy_trim_mean():
    scores = np.array([5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0, 100.0])
    assert report.iqm(scores) == pytest.approx(np.mean([3.0, 5.0, 7.0, 8.0]))  # the middle 4 of 8
    assert report.iqm(np.array([4.0, 1.0, 2.0])) == pytest.approx(7 / 3)  # int(0.75) == 0: nothing cut
    if importlib.util.find_spec("scipy") is not None:
        from scipy import stats

        for n in range(1, 12):
            x = np.random.default_rng(n).normal(size=n)
            assert report.iqm(x) == pytest.approx(stats.trim_mean(x, 0.25))


def test_bootstrap_ci():
    scores = np.random.default_rng(1).uniform(size=20)
    low, high = report.bootstrap_ci(scores, n_resamples=500, seed=3)
    assert low < report.iqm(scores) < high
    assert (low, high) == report.bootstrap_ci(scores, n_resamples=500, seed=3)
    assert np.isnan(report.bootstrap_ci(scores[:1])).all()
    if importlib.util.find_spec("scipy") is not None:
        from scipy import stats

        ci = stats.bootstrap((scores,), report.iqm, n_resamples=500, method="percentile", rng=3).confidence_interval
        np.testing.assert_allclose((low, high), (ci.low, ci.high))


def test_aggregate_is_iqm_of_min_max_normalised_scores(study):
    _, out, _, results = study
    rows = {(row["task"], row["variant"]): row for row in read_csv(out / "aggregate.csv")}
    pooled = {"ersac": [], "sac-rscale": []}
    for env in ENVS:
        scores = {key: best(rewards) for key, rewards in results.items() if key[0] == env and key[1] in pooled}
        low, high = min(scores.values()), max(scores.values())
        for (_, variant, _), score in scores.items():
            pooled[variant].append((score - low) / (high - low))
    for variant, scores in pooled.items():
        row = rows["+".join(sorted(ENVS)), variant]
        assert int(row["n_runs"]) == len(scores) == (6 if variant == "ersac" else 4)
        assert float(row["iqm"]) == pytest.approx(report.iqm(np.array(scores)))
        assert float(row["ci_low"]) <= float(row["iqm"]) <= float(row["ci_high"])
    assert {task for task, _ in rows} == {"+".join(sorted(ENVS)), *ENVS}


def test_only_tasks_run_with_the_same_variants_are_pooled(tmp_path):
    """Tranche 2 has no TD3: pooling TD3's tranche-1 runs against ERSAC's runs of both tranches would rank them
    on different tasks."""
    rng = np.random.default_rng(2)
    grid = {"A-v0": ("ersac", "td3"), "B-v0": ("ersac", "td3"), "C-v0": ("ersac",), "D-v0": ("ersac",)}
    for env, variants in grid.items():
        for variant in variants:
            write_run(tmp_path, variant, variant, env, 0, rng.normal(size=(4, 2)))
    rows = report.aggregate_rows(report.load_study(tmp_path), ["ersac", "td3"], n_resamples=50)
    pooled = {(row["task"], row["variant"]): row["n_runs"] for row in rows if "+" in row["task"]}
    assert pooled == {("A-v0+B-v0", "ersac"): 2, ("A-v0+B-v0", "td3"): 2, ("C-v0+D-v0", "ersac"): 2}
    assert {row["task"] for row in rows if "+" not in row["task"]} == set(grid)


def test_a_task_where_every_run_scores_the_same_gives_one_half(tmp_path):
    for seed in (0, 1):
        write_run(tmp_path, "sac", "sac", "Pendulum-v1", seed, np.full((2, 2), -3.0))
    normalized = report.normalized_scores(report.load_study(tmp_path), ["sac"])
    np.testing.assert_array_equal(normalized["Pendulum-v1"]["sac"], [0.5, 0.5])


def test_curves_are_mean_and_std_over_seeds(study):
    _, out, _, results = study
    for env in ENVS:
        rows = [row for row in read_csv(out / f"curves_{env}.csv") if row["variant"] == "ersac"]
        curves = np.stack([results[env, "ersac", seed].mean(axis=1) for seed in (0, 1, 2)])
        assert [int(row["timestep"]) for row in rows] == TIMESTEPS.tolist()
        np.testing.assert_allclose([float(row["mean"]) for row in rows], curves.mean(axis=0))
        np.testing.assert_allclose([float(row["std"]) for row in rows], curves.std(axis=0, ddof=1))
        assert {row["n_seeds"] for row in rows} == {"3"}


def test_qbias_skips_variants_without_bias_rows(study):
    root, out, _, _ = study
    rows = read_csv(out / "qbias.csv")
    assert {(row["env"], row["variant"]) for row in rows} == {(env, "ersac") for env in ENVS}
    assert report.read_bias(root / "runs/sac-rscale/Pendulum-v1/seed0/progress.csv") is None
    logs = [report.read_bias(root / f"runs/ersac/Pendulum-v1/seed{seed}/progress.csv") for seed in (0, 1, 2)]
    assert logs[0][0].tolist() == TIMESTEPS.tolist()  # the rows with empty bias cells are dropped
    pendulum = [row for row in rows if row["env"] == "Pendulum-v1"]
    np.testing.assert_allclose([float(row["bias_mean"]) for row in pendulum], np.mean([log[1] for log in logs], axis=0))
    normalized_std = np.std([log[2] for log in logs], axis=0, ddof=1)
    np.testing.assert_allclose([float(row["normalized_std"]) for row in pendulum], normalized_std)
    # the final-bias table: the last measurement, over the same seeds; "–" for the variant without bias logs
    final = (out / "qbias_final.md").read_text().splitlines()
    last = np.array([log[1][-1] for log in logs])
    normalized = np.mean([log[2][-1] for log in logs])
    assert final[0] == "| Task | ersac | sac-rscale |"
    assert f"| Pendulum-v1 | {last.mean():+.1f} ± {last.std(ddof=1):.1f} ({normalized:+.2f}) at 2k | – |" in final


def test_eta_ablation_uses_only_the_seeds_the_ablation_has(study):
    _, out, _, results = study
    rows = read_csv(out / "eta_ablation.csv")
    assert [(row["env"], float(row["eta"])) for row in rows] == [("Pendulum-v1", 0.1), ("Pendulum-v1", 0.25)]
    for row, variant in zip(rows, ("ersac", "ersac-eta0.25")):
        scores = [best(results["Pendulum-v1", variant, seed]) for seed in (0, 1)]  # not ersac's seed 2
        curve_means = [results["Pendulum-v1", variant, seed].mean() for seed in (0, 1)]
        assert row["seeds"] == "0 1" and row["n_seeds"] == "2"
        np.testing.assert_allclose([float(row["mean"]), float(row["std"])], [np.mean(scores), np.std(scores, ddof=1)])
        np.testing.assert_allclose(
            [float(row["curve_mean"]), float(row["curve_std"])], [np.mean(curve_means), np.std(curve_means, ddof=1)]
        )
    table = (out / "eta_ablation.md").read_text().splitlines()
    assert table[0] == "| Task (seeds) | eta 0.1 | eta 0.25 |"
    assert (
        table[2]
        == "| Pendulum-v1 (0-1) | " + " | ".join(f"{float(row['mean']):.1f} ± {float(row['std']):.1f}" for row in rows) + " |"
    )
    curve_table = (out / "eta_ablation_curve_mean.md").read_text().splitlines()
    assert (
        curve_table[2]
        == "| Pendulum-v1 (0-1) | "
        + " | ".join(f"{float(row['curve_mean']):.1f} ± {float(row['curve_std']):.1f}" for row in rows)
        + " |"
    )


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
