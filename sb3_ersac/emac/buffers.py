"""``EMACReplayBuffer``: SB3's replay buffer whose samples carry EMAC's memory value ``Q_mem``."""

from __future__ import annotations

import math
from typing import Any, NamedTuple, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecNormalize

from sb3_ersac.common.buffers import MemoryReplayBuffer
from sb3_ersac.common.checks import check_box_spaces, check_memory_usage, check_number, check_positive_int
from sb3_ersac.common.memory import EpisodicMemory, Neighbors
from sb3_ersac.common.retrieval import scale_returns_like_rewards

# Added to the shifted returns before the power, so the lowest-return slot keeps a small chance.
PRIORITY_EPS = 1e-6
TEMPERATURES = ("emac", "query")


class EMACReplayBufferSamples(NamedTuple):
    """SB3's ``ReplayBufferSamples`` (same fields, same order) plus EMAC's memory value.

    ``memory_values`` is ``Q_mem(s, a)``, shape ``(B, 1)``; ``memory_valid`` is 1.0 where at least
    one of the neighbours has a stored return and 0.0 where none has (``Q_mem`` is then 0 and the
    row must be left out of the memory loss).
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None  # always None: one-step transitions
    memory_values: th.Tensor
    memory_valid: th.Tensor


def is_valid_temperature(value: Any) -> bool:
    """``"emac"``, ``"query"`` or a finite positive number."""
    if isinstance(value, str):
        return value in TEMPERATURES
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    return number and 0 < value < math.inf


class EMACReplayBuffer(MemoryReplayBuffer):
    """Replay buffer that is also EMAC's episodic memory (Kuznetsov & Filchenkov, IJCAI 2021).

    On ``add`` each transition is written to an :class:`~sb3_ersac.common.memory.EpisodicMemory`
    keyed by ``P_sa [s; a]``; when an episode ends (terminal or time-limit truncation) the memory
    stores at each of its slots the discounted Monte-Carlo return from that step on (for a
    truncated episode, the partial return up to the cut), per env column.

    ``sample`` returns :class:`EMACReplayBufferSamples`: the usual transition batch plus
    ``Q_mem(s_t, a_t)``, the softmin-weighted mean of the stored returns of the transition's
    neighbours. The neighbours are, as in EMAC's public code, the transition's own slot (distance 0)
    and its ``n_neighbors - 1`` nearest other slots by ``P_sa [s; a]`` (``include_self=False``: the
    ``n_neighbors`` nearest other slots). Other slots of the transition's own episode from step t on
    are never neighbours (the memory's exclusion rule). A neighbour whose episode has not ended has
    no return: the weights are renormalised over the neighbours that have one, and a row where none
    has one gets ``memory_valid = 0``.

    With ``return_priority = beta > 0`` slots are drawn with probability proportional to
    ``(G - min G + 1e-6) ** beta`` over the slots with a stored return (EMAC's return-prioritised
    sampling); slots of episodes still running are not drawn (EMAC's code adds an episode to its
    buffer only once it ended), and until some episode has ended sampling is uniform. With
    ``beta = 0`` (default) sampling makes exactly the random draws of SB3's ``ReplayBuffer``.

    :param buffer_size: Max number of transitions (and memory slots) per env column
    :param observation_space: Observation space of the env (flat ``Box``)
    :param action_space: Action space (``Box``)
    :param device: PyTorch device of the samples and of the memory
    :param n_envs: Number of parallel environments (memory columns)
    :param optimize_memory_usage: Not supported; must be False
    :param handle_timeout_termination: Treat time-limit truncation as non-terminal in the TD target
    :param n_neighbors: Number K of stored returns averaged into ``Q_mem``
    :param key_dim: Size of the random-projection key ``P_sa [s; a]``
    :param return_priority: Exponent beta of return-prioritised sampling (0: uniform)
    :param include_self: Count the transition's own slot as its nearest neighbour (EMAC's code)
    :param temperature: Softmin temperature: ``"emac"`` (``1 / sqrt(key_dim)``, which on our
        N(0, 1/m) projections gives the weights of EMAC's untempered softmin on its N(0, 1) ones),
        ``"query"`` (per query, the mean of its own neighbour distances, as ERSAC) or a positive number
    :param gamma: Discount of the stored Monte-Carlo returns
    :param seed: Seed of the random projection (``None``: random)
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
        n_neighbors: int = 2,
        key_dim: int = 4,
        return_priority: float = 0.0,
        include_self: bool = True,
        temperature: float | str = "emac",
        gamma: float = 0.99,
        seed: int | None = None,
    ) -> None:
        check_box_spaces("EMACReplayBuffer", observation_space, action_space)
        check_memory_usage("EMACReplayBuffer", optimize_memory_usage)
        check_positive_int("n_neighbors", n_neighbors)
        check_positive_int("key_dim", key_dim)
        check_number("return_priority", return_priority, 0.0)
        if not is_valid_temperature(temperature):
            raise ValueError(f"temperature must be one of {TEMPERATURES} or a positive number; got {temperature!r}.")
        super().__init__(buffer_size, observation_space, action_space, device, n_envs, False, handle_timeout_termination)
        self.n_neighbors = int(n_neighbors)
        self.return_priority = float(return_priority)
        self.include_self = bool(include_self)
        self.temperature = temperature
        if seed is None:
            seed = int(np.random.default_rng().integers(2**31))
        # Other slots needed per query: K - 1 next to the own slot, or K.
        self.n_others = self.n_neighbors - 1 if self.include_self else self.n_neighbors
        # SB3 keeps buffer_size // n_envs rows: the memory has the same rows, so ring wraps agree.
        memory = EpisodicMemory(
            self.buffer_size,
            n_envs,
            int(np.prod(self.obs_shape)),
            self.action_dim,
            key_dim,
            gamma,
            seed,
            max(self.n_others, 1),
            ("state_action",) if self.n_others > 0 else (),
            ("state_action",) if self.n_others > 0 else (),  # with no other neighbour, nothing is searched
        )
        self.set_memory(memory)
        self._cdf: np.ndarray | None = None
        self._cdf_version: tuple | None = None

    # ---------------------------------------------------------------- sampling
    def sample(self, batch_size: int, env: VecNormalize | None = None) -> EMACReplayBufferSamples:  # type: ignore[override]
        # ReplayBuffer.sample ends in this class's _get_samples, so its batch is an EMACReplayBufferSamples.
        if self.return_priority == 0:  # SB3's draws: uniform over rows, then columns
            return cast(EMACReplayBufferSamples, super().sample(batch_size, env))
        slots = self.sample_slots(batch_size)
        if slots is None:  # no episode has ended yet
            return cast(EMACReplayBufferSamples, super().sample(batch_size, env))
        return self._get_samples(slots // self.n_envs, env, env_indices=slots % self.n_envs)

    def priorities(self) -> np.ndarray | None:
        """Sampling probability of every flat slot ``row * n_envs + column`` (None: no stored return yet)."""
        cdf = self._priority_cdf()
        return None if cdf is None else np.diff(cdf, prepend=0.0) / cdf[-1]

    def sample_slots(self, batch_size: int) -> np.ndarray | None:
        """Flat slots drawn with probability ``(G - min G + eps) ** beta`` (None: no stored return yet)."""
        cdf = self._priority_cdf()
        if cdf is None:
            return None
        draws = np.random.random_sample(batch_size) * cdf[-1]
        # A zero-probability slot has cdf[j] == cdf[j - 1], so "first cdf > u" never lands on it.
        return np.minimum(np.searchsorted(cdf, draws, side="right"), len(cdf) - 1)

    def _priority_cdf(self) -> np.ndarray | None:
        memory = self.memory
        # Over every slot: unwritten slots and slots of running episodes have no return (NaN) and
        # get probability 0, so the table changes only when an episode ends or a slot is overwritten.
        version = (id(memory), memory.next_episode_id, self.pos if self.full else -1)
        if version != self._cdf_version:
            returns = memory.episode_return[:, : self.n_envs].reshape(-1).astype(np.float64)
            known = ~np.isnan(returns)
            if known.any():
                priority = np.zeros_like(returns)
                priority[known] = (returns[known] - returns[known].min() + PRIORITY_EPS) ** self.return_priority
                self._cdf = np.cumsum(priority)
            else:
                self._cdf = None
            self._cdf_version = version
        return self._cdf

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None, env_indices: np.ndarray | None = None
    ) -> EMACReplayBufferSamples:
        if env_indices is None:  # same draw as ReplayBuffer._get_samples
            env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        # Box observations only (the memory refuses Dict spaces), so _normalize_obs returns an array here.
        data = (
            cast(np.ndarray, self._normalize_obs(self.observations[batch_inds, env_indices, :], env)),
            self.actions[batch_inds, env_indices, :],
            cast(np.ndarray, self._normalize_obs(self.next_observations[batch_inds, env_indices, :], env)),
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
        )
        observations, actions, next_observations, dones, rewards = (self.to_torch(array) for array in data)
        slots = batch_inds * self.memory.n_columns + env_indices
        values, valid = self.memory_values(slots)
        values = scale_returns_like_rewards(values, env)
        return EMACReplayBufferSamples(
            observations,
            actions,
            next_observations,
            dones,
            rewards,
            None,
            self.to_torch(values.reshape(-1, 1).astype(np.float32)),
            self.to_torch(valid.reshape(-1, 1).astype(np.float32)),
        )

    # ------------------------------------------------------------------ Q_mem
    def neighbors(self, slots: np.ndarray) -> Neighbors:
        """The neighbours whose returns make ``Q_mem`` for flat ``slots``: ``(B, n_neighbors)``."""
        slots = np.asarray(slots, np.int64)
        parts = []
        if self.include_self:
            ones = np.ones((len(slots), 1), dtype=bool)
            parts.append(Neighbors(slots.reshape(-1, 1), np.zeros(ones.shape), ones))
        if self.n_others > 0:
            others = self.memory.slot_neighbors(slots, "state_action")
            k = self.n_others
            parts.append(Neighbors(others.index[:, :k], others.distance[:, :k], others.valid[:, :k]))
        return Neighbors(
            index=np.concatenate([p.index for p in parts], axis=1),
            distance=np.concatenate([p.distance for p in parts], axis=1),
            valid=np.concatenate([p.valid for p in parts], axis=1),
        )

    def memory_values(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``Q_mem = sum_n w_n G_n`` over the neighbours with a stored return, and whether any has one."""
        neighbors = self.neighbors(slots)
        returns, valid = self.memory.stored_returns(neighbors)
        if self.temperature == "emac":
            temperature = 1.0 / math.sqrt(self.memory.key_dim)
        elif self.temperature == "query":
            temperature = None
        else:
            temperature = float(self.temperature)
        values = self.memory.weighted_sum(returns, neighbors, valid, "softmin", temperature)
        return values, np.asarray(valid.any(axis=1))
