"""``EpisodicRetrieval``: the one owner of what ERSAC reads from its episodic memory.

It holds the memory (storage, keys, lists, search), the layout of the past-state block and the
weighting. The algorithm builds it and hands it to its replay buffer: the buffer writes each stored
transition to ``retrieval.memory`` and asks for the expanded state and reward of sampled transitions;
``predict``, the callbacks and save/load talk to the retrieval directly, never to the replay buffer.
Plain torch and NumPy: no Stable-Baselines3 import except the ``VecNormalize`` type.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecNormalize

from sb3_ersac.common.checks import check_number, check_positive_int
from sb3_ersac.common.memory import WEIGHTINGS, EpisodicMemory, KeyName, Neighbors, neighbor_weights
from sb3_ersac.common.past_block import PastBlockLayout

REWARD_KEYS = ("state_action", "state")
# Retrieval settings that ERSAC takes from replay_buffer_kwargs (it has no constructor argument for them).
RETRIEVAL_BUFFER_KWARGS = ("temperature", "use_neighbor_cache")


def scale_returns_like_rewards(returns: th.Tensor, env: VecNormalize | None) -> th.Tensor:
    """Returns in the units of SB3's normalised rewards: divided by the same running return std as
    ``VecNormalize.normalize_reward``, without its clip (a clip bounds one reward, not a sum of them)."""
    if env is None or not env.norm_reward:
        return returns
    return returns / math.sqrt(float(env.ret_rms.var) + env.epsilon)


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
        device: th.device | str = "cpu",
        use_neighbor_cache: bool = True,
        eta: float = 0.5,
        n_neighbors: int = 2,
        reward_key: str = "state_action",
        use_past_state: bool = True,
        **settings,
    ) -> EpisodicRetrieval:
        """A retrieval over a new, empty memory of ``capacity`` rows x ``n_envs`` columns.

        ``use_neighbor_cache`` keeps the per-slot neighbour lists (and search index) of the keys that
        sampling needs; False searches every batch by brute force (the reference it is tested against).
        ``settings`` are the other arguments of :class:`EpisodicRetrieval`.
        """
        check_positive_int("key_dim", key_dim)
        check_positive_int("n_neighbors", n_neighbors)
        check_number("eta", eta)
        if seed is None:
            seed = int(np.random.default_rng().integers(2**31))
        cached_keys: set[KeyName] = set()
        if use_neighbor_cache:
            if use_past_state:
                cached_keys.add("state")
            if eta != 0:
                cached_keys.add(cast(KeyName, reward_key))
        memory = EpisodicMemory(
            capacity, n_envs, obs_dim, action_dim, key_dim, gamma, seed, device, int(n_neighbors),
            tuple(sorted(cached_keys)),
        )  # fmt: skip
        return cls(memory, eta, n_neighbors, reward_key=reward_key, use_past_state=use_past_state, **settings)

    @property
    def needed(self) -> bool:
        """Whether sampling changes anything (False: stock SAC samples)."""
        return self.eta != 0 or self.use_past_state

    # ---------------------------------------------------------------- sampling
    def past_state(
        self, observations: th.Tensor, neighbors: Neighbors, episode: th.Tensor | None, from_step: th.Tensor | None
    ) -> th.Tensor:
        """``s^e = [s ; s^p]``: the neighbours' trajectories, cut where the query's episode reaches ``from_step``."""
        trajectories = self.memory.trajectories(neighbors, self.trajectory_length, episode, from_step)
        weights = neighbor_weights(neighbors.distance, neighbors.valid, self.neighbor_weighting, self.temperature)
        assert trajectories.observations is not None and trajectories.actions is not None  # with_states
        steps = th.cat([trajectories.observations, trajectories.actions], dim=-1)
        return self.layout.pack(observations, steps, trajectories.mask, weights)

    def past_reward(
        self,
        slots: th.Tensor,
        episode: th.Tensor,
        step: th.Tensor,
        state_neighbors: Neighbors | None,
        env: VecNormalize | None,
    ) -> tuple[th.Tensor, Neighbors]:
        """``r^p = sum_n w_n G_n`` over the reward neighbours of stored slots, in the units SAC sees."""
        memory = self.memory
        if self.reward_key == "state" and state_neighbors is not None:
            neighbors = state_neighbors
        else:
            neighbors = memory.slot_neighbors(slots, cast(KeyName, self.reward_key))
        return self._weighted_returns(neighbors, episode, step, env), neighbors

    def _weighted_returns(
        self, neighbors: Neighbors, episode: th.Tensor | None, step: th.Tensor | None, env: VecNormalize | None
    ) -> th.Tensor:
        """``sum_n w_n G_n``: the neighbours' returns over ``return_horizon``, cut where the query's episode
        reaches ``step``, weighted as the past-state block weights them."""
        memory = self.memory
        horizon = self.return_horizon
        if isinstance(horizon, str):  # "episode"
            returns, valid = memory.stored_returns(neighbors)
            returns = scale_returns_like_rewards(returns, env)
        else:
            trajectories = memory.trajectories(neighbors, horizon, episode, step, with_states=False)
            if env is not None and env.norm_reward:
                # Normalise each neighbour reward as SB3 normalises the sampled ones.
                normalized = env.normalize_reward(trajectories.rewards.cpu().numpy())
                trajectories.rewards = th.as_tensor(normalized, dtype=th.float32, device=memory.device)
            returns, valid = memory.discounted_returns(trajectories, horizon)
        weights = neighbor_weights(neighbors.distance, valid, self.neighbor_weighting, self.temperature)
        return (weights * returns).sum(dim=1)

    # --------------------------------------------------------------- acting
    def expand_observations(self, observations: np.ndarray) -> np.ndarray:
        """Act-time ``s^e`` for env observations ``(n, obs_dim)`` (no exclusions: the memory never
        holds the current episode's future)."""
        memory = self.memory
        obs = th.as_tensor(np.asarray(observations), dtype=th.float32, device=memory.device).reshape(-1, memory.obs_dim)
        neighbors = memory.nearest_to_new_states(memory.state_key(obs), self.n_neighbors)
        return self.past_state(obs, neighbors, None, None).cpu().numpy()

    def past_reward_at(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``r^p`` of ``(s, a)`` pairs that are not in the memory, from the memory as it stands (no exclusions),
        in the task's reward units: what the critic's reward ``r + eta r^p`` would be at a visited pair.

        ``actions`` are the policy's scaled actions, as the replay buffer stores them."""
        memory = self.memory
        obs = th.as_tensor(np.asarray(observations), dtype=th.float32, device=memory.device).reshape(-1, memory.obs_dim)
        act = th.as_tensor(np.asarray(actions), dtype=th.float32, device=memory.device).reshape(-1, memory.action_dim)
        if self.reward_key == "state":
            keys = memory.state_key(obs)
        else:
            keys = memory.state_action_key(obs, act)
        neighbors = memory.nearest(keys, cast(KeyName, self.reward_key), self.n_neighbors)
        return self._weighted_returns(neighbors, None, None, None).cpu().numpy().astype(np.float64)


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
