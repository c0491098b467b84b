"""Train ERSAC on a task and print its evaluation reward.

python examples/train_ersac.py --env InvertedPendulum-v5 --steps 10000
"""

import argparse
import time

import gymnasium as gym
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_ersac import ERSAC


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--eta", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--save", default=None, help="where to save the trained model (.zip)")
    args = parser.parse_args()
    th.set_num_threads(1)

    model = ERSAC("MlpPolicy", args.env, eta=args.eta, seed=args.seed, verbose=0)
    start = time.perf_counter()
    model.learn(args.steps, progress_bar=True)
    minutes = (time.perf_counter() - start) / 60
    mean, std = evaluate_policy(model, Monitor(gym.make(args.env)), n_eval_episodes=args.eval_episodes, deterministic=True)
    print(f"ERSAC on {args.env}: {args.steps} steps, seed {args.seed}, {minutes:.1f} min")
    print(f"evaluation reward over {args.eval_episodes} episodes: {mean:.1f} +/- {std:.1f}")
    if args.save:
        model.save(args.save)
        print(f"saved to {args.save}")


if __name__ == "__main__":
    main()
