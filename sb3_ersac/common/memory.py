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

WEIGHTINGS = ("softmin", "inverse", "uniform")
KeyName = Literal["state", "state_action"]

# Candidates kept by the fast (matrix-product) distance before the exact re-ranking. The
# expansion |k|^2 - 2 q.k loses digits when keys are far from the origin and neighbours are
# close; re-ranking a few more candidates than needed with exact differences makes the final
# K the true nearest ones unless more than this many candidates are within float32 error.
_RERANK_MARGIN = 8
# Upper bound on the elements of one (queries x candidates) score block.
_BLOCK_ELEMENTS = 1 << 22
# Cached lists hold K + this many neighbours, so a list that loses entries to overwrites
# still holds its exact K nearest and needs a new search only rarely.
_CACHE_SLACK = 2
# The NEC kernel 1 / (d^2 + delta).
_INVERSE_DELTA = 1e-3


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
        so sampling reads them instead of searching (``()``: always search by brute force)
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
        kw = {"device": self.device}
        self.observations = th.zeros(*shape, obs_dim, **kw)
        self.actions = th.zeros(*shape, action_dim, **kw)
        self.rewards = th.zeros(shape, **kw)
        self.episode = th.full(shape, -1, dtype=th.long, **kw)  # -1: never written
        self.step = th.zeros(shape, dtype=th.long, **kw)
        # Discounted return of the episode from this step on; NaN until the episode ends.
        self.episode_return = th.full(shape, float("nan"), **kw)
        self.state_keys = th.zeros(*shape, key_dim, **kw)
        self.state_action_keys = th.zeros(*shape, key_dim, **kw)
        self.n_rows_written = 0  # rows [0, n_rows_written) hold data: the ring fills in order

        # Per slot, its nearest slots under the sampling exclusions (own slot and own episode's
        # later slots), sorted by distance, index -1 / distance inf past the end; and a bound:
        # every eligible slot nearer than it is in the list. The first K are the exact K nearest
        # while the list holds at least K entries.
        self.n_neighbors = n_neighbors
        self.cached_keys = tuple(cached_keys)
        n_slots, length = capacity * n_columns, n_neighbors + _CACHE_SLACK
        self.cache_index = {key: th.full((n_slots, length), -1, dtype=th.long, **kw) for key in self.cached_keys}
        self.cache_distance = {key: th.full((n_slots, length), math.inf, **kw) for key in self.cached_keys}
        self.cache_bound = {key: th.full((n_slots,), math.inf, **kw) for key in self.cached_keys}
        # 0.5 ((1 - eps) |k|^2 - bound^2): slot j enters this list if q.k >= threshold + 0.5 (1 - eps) |q|^2,
        # i.e. |q - k|^2 <= bound^2 with a margin above the float32 error of the expansion.
        self.cache_threshold = {key: th.full((n_slots,), -math.inf, **kw) for key in self.cached_keys}
        self.key_norms = {key: th.zeros(n_slots, **kw) for key in ("state", "state_action")}  # |k|^2
        self._cache_deferred = False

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
        overwrote = row < self.n_rows_written
        # The lists that hold an overwritten slot are found from its old key, so keep it until the cache is updated.
        old_keys = None
        if overwrote and not self._cache_deferred:
            old_keys = {key: self._key_table(key)[written].clone() for key in self.cached_keys}
        self.state_keys[row, columns] = self.state_key(observations)
        self.state_action_keys[row, columns] = self.state_action_key(observations, actions)
        for key in ("state", "state_action"):
            new_keys = self._key_table(key)[written]
            self.key_norms[key][written] = (new_keys * new_keys).sum(1)
        self.n_rows_written = max(self.n_rows_written, row + 1)
        if not self._cache_deferred:
            self._update_neighbor_cache(row, observations.shape[0], old_keys)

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
        return self.episode.view(-1)[flat_index], self.step.view(-1)[flat_index]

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
        """Exact L2 k-NN of ``queries`` ``(B, key_dim)`` over the stored keys, by brute force.

        A slot of episode ``exclude_episode[b]`` at step ``>= exclude_from_step[b]`` is not a
        candidate for query ``b`` (the query's own slot and its episode's future). Exclusions
        are applied before the K nearest are chosen.
        """
        batch = queries.shape[0]
        keys = self.keys(key)
        n = keys.shape[0]
        n_keep = min(k + _RERANK_MARGIN, n)
        best_score = th.full((batch, n_keep), math.inf, device=self.device)
        best_index = th.zeros((batch, n_keep), dtype=th.long, device=self.device)
        episode = self.episode.view(-1)[:n]
        step = self.step.view(-1)[:n]
        norms = self.key_norms[key][:n]
        block = max(1, _BLOCK_ELEMENTS // max(batch, 1))
        for start in range(0, n, block):
            stop = min(start + block, n)
            # |k|^2 - 2 q.k orders candidates as |q - k|^2 does; used only to shortlist.
            score = th.addmm(norms[start:stop].unsqueeze(0), queries, keys[start:stop].T, alpha=-2.0)
            if exclude_episode is not None:
                own = episode[start:stop].unsqueeze(0) == exclude_episode.unsqueeze(1)
                later = step[start:stop].unsqueeze(0) >= exclude_from_step.unsqueeze(1)
                score = score.masked_fill(own & later, math.inf)
            top = th.topk(score, min(n_keep, stop - start), dim=1, largest=False)
            if start == 0:
                best_score, best_index = top.values, top.indices
            else:
                score = th.cat([best_score, top.values], dim=1)
                index = th.cat([best_index, top.indices + start], dim=1)
                best_score, order = th.topk(score, n_keep, dim=1, largest=False)
                best_index = th.gather(index, 1, order)

        shortlisted = th.isfinite(best_score)
        if n_keep < k:  # fewer stored slots than K
            pad = k - n_keep
            best_index = th.cat([best_index, th.zeros((batch, pad), dtype=th.long, device=self.device)], dim=1)
            shortlisted = th.cat([shortlisted, th.zeros((batch, pad), dtype=th.bool, device=self.device)], dim=1)
        chosen = self._with_exact_distances(queries, key, best_index, shortlisted)
        return Neighbors(index=chosen.index[:, :k], distance=chosen.distance[:, :k], valid=chosen.valid[:, :k])

    def _with_exact_distances(self, queries: th.Tensor, key: KeyName, index: th.Tensor, valid: th.Tensor) -> Neighbors:
        """Exact ``|q - k|`` of chosen slots, sorted; the one path for cached and searched lists."""
        index = index.masked_fill(~valid, 0)
        distance = (self._key_table(key)[index] - queries.unsqueeze(1)).norm(dim=-1).masked_fill(~valid, math.inf)
        distance, order = th.sort(distance, dim=1, stable=True)
        index = th.gather(index, 1, order)
        valid = th.isfinite(distance)
        return Neighbors(index=index.masked_fill(~valid, 0), distance=distance, valid=valid)

    def slot_neighbors(self, slots: th.Tensor, key: KeyName) -> Neighbors:
        """The K nearest of stored slots (flat indices), excluding each slot and its episode's
        later slots: read from the cache where the key is cached, else searched."""
        if key in self.cached_keys:
            # Lists are kept sorted, with the exact distances that a search would compute.
            index = self.cache_index[key][slots, : self.n_neighbors]
            distance = self.cache_distance[key][slots, : self.n_neighbors]
            return Neighbors(index=index.clamp_min(0), distance=distance, valid=index >= 0)
        episode, step = self.slot_meta(slots)
        return self.nearest(self._key_table(key)[slots], key, self.n_neighbors, episode, step)

    def successor_neighbors(
        self, slots: th.Tensor, next_observations: th.Tensor, needed: th.Tensor | None = None
    ) -> Neighbors:
        """State-key neighbours of each slot's next state, excluding its episode from step t+1 on.

        Where the successor slot is stored (same episode, next step) its state is the next state
        and its own list is the answer; at episode ends and at the newest slot the next state is
        not stored and is searched, for the rows where ``needed`` (default: all) is True; the
        others come back invalid.
        """
        n_cols = self.n_columns
        successor = ((slots // n_cols + 1) % self.capacity) * n_cols + slots % n_cols
        episode, step = self.slot_meta(slots)
        successor_episode, successor_step = self.slot_meta(successor)
        stored = (successor_episode == episode) & (successor_step == step + 1)
        neighbors = self.slot_neighbors(successor, "state")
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

    def _update_neighbor_cache(self, row: int, n_written: int, old_keys: dict[KeyName, th.Tensor] | None) -> None:
        """Keep every cached list exact after writing ``n_written`` slots of ``row``.

        Overwritten slots (whose keys were ``old_keys``) leave the lists that held them (a list
        left with fewer than K is searched again). Each new slot gets its own list from one pass
        over the stored keys (it has no later slot yet, so only itself is excluded), and enters
        the lists whose bound it beats, except those of its own episode's earlier slots (it is
        their future). The same pass finds the lists that held the overwritten slots.
        """
        k, n = self.n_neighbors, self.n_slots
        length = k + _CACHE_SLACK
        new = th.arange(row * self.n_columns, row * self.n_columns + n_written, device=self.device)
        episode = self.episode.view(-1)[:n]
        for key in self.cached_keys:
            keys = self.keys(key)
            queries = keys[new]
            norms = self.key_norms[key][:n]
            if old_keys is None:
                dots = queries @ keys.T  # (n_written, n)
            else:
                old = old_keys[key]
                both = th.cat([old, queries]) @ keys.T
                self._drop_from_lists(key, new, old, both[:n_written], n)
                dots = both[n_written:]

            n_keep = min(length + 1 + _RERANK_MARGIN, n)
            shortlist = th.topk(norms.unsqueeze(0) - 2 * dots, n_keep, dim=1, largest=False).indices
            exact = (keys[shortlist] - queries.unsqueeze(1)).norm(dim=-1)
            exact = exact.masked_fill(shortlist == new.unsqueeze(1), math.inf)  # not its own neighbour
            exact, order = th.sort(exact, dim=1, stable=True)
            shortlist = th.gather(shortlist, 1, order)
            found = min(length, n_keep)
            listed = th.full((n_written, length), -1, dtype=th.long, device=self.device)
            listed_distance = th.full((n_written, length), math.inf, device=self.device)
            listed[:, :found] = shortlist[:, :found].masked_fill(~th.isfinite(exact[:, :found]), -1)
            listed_distance[:, :found] = exact[:, :found]
            self.cache_index[key][new] = listed
            self.cache_distance[key][new] = listed_distance
            # every slot nearer than the (L+1)-th is listed; inf when all eligible slots are
            self.cache_bound[key][new] = exact[:, length] if n_keep > length else math.inf
            self._refresh_threshold(key, new)

            candidate = self._within_bounds(key, dots, norms[new], n)
            for j in range(n_written):
                rows = th.nonzero(candidate[j]).squeeze(1)
                # not its own episode's earlier slots (it is their future), nor this row's new slots
                rows = rows[(episode[rows] != episode[new[j]]) & (rows.unsqueeze(1) != new).all(1)]
                if rows.numel():
                    self._insert(key, rows, new[j], (keys[rows] - queries[j]).norm(dim=-1))

    @contextmanager
    def deferred_cache_updates(self, block_size: int = 512) -> Iterator[None]:
        """Write many transitions without maintaining the cache, then rebuild it in one pass of
        batched searches (for pre-filling a large memory: far cheaper than one update per write)."""
        self._cache_deferred = True
        try:
            yield
        finally:
            self._cache_deferred = False
            self.rebuild_neighbor_cache(block_size)

    def rebuild_neighbor_cache(self, block_size: int = 512) -> None:
        """Recompute every cached list by brute-force search."""
        length = self.n_neighbors + _CACHE_SLACK
        for key in self.cached_keys:
            for start in range(0, self.n_slots, block_size):
                rows = th.arange(start, min(start + block_size, self.n_slots), device=self.device)
                episode, step = self.slot_meta(rows)
                found = self.nearest(self._key_table(key)[rows], key, length + 1, episode, step)
                self.cache_index[key][rows] = found.index[:, :length].masked_fill(~found.valid[:, :length], -1)
                self.cache_distance[key][rows] = found.distance[:, :length]
                self.cache_bound[key][rows] = found.distance[:, length]
                self._refresh_threshold(key, rows)

    def _within_bounds(self, key: KeyName, dots: th.Tensor, query_norms: th.Tensor, n: int) -> th.Tensor:
        """``(queries, n)``: whether each query key may lie within each list's bound, from the queries'
        dot products with the stored keys and their squared norms (a superset: see cache_threshold)."""
        return dots >= self.cache_threshold[key][:n].unsqueeze(0) + 0.5 * (1 - 1e-5) * query_norms.unsqueeze(1)

    def _refresh_threshold(self, key: KeyName, rows: th.Tensor) -> None:
        bound = self.cache_bound[key][rows]
        self.cache_threshold[key][rows] = 0.5 * ((1 - 1e-5) * self.key_norms[key][rows] - bound.square()) - 1e-12

    def _drop_from_lists(self, key: KeyName, slots: th.Tensor, old_keys: th.Tensor, old_dots: th.Tensor, n: int) -> None:
        """Remove overwritten ``slots`` (their keys were ``old_keys``, with ``old_dots`` their dot
        products with the stored keys) from every list; search again where fewer than K remain."""
        index, distance, bound = self.cache_index[key], self.cache_distance[key], self.cache_bound[key]
        # Listed entries are never farther than their list's bound, so only lists whose bound the old
        # key is within can hold it: the insertion test, applied to the old key, with the same margin.
        within = self._within_bounds(key, old_dots, (old_keys * old_keys).sum(1), n)
        rows = th.nonzero(within.any(0) if within.shape[0] > 1 else within[0]).squeeze(1)
        held = (index[rows].unsqueeze(-1) == slots).any(-1)  # (rows, length)
        hit = held.any(1)
        rows, held = rows[hit], held[hit]
        if rows.numel() == 0:
            return
        keep = ~held
        # Stable sort on "dropped" moves the kept entries forward in their distance order.
        order = th.sort((~keep).to(th.uint8), dim=1, stable=True).indices
        index[rows] = th.gather(index[rows].masked_fill(~keep, -1), 1, order)
        distance[rows] = th.gather(distance[rows].masked_fill(~keep, math.inf), 1, order)
        short = rows[(index[rows, : self.n_neighbors] < 0).any(1) & th.isfinite(bound[rows])]
        if short.numel():
            episode, step = self.slot_meta(short)
            length = self.n_neighbors + _CACHE_SLACK
            again = self.nearest(self._key_table(key)[short], key, length + 1, episode, step)
            index[short] = again.index[:, :length].masked_fill(~again.valid[:, :length], -1)
            distance[short] = again.distance[:, :length]
            bound[short] = again.distance[:, length]
            self._refresh_threshold(key, short)

    def _insert(self, key: KeyName, rows: th.Tensor, slot: th.Tensor, slot_distance: th.Tensor) -> None:
        """Put ``slot`` into the lists of ``rows`` whose bound it beats."""
        index, distance, bound = self.cache_index[key], self.cache_distance[key], self.cache_bound[key]
        # A list searched again after an overwrite may hold the new slot already.
        beats = (slot_distance < bound[rows]) & ~(index[rows] == slot).any(1)
        rows, slot_distance = rows[beats], slot_distance[beats]
        merged_distance = th.cat([distance[rows], slot_distance.unsqueeze(1)], dim=1)
        merged_index = th.cat([index[rows], slot.expand(rows.numel(), 1)], dim=1)
        merged_distance, order = th.sort(merged_distance, dim=1, stable=True)
        merged_index = th.gather(merged_index, 1, order)
        index[rows] = merged_index[:, :-1]
        distance[rows] = merged_distance[:, :-1]
        # The entry that fell off the end (inf if the list had room) is the new bound.
        bound[rows] = th.minimum(bound[rows], merged_distance[:, -1])
        self._refresh_threshold(key, rows)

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
        episode = self.episode.view(-1)[flat]
        step = self.step.view(-1)[flat]
        mask = neighbors.valid.unsqueeze(-1) & (episode == episode[..., :1]) & (step == step[..., :1] + offsets)
        if cut_episode is not None:
            future = (episode == cut_episode.view(-1, 1, 1)) & (step >= cut_from_step.view(-1, 1, 1))
            mask = mask & ~future
        mask = th.cumprod(mask.to(th.uint8), dim=-1).bool()  # once cut, stays cut
        weight = mask.to(th.float32)
        observations = actions = None
        if with_states:
            observations = self.observations.view(-1, self.obs_dim)[flat] * weight.unsqueeze(-1)
            actions = self.actions.view(-1, self.action_dim)[flat] * weight.unsqueeze(-1)
        return Trajectories(
            observations=observations, actions=actions, rewards=self.rewards.view(-1)[flat] * weight, mask=mask
        )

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
        """The written rows and everything retrieval needs, on the CPU."""
        rows = self.n_rows_written
        tensors = {
            name: getattr(self, name)[:rows].cpu()
            for name in (
                "observations",
                "actions",
                "rewards",
                "episode",
                "step",
                "episode_return",
                "state_keys",
                "state_action_keys",
            )
        }
        tensors["state_projection"] = self.state_projection.cpu()
        tensors["state_action_projection"] = self.state_action_projection.cpu()
        for key in self.cached_keys:
            tensors[f"cache_index_{key}"] = self.cache_index[key][: self.n_slots].cpu()
            tensors[f"cache_distance_{key}"] = self.cache_distance[key][: self.n_slots].cpu()
            tensors[f"cache_bound_{key}"] = self.cache_bound[key][: self.n_slots].cpu()
        return {
            **tensors,
            "capacity": self.capacity,
            "n_columns": self.n_columns,
            "gamma": self.gamma,
            "next_episode_id": self.next_episode_id,
            "n_neighbors": self.n_neighbors,
            "cached_keys": ",".join(self.cached_keys),
        }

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
        for name in (
            "observations",
            "actions",
            "rewards",
            "episode",
            "step",
            "episode_return",
            "state_keys",
            "state_action_keys",
        ):
            getattr(memory, name)[:rows] = state[name].to(memory.device)
        memory.n_rows_written = rows
        slots = th.arange(memory.n_slots, device=memory.device)
        for key in ("state", "state_action"):
            memory.key_norms[key][slots] = memory._key_table(key)[slots].square().sum(1)
        for key in cached_keys:
            memory.cache_index[key][: memory.n_slots] = state[f"cache_index_{key}"].to(memory.device)
            memory.cache_distance[key][: memory.n_slots] = state[f"cache_distance_{key}"].to(memory.device)
            memory.cache_bound[key][: memory.n_slots] = state[f"cache_bound_{key}"].to(memory.device)
            memory._refresh_threshold(key, slots)
        memory.next_episode_id = int(state["next_episode_id"])
        memory.start_new_episodes()
        return memory


def neighbor_weights(
    distance: th.Tensor, valid: th.Tensor, weighting: str = "softmin", temperature: float | None = None
) -> th.Tensor:
    """Weights ``w_n`` over the K neighbours, summing to 1 over the valid ones (0 if none).

    ``softmin``: ``softmax(-d / T)``; ``T`` defaults to the mean valid neighbour distance of the
    batch, so the weights do not depend on the observation scale. ``inverse``: the NEC kernel
    ``1 / (d^2 + 1e-3)``. ``uniform``: equal weights.
    """
    if weighting == "uniform":
        raw = valid.to(th.float32)
    elif weighting == "inverse":
        raw = th.where(valid, 1.0 / (distance.square() + _INVERSE_DELTA), th.zeros_like(distance))
    elif weighting == "softmin":
        finite = th.where(valid, distance, th.zeros_like(distance))
        if temperature is None:
            temp = finite.sum() / valid.sum().clamp_min(1)
        else:
            temp = th.as_tensor(temperature, dtype=distance.dtype, device=distance.device)
        temp = th.where(temp > 0, temp, th.ones_like(temp))  # all distances 0: uniform
        nearest = finite.masked_fill(~valid, math.inf).amin(dim=-1, keepdim=True)
        nearest = th.where(th.isfinite(nearest), nearest, th.zeros_like(nearest))  # shift for stability
        raw = th.where(valid, th.exp(-(finite - nearest) / temp), th.zeros_like(distance))
    else:
        raise ValueError(f"Unknown neighbor_weighting {weighting!r}; use one of {WEIGHTINGS}.")
    return raw / raw.sum(dim=-1, keepdim=True).clamp_min(1e-30)
