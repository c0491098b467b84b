"""Exact k-nearest-neighbour search over a key table that changes one slot at a time.

Plain torch. Two pieces:

* :func:`k_nearest`: the K nearest of a set of candidate slots, under exclusions, chosen exactly.
  Candidates are shortlisted with a float64 ``|k - o|^2 - 2 (q - o).(k - o)`` expansion around the
  queries' mean ``o`` (centred, so its rounding error stays far below the distances even for keys
  far from the origin), then ranked by the exact float32 ``|q - k|``. Ties are broken by slot index,
  so every path that sees the same candidates chooses the same neighbours. Over all stored slots it
  is the brute-force reference.
* :class:`CellIndex`: a partition of the keys into cells (k-means centres, about ``cell_size``
  keys each) with, per cell, its members and an upper bound ``R_c`` on their distance to its centre.
  By the triangle inequality no member of cell ``c`` is nearer to ``q`` than ``|q - c| - R_c``, so a
  search reads the few cells nearest to the query and proves from the bounds that no other cell can
  hold a nearer key (where it cannot prove it, it reads every cell that might). The same bounds find
  the keys a given key is within a per-slot radius of (which neighbour lists a new slot enters).
  Writes move one slot between cells; the centres are refitted when the keys they were fitted on
  have been replaced or outgrown, so the cells stay about ``cell_size`` keys each and a search reads
  about as many keys as the memory grows (every search still measures every centre; the bulk build,
  :meth:`CellIndex.search_cell`, measures one row of centres a cell).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch as th

# Extra candidates kept by the float64 shortlist before the exact ranking; a shortlist whose last
# entry ties the K-th is widened to every candidate, so ties never depend on the shortlist.
_SHORTLIST_MARGIN = 8
# Upper bound on the elements of one (queries x candidates) block.
_BLOCK_ELEMENTS = 1 << 22
# Up to this many (query x candidate x key coordinate) elements, every candidate's exact distance is
# measured (an act query over the cells it reads); past it, the float64 shortlist is cheaper.
_EXACT_ELEMENTS = 1 << 18
# Relative slack on the triangle-inequality bounds: larger than float32 rounding of the distances.
_BOUND_SLACK = 1e-5
# Where queries need different cells, they read their union together only while that costs at most this
# many shared candidates for each of their own (a gathered exact distance against a row of a BLAS product).
_OWN_READ_COST = 8
# Keys per cell, the same at any size: a query then reads about as many keys at 300k as at 100k (a cell
# that grew with the memory made it read more: see docs/performance.md), while the pass over the centres
# grows with their number.
_CELL_SIZE = 24
# Past this many cells, a fit clusters in two levels (coarse groups, then cells within each), and a key
# joins the nearest cell of this many nearest groups.
_TWO_LEVEL_CELLS = 1024
_FIT_GROUPS = 3
# Up to this many queries, a search first reads this many times its probe of cells.
_FEW_QUERIES = 4
_FEW_QUERIES_PROBE = 8


@dataclass
class Exclusion:
    """Query ``b`` must not choose a slot of episode ``episode[b]`` at step ``>= from_step[b]``.

    ``slot_episode`` and ``slot_step`` are the memory's flat per-slot tables.
    """

    slot_episode: th.Tensor
    slot_step: th.Tensor
    episode: th.Tensor
    from_step: th.Tensor

    def mask(self, candidates: th.Tensor) -> th.Tensor:
        """``(B, M)`` bool: True where query ``b`` may not choose ``candidates[m]``."""
        own = take(self.slot_episode, candidates).unsqueeze(0) == self.episode.unsqueeze(1)
        later = take(self.slot_step, candidates).unsqueeze(0) >= self.from_step.unsqueeze(1)
        return own & later

    def mask_each(self, candidates: th.Tensor) -> th.Tensor:
        """Like :meth:`mask`, for candidates of one row per query, ``(B, M)``."""
        own = take(self.slot_episode, candidates) == self.episode.unsqueeze(1)
        later = take(self.slot_step, candidates) >= self.from_step.unsqueeze(1)
        return own & later

    def rows(self, rows: th.Tensor) -> Exclusion:
        return Exclusion(self.slot_episode, self.slot_step, self.episode[rows], self.from_step[rows])


def take(table: th.Tensor, index: th.Tensor) -> th.Tensor:
    """``table[index]`` (rows of ``table`` for an index of any shape) through ``index_select``, which on the
    CPU gathers large index sets 2-4 times faster than advanced indexing (same values)."""
    return table.index_select(0, index.reshape(-1)).view(*index.shape, *table.shape[1:])


def exact_distance(keys: th.Tensor, index: th.Tensor, queries: th.Tensor) -> th.Tensor:
    """``|q_b - k_index[b, j]|`` for ``index (B, L)``: the one formula every distance handed on comes from."""
    return (take(keys, index) - queries.unsqueeze(1)).norm(dim=-1)


def may_be_within(queries: th.Tensor, keys: th.Tensor, limit: th.Tensor) -> th.Tensor:
    """``(B, M)`` bool, True wherever ``exact_distance`` of key ``m`` to query ``b`` may be ``<= limit[b]``.

    A screen that never misses: float64 squared distances around the queries' mean (one BLAS product
    instead of B x M distance vectors), compared with a slack above the rounding of both formulas."""
    origin = queries.double().mean(0)
    centred_queries, centred_keys = queries.double() - origin, keys.double() - origin
    query_norm, key_norm = (centred_queries * centred_queries).sum(1, keepdim=True), (centred_keys * centred_keys).sum(1)
    squared = th.addmm(query_norm + key_norm, centred_queries, centred_keys.T, alpha=-2.0)
    rounding = 1e-12 * (query_norm + key_norm) + 1e-30
    bound = limit.double().unsqueeze(1)
    return squared <= bound * bound * (1 + 4 * _BOUND_SLACK) + rounding


def sort_neighbors(index: th.Tensor, distance: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Sort each row by distance, ties by slot index (invalid entries carry ``inf`` and go last)."""
    order = th.argsort(index, dim=1, stable=True)
    index, distance = th.gather(index, 1, order), th.gather(distance, 1, order)
    distance, order = th.sort(distance, dim=1, stable=True)
    return th.gather(index, 1, order), distance


