"""Exact k-nearest-neighbour search over a key table that changes one slot at a time.

Compiled with numba (``cache=True``: compiled once per install, then read from disk). The search runs on
the CPU on NumPy arrays, next to SB3's NumPy replay buffer, whatever the model's device.

:class:`KeyTree` is a k-d tree over the stored slots of one ``(n_slots, key_dim)`` float32 key table.
Every node keeps the exact bounding box of the keys below it, their number, and what their *balls*
(squared radii, one per slot, see :meth:`KeyTree.within`) reach: the largest, and a box that holds them
all. Boxes, counts and reaches are kept exact on every insert and removal (the path to the root is
refitted), so both searches prune with true bounds and stay exact, and a write costs a path of the
tree: about ``log N``, not ``N``. A full leaf is split at the median of its widest side; the tree is
rebuilt from scratch when removals have left it with many more nodes than a fresh build would have.

All distances are squared L2 in float64 from the float32 keys, summed in coordinate order, and ties go
to the lower slot index, so the choice of the K nearest is exact at any key scale (float64 keeps about
1e-16 of the keys' norms, far below the gaps between neighbours) and every path that sees the same
keys chooses the same neighbours. A box's lower bound is computed from coordinates that lie between
the query and the keys, with the same rounding, so it is never above a member's distance.

Exclusions: query ``b`` may not choose a slot of episode ``episode[b]`` at step ``>= from_step[b]``
(``episode[b] < 0``: no exclusion).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Keys per leaf at most; a full leaf splits in two.
LEAF_SIZE = 32
# A rebuild packs leaves this full, so that inserts fill them before they split.
_BUILD_LEAF = LEAF_SIZE // 2
# Relative room a ball's box keeps around it, far above float64 rounding of the keys and radii: the boxes
# only prune, and every slot they let through is measured exactly.
_BALL_SLACK = 1e-9
# Relative room of the float32 reach, above float32's rounding (6e-8).
_FLOAT32_ROOM = 1e-6
# Rebuilt when the nodes exceed this many times a fresh build's, plus a floor.
_REBUILD_FACTOR = 3
_REBUILD_FLOOR = 4096


@njit(cache=True, inline="always")
def _squared(keys: np.ndarray, slot: int, query: np.ndarray) -> float:
    total = 0.0
    for d in range(query.shape[0]):
        diff = np.float64(keys[slot, d]) - query[d]
        total += diff * diff
    return total


@njit(cache=True, inline="always")
def _box_squared(lo: np.ndarray, hi: np.ndarray, node: int, query: np.ndarray) -> float:
    """A lower bound on the squared distance from ``query`` to any key in the node's box."""
    total = 0.0
    for d in range(query.shape[0]):
        q = query[d]
        low, high = np.float64(lo[node, d]), np.float64(hi[node, d])
        if q < low:
            diff = low - q
            total += diff * diff
        elif q > high:
            diff = q - high
            total += diff * diff
    return total


@njit(cache=True, inline="always")
def _before(distance: float, slot: int, other_distance: float, other_slot: int) -> bool:
    """Whether ``(distance, slot)`` comes before ``(other_distance, other_slot)``: nearer first, ties by slot,
    nothing (slot -1) last."""
    if slot < 0:
        return False
    if other_slot < 0:
        return True
    return distance < other_distance or (distance == other_distance and slot < other_slot)


@njit(cache=True, inline="always")
def _offer(squared, slot, k, out_index, out_squared):
    """Put ``(squared, slot)`` into the sorted top ``k`` where it comes before the last entry."""
    if not _before(squared, slot, out_squared[k - 1], out_index[k - 1]):
        return
    j = k - 1
    while j > 0 and _before(squared, slot, out_squared[j - 1], out_index[j - 1]):
        out_squared[j] = out_squared[j - 1]
        out_index[j] = out_index[j - 1]
        j -= 1
    out_squared[j] = squared
    out_index[j] = slot


