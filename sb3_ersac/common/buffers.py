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
from sb3_ersac.common.transitions import EXTRA, READ


class MemoryReplayBuffer(ReplayBuffer):
    """An SB3 ``ReplayBuffer`` that also writes each added transition to ``self.memory``, an
    :class:`EpisodicMemory` with the same rows and env columns (set by the subclass).

    The memory reads this buffer's own arrays (raw, unnormalised: keys and returns never see
    ``VecNormalize``); nothing is stored twice.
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

    def buffer_arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in (*READ, *EXTRA)}

    def set_memory(self, memory: EpisodicMemory) -> None:
        """Use ``memory`` from now on, bound to this buffer's arrays. A memory that holds rows of its own (a
        loaded model's) refills this buffer with them first, and the buffer goes on writing after them, so
        training on after a load keeps every stored episode."""
        self._adopt(memory)
        self.memory = memory

    def _adopt(self, memory: EpisodicMemory) -> None:
        transitions = memory.transitions
        if not transitions.bound and memory.n_rows_written:
            if (memory.capacity, memory.n_columns) != (self.buffer_size, self.n_envs):
                raise ValueError(
                    f"The memory has {memory.capacity} rows x {memory.n_columns} columns; this buffer has "
                    f"{self.buffer_size} x {self.n_envs}. Relay it first (EpisodicMemory.relaid)."
                )
            rows = memory.n_rows_written
            self.observations[:rows] = transitions.observations[:rows].reshape(self.observations[:rows].shape)
            self.actions[:rows] = transitions.actions[:rows].reshape(self.actions[:rows].shape)
            self.rewards[:rows] = transitions.rewards[:rows]
            if transitions.next_observations is not None:
                self.next_observations[:rows] = transitions.next_observations[:rows].reshape(
                    self.next_observations[:rows].shape
                )
                self.dones[:rows] = transitions.dones[:rows]  # type: ignore[index]
                self.timeouts[:rows] = transitions.timeouts[:rows]  # type: ignore[index]
            else:  # saved without them: the next state is the successor's, an episode's last step a time-limit cut
                flat = memory.episode.reshape(-1)
                slots = np.arange(rows * self.n_envs)
                successor = memory.successor_slots(slots)
                follows = (flat[successor] == flat[slots]) & (
                    memory.step.reshape(-1)[successor] == memory.step.reshape(-1)[slots] + 1
                )
                observations = self.observations.reshape(self.buffer_size * self.n_envs, -1)
                next_flat = np.where(follows[:, None], observations[successor], observations[slots])
                self.next_observations[:rows] = next_flat.reshape(self.next_observations[:rows].shape)
                self.dones[:rows] = (~follows).reshape(rows, self.n_envs)
                self.timeouts[:rows] = (~follows).reshape(rows, self.n_envs)
            self.pos = memory.next_row
            self.full = rows == self.buffer_size
        memory.bind(self.buffer_arrays())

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
        self.memory.write(
            row,
            self.observations[row],
            self.actions[row],
            self.rewards[row],
            np.asarray(done, dtype=bool).reshape(self.n_envs),
        )


def restore_memory_of_loaded_buffer(model: Any, path: Any, buffer_class: type[MemoryReplayBuffer]) -> None:
    """After SB3's ``load_replay_buffer``: check the buffer's kind and start new episodes with the next
    transitions (those open at save time are closed without a return). The memory stays on the CPU, bound to
    the loaded buffer's arrays (pickled once with them)."""
    buffer = model.replay_buffer
    if not isinstance(buffer, buffer_class):
        saved = f"not an {buffer_class.__name__} saved by {type(model).__name__}"
        raise ValueError(f"{path} holds a {type(buffer).__name__}, {saved}.")
    buffer.claim()
    buffer.set_memory(buffer.memory)
    buffer.memory.start_new_episodes()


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
    :param device: PyTorch device of the samples (the memory and its search stay on the CPU, beside the arrays)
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
                self.buffer_size, n_envs, obs_dim, self.action_dim, key_dim, gamma, seed, use_neighbor_cache,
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
        self._adopt(memory)
        self._stats: dict[str, float] = {}
        self._n_stats = 0

    @property
    def memory(self) -> EpisodicMemory:  # type: ignore[override]
        return self.retrieval.memory

    def set_memory(self, memory: EpisodicMemory) -> None:
        self._adopt(memory)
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
        observations_np = cast(np.ndarray, self._normalize_obs(self.observations[batch_inds, env_indices, :], env))
        next_observations_np = cast(np.ndarray, self._normalize_obs(raw_next_obs, env))
        rewards_np = self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env)
        observations, next_observations = self.to_torch(observations_np), self.to_torch(next_observations_np)
        actions = self.to_torch(self.actions[batch_inds, env_indices, :])
        dones = self.to_torch(
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1)
        )
        rewards = self.to_torch(rewards_np)
        retrieval = self.retrieval
        if not retrieval.needed:
            return ReplayBufferSamples(observations, actions, next_observations, dones, rewards)

        start = time.perf_counter()
        memory = retrieval.memory
        slots = batch_inds * self.n_envs + env_indices
        episode, step = memory.slot_meta(slots)
        stats: dict[str, float] = {}
        state_neighbors = None
        if retrieval.use_past_state:
            # s^p(s_t) excludes the slot itself and later; s^p(s_{t+1}) excludes step t+1 on. The TD target
            # multiplies every next-state term by (1 - done): a terminal next state is not searched and gets an
            # all-masked block.
            not_done = (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])) == 0
            state_neighbors, next_neighbors = memory.slot_and_successor_neighbors(slots, raw_next_obs, needed=not_done)
            observations = self.to_torch(retrieval.past_state(observations_np, state_neighbors, episode, step))
            next_observations = self.to_torch(retrieval.past_state(next_observations_np, next_neighbors, episode, step + 1))
            stats["neighbor_distance"], stats["valid_neighbors"] = self._distance_stats(state_neighbors)
        if retrieval.eta != 0:
            past_reward, reward_neighbors = retrieval.past_reward(slots, episode, step, state_neighbors, env)
            if state_neighbors is None:
                stats["neighbor_distance"], stats["valid_neighbors"] = self._distance_stats(reward_neighbors)
            expanded = rewards_np[:, 0] + retrieval.eta * past_reward  # r^e = r + eta r^p
            stats["past_reward"] = float(past_reward.mean())
            stats["reward_scale"] = float(np.abs(expanded).mean() / max(float(np.abs(rewards_np).mean()), 1e-8))
            rewards = self.to_torch(expanded.reshape(-1, 1).astype(np.float32))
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
        mean_distance = float(neighbors.distance[valid].mean()) if valid.any() else float("nan")
        return mean_distance, float(valid.mean())

    def _accumulate(self, stats: dict[str, float]) -> None:
        for name, value in stats.items():
            self._stats[name] = self._stats.get(name, 0.0) + value
        self._n_stats += 1

    def pop_retrieval_stats(self) -> dict[str, float]:
        """Means of the retrieval statistics since the last call, then reset."""
        n, stats = self._n_stats, self._stats
        self._stats, self._n_stats = {}, 0
        return {name: value / n for name, value in stats.items()} if n else {}
