"""``EpisodicRetrieval``: the one owner of what ERSAC reads from its episodic memory.

It holds the memory (storage, keys, lists, search), the layout of the past-state block and the
weighting. The algorithm builds it and hands it to its replay buffer: the buffer writes each stored
transition to ``retrieval.memory`` and asks for the expanded state and reward of sampled transitions;
``predict``, the callbacks and save/load talk to the retrieval directly, never to the replay buffer.
NumPy on the CPU (the memory's kernels): no Stable-Baselines3 import except the ``VecNormalize`` type. The buffer
moves its batch to the model's device as SB3 moves its own batches.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np
from stable_baselines3.common.vec_env import VecNormalize

from sb3_ersac.common.checks import check_number, check_positive_int
from sb3_ersac.common.memory import WEIGHTINGS, EpisodicMemory, KeyName, Neighbors
from sb3_ersac.common.past_block import PastBlockLayout

REWARD_KEYS = ("state_action", "state")
# Retrieval settings that ERSAC takes from replay_buffer_kwargs (it has no constructor argument for them).
RETRIEVAL_BUFFER_KWARGS = ("temperature", "use_neighbor_cache")


def reward_divisor(env: VecNormalize | None) -> float:
    """What ``VecNormalize.normalize_reward`` divides rewards by (1 without reward normalisation)."""
    if env is None or not env.norm_reward:
        return 1.0
    return math.sqrt(float(env.ret_rms.var) + env.epsilon)


def scale_returns_like_rewards(returns: np.ndarray, env: VecNormalize | None) -> np.ndarray:
    """Returns in the units of SB3's normalised rewards: divided by the same running return std as
    ``VecNormalize.normalize_reward``, without its clip (a clip bounds one reward, not a sum of them)."""
    return returns / reward_divisor(env)


class EpisodicRetrieval:
    """Expanded states ``s^e = [s ; s^p]`` and past rewards ``r^p`` from an :class:`EpisodicMemory`.

    :param memory: the episodic memory (its rows and env columns are the replay buffer's)
    :param eta: weight of the past reward, ``r^e = r + eta * r^p`` (0: no past reward)
    :param n_neighbors: K neighbours per query
    :param trajectory_length: steps d of each neighbour's trajectory in the past-state block
    :param return_horizon: steps of each neighbour's return; ``None``: ``trajectory_length``;
        ``"episode"``: the full discounted return of its episode, once that episode has ended
    :param neighbor_weighting: ``"softmin"``, ``"inverse"`` or ``"uniform"``
    :param temperature: softmin temperature; ``None``: per query, the mean of its own neighbour distances
    :param reward_key: ``"state_action"`` (paper) or ``"state"`` (reuse the past-state neighbours)
    :param use_past_state: whether observations get the past-state block
    """

    def __init__(
        self,
        memory: EpisodicMemory,
        eta: float = 0.5,
        n_neighbors: int = 2,
        trajectory_length: int = 2,
        return_horizon: int | str | None = None,
        neighbor_weighting: str = "softmin",
        temperature: float | None = None,
        reward_key: str = "state_action",
        use_past_state: bool = True,
    ) -> None:
        check_settings(eta, n_neighbors, trajectory_length, return_horizon, neighbor_weighting, temperature, reward_key)
        self.memory = memory
        self.eta = float(eta)
        self.n_neighbors = int(n_neighbors)
        self.trajectory_length = int(trajectory_length)
        self.return_horizon = trajectory_length if return_horizon is None else return_horizon
        self.neighbor_weighting = neighbor_weighting
        self.temperature = temperature
        self.reward_key = reward_key
        self.use_past_state = bool(use_past_state)
        self.layout = PastBlockLayout(memory.obs_dim, memory.action_dim, self.n_neighbors, self.trajectory_length)

    @classmethod
    def build(
        cls,
        capacity: int,
        n_envs: int,
        obs_dim: int,
        action_dim: int,
        key_dim: int = 10,
        gamma: float = 0.99,
        seed: int | None = None,
        use_neighbor_cache: bool = True,
        eta: float = 0.5,
        n_neighbors: int = 2,
        reward_key: str = "state_action",
        use_past_state: bool = True,
        **settings,
    ) -> EpisodicRetrieval:
        """A retrieval over a new, empty memory of ``capacity`` rows x ``n_envs`` columns.

        ``use_neighbor_cache`` keeps the per-slot neighbour lists of the keys that sampling needs; False searches
        every batch (the identity tests compare both).
        ``settings`` are the other arguments of :class:`EpisodicRetrieval`.
        """
        check_positive_int("key_dim", key_dim)
        check_positive_int("n_neighbors", n_neighbors)
        check_number("eta", eta)
        if seed is None:
            seed = int(np.random.default_rng().integers(2**31))
        needed: set[KeyName] = set()
        if use_past_state:
            needed.add("state")
        if eta != 0:
            needed.add(cast(KeyName, reward_key))
        key_names = tuple(sorted(needed)) or ("state",)  # act-time search needs one key even when nothing samples
        cached_keys = tuple(sorted(needed)) if use_neighbor_cache else ()
        memory = EpisodicMemory(
            capacity, n_envs, obs_dim, action_dim, key_dim, gamma, seed, int(n_neighbors), cached_keys, key_names
        )
        return cls(memory, eta, n_neighbors, reward_key=reward_key, use_past_state=use_past_state, **settings)

    @property
    def needed(self) -> bool:
        """Whether sampling changes anything (False: stock SAC samples)."""
        return self.eta != 0 or self.use_past_state

    # ---------------------------------------------------------------- sampling
    def past_state(
        self,
        observations: np.ndarray,
        neighbors: Neighbors,
        episode: np.ndarray | None,
        from_step: np.ndarray | None,
    ) -> np.ndarray:
        """``s^e = [s ; s^p]``: the neighbours' trajectories, cut where the query's episode reaches ``from_step``."""
        return self.memory.past_state(
            observations, neighbors, self.trajectory_length, self.neighbor_weighting, self.temperature, episode, from_step
        )

    def past_reward(
        self,
        slots: np.ndarray,
        episode: np.ndarray,
        step: np.ndarray,
        state_neighbors: Neighbors | None,
        env: VecNormalize | None,
    ) -> tuple[np.ndarray, Neighbors]:
        """``r^p = sum_n w_n G_n`` over the reward neighbours of stored slots, in the units SAC sees."""
        if self.reward_key == "state" and state_neighbors is not None:
            neighbors = state_neighbors
        else:
            neighbors = self.memory.slot_neighbors(slots, cast(KeyName, self.reward_key))
        return self._weighted_returns(neighbors, episode, step, env), neighbors

    def _weighted_returns(
        self, neighbors: Neighbors, episode: np.ndarray | None, step: np.ndarray | None, env: VecNormalize | None
    ) -> np.ndarray:
        """``sum_n w_n G_n``: the neighbours' returns over ``return_horizon``, cut where the query's episode
        reaches ``step``, weighted as the past-state block weights them."""
        memory = self.memory
        horizon = self.return_horizon
        if isinstance(horizon, str):  # "episode"
            returns, valid = memory.stored_returns(neighbors)
            returns = scale_returns_like_rewards(returns, env)
        else:
            clip = float(env.clip_reward) if env is not None and env.norm_reward else math.inf
            returns, valid = memory.discounted_returns(neighbors, horizon, episode, step, reward_divisor(env), clip)
        return memory.weighted_sum(returns, neighbors, valid, self.neighbor_weighting, self.temperature)

    # --------------------------------------------------------------- acting
    def expand_observations(self, observations: np.ndarray) -> np.ndarray:
        """Act-time ``s^e`` for env observations ``(n, obs_dim)`` (no exclusions: the memory never
        holds the current episode's future)."""
        memory = self.memory
        obs = np.asarray(observations, np.float32).reshape(-1, memory.obs_dim)
        neighbors = memory.nearest(memory.state_key(obs), "state", self.n_neighbors)
        return self.past_state(obs, neighbors, None, None)

    def past_reward_at(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``r^p`` of ``(s, a)`` pairs that are not in the memory, from the memory as it stands (no exclusions),
        in the task's reward units: what the critic's reward ``r + eta r^p`` would be at a visited pair.

        ``actions`` are the policy's scaled actions, as the replay buffer stores them."""
        memory = self.memory
        obs = np.asarray(observations).reshape(-1, memory.obs_dim)
        if self.reward_key == "state":
            keys = memory.state_key(obs)
        else:
            keys = memory.state_action_key(obs, np.asarray(actions).reshape(-1, memory.action_dim))
        neighbors = memory.nearest(keys, cast(KeyName, self.reward_key), self.n_neighbors)
        return self._weighted_returns(neighbors, None, None, None)


def retrieval_settings(retrieval: EpisodicRetrieval) -> dict:
    """The settings a model and its retrieval must agree on, as ERSAC names them."""
    memory = retrieval.memory
    return {
        "eta": retrieval.eta, "n_neighbors": retrieval.n_neighbors, "key_dim": memory.key_dim,
        "trajectory_length": retrieval.trajectory_length, "return_horizon": retrieval.return_horizon,
        "neighbor_weighting": retrieval.neighbor_weighting, "reward_key": retrieval.reward_key,
        "use_past_state": retrieval.use_past_state, "buffer_size": memory.capacity * memory.n_columns,
        "n_envs": memory.n_columns,
    }  # fmt: skip


def check_settings(
    eta: float,
    n_neighbors: int,
    trajectory_length: int,
    return_horizon: int | str | None,
    neighbor_weighting: str,
    temperature: float | None,
    reward_key: str,
) -> None:
    """Raise one sentence for the first retrieval setting that is out of its range."""
    check_number("eta", eta)
    check_positive_int("n_neighbors", n_neighbors)
    check_positive_int("trajectory_length", trajectory_length)
    if return_horizon is not None and return_horizon != "episode":
        check_positive_int("return_horizon", return_horizon)
    if neighbor_weighting not in WEIGHTINGS:
        raise ValueError(f"neighbor_weighting must be one of {WEIGHTINGS}; got {neighbor_weighting!r}.")
    if reward_key not in REWARD_KEYS:
        raise ValueError(f"reward_key must be one of {REWARD_KEYS}; got {reward_key!r}.")
    if temperature is not None and not (isinstance(temperature, (int, float)) and temperature > 0):
        raise ValueError(f"temperature must be a positive number or None; got {temperature!r}.")
