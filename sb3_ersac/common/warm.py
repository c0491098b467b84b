"""Compile the retrieval kernels into numba's on-disk cache ahead of the first training run.

    python -m sb3_ersac.common.warm

Every kernel is compiled for the argument types training and acting give it (float32 and float64
observations, with and without neighbour lists), on a tiny memory, so the first ``learn`` or ``predict``
after an install reads them from disk instead of compiling them.
"""

from __future__ import annotations

import time

import numpy as np

from sb3_ersac.common.memory import EpisodicMemory


def _fill(memory: EpisodicMemory, dtype: type[np.floating], rng: np.random.Generator) -> None:
    for row in range(memory.capacity):
        observations: np.ndarray = rng.normal(size=(memory.n_columns, memory.obs_dim)).astype(dtype)
        actions = rng.normal(size=(memory.n_columns, memory.action_dim)).astype(np.float32)
        memory.write(row, observations, actions, np.ones(memory.n_columns, np.float32), rng.random(memory.n_columns) < 0.1)


def warm() -> float:
    """Run each kernel once on a tiny memory; returns the seconds it took."""
    start = time.perf_counter()
    rng = np.random.default_rng(0)
    for dtype in (np.float32, np.float64):  # the buffer stores observations in the env's dtype
        for cached in ((), ("state", "state_action")):
            memory = EpisodicMemory(40, 2, 3, 1, 4, n_neighbors=2, cached_keys=cached)
            with memory.deferred_cache_updates():
                _fill(memory, dtype, rng)
            _fill(memory, dtype, rng)
            slots = np.arange(memory.n_slots)
            episode, step = memory.slot_meta(slots)
            states = rng.normal(size=(len(slots), 3)).astype(dtype)
            own, successor = memory.slot_and_successor_neighbors(slots, states)
            for weighting in ("softmin", "inverse", "uniform"):
                memory.past_state(states, own, 2, weighting, None, episode, step)
            memory.past_state(states[:1].astype(np.float32), successor.rows(slice(0, 1)), 2)
            returns, valid = memory.discounted_returns(own, 2, episode, step)
            memory.weighted_sum(returns, own, valid)
            memory.stored_returns(memory.slot_neighbors(slots, "state_action"))
            memory.nearest(memory.state_action_key(states[:1], rng.normal(size=(1, 1))), "state_action", 2)
            EpisodicMemory.from_state_dict(memory.state_dict()).relaid(20, 1)
    return time.perf_counter() - start


if __name__ == "__main__":
    print(f"sb3_ersac retrieval kernels ready ({warm():.1f} s)")
