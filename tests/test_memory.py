"""The episodic memory against independent computations: brute-force k-NN, hand-built episodes."""

import math

import numpy as np
import pytest

from sb3_ersac.common.memory import EpisodicMemory, Neighbors, neighbor_weights

GAMMA = 0.99


def fill_random(memory: EpisodicMemory, n_writes: int, rng: np.random.Generator, end_prob: float = 0.1, offset=5.0):
    """Write random transitions; return the test's own (episode label, step) per slot."""
    cols = memory.n_columns
    labels = np.full((memory.capacity, cols), -1)
    steps = np.zeros((memory.capacity, cols), dtype=int)
    label = np.arange(cols)
    step = np.zeros(cols, dtype=int)
    next_label = cols
    for i in range(n_writes):
        row = i % memory.capacity
        ends = rng.random(cols) < end_prob
        memory.write(
            row,
            (rng.normal(size=(cols, memory.obs_dim)) * 3 + offset).astype(np.float32),
            rng.uniform(-1, 1, size=(cols, memory.action_dim)).astype(np.float32),
            rng.normal(size=cols).astype(np.float32),
            ends,
        )
        labels[row], steps[row] = label, step
        step = step + 1
        for c in np.flatnonzero(ends):
            label[c], step[c] = next_label, 0
            next_label += 1
    return labels.reshape(-1), steps.reshape(-1)


def brute_force_knn(keys, labels, steps, query, k, exclude_label=None, from_step=None):
    """The K nearest in float64 from the float32 keys, ties by slot index."""
    dist = np.sqrt(((keys.astype(np.float64) - np.asarray(query, np.float64)) ** 2).sum(1))
    eligible = labels >= 0
    if exclude_label is not None:
        eligible &= ~((labels == exclude_label) & (steps >= from_step))
    order = [i for i in np.lexsort((np.arange(len(keys)), dist)) if eligible[i]][:k]
    return order, dist[order]


def stored_keys(memory: EpisodicMemory, key: str) -> np.ndarray:
    """The keys recomputed in float64 from the stored transitions."""
    obs = memory.observations.reshape(-1, memory.obs_dim).astype(np.float64)
    if key == "state":
        return obs @ memory.state_projection.astype(np.float64)
    act = memory.actions.reshape(-1, memory.action_dim).astype(np.float64)
    return np.concatenate([obs, act], 1) @ memory.state_action_projection.astype(np.float64)


@pytest.mark.parametrize("key", ["state", "state_action"])
def test_knn_with_exclusions_matches_brute_force_after_ring_wrap(key):
    rng = np.random.default_rng(0)
    memory = EpisodicMemory(capacity=50, n_columns=3, obs_dim=5, action_dim=2, key_dim=4, seed=1)
    labels, steps = fill_random(memory, 180, rng)  # wraps the ring 3.6 times
    keys = memory.keys(key)
    np.testing.assert_allclose(keys, stored_keys(memory, key), atol=1e-4)

    slots = rng.choice(150, size=64, replace=False)
    episode, step = memory.slot_meta(slots)
    for offset in (0, 1):  # the query's own step, and the successor step (s_{t+1} retrieval)
        result = memory.nearest(keys[slots], key, 3, episode, step + offset)
        for b, slot in enumerate(slots.tolist()):
            expected, expected_dist = brute_force_knn(keys, labels, steps, keys[slot], 3, labels[slot], steps[slot] + offset)
            assert result.index[b].tolist() == expected
            np.testing.assert_array_equal(result.distance[b], expected_dist)
            assert result.valid[b].all()
            if offset == 0:
                assert slot not in result.index[b].tolist()

    # act-time queries: no exclusions at all
    queries = (rng.normal(size=(16, 4)) * 3).astype(np.float32)
    result = memory.nearest(queries, key, 2)
    for b in range(16):
        expected, expected_dist = brute_force_knn(keys, labels, steps, queries[b], 2)
        assert result.index[b].tolist() == expected
        np.testing.assert_array_equal(result.distance[b], expected_dist)


