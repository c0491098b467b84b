"""``EpisodicReplayBuffer``: SB3's replay buffer that is also ERSAC's episodic memory."""

from __future__ import annotations

import time
from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_ersac.common.checks import check_box_spaces, check_finite_observation, check_memory_usage
from sb3_ersac.common.memory import EpisodicMemory, Neighbors
from sb3_ersac.common.past_block import PastBlockLayout
from sb3_ersac.common.retrieval import EpisodicRetrieval


class MemoryReplayBuffer(ReplayBuffer):
    """An SB3 ``ReplayBuffer`` that also writes each added transition to ``self.memory``, an
    :class:`EpisodicMemory` with the same rows and env columns (set by the subclass).

    The memory gets the arrays as stored (raw, unnormalised): keys and returns never see
    ``VecNormalize``.
    """

    memory: EpisodicMemory
    # False once unpickled (SB3's load_replay_buffer) until the loading model's own load_replay_buffer claims it
    _claimed = True

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._claimed = False

    def claim(self) -> None:
        """Mark an unpickled buffer as loaded by the algorithm it belongs to (its ``load_replay_buffer``)."""
        self._claimed = True

    def set_memory(self, memory: EpisodicMemory) -> None:
        self.memory = memory

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        check_finite_observation(type(self).__name__, obs, "store")
        check_finite_observation(type(self).__name__, next_obs, "store")
        row = self.pos
        super().add(obs, next_obs, action, reward, done, infos)
        n = self.n_envs
        self.memory.write(
            row,
            th.as_tensor(self.observations[row].reshape(n, -1)),
            th.as_tensor(self.actions[row].reshape(n, -1)),
            th.as_tensor(self.rewards[row]),
            th.as_tensor(np.asarray(done, dtype=bool).reshape(n)),
        )


def restore_memory_of_loaded_buffer(model: Any, path: Any, buffer_class: type[MemoryReplayBuffer]) -> None:
    """After SB3's ``load_replay_buffer``: check the buffer's kind, put its memory on the model's device
    and start new episodes with the next transitions (those open at save time are closed without a return)."""
    buffer = model.replay_buffer
    if not isinstance(buffer, buffer_class):
        saved = f"not an {buffer_class.__name__} saved by {type(model).__name__}"
        raise ValueError(f"{path} holds a {type(buffer).__name__}, {saved}.")
    buffer.claim()
    memory = buffer.memory
    if memory.device != th.device(model.device):  # SB3 moved the buffer's device; move the memory too
        buffer.set_memory(EpisodicMemory.from_state_dict(memory.state_dict(), model.device))  # starts new episodes
    else:
        memory.start_new_episodes()


