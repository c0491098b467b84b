"""The transitions the memory reads: the replay buffer's own arrays, or, without a buffer, its own copy.

A memory bound to a replay buffer reads the buffer's ``observations``, ``actions`` and ``rewards`` (and, to
save them, ``next_observations``, ``dones`` and ``timeouts``) in place: nothing is stored twice. A memory
without one (a loaded model that only acts, or the memory alone) holds them itself, in the same layout
``(rows, columns, ...)``.
"""

from __future__ import annotations

import numpy as np

# The arrays of a transition, as SB3's ReplayBuffer names them; the first three are what retrieval reads.
READ = ("observations", "actions", "rewards")
EXTRA = ("next_observations", "dones", "timeouts")


class Transitions:
    """``(rows, columns, ...)`` arrays of stored transitions.

    :param capacity: rows
    :param n_columns: env columns
    :param obs_dim: size of the flat observation
    :param action_dim: size of the flat action
    """

    def __init__(self, capacity: int, n_columns: int, obs_dim: int, action_dim: int) -> None:
        self.capacity, self.n_columns = capacity, n_columns
        self.obs_dim, self.action_dim = obs_dim, action_dim
        # np.zeros maps pages only when written: a memory that never stores a row costs nothing here
        self.observations = np.zeros((capacity, n_columns, obs_dim), np.float32)
        self.actions = np.zeros((capacity, n_columns, action_dim), np.float32)
        self.rewards = np.zeros((capacity, n_columns), np.float32)
        self.next_observations: np.ndarray | None = None
        self.dones: np.ndarray | None = None
        self.timeouts: np.ndarray | None = None
        self.bound = False

    def bind(self, arrays: dict[str, np.ndarray]) -> None:
        """Read these arrays (a replay buffer's, by SB3's names) from now on, in place."""
        for name in (*READ, *EXTRA):
            array = arrays[name]
            if array.shape[:2] != (self.capacity, self.n_columns):
                raise ValueError(
                    f"The buffer's {name} have {array.shape[:2]} rows x columns; the memory has "
                    f"{(self.capacity, self.n_columns)}. Build the memory for this buffer."
                )
            setattr(self, name, array)
        self.bound = True

    def put(self, row: int, observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """Store a row's transitions (a bound memory reads them from the buffer, which stored them already)."""
        if self.bound:
            return
        n = len(observations)
        self.observations[row, :n] = observations.reshape(n, -1)
        self.actions[row, :n] = actions.reshape(n, -1)
        self.rewards[row, :n] = rewards.reshape(n)

    def flat(self, name: str) -> np.ndarray:
        """``(rows * columns, dim)`` view of an array (by flat slot), ``(rows * columns,)`` for rewards."""
        array = getattr(self, name)
        return array.reshape(self.capacity * self.n_columns, -1) if array.ndim == 3 else array.reshape(-1)

    def rows(self, n: int) -> dict[str, np.ndarray]:
        """Copies of the first ``n`` rows of every array held (a copy: a view would carry the whole array)."""
        out = {name: np.array(getattr(self, name)[:n]) for name in READ}
        for name in EXTRA:
            array = getattr(self, name)
            if array is not None:
                out[name] = np.array(array[:n])
        return out

    def load_rows(self, arrays: dict[str, np.ndarray]) -> None:
        """Own copies of saved rows (``rows``'s output), the rest of the capacity empty."""
        n = len(arrays["observations"])
        for name in READ:
            source = arrays[name]
            target = np.zeros((self.capacity, *source.shape[1:]), source.dtype)
            target[:n] = source
            setattr(self, name, target)
        for name in EXTRA:
            if name in arrays:
                source = arrays[name]
                target = np.zeros((self.capacity, *source.shape[1:]), source.dtype)
                target[:n] = source
                setattr(self, name, target)
        self.bound = False