@njit(cache=True, inline="always")
def _scan_leaf(keys, count, members, node, query, k, slot_episode, slot_step, episode, from_step, out_index, out_squared):
    for m in range(count[node]):
        slot = members[node, m]
        if episode >= 0 and slot_episode[slot] == episode and slot_step[slot] >= from_step:
            continue
        _offer(_squared(keys, slot, query), slot, k, out_index, out_squared)


@njit(cache=True)
def _knn_one(
    keys, lo, hi, child, count, members, query, k, slot_episode, slot_step, episode, from_step, out_index, out_squared
):
    """The ``k`` nearest eligible slots to ``query`` (sorted; -1 / inf past the end), written to the outputs."""
    for j in range(k):
        out_index[j] = -1
        out_squared[j] = np.inf
    if count[0] == 0:
        return
    stack = np.empty(256, np.int64)
    stack_bound = np.empty(256, np.float64)
    stack[0] = 0
    stack_bound[0] = 0.0
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        if stack_bound[top] > out_squared[k - 1]:  # equal may still hold a tie with a lower slot
            continue
        left = child[node, 0]
        if left < 0:
            _scan_leaf(
                keys, count, members, node, query, k, slot_episode, slot_step, episode, from_step, out_index, out_squared
            )
            continue
        right = child[node, 1]
        bound_left = _box_squared(lo, hi, left, query) if count[left] > 0 else np.inf
        bound_right = _box_squared(lo, hi, right, query) if count[right] > 0 else np.inf
        if top + 2 > stack.shape[0]:
            stack = np.concatenate((stack, np.empty(stack.shape[0], np.int64)))
            stack_bound = np.concatenate((stack_bound, np.empty(stack_bound.shape[0], np.float64)))
        # the nearer child goes on top, so it is read first
        if bound_left <= bound_right:
            first, first_bound, second, second_bound = right, bound_right, left, bound_left
        else:
            first, first_bound, second, second_bound = left, bound_left, right, bound_right
        if first_bound <= out_squared[k - 1]:
            stack[top] = first
            stack_bound[top] = first_bound
            top += 1
        if second_bound <= out_squared[k - 1]:
            stack[top] = second
            stack_bound[top] = second_bound
            top += 1


@njit(cache=True)
def _knn_batch(
    keys, lo, hi, child, count, members, queries, k, slot_episode, slot_step, episode, from_step, out_index, out_distance
):
    squared = np.empty(k, np.float64)
    for b in range(queries.shape[0]):
        _knn_one(
            keys, lo, hi, child, count, members, queries[b], k, slot_episode, slot_step, episode[b], from_step[b],
            out_index[b], squared,
        )  # fmt: skip
        for j in range(k):
            out_distance[b, j] = np.sqrt(squared[j])


@njit(cache=True)
def _within_one(keys, lo, hi, child, count, members, reach, ball, query, out_slot, out_squared):
    """Every slot ``j`` with ``|query - k_j|^2 <= ball[j]``: writes ``(slot, squared distance)`` pairs, returns
    the outputs (grown where needed) and their number."""
    n = 0
    if count[0] == 0:
        return out_slot, out_squared, n
    stack = np.empty(256, np.int64)
    stack[0] = 0
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        if count[node] == 0 or _outside_reach(lo, hi, reach, node, query):
            continue
        left = child[node, 0]
        if left < 0:
            for m in range(count[node]):
                slot = members[node, m]
                squared = _squared(keys, slot, query)
                if squared <= ball[slot]:
                    if n == out_slot.shape[0]:
                        out_slot = np.concatenate((out_slot, np.empty(n, np.int64)))
                        out_squared = np.concatenate((out_squared, np.empty(n, np.float64)))
                    out_slot[n] = slot
                    out_squared[n] = squared
                    n += 1
            continue
        if top + 2 > stack.shape[0]:
            stack = np.concatenate((stack, np.empty(stack.shape[0], np.int64)))
        stack[top] = left
        stack[top + 1] = child[node, 1]
        top += 2
    return out_slot, out_squared, n