def test_keys_do_not_depend_on_the_batch():
    """A state's key is the same stored, queried alone or in a batch (a BLAS product's would not be)."""
    rng = np.random.default_rng(2)
    memory = EpisodicMemory(10, 1, obs_dim=11, action_dim=3, key_dim=10, seed=0)
    obs = (rng.normal(size=(64, 11)) * 50).astype(np.float32)
    act = rng.uniform(-1, 1, size=(64, 3)).astype(np.float32)
    together, pairs = memory.state_key(obs), memory.state_action_key(obs, act)
    for b in range(0, 64, 7):
        np.testing.assert_array_equal(memory.state_key(obs[b : b + 1])[0], together[b])
        np.testing.assert_array_equal(memory.state_action_key(obs[b : b + 1], act[b : b + 1])[0], pairs[b])


def test_excluded_neighbours_are_replaced_not_dropped():
    memory = EpisodicMemory(capacity=10, n_columns=1, obs_dim=1, action_dim=1, key_dim=1, seed=0)
    memory.state_projection[:] = 1.0
    for row, (s, end) in enumerate([(0.0, False), (0.1, False), (0.2, False), (5.0, True), (6.0, True)]):
        memory.write(row, np.array([[s]], np.float32), np.zeros((1, 1), np.float32), np.zeros(1), np.array([end]))
    episode, step = memory.slot_meta(np.array([1]))  # query at step 1 of the first episode
    result = memory.nearest(memory.keys("state")[[1]], "state", 2, episode, step)
    # slots 1, 2, 3 are the query and its episode's future; slot 0 (earlier) stays eligible
    assert result.index[0].tolist() == [0, 4]
    assert result.valid[0].all()


def test_fewer_eligible_slots_than_k_are_marked_invalid():
    memory = EpisodicMemory(capacity=10, n_columns=1, obs_dim=2, action_dim=1, key_dim=2)
    empty = memory.nearest(np.zeros((3, 2)), "state", 2)
    assert not empty.valid.any() and np.isinf(empty.distance).all()
    memory.write(0, np.ones((1, 2), np.float32), np.zeros((1, 1), np.float32), np.zeros(1), np.array([False]))
    result = memory.nearest(np.zeros((1, 2)), "state", 2)
    assert result.valid[0].tolist() == [True, False]


def hand_built_memory() -> EpisodicMemory:
    """capacity 4, two columns, five writes (the fifth overwrites row 0).

    column 0: episode A = rows 0, 1 (rewards 1, 2; terminal), episode B = rows 2, 3, 0' (3, 4, 5; open)
    column 1: episode C = rows 0, 1, 2 (10, 20, 30; time-limit truncation), episode D = rows 3, 0' (40, 50; open)
    """
    memory = EpisodicMemory(capacity=4, n_columns=2, obs_dim=1, action_dim=1, key_dim=1, gamma=GAMMA)
    writes = [
        ((1, 10), (False, False)),
        ((2, 20), (True, False)),
        ((3, 30), (False, True)),
        ((4, 40), (False, False)),
        ((5, 50), (False, False)),
    ]
    for i, (rewards, ends) in enumerate(writes):
        memory.write(
            i % 4,
            np.array([[rewards[0]], [rewards[1]]], np.float32),
            np.array([[0.1 * rewards[0]], [0.1 * rewards[1]]], np.float32),
            np.array(rewards, np.float32),
            np.array(ends),
        )
    return memory


def slot(row, col):
    return row * 2 + col


def neighbors_at(*slots):
    index = np.array([list(slots)])
    return Neighbors(index=index, distance=np.zeros(index.shape), valid=np.ones(index.shape, bool))


def unpack(memory, block, k, length):
    """Steps ``(B, K, d, obs + action)`` and mask ``(B, K, d)`` of a packed ``s^e``."""
    obs_dim, step_dim = memory.obs_dim, memory.obs_dim + memory.action_dim
    steps = block[:, obs_dim : obs_dim + k * length * step_dim].reshape(-1, k, length, step_dim)
    mask = block[:, obs_dim + k * length * step_dim :][:, : k * length].reshape(-1, k, length)
    return steps, mask


