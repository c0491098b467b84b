"""What retrieval reads for found neighbours: weights, trajectories packed as the past-state block, returns.

Compiled with numba; reads the replay buffer's own arrays (flat slot ``row * n_columns + column``) and
the memory's episode tables. A trajectory is ``d`` steps of the neighbour's own episode from the
neighbour on: masked at its episode's end, at overwritten rows, and where it reaches the query's own
episode at ``cut_from_step`` or later (information acting never has); once cut, it stays cut.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

WEIGHTINGS = ("softmin", "inverse", "uniform")
# The NEC kernel 1 / (d^2 + delta).
_INVERSE_DELTA = 1e-3


def weighting_code(weighting: str) -> int:
    if weighting not in WEIGHTINGS:
        raise ValueError(f"Unknown neighbor_weighting {weighting!r}; use one of {WEIGHTINGS}.")
    return WEIGHTINGS.index(weighting)


@njit(cache=True)
def _weights(distance, valid, code, temperature, out):
    """One query's weights over its K neighbours, summing to 1 over the valid ones (0 if none)."""
    k = distance.shape[0]
    n_valid, total, nearest = 0, 0.0, np.inf
    for j in range(k):
        if valid[j]:
            n_valid += 1
            total += distance[j]
            nearest = min(nearest, distance[j])
    scale = temperature
    if scale <= 0:  # per query: the mean of its own valid distances
        scale = total / max(n_valid, 1)
    if not scale > 0:  # all distances 0: uniform
        scale = 1.0
    raw_sum = 0.0
    for j in range(k):
        raw = 0.0
        if valid[j]:
            if code == 0:
                raw = math.exp(-(distance[j] - nearest) / scale)
            elif code == 1:
                raw = 1.0 / (distance[j] * distance[j] + _INVERSE_DELTA)
            else:
                raw = 1.0
        out[j] = raw
        raw_sum += raw
    raw_sum = max(raw_sum, 1e-30)
    for j in range(k):
        out[j] /= raw_sum


@njit(cache=True)
def _weights_batch(distance, valid, code, temperature, out):
    row = np.empty(distance.shape[1], np.float64)
    for b in range(distance.shape[0]):
        _weights(distance[b], valid[b], code, temperature, row)
        out[b] = row


def neighbor_weights(
    distance: np.ndarray, valid: np.ndarray, weighting: str = "softmin", temperature: float | None = None
) -> np.ndarray:
    """Weights ``w_n`` ``(B, K)`` float32 over the K neighbours, summing to 1 over the valid ones (0 if none).

    ``softmin``: ``softmax(-d / T)``; ``T`` defaults to the mean of the query's own valid neighbour distances,
    so the weights depend neither on the observation scale nor on the rest of the batch. ``inverse``: the NEC
    kernel ``1 / (d^2 + 1e-3)``. ``uniform``: equal weights.
    """
    code = weighting_code(weighting)
    distance = np.ascontiguousarray(distance, np.float64)
    out = np.empty(distance.shape, np.float32)
    _weights_batch(distance, np.ascontiguousarray(valid, np.bool_), code, 0.0 if temperature is None else temperature, out)
    return out


@njit(cache=True, inline="always")
def _step_slot(slot, j, n_columns, n_slots):
    """The flat slot ``j`` rows after ``slot`` in its column, around the ring."""
    return (slot + j * n_columns) % n_slots


@njit(cache=True, inline="always")
def _step_valid(slot_episode, slot_step, first, flat, j, cut_episode, cut_from_step):
    if slot_episode[flat] != slot_episode[first] or slot_step[flat] != slot_step[first] + j:
        return False
    return not (slot_episode[flat] == cut_episode and slot_step[flat] >= cut_from_step)


@njit(cache=True)
def _pack(state, observations, actions, slot_episode, slot_step, index, distance, valid, cut_episode, cut_from_step,
          length, n_columns, code, temperature, out):  # fmt: skip
    """``s^e = [s ; steps ; mask ; weights]`` per query (the layout of ``past_block.PastBlockLayout``)."""
    batch, k = index.shape
    obs_dim, action_dim = observations.shape[1], actions.shape[1]
    step_dim = obs_dim + action_dim
    n_slots = slot_episode.shape[0]
    steps_at = obs_dim
    mask_at = steps_at + k * length * step_dim
    weights_at = mask_at + k * length
    weights = np.empty(k, np.float64)
    for b in range(batch):
        row = out[b]
        row[:] = 0.0
        for i in range(obs_dim):
            row[i] = state[b, i]
        _weights(distance[b], valid[b], code, temperature, weights)
        for n in range(k):
            row[weights_at + n] = weights[n]
            if not valid[b, n]:
                continue
            first = index[b, n]
            for j in range(length):
                flat = _step_slot(first, j, n_columns, n_slots)
                if not _step_valid(slot_episode, slot_step, first, flat, j, cut_episode[b], cut_from_step[b]):
                    break
                row[mask_at + n * length + j] = 1.0
                at = steps_at + (n * length + j) * step_dim
                for i in range(obs_dim):
                    row[at + i] = observations[flat, i]
                for i in range(action_dim):
                    row[at + obs_dim + i] = actions[flat, i]


@njit(cache=True)
def _returns(rewards, slot_episode, slot_step, index, valid, cut_episode, cut_from_step, horizon, n_columns, gamma,
             reward_divisor, reward_clip, out_return, out_valid):  # fmt: skip
    """``G_n = sum_{j < horizon} gamma^j r_{n+j}`` over each neighbour's valid steps (rewards divided and clipped
    as SB3 normalises them), and whether its first step is valid."""
    batch, k = index.shape
    n_slots = slot_episode.shape[0]
    for b in range(batch):
        for n in range(k):
            total = 0.0
            out_valid[b, n] = False
            if valid[b, n]:
                first = index[b, n]
                discount = 1.0
                for j in range(horizon):
                    flat = _step_slot(first, j, n_columns, n_slots)
                    if not _step_valid(slot_episode, slot_step, first, flat, j, cut_episode[b], cut_from_step[b]):
                        break
                    if j == 0:
                        out_valid[b, n] = True
                    reward = min(max(rewards[flat] / reward_divisor, -reward_clip), reward_clip)
                    total += discount * reward
                    discount *= gamma
            out_return[b, n] = total


@njit(cache=True)
def _weighted_sum(values, distance, valid, code, temperature, out):
    """``sum_n w_n v_n`` per query, the weights renormalised over ``valid``."""
    weights = np.empty(values.shape[1], np.float64)
    for b in range(values.shape[0]):
        _weights(distance[b], valid[b], code, temperature, weights)
        total = 0.0
        for n in range(values.shape[1]):
            if valid[b, n]:
                total += weights[n] * values[b, n]
        out[b] = total