@njit(cache=True)
def _ball_side(keys, ball, slot, d):
    """Half the side of a box around slot's key, on coordinate ``d``, that holds its ball (of at least 0), with
    room to spare for rounding."""
    radius = math.sqrt(ball[slot])
    return radius + _BALL_SLACK * (radius + abs(np.float64(keys[slot, d])))


@njit(cache=True, inline="always")
def _widened(value, direction):
    """``value`` moved outwards (``direction`` +1: up, -1: down) by more than float32 rounding, so that the
    float32 reach stays on the safe side of the float64 value."""
    return value + direction * (abs(value) * _FLOAT32_ROOM + 1e-30)


@njit(cache=True, inline="always")
def _grow_reach(keys, reach, ball, slot, node):
    """Widen the node's reach to hold the ball of ``slot``; whether it changed."""
    if ball[slot] < 0:  # no ball
        return False
    changed = False
    largest = np.float32(_widened(ball[slot], 1.0))
    if largest > reach[node, 2, 0]:
        reach[node, 2, 0] = largest
        changed = True
    for d in range(keys.shape[1]):
        side = _ball_side(keys, ball, slot, d)
        centre = np.float64(keys[slot, d])
        low, high = np.float32(_widened(centre - side, -1.0)), np.float32(_widened(centre + side, 1.0))
        if low < reach[node, 0, d]:
            reach[node, 0, d] = low
            changed = True
        if high > reach[node, 1, d]:
            reach[node, 1, d] = high
            changed = True
    return changed


@njit(cache=True, inline="always")
def _outside_reach(lo, hi, reach, node, query):
    """Whether ``query`` lies outside every ball of the node's slots: outside the box that holds them, or farther
    from the node's key box than the largest ball reaches."""
    if _box_squared(lo, hi, node, query) > reach[node, 2, 0]:
        return True
    for d in range(query.shape[0]):
        if query[d] < reach[node, 0, d] or query[d] > reach[node, 1, d]:
            return True
    return False


@njit(cache=True)
def _grow_box(keys, lo, hi, slot, node):
    """Widen ``node``'s bounding box to hold ``slot``'s key."""
    for d in range(keys.shape[1]):
        value = keys[slot, d]
        if value < lo[node, d]:
            lo[node, d] = value
        if value > hi[node, d]:
            hi[node, d] = value


@njit(cache=True)
def _refit_leaf(keys, lo, hi, count, members, reach, ball, node):
    lo[node, :] = np.inf
    hi[node, :] = -np.inf
    reach[node, 0, :] = np.inf
    reach[node, 1, :] = -np.inf
    reach[node, 2, 0] = -np.inf
    for m in range(count[node]):
        slot = members[node, m]
        _grow_box(keys, lo, hi, slot, node)
        _grow_reach(keys, reach, ball, slot, node)


@njit(cache=True)
def _refit_inner(lo, hi, child, count, reach, node):
    left, right = child[node, 0], child[node, 1]
    for d in range(lo.shape[1]):
        lo[node, d] = min(lo[left, d], lo[right, d])
        hi[node, d] = max(hi[left, d], hi[right, d])
        reach[node, 0, d] = min(reach[left, 0, d], reach[right, 0, d])
        reach[node, 1, d] = max(reach[left, 1, d], reach[right, 1, d])
    reach[node, 2, 0] = max(reach[left, 2, 0], reach[right, 2, 0])


@njit(cache=True)
def _refit_path(keys, lo, hi, child, parent, count, members, reach, ball, leaf):
    """Exact boxes and reach from ``leaf`` up to the root (after a removal or a ball that shrank)."""
    _refit_leaf(keys, lo, hi, count, members, reach, ball, leaf)
    node = parent[leaf]
    while node >= 0:
        _refit_inner(lo, hi, child, count, reach, node)
        node = parent[node]


@njit(cache=True)
def _raise_path(keys, reach, parent, ball, slot, leaf):
    """Widen the reach boxes from ``leaf`` up to hold the (grown) ball of ``slot``."""
    node = leaf
    while node >= 0 and _grow_reach(keys, reach, ball, slot, node):
        node = parent[node]