def test_trajectories_stop_at_episode_ends_truncation_columns_and_overwrites():
    memory = hand_built_memory()
    cases = {
        slot(1, 0): [1, 0, 0],  # A ends at row 1 (terminal)
        slot(2, 0): [1, 1, 1],  # B: rows 2, 3 and the wrapped row 0
        slot(3, 0): [1, 1, 0],  # row 1 still holds A
        slot(0, 0): [1, 0, 0],  # B's last step: row 1 is A
        slot(1, 1): [1, 1, 0],  # C continues to row 2, then D
        slot(2, 1): [1, 0, 0],  # C truncated at row 2
        slot(3, 1): [1, 1, 0],  # D: rows 3, 0'; row 1 of column 1 is C
    }
    block = memory.past_state(np.zeros((1, 1)), neighbors_at(*cases), length=3)
    steps, mask = unpack(memory, block, len(cases), 3)
    assert mask[0].astype(int).tolist() == list(cases.values())
    # B from row 2: the states 3, 4, 5 of column 0, across the wrap
    assert steps[0, 1, :, 0].tolist() == [3.0, 4.0, 5.0]
    np.testing.assert_allclose(steps[0, 1, :, 1], [0.3, 0.4, 0.5], rtol=1e-6)
    # masked steps are zeroed
    assert steps[0, 0, :, 0].tolist() == [2.0, 0.0, 0.0]


def test_discounted_returns_are_hand_computed_sums():
    memory = hand_built_memory()
    neighbors = neighbors_at(slot(2, 0), slot(1, 0), slot(1, 1), slot(3, 1), slot(2, 1))
    returns, valid = memory.discounted_returns(neighbors, horizon=2)
    expected = [3 + GAMMA * 4, 2, 20 + GAMMA * 30, 40 + GAMMA * 50, 30]
    np.testing.assert_allclose(returns[0], expected, rtol=1e-6)
    assert valid.all()
    returns3, _ = memory.discounted_returns(neighbors, horizon=3)
    assert returns3[0, 0] == pytest.approx(3 + GAMMA * 4 + GAMMA**2 * 5)


def test_trajectory_cut_hides_the_query_episode_future():
    memory = hand_built_memory()
    episode, _ = memory.slot_meta(np.array([slot(2, 0)]))  # episode B
    block = memory.past_state(np.zeros((1, 1)), neighbors_at(slot(2, 0)), 3, cut_episode=episode, cut_from_step=np.array([2]))
    assert unpack(memory, block, 1, 3)[1][0, 0].astype(int).tolist() == [1, 1, 0]
    returns, _ = memory.discounted_returns(neighbors_at(slot(2, 0)), 3, episode, np.array([2]))
    assert returns[0, 0] == pytest.approx(3 + GAMMA * 4)


def test_episode_returns_written_at_episode_end_including_truncation():
    memory = hand_built_memory()
    ret = memory.episode_return
    assert ret[1, 0] == pytest.approx(2.0)  # A, last step
    assert ret[1, 1] == pytest.approx(20 + GAMMA * 30)  # C (truncated: partial return)
    assert ret[2, 1] == pytest.approx(30.0)
    assert math.isnan(ret[2, 0]) and math.isnan(ret[3, 1])  # B and D are still open
    values, valid = memory.stored_returns(neighbors_at(slot(1, 1), slot(2, 0)))
    assert valid[0].tolist() == [True, False]
    assert values[0, 0] == pytest.approx(20 + GAMMA * 30)


def test_projections_are_seeded_gaussians_with_variance_one_over_m():
    a = EpisodicMemory(10, 1, obs_dim=200, action_dim=50, key_dim=10, seed=3)
    b = EpisodicMemory(10, 1, obs_dim=200, action_dim=50, key_dim=10, seed=3)
    c = EpisodicMemory(10, 1, obs_dim=200, action_dim=50, key_dim=10, seed=4)
    assert np.array_equal(a.state_projection, b.state_projection)
    assert not np.array_equal(a.state_projection, c.state_projection)
    assert a.state_action_projection.shape == (250, 10)
    assert a.state_action_projection.var() == pytest.approx(0.1, rel=0.1)


