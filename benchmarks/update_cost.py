"""The networks' cost of one gradient step: SAC against ERSAC, with its past-state encoder computed once per batch
(the default) and once per network call (``share_past_encoder=False``), side by side in one run.

A fourth model, ``sac_wide``, is SAC on the env's observation padded with ``past_features_dim`` zeros: its networks
have ERSAC's widths (``[s ; f(s^p)]`` in front of the actor and the critics) and no encoder, so ``sac_wide - sac``
is what the wider input costs and ``ersac - sac_wide`` what the encoder (forward, backward, its optimiser and target
update) and the plumbing around it cost.

Each model first trains briefly on the env (so its memory holds neighbours), then ``train(gradient_steps=1)`` is
timed on one batch sampled beforehand, so no retrieval is in the figure: what is left is the forward and backward
passes, the optimiser steps and the target update. Models alternate within each round; the figures are the median
over rounds, and each ERSAC variant's cost over SAC is also the median of its per-round differences (paired, so
load that slows a whole round cancels out).

    python benchmarks/update_cost.py --env Hopper-v5 --json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC

from sb3_ersac import ERSAC


class ZeroPadded(gym.ObservationWrapper):
    """The observation with ``width`` zeros appended."""

    def __init__(self, env: gym.Env, width: int) -> None:
        super().__init__(env)
        low, high = env.observation_space.low, env.observation_space.high
        pad = np.zeros(width, np.float32)
        self.observation_space = gym.spaces.Box(np.concatenate([low, pad]), np.concatenate([high, pad]), dtype=np.float32)
        self.pad = pad

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.concatenate([observation, self.pad]).astype(np.float32)


def build(name: str, args: argparse.Namespace):
    shared = dict(
        learning_rate=1e-3,
        buffer_size=args.buffer_size,
        learning_starts=args.learning_starts,
        batch_size=args.batch_size,
        ent_coef="auto_0.1",
        seed=args.seed,
        device=args.device,
    )
    if name == "sac":
        return SAC("MlpPolicy", args.env, **shared)
    if name == "sac_wide":
        return SAC("MlpPolicy", ZeroPadded(gym.make(args.env), args.past_features_dim), **shared)
    share = name == "ersac"
    return ERSAC(
        "MlpPolicy",
        args.env,
        eta=args.eta,
        past_features_dim=args.past_features_dim,
        policy_kwargs=dict(share_past_encoder=share),
        **shared,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--eta", type=float, default=0.25, help="the paper's Hopper value")
    parser.add_argument("--past-features-dim", type=int, default=32, help="ERSAC's default")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--buffer-size", type=int, default=10_000)
    parser.add_argument("--learning-starts", type=int, default=500)
    parser.add_argument("--warm-up", type=int, default=1000, help="env steps each model trains before timing")
    parser.add_argument("--repeats", type=int, default=100, help="gradient steps per timing")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    models = {name: build(name, args) for name in ("sac", "sac_wide", "ersac", "ersac_per_network")}
    for model in models.values():
        model.learn(args.warm_up)
        batch = model.replay_buffer.sample(args.batch_size)
        model.replay_buffer.sample = lambda *_, batch=batch, **__: batch  # the same batch every step
    times: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(args.rounds):
        for name, model in models.items():
            if model.device.type == "cuda":
                th.cuda.synchronize()
            start = time.perf_counter()
            model.train(gradient_steps=args.repeats, batch_size=args.batch_size)
            if model.device.type == "cuda":
                th.cuda.synchronize()
            times[name].append((time.perf_counter() - start) / args.repeats * 1e3)
    result = {
        "env": args.env,
        "batch_size": args.batch_size,
        "device": args.device,
        "threads": th.get_num_threads(),
        "torch_version": th.__version__,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "expanded_obs_dim": models["ersac"].policy.observation_space.shape[0],
        **{f"{name}_update_ms": float(np.median(values)) for name, values in times.items()},
        **{f"{name}_update_ms_rounds": [round(v, 3) for v in values] for name, values in times.items()},
    }
    for name in ("sac_wide", "ersac", "ersac_per_network"):
        paired = np.median(np.subtract(times[name], times["sac"]))
        result[f"{name}_minus_sac_ms"] = float(paired)
    result["ersac_minus_sac_wide_ms"] = float(np.median(np.subtract(times["ersac"], times["sac_wide"])))
    if args.json:
        print(json.dumps(result))
        return
    for name in models:
        print(f"{name:>18}: {result[f'{name}_update_ms']:.2f} ms per gradient step")
    print(f"wider input (sac_wide - sac): {result['sac_wide_minus_sac_ms']:+.2f} ms; "
          f"encoder and plumbing (ersac - sac_wide): {result['ersac_minus_sac_wide_ms']:+.2f} ms")  # fmt: skip
    print(f"ERSAC - SAC: {result['ersac_minus_sac_ms']:+.2f} ms (one encoder pass per batch), "
          f"{result['ersac_per_network_minus_sac_ms']:+.2f} ms (one per network call)")  # fmt: skip


if __name__ == "__main__":
    main()
