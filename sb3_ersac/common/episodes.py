"""Which episode each memory slot belongs to, its step in it, and the episode's return from that step on.

Episode ids are unique over all env columns and never reused, so "is slot j the successor of slot i"
is answered by ids alone, also after the ring wraps and overwrites old rows.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _write_returns(rewards, returns, last_row, column, length, gamma):
    """``G_t = r_t + gamma G_{t+1}`` (float64) over the episode's rows still in the ring, newest first."""
    capacity = rewards.shape[0]
    running = 0.0
    for i in range(min(length, capacity)):
        row = (last_row - i) % capacity
        running = np.float64(rewards[row, column]) + gamma * running
        returns[row, column] = running


class Episodes:
    """Per slot ``(row, column)``: episode id (``-1``: never written), step, and discounted return from that
    step on (NaN until the episode ends).

    :param capacity: rows
    :param n_columns: env columns
    :param gamma: discount of the returns
    """

    def __init__(self, capacity: int, n_columns: int, gamma: float) -> None:
        self.gamma = float(gamma)
        self.episode = np.full((capacity, n_columns), -1, np.int64)
        self.step = np.zeros((capacity, n_columns), np.int64)
        self.episode_return = np.full((capacity, n_columns), np.nan, np.float32)
        self.open_episode = np.arange(n_columns, dtype=np.int64)
        self.open_step = np.zeros(n_columns, np.int64)
        self.next_episode_id = n_columns

    def start(self, row: int, n: int) -> None:
        """Columns ``[0, n)`` of ``row`` take the next step of their open episodes."""
        self.episode[row, :n] = self.open_episode[:n]
        self.step[row, :n] = self.open_step[:n]
        self.episode_return[row, :n] = np.nan

    def end(self, row: int, n: int, episode_ends: np.ndarray, rewards: np.ndarray) -> None:
        """After ``start``: advance the open episodes; those that end here get their returns, from ``rewards``
        (the ``(capacity, n_columns)`` reward table)."""
        self.open_step[:n] += 1
        for column in np.flatnonzero(episode_ends):
            _write_returns(rewards, self.episode_return, row, int(column), int(self.open_step[column]), self.gamma)
            self.open_episode[column] = self.next_episode_id
            self.next_episode_id += 1
            self.open_step[column] = 0

    def start_new_episodes(self) -> None:
        """Close every open episode without a return (after loading a saved memory)."""
        n = len(self.open_episode)
        self.open_episode = np.arange(self.next_episode_id, self.next_episode_id + n, dtype=np.int64)
        self.next_episode_id += n
        self.open_step[:] = 0
