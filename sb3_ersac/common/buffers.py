"""``EpisodicReplayBuffer``: SB3's replay buffer that is also ERSAC's episodic memory."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_ersac.common.memory import WEIGHTINGS, EpisodicMemory, Neighbors, neighbor_weights
from sb3_ersac.common.past_block import PastBlockLayout

REWARD_KEYS = ("state_action", "state")


def check_box_spaces(algo: str, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise one clear sentence unless both spaces are flat ``Box`` spaces."""
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"{algo} needs a Box action space; got {action_space}. Use SB3's DQN or PPO for discrete actions.")
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(
            f"{algo} needs a Box observation space; got {observation_space}. "
            "Flatten Dict/Discrete observations with a gymnasium wrapper (e.g. FlattenObservation) first."
        )
    if len(observation_space.shape) != 1:
        raise ValueError(
            f"{algo} needs flat vector observations; got shape {observation_space.shape} (images are not supported). "
            "Wrap the env with gymnasium.wrappers.FlattenObservation or use a vector-state version of the task."
        )


def check_number(name: str, value: Any, low: float = -math.inf, high: float = math.inf) -> None:
    """Raise one sentence unless ``value`` is a finite real number in ``[low, high]``."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or not low <= value <= high:
        if math.isfinite(low) and math.isfinite(high):
            bounds = f" in [{low:g}, {high:g}]"
        elif math.isfinite(low):
            bounds = f" of at least {low:g}"
        else:
            bounds = ""
        raise ValueError(f"{name} must be a finite number{bounds}; got {value!r}.")


def check_memory_usage(algo: str, optimize_memory_usage: bool) -> None:
    """The memory needs every next observation, which SB3's memory-optimised buffer does not keep."""
    if optimize_memory_usage:
        raise ValueError(
            f"{algo} does not support optimize_memory_usage=True: the memory needs every next observation. "
            "Set optimize_memory_usage=False."
        )


def check_positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer of at least 1; got {value!r}.")