@njit(cache=True)
def _split_leaf(keys, lo, hi, child, parent, count, members, reach, ball, node_of, position, n_nodes, node):
    """Split a full leaf at the median of its widest side into two new leaves; returns the new node count."""
    widest, extent = 0, -1.0
    for d in range(keys.shape[1]):
        side = np.float64(hi[node, d]) - np.float64(lo[node, d])
        if side > extent:
            widest, extent = d, side
    n = count[node]
    slots = members[node, :n].copy()
    values = np.empty(n, np.float64)
    for m in range(n):
        values[m] = keys[slots[m], widest]
    order = np.argsort(values, kind="mergesort")
    half = n // 2
    left, right = n_nodes, n_nodes + 1
    for new in (left, right):
        child[new, 0] = -1
        child[new, 1] = -1
        parent[new] = node
        count[new] = 0
    for m in range(n):
        slot = slots[order[m]]
        target = left if m < half else right
        members[target, count[target]] = slot
        node_of[slot] = target
        position[slot] = count[target]
        count[target] += 1
    child[node, 0] = left
    child[node, 1] = right
    _refit_leaf(keys, lo, hi, count, members, reach, ball, left)
    _refit_leaf(keys, lo, hi, count, members, reach, ball, right)
    return n_nodes + 2


@njit(cache=True)
def _insert(keys, lo, hi, child, parent, count, members, reach, ball, node_of, position, n_nodes, slot):
    """Put ``slot`` (its key already in ``keys``) into the tree; returns the new node count (a split adds two)."""
    query = keys[slot].astype(np.float64)
    node = 0
    while True:
        count[node] += 1
        _grow_box(keys, lo, hi, slot, node)
        _grow_reach(keys, reach, ball, slot, node)
        left = child[node, 0]
        if left < 0:
            if count[node] > members.shape[1]:  # full: split it and go on into one of the halves
                count[node] -= 1
                n_nodes = _split_leaf(
                    keys, lo, hi, child, parent, count, members, reach, ball, node_of, position, n_nodes, node
                )
                count[node] += 1
                left = child[node, 0]
            else:
                members[node, count[node] - 1] = slot
                node_of[slot] = node
                position[slot] = count[node] - 1
                return n_nodes
        right = child[node, 1]
        bound_left = _box_squared(lo, hi, left, query) if count[left] > 0 else np.inf
        bound_right = _box_squared(lo, hi, right, query) if count[right] > 0 else np.inf
        if bound_left < bound_right or (bound_left == bound_right and count[left] <= count[right]):
            node = left
        else:
            node = right


@njit(cache=True)
def _remove(keys, lo, hi, child, parent, count, members, reach, ball, node_of, position, slot):
    leaf = node_of[slot]
    if leaf < 0:
        return
    last = count[leaf] - 1
    moved = members[leaf, last]
    members[leaf, position[slot]] = moved
    position[moved] = position[slot]
    members[leaf, last] = -1
    node_of[slot] = -1
    position[slot] = -1
    node = leaf
    while node >= 0:
        count[node] -= 1
        node = parent[node]
    _refit_path(keys, lo, hi, child, parent, count, members, reach, ball, leaf)