def k_nearest(
    keys: th.Tensor, queries: th.Tensor, candidates: th.Tensor, k: int, exclusion: Exclusion | None = None
) -> tuple[th.Tensor, th.Tensor]:
    """The ``k`` nearest of ``candidates`` (flat slot indices, shared by all queries) to each query.

    Returns ``index (B, k)`` and exact ``distance (B, k)``, sorted by distance then index; ``-1`` and
    ``inf`` where fewer than ``k`` candidates are eligible.
    """
    batch, device = queries.shape[0], queries.device
    n = candidates.numel()
    index = th.full((batch, k), -1, dtype=th.long, device=device)
    distance = th.full((batch, k), math.inf, device=device)
    if n == 0 or batch == 0:
        return index, distance
    n_keep = min(k + _SHORTLIST_MARGIN, n)
    if batch * n * keys.shape[1] <= _EXACT_ELEMENTS:
        # few enough to measure every candidate exactly: the shortlist is exact too
        score = exact_distance(keys, candidates.unsqueeze(0).expand(batch, n), queries)
        if exclusion is not None:
            score.masked_fill_(exclusion.mask(candidates), math.inf)
        top = th.topk(score, n_keep, dim=1, largest=False)
        shortlist = candidates[top.indices].masked_fill(th.isinf(top.values), -1)
    else:
        shortlist = _float64_shortlist(keys, queries, candidates, n_keep, exclusion)
    eligible = shortlist >= 0
    shortlist_distance = exact_distance(keys, shortlist.clamp_min(0), queries).masked_fill(~eligible, math.inf)
    shortlist, shortlist_distance = sort_neighbors(shortlist, shortlist_distance)
    m = min(k, n_keep)
    index[:, :m], distance[:, :m] = shortlist[:, :m], shortlist_distance[:, :m]
    if n_keep < n:
        # the last shortlisted entry ties the K-th: more such candidates may lie outside the shortlist
        last, kth = shortlist_distance[:, -1], shortlist_distance[:, k - 1]
        crowded = th.nonzero(th.isfinite(last) & (last <= kth * (1 + _BOUND_SLACK) + 1e-30)).flatten()
        for row in crowded.tolist():
            row_exclusion = None if exclusion is None else exclusion.rows(th.tensor([row], device=device))
            found, found_distance = _all_within(keys, queries[row], candidates, kth[row] * (1 + _BOUND_SLACK), row_exclusion)
            row_index, row_distance = sort_neighbors(found.unsqueeze(0), found_distance.unsqueeze(0))
            m = min(k, found.numel())
            index[row, :m], distance[row, :m] = row_index[0, :m], row_distance[0, :m]
    return index, distance


