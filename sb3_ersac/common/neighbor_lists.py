"""Per-slot nearest-neighbour lists, kept exact on every write.

For each stored slot ``i`` the list holds its ``length`` nearest slots under the sampling exclusions
(its own slot and its episode's later slots), sorted by distance then slot, ``-1`` past the end, and a
*bound*: the squared distance and slot of the first one past the list (``inf`` / ``-1`` where there is
none). Every eligible slot that comes before the bound is in the list, so while a list holds at least
``K`` entries its first ``K`` are the exact K nearest; sampling reads them instead of searching.

A write of slot ``j`` (one kernel, :func:`_write_slots`) costs a few paths of the :class:`KeyTree`:

1. ``j``'s old key leaves the tree and every list that holds it (the lists whose bound ball holds
   the old key: one :meth:`KeyTree.within` query). A list left with fewer than ``K`` entries and a
   finite bound is searched again.
2. ``j`` gets its own list (one search), enters the lists whose bound it comes before (one ``within``
   query; not the lists of its own episode's earlier slots, whose future it is), and joins the tree.

The bounds are the tree's balls, so ``within`` prunes with them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sb3_ersac.common.knn import (
    KeyTree,
    _before,
    _insert,
    _knn_batch,
    _knn_one,
    _raise_path,
    _refit_path,
    _remove,
    _squared,
    _within_one,
)

# Lists hold K + this many neighbours, so a list that loses entries to overwrites still holds its K
# nearest and needs a new search only rarely.
SLACK = 2


@njit(cache=True)
def _store_search(keys, lo, hi, child, count, members, index, bound, bound_slot, slot_episode, slot_step, slot,
                  scratch_index, scratch_squared):  # fmt: skip
    """Search the ``length + 1`` nearest of ``slot`` (its episode from its own step on excluded): the first
    ``length`` become its list, the last its bound."""
    length = index.shape[1]
    _knn_one(
        keys, lo, hi, child, count, members, keys[slot].astype(np.float64), length + 1, slot_episode, slot_step,
        slot_episode[slot], slot_step[slot], scratch_index, scratch_squared,
    )  # fmt: skip
    for j in range(length):
        index[slot, j] = scratch_index[j]
    bound[slot] = scratch_squared[length]
    bound_slot[slot] = scratch_index[length]


@njit(cache=True)
def _search_list(keys, lo, hi, child, parent, count, members, reach, node_of, index, bound, bound_slot,
                 slot_episode, slot_step, slot, scratch_index, scratch_squared):  # fmt: skip
    """Search the list of ``slot`` afresh (its episode from its own step on excluded) and keep its ball."""
    old = bound[slot]
    _store_search(keys, lo, hi, child, count, members, index, bound, bound_slot, slot_episode, slot_step, slot,
                  scratch_index, scratch_squared)  # fmt: skip
    leaf = node_of[slot]
    if leaf >= 0:
        if bound[slot] >= old:
            _raise_path(keys, reach, parent, bound, slot, leaf)
        else:
            _refit_path(keys, lo, hi, child, parent, count, members, reach, bound, leaf)


@njit(cache=True)
def _leave(keys, lo, hi, child, parent, count, members, reach, node_of, position, index, bound, slot, k, repair, n_repair):
    """``slot``'s old key leaves the tree and every list that holds it; lists left with fewer than ``k`` entries
    and a finite bound are noted in ``repair``. Returns ``repair`` (grown where needed) and its length."""
    length = index.shape[1]
    _remove(keys, lo, hi, child, parent, count, members, reach, bound, node_of, position, slot)
    found_slot, _, n = _within_one(
        keys, lo, hi, child, count, members, reach, bound, keys[slot].astype(np.float64),
        np.empty(64, np.int64), np.empty(64, np.float64),
    )  # fmt: skip
    for f in range(n):
        row = found_slot[f]
        at = -1
        for j in range(length):
            if index[row, j] == slot:
                at = j
                break
        if at < 0:
            continue
        for j in range(at, length - 1):
            index[row, j] = index[row, j + 1]
        index[row, length - 1] = -1
        if index[row, k - 1] < 0 and bound[row] < np.inf:
            if n_repair == repair.shape[0]:
                repair = np.concatenate((repair, np.empty(max(8, n_repair), np.int64)))
            repair[n_repair] = row
            n_repair += 1
    return repair, n_repair


@njit(cache=True)
def _enter_list(keys, lo, hi, child, parent, count, members, reach, node_of, index, bound, bound_slot, row, slot, squared):
    """Put ``slot`` (at squared distance ``squared``, before the bound) into the sorted list of ``row``."""
    length = index.shape[1]
    row_key = keys[row].astype(np.float64)
    at = length
    while at > 0:
        previous = index[row, at - 1]
        if previous >= 0 and not _before(squared, slot, _squared(keys, previous, row_key), previous):
            break
        at -= 1
    if at == length:  # after every entry of a full list: it becomes the bound
        bound[row] = squared
        bound_slot[row] = slot
        _refit_path(keys, lo, hi, child, parent, count, members, reach, bound, node_of[row])
        return
    last = index[row, length - 1]
    if last >= 0:  # full: the last entry is pushed out and becomes the bound
        bound[row] = _squared(keys, last, row_key)
        bound_slot[row] = last
    for j in range(length - 1, at, -1):
        index[row, j] = index[row, j - 1]
    index[row, at] = slot
    if last >= 0:
        _refit_path(keys, lo, hi, child, parent, count, members, reach, bound, node_of[row])


@njit(cache=True)
def _arrive(keys, lo, hi, child, parent, count, members, reach, node_of, position, n_nodes,
            index, bound, bound_slot, slot_episode, slot_step, slot, scratch_index, scratch_squared):  # fmt: skip
    """``slot``'s new key (already in ``keys``) gets its own list, enters the lists whose bound it comes before
    (not those of its own episode's earlier slots, whose future it is) and joins the tree. Returns the node
    count."""
    length = index.shape[1]
    query = keys[slot].astype(np.float64)
    _knn_one(
        keys, lo, hi, child, count, members, query, length + 1, slot_episode, slot_step,
        slot_episode[slot], slot_step[slot], scratch_index, scratch_squared,
    )  # fmt: skip
    for j in range(length):
        index[slot, j] = scratch_index[j]
    bound[slot] = scratch_squared[length]
    bound_slot[slot] = scratch_index[length]
    found_slot, found_squared, n = _within_one(
        keys, lo, hi, child, count, members, reach, bound, query, np.empty(64, np.int64), np.empty(64, np.float64)
    )
    for f in range(n):
        row = found_slot[f]
        if not _before(found_squared[f], slot, bound[row], bound_slot[row]):
            continue
        if slot_episode[row] == slot_episode[slot] and slot_step[slot] >= slot_step[row]:
            continue  # the new slot is this list's own future
        _enter_list(keys, lo, hi, child, parent, count, members, reach, node_of, index, bound, bound_slot, row, slot,
                    found_squared[f])  # fmt: skip
    return _insert(keys, lo, hi, child, parent, count, members, reach, bound, node_of, position, n_nodes, slot)


@njit(cache=True)
def _write_slots(keys, lo, hi, child, parent, count, members, reach, node_of, position, n_nodes,
                 index, bound, bound_slot, slot_episode, slot_step, slots, new_keys, k):  # fmt: skip
    """Store ``new_keys`` at ``slots`` (their episode and step already set) and keep tree and lists exact.
    Returns the tree's new node count."""
    length = index.shape[1]
    scratch_index = np.empty(length + 1, np.int64)
    scratch_squared = np.empty(length + 1, np.float64)
    repair = np.empty(8, np.int64)
    n_repair = 0
    for s in range(slots.shape[0]):  # 1. the old keys leave
        if node_of[slots[s]] >= 0:
            repair, n_repair = _leave(keys, lo, hi, child, parent, count, members, reach, node_of, position, index,
                                      bound, slots[s], k, repair, n_repair)  # fmt: skip
    for s in range(slots.shape[0]):  # 2. the new keys arrive
        keys[slots[s]] = new_keys[s]
        n_nodes = _arrive(keys, lo, hi, child, parent, count, members, reach, node_of, position, n_nodes, index, bound,
                          bound_slot, slot_episode, slot_step, slots[s], scratch_index, scratch_squared)  # fmt: skip
    for r in range(n_repair):  # 3. lists left short by step 1, searched again
        row = repair[r]
        if index[row, k - 1] < 0 and bound[row] < np.inf:
            _search_list(keys, lo, hi, child, parent, count, members, reach, node_of, index, bound, bound_slot,
                         slot_episode, slot_step, row, scratch_index, scratch_squared)  # fmt: skip
    return n_nodes


@njit(cache=True)
def _search_all(keys, lo, hi, child, count, members, index, bound, bound_slot, slot_episode, slot_step, slots):
    """Every list of ``slots`` searched afresh (the bulk build); the caller refits the tree's reach."""
    length = index.shape[1]
    scratch_index = np.empty(length + 1, np.int64)
    scratch_squared = np.empty(length + 1, np.float64)
    for s in range(slots.shape[0]):
        _store_search(keys, lo, hi, child, count, members, index, bound, bound_slot, slot_episode, slot_step,
                      slots[s], scratch_index, scratch_squared)  # fmt: skip


@njit(cache=True)
def _read(index, keys, slots, k, out_index, out_distance):
    """The first ``k`` entries of the lists of ``slots`` and their exact distances (``inf`` past the end)."""
    for b in range(slots.shape[0]):
        slot = slots[b]
        query = keys[slot].astype(np.float64)
        for j in range(k):
            entry = index[slot, j]
            out_index[b, j] = entry
            out_distance[b, j] = np.sqrt(_squared(keys, entry, query)) if entry >= 0 else np.inf


class NeighborLists:
    """The lists of one key table, with the :class:`KeyTree` that finds what they need.

    :param keys: ``(n_slots, key_dim)`` float32, written by :meth:`write` only
    :param n_neighbors: K
    """

    def __init__(self, keys: np.ndarray, n_neighbors: int) -> None:
        n_slots = keys.shape[0]
        self.n_neighbors = int(n_neighbors)
        self.length = self.n_neighbors + SLACK
        self.index = np.full((n_slots, self.length), -1, np.int32)
        self.bound = np.full(n_slots, np.inf)  # squared; the tree's balls
        self.bound_slot = np.full(n_slots, -1, np.int32)
        self.tree = KeyTree(keys, ball=self.bound)

    @property
    def keys(self) -> np.ndarray:
        return self.tree.keys

    def write(self, slots: np.ndarray, new_keys: np.ndarray, slot_episode: np.ndarray, slot_step: np.ndarray) -> None:
        """Store ``new_keys`` at ``slots`` (their episode and step already set in the tables)."""
        tree = self.tree
        tree._reserve(2 * len(slots))
        tree.n_nodes = _write_slots(
            tree.keys, tree.lo, tree.hi, tree.child, tree.parent, tree.count, tree.members, tree.reach, tree.node_of,
            tree.position, tree.n_nodes, self.index, self.bound, self.bound_slot, slot_episode, slot_step,
            np.asarray(slots, np.int64), np.ascontiguousarray(new_keys, np.float32), self.n_neighbors,
        )  # fmt: skip
        if tree.needs_rebuild():
            tree.rebuild(np.flatnonzero(tree.node_of >= 0))

    def rebuild(self, slots: np.ndarray, slot_episode: np.ndarray, slot_step: np.ndarray) -> None:
        """Tree and lists of ``slots`` afresh (every other slot leaves them)."""
        tree = self.tree
        self.index.fill(-1)
        self.bound.fill(np.inf)
        self.bound_slot.fill(-1)
        tree.rebuild(slots)
        _search_all(tree.keys, tree.lo, tree.hi, tree.child, tree.count, tree.members, self.index, self.bound,
                    self.bound_slot, slot_episode, slot_step, np.asarray(slots, np.int64))  # fmt: skip
        tree.refit()

    def read(self, slots: np.ndarray, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(index, distance)`` ``(B, k)`` of the lists of ``slots`` (``-1`` / ``inf`` past the end)."""
        k = self.n_neighbors if k is None else k
        slots = np.asarray(slots, np.int64)
        index = np.empty((len(slots), k), np.int64)
        distance = np.empty((len(slots), k), np.float64)
        _read(self.index, self.keys, slots, k, index, distance)
        return index, distance


__all__ = ["SLACK", "NeighborLists", "_knn_batch"]
