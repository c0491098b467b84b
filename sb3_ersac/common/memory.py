"""The episodic memory: random-projection keys, exact k-NN, trajectories and returns.

Plain torch, no Stable-Baselines3: the replay buffers of ERSAC and EMAC own one of these and
feed it the transitions they store. Slots mirror the replay buffer: ``(row, column)`` with
``row`` the ring position and ``column`` the env index; a *flat* slot index is
``row * n_columns + column``.

Every slot carries the id of its episode (unique over all columns) and its step in that
episode, so "is slot j the successor of slot i" is answered by ids alone, also after the ring
wraps and overwrites old rows.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import torch as th

from sb3_ersac.common.knn import CellIndex, Exclusion, k_nearest, may_be_within, rank_in_group, sort_neighbors, take

WEIGHTINGS = ("softmin", "inverse", "uniform")
KeyName = Literal["state", "state_action"]

# Cached lists hold K + this many neighbours, so a list that loses entries to overwrites
# still holds its exact K nearest and needs a new search only rarely.
_CACHE_SLACK = 2
# The NEC kernel 1 / (d^2 + delta).
_INVERSE_DELTA = 1e-3
# A bulk build searches one cell's slots at a time from this many stored keys on.
_BULK_MIN_KEYS = 2048
# The per-slot tables that hold what was stored (saved, loaded and relaid together).
_STORED = ("observations", "actions", "rewards", "episode", "step", "episode_return", "state_keys", "state_action_keys")


@dataclass
class Neighbors:
    """K nearest slots per query. Shapes ``(B, K)``; sorted by distance, invalid entries last."""

    index: th.Tensor  # flat slot index, 0 where invalid
    distance: th.Tensor  # exact L2 distance in key space, inf where invalid
    valid: th.Tensor  # bool


@dataclass
class Trajectories:
    """``length`` steps of each neighbour's own episode, starting at the neighbour."""

    observations: th.Tensor | None  # (B, K, d, obs_dim)
    actions: th.Tensor | None  # (B, K, d, action_dim)
    rewards: th.Tensor  # (B, K, d)
    mask: th.Tensor  # (B, K, d) bool; never crosses an episode end or an overwritten row


