"""The episodic memory: random-projection keys, exact k-NN, trajectories and returns.

No Stable-Baselines3: the replay buffers of ERSAC and EMAC own one of these, bind it to their own arrays
and write each stored row to it. Slots mirror the replay buffer: ``(row, column)`` with ``row`` the ring
position and ``column`` the env index; a *flat* slot index is ``row * n_columns + column``. NumPy on the
CPU, whatever the model's device; the hot paths are numba kernels (:mod:`~sb3_ersac.common.knn`,
:mod:`~sb3_ersac.common.neighbor_lists`, :mod:`~sb3_ersac.common.gather`).

The parts, one idea each: :class:`~sb3_ersac.common.transitions.Transitions` (what is read, the buffer's own
arrays), :class:`~sb3_ersac.common.episodes.Episodes` (episode ids, steps, returns), one key table per key
kind with its :class:`~sb3_ersac.common.knn.KeyTree` and, for the kinds sampling reads, its
:class:`~sb3_ersac.common.neighbor_lists.NeighborLists`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal, cast

import numpy as np
import torch as th
from numba import njit

from sb3_ersac.common.episodes import Episodes
from sb3_ersac.common.gather import (
    WEIGHTINGS,
    _pack,
    _returns,
    _weighted_sum,
    neighbor_weights,
    weighting_code,
)
from sb3_ersac.common.knn import KeyTree
from sb3_ersac.common.neighbor_lists import NeighborLists
from sb3_ersac.common.transitions import EXTRA, READ, Transitions

KeyName = Literal["state", "state_action"]
KEY_NAMES: tuple[KeyName, ...] = ("state", "state_action")
# Version of state_dict's layout (lists with squared bounds and no distances).
_FORMAT = 2

__all__ = ["KEY_NAMES", "WEIGHTINGS", "EpisodicMemory", "KeyName", "Neighbors", "neighbor_weights"]


@dataclass
class Neighbors:
    """K nearest slots per query. Shapes ``(B, K)``; sorted by distance, invalid entries last."""

    index: np.ndarray  # flat slot index (int64), 0 where invalid
    distance: np.ndarray  # exact L2 distance in key space (float64), inf where invalid
    valid: np.ndarray  # bool

    @classmethod
    def of(cls, index: np.ndarray, distance: np.ndarray) -> Neighbors:
        valid = index >= 0
        return cls(np.where(valid, index, 0), distance, valid)

    def rows(self, rows: slice | np.ndarray) -> Neighbors:
        return Neighbors(self.index[rows], self.distance[rows], self.valid[rows])


@njit(cache=True)
def _project(observations, actions, projection, out):
    """``P [s; a]`` per row (``actions`` may have no columns), in float64 from float32 inputs, in a fixed
    order: the same state gives the same key whether it is stored or queried, alone or in a batch."""
    obs_dim, action_dim = observations.shape[1], actions.shape[1]
    for b in range(observations.shape[0]):
        for m in range(projection.shape[1]):
            total = 0.0
            for i in range(obs_dim):
                total += np.float64(np.float32(observations[b, i])) * np.float64(projection[i, m])
            for i in range(action_dim):
                total += np.float64(np.float32(actions[b, i])) * np.float64(projection[obs_dim + i, m])
            out[b, m] = total


class EpisodicMemory:
    """Fixed-capacity ring of transitions with Gaussian random-projection keys.

    :param capacity: number of rows (the replay buffer's ``buffer_size``)
    :param n_columns: number of env columns (the replay buffer's ``n_envs``)
    :param obs_dim: size of the flat observation
    :param action_dim: size of the flat action
    :param key_dim: size ``m`` of both keys; projection entries are drawn from N(0, 1/m)
    :param gamma: discount of the stored returns
    :param seed: seed of the projections
    :param n_neighbors: K of the neighbour lists
    :param cached_keys: keys whose per-slot K-nearest lists are kept exact on every write, so sampling
        reads them instead of searching (``()``: every sample searches)
    :param key_names: the keys stored and searchable (default: both; ``cached_keys`` are among them)
    """

    def __init__(
        self,
        capacity: int,
        n_columns: int,
        obs_dim: int,
        action_dim: int,
        key_dim: int = 10,
        gamma: float = 0.99,
        seed: int = 0,
        n_neighbors: int = 2,
        cached_keys: tuple[KeyName, ...] = (),
        key_names: tuple[KeyName, ...] | None = None,
    ) -> None:
        self.capacity = capacity
        self.n_columns = n_columns
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.key_dim = key_dim
        self.gamma = gamma
        self.n_neighbors = int(n_neighbors)
        self.cached_keys = tuple(cached_keys)
        self.key_names: tuple[KeyName, ...] = tuple(key_names) if key_names is not None else KEY_NAMES
        if not set(self.cached_keys) <= set(self.key_names):
            raise ValueError(f"cached_keys {self.cached_keys} must be among key_names {self.key_names}.")

        generator = th.Generator().manual_seed(int(seed))
        std = 1.0 / math.sqrt(key_dim)
        # P_s and P_sa of the paper (section 3.2), fixed for the life of the memory.
        self.state_projection = (th.randn(obs_dim, key_dim, generator=generator) * std).numpy()
        self.state_action_projection = (th.randn(obs_dim + action_dim, key_dim, generator=generator) * std).numpy()

        self.transitions = Transitions(capacity, n_columns, obs_dim, action_dim)
        self.episodes = Episodes(capacity, n_columns, gamma)
        n_slots = capacity * n_columns
        self.key_tables = {name: np.zeros((n_slots, key_dim), np.float32) for name in self.key_names}
        self.lists = {name: NeighborLists(self.key_tables[name], self.n_neighbors) for name in self.cached_keys}
        self.trees = {
            name: self.lists[name].tree if name in self.lists else KeyTree(self.key_tables[name]) for name in self.key_names
        }
        self.n_rows_written = 0  # rows [0, n_rows_written) hold data: the ring fills in order
        self.next_row = 0  # the row the next write goes to (the replay buffer's pos)
        self._deferred = False

    # ------------------------------------------------------------------ tables
    @property
    def n_slots(self) -> int:
        """Number of slots that hold data."""
        return self.n_rows_written * self.n_columns

    @property
    def episode(self) -> np.ndarray:
        """``(capacity, n_columns)`` episode id per slot (-1: never written)."""
        return self.episodes.episode

    @property
    def step(self) -> np.ndarray:
        return self.episodes.step

    @property
    def episode_return(self) -> np.ndarray:
        """``(capacity, n_columns)`` discounted return from each slot's step on; NaN while its episode runs."""
        return self.episodes.episode_return

    @property
    def next_episode_id(self) -> int:
        return self.episodes.next_episode_id

    @property
    def observations(self) -> np.ndarray:
        return self.transitions.observations

    @property
    def actions(self) -> np.ndarray:
        return self.transitions.actions

    @property
    def rewards(self) -> np.ndarray:
        return self.transitions.rewards

    def bind(self, arrays: dict[str, np.ndarray]) -> None:
        """Read a replay buffer's arrays (SB3's names) in place from now on; see :class:`Transitions`."""
        self.transitions.bind(arrays)

    def slot_meta(self, flat_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Episode id and step of flat slot indices."""
        flat_index = np.asarray(flat_index)
        return self.episodes.episode.reshape(-1)[flat_index], self.episodes.step.reshape(-1)[flat_index]

    def keys(self, key: KeyName) -> np.ndarray:
        """All stored keys of one kind, flat: ``(n_slots, key_dim)``."""
        return self.key_tables[key][: self.n_slots]

    # ------------------------------------------------------------------ writing
    def state_key(self, observations: np.ndarray) -> np.ndarray:
        """``k = P_s s`` for observations ``(n, obs_dim)``: ``(n, key_dim)`` float32."""
        observations = np.asarray(observations).reshape(-1, self.obs_dim)
        out = np.empty((len(observations), self.key_dim), np.float32)
        _project(observations, np.zeros((len(observations), 0), np.float32), self.state_projection, out)
        return out

    def state_action_key(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``h = P_sa [s; a]``."""
        observations = np.asarray(observations).reshape(-1, self.obs_dim)
        actions = np.asarray(actions).reshape(-1, self.action_dim)
        out = np.empty((len(observations), self.key_dim), np.float32)
        _project(observations, actions, self.state_action_projection, out)
        return out

    def write(self, row: int, observations, actions, rewards, episode_ends) -> None:
        """Store one transition per column at ``row`` (the replay buffer's ``pos``).

        :param observations: ``(n, obs_dim)``, raw (unnormalised) states, ``n <= n_columns``
        :param actions: ``(n, action_dim)``, as the replay buffer stores them
        :param rewards: ``(n,)``
        :param episode_ends: ``(n,)`` bool, terminal or truncated after this step
        """
        observations = np.asarray(observations).reshape(-1, self.obs_dim)
        actions = np.asarray(actions).reshape(-1, self.action_dim)
        n = len(observations)  # a memory loaded from a model trained with more envs keeps its extra columns
        self.transitions.put(row, observations, actions, np.asarray(rewards, np.float32))
        self.episodes.start(row, n)
        slots = np.arange(row * self.n_columns, row * self.n_columns + n, dtype=np.int64)
        episode, step = self.episodes.episode.reshape(-1), self.episodes.step.reshape(-1)
        for name in self.key_names:
            keys = self.state_key(observations) if name == "state" else self.state_action_key(observations, actions)
            if self._deferred:
                self.key_tables[name][slots] = keys
            elif name in self.lists:
                self.lists[name].write(slots, keys, episode, step)
            else:
                tree = self.trees[name]
                for slot in slots:
                    tree.remove(int(slot))
                self.key_tables[name][slots] = keys
                for slot in slots:
                    tree.insert(int(slot))
                if tree.needs_rebuild():
                    tree.rebuild(np.flatnonzero(tree.node_of >= 0))
        self.n_rows_written = max(self.n_rows_written, row + 1)
        self.next_row = (row + 1) % self.capacity
        self.episodes.end(row, n, np.asarray(episode_ends, bool).reshape(n), self.transitions.rewards)

    def start_new_episodes(self) -> None:
        """Close every open episode without a return (used after loading a saved memory)."""
        self.episodes.start_new_episodes()

    @contextmanager
    def deferred_cache_updates(self) -> Iterator[None]:
        """Write many transitions without keeping trees and lists, then build them in one pass (for
        pre-filling a large memory: far cheaper than one update per write)."""
        self._deferred = True
        try:
            yield
        finally:
            self._deferred = False
            self.rebuild_neighbor_cache()

    def rebuild_neighbor_cache(self) -> None:
        """Build every tree and list afresh over the stored slots."""
        slots = np.arange(self.n_slots, dtype=np.int64)
        slots = slots[self.episodes.episode.reshape(-1)[slots] >= 0]
        episode, step = self.episodes.episode.reshape(-1), self.episodes.step.reshape(-1)
        for name in self.key_names:
            if name in self.lists:
                self.lists[name].rebuild(slots, episode, step)
            else:
                self.trees[name].rebuild(slots)

    # ---------------------------------------------------------------- retrieval
    def nearest(
        self,
        queries: np.ndarray,
        key: KeyName,
        k: int,
        exclude_episode: np.ndarray | None = None,
        exclude_from_step: np.ndarray | None = None,
    ) -> Neighbors:
        """Exact L2 k-NN of ``queries`` ``(B, key_dim)`` over the stored keys.

        A slot of episode ``exclude_episode[b]`` at step ``>= exclude_from_step[b]`` is not a candidate for
        query ``b`` (the query's own slot and its episode's future). Exclusions are applied before the K
        nearest are chosen; ties go to the lower slot index."""
        episode, step = self.episodes.episode.reshape(-1), self.episodes.step.reshape(-1)
        index, distance = self.trees[key].search(queries, k, episode, step, exclude_episode, exclude_from_step)
        return Neighbors.of(index, distance)

    def slot_neighbors(self, slots: np.ndarray, key: KeyName) -> Neighbors:
        """The K nearest of stored slots (flat indices), excluding each slot and its episode's later slots:
        read from the lists where the key has them, else searched."""
        slots = np.asarray(slots, np.int64)
        if key in self.lists:
            return Neighbors.of(*self.lists[key].read(slots))
        episode, step = self.slot_meta(slots)
        return self.nearest(self.key_tables[key][slots], key, self.n_neighbors, episode, step)

    def successor_slots(self, slots: np.ndarray) -> np.ndarray:
        """The slot one row later in the same column, around the ring."""
        n_cols = self.n_columns
        return ((slots // n_cols + 1) % self.capacity) * n_cols + slots % n_cols

    def slot_and_successor_neighbors(
        self, slots: np.ndarray, next_observations: np.ndarray, needed: np.ndarray | None = None
    ) -> tuple[Neighbors, Neighbors]:
        """State-key neighbours of each slot, and of its next state with its episode from step t+1 on excluded.

        Where the successor slot is stored (same episode, next step) its state is the next state and its own
        list is the answer; at episode ends and at the newest slot the next state is not stored and is
        searched, for the rows where ``needed`` (default: all) is True; the others come back invalid."""
        slots = np.asarray(slots, np.int64)
        successor = self.successor_slots(slots)
        both = self.slot_neighbors(np.concatenate([slots, successor]), "state")
        n = len(slots)
        own, successors = both.rows(slice(0, n)), both.rows(slice(n, None))
        episode, step = self.slot_meta(slots)
        successor_episode, successor_step = self.slot_meta(successor)
        stored = (successor_episode == episode) & (successor_step == step + 1)
        successors.valid &= stored[:, None]
        successors.distance[~successors.valid] = np.inf
        search = ~stored if needed is None else ~stored & np.asarray(needed, bool)
        missing = np.flatnonzero(search)
        if len(missing):
            keys = self.state_key(np.asarray(next_observations).reshape(n, -1)[missing])
            found = self.nearest(keys, "state", self.n_neighbors, episode[missing], step[missing] + 1)
            successors.index[missing], successors.distance[missing] = found.index, found.distance
            successors.valid[missing] = found.valid
        return own, successors

    def past_state(
        self,
        state: np.ndarray,
        neighbors: Neighbors,
        length: int,
        weighting: str = "softmin",
        temperature: float | None = None,
        cut_episode: np.ndarray | None = None,
        cut_from_step: np.ndarray | None = None,
    ) -> np.ndarray:
        """``s^e = [s ; steps ; mask ; weights]`` ``(B, obs_dim + block)`` float32, the layout of
        :class:`~sb3_ersac.common.past_block.PastBlockLayout`: ``length`` steps of each neighbour's own episode,
        masked at its end, at overwritten rows and where it reaches episode ``cut_episode[b]`` at step
        ``>= cut_from_step[b]`` (the query's own future)."""
        state = np.asarray(state).reshape(-1, self.obs_dim)
        batch, k = neighbors.index.shape
        cut_episode, cut_from_step = self._cut(batch, cut_episode, cut_from_step)
        size = self.obs_dim + k * length * (self.obs_dim + self.action_dim) + k * length + k
        out = np.empty((batch, size), np.float32)
        _pack(
            state, self.transitions.flat("observations"), self.transitions.flat("actions"),
            self.episodes.episode.reshape(-1), self.episodes.step.reshape(-1), neighbors.index, neighbors.distance,
            neighbors.valid, cut_episode, cut_from_step, length, self.n_columns, weighting_code(weighting),
            0.0 if temperature is None else float(temperature), out,
        )  # fmt: skip
        return out

    def discounted_returns(
        self,
        neighbors: Neighbors,
        horizon: int,
        cut_episode: np.ndarray | None = None,
        cut_from_step: np.ndarray | None = None,
        reward_divisor: float = 1.0,
        reward_clip: float = math.inf,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``G_n = sum_{j < horizon} gamma^j r_{n+j}`` over each neighbour's valid steps (trajectory masked as in
        :meth:`past_state`), each reward divided by ``reward_divisor`` and clipped at ``reward_clip`` as SB3
        normalises rewards; ``(B, K)`` and validity (the neighbour's first step)."""
        batch, k = neighbors.index.shape
        cut_episode, cut_from_step = self._cut(batch, cut_episode, cut_from_step)
        returns = np.empty((batch, k), np.float64)
        valid = np.empty((batch, k), np.bool_)
        _returns(
            self.transitions.flat("rewards"), self.episodes.episode.reshape(-1), self.episodes.step.reshape(-1),
            neighbors.index, neighbors.valid, cut_episode, cut_from_step, int(horizon), self.n_columns,
            float(self.gamma), float(reward_divisor), float(reward_clip), returns, valid,
        )  # fmt: skip
        return returns, valid

    def stored_returns(self, neighbors: Neighbors) -> tuple[np.ndarray, np.ndarray]:
        """Full discounted episode returns of the neighbours; invalid while their episode is open."""
        value = self.episodes.episode_return.reshape(-1)[neighbors.index].astype(np.float64)
        valid = neighbors.valid & ~np.isnan(value)
        return np.nan_to_num(value, nan=0.0), valid

    @staticmethod
    def weighted_sum(
        values: np.ndarray,
        neighbors: Neighbors,
        valid: np.ndarray,
        weighting: str = "softmin",
        temperature: float | None = None,
    ) -> np.ndarray:
        """``sum_n w_n v_n`` ``(B,)`` float64, the weights over the neighbours' distances renormalised over
        ``valid``."""
        out = np.empty(len(values), np.float64)
        _weighted_sum(
            np.ascontiguousarray(values, np.float64), neighbors.distance, np.ascontiguousarray(valid),
            weighting_code(weighting), 0.0 if temperature is None else float(temperature), out,
        )  # fmt: skip
        return out

    @staticmethod
    def _cut(batch: int, episode: np.ndarray | None, from_step: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        if episode is None or from_step is None:
            return np.full(batch, -2, np.int64), np.zeros(batch, np.int64)
        return np.ascontiguousarray(episode, np.int64), np.ascontiguousarray(from_step, np.int64)

    # ---------------------------------------------------------------- save/load
    def state_dict(self) -> dict[str, th.Tensor | int | float | str]:
        """The written rows and everything retrieval needs, as CPU tensors holding only those rows (so a saved
        file grows with what is stored, not with the capacity). With the buffer's arrays bound, their next
        observations, dones and timeouts come too, so training can go on from the saved rows."""
        rows, n_slots = self.n_rows_written, self.n_slots
        arrays = self.transitions.rows(rows)
        arrays["episode"] = np.array(self.episodes.episode[:rows])
        arrays["step"] = np.array(self.episodes.step[:rows])
        arrays["episode_return"] = np.array(self.episodes.episode_return[:rows])
        for name in self.key_names:
            arrays[f"{name}_keys"] = np.array(self.key_tables[name][:n_slots])
        for name, lists in self.lists.items():
            arrays[f"cache_index_{name}"] = np.array(lists.index[:n_slots])
            arrays[f"cache_bound_{name}"] = np.array(lists.bound[:n_slots])
            arrays[f"cache_bound_slot_{name}"] = np.array(lists.bound_slot[:n_slots])
        tensors: dict[str, th.Tensor | int | float | str] = {
            name: th.from_numpy(np.ascontiguousarray(value)) for name, value in arrays.items()
        }
        tensors["state_projection"] = th.from_numpy(self.state_projection.copy())
        tensors["state_action_projection"] = th.from_numpy(self.state_action_projection.copy())
        return {
            **tensors,
            "format": _FORMAT,
            "capacity": self.capacity,
            "n_columns": self.n_columns,
            "gamma": self.gamma,
            "next_episode_id": self.episodes.next_episode_id,
            "next_row": self.next_row,
            "n_neighbors": self.n_neighbors,
            "cached_keys": ",".join(self.cached_keys),
            "key_names": ",".join(self.key_names),
        }

    def _empty_like(self, capacity: int, n_columns: int) -> EpisodicMemory:
        memory = EpisodicMemory(
            capacity, n_columns, self.obs_dim, self.action_dim, self.key_dim, self.gamma, 0, self.n_neighbors,
            self.cached_keys, self.key_names,
        )  # fmt: skip
        memory.state_projection = self.state_projection.copy()
        memory.state_action_projection = self.state_action_projection.copy()
        return memory

    def relaid(self, capacity: int, n_columns: int) -> EpisodicMemory:
        """The same transitions in another layout (``capacity`` rows x ``n_columns`` env columns), for a model
        that goes on training with another ``n_envs`` than it was saved with: a memory of its own arrays.

        The stored slots, oldest first (by episode, then step), are poured into the new columns in equal
        contiguous runs, so every written row is full; the oldest slots that do not fit are left out. Keys,
        episodes, steps and returns are copied; trees and lists are built afresh."""
        episode, step = self.episodes.episode.reshape(-1), self.episodes.step.reshape(-1)
        slots = np.flatnonzero(episode[: self.n_slots] >= 0)
        order = np.lexsort((step[slots], episode[slots]))
        slots = slots[order]
        rows = min(capacity, len(slots) // n_columns)
        slots = slots[len(slots) - rows * n_columns :]
        memory = self._empty_like(capacity, n_columns)
        grid = slots.reshape(n_columns, rows).T  # run c of the stream fills column c, top to bottom
        arrays = {}
        for name in (*READ, *EXTRA):
            if getattr(self.transitions, name) is not None:
                flat = getattr(self.transitions, name).reshape(self.capacity * self.n_columns, -1)
                arrays[name] = flat[grid].reshape(rows, n_columns, *getattr(self.transitions, name).shape[2:])
        memory.transitions.load_rows(arrays)
        memory.episodes.episode[:rows] = episode[grid]
        memory.episodes.step[:rows] = step[grid]
        memory.episodes.episode_return[:rows] = self.episodes.episode_return.reshape(-1)[grid]
        for name in self.key_names:
            memory.key_tables[name][: rows * n_columns] = self.key_tables[name][grid.reshape(-1)]
        memory.n_rows_written = rows
        memory.next_row = rows % capacity
        memory.episodes.next_episode_id = self.episodes.next_episode_id
        memory.start_new_episodes()
        memory.rebuild_neighbor_cache()
        return memory

    @classmethod
    def from_state_dict(cls, state: dict) -> EpisodicMemory:
        """Rebuild a memory saved by :meth:`state_dict`, holding its own copy of the saved rows; every episode
        starts afresh."""
        numpy = {name: value.numpy() for name, value in state.items() if isinstance(value, th.Tensor)}
        obs_dim = numpy["observations"].shape[-1]
        action_dim = numpy["actions"].shape[-1]
        key_dim = numpy["state_projection"].shape[-1]
        cached_keys = tuple(key for key in str(state["cached_keys"]).split(",") if key)
        key_names = cast(
            tuple[KeyName, ...], tuple(key for key in str(state.get("key_names", ",".join(KEY_NAMES))).split(",") if key)
        )
        capacity, n_columns = int(state["capacity"]), int(state["n_columns"])
        memory = cls(
            capacity, n_columns, obs_dim, action_dim, key_dim, state["gamma"], 0, int(state["n_neighbors"]),
            cached_keys, key_names,  # type: ignore[arg-type]
        )  # fmt: skip
        memory.state_projection = numpy["state_projection"].astype(np.float32)
        memory.state_action_projection = numpy["state_action_projection"].astype(np.float32)
        rows = numpy["observations"].shape[0]
        memory.transitions.load_rows({name: numpy[name] for name in (*READ, *EXTRA) if name in numpy})
        memory.episodes.episode[:rows] = numpy["episode"]
        memory.episodes.step[:rows] = numpy["step"]
        memory.episodes.episode_return[:rows] = numpy["episode_return"]
        n_slots = rows * n_columns
        for name in key_names:
            memory.key_tables[name][:n_slots] = numpy[f"{name}_keys"].reshape(n_slots, key_dim)
        memory.n_rows_written = rows
        memory.next_row = int(state.get("next_row", rows % capacity))
        memory.episodes.next_episode_id = int(state["next_episode_id"])
        memory.start_new_episodes()
        if state.get("format") != _FORMAT:  # saved before the lists kept squared bounds: search them afresh
            memory.rebuild_neighbor_cache()
            return memory
        slots = np.arange(n_slots, dtype=np.int64)
        slots = slots[memory.episodes.episode.reshape(-1)[:n_slots] >= 0]
        for name in key_names:
            if name in memory.lists:
                lists = memory.lists[name]
                lists.index[:n_slots] = numpy[f"cache_index_{name}"]
                lists.bound[:n_slots] = numpy[f"cache_bound_{name}"]
                lists.bound_slot[:n_slots] = numpy[f"cache_bound_slot_{name}"]
            memory.trees[name].rebuild(slots)
        return memory