class EpisodicReplayBuffer(MemoryReplayBuffer):
    """Replay buffer whose samples come with ERSAC's expanded state and reward.

    On ``add`` every transition is also written to an :class:`EpisodicMemory` (keys and episode
    bookkeeping). ``sample`` returns SB3's own ``ReplayBufferSamples`` whose ``observations`` and
    ``next_observations`` are the expanded observations ``s^e = [s ; s^p]`` (see
    :mod:`sb3_ersac.common.past_block`) and whose ``rewards`` are ``r^e = r + eta * r^p``, so stock
    ``SAC.train()`` runs on them unchanged.

    :param buffer_size: Max number of transitions (and memory slots) per env column
    :param observation_space: Observation space of the env (flat ``Box``)
    :param action_space: Action space (``Box``)
    :param device: PyTorch device of the samples and of the memory
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported (the memory needs every ``next_obs``); must be False
    :param handle_timeout_termination: Treat time-limit truncation as non-terminal in the TD target
    :param eta: Weight of the past reward, ``r^e = r + eta * r^p``
    :param n_neighbors: Number K of nearest neighbours retrieved per query
    :param key_dim: Size of the random-projection keys
    :param trajectory_length: Steps d of each neighbour's trajectory in the past-state block
    :param return_horizon: Steps of each neighbour's discounted return ``r^p``; ``None`` means
        ``trajectory_length``; ``"episode"`` uses the full discounted return of the neighbour's
        episode, known once that episode has ended (neighbours of open episodes count as invalid)
    :param neighbor_weighting: ``"softmin"``, ``"inverse"`` or ``"uniform"``
    :param temperature: Softmin temperature; ``None`` uses, per query, the mean of its own neighbour distances
    :param reward_key: ``"state_action"`` (paper) retrieves ``r^p`` with ``P_sa [s; a]``;
        ``"state"`` reuses the state-key neighbours
    :param use_past_state: Append the past-state block to the observations (False: expanded reward only)
    :param gamma: Discount of the neighbours' returns
    :param seed: Seed of the random projections (``None``: random)
    :param use_neighbor_cache: keep each slot's nearest neighbours up to date on ``add`` and read
        them when sampling (exact, and much faster than searching every sampled batch); False
        searches every batch by brute force (the reference the cache is tested against)
    :param retrieval: the :class:`~sb3_ersac.common.retrieval.EpisodicRetrieval` to write to and read
        from (ERSAC hands over its own); ``None`` builds one from the settings above
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        eta: float = 0.5,
        n_neighbors: int = 2,
        key_dim: int = 10,
        trajectory_length: int = 2,
        return_horizon: int | str | None = None,
        neighbor_weighting: str = "softmin",
        temperature: float | None = None,
        reward_key: str = "state_action",
        use_past_state: bool = True,
        gamma: float = 0.99,
        seed: int | None = None,
        use_neighbor_cache: bool = True,
        retrieval: EpisodicRetrieval | None = None,
    ) -> None:
        check_box_spaces("EpisodicReplayBuffer", observation_space, action_space)
        check_memory_usage("EpisodicReplayBuffer", optimize_memory_usage)
        super().__init__(buffer_size, observation_space, action_space, device, n_envs, False, handle_timeout_termination)
        obs_dim = int(np.prod(self.obs_shape))
        if retrieval is None:
            # SB3 keeps buffer_size // n_envs rows: the memory has the same rows, so successors and ring wraps agree.
            retrieval = EpisodicRetrieval.build(
                self.buffer_size, n_envs, obs_dim, self.action_dim, key_dim, gamma, seed, self.device, use_neighbor_cache,
                eta=eta, n_neighbors=n_neighbors, trajectory_length=trajectory_length, return_horizon=return_horizon,
                neighbor_weighting=neighbor_weighting, temperature=temperature, reward_key=reward_key,
                use_past_state=use_past_state,
            )  # fmt: skip
        memory = retrieval.memory
        if (memory.capacity, memory.n_columns, memory.obs_dim) != (self.buffer_size, n_envs, obs_dim):
            raise ValueError(
                f"The retrieval's memory has {memory.capacity} rows x {memory.n_columns} columns of {memory.obs_dim}-d "
                f"states; this buffer needs {self.buffer_size} x {n_envs} of {obs_dim}-d. Build it for this buffer."
            )
        self.retrieval = retrieval
        self._stats: dict[str, float] = {}
        self._n_stats = 0

    @property
    def memory(self) -> EpisodicMemory:  # type: ignore[override]
        return self.retrieval.memory

    def set_memory(self, memory: EpisodicMemory) -> None:
        self.retrieval.memory = memory

    @property
    def layout(self) -> PastBlockLayout:
        return self.retrieval.layout

    # ---------------------------------------------------------------- sampling
    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        if not self._claimed:
            raise ValueError(
                "This EpisodicReplayBuffer was loaded by the load_replay_buffer of an algorithm that does not expand "
                "its observations (SAC, say), whose networks cannot read its expanded samples: load it with "
                "ERSAC.load_replay_buffer, or that of the EpisodicExpansion algorithm that saved it."
            )
        # Same random draws as ReplayBuffer._get_samples, so seeded runs match stock SAC.
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        raw_next_obs = self.next_observations[batch_inds, env_indices, :]
        # a Box observation space: _normalize_obs gives back an array, never a dict
        observations = self.to_torch(cast(np.ndarray, self._normalize_obs(self.observations[batch_inds, env_indices, :], env)))
        next_observations = self.to_torch(cast(np.ndarray, self._normalize_obs(raw_next_obs, env)))
        actions = self.to_torch(self.actions[batch_inds, env_indices, :])
        dones = self.to_torch(
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1)
        )
        rewards = self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env))
        retrieval = self.retrieval
        if not retrieval.needed:
            return ReplayBufferSamples(observations, actions, next_observations, dones, rewards)

        start = time.perf_counter()
        memory = retrieval.memory
        slots = th.as_tensor(batch_inds * self.n_envs + env_indices, device=self.device)
        episode, step = memory.slot_meta(slots)
        stats: dict[str, float] = {}
        state_neighbors = None
        if retrieval.use_past_state:
            # s^p(s_t) excludes the slot itself and later; s^p(s_{t+1}) excludes step t+1 on.
            raw_next = th.as_tensor(raw_next_obs, dtype=th.float32, device=self.device)
            # The TD target multiplies every next-state term by (1 - done): a terminal next state
            # is not searched and gets an all-masked block.
            state_neighbors, next_neighbors = memory.slot_and_successor_neighbors(
                slots, raw_next, needed=dones.squeeze(1) == 0
            )
            observations = retrieval.past_state(observations, state_neighbors, episode, step)
            next_observations = retrieval.past_state(next_observations, next_neighbors, episode, step + 1)
            stats["neighbor_distance"], stats["valid_neighbors"] = self._distance_stats(state_neighbors)
        if retrieval.eta != 0:
            past_reward, reward_neighbors = retrieval.past_reward(slots, episode, step, state_neighbors, env)
            if state_neighbors is None:
                stats["neighbor_distance"], stats["valid_neighbors"] = self._distance_stats(reward_neighbors)
            stats["past_reward"] = past_reward.mean().item()
            expanded_rewards = rewards + retrieval.eta * past_reward.unsqueeze(1)  # r^e = r + eta r^p
            stats["reward_scale"] = (expanded_rewards.abs().mean() / rewards.abs().mean().clamp_min(1e-8)).item()
            rewards = expanded_rewards
        stats["retrieval_time_ms"] = (time.perf_counter() - start) * 1e3
        self._accumulate(stats)
        return ReplayBufferSamples(observations, actions, next_observations, dones, rewards)

    # --------------------------------------------------------------- acting
    def expand_observations(self, observations: np.ndarray) -> np.ndarray:
        """Act-time ``s^e`` (see :meth:`EpisodicRetrieval.expand_observations`)."""
        return self.retrieval.expand_observations(observations)

    # ------------------------------------------------------------------ stats
    @staticmethod
    def _distance_stats(neighbors: Neighbors) -> tuple[float, float]:
        valid = neighbors.valid
        mean_distance = (neighbors.distance[valid].mean().item()) if bool(valid.any()) else float("nan")
        return mean_distance, valid.float().mean().item()

    def _accumulate(self, stats: dict[str, float]) -> None:
        for name, value in stats.items():
            self._stats[name] = self._stats.get(name, 0.0) + value
        self._n_stats += 1

    def pop_retrieval_stats(self) -> dict[str, float]:
        """Means of the retrieval statistics since the last call, then reset."""
        n, stats = self._n_stats, self._stats
        self._stats, self._n_stats = {}, 0
        return {name: value / n for name, value in stats.items()} if n else {}
