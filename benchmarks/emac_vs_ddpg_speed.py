"""Wall time of EMAC against stock SB3 DDPG, side by side in one process, same settings.

    OMP_NUM_THREADS=1 python benchmarks/emac_vs_ddpg_speed.py --env Hopper-v5 --steps 5000 --rounds 2

Both: lr 1e-3, batch 256, 256-256 networks, buffer 100 000, learning_starts 1000, gamma 0.99,
Gaussian exploration noise 0.1, one torch thread, CPU. The runs alternate (DDPG, EMAC, ...) so
that load from other processes hits both alike; the ratio uses the per-algorithm medians.
"""

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DDPG
from stable_baselines3.common.noise import NormalActionNoise

from sb3_ersac import EMAC

SHARED = dict(
    learning_rate=1e-3,
    batch_size=256,
    buffer_size=100_000,
    learning_starts=1000,
    gamma=0.99,
    policy_kwargs=dict(net_arch=[256, 256]),
    device="cpu",
)


def run(make, steps: int) -> tuple[float, float]:
    """Wall and CPU seconds of ``learn(steps)`` (CPU time is less sensitive to other processes)."""
    model = make()
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(steps)
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)

    def ddpg():
        n = gym.make(args.env).action_space.shape[0]
        noise = NormalActionNoise(np.zeros(n), 0.1 * np.ones(n))
        return DDPG("MlpPolicy", args.env, action_noise=noise, seed=args.seed, **SHARED)

    variants = {
        "DDPG": ddpg,
        "EMAC": lambda: EMAC("MlpPolicy", args.env, seed=args.seed, **SHARED),
        "EMAC beta=0.1": lambda: EMAC("MlpPolicy", args.env, seed=args.seed, return_priority=0.1, **SHARED),
    }
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in variants}
    for round_ in range(args.rounds):
        for name, make in variants.items():
            wall, cpu = run(make, args.steps)
            times[name].append((wall, cpu))
            print(f"round {round_} {name:14s} wall {wall:7.1f} s  cpu {cpu:7.1f} s", flush=True)
    base_wall = statistics.median(t[0] for t in times["DDPG"])
    base_cpu = statistics.median(t[1] for t in times["DDPG"])
    for name, values in times.items():
        wall = statistics.median(t[0] for t in values)
        cpu = statistics.median(t[1] for t in values)
        print(f"{name:14s} median wall {wall:7.1f} s (x{wall / base_wall:4.2f})  cpu {cpu:7.1f} s (x{cpu / base_cpu:4.2f})")


if __name__ == "__main__":
    main()
