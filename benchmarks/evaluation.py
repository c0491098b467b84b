"""The study's evaluation (10 deterministic episodes on one env, one state per ``predict``) against the same
10 episodes spread over a 10-env ``DummyVecEnv`` (10 states per ``predict``), for a saved model.

    python benchmarks/evaluation.py ERSAC run/Pusher-v5.zip Pusher-v5
    python benchmarks/evaluation.py SAC run/Pusher-v5.zip Pusher-v5 --rounds 3
    python benchmarks/evaluation.py ERSAC run/Pusher-v5.zip Pusher-v5 --rounds 1 --episodes 100

Prints each evaluation's wall time, the median of each way and their ratio, and how far the actions of
50 random-action states chosen one at a time lie from the same states' actions chosen ten at a time
(float32 products may round differently in a batch, in stock SAC too). Ten envs give the episodes other
random starts, from the same distribution: the last line compares the two ways' episode returns (all
rounds pooled) with Welch's t-test; use ``--episodes`` to make that comparison sharp.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import stable_baselines3
import torch as th
from scipy import stats
from speed import random_transitions  # benchmarks/speed.py, beside this script
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import sb3_ersac


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("algo", help="a class of sb3_ersac or stable_baselines3, e.g. ERSAC or SAC")
    parser.add_argument("model", help="a saved model (.zip)")
    parser.add_argument("env", help="the task, e.g. Pusher-v5")
    parser.add_argument("--rounds", type=int, default=2, help="evaluations each way, alternating")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per evaluation (the study: 10)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    cls = getattr(sb3_ersac, args.algo, None) or getattr(stable_baselines3, args.algo)
    model = cls.load(args.model)
    walls: dict[int, list[float]] = {1: [], 10: []}
    returns: dict[int, list[float]] = {1: [], 10: []}
    for round_ in range(args.rounds):
        for n_envs in (1, 10):
            env = make_vec_env(args.env, n_envs=n_envs, seed=100 + round_)
            start = time.perf_counter()
            episodes, _ = evaluate_policy(
                model, env, n_eval_episodes=args.episodes, deterministic=True, return_episode_rewards=True
            )
            walls[n_envs].append(time.perf_counter() - start)
            returns[n_envs] += list(episodes)
            mean, std = float(np.mean(episodes)), float(np.std(episodes))
            print(f"round {round_}, {n_envs:2d} eval envs: {walls[n_envs][-1]:6.2f} s, reward {mean:.2f} +- {std:.2f}")
    one, ten = float(np.median(walls[1])), float(np.median(walls[10]))
    print(f"{args.algo} {args.env}: median 1 env {one:.2f} s, 10 envs {ten:.2f} s, ratio {one / ten:.2f}")

    batch = random_transitions(args.env, 50, seed=7)["obs"][:, 0].astype(np.float32)
    one_by_one = np.concatenate([model.predict(state, deterministic=True)[0][None] for state in batch])
    ten_at_a_time = np.concatenate([model.predict(batch[i : i + 10], deterministic=True)[0] for i in range(0, 50, 10)])
    print(f"actions one at a time vs ten at a time: max |difference| {np.abs(one_by_one - ten_at_a_time).max():.3g}")
    welch = stats.ttest_ind(returns[1], returns[10], equal_var=False)
    print(
        f"episode returns, 1 env {np.mean(returns[1]):.2f} +- {np.std(returns[1], ddof=1):.2f} (n={len(returns[1])}), "
        f"10 envs {np.mean(returns[10]):.2f} +- {np.std(returns[10], ddof=1):.2f} (n={len(returns[10])}), "
        f"sample std; Welch p = {welch.pvalue:.3f}"
    )


if __name__ == "__main__":
    main()