class EpisodicMemory:
    """Fixed-capacity ring of transitions with Gaussian random-projection keys.

    :param capacity: number of rows (the replay buffer's ``buffer_size``)
    :param n_columns: number of env columns (the replay buffer's ``n_envs``)
    :param obs_dim: size of the flat observation
    :param action_dim: size of the flat action
    :param key_dim: size ``m`` of both keys; projection entries are drawn from N(0, 1/m)
    :param gamma: discount of the stored returns
    :param seed: seed of the projections
    :param device: where every tensor lives (the model's device)
    :param n_neighbors: K of the neighbour cache
    :param cached_keys: keys whose per-slot K-nearest lists are kept up to date on every write,
        so sampling reads them instead of searching, and whose searches go through a
        :class:`~sb3_ersac.common.knn.CellIndex` (``()``: always search by brute force)
    :param index_kwargs: options of the cell indexes (``cell_size``, ``min_keys``, ``probe``)
    :param upkeep_block: the lists and indexes take in new writes this many slots at a time, in
        batched passes; until then the pending slots are searched exactly, by brute force, wherever
        retrieval needs them (1: after every write)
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
        device: th.device | str = "cpu",
        n_neighbors: int = 2,
        cached_keys: tuple[KeyName, ...] = (),
        index_kwargs: dict | None = None,
        upkeep_block: int = 128,
    ) -> None:
        self.capacity = capacity
        self.n_columns = n_columns
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.key_dim = key_dim
        self.gamma = gamma
        self.device = th.device(device)

        generator = th.Generator().manual_seed(int(seed))
        std = 1.0 / math.sqrt(key_dim)
        # P_s and P_sa of the paper (section 3.2), fixed for the life of the memory.
        self.state_projection = (th.randn(obs_dim, key_dim, generator=generator) * std).to(self.device)
        self.state_action_projection = (th.randn(obs_dim + action_dim, key_dim, generator=generator) * std).to(self.device)

        shape = (capacity, n_columns)
        self.observations = th.zeros(*shape, obs_dim, device=self.device)
        self.actions = th.zeros(*shape, action_dim, device=self.device)
        self.rewards = th.zeros(shape, device=self.device)
        self.episode = th.full(shape, -1, dtype=th.long, device=self.device)  # -1: never written
        self.step = th.zeros(shape, dtype=th.long, device=self.device)
        # Discounted return of the episode from this step on; NaN until the episode ends.
        self.episode_return = th.full(shape, float("nan"), device=self.device)
        self.state_keys = th.zeros(*shape, key_dim, device=self.device)
        self.state_action_keys = th.zeros(*shape, key_dim, device=self.device)
        self.n_rows_written = 0  # rows [0, n_rows_written) hold data: the ring fills in order

        # Per slot, its nearest slots under the sampling exclusions (own slot and own episode's
        # later slots), sorted by distance then slot, index -1 / distance inf past the end; and a
        # bound: every eligible slot nearer than it is in the list. The first K are the exact K
        # nearest while the list holds at least K entries.
        self.n_neighbors = n_neighbors
        self.cached_keys = tuple(cached_keys)
        n_slots, length = capacity * n_columns, n_neighbors + _CACHE_SLACK
        self.cache_index = {key: th.full((n_slots, length), -1, dtype=th.long, device=self.device) for key in self.cached_keys}
        self.cache_distance = {key: th.full((n_slots, length), math.inf, device=self.device) for key in self.cached_keys}
        self.cache_bound = {key: th.full((n_slots,), math.inf, device=self.device) for key in self.cached_keys}
        # the slot at the bound (the first one past the list), so that a tie with the bound is decided by slot
        self.cache_bound_slot = {key: th.full((n_slots,), -1, dtype=th.long, device=self.device) for key in self.cached_keys}
        # The search index of each cached key; its balls are the lists' bounds (which lists a new key enters).
        index_kwargs = {"seed": int(seed), **(index_kwargs or {})}
        self.indexes = {
            key: CellIndex(self._key_table(key), ball_radius=self.cache_bound[key], **index_kwargs)
            for key in self.cached_keys
        }
        self._cache_deferred = False
        # Written slots that the lists and indexes have not taken in yet, and those of them that held
        # an older key (lists may still name them); stale marks both.
        self.upkeep_block = int(upkeep_block)
        self._pending = th.zeros(0, dtype=th.long, device=self.device)
        self._overwritten = th.zeros(0, dtype=th.long, device=self.device)
        self._stale = th.zeros(n_slots if self.cached_keys else 0, dtype=th.bool, device=self.device)
        self._writes_held_back = 0
        # Pending slots whose state-key list is the act-time search of the state they store (see
        # nearest_to_new_states), brought up to date by the next catch-up instead of searched again.
        self._provisional = th.zeros(n_slots if "state" in self.cached_keys else 0, dtype=th.bool, device=self.device)
        self._act_search: tuple[th.Tensor, th.Tensor, th.Tensor, int] | None = None
        self._version = 0  # changes with every write and catch-up: an act-time search is kept only if nothing did

        self.open_episode = th.arange(n_columns, dtype=th.long)  # per column, on the CPU
        self.open_step = th.zeros(n_columns, dtype=th.long)
        self.next_episode_id = n_columns

    # ------------------------------------------------------------------ writing
    def state_key(self, observations: th.Tensor) -> th.Tensor:
        """``k = P_s s`` for observations of shape ``(..., obs_dim)``."""
        return observations @ self.state_projection

    def state_action_key(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """``h = P_sa [s; a]``."""
        return th.cat([observations, actions], dim=-1) @ self.state_action_projection

    def write(
        self, row: int, observations: th.Tensor, actions: th.Tensor, rewards: th.Tensor, episode_ends: th.Tensor
    ) -> None:
        """Store one transition per column at ``row`` (the replay buffer's ``pos``).

        :param observations: ``(n_columns, obs_dim)``, raw (unnormalised) states
        :param actions: ``(n_columns, action_dim)``, as the replay buffer stores them
        :param rewards: ``(n_columns,)``
        :param episode_ends: ``(n_columns,)`` bool, terminal or truncated after this step
        """
        # A memory loaded from a model trained with more envs keeps its extra columns as they were.
        columns = slice(0, observations.shape[0])
        observations = observations.to(self.device, th.float32)
        actions = actions.to(self.device, th.float32)
        self.observations[row, columns] = observations
        self.actions[row, columns] = actions
        self.rewards[row, columns] = rewards.to(self.device, th.float32)
        self.episode[row, columns] = self.open_episode[columns].to(self.device)
        self.step[row, columns] = self.open_step[columns].to(self.device)
        self.episode_return[row, columns] = float("nan")
        written = th.arange(row * self.n_columns, row * self.n_columns + observations.shape[0], device=self.device)
        upkeep = bool(self.cached_keys) and not self._cache_deferred
        if upkeep:
            self._hold_back(written)
        state_keys = self.state_key(observations)
        self.state_keys[row, columns] = state_keys
        self.state_action_keys[row, columns] = self.state_action_key(observations, actions)
        self.n_rows_written = max(self.n_rows_written, row + 1)
        if upkeep:
            self._keep_act_search(written, state_keys)
        self._version += 1
        if self._writes_held_back >= self.upkeep_block:
            self.catch_up()

        self.open_step[columns] += 1
        for column in th.nonzero(episode_ends.cpu(), as_tuple=False).flatten().tolist():
            self._write_episode_returns(row, column, int(self.open_step[column]))
            self.open_episode[column] = self.next_episode_id
            self.next_episode_id += 1
            self.open_step[column] = 0

    def _write_episode_returns(self, last_row: int, column: int, length: int) -> None:
        # Rows of the episode still in the ring, oldest first; steps older than the capacity
        # were overwritten but the returns of the rest need only later rewards.
        n = min(length, self.capacity)
        rows = th.arange(last_row - n + 1, last_row + 1, device=self.device) % self.capacity
        rewards = self.rewards[rows, column].double().cpu().tolist()
        returns, running = [0.0] * n, 0.0
        for i in range(n - 1, -1, -1):  # G_t = r_t + gamma G_{t+1}, float64
            running = rewards[i] + self.gamma * running
            returns[i] = running
        self.episode_return[rows, column] = th.tensor(returns, dtype=th.float32, device=self.device)

    def start_new_episodes(self) -> None:
        """Close every open episode without a return (used after loading a saved memory)."""
        self.open_episode = th.arange(self.next_episode_id, self.next_episode_id + self.n_columns, dtype=th.long)
        self.next_episode_id += self.n_columns
        self.open_step.zero_()

    # ---------------------------------------------------------------- retrieval
    @property
    def n_slots(self) -> int:
        """Number of slots that hold data."""
        return self.n_rows_written * self.n_columns

    def slot_meta(self, flat_index: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Episode id and step of flat slot indices."""
        return take(self.episode.view(-1), flat_index), take(self.step.view(-1), flat_index)

    def keys(self, key: KeyName) -> th.Tensor:
        """All stored keys of one kind, flat: ``(n_slots, key_dim)``."""
        return self._key_table(key)[: self.n_slots]

    def _key_table(self, key: KeyName) -> th.Tensor:
        table = self.state_keys if key == "state" else self.state_action_keys
        return table.view(-1, self.key_dim)

    def nearest(
        self,
        queries: th.Tensor,
        key: KeyName,
        k: int,
        exclude_episode: th.Tensor | None = None,
        exclude_from_step: th.Tensor | None = None,
    ) -> Neighbors:
        """Exact L2 k-NN of ``queries`` ``(B, key_dim)`` over the stored keys.

        A slot of episode ``exclude_episode[b]`` at step ``>= exclude_from_step[b]`` is not a
        candidate for query ``b`` (the query's own slot and its episode's future). Exclusions
        are applied before the K nearest are chosen; ties go to the lower slot index. Searched
        through the key's index where it has one (and over the writes it has not taken in yet), else
        by brute force over every stored key (the reference the index is tested against).
        """
        exclusion = None
        if exclude_episode is not None and exclude_from_step is not None:
            exclusion = self._exclusion(exclude_episode, exclude_from_step)
        if key in self.indexes:
            index, distance = self.indexes[key].search(queries, k, exclusion)
            if self._pending.numel():
                self._merge_pending(key, queries, index, distance, exclude_episode, exclude_from_step)
        else:
            every = th.arange(self.n_slots, device=self.device)
            index, distance = k_nearest(self._key_table(key), queries, every, k, exclusion)
        valid = index >= 0
        return Neighbors(index=index.clamp_min(0), distance=distance, valid=valid)

    def _exclusion(self, episode: th.Tensor, from_step: th.Tensor) -> Exclusion:
        """Query ``b`` may not choose a slot of episode ``episode[b]`` at step ``>= from_step[b]``."""
        return Exclusion(self.episode.view(-1), self.step.view(-1), episode, from_step)

    def nearest_to_new_states(self, queries: th.Tensor, k: int) -> Neighbors:
        """:meth:`nearest` on the state key, without exclusions, for states that the next write may store
        (act time: the policy's input for the state it is about to act in).

        Where the state key has lists, the search goes on to a list's length, and if the next write stores
        these very states before anything else changes, their slots keep the result as their lists: the
        catch-up then brings them up to date instead of searching them again."""
        if "state" not in self.cached_keys or self._cache_deferred:
            return self.nearest(queries, "state", k)
        found = self.nearest(queries, "state", max(k, self.n_neighbors + _CACHE_SLACK + 1))
        self._act_search = (queries.clone(), found.index.masked_fill(~found.valid, -1), found.distance, self._version)
        return Neighbors(index=found.index[:, :k], distance=found.distance[:, :k], valid=found.valid[:, :k])

    def slot_neighbors(self, slots: th.Tensor, key: KeyName) -> Neighbors:
        """The K nearest of stored slots (flat indices), excluding each slot and its episode's
        later slots: read from the cache where the key is cached, else searched."""
        k = self.n_neighbors
        if key not in self.cached_keys:
            episode, step = self.slot_meta(slots)
            return self.nearest(self._key_table(key)[slots], key, k, episode, step)
        # Lists are kept sorted, with the exact distances that a search would compute.
        index, distance = take(self.cache_index[key], slots), take(self.cache_distance[key], slots)
        if not self._pending.numel():
            return Neighbors(index=index[:, :k].clamp_min(0), distance=distance[:, :k], valid=index[:, :k] >= 0)
        # The lists know the memory as of the last catch-up: drop the slots rewritten since, add the
        # pending writes' exact distances, keep the K nearest.
        episode, step = self.slot_meta(slots)
        gone = (index >= 0) & take(self._stale, index.clamp_min(0))
        index, distance = index.masked_fill(gone, -1), distance.masked_fill(gone, math.inf)
        left = (index >= 0).sum(1)
        index, distance = _first_k(index, distance, k)
        queries = take(self._key_table(key), slots)
        self._merge_pending(key, queries, index, distance, episode, step)
        # A slot written since has no list yet; a list left with fewer than K (and not every eligible
        # slot) may miss one: search those afresh.
        unlisted = self._stale[slots]
        if key == "state" and self._provisional.numel():
            unlisted &= ~self._provisional[slots]
        again = th.nonzero(unlisted | ((left < k) & th.isfinite(self.cache_bound[key][slots]))).flatten()
        if again.numel():
            found = self.nearest(queries[again], key, k, episode[again], step[again])
            index[again] = found.index.masked_fill(~found.valid, -1)
            distance[again] = found.distance
        return Neighbors(index=index.clamp_min(0), distance=distance, valid=index >= 0)

    def successor_neighbors(
        self, slots: th.Tensor, next_observations: th.Tensor, needed: th.Tensor | None = None
    ) -> Neighbors:
        """State-key neighbours of each slot's next state, excluding its episode from step t+1 on.

        Where the successor slot is stored (same episode, next step) its state is the next state
        and its own list is the answer; at episode ends and at the newest slot the next state is
        not stored and is searched, for the rows where ``needed`` (default: all) is True; the
        others come back invalid.
        """
        successor = self._successor_slots(slots)
        return self._complete_successors(slots, successor, self.slot_neighbors(successor, "state"), next_observations, needed)

    def slot_and_successor_neighbors(
        self, slots: th.Tensor, next_observations: th.Tensor, needed: th.Tensor | None = None
    ) -> tuple[Neighbors, Neighbors]:
        """``slot_neighbors(slots, "state")`` and :meth:`successor_neighbors`, the same lists, read and brought
        up to date in one pass for both (a sample needs both: half the small operations of two passes)."""
        successor = self._successor_slots(slots)
        both = self.slot_neighbors(th.cat([slots, successor]), "state")
        n = slots.numel()
        own = Neighbors(both.index[:n], both.distance[:n], both.valid[:n])
        successors = Neighbors(both.index[n:], both.distance[n:], both.valid[n:])
        return own, self._complete_successors(slots, successor, successors, next_observations, needed)

    def _successor_slots(self, slots: th.Tensor) -> th.Tensor:
        """The slot one row later in the same column, around the ring."""
        n_cols = self.n_columns
        return ((slots // n_cols + 1) % self.capacity) * n_cols + slots % n_cols

    def _complete_successors(
        self,
        slots: th.Tensor,
        successor: th.Tensor,
        neighbors: Neighbors,
        next_observations: th.Tensor,
        needed: th.Tensor | None,
    ) -> Neighbors:
        """The successors' lists ``neighbors`` made the next states' (in place): invalid where the successor slot
        does not hold the next state, and there searched where ``needed``."""
        episode, step = self.slot_meta(slots)
        successor_episode, successor_step = self.slot_meta(successor)
        stored = (successor_episode == episode) & (successor_step == step + 1)
        neighbors.valid &= stored.unsqueeze(1)
        neighbors.distance.masked_fill_(~neighbors.valid, math.inf)
        search = ~stored if needed is None else ~stored & needed
        missing = th.nonzero(search).squeeze(1)
        if missing.numel():
            searched = self.nearest(
                self.state_key(next_observations[missing]), "state", self.n_neighbors, episode[missing], step[missing] + 1
            )
            neighbors.index[missing] = searched.index
            neighbors.distance[missing] = searched.distance
            neighbors.valid[missing] = searched.valid
        return neighbors

    def _merge_pending(
        self,
        key: KeyName,
        queries: th.Tensor,
        index: th.Tensor,
        distance: th.Tensor,
        episode: th.Tensor | None,
        from_step: th.Tensor | None,
    ) -> None:
        """Merge the pending slots into sorted K-nearest lists of ``queries`` (in place) that do not hold them.

        Only a pending slot at most as far as a row's K-th can change that row; those rows take their
        nearest few pending slots and are sorted again (distances by the one exact formula)."""
        pending = self._pending
        k = index.shape[1]
        pending_keys = self._key_table(key)[pending]
        rows = th.nonzero(may_be_within(queries, pending_keys, distance[:, k - 1]).any(1)).flatten()
        if not rows.numel():
            return
        # |q - k| as knn.exact_distance computes it, broadcast rather than gathered per query
        pending_distance = (pending_keys.unsqueeze(0) - queries[rows].unsqueeze(1)).norm(dim=-1)
        if episode is not None and from_step is not None:
            pending_episode, pending_step = self.slot_meta(pending)
            own = pending_episode.unsqueeze(0) == episode[rows].unsqueeze(1)
            pending_distance.masked_fill_(own & (pending_step.unsqueeze(0) >= from_step[rows].unsqueeze(1)), math.inf)
        near = pending_distance <= distance[rows, k - 1 :]
        near &= th.isfinite(pending_distance)
        keep = near.any(1)
        rows, pending_distance, near = rows[keep], pending_distance[keep], near[keep]
        if not rows.numel():
            return
        top = th.topk(pending_distance, int(near.sum(1).max()), dim=1, largest=False)
        found = pending[top.indices].masked_fill(th.isinf(top.values), -1)
        merged_index, merged_distance = _first_k(th.cat([index[rows], found], 1), th.cat([distance[rows], top.values], 1), k)
        index[rows], distance[rows] = merged_index, merged_distance

    # ------------------------------------------------------- upkeep of the lists
    def _hold_back(self, written: th.Tensor) -> None:
        """``written`` are about to get new keys: they leave the indexes and wait for :meth:`catch_up`."""
        self._writes_held_back += written.numel()
        if self._provisional.numel():
            self._provisional[written] = False
        fresh = written[~self._stale[written]]
        if not fresh.numel():
            return
        was_indexed = th.zeros_like(fresh, dtype=th.bool)
        for key in self.cached_keys:
            was_indexed = self.indexes[key].remove(fresh)
        self._stale[fresh] = True
        self._pending = th.cat([self._pending, fresh])
        self._overwritten = th.cat([self._overwritten, fresh[was_indexed]])

    def catch_up(self) -> None:
        """Take every pending write into the lists and indexes, in batched passes (done on its own every
        ``upkeep_block`` writes; retrieval is exact either way).

        Each key's index takes the new slots in first. Overwritten slots leave the lists that named them
        (a list left with fewer than K is searched again). Each new slot gets its own list (its episode
        from its own step on excluded), and enters the lists whose bound it beats, except those of its
        own episode's earlier slots (it is their future). Both searches read a few cells per slot.
        """
        new, overwritten = self._pending, self._overwritten
        self._writes_held_back = 0
        self._version += 1
        if not new.numel():
            return
        settled = self._settle_provisional(new)
        self._pending, self._overwritten = new[:0], overwritten[:0]
        gone = th.zeros_like(self._stale)
        gone[overwritten] = True
        self._stale[new] = False
        episode = self.slot_meta(new)[0]
        for key in self.cached_keys:
            # no ball until the slot's own list is searched, so no cell's reach grows from an old bound
            self.cache_bound[key][new] = 0.0
            self.cache_bound_slot[key][new] = -1
            self.cache_index[key][new] = -1
            self.indexes[key].update(new, self.n_slots)
            if overwritten.numel():
                self._drop_from_lists(key, gone)
            unsearched = new
            if key == "state" and settled is not None:
                slots, index, distance = settled
                self._set_lists(key, slots, index, distance)
                self.indexes[key].raise_reach(slots)
                unsearched = new[~th.isin(new, slots)]
            self._search_lists_of(key, unsearched)
            self._enter_lists(key, new, episode)

    def _keep_act_search(self, written: th.Tensor, state_keys: th.Tensor) -> None:
        """The written slots take the act-time search as their state-key lists, if it was of these very keys
        and nothing was written or caught up since."""
        search, self._act_search = self._act_search, None
        if search is None or not self._provisional.numel():
            return
        queries, index, distance, version = search
        if version != self._version or not th.equal(queries, state_keys):
            return
        self._set_lists("state", written, index, distance)
        self._provisional[written] = True

    def _settle_provisional(self, new: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor] | None:
        """The state-key lists (length + 1 entries) of the new slots that kept their act-time search, as a
        search at this catch-up would find them: the entries overwritten since are dropped and the pending
        writes merged. A list is settled only where that provably leaves its length + 1 nearest: every slot
        outside it is at least as far as the act-time search's last entry (its bound); the rest are searched.
        Called before the pending writes are taken in."""
        if not self._provisional.numel():
            return None
        slots = new[self._provisional[new]]
        self._provisional[new] = False
        if not slots.numel():
            return None
        bound, bound_slot = self.cache_bound["state"][slots], self.cache_bound_slot["state"][slots]
        index = th.cat([self.cache_index["state"][slots], bound_slot.unsqueeze(1)], 1)
        distance = th.cat([self.cache_distance["state"][slots], bound.unsqueeze(1)], 1)
        gone = (index >= 0) & self._stale[index.clamp_min(0)]
        index, distance = sort_neighbors(index.masked_fill(gone, -1), distance.masked_fill(gone, math.inf))
        episode, step = self.slot_meta(slots)
        self._merge_pending("state", self._key_table("state")[slots], index, distance, episode, step)
        # proven where the new last entry comes no later than the old one (always, where the old was nothing)
        proven = ~_before(bound, bound_slot, distance[:, -1], index[:, -1])
        return slots[proven], index[proven], distance[proven]

    def _search_lists(self, key: KeyName, slots: th.Tensor, episode: th.Tensor, step: th.Tensor) -> None:
        """Search the lists of ``slots`` afresh (their episode from their own step on excluded)."""
        length = self.n_neighbors + _CACHE_SLACK
        found = self.nearest(self._key_table(key)[slots], key, length + 1, episode, step)
        self._set_lists(key, slots, found.index.masked_fill(~found.valid, -1), found.distance)
        self.indexes[key].raise_reach(slots)

    def _set_lists(self, key: KeyName, slots: th.Tensor, index: th.Tensor, distance: th.Tensor) -> None:
        """Keep the length + 1 nearest ``(index, distance)`` of ``slots`` as their lists: the first ``length``
        entries, and the last as the bound and its slot."""
        length = self.n_neighbors + _CACHE_SLACK
        self.cache_index[key][slots] = index[:, :length]
        self.cache_distance[key][slots] = distance[:, :length]
        self.cache_bound[key][slots] = distance[:, length]
        self.cache_bound_slot[key][slots] = index[:, length]

    def _search_lists_of(self, key: KeyName, slots: th.Tensor) -> None:
        """:meth:`_search_lists` for any set of slots, a few hundred at a time (each query reads its own cells)."""
        for group in slots.split(512):
            self._search_lists(key, group, *self.slot_meta(group))

    @contextmanager
    def deferred_cache_updates(self) -> Iterator[None]:
        """Write many transitions without maintaining the cache, then rebuild it in one pass of
        batched searches (for pre-filling a large memory: far cheaper than one update per write)."""
        self.catch_up()
        self._cache_deferred = True
        try:
            yield
        finally:
            self._cache_deferred = False
            self.rebuild_neighbor_cache()

    def rebuild_neighbor_cache(self) -> None:
        """Refit every index and search every cached list afresh, one cell's slots at a time."""
        self._stale.fill_(False)
        self._provisional.fill_(False)
        self._pending, self._overwritten = self._pending[:0], self._overwritten[:0]
        self._writes_held_back = 0
        self._version += 1
        for key in self.cached_keys:
            index = self.indexes[key]
            index.n_keys = self.n_slots
            index.indexed[: self.n_slots] = True
            # the build searches one cell's slots at a time, also where later writes go without cells
            if self.n_slots >= min(index.min_keys, _BULK_MIN_KEYS):
                index.fit()
            self.cache_bound[key].fill_(math.inf)
            self.cache_bound_slot[key].fill_(-1)
            if index.active:
                length = self.n_neighbors + _CACHE_SLACK
                for cell in range(index.members.shape[0]):
                    slots = index.cell_members(cell)
                    if slots.numel():
                        exclusion = self._exclusion(*self.slot_meta(slots))
                        self._set_lists(key, slots, *index.search_cell(cell, length + 1, exclusion))
            else:
                self._search_lists_of(key, th.arange(self.n_slots, device=self.device))
            if self.n_slots < index.min_keys:
                index.clear()
            else:
                index.recompute_reach()

    def _drop_from_lists(self, key: KeyName, gone: th.Tensor) -> None:
        """Remove the overwritten slots (``gone``: a mask over all slots) from every list; search again
        where fewer than K remain."""
        index, distance, bound = self.cache_index[key], self.cache_distance[key], self.cache_bound[key]
        table = index[: self.n_slots]
        held = take(gone, table.clamp_min(0)) & (table >= 0)  # one gather over the lists: cheaper than any search
        rows = th.nonzero(held.any(1)).flatten()
        if rows.numel() == 0:
            return
        held = held[rows]
        # Stable sort on "dropped" moves the kept entries forward in their order.
        order = th.sort(held.to(th.uint8), dim=1, stable=True).indices
        index[rows] = th.gather(index[rows].masked_fill(held, -1), 1, order)
        distance[rows] = th.gather(distance[rows].masked_fill(held, math.inf), 1, order)
        short = rows[(index[rows, : self.n_neighbors] < 0).any(1) & th.isfinite(bound[rows])]
        if short.numel():
            self._search_lists_of(key, short)

    def _enter_lists(self, key: KeyName, new: th.Tensor, episode: th.Tensor) -> None:
        """Put each new slot into the lists whose bound it comes before (nearer, or as near and a lower slot
        than the bound's), but not into its own episode's earlier slots' lists, nor into the new slots' lists
        (searched with it)."""
        index, distance, bound = self.cache_index[key], self.cache_distance[key], self.cache_bound[key]
        bound_slot = self.cache_bound_slot[key]
        which, rows, slot_distance = self.indexes[key].within(self._key_table(key)[new])
        slot = new[which]
        keep = _before(slot_distance, slot, bound[rows], bound_slot[rows])
        keep &= (self.episode.view(-1)[rows] != episode[which]) & ~th.isin(rows, new)
        # a list searched again after an overwrite may hold the new slot already
        keep &= ~(index[rows] == slot.unsqueeze(1)).any(1)
        rows, slot, slot_distance = rows[keep], slot[keep], slot_distance[keep]
        if not rows.numel():
            return
        # one merge per list: its entries and every new slot that enters it, sorted, cut to length
        lists, at, count = th.unique(rows, return_inverse=True, return_counts=True)
        rank = rank_in_group(at, count)
        length = index.shape[1]
        merged_index = th.full((lists.numel(), length + int(count.max())), -1, dtype=th.long, device=self.device)
        merged_distance = th.full(merged_index.shape, math.inf, device=self.device)
        merged_index[:, :length], merged_distance[:, :length] = index[lists], distance[lists]
        merged_index[at, length + rank], merged_distance[at, length + rank] = slot, slot_distance
        merged_index, merged_distance = sort_neighbors(merged_index, merged_distance)
        index[lists], distance[lists] = merged_index[:, :length], merged_distance[:, :length]
        # the first entry past the end (inf if the list had room) is the new bound, if it comes before the old
        pushed_distance, pushed_slot = merged_distance[:, length], merged_index[:, length]
        earlier = _before(pushed_distance, pushed_slot, bound[lists], bound_slot[lists])
        bound[lists] = th.where(earlier, pushed_distance, bound[lists])
        bound_slot[lists] = th.where(earlier, pushed_slot, bound_slot[lists])

    def trajectories(
        self,
        neighbors: Neighbors,
        length: int,
        cut_episode: th.Tensor | None = None,
        cut_from_step: th.Tensor | None = None,
        with_states: bool = True,
    ) -> Trajectories:
        """Gather ``length`` steps from each neighbour on, masked at episode ends.

        A step that belongs to episode ``cut_episode[b]`` at step ``>= cut_from_step[b]`` is
        masked too: with the query's own episode, it is information acting never has.
        ``with_states=False`` gathers rewards and mask only.
        """
        n_cols = self.n_columns
        offsets = th.arange(length, device=self.device)
        # Flat slot of step j of a trajectory: j rows later in the same column, around the ring.
        flat = (neighbors.index.unsqueeze(-1) + offsets * n_cols) % (self.capacity * n_cols)  # (B, K, d)
        episode, step = self.slot_meta(flat)
        mask = neighbors.valid.unsqueeze(-1) & (episode == episode[..., :1]) & (step == step[..., :1] + offsets)
        if cut_episode is not None and cut_from_step is not None:
            future = (episode == cut_episode.view(-1, 1, 1)) & (step >= cut_from_step.view(-1, 1, 1))
            mask = mask & ~future
        mask = th.cumprod(mask.to(th.uint8), dim=-1).bool()  # once cut, stays cut
        weight = mask.to(th.float32)
        observations = actions = None
        if with_states:
            observations = take(self.observations.view(-1, self.obs_dim), flat) * weight.unsqueeze(-1)
            actions = take(self.actions.view(-1, self.action_dim), flat) * weight.unsqueeze(-1)
        rewards = take(self.rewards.view(-1), flat) * weight
        return Trajectories(observations=observations, actions=actions, rewards=rewards, mask=mask)

    def discounted_returns(self, trajectories: Trajectories, horizon: int) -> tuple[th.Tensor, th.Tensor]:
        """``G_n = sum_{j < horizon} gamma^j r_{n+j}`` over the valid steps; ``(B, K)`` and validity."""
        rewards = trajectories.rewards[..., :horizon]
        mask = trajectories.mask[..., :horizon]
        discounts = self.gamma ** th.arange(rewards.shape[-1], device=self.device, dtype=th.float32)
        return (rewards * mask * discounts).sum(-1), mask[..., 0]

    def stored_returns(self, neighbors: Neighbors) -> tuple[th.Tensor, th.Tensor]:
        """Full discounted episode returns of the neighbours; invalid while their episode is open."""
        value = self.episode_return.view(-1)[neighbors.index]
        valid = neighbors.valid & ~th.isnan(value)
        return th.nan_to_num(value, nan=0.0), valid

    # ---------------------------------------------------------------- save/load
    def state_dict(self) -> dict[str, th.Tensor | int | float]:
        """The written rows and everything retrieval needs, on the CPU (pending writes taken in first)."""
        self.catch_up()
        rows = self.n_rows_written
        tensors = {
            name: getattr(self, name)[:rows].cpu()
            for name in _STORED
        }
        tensors["state_projection"] = self.state_projection.cpu()
        tensors["state_action_projection"] = self.state_action_projection.cpu()
        for key in self.cached_keys:
            tensors[f"cache_index_{key}"] = self.cache_index[key][: self.n_slots].cpu()
            tensors[f"cache_distance_{key}"] = self.cache_distance[key][: self.n_slots].cpu()
            tensors[f"cache_bound_{key}"] = self.cache_bound[key][: self.n_slots].cpu()
            tensors[f"cache_bound_slot_{key}"] = self.cache_bound_slot[key][: self.n_slots].cpu()
        return {
            **tensors,
            "capacity": self.capacity,
            "n_columns": self.n_columns,
            "gamma": self.gamma,
            "next_episode_id": self.next_episode_id,
            "n_neighbors": self.n_neighbors,
            "cached_keys": ",".join(self.cached_keys),
        }

    def relaid(self, capacity: int, n_columns: int) -> EpisodicMemory:
        """The same transitions in another layout (``capacity`` rows x ``n_columns`` env columns), for a
        model that goes on training with another ``n_envs`` than it was saved with.

        The stored slots, oldest first (by episode, then step), are poured into the new columns in
        equal contiguous runs, so every written row is full; the oldest slots that do not fit are
        left out. Keys, episodes, steps and returns are copied; the lists are searched afresh.
        """
        slots = th.nonzero(self.episode.view(-1)[: self.n_slots] >= 0).flatten()
        episode, step = self.slot_meta(slots)
        order = th.argsort(episode * (int(step.max()) + 1 if step.numel() else 1) + step, stable=True)
        slots = slots[order]
        rows = min(capacity, slots.numel() // n_columns)
        slots = slots[slots.numel() - rows * n_columns :]
        memory = EpisodicMemory(
            capacity, n_columns, self.obs_dim, self.action_dim, self.key_dim, self.gamma, 0, self.device,
            self.n_neighbors, self.cached_keys,
        )  # fmt: skip
        memory.state_projection = self.state_projection.clone()
        memory.state_action_projection = self.state_action_projection.clone()
        # run c of the stream fills column c, top to bottom
        grid = slots.view(n_columns, rows).T
        for name in _STORED:
            source = getattr(self, name)
            flat = source.view(-1, *source.shape[2:])
            getattr(memory, name)[:rows] = flat[grid]
        memory.n_rows_written = rows
        memory.next_episode_id = self.next_episode_id
        memory.start_new_episodes()
        memory.rebuild_neighbor_cache()
        return memory

    @classmethod
    def from_state_dict(cls, state: dict, device: th.device | str = "cpu") -> EpisodicMemory:
        """Rebuild a memory saved by :meth:`state_dict`; every episode starts afresh."""
        obs_dim = state["observations"].shape[-1]
        action_dim = state["actions"].shape[-1]
        key_dim = state["state_keys"].shape[-1]
        cached_keys = tuple(key for key in state["cached_keys"].split(",") if key)
        memory = cls(
            state["capacity"], state["n_columns"], obs_dim, action_dim, key_dim, state["gamma"], 0, device,
            state["n_neighbors"], cached_keys,
        )  # fmt: skip
        memory.state_projection = state["state_projection"].to(memory.device)
        memory.state_action_projection = state["state_action_projection"].to(memory.device)
        rows = state["observations"].shape[0]
        for name in _STORED:
            getattr(memory, name)[:rows] = state[name].to(memory.device)
        memory.n_rows_written = rows
        memory.next_episode_id = int(state["next_episode_id"])
        memory.start_new_episodes()
        if not all(f"cache_bound_slot_{key}" in state for key in cached_keys):
            # saved before the lists kept their bound's slot: search them afresh
            memory.rebuild_neighbor_cache()
            return memory
        for key in cached_keys:
            for table in ("cache_index", "cache_distance", "cache_bound", "cache_bound_slot"):
                getattr(memory, table)[key][: memory.n_slots] = state[f"{table}_{key}"].to(memory.device)
            index = memory.indexes[key]
            index.n_keys = memory.n_slots
            index.indexed[: memory.n_slots] = True
            if index.n_keys >= index.min_keys:
                index.fit()
        return memory


def _before(distance: th.Tensor, slot: th.Tensor, other_distance: th.Tensor, other_slot: th.Tensor) -> th.Tensor:
    """Whether ``(distance, slot)`` comes before ``(other_distance, other_slot)`` in the lists' order
    (nearer first, ties by slot; -1 / inf, nothing, comes last)."""
    tie_won = (slot >= 0) & ((slot < other_slot) | (other_slot < 0))
    return (distance < other_distance) | ((distance == other_distance) & tie_won)


def _first_k(index: th.Tensor, distance: th.Tensor, k: int) -> tuple[th.Tensor, th.Tensor]:
    """The ``k`` nearest of candidate lists that hold each slot at most once (-1 / inf: none)."""
    index, distance = sort_neighbors(index, distance)
    return index[:, :k], distance[:, :k]


def neighbor_weights(
    distance: th.Tensor, valid: th.Tensor, weighting: str = "softmin", temperature: float | None = None
) -> th.Tensor:
    """Weights ``w_n`` over the K neighbours, summing to 1 over the valid ones (0 if none).

    ``softmin``: ``softmax(-d / T)``; ``T`` defaults to the mean of the query's own valid neighbour
    distances, so the weights depend neither on the observation scale nor on the rest of the batch. ``inverse``: the NEC kernel
    ``1 / (d^2 + 1e-3)``. ``uniform``: equal weights.
    """
    if weighting == "uniform":
        raw = valid.to(th.float32)
    elif weighting == "inverse":
        raw = th.where(valid, 1.0 / (distance.square() + _INVERSE_DELTA), th.zeros_like(distance))
    elif weighting == "softmin":
        finite = th.where(valid, distance, th.zeros_like(distance))
        if temperature is None:  # per query: its weights depend on nothing else in the batch
            temp = finite.sum(-1, keepdim=True) / valid.sum(-1, keepdim=True).clamp_min(1)
        else:
            temp = th.as_tensor(temperature, dtype=distance.dtype, device=distance.device)
        temp = th.where(temp > 0, temp, th.ones_like(temp))  # all distances 0: uniform
        nearest = finite.masked_fill(~valid, math.inf).amin(dim=-1, keepdim=True)
        nearest = th.where(th.isfinite(nearest), nearest, th.zeros_like(nearest))  # shift for stability
        raw = th.where(valid, th.exp(-(finite - nearest) / temp), th.zeros_like(distance))
    else:
        raise ValueError(f"Unknown neighbor_weighting {weighting!r}; use one of {WEIGHTINGS}.")
    return raw / raw.sum(dim=-1, keepdim=True).clamp_min(1e-30)