def numpy_weights(dist, valid, weighting, temperature=None):
    out = np.zeros_like(dist)
    for b in range(dist.shape[0]):
        v = valid[b]
        if not v.any():
            continue
        # DESIGN.md section 1: the default temperature is the query's own mean neighbour distance
        temp = temperature if temperature is not None else dist[b, v].mean()
        if weighting == "uniform":
            w = np.ones(v.sum())
        elif weighting == "inverse":
            w = 1 / (dist[b, v] ** 2 + 1e-3)
        else:
            w = np.exp(-dist[b, v] / temp)
        out[b, v] = w / w.sum()
    return out


@pytest.mark.parametrize("weighting,temperature", [("softmin", None), ("softmin", 0.05), ("inverse", None), ("uniform", None)])
def test_weights_match_numpy_and_renormalise_over_valid_neighbours(weighting, temperature):
    rng = np.random.default_rng(1)
    dist = rng.uniform(0.001, 0.2, size=(6, 3))
    valid = np.ones_like(dist, dtype=bool)
    valid[1, 2] = False
    valid[2] = False  # no valid neighbour: all weights 0
    w = neighbor_weights(np.where(valid, dist, np.inf), valid, weighting, temperature)
    np.testing.assert_allclose(w, numpy_weights(dist, valid, weighting, temperature), rtol=1e-5, atol=1e-7)
    assert w[2].sum() == 0
    values = rng.normal(size=dist.shape)
    summed = EpisodicMemory.weighted_sum(
        values, Neighbors(np.zeros(dist.shape, int), dist, valid), valid, weighting, temperature
    )
    np.testing.assert_allclose(summed, (numpy_weights(dist, valid, weighting, temperature) * values).sum(1), rtol=1e-6)


def test_default_softmin_temperature_makes_weights_scale_free():
    dist = np.array([[0.01, 0.02], [0.015, 0.03]])
    valid = np.ones_like(dist, dtype=bool)
    np.testing.assert_allclose(neighbor_weights(dist, valid), neighbor_weights(dist * 1000, valid), rtol=1e-6)
    assert neighbor_weights(dist, valid)[0, 0] > 0.55  # not uniform, as an untempered softmin would be


def test_default_softmin_weights_of_a_query_do_not_depend_on_the_batch():
    rng = np.random.default_rng(3)
    dist = rng.uniform(0.001, 0.2, size=(4, 2))
    valid = np.ones_like(dist, dtype=bool)
    together = neighbor_weights(dist, valid)
    for b in range(4):
        np.testing.assert_array_equal(neighbor_weights(dist[b : b + 1], valid[b : b + 1])[0], together[b])


def test_unknown_weighting_is_refused():
    with pytest.raises(ValueError, match="neighbor_weighting"):
        neighbor_weights(np.zeros((1, 2)), np.ones((1, 2), dtype=bool), "gaussian")


@pytest.mark.parametrize("key", ["state", "state_action"])
def test_neighbor_cache_equals_brute_force_through_ring_overwrites(key):
    rng = np.random.default_rng(5)
    cached = EpisodicMemory(60, 3, obs_dim=4, action_dim=2, key_dim=3, seed=2, n_neighbors=3, cached_keys=(key,))
    searching = EpisodicMemory(60, 3, obs_dim=4, action_dim=2, key_dim=3, seed=2, n_neighbors=3)
    for n_writes in (40, 100, 250):  # before, at and well past the first wrap
        state = rng.bit_generator.state
        fill_random(cached, n_writes, rng, end_prob=0.05)
        rng.bit_generator.state = state
        fill_random(searching, n_writes, rng, end_prob=0.05)
        slots = np.arange(cached.n_slots)
        fast = cached.slot_neighbors(slots, key)
        episode, step = searching.slot_meta(slots)
        reference = searching.nearest(searching.keys(key), key, 3, episode, step)
        for name in ("index", "valid", "distance"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(reference, name))
        keys = cached.keys(key)
        for s in range(0, len(slots), 5):
            expected, _ = brute_force_knn(keys, episode, step, keys[s], 3, episode[s], step[s])
            assert fast.index[s][fast.valid[s]].tolist() == expected


