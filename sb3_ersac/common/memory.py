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

    observations: th.Tensor  # (B, K, d, obs_dim)
    actions: th.Tensor  # (B, K, d, action_dim)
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
        self.state_keys[row, columns] = self.state_key(observations)
        self.state_action_keys[row, columns] = self.state_action_key(observations, actions)
        self.n_rows_written = max(self.n_rows_written, row + 1)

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
        table = self.state_keys if key == "state" else self.state_action_keys
        return table[: self.n_rows_written].reshape(-1, self.key_dim)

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
        are applied before the K nearest are chosen.
        """
        batch = queries.shape[0]
        keys = self.keys(key)
        n = keys.shape[0]
        n_keep = min(k + _RERANK_MARGIN, n)
        best_score = th.full((batch, n_keep), math.inf, device=self.device)
        best_index = th.zeros((batch, n_keep), dtype=th.long, device=self.device)
        episode = self.episode[: self.n_rows_written].reshape(-1)
        step = self.step[: self.n_rows_written].reshape(-1)
        block = max(1, _BLOCK_ELEMENTS // max(batch, 1))
        for start in range(0, n, block):
            stop = min(start + block, n)
            candidates = keys[start:stop]
            # |k|^2 - 2 q.k orders candidates as |q - k|^2 does; used only to shortlist.
            score = th.addmm((candidates * candidates).sum(1).unsqueeze(0), queries, candidates.T, alpha=-2.0)
            excluded = (episode[start:stop] < 0).unsqueeze(0)
            if exclude_episode is not None:
                own = episode[start:stop].unsqueeze(0) == exclude_episode.unsqueeze(1)
                later = step[start:stop].unsqueeze(0) >= exclude_from_step.unsqueeze(1)
                excluded = excluded | (own & later)
            score = score.masked_fill(excluded, math.inf)
            index = th.arange(start, stop, device=self.device).expand(batch, -1)
            score = th.cat([best_score, score], dim=1)
            index = th.cat([best_index, index], dim=1)
            best_score, order = th.topk(score, n_keep, dim=1, largest=False)
            best_index = th.gather(index, 1, order)

        shortlisted = th.isfinite(best_score)
        distance = (keys[best_index] - queries.unsqueeze(1)).norm(dim=-1) if n else best_score
        distance = distance.masked_fill(~shortlisted, math.inf)
        distance, order = th.sort(distance, dim=1)
        index = th.gather(best_index, 1, order)
        if n_keep < k:  # fewer stored slots than K
            pad = k - n_keep
            distance = th.cat([distance, th.full((batch, pad), math.inf, device=self.device)], dim=1)
            index = th.cat([index, th.zeros((batch, pad), dtype=th.long, device=self.device)], dim=1)
        distance, index = distance[:, :k], index[:, :k]
        valid = th.isfinite(distance)
        return Neighbors(index=index.masked_fill(~valid, 0), distance=distance, valid=valid)

    def trajectories(
        self,
        neighbors: Neighbors,
        length: int,
        cut_episode: th.Tensor | None = None,
        cut_from_step: th.Tensor | None = None,
    ) -> Trajectories:
        """Gather ``length`` steps from each neighbour on, masked at episode ends.

        A step that belongs to episode ``cut_episode[b]`` at step ``>= cut_from_step[b]`` is
        masked too: with the query's own episode, it is information acting never has.
        """
        row = neighbors.index // self.n_columns  # (B, K)
        column = neighbors.index % self.n_columns
        offsets = th.arange(length, device=self.device)
        rows = (row.unsqueeze(-1) + offsets) % self.capacity  # (B, K, d)
        columns = column.unsqueeze(-1).expand_as(rows)
        episode = self.episode[rows, columns]
        step = self.step[rows, columns]
        mask = neighbors.valid.unsqueeze(-1) & (episode == episode[..., :1]) & (step == step[..., :1] + offsets)
        if cut_episode is not None:
            future = (episode == cut_episode.view(-1, 1, 1)) & (step >= cut_from_step.view(-1, 1, 1))
            mask = mask & ~future
        mask = th.cumprod(mask.to(th.uint8), dim=-1).bool()  # once cut, stays cut
        weight = mask.to(th.float32)
        return Trajectories(
            observations=self.observations[rows, columns] * weight.unsqueeze(-1),
            actions=self.actions[rows, columns] * weight.unsqueeze(-1),
            rewards=self.rewards[rows, columns] * weight,
            mask=mask,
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
        return {
            **tensors,
            "capacity": self.capacity,
            "n_columns": self.n_columns,
            "gamma": self.gamma,
            "next_episode_id": self.next_episode_id,
        }

    @classmethod
    def from_state_dict(cls, state: dict, device: th.device | str = "cpu") -> EpisodicMemory:
        """Rebuild a memory saved by :meth:`state_dict`; every episode starts afresh."""
        obs_dim = state["observations"].shape[-1]
        action_dim = state["actions"].shape[-1]
        key_dim = state["state_keys"].shape[-1]
        memory = cls(state["capacity"], state["n_columns"], obs_dim, action_dim, key_dim, state["gamma"], 0, device)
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
