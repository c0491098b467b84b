"""The speed benchmark runs end to end on a real task and reports what docs/performance.md quotes.

A tiny budget: this checks the script, not the speed (timings belong in the benchmark's own runs)."""

import json
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SPEED = Path(__file__).resolve().parents[1] / "benchmarks" / "speed.py"


def run_speed(*args: str) -> dict:
    done = subprocess.run([sys.executable, str(SPEED), *args, "--json"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_training_benchmark_reports_both_agents_and_their_ratio():
    result = run_speed("--env", "Pendulum-v1", "--fill", "600", "--buffer-size", "500", "--steps", "40", "--chunk", "20")
    assert result["stored_transitions"] == 500  # the ring wrapped: the timed writes overwrite
    assert result["mmap_threshold"] is None  # glibc's default below 300 000 stored keys
    assert result["ratio"] == pytest.approx(result["sac_steps_per_s"] / result["ersac_steps_per_s"])
    for name in ("sac", "ersac"):
        for part in ("act", "store", "act_store", "sample", "update"):
            assert result[f"{name}_{part}_ms"] > 0
        assert result[f"{name}_peak_rss_mb"] >= result[f"{name}_rss_mb"] > 100  # Python, torch, the env, the agent
    assert result["rss_ratio"] == pytest.approx(result["ersac_rss_mb"] / result["sac_rss_mb"])
    assert result["memory_reads_the_buffers_arrays"] and result["memory_mb"] > 0


def test_training_benchmark_fills_from_a_saved_runs_memory(tmp_path):
    import sb3_ersac

    model = sb3_ersac.ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=1000, learning_starts=100, seed=0)
    model.learn(400)
    model.save(tmp_path / "run.zip")
    small = ("--env", "Pendulum-v1", "--buffer-size", "500", "--steps", "40", "--chunk", "20")
    small += ("--part-repeats", "5", "--fill-from", str(tmp_path / "run.zip"))
    result = run_speed(*small, "--fill", "150")  # the parts store 3 x 2 x 5 of the run's next transitions
    assert result["fill_from"] == str(tmp_path / "run.zip") and result["stored_transitions"] > 150
    assert result["ersac_store_ms"] > 0 and result["ersac_sample_ms"] > 0
    done = subprocess.run([sys.executable, str(SPEED), *small, "--fill", "380"], capture_output=True, text=True, timeout=600)
    assert done.returncode != 0 and "holds 400 transitions: the fill takes 380 and the parts need 30 more" in done.stderr


def test_training_benchmark_of_another_base():
    pytest.importorskip("sb3_contrib")
    small = ("--fill", "300", "--buffer-size", "300", "--steps", "20", "--chunk", "10", "--learning-starts", "50")
    small += ("--part-repeats", "3")
    result = run_speed("--base", "crossq", "--env", "Pendulum-v1", *small)
    assert (result["base"], result["expanded"]) == ("crossq", "ercrossq")
    assert result["ratio"] == pytest.approx(result["crossq_steps_per_s"] / result["ercrossq_steps_per_s"])
    assert result["ercrossq_sample_ms"] > 0 and result["stored_transitions"] == 300


def test_retrieval_benchmark_reports_each_size():
    result = run_speed("--retrieval-only", "--sizes", "300", "600", "--mmap-threshold", str(1 << 20))
    assert set(result["sizes"]) == {"300", "600"}
    if platform.libc_ver()[0] == "glibc":
        assert result["mmap_threshold"] == 1 << 20


def test_evaluation_benchmark_reports_both_ways_and_the_batch_difference(tmp_path):
    import sb3_ersac

    model = sb3_ersac.ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=1000, learning_starts=100, seed=0)
    model.learn(300)
    model.save(tmp_path / "run.zip")
    script = SPEED.parent / "evaluation.py"
    command = [sys.executable, str(script), "ERSAC", str(tmp_path / "run.zip"), "Pendulum-v1", "--rounds", "1"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert "ERSAC Pendulum-v1: median 1 env" in lines[-3] and "ratio" in lines[-3]
    # the same states, one at a time and ten at a time: the same actions up to float32 rounding
    assert float(lines[-2].rsplit(" ", 1)[1]) < 1e-5
    assert "(n=10)" in lines[-1] and 0.0 <= float(lines[-1].rsplit(" ", 1)[1]) <= 1.0


def test_orientation_check_reports_each_runs_episode(tmp_path):
    import gymnasium as gym
    import numpy as np

    import sb3_ersac
    from sb3_ersac.study.runner import plan, run_study

    # a tiny real study: the script must find the model where the study's runner saves it
    (spec,) = plan(["ersac"], ["HalfCheetah-v5"], [0], n_timesteps=200, eval_freq=100, eval_episodes=1, bias_freq=200)
    params = ["learning_starts:100", "buffer_size:1000"]
    assert run_study([spec], tmp_path, workers=1, extra_params=params, models=True) == []
    run_dir, unfinished = spec.folder(tmp_path), tmp_path / "unfinished"
    unfinished.mkdir()
    script = SPEED.parent / "halfcheetah_orientation.py"
    command = [sys.executable, str(script), str(run_dir), str(unfinished), "--seed", "7"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    first, second = done.stdout.strip().splitlines()[-2:]
    # the same episode by hand: the run's final model, deterministic, reset with the seed given
    model = sb3_ersac.ERSAC.load(run_dir / "ersac" / "HalfCheetah-v5_1" / "HalfCheetah-v5.zip", device="cpu")
    env = gym.make("HalfCheetah-v5")
    obs, _ = env.reset(seed=7)
    episode_return, angles, done_episode = 0.0, [], False
    while not done_episode:
        obs, reward, terminated, truncated, _ = env.step(model.predict(obs, deterministic=True)[0])
        episode_return += float(reward)
        angles.append(obs[1])
        done_episode = terminated or truncated
    upside_down = np.mean(np.cos(angles) < 0)
    assert first == (
        f"{run_dir}: return {episode_return:.1f}, mean torso angle {np.mean(angles):.2f} rad, upside down {upside_down:.0%}"
    )
    assert second == f"{unfinished}: no final HalfCheetah-v5 model (unfinished, or trained elsewhere)"


def test_update_cost_benchmark_times_sac_its_wide_twin_and_both_past_state_encoder_arrangements():
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "update_cost.py"
    small = ("--env", "Pendulum-v1", "--buffer-size", "500", "--learning-starts", "100", "--warm-up", "150")
    small += ("--batch-size", "32", "--repeats", "2", "--rounds", "2")
    done = subprocess.run([sys.executable, str(script), *small, "--json"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    for name in ("sac", "sac_wide", "ersac", "ersac_per_network"):
        assert result[f"{name}_update_ms"] > 0 and len(result[f"{name}_update_ms_rounds"]) == 2
    for name in ("sac_wide", "ersac", "ersac_per_network"):  # the median of two paired differences is their mean
        differences = np.subtract(result[f"{name}_update_ms_rounds"], result["sac_update_ms_rounds"])
        assert result[f"{name}_minus_sac_ms"] == pytest.approx(differences.mean(), abs=0.01)
    differences = np.subtract(result["ersac_update_ms_rounds"], result["sac_wide_update_ms_rounds"])
    assert result["ersac_minus_sac_wide_ms"] == pytest.approx(differences.mean(), abs=0.01)
