"""Which way up a study's HalfCheetah models run: one deterministic episode of each run's final model.

    python benchmarks/halfcheetah_orientation.py docs/results/study/runs/ersac/HalfCheetah-v5/seed1
    python benchmarks/halfcheetah_orientation.py docs/results/study/runs/*/HalfCheetah-v5/seed*

A HalfCheetah policy can learn to run on its back; its return then stays near 1500 while upright runs
reach 4000-6000. The torso angle is ``obs[1]``: a step counts as upside down when its cosine is below 0,
so a cheetah that turned over once and landed on its feet (angle near 2 pi) counts as upright. Prints,
per run, the episode's return, the mean torso angle and the share of steps upside down. The models are
the runs' final ``HalfCheetah-v5.zip`` (not committed: they exist only on the machine that trained them).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from rl_zoo3.utils import ALGOS
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_ersac.study.report import find_runs
from sb3_ersac.zoo import register

ENV_ID = "HalfCheetah-v5"


def final_model(run_dir: Path) -> tuple[type[BaseAlgorithm], Path] | None:
    """The class and path of a finished study run's final model, if this machine has it.

    The algorithm is the one the run's ``run.json`` records, its model the one the study's own finder
    (:func:`~sb3_ersac.study.report.find_runs`) finds saved."""
    info_file = run_dir / "run.json"
    if not info_file.is_file():
        return None
    algo = json.loads(info_file.read_text())["algo"]
    found = find_runs(run_dir, algo, ENV_ID)
    if not found:
        return None
    return ALGOS[algo], found[-1].path / f"{ENV_ID}.zip"


def orientation(model: BaseAlgorithm, seed: int) -> tuple[float, float, float]:
    """The episode's return, mean torso angle (rad) and share of steps with the torso's cosine below 0."""
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=seed)
    episode_return, angles = 0.0, []
    done = False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        episode_return += float(reward)
        angles.append(obs[1])
        done = terminated or truncated
    env.close()
    angle = np.asarray(angles)
    return episode_return, float(angle.mean()), float((np.cos(angle) < 0).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", type=Path, help="study run dirs (runs/<variant>/HalfCheetah-v5/seed<N>)")
    parser.add_argument("--seed", type=int, default=123, help="the episode's reset seed")
    args = parser.parse_args()
    th.set_num_threads(1)
    register()  # rl-zoo3's ALGOS gets ersac and emac also where the start-up hook is off
    for run_dir in args.run_dirs:
        found = final_model(run_dir)
        if found is None:
            # a glob over the study also meets runs still training and runs trained on another machine
            print(f"{run_dir}: no final {ENV_ID} model (unfinished, or trained elsewhere)")
            continue
        algorithm, path = found
        episode_return, mean_angle, upside_down = orientation(algorithm.load(path, device="cpu"), args.seed)
        print(f"{run_dir}: return {episode_return:.1f}, mean torso angle {mean_angle:.2f} rad, upside down {upside_down:.0%}")


if __name__ == "__main__":
    main()
