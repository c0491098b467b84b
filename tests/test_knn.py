"""The search (sb3_ersac.common.knn), the neighbour lists and the memory against a float64 brute force."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from test_memory import fill_random

from sb3_ersac import EpisodicReplayBuffer
from sb3_ersac.common import knn
from sb3_ersac.common.knn import KeyTree
from sb3_ersac.common.memory import EpisodicMemory


def float64_knn(keys, query, k, eligible):
    """The K nearest in the float32 key space, distances in float64, ties by slot index."""
    dist = ((keys.astype(np.float64) - np.asarray(query, np.float64)) ** 2).sum(1)
    order = np.lexsort((np.arange(len(keys)), dist))
    return [i for i in order if eligible[i]][:k]


def walk(rng, n, dim, offset, step):
    """A random walk far from the origin: what unnormalised MuJoCo positions and velocities look like."""
    return (offset + np.cumsum(rng.normal(scale=step, size=(n, dim)), axis=0)).astype(np.float32)


def tree_over(keys, slots, one_by_one=True, ball=None):
    tree = KeyTree(keys, ball)
    if one_by_one:
        for slot in slots:
            tree.insert(int(slot))
    else:
        tree.rebuild(np.asarray(slots))
    return tree


@pytest.mark.parametrize("offset", [100.0, 1000.0])
@pytest.mark.parametrize("one_by_one", [True, False])
def test_choice_is_exact_far_from_the_origin(offset, one_by_one):
    rng = np.random.default_rng(0)
    keys = walk(rng, 3000, 10, offset, 0.01)
    queries = keys[rng.integers(0, 3000, size=200)] + rng.normal(scale=0.005, size=(200, 10)).astype(np.float32)
    tree = tree_over(keys, range(3000), one_by_one)
    no_episode = np.full(3000, -1)
    index, distance = tree.search(queries, 2, no_episode, np.zeros(3000, int))
    for b in range(200):
        expected = float64_knn(keys, queries[b], 2, np.ones(3000, bool))
        assert index[b].tolist() == expected
        exact = np.sqrt(((keys[expected].astype(np.float64) - queries[b].astype(np.float64)) ** 2).sum(1))
        np.testing.assert_array_equal(distance[b], exact)


@pytest.mark.parametrize("data", ["spread", "clustered", "ties", "walk"])
def test_search_equals_brute_force_with_exclusions_through_removals(data):
    """Inserts, removals and rewrites in place (the ring's overwrites), then searches under exclusions."""
    rng = np.random.default_rng(1)
    n = 2000
    if data == "spread":
        keys = rng.normal(size=(n, 6)) * 3
    elif data == "clustered":
        keys = rng.normal(size=(20, 6))[rng.integers(0, 20, n)] * 10 + rng.normal(scale=0.05, size=(n, 6))
    elif data == "walk":
        keys = walk(rng, n, 6, 1000.0, 0.02)
    else:  # many exact duplicates: the choice among equals must be the lowest slot index on every path
        keys = rng.integers(0, 4, size=(n, 6)).astype(float)
    keys = keys.astype(np.float32)
    episode, step = np.arange(n) // 50, np.arange(n) % 50
    tree = tree_over(keys, range(n))
    removed = rng.choice(n, 300, replace=False)
    for slot in removed[:150]:  # out of the tree
        tree.remove(int(slot))
    for slot in removed[150:]:  # rewritten: out, new key, back in
        tree.remove(int(slot))
        keys[slot] = keys[rng.integers(n)] + rng.normal(scale=0.01, size=6).astype(np.float32)
        tree.insert(int(slot))
    present = np.ones(n, bool)
    present[removed[:150]] = False
    assert tree.size == present.sum()
    slots = rng.integers(0, n, size=64)
    for k in (1, 3, 7):
        index, _ = tree.search(keys[slots], k, episode, step, episode[slots], step[slots])
        for b in range(64):
            eligible = present & ~((episode == episode[slots[b]]) & (step >= step[slots[b]]))
            assert index[b].tolist() == float64_knn(keys, keys[slots[b]], k, eligible)


def test_within_finds_every_ball_that_holds_the_query():
    rng = np.random.default_rng(5)
    n = 2000
    keys = (rng.normal(size=(30, 6))[rng.integers(0, 30, n)] * 4 + rng.normal(size=(n, 6))).astype(np.float32)
    ball = rng.uniform(0.1, 1.5, size=n) ** 2
    ball[:10] = np.inf  # a list with fewer entries than it can hold takes every key
    tree = tree_over(keys, range(n), ball=ball)
    queries = keys[rng.integers(0, n, size=50)] + rng.normal(scale=0.2, size=(50, 6)).astype(np.float32)
    for shrink in (False, True):
        for query in queries:
            slots, squared = tree.within(query)
            exact = ((keys.astype(np.float64) - query.astype(np.float64)) ** 2).sum(1)
            assert sorted(slots.tolist()) == np.flatnonzero(exact <= ball).tolist()
            np.testing.assert_array_equal(squared, exact[slots])
        if not shrink:  # balls that shrink and grow, each change reported
            for slot in rng.choice(n, 200, replace=False):
                old = ball[slot]
                ball[slot] = rng.uniform(0.05, 2.0) ** 2
                tree.ball_changed(int(slot), old)


def test_tree_rebuilt_after_many_removals_still_exact(monkeypatch):
    monkeypatch.setattr(knn, "_REBUILD_FLOOR", 0)
    rng = np.random.default_rng(9)
    n = 1500
    keys = walk(rng, n, 4, 100.0, 0.05)
    tree = tree_over(keys, range(n))
    for slot in range(0, n, 2):
        tree.remove(slot)
    assert tree.needs_rebuild()  # removals leave the nodes: many more than a fresh build of what is left
    tree.rebuild(np.arange(1, n, 2))
    assert tree.size == n // 2 and not tree.needs_rebuild()
    index, _ = tree.search(keys[:20], 3, np.full(n, -1), np.zeros(n, int))
    present = np.arange(n) % 2 == 1
    for b in range(20):
        assert index[b].tolist() == float64_knn(keys, keys[b], 3, present)


@pytest.mark.parametrize("offset", [100.0, 1000.0])
@pytest.mark.parametrize("cached", [False, True])
@pytest.mark.parametrize("n_columns", [1, 2, 3])
def test_memory_chooses_the_true_nearest_far_from_the_origin(offset, cached, n_columns):
    """Defect: 21-28% of queries got a neighbour outside the true K nearest with keys ~220 from the origin."""
    rng = np.random.default_rng(5)
    rows = 1500 // n_columns
    memory = EpisodicMemory(rows, n_columns, 10, 1, 10, seed=0, cached_keys=("state",) if cached else ())
    states = walk(rng, rows * n_columns, 10, offset, 0.01).reshape(rows, n_columns, 10)
    for t in range(rows + 200):  # the ring wraps: 200 rows overwritten
        ends = (t + np.arange(n_columns) * 17) % 100 == 99
        memory.write(
            t % rows, states[t % rows] + 0.001 * (t >= rows), np.zeros((n_columns, 1), np.float32), np.zeros(n_columns), ends
        )
    keys = memory.keys("state")
    episode, step = memory.slot_meta(np.arange(memory.n_slots))
    slots = rng.integers(0, memory.n_slots, size=100)
    found = memory.slot_neighbors(slots, "state")
    for b, slot in enumerate(slots):
        eligible = ~((episode == episode[slot]) & (step >= step[slot]))
        assert found.index[b].tolist() == float64_knn(keys, keys[slot], 2, eligible)
    queries = keys[slots[:20]] + np.float32(0.003)
    acting = memory.nearest(queries, "state", 2)
    for b in range(20):
        assert acting.index[b].tolist() == float64_knn(keys, queries[b], 2, np.ones(len(keys), bool))


@pytest.mark.parametrize("offset", [0.0, 100.0, 1000.0])
@pytest.mark.parametrize("n_columns", [1, 2, 3])
@pytest.mark.parametrize("key", ["state", "state_action"])
def test_lists_equal_brute_force_through_overwrites_and_episode_ends(n_columns, key, offset):
    """After every few writes, the lists' K nearest are the brute force's, also with duplicated states (every
    7th step rounded: ties at the lists' bounds) and the ring wrapped several times."""
    rng = np.random.default_rng(2)
    cached = EpisodicMemory(120, n_columns, 4, 2, 3, seed=1, n_neighbors=2, cached_keys=("state", "state_action"))
    states = walk(rng, 500 * n_columns, 4, offset, 0.05).reshape(500, n_columns, 4)
    states[::7] = states[::7].round(0)
    for t in range(500):
        act = rng.uniform(-1, 1, size=(n_columns, 2)).astype(np.float32)
        cached.write(t % 120, states[t], act, np.zeros(n_columns), rng.random(n_columns) < 0.05)
        if t % 41 == 40 or t == 499:
            slots = np.arange(cached.n_slots)
            episode, step = cached.slot_meta(slots)
            fast = cached.slot_neighbors(slots, key)
            keys = cached.keys(key)
            for s in slots:
                eligible = ~((episode == episode[s]) & (step >= step[s]))
                expected = float64_knn(keys, keys[s], 2, eligible)
                assert fast.index[s][fast.valid[s]].tolist() == expected
                exact = np.sqrt(((keys[expected].astype(np.float64) - keys[s].astype(np.float64)) ** 2).sum(1))
                np.testing.assert_array_equal(fast.distance[s][fast.valid[s]], exact)


def test_bulk_build_equals_incremental_writes():
    rng = np.random.default_rng(3)
    settings = dict(n_neighbors=2, cached_keys=("state", "state_action"))
    incremental, bulk = EpisodicMemory(300, 2, 3, 1, 3, **settings), EpisodicMemory(300, 2, 3, 1, 3, **settings)
    state = rng.bit_generator.state
    fill_random(incremental, 700, rng)
    rng.bit_generator.state = state
    with bulk.deferred_cache_updates():
        fill_random(bulk, 700, rng)
    slots = np.arange(bulk.n_slots)
    for key in ("state", "state_action"):
        a, b = incremental.slot_neighbors(slots, key), bulk.slot_neighbors(slots, key)
        assert np.array_equal(a.index, b.index) and np.array_equal(a.distance, b.distance)
    fill_random(bulk, 50, rng)  # and writes go on from the built lists
    episode, step = bulk.slot_meta(slots)
    reference = bulk.trees["state"].search(bulk.keys("state"), 2, *bulk.slot_meta(np.arange(bulk.capacity * 2)), episode, step)
    assert np.array_equal(bulk.slot_neighbors(slots, "state").index, np.where(reference[0] >= 0, reference[0], 0))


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


def assert_consistent(tree):
    """Every node reached from the root is whole: a leaf holds exactly the slots that name it, at their positions,
    in the exact box of their keys; an inner node counts its children's slots and holds their boxes."""
    stored = set(np.flatnonzero(tree.node_of >= 0).tolist())
    seen, stack = [], [0]
    while stack:
        node = stack.pop()
        assert node < tree.n_nodes
        n = tree.count[node]
        left, right = tree.child[node]
        if left < 0:
            members = tree.members[node, :n].tolist()
            assert all(tree.node_of[m] == node and tree.position[m] == i for i, m in enumerate(members))
            seen += members
            if n:
                np.testing.assert_array_equal(tree.lo[node], tree.keys[members].min(0))
                np.testing.assert_array_equal(tree.hi[node], tree.keys[members].max(0))
            continue
        assert tree.parent[left] == node and tree.parent[right] == node
        assert n == tree.count[left] + tree.count[right]
        for side in (left, right):
            if tree.count[side]:
                assert (tree.lo[node] <= tree.lo[side]).all() and (tree.hi[node] >= tree.hi[side]).all()
        stack += [left, right]
    assert sorted(seen) == sorted(stored)


def test_no_kernel_reads_a_node_before_writing_it(monkeypatch):
    """The node arrays' spare room is left uninitialised, so that it takes no resident memory until a split or a
    rebuild uses it. Here the room is filled with values a node never has when written (a count of 3, members of
    slot 0, far boxes); through inserts, splits, removals, rebuilds and the lists' upkeep every tree stays whole
    and the lists exact."""
    allocate = KeyTree._allocate

    def poisoned(self, n, key_dim):
        allocate(self, n, key_dim)
        far = np.float32(1e30)
        self.lo[1:], self.hi[1:], self.reach[1:] = far, far, far
        self.child[1:], self.parent[1:], self.count[1:], self.members[1:] = -1, 0, 3, 0

    monkeypatch.setattr(KeyTree, "_allocate", poisoned)
    monkeypatch.setattr(knn, "_REBUILD_FLOOR", 0)
    rng = np.random.default_rng(4)
    tree = tree_over(walk(rng, 600, 3, 100.0, 0.05), range(600))
    assert_consistent(tree)
    for slot in range(0, 600, 2):
        tree.remove(slot)
    assert_consistent(tree)
    tree.rebuild(np.arange(1, 600, 2))
    assert_consistent(tree)
    memory = EpisodicMemory(150, 2, 4, 2, 3, seed=1, n_neighbors=2, cached_keys=("state", "state_action"))
    with memory.deferred_cache_updates():
        fill_random(memory, 200, rng)
    fill_random(memory, 400, rng)  # the ring wraps: overwrites through the bulk-built trees
    slots = np.arange(memory.n_slots)
    episode, step = memory.slot_meta(slots)
    for key in ("state", "state_action"):
        assert_consistent(memory.trees[key])
        keys, found = memory.keys(key), memory.slot_neighbors(slots, key)
        for s in slots:
            eligible = ~((episode == episode[s]) & (step >= step[s]))
            assert found.index[s][found.valid[s]].tolist() == float64_knn(keys, keys[s], 2, eligible)
