"""The search (sb3_ersac.common.knn) and the memory's lists against a float64 brute force."""

import itertools

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from test_memory import fill_random

from sb3_ersac import EpisodicReplayBuffer
from sb3_ersac.common.knn import CellIndex, Exclusion, exact_distance, k_nearest, may_be_within
from sb3_ersac.common.memory import EpisodicMemory

SMALL_CELLS = {"cell_size": 8, "min_keys": 32, "probe": 2}  # cells from 32 keys on: the index is exercised


def float64_knn(keys, query, k, eligible):
    """The K nearest in the float32 key space, distances in float64, ties by slot index."""
    dist = np.sqrt(((keys.astype(np.float64) - query.astype(np.float64)) ** 2).sum(1))
    order = np.lexsort((np.arange(len(keys)), dist))
    return [i for i in order if eligible[i]][:k]


def walk(rng, n, dim, offset, step):
    """A random walk far from the origin: what unnormalised MuJoCo positions and velocities look like."""
    return (offset + np.cumsum(rng.normal(scale=step, size=(n, dim)), axis=0)).astype(np.float32)


@pytest.mark.parametrize("offset", [100.0, 1000.0])
def test_choice_is_exact_far_from_the_origin(offset):
    rng = np.random.default_rng(0)
    keys = th.as_tensor(walk(rng, 3000, 10, offset, 0.01))
    queries = keys[rng.integers(0, 3000, size=200)] + th.as_tensor(rng.normal(scale=0.005, size=(200, 10)), dtype=th.float32)
    index, distance = k_nearest(keys, queries, th.arange(3000), 2)
    for b in range(200):
        expected = float64_knn(keys.numpy(), queries[b].numpy(), 2, np.ones(3000, bool))
        assert index[b].tolist() == expected
    cells = CellIndex(keys, cell_size=64, min_keys=256)
    cells.update(th.arange(3000), 3000)
    assert cells.active
    found, found_distance = cells.search(queries[:1], 2)
    assert th.equal(found, index[:1]) and th.equal(found_distance, distance[:1])


@pytest.mark.parametrize("offset", [0.0, 100.0, 1000.0])
def test_screen_never_misses_a_key_within_the_limit(offset):
    """The pending merge keeps only the rows the float64 screen passes: it must pass every pair whose exact
    float32 distance is within the limit, also at the limit itself, far from the origin and for duplicates."""
    rng = np.random.default_rng(3)
    keys = th.as_tensor(walk(rng, 300, 10, offset, 0.01))
    keys[100:110] = keys[50]  # duplicates: distance 0
    queries = keys[rng.integers(0, 300, size=256)] + th.as_tensor(rng.normal(scale=0.003, size=(256, 10)), dtype=th.float32)
    queries[:10] = keys[50]
    exact = exact_distance(keys, th.arange(300).expand(256, 300), queries)
    for limit in (exact.kthvalue(1, dim=1).values, exact.kthvalue(3, dim=1).values, exact.median(dim=1).values):
        passed = may_be_within(queries, keys, limit)
        assert passed[exact <= limit.unsqueeze(1)].all()
        assert passed.float().mean() < 0.9  # and it screens: the limit excludes most keys
    assert may_be_within(queries, keys, th.full((256,), float("inf"))).all()


@pytest.mark.parametrize("offset", [100.0, 1000.0])
@pytest.mark.parametrize("cached", [False, True])
def test_memory_chooses_the_true_nearest_far_from_the_origin(offset, cached):
    """Defect: 21-28% of queries got a neighbour outside the true K nearest with keys ~220 from the origin."""
    rng = np.random.default_rng(5)
    memory = EpisodicMemory(1500, 1, 10, 1, 10, seed=0, cached_keys=("state",) if cached else (), index_kwargs=SMALL_CELLS)
    states = walk(rng, 1500, 10, offset, 0.01)
    for t in range(1500):
        memory.write(t, th.as_tensor(states[t : t + 1]), th.zeros(1, 1), th.zeros(1), th.tensor([t % 100 == 99]))
    keys = memory.keys("state").numpy()
    episode, step = (x.numpy() for x in memory.slot_meta(th.arange(1500)))
    slots = rng.integers(0, 1500, size=100)
    found = memory.slot_neighbors(th.as_tensor(slots), "state")
    for b, slot in enumerate(slots):
        eligible = ~((episode == episode[slot]) & (step >= step[slot]))
        assert found.index[b].tolist() == float64_knn(keys, keys[slot], 2, eligible)