def test_successor_neighbors_equal_a_search_from_the_next_step():
    rng = np.random.default_rng(6)
    memory = EpisodicMemory(50, 2, obs_dim=3, action_dim=1, key_dim=3, n_neighbors=2, cached_keys=("state",))
    fill_random(memory, 130, rng, end_prob=0.1)
    slots = np.arange(memory.n_slots)
    successor = memory.successor_slots(slots)
    episode, step = memory.slot_meta(slots)
    # a next state: the successor's state within an episode, a fresh point at episode ends
    next_obs = memory.observations.reshape(-1, 3)[successor].copy()
    ends = (memory.slot_meta(successor)[0] != episode) | (memory.slot_meta(successor)[1] != step + 1)
    next_obs[ends] = (rng.normal(size=(int(ends.sum()), 3)) * 3 + 5).astype(np.float32)
    own, successors = memory.slot_and_successor_neighbors(slots, next_obs)
    reference = memory.nearest(memory.state_key(next_obs), "state", 2, episode, step + 1)
    assert ends.any() and (~ends).any()
    for name in ("index", "valid", "distance"):
        np.testing.assert_array_equal(getattr(successors, name), getattr(reference, name))
    apart = memory.slot_neighbors(slots, "state")
    for name in ("index", "valid", "distance"):
        np.testing.assert_array_equal(getattr(own, name), getattr(apart, name))


def test_state_dict_round_trip_keeps_retrieval_identical():
    rng = np.random.default_rng(7)
    memory = EpisodicMemory(40, 2, obs_dim=3, action_dim=1, key_dim=4, n_neighbors=2, cached_keys=("state", "state_action"))
    fill_random(memory, 70, rng)
    restored = EpisodicMemory.from_state_dict(memory.state_dict())
    queries = (rng.normal(size=(10, 4)) * 3).astype(np.float32)
    slots = np.arange(memory.n_slots)
    for key in ("state", "state_action"):
        a, b = memory.nearest(queries, key, 2), restored.nearest(queries, key, 2)
        assert np.array_equal(a.index, b.index) and np.array_equal(a.distance, b.distance)
        assert np.array_equal(memory.slot_neighbors(slots, key).index, restored.slot_neighbors(slots, key).index)


def test_state_dict_holds_the_stored_rows_only():
    """A saved memory's tensors own storage of the stored rows' size, not the capacity's (torch.save writes a
    view's whole storage)."""
    rng = np.random.default_rng(7)
    memory = EpisodicMemory(10_000, 2, obs_dim=3, action_dim=1, key_dim=4, n_neighbors=2, cached_keys=("state",))
    fill_random(memory, 30, rng)
    for name, value in memory.state_dict().items():
        if hasattr(value, "untyped_storage"):
            assert value.untyped_storage().nbytes() == value.numel() * value.element_size(), name
            assert value.shape[0] <= 60 or name.endswith("projection"), name


def test_deferred_cache_rebuild_equals_incremental_updates():
    rng = np.random.default_rng(8)
    incremental = EpisodicMemory(40, 2, obs_dim=3, action_dim=1, key_dim=3, n_neighbors=2, cached_keys=("state",))
    bulk = EpisodicMemory(40, 2, obs_dim=3, action_dim=1, key_dim=3, n_neighbors=2, cached_keys=("state",))
    state = rng.bit_generator.state
    fill_random(incremental, 90, rng)
    rng.bit_generator.state = state
    with bulk.deferred_cache_updates():
        fill_random(bulk, 90, rng)
    slots = np.arange(bulk.n_slots)
    assert np.array_equal(incremental.slot_neighbors(slots, "state").index, bulk.slot_neighbors(slots, "state").index)
    fill_random(bulk, 30, rng)  # and incremental updates carry on from the rebuilt cache
    episode, step = bulk.slot_meta(slots)
    reference = bulk.nearest(bulk.keys("state"), "state", 2, episode, step)
    assert np.array_equal(bulk.slot_neighbors(slots, "state").index, reference.index)


def test_warm_up_runs_every_kernel_on_a_tiny_memory():
    from sb3_ersac.common.warm import warm

    assert warm() > 0