class MemoryReplayBuffer(ReplayBuffer):
    """An SB3 ``ReplayBuffer`` that also writes each added transition to ``self.memory``, an
    :class:`EpisodicMemory` with the same rows and env columns (set by the subclass).

    The memory gets the arrays as stored (raw, unnormalised): keys and returns never see
    ``VecNormalize``.
    """

    memory: EpisodicMemory

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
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
    ) -> None:
        check_box_spaces("EpisodicReplayBuffer", observation_space, action_space)
        check_memory_usage("EpisodicReplayBuffer", optimize_memory_usage)
        check_number("eta", eta)
        for name, value in (("n_neighbors", n_neighbors), ("key_dim", key_dim), ("trajectory_length", trajectory_length)):
            check_positive_int(name, value)
        if return_horizon is None:
            return_horizon = trajectory_length
        elif return_horizon != "episode":
            check_positive_int("return_horizon", return_horizon)
        if neighbor_weighting not in WEIGHTINGS:
            raise ValueError(f"neighbor_weighting must be one of {WEIGHTINGS}; got {neighbor_weighting!r}.")
        if reward_key not in REWARD_KEYS:
            raise ValueError(f"reward_key must be one of {REWARD_KEYS}; got {reward_key!r}.")
        if temperature is not None and not (isinstance(temperature, (int, float)) and temperature > 0):
            raise ValueError(f"temperature must be a positive number or None; got {temperature!r}.")
        super().__init__(buffer_size, observation_space, action_space, device, n_envs, False, handle_timeout_termination)

        self.eta = float(eta)
        self.n_neighbors = int(n_neighbors)
        self.trajectory_length = int(trajectory_length)
        self.return_horizon = return_horizon
        self.neighbor_weighting = neighbor_weighting
        self.temperature = temperature
        self.reward_key = reward_key
        self.use_past_state = use_past_state
        if seed is None:
            seed = int(np.random.default_rng().integers(2**31))
        obs_dim = int(np.prod(self.obs_shape))
        cached_keys: tuple[str, ...] = ()
        if use_neighbor_cache:
            needed = {"state"} if use_past_state else set()
            if self.eta != 0:
                needed.add(reward_key)
            cached_keys = tuple(sorted(needed))
        # SB3 keeps buffer_size // n_envs rows: the memory has the same rows, so successors and ring wraps agree.
        self.memory = EpisodicMemory(
            self.buffer_size, n_envs, obs_dim, self.action_dim, key_dim, gamma, seed, self.device, self.n_neighbors,
            cached_keys,
        )  # fmt: skip
        self.layout = PastBlockLayout(obs_dim, self.action_dim, self.n_neighbors, self.trajectory_length)
        self._stats: dict[str, float] = {}
        self._n_stats = 0

    # ---------------------------------------------------------------- sampling
    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        # Same random draws as ReplayBuffer._get_samples, so seeded runs match stock SAC.
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        raw_next_obs = self.next_observations[batch_inds, env_indices, :]
        observations = self.to_torch(self._normalize_obs(self.observations[batch_inds, env_indices, :], env))
        next_observations = self.to_torch(self._normalize_obs(raw_next_obs, env))
        actions = self.to_torch(self.actions[batch_inds, env_indices, :])
        dones = self.to_torch(
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1)
        )
        rewards = self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env))
        if self.eta == 0 and not self.use_past_state:
            return ReplayBufferSamples(observations, actions, next_observations, dones, rewards)

        start = time.perf_counter()
        memory = self.memory
        slots = th.as_tensor(batch_inds * self.n_envs + env_indices, device=self.device)
        episode, step = memory.slot_meta(slots)
        stats: dict[str, float] = {}
        state_neighbors = None
        if self.use_past_state:
            # s^p(s_t) excludes the slot itself and later; s^p(s_{t+1}) excludes step t+1 on.
            state_neighbors = memory.slot_neighbors(slots, "state")
            observations = self._past_state(observations, state_neighbors, episode, step)
            raw_next = th.as_tensor(raw_next_obs, dtype=th.float32, device=self.device)
            # The TD target multiplies every next-state term by (1 - done): a terminal next state
            # is not searched and gets an all-masked block.
            next_neighbors = memory.successor_neighbors(slots, raw_next, needed=dones.squeeze(1) == 0)
            next_observations = self._past_state(next_observations, next_neighbors, episode, step + 1)
            stats["neighbor_distance"], stats["valid_neighbors"] = self._distance_stats(state_neighbors)
        if self.eta != 0:
            past_reward, reward_neighbors = self._past_reward(slots, episode, step, state_neighbors, env)
            if state_neighbors is None:
                stats["neighbor_distance"], stats["valid_neighbors"] = self._distance_stats(reward_neighbors)
            stats["past_reward"] = past_reward.mean().item()
            expanded_rewards = rewards + self.eta * past_reward.unsqueeze(1)  # r^e = r + eta r^p
            stats["reward_scale"] = (expanded_rewards.abs().mean() / rewards.abs().mean().clamp_min(1e-8)).item()
            rewards = expanded_rewards
        stats["retrieval_time_ms"] = (time.perf_counter() - start) * 1e3
        self._accumulate(stats)
        return ReplayBufferSamples(observations, actions, next_observations, dones, rewards)

    def _past_state(
        self, observations: th.Tensor, neighbors: Neighbors, episode: th.Tensor | None, from_step: th.Tensor | None
    ) -> th.Tensor:
        """``s^e = [s ; s^p]``: the neighbours' trajectories, cut where the query's episode reaches ``from_step``."""
        trajectories = self.memory.trajectories(neighbors, self.trajectory_length, episode, from_step)
        weights = neighbor_weights(neighbors.distance, neighbors.valid, self.neighbor_weighting, self.temperature)
        steps = th.cat([trajectories.observations, trajectories.actions], dim=-1)
        return self.layout.pack(observations, steps, trajectories.mask, weights)

    def _past_reward(
        self,
        slots: th.Tensor,
        episode: th.Tensor,
        step: th.Tensor,
        state_neighbors: Neighbors | None,
        env: VecNormalize | None,
    ) -> tuple[th.Tensor, Neighbors]:
        """``r^p = sum_n w_n G_n`` over the reward neighbours of each sampled transition."""
        memory = self.memory
        if self.reward_key == "state" and state_neighbors is not None:
            neighbors = state_neighbors
        else:
            neighbors = memory.slot_neighbors(slots, self.reward_key)
        if self.return_horizon == "episode":
            returns, valid = memory.stored_returns(neighbors)
            if env is not None and env.norm_reward:
                returns = returns / math.sqrt(float(env.ret_rms.var) + env.epsilon)
        else:
            trajectories = memory.trajectories(neighbors, self.return_horizon, episode, step, with_states=False)
            if env is not None and env.norm_reward:
                # Normalise each neighbour reward as SB3 normalises the sampled ones.
                normalized = env.normalize_reward(trajectories.rewards.cpu().numpy())
                trajectories.rewards = th.as_tensor(normalized, dtype=th.float32, device=self.device)
            returns, valid = memory.discounted_returns(trajectories, self.return_horizon)
        weights = neighbor_weights(neighbors.distance, valid, self.neighbor_weighting, self.temperature)
        return (weights * returns).sum(dim=1), neighbors

    # --------------------------------------------------------------- acting
    def expand_observations(self, observations: np.ndarray) -> np.ndarray:
        """Act-time ``s^e`` for env observations ``(n, obs_dim)`` (no exclusions: the memory
        never holds the current episode's future)."""
        obs = th.as_tensor(np.asarray(observations), dtype=th.float32, device=self.device).reshape(-1, self.layout.obs_dim)
        neighbors = self.memory.nearest(self.memory.state_key(obs), "state", self.n_neighbors)
        return self._past_state(obs, neighbors, None, None).cpu().numpy()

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