def _all_within(
    keys: th.Tensor, query: th.Tensor, candidates: th.Tensor, limit: th.Tensor, exclusion: Exclusion | None
) -> tuple[th.Tensor, th.Tensor]:
    """Every eligible candidate within ``limit`` of ``query`` and its exact distance, a block at a time."""
    found, found_distance = [], []
    block = max(1, _BLOCK_ELEMENTS // keys.shape[1])
    for start in range(0, candidates.numel(), block):
        slots = candidates[start : start + block]
        distance = exact_distance(keys, slots.unsqueeze(0), query.unsqueeze(0))[0]
        if exclusion is not None:
            distance.masked_fill_(exclusion.mask(slots)[0], math.inf)
        near = distance <= limit
        found.append(slots[near])
        found_distance.append(distance[near])
    return th.cat(found), th.cat(found_distance)


def _float64_shortlist(
    keys: th.Tensor, queries: th.Tensor, candidates: th.Tensor, n_keep: int, exclusion: Exclusion | None
) -> th.Tensor:
    """``(B, n_keep)`` candidates by ``|q - k|^2 - |q|^2`` in float64 around the queries' mean (-1: none)."""
    batch = queries.shape[0]
    origin = queries.double().mean(0)
    centred = queries.double() - origin
    best_score = best_index = None
    block = max(1, _BLOCK_ELEMENTS // batch)
    for start in range(0, candidates.numel(), block):
        slots = candidates[start : start + block]
        stored = take(keys, slots).double() - origin
        score = th.addmm((stored * stored).sum(1).unsqueeze(0), centred, stored.T, alpha=-2.0)
        if exclusion is not None:
            score.masked_fill_(exclusion.mask(slots), math.inf)
        top = th.topk(score, min(n_keep, slots.numel()), dim=1, largest=False)
        found = slots[top.indices]
        if best_score is None or best_index is None:
            best_score, best_index = top.values, found
        else:
            merged = th.topk(th.cat([best_score, top.values], 1), n_keep, dim=1, largest=False)
            best_index = th.gather(th.cat([best_index, found], 1), 1, merged.indices)
            best_score = merged.values
    assert best_index is not None and best_score is not None  # the caller passes candidates
    return best_index.masked_fill(th.isinf(best_score), -1)


class CellIndex:
    """Cells over the first ``n`` rows of ``keys`` (a view of the memory's flat key table).

    :param keys: ``(n_slots_total, key_dim)``; its rows change in place as the memory writes
    :param cell_size: keys per cell to aim for; ``None``: 24 at any size (measured on Hopper keys at 100k and
        300k against 16, 32, 39 and a size grown with the memory)
    :param min_keys: below this many stored keys, no cells: every search reads all keys (reading all
        100 000 keys on every write measured 2.6x slower than the cells: see docs/performance.md)
    :param probe: cells read first by a search, nearest lower bound first
    :param seed: seed of the k-means initialisation
    :param ball_radius: per slot, the radius of its ball for :meth:`within` (the memory's list bounds),
        read in place; raise :meth:`raise_reach` whenever entries grow
    """

    def __init__(
        self,
        keys: th.Tensor,
        cell_size: int | None = None,
        min_keys: int = 2048,
        probe: int = 8,
        seed: int = 0,
        ball_radius: th.Tensor | None = None,
    ) -> None:
        self.keys = keys
        self.ball_radius = ball_radius
        self.cell_size = cell_size
        self.min_keys = min_keys
        self.probe = probe
        self.seed = seed
        device = keys.device
        n_total = keys.shape[0]
        self.n_keys = 0  # keys [0, n_keys) are indexed
        self.centres: th.Tensor | None = None
        self.radius = th.zeros(0, device=device)  # per cell, >= every member's distance to its centre
        self.count = th.zeros(0, dtype=th.long, device=device)  # per cell, used width of its row in members
        self.members = th.full((0, 0), -1, dtype=th.long, device=device)  # (cells, width), -1: empty
        self.cell_of = th.full((n_total,), -1, dtype=th.long, device=device)
        self.to_centre = th.zeros(n_total, device=device)  # each indexed key's distance to its cell's centre
        # per cell, >= max over members of (distance to the centre + ball radius): no member's ball
        # holds a point farther than this from the centre
        self.reach = th.zeros(0, device=device)
        self.position = th.full((n_total,), -1, dtype=th.long, device=device)
        # which slots' keys are indexed: a slot rewritten since the last update is not (its key changed)
        self.indexed = th.zeros(n_total, dtype=th.bool, device=device)
        self.writes_since_fit = 0
        self.keys_at_fit = 0
        self.fits = 0  # how many times the cells were fitted (callers keep per-cell tables in step)

    @property
    def active(self) -> bool:
        return self.centres is not None

    # ---------------------------------------------------------------- upkeep
    def update(self, slots: th.Tensor, n_keys: int) -> None:
        """The keys of ``slots`` were written (and :meth:`remove` d if they held older keys); keys
        ``[0, n_keys)`` now hold data. Each slot goes into its nearest cell, all in one pass."""
        self.n_keys = n_keys
        self.indexed[slots] = True
        if self.centres is None:
            if n_keys >= self.min_keys:
                self.fit()
            return
        self.writes_since_fit += slots.numel()
        if self.writes_since_fit >= self.keys_at_fit:  # the fitted keys are outgrown or replaced
            self.fit()
            return
        keys = self.keys[slots]
        cell = _nearest_rows(keys, self.centres)
        to_centre = (keys - self.centres[cell]).norm(dim=1)
        self.to_centre[slots] = to_centre
        self.radius.scatter_reduce_(0, cell, to_centre, reduce="amax")
        # each slot takes the next free place of its cell, in the order given
        added = th.bincount(cell, minlength=self.count.numel())
        position = self.count[cell] + rank_in_group(cell, added)
        if int(position.max()) >= self.members.shape[1]:
            self._widen(int(position.max()) + 1)
        self.members[cell, position] = slots
        self.cell_of[slots], self.position[slots] = cell, position
        self.count += added
        self.raise_reach(slots)

    def remove(self, slots: th.Tensor) -> th.Tensor:
        """``slots`` are about to get new keys: they leave their cells (a hole, filled at the next fit)
        until :meth:`update` puts them back. Returns which of them were indexed."""
        was_indexed = self.indexed[slots]
        placed = slots[self.cell_of[slots] >= 0]
        self.members[self.cell_of[placed], self.position[placed]] = -1
        self.cell_of[placed] = -1
        self.indexed[slots] = False
        return was_indexed

    def fit(self) -> None:
        """Refit the centres to the stored keys (a few k-means steps on a sample) and reassign every key.

        Past ``_TWO_LEVEL_CELLS`` cells the keys are clustered in two levels: about ``sqrt(cells)`` coarse
        groups, then each group's keys into its own cells, so a fit measures about ``n sqrt(cells)`` distances
        instead of ``n cells`` (a key's cell need not hold its nearest centre: the bounds are measured)."""
        n, device = self.n_keys, self.keys.device
        keys = self.keys[:n]
        cell_size = self.cell_size or _CELL_SIZE
        n_cells = max(1, n // cell_size)
        generator = th.Generator().manual_seed(self.seed + n)
        if n_cells <= _TWO_LEVEL_CELLS:
            centres = _k_means(keys, n_cells, generator)
            cell = _nearest_rows(keys, centres)
        else:
            centres, cell = _two_level_cells(keys, n_cells, cell_size, generator)
            n_cells = centres.shape[0]
        self.centres = centres
        count = th.bincount(cell, minlength=n_cells)
        width = 16 * math.ceil(1.25 * max(1, int(count.max())) / 16)  # room to grow before a widening
        position = rank_in_group(cell, count)
        self.members = th.full((n_cells, width), -1, dtype=th.long, device=device)
        self.members[cell, position] = th.arange(n, device=device)
        self.count = count
        self.cell_of[:n], self.position[:n] = cell, position
        self.indexed[:n] = True
        self.to_centre[:n] = (keys - centres[cell]).norm(dim=1)
        self.radius = th.zeros(n_cells, device=device).scatter_reduce_(0, cell, self.to_centre[:n], reduce="amax")
        self.recompute_reach()
        self.keys_at_fit, self.writes_since_fit = n, 0
        self.fits += 1

    def clear(self) -> None:
        """Drop the cells: searches read every key until the next fit."""
        self.centres = None
        self.cell_of.fill_(-1)

    def _widen(self, needed: int) -> None:
        width = max(needed, self.members.shape[1] + max(16, self.members.shape[1] // 2))
        wider = th.full((self.members.shape[0], width), -1, dtype=th.long, device=self.members.device)
        wider[:, : self.members.shape[1]] = self.members
        self.members = wider

    # ---------------------------------------------------------------- queries
    def _lower_bounds(self, queries: th.Tensor, cells: th.Tensor | None = None) -> th.Tensor:
        """``(B, cells)``: no member of a cell (of every cell, or of ``cells``) is nearer to the query than this
        (``inf`` for empty cells)."""
        assert self.centres is not None  # only searched through cells once they are fitted
        centres, radius, count = self.centres, self.radius, self.count
        if cells is not None:
            centres, radius, count = centres[cells], radius[cells], count[cells]
        return _lower_bound(th.cdist(queries, centres, compute_mode="donot_use_mm_for_euclid_dist"), radius, count)

    def _indexed_slots(self) -> th.Tensor:
        return th.nonzero(self.indexed[: self.n_keys]).flatten()

    def _members_of(self, cells: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The members of ``cells``, flat, and for each the position in ``cells`` of its cell (only the
        used part of each cell's row is read, not the padding)."""
        lengths = self.count[cells]
        owner = th.repeat_interleave(th.arange(cells.numel(), device=cells.device), lengths)
        offset = th.arange(owner.numel(), device=cells.device) - (th.cumsum(lengths, 0) - lengths)[owner]
        slots = take(self.members.view(-1), take(cells, owner) * self.members.shape[1] + offset)
        held = slots >= 0
        return slots[held], owner[held]

    def search(self, queries: th.Tensor, k: int, exclusion: Exclusion | None = None) -> tuple[th.Tensor, th.Tensor]:
        """Exact :func:`k_nearest` over every indexed key, reading only the cells that could matter.

        Each query first reads its ``probe`` nearest cells (by lower bound); queries that lie close
        together share those candidates in one matrix pass, spread ones read their own. A query is
        settled once no unread cell's lower bound is below its K-th distance; the others read every
        cell that might hold a nearer key, together.
        """
        if not self.active:
            return k_nearest(self.keys, queries, self._indexed_slots(), k, exclusion)
        lower = self._lower_bounds(queries)
        n_cells = lower.shape[1]
        # a few queries (acting) read more cells at first: most are then settled without a second read
        probe = self.probe * _FEW_QUERIES_PROBE if queries.shape[0] <= _FEW_QUERIES else self.probe
        probed = th.topk(lower, min(probe, n_cells), dim=1, largest=False).indices
        cells = th.unique(probed)
        if cells.numel() <= 4 * probed.shape[1]:
            index, distance = k_nearest(self.keys, queries, self._members_of(cells)[0], k, exclusion)
            unread = th.ones(n_cells, dtype=th.bool, device=lower.device)
            unread[cells] = False
            unsettled = ((lower <= distance[:, k - 1 : k]) & unread).any(1)
        else:
            index, distance, crowded = self._search_each(queries, probed, k, exclusion)
            unread_lower = lower.scatter(1, probed, math.inf)
            unsettled = (unread_lower <= distance[:, k - 1 : k]).any(1) | crowded
        rows = th.nonzero(unsettled).flatten()
        if rows.numel():  # read every cell that might hold a nearer key
            limit = distance[rows, k - 1]
            row_exclusion = None if exclusion is None else exclusion.rows(rows)
            index[rows], distance[rows] = self._search_needed(queries[rows], limit, lower[rows], k, row_exclusion)
        return index, distance

    def cell_members(self, cell: int) -> th.Tensor:
        """The slots held by ``cell``, in the order :meth:`search_cell` answers for them."""
        slots = self.members[cell, : int(self.count[cell])]
        return slots[slots >= 0]

    def search_cell(self, cell: int, k: int, exclusion: Exclusion | None = None) -> tuple[th.Tensor, th.Tensor]:
        """:meth:`search` with the keys of :meth:`cell_members` as the queries (the bulk build, cell by cell).

        The cells to read are chosen from one row of centre-to-centre distances: no member of ``c'`` is nearer
        to any query than ``|c - c'| - r - R_c'`` (``r``: the queries' largest distance to their centre ``c``),
        so only the cells that this leaves within the queries' largest K-th are measured query by query,
        instead of every centre for every query."""
        assert self.centres is not None  # only searched through cells once they are fitted
        queries = self.keys[self.cell_members(cell)]
        spread = (queries - self.centres[cell]).norm(dim=1).max()
        gap = th.cdist(self.centres[cell : cell + 1], self.centres, compute_mode="donot_use_mm_for_euclid_dist")[0]
        lower = _lower_bound(gap, self.radius + spread, self.count)
        probed = th.topk(lower, min(self.probe, lower.numel()), largest=False).indices
        index, distance = k_nearest(self.keys, queries, self._members_of(probed)[0], k, exclusion)
        maybe = lower <= distance[:, k - 1].max()
        maybe[probed] = False
        extra = th.nonzero(maybe).flatten()
        if extra.numel():
            query_lower = self._lower_bounds(queries, extra)
            need = query_lower <= distance[:, k - 1 : k]
            rows = th.nonzero(need.any(1)).flatten()
            if rows.numel():
                cells = th.cat([probed, extra[need[rows].any(0)]])
                row_exclusion = None if exclusion is None else exclusion.rows(rows)
                index[rows], distance[rows] = k_nearest(self.keys, queries[rows], self._members_of(cells)[0], k, row_exclusion)
        return index, distance

    def _search_needed(
        self, queries: th.Tensor, limit: th.Tensor, lower: th.Tensor, k: int, exclusion: Exclusion | None
    ) -> tuple[th.Tensor, th.Tensor]:
        """The K nearest of each query, whose K-th is known to be at most ``limit``: among the members of
        the cells whose ``lower`` bound (``(B, cells)``) is within it.

        Where the queries need much the same cells, they read their union together (one matrix product).
        Where they are spread, the union is most of the memory (in 10-d keys a query needs about 90 cells of
        2 500 at 100k, and 128 spread queries about all of them), so each reads only its own cells' members,
        by exact distance."""
        need = lower <= limit.unsqueeze(1)
        union = need.any(0)
        per_row = (need * self.count).sum(1)
        own_members = int(per_row.sum())
        union_members = int(self.count[union].sum())
        # a shared candidate costs a row of one BLAS product, an own one a gathered distance: about 8 times more
        if queries.shape[0] * union_members <= _OWN_READ_COST * own_members:
            return k_nearest(self.keys, queries, self._members_of(th.nonzero(union).flatten())[0], k, exclusion)
        index = th.full((queries.shape[0], k), -1, dtype=th.long, device=queries.device)
        distance = th.full((queries.shape[0], k), math.inf, device=queries.device)
        block = _BLOCK_ELEMENTS // self.keys.shape[1]
        start = 0
        while start < queries.shape[0]:  # rows a chunk at a time, so the candidates stay within a block
            stop = start + max(1, int(th.searchsorted(th.cumsum(per_row[start:], 0), block, right=True)))
            chunk = slice(start, stop)
            chunk_exclusion = None if exclusion is None else exclusion.rows(th.arange(start, stop, device=need.device))
            index[chunk], distance[chunk] = self._search_own_cells(
                queries[chunk], limit[chunk], need[chunk], k, chunk_exclusion
            )
            start = stop
        return index, distance

    def _search_own_cells(
        self, queries: th.Tensor, limit: th.Tensor, need: th.Tensor, k: int, exclusion: Exclusion | None
    ) -> tuple[th.Tensor, th.Tensor]:
        """:meth:`_search_needed` where each query reads only the members of its own needed cells, and of
        those only the keys that ``| |q - c| - |k - c| |`` (a lower bound on ``|q - k|``) leaves within the limit."""
        pair_row, pair_cell = th.nonzero(need, as_tuple=True)
        index, found, crowded = self._read_own_cells(queries, pair_row, pair_cell, k, exclusion, limit)
        tied = th.nonzero(crowded).flatten()
        if tied.numel():  # ties past the shortlist: those rows read their cells together, ties decided by k_nearest
            cells = th.nonzero(need[tied].any(0)).flatten()
            tied_exclusion = None if exclusion is None else exclusion.rows(tied)
            index[tied], found[tied] = k_nearest(self.keys, queries[tied], self._members_of(cells)[0], k, tied_exclusion)
        return index, found

    def _search_each(
        self, queries: th.Tensor, probed: th.Tensor, k: int, exclusion: Exclusion | None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """The K nearest of each query among the members of its own ``probed`` cells, by exact distance,
        and which rows are *crowded* (their last kept candidate ties the K-th: decided elsewhere)."""
        pair_row = th.arange(queries.shape[0], device=queries.device).repeat_interleave(probed.shape[1])
        return self._read_own_cells(queries, pair_row, probed.reshape(-1), k, exclusion)

    def _read_own_cells(
        self,
        queries: th.Tensor,
        pair_row: th.Tensor,
        pair_cell: th.Tensor,
        k: int,
        exclusion: Exclusion | None,
        limit: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """The K nearest of each query among the members of the cells paired with it (``pair_row``
        nondecreasing), by exact distance; with ``limit``, only the members that ``| |q - c| - |k - c| |``
        leaves within it. Reads the used part of each cell, not its row's padding (a row is about 4 times
        its mean count wide). Returns the lists and which rows are *crowded* (see :func:`_shortlist_each`)."""
        assert self.centres is not None  # only searched through cells once they are fitted
        batch = queries.shape[0]
        slots, pair = self._members_of(pair_cell)
        if limit is not None:
            to_cell = (take(queries, pair_row) - take(self.centres, pair_cell)).norm(dim=1)
            gap = (take(to_cell, pair) - take(self.to_centre, slots)).abs() * (1 - _BOUND_SLACK) - 1e-6
            near = gap <= take(limit, take(pair_row, pair))
            slots, pair = slots[near], pair[near]
        row = take(pair_row, pair)  # nondecreasing: _members_of keeps the pairs' order
        slot_distance = exact_distance(self.keys, slots.unsqueeze(1), take(queries, row))[:, 0]
        if exclusion is not None:
            slot_distance.masked_fill_(exclusion.rows(row).mask_each(slots.unsqueeze(1))[:, 0], math.inf)
        count = th.bincount(row, minlength=batch)
        position = th.arange(row.numel(), device=row.device) - (th.cumsum(count, 0) - count)[row]
        width = max(1, int(count.max()) if batch else 0)
        candidates = th.full((batch, width), -1, dtype=th.long, device=queries.device)
        distance = th.full((batch, width), math.inf, device=queries.device)
        candidates[row, position], distance[row, position] = slots, slot_distance
        return _shortlist_each(candidates, distance, k)

    def recompute_reach(self) -> None:
        """Every cell's reach from its members' current ball radii (after radii shrank or were all reset)."""
        self.reach = th.full((self.members.shape[0],), -math.inf, device=self.keys.device)
        self.raise_reach(th.arange(self.n_keys, device=self.keys.device))

    def raise_reach(self, slots: th.Tensor) -> None:
        """The ball radii of ``slots`` may have grown: keep their cells' reach above them."""
        if self.ball_radius is None or not self.active:
            return
        cells = self.cell_of[slots]
        placed = cells >= 0
        extent = self.to_centre[slots][placed] + self.ball_radius[slots][placed]
        self.reach.scatter_reduce_(0, cells[placed], extent, reduce="amax")

    def within(self, queries: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Every pair ``(b, j)`` with ``|queries[b] - k_j| <= ball_radius[j]``: ``(b, j, distance)``, flat.

        A cell is read for a query only if the query is within the cell's reach of its centre, and a
        member's key only if ``| |q - c| - |k - c| | <= ball_radius`` (a lower bound on ``|q - k|``).
        Without cells, every indexed key is read.
        """
        radius = self.ball_radius
        if radius is None:
            raise ValueError("CellIndex.within needs the ball radii: build the index with ball_radius=...")
        device = self.keys.device
        found: list[tuple[th.Tensor, th.Tensor]] = []
        if self.centres is not None:
            for start in range(0, queries.shape[0], 64):  # bounds the (query, member) pairs
                block = queries[start : start + 64]
                to_cells = th.cdist(block, self.centres, compute_mode="donot_use_mm_for_euclid_dist")
                near = to_cells * (1 - _BOUND_SLACK) - 1e-6 <= self.reach * (1 + _BOUND_SLACK)
                rows, cells = th.nonzero(near, as_tuple=True)
                slots, pair = self._members_of(cells)
                gap = (take(to_cells[rows, cells], pair) - take(self.to_centre, slots)).abs() * (1 - _BOUND_SLACK) - 1e-6
                keep = gap <= take(radius, slots)
                found.append((rows[pair][keep] + start, slots[keep]))
        else:
            slots = self._indexed_slots()
            rows = th.arange(queries.shape[0], device=device).repeat_interleave(slots.numel())
            found.append((rows, slots.repeat(queries.shape[0])))
        rows = th.cat([pair[0] for pair in found])
        slots = th.cat([pair[1] for pair in found])
        distance = exact_distance(self.keys, slots.unsqueeze(1), queries[rows])[:, 0]
        inside = distance <= radius[slots]
        return rows[inside], slots[inside], distance[inside]


def _lower_bound(to_centre: th.Tensor, extent: th.Tensor, count: th.Tensor) -> th.Tensor:
    """``|q - c| - extent``, lowered by a slack above float32 rounding: no key within ``extent`` of a centre ``c``
    is nearer to ``q`` than this (``inf`` for empty cells: ``count == 0``)."""
    lower = (to_centre - extent) * (1 - _BOUND_SLACK) - _BOUND_SLACK * extent - 1e-6
    return lower.masked_fill(count == 0, math.inf)


def _shortlist_each(candidates: th.Tensor, distance: th.Tensor, k: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """The K nearest of each row's own ``candidates`` (``-1`` or ``inf``: none) by their exact ``distance``,
    sorted, and which rows are *crowded*: their last shortlisted candidate ties the K-th, so candidates
    past the shortlist may tie it too (those rows must be decided by a search that sees every tie)."""
    batch = candidates.shape[0]
    n_keep = min(k + _SHORTLIST_MARGIN, distance.shape[1])
    top = th.topk(distance, n_keep, dim=1, largest=False)
    shortlist = th.gather(candidates, 1, top.indices).masked_fill_(th.isinf(top.values), -1)
    shortlist, shortlist_distance = sort_neighbors(shortlist, top.values)
    index = th.full((batch, k), -1, dtype=th.long, device=candidates.device)
    found = th.full((batch, k), math.inf, device=candidates.device)
    m = min(k, n_keep)
    index[:, :m], found[:, :m] = shortlist[:, :m], shortlist_distance[:, :m]
    last, kth = shortlist_distance[:, -1], found[:, k - 1]
    crowded = th.isfinite(last) & (last <= kth * (1 + _BOUND_SLACK) + 1e-30) & (n_keep < distance.shape[1])
    return index, found, crowded


def rank_in_group(group: th.Tensor, count: th.Tensor) -> th.Tensor:
    """Each element's place among the elements of its group, in the order given (``count``: elements per group)."""
    order = th.argsort(group, stable=True)
    rank = th.empty_like(group)
    rank[order] = th.arange(group.numel(), device=group.device) - (th.cumsum(count, 0) - count)[group[order]]
    return rank


def _two_level_cells(
    keys: th.Tensor, n_cells: int, cell_size: int, generator: th.Generator
) -> tuple[th.Tensor, th.Tensor]:
    """About ``n_cells`` centres and each key's cell, clustered in two levels: ``sqrt(n_cells)`` coarse groups,
    then each group's keys into its own cells; a key then joins the nearest cell of its ``_FIT_GROUPS``
    nearest groups (within its own group only, 18% of Hopper keys missed a nearer cell and the radii grew)."""
    groups = _k_means(keys, int(math.sqrt(n_cells)), generator)
    group = _nearest_rows(keys, groups)
    group_size = th.bincount(group, minlength=groups.shape[0])
    group_centres, first_cell = [], [0]
    for members in th.argsort(group, stable=True).split(group_size.tolist()):
        if members.numel():
            group_centres.append(_k_means(keys[members], max(1, round(members.numel() / cell_size)), generator))
            first_cell.append(first_cell[-1] + group_centres[-1].shape[0])
    centres = th.cat(group_centres)
    # each key against the cells of its nearest groups, one group's cells at a time (a BLAS product each)
    held = th.nonzero(group_size).flatten()
    nearest_groups = _nearest_rows(keys, groups[held], _FIT_GROUPS)
    pair_key = th.arange(keys.shape[0], device=keys.device).repeat_interleave(nearest_groups.shape[1])
    order = th.argsort(nearest_groups.flatten(), stable=True)
    best = th.full((keys.shape[0],), math.inf, device=keys.device)
    cell = th.zeros(keys.shape[0], dtype=th.long, device=keys.device)
    sizes = th.bincount(nearest_groups.flatten(), minlength=held.numel()).tolist()
    for g, who in enumerate(pair_key[order].split(sizes)):
        if not who.numel():
            continue
        local = group_centres[g]
        points = keys[who]
        squared = th.addmm((local * local).sum(1).unsqueeze(0), points, local.T, alpha=-2.0)
        nearest = squared.min(1)
        better = nearest.values < best[who]
        best[who[better]] = nearest.values[better]
        cell[who[better]] = nearest.indices[better] + first_cell[g]
    return centres, cell


def _k_means(points: th.Tensor, n_centres: int, generator: th.Generator) -> th.Tensor:
    """``n_centres`` centres of ``points``: five k-means steps on a sample of about 8 points a centre."""
    n = points.shape[0]
    sample = points[th.randperm(n, generator=generator)[: min(n, 8 * n_centres)].to(points.device)]
    centres = sample[:n_centres].clone()
    for _ in range(5):
        assign = _nearest_rows(sample, centres)
        total = th.zeros_like(centres).index_add_(0, assign, sample)
        size = th.bincount(assign, minlength=centres.shape[0]).unsqueeze(1)
        centres = th.where(size > 0, total / size.clamp_min(1), centres)
    return centres


def _nearest_rows(points: th.Tensor, centres: th.Tensor, n: int = 1) -> th.Tensor:
    """Index of the nearest centre of each point, ``(points,)``, or of its ``n`` nearest, ``(points, n)`` (by the
    fast expansion: the cells need not be the nearest centre's for the search to be exact, only the radii
    true, and those are measured)."""
    norms = (centres * centres).sum(1)
    block = max(1, _BLOCK_ELEMENTS // centres.shape[0])
    out = []
    for start in range(0, points.shape[0], block):
        chunk = points[start : start + block]
        squared = th.addmm(norms.unsqueeze(0), chunk, centres.T, alpha=-2.0)
        out.append(squared.argmin(1) if n == 1 else th.topk(squared, min(n, centres.shape[0]), dim=1, largest=False).indices)
    if out:
        return th.cat(out)
    return th.zeros((0,) if n == 1 else (0, min(n, centres.shape[0])), dtype=th.long, device=points.device)