@pytest.mark.parametrize("data", ["walk", "ties"])
def test_spread_queries_reading_their_own_cells_equal_brute_force(data, monkeypatch):
    """Spread queries whose first cells do not settle them read each its own needed cells' members
    (not their union, which is most of the memory): the same neighbours and distances, bit for bit, as a
    brute force, also far from the origin and where ties reach past the shortlist."""
    rng = np.random.default_rng(7)
    n = 4000
    # ten walks far apart, each far from the origin: queries in one need none of the rest
    keys = np.concatenate([walk(rng, n // 10, 10, 100.0 + 5 * i, 0.05) for i in range(10)])
    if data == "ties":  # groups of 20 equal keys: more ties at the K-th than the shortlist holds
        keys = keys[np.arange(n) - np.arange(n) % 20]
    keys = th.as_tensor(keys)
    episode, step = th.as_tensor(np.arange(n) // 40), th.as_tensor(np.arange(n) % 40)
    cells = CellIndex(keys, cell_size=16, min_keys=64, probe=1)
    cells.update(th.arange(n), n)
    calls = []
    own_cells = CellIndex._search_own_cells
    monkeypatch.setattr(CellIndex, "_search_own_cells", lambda self, *args: calls.append(1) or own_cells(self, *args))
    slots = th.as_tensor(rng.choice(n, 128, replace=False))
    exclusion = Exclusion(episode, step, episode[slots], step[slots])
    for k in (2, 5):
        found = cells.search(keys[slots], k, exclusion)
        reference = k_nearest(keys, keys[slots], th.arange(n), k, exclusion)
        assert th.equal(found[0], reference[0]) and th.equal(found[1], reference[1])
    assert calls, "the spread batch should read its own cells"
    for b in range(0, 128, 8):
        eligible = ~((episode == episode[slots[b]]) & (step >= step[slots[b]])).numpy()
        assert found[0][b].tolist() == float64_knn(keys.numpy(), keys[slots[b]].numpy(), 5, eligible)


@pytest.mark.parametrize("data", ["spread", "clustered", "ties"])
def test_cell_search_equals_brute_force_with_exclusions(data):
    rng = np.random.default_rng(1)
    n = 2000
    if data == "spread":
        keys = rng.normal(size=(n, 6)) * 3
    elif data == "clustered":
        keys = rng.normal(size=(20, 6))[rng.integers(0, 20, n)] * 10 + rng.normal(scale=0.05, size=(n, 6))
    else:  # many exact duplicates: the choice among equals must be the lowest slot index on every path
        keys = rng.integers(0, 4, size=(n, 6)).astype(float)
    keys = th.as_tensor(keys, dtype=th.float32)
    episode = th.as_tensor(np.arange(n) // 50)
    step = th.as_tensor(np.arange(n) % 50)
    cells = CellIndex(keys, cell_size=32, min_keys=64, probe=2)
    cells.update(th.arange(n), n)
    slots = th.as_tensor(rng.integers(0, n, size=64))
    exclusion = Exclusion(episode, step, episode[slots], step[slots])
    for queries, ex in ((keys[slots], exclusion), (keys[slots[:1]] + 0.3, None)):
        found = cells.search(queries, 3, ex)
        reference = k_nearest(keys, queries, th.arange(n), 3, ex)
        assert th.equal(found[0], reference[0]) and th.equal(found[1], reference[1])
    found = cells.search(keys[slots], 3, exclusion)
    for b in range(64):
        eligible = ~((episode == episode[slots[b]]) & (step >= step[slots[b]])).numpy()
        assert found[0][b].tolist() == float64_knn(keys.numpy(), keys[slots[b]].numpy(), 3, eligible)


@pytest.mark.parametrize("data", ["walk", "plane", "clustered", "ties"])
def test_a_cells_members_searched_together_equal_brute_force(data, monkeypatch):
    """The bulk build searches each cell's members with cells chosen by one centre-to-centre row: the same
    neighbours and distances, bit for bit, as a brute force (far from the origin, clustered, ties, exclusions)."""
    rng = np.random.default_rng(11)
    n = 3000
    if data == "walk":
        keys = walk(rng, n, 10, 100.0, 0.02)
    elif data == "plane":  # in 2-d, a query at its cell's edge often has neighbours the centre's row would miss
        keys = rng.uniform(size=(n, 2))
    elif data == "clustered":
        keys = rng.normal(size=(15, 10))[rng.integers(0, 15, n)] * 10 + rng.normal(scale=0.05, size=(n, 10))
    else:
        keys = rng.integers(0, 3, size=(n, 10)).astype(float)
    keys = th.as_tensor(keys, dtype=th.float32)
    episode, step = th.as_tensor(np.arange(n) // 60), th.as_tensor(np.arange(n) % 60)
    cells = CellIndex(keys, cell_size=16, min_keys=64, probe=2)
    cells.update(th.arange(n), n)
    bounded = []
    lower_bounds = CellIndex._lower_bounds
    monkeypatch.setattr(CellIndex, "_lower_bounds", lambda self, *args: bounded.append(1) or lower_bounds(self, *args))
    for cell in range(cells.members.shape[0]):
        slots = cells.cell_members(cell)
        if not slots.numel():
            continue
        exclusion = Exclusion(episode, step, episode[slots], step[slots])
        found = cells.search_cell(cell, 5, exclusion)
        reference = k_nearest(keys, keys[slots], th.arange(n), 5, exclusion)
        assert th.equal(found[0], reference[0]) and th.equal(found[1], reference[1])
    assert bounded, "some cells' first cells should not settle them: the query-by-query bounds must be exercised"


def test_cells_fitted_in_two_levels_search_and_find_balls_exactly(monkeypatch):
    """Past a number of cells the fit clusters in two levels (groups, then cells within each); a key's cell is
    then not always its nearest centre's, and the search and the ball test must stay exact."""
    monkeypatch.setattr("sb3_ersac.common.knn._TWO_LEVEL_CELLS", 8)
    rng = np.random.default_rng(5)
    n = 2000
    keys = th.as_tensor(rng.normal(size=(30, 6))[rng.integers(0, 30, n)] * 4 + rng.normal(size=(n, 6)), dtype=th.float32)
    episode, step = th.as_tensor(np.arange(n) // 40), th.as_tensor(np.arange(n) % 40)
    ball = th.as_tensor(rng.uniform(0.1, 1.5, size=n), dtype=th.float32)
    cells = CellIndex(keys, cell_size=8, min_keys=64, probe=2, ball_radius=ball)
    cells.update(th.arange(n), n)
    assert cells.active and cells.centres.shape[0] > 8
    assert int(cells.count.sum()) == n and bool((cells.to_centre <= cells.radius[cells.cell_of] + 1e-6).all())
    slots = th.as_tensor(rng.integers(0, n, size=96))
    queries = keys[slots] + th.as_tensor(rng.normal(scale=0.2, size=(96, 6)), dtype=th.float32)
    exclusion = Exclusion(episode, step, episode[slots], step[slots])
    for batch in (queries, queries[:1]):
        ex = exclusion.rows(th.arange(batch.shape[0]))
        found, reference = cells.search(batch, 3, ex), k_nearest(keys, batch, th.arange(n), 3, ex)
        assert th.equal(found[0], reference[0]) and th.equal(found[1], reference[1])
    rows, inside, _ = cells.within(queries)
    expected = th.nonzero(exact_distance(keys, th.arange(n).expand(96, n), queries) <= ball.unsqueeze(0))
    assert sorted(zip(rows.tolist(), inside.tolist())) == sorted(map(tuple, expected.tolist()))


@pytest.mark.parametrize("upkeep_block", [1, 16, 256])
@pytest.mark.parametrize("n_columns", [1, 3])
@pytest.mark.parametrize("key", ["state", "state_action"])
def test_lists_kept_through_the_index_equal_brute_force_through_overwrites(n_columns, key, upkeep_block):
    """Also between catch-ups, where the lists miss the pending writes and name overwritten slots."""
    rng = np.random.default_rng(2)
    cached = EpisodicMemory(
        120, n_columns, 4, 2, 3, seed=1, n_neighbors=2, cached_keys=(key,), index_kwargs=SMALL_CELLS, upkeep_block=upkeep_block
    )
    brute = EpisodicMemory(120, n_columns, 4, 2, 3, seed=1)
    for n_writes in (30, 120, 400):  # no cells yet, cells, cells refitted after the ring wrapped
        state = rng.bit_generator.state
        fill_random(cached, n_writes, rng, end_prob=0.05)
        rng.bit_generator.state = state
        fill_random(brute, n_writes, rng, end_prob=0.05)
        slots = th.arange(cached.n_slots)
        episode, step = brute.slot_meta(slots)
        fast = cached.slot_neighbors(slots, key)
        reference = brute.nearest(brute.keys(key), key, 2, episode, step)
        assert th.equal(fast.index, reference.index) and th.equal(fast.valid, reference.valid)
        assert th.equal(fast.distance, reference.distance)
        queries = brute.keys(key)[:5] + 0.01
        assert th.equal(cached.nearest(queries, key, 2).index, brute.nearest(queries, key, 2).index)
    assert cached.indexes[key].active and cached.indexes[key].fits >= 2


@pytest.mark.parametrize("upkeep_block", [16, 256])
@pytest.mark.parametrize("n_columns", [1, 3])
def test_act_time_searches_kept_as_lists_equal_searched_lists(n_columns, upkeep_block):
    """A write that stores the states just acted on keeps that search as their lists until the catch-up
    settles them: reads in between, and the settled lists, equal those of a memory that searched them.
    Duplicated states (every 7th step rounded) tie at the lists' bounds: a new slot as near as the bound
    enters where its slot comes before the bound's (a defect until the lists kept their bound's slot)."""
    rng = np.random.default_rng(4)
    settings = dict(seed=1, cached_keys=("state", "state_action"), index_kwargs=SMALL_CELLS, upkeep_block=upkeep_block)
    memories = [EpisodicMemory(120, n_columns, 4, 2, 3, **settings) for _ in range(2)]
    acting, searching = memories
    brute = EpisodicMemory(120, n_columns, 4, 2, 3, seed=1)
    states = walk(rng, 400 * n_columns, 4, 50.0, 0.05).reshape(400, n_columns, 4)
    states[::7] = states[::7].round(0)  # ties
    kept = 0
    for t in range(400):
        obs = th.as_tensor(states[t])
        act = th.as_tensor(rng.uniform(-1, 1, size=(n_columns, 2)), dtype=th.float32)
        ends = th.as_tensor(rng.random(n_columns) < 0.05)
        if rng.random() < 0.9:
            found = acting.nearest_to_new_states(acting.state_key(obs), 2)
            expected = brute.nearest(brute.state_key(obs), "state", 2)
            assert th.equal(found.index, expected.index) and th.equal(found.distance, expected.distance)
            if rng.random() < 0.1:  # another query before the write: nothing is kept
                acting.nearest_to_new_states(acting.state_key(obs) + 1.0, 2)
        for memory in memories + [brute]:
            memory.write(t % 120, obs, act, th.zeros(n_columns), ends)
        kept += int(acting._provisional.sum())
        if t % 37 == 36 or t == 399:
            slots = th.arange(brute.n_slots)
            episode, step = brute.slot_meta(slots)
            for key, memory in itertools.product(("state", "state_action"), memories):
                fast = memory.slot_neighbors(slots, key)
                reference = brute.nearest(brute.keys(key), key, 2, episode, step)
                assert th.equal(fast.index, reference.index) and th.equal(fast.distance, reference.distance)
    assert kept > 0
    for memory in memories:
        memory.catch_up()
    for table in ("cache_index", "cache_distance", "cache_bound"):
        for key in ("state", "state_action"):
            assert th.equal(getattr(acting, table)[key], getattr(searching, table)[key])


def test_bulk_build_equals_incremental_writes_with_cells():
    rng = np.random.default_rng(3)
    incremental = EpisodicMemory(200, 2, 3, 1, 3, n_neighbors=2, cached_keys=("state",), index_kwargs=SMALL_CELLS)
    bulk = EpisodicMemory(200, 2, 3, 1, 3, n_neighbors=2, cached_keys=("state",), index_kwargs=SMALL_CELLS)
    state = rng.bit_generator.state
    fill_random(incremental, 300, rng)
    rng.bit_generator.state = state
    with bulk.deferred_cache_updates():
        fill_random(bulk, 300, rng)
    slots = th.arange(bulk.n_slots)
    assert bulk.indexes["state"].active
    assert th.equal(incremental.slot_neighbors(slots, "state").index, bulk.slot_neighbors(slots, "state").index)
    assert th.equal(incremental.slot_neighbors(slots, "state").distance, bulk.slot_neighbors(slots, "state").distance)


@pytest.mark.parametrize("n_envs", [2, 3])
def test_memory_has_the_replay_buffers_rows_for_several_envs(n_envs):
    """Defect: the memory had buffer_size rows per column while SB3 keeps buffer_size // n_envs."""
    space = spaces.Box(-10, 10, (1,))
    buffer = EpisodicReplayBuffer(
        2 * n_envs, space, space, n_envs=n_envs, n_neighbors=1, trajectory_length=2, return_horizon="episode", gamma=0.5
    )
    assert buffer.buffer_size == 2 and buffer.memory.capacity == 2
    # one 3-step episode per column: rows 0, 1, then 0 again (the ring wraps); it ends at step 2
    for t in range(3):
        obs = np.full((n_envs, 1), float(t), np.float32)
        done = np.full(n_envs, t == 2)
        infos = [{"TimeLimit.truncated": False} for _ in range(n_envs)]
        buffer.add(obs, obs + 1, np.zeros((n_envs, 1), np.float32), np.ones(n_envs, np.float32), done, infos)
    expanded = buffer.expand_observations(np.array([[1.0]]))
    _, _, mask, _ = buffer.layout.unpack(th.as_tensor(expanded))
    assert mask[0, 0].tolist() == [True, True]  # step 1's successor is step 2, in row 0
    # the return of step 1 is r_1 + 0.5 r_2 = 1.5; step 2's is 1
    assert buffer.memory.episode_return[1].tolist() == [1.5] * n_envs
    assert buffer.memory.episode_return[0].tolist() == [1.0] * n_envs


def test_act_time_weights_of_a_state_do_not_depend_on_the_batch():
    """Defect: the softmin temperature was the mean distance of whatever batch was queried."""
    rng = np.random.default_rng(4)
    space = spaces.Box(-10, 10, (3,))
    buffer = EpisodicReplayBuffer(500, space, spaces.Box(-1, 1, (1,)), n_neighbors=3, seed=0)
    for t in range(400):
        obs = rng.normal(size=(1, 3)).astype(np.float32)
        buffer.add(obs, obs, rng.uniform(-1, 1, (1, 1)).astype(np.float32), np.zeros(1), np.array([t % 50 == 49]), [{}])
    states = rng.normal(size=(4, 3)).astype(np.float32) * np.array([[1.0], [3.0], [0.1], [5.0]], np.float32)
    together = buffer.expand_observations(states)
    for b in range(4):
        alone = buffer.expand_observations(states[b : b + 1])
        np.testing.assert_allclose(alone[0], together[b], rtol=1e-6, atol=1e-7)


def test_bulk_build_with_cells_then_without_equals_incremental_writes():
    """Between the bulk build's threshold and min_keys, the build uses cells and then drops them."""
    rng = np.random.default_rng(6)
    no_cells = {"min_keys": 10_000}
    incremental = EpisodicMemory(1100, 2, 3, 1, 3, n_neighbors=2, cached_keys=("state",), index_kwargs=no_cells)
    bulk = EpisodicMemory(1100, 2, 3, 1, 3, n_neighbors=2, cached_keys=("state",), index_kwargs=no_cells)
    state = rng.bit_generator.state
    fill_random(incremental, 1100, rng)
    rng.bit_generator.state = state
    with bulk.deferred_cache_updates():
        fill_random(bulk, 1100, rng)
    assert bulk.n_slots == 2200 and not bulk.indexes["state"].active  # fitted for the build, then cleared
    slots = th.arange(bulk.n_slots)
    assert th.equal(incremental.slot_neighbors(slots, "state").index, bulk.slot_neighbors(slots, "state").index)
    fill_random(bulk, 50, rng)  # and writes go on without cells
    episode, step = bulk.slot_meta(slots)
    reference = bulk.nearest(bulk.keys("state"), "state", 2, episode, step)
    assert th.equal(bulk.slot_neighbors(slots, "state").index, reference.index)