@njit(cache=True)
def _build(keys, slots, lo, hi, child, parent, count, members, reach, ball, node_of, position, leaf_keys):
    """A fresh tree over ``slots``: median splits on the widest side down to ``leaf_keys`` keys a leaf.
    Returns the node count."""
    n = slots.shape[0]
    order = slots.copy()
    start = np.empty(child.shape[0], np.int64)
    stop = np.empty_like(start)
    child[0, 0] = -1
    child[0, 1] = -1
    parent[0] = -1
    start[0], stop[0] = 0, n
    n_nodes = 1
    node = 0
    while node < n_nodes:  # nodes in creation order: every parent before its children
        a, b = start[node], stop[node]
        count[node] = b - a
        if b - a <= leaf_keys:
            child[node, 0] = -1
            child[node, 1] = -1
            for m in range(b - a):
                slot = order[a + m]
                members[node, m] = slot
                node_of[slot] = node
                position[slot] = m
        else:
            lower = np.full(keys.shape[1], np.inf)
            upper = np.full(keys.shape[1], -np.inf)
            for m in range(a, b):
                for d in range(keys.shape[1]):
                    value = np.float64(keys[order[m], d])
                    lower[d] = min(lower[d], value)
                    upper[d] = max(upper[d], value)
            widest = np.argmax(upper - lower)
            values = np.empty(b - a, np.float64)
            for m in range(a, b):
                values[m - a] = keys[order[m], widest]
            order[a:b] = order[a:b][np.argsort(values, kind="mergesort")]
            middle = a + (b - a) // 2
            for new, first, last in ((n_nodes, a, middle), (n_nodes + 1, middle, b)):
                parent[new] = node
                start[new], stop[new] = first, last
            child[node, 0] = n_nodes
            child[node, 1] = n_nodes + 1
            n_nodes += 2
        node += 1
    for node in range(n_nodes - 1, -1, -1):  # children before parents
        if child[node, 0] < 0:
            _refit_leaf(keys, lo, hi, count, members, reach, ball, node)
        else:
            _refit_inner(lo, hi, child, count, reach, node)
    return n_nodes


@njit(cache=True)
def _refit_all(keys, lo, hi, child, count, members, reach, ball, n_nodes):
    for node in range(n_nodes - 1, -1, -1):  # every child has a higher index than its parent
        if child[node, 0] < 0:
            _refit_leaf(keys, lo, hi, count, members, reach, ball, node)
        else:
            _refit_inner(lo, hi, child, count, reach, node)


class KeyTree:
    """A k-d tree over the stored slots of ``keys`` (``(n_slots, key_dim)`` float32, written in place by the
    memory). A slot is in the tree from :meth:`insert` until :meth:`remove`.

    :param keys: the key table
    :param ball: per slot, a squared radius for :meth:`within` (the neighbour lists' bounds), read in place;
        call :meth:`ball_changed` whenever an inserted slot's entry changes. ``None``: no balls.
    """

    def __init__(self, keys: np.ndarray, ball: np.ndarray | None = None) -> None:
        self.keys = keys
        n_slots, key_dim = keys.shape
        self.ball = np.full(n_slots, -np.inf) if ball is None else ball
        self.node_of = np.full(n_slots, -1, np.int32)
        self.position = np.full(n_slots, -1, np.int32)
        self._allocate(64, key_dim)
        self.n_nodes = 1
        self.nodes_at_build = 1

    def _allocate(self, n: int, key_dim: int) -> None:
        """Room for ``n`` nodes, left uninitialised: every kernel writes a node whole when it creates it, and reads
        only created nodes, so the pages of the room not yet used are never touched and take no resident memory
        (the spare room a rebuild or a split keeps costs address space only). Node 0 is an empty root."""
        self.lo = np.empty((n, key_dim), np.float32)
        self.hi = np.empty((n, key_dim), np.float32)
        self.child = np.empty((n, 2), np.int32)
        self.parent = np.empty(n, np.int32)
        self.count = np.empty(n, np.int32)
        self.members = np.empty((n, LEAF_SIZE), np.int32)  # the first count[node] of a leaf's row
        # per node, what the balls of its slots reach: a box that holds them (low, then high corner) and the
        # largest ball (at [node, 2, 0])
        self.reach = np.empty((n, 3, key_dim), np.float32)
        self.lo[0], self.hi[0], self.child[0], self.parent[0], self.count[0] = np.inf, -np.inf, -1, -1, 0
        self.reach[0, 0], self.reach[0, 1:] = np.inf, -np.inf

    def _reserve(self, extra: int) -> None:
        """Room for ``extra`` more nodes (each insert may add two); the nodes in use move, the room stays untouched."""
        if self.n_nodes + extra <= self.count.shape[0]:
            return
        old = self._nodes()
        self._allocate(max(2 * self.count.shape[0], self.n_nodes + extra), self.keys.shape[1])
        for new, previous in zip(self._nodes(), old):
            new[: self.n_nodes] = previous[: self.n_nodes]

    def _nodes(self) -> list[np.ndarray]:
        return [self.lo, self.hi, self.child, self.parent, self.count, self.members, self.reach]

    @property
    def size(self) -> int:
        return int(self.count[0])

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The node arrays, in the order the kernels take them."""
        return self.lo, self.hi, self.child, self.count, self.members

    def insert(self, slot: int) -> None:
        self._reserve(2)
        self.n_nodes = _insert(
            self.keys, self.lo, self.hi, self.child, self.parent, self.count, self.members, self.reach, self.ball,
            self.node_of, self.position, self.n_nodes, slot,
        )  # fmt: skip

    def remove(self, slot: int) -> None:
        _remove(
            self.keys, self.lo, self.hi, self.child, self.parent, self.count, self.members, self.reach, self.ball,
            self.node_of, self.position, slot,
        )  # fmt: skip

    def ball_changed(self, slot: int, old: float) -> None:
        """The ball of an inserted ``slot`` changed from ``old``: keep every reach above its members' balls."""
        leaf = self.node_of[slot]
        if leaf < 0:
            return
        if self.ball[slot] >= old:
            _raise_path(self.keys, self.reach, self.parent, self.ball, slot, leaf)
        else:
            _refit_path(
                self.keys, self.lo, self.hi, self.child, self.parent, self.count, self.members, self.reach, self.ball,
                leaf,
            )  # fmt: skip

    def refit(self) -> None:
        """Every box and reach afresh (after many balls changed at once)."""
        _refit_all(self.keys, self.lo, self.hi, self.child, self.count, self.members, self.reach, self.ball, self.n_nodes)

    def needs_rebuild(self) -> bool:
        return self.n_nodes > _REBUILD_FACTOR * self.nodes_at_build + _REBUILD_FLOOR

    def rebuild(self, slots: np.ndarray) -> None:
        """Build afresh over ``slots`` (every other slot leaves the tree)."""
        slots = np.asarray(slots, np.int64)
        self.node_of.fill(-1)
        self.position.fill(-1)
        n_nodes = 2 * (len(slots) // _BUILD_LEAF + 1) + 64
        self._allocate(max(64, 2 * n_nodes), self.keys.shape[1])
        self.n_nodes = _build(
            self.keys, slots, self.lo, self.hi, self.child, self.parent, self.count, self.members, self.reach,
            self.ball, self.node_of, self.position, _BUILD_LEAF,
        )  # fmt: skip
        self.nodes_at_build = self.n_nodes

    def search(
        self,
        queries: np.ndarray,
        k: int,
        slot_episode: np.ndarray,
        slot_step: np.ndarray,
        episode: np.ndarray | None = None,
        from_step: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest slots to each of ``queries`` ``(B, key_dim)`` under the exclusions: ``index (B, k)``
        int64 and exact ``distance (B, k)`` float64, sorted by distance then slot, ``-1`` / ``inf`` past the
        eligible slots."""
        queries = np.ascontiguousarray(queries, np.float64).reshape(-1, self.keys.shape[1])
        batch = queries.shape[0]
        if episode is None or from_step is None:
            episode = np.full(batch, -1, np.int64)
            from_step = np.zeros(batch, np.int64)
        index = np.empty((batch, k), np.int64)
        distance = np.empty((batch, k), np.float64)
        _knn_batch(
            self.keys, self.lo, self.hi, self.child, self.count, self.members, queries, k, slot_episode, slot_step,
            np.ascontiguousarray(episode, np.int64), np.ascontiguousarray(from_step, np.int64), index, distance,
        )  # fmt: skip
        return index, distance

    def within(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every inserted slot ``j`` whose ball holds ``query``: ``|query - k_j|^2 <= ball[j]``; returns the slots
        and their squared distances, in no particular order."""
        out_slot, out_squared, n = _within_one(
            self.keys, self.lo, self.hi, self.child, self.count, self.members, self.reach, self.ball,
            np.asarray(query, np.float64),
            np.empty(16, np.int64), np.empty(16, np.float64),
        )  # fmt: skip
        return out_slot[:n], out_squared[:n]
