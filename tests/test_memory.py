"""The episodic memory against independent computations: brute-force k-NN, hand-built episodes."""

import math

import numpy as np
import pytest
import torch as th

from sb3_ersac.common.memory import EpisodicMemory, Neighbors, neighbor_weights

GAMMA = 0.99


def fill_random(memory: EpisodicMemory, n_writes: int, rng: np.random.Generator, end_prob: float = 0.1):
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
            th.as_tensor(rng.normal(size=(cols, memory.obs_dim)) * 3 + 5, dtype=th.float32),
            th.as_tensor(rng.uniform(-1, 1, size=(cols, memory.action_dim)), dtype=th.float32),
            th.as_tensor(rng.normal(size=cols), dtype=th.float32),
            th.as_tensor(ends),
        )
        labels[row], steps[row] = label, step
        step = step + 1
        for c in np.flatnonzero(ends):
            label[c], step[c] = next_label, 0
            next_label += 1
    return labels.reshape(-1), steps.reshape(-1)


def brute_force_knn(keys, labels, steps, query, k, exclude_label=None, from_step=None):
    dist = np.sqrt(((keys - query) ** 2).sum(1))
    eligible = labels >= 0
    if exclude_label is not None:
        eligible &= ~((labels == exclude_label) & (steps >= from_step))
    order = [i for i in np.argsort(dist, kind="stable") if eligible[i]][:k]
    return order, dist[order]


@pytest.mark.parametrize("key", ["state", "state_action"])
def test_knn_with_exclusions_matches_brute_force_after_ring_wrap(key):
    rng = np.random.default_rng(0)
    memory = EpisodicMemory(capacity=50, n_columns=3, obs_dim=5, action_dim=2, key_dim=4, seed=1)
    labels, steps = fill_random(memory, 180, rng)  # wraps the ring 3.6 times
    obs = memory.observations.reshape(-1, 5).double().numpy()
    act = memory.actions.reshape(-1, 2).double().numpy()
    if key == "state":
        keys = obs @ memory.state_projection.double().numpy()
    else:
        keys = np.concatenate([obs, act], 1) @ memory.state_action_projection.double().numpy()
    assert np.allclose(memory.keys(key).double().numpy(), keys, atol=1e-4)

    slots = th.as_tensor(rng.choice(150, size=64, replace=False))
    episode, step = memory.slot_meta(slots)
    for offset in (0, 1):  # the query's own step, and the successor step (s_{t+1} retrieval)
        result = memory.nearest(memory.keys(key)[slots], key, 3, episode, step + offset)
        for b, slot in enumerate(slots.tolist()):
            expected, expected_dist = brute_force_knn(keys, labels, steps, keys[slot], 3, labels[slot], steps[slot] + offset)
            assert result.index[b].tolist() == expected
            np.testing.assert_allclose(result.distance[b].numpy(), expected_dist, rtol=1e-4, atol=1e-5)
            assert result.valid[b].all()
            if offset == 0:
                assert slot not in result.index[b].tolist()

    # act-time queries: no exclusions at all
    queries = rng.normal(size=(16, 4)) * 3
    result = memory.nearest(th.as_tensor(queries, dtype=th.float32), key, 2)
    for b in range(16):
        expected, expected_dist = brute_force_knn(keys, labels, steps, queries[b], 2)
        assert result.index[b].tolist() == expected
        np.testing.assert_allclose(result.distance[b].numpy(), expected_dist, rtol=1e-4, atol=1e-5)


def test_excluded_neighbours_are_replaced_not_dropped():
    memory = EpisodicMemory(capacity=10, n_columns=1, obs_dim=1, action_dim=1, key_dim=1, seed=0)
    memory.state_projection[:] = 1.0
    for row, (s, end) in enumerate([(0.0, False), (0.1, False), (0.2, False), (5.0, True), (6.0, True)]):
        memory.write(row, th.tensor([[s]]), th.tensor([[0.0]]), th.tensor([0.0]), th.tensor([end]))
    episode, step = memory.slot_meta(th.tensor([1]))  # query at step 1 of the first episode
    result = memory.nearest(memory.keys("state")[[1]], "state", 2, episode, step)
    # slots 1, 2, 3 are the query and its episode's future; slot 0 (earlier) stays eligible
    assert result.index[0].tolist() == [0, 4]
    assert result.valid[0].all()


def test_fewer_eligible_slots_than_k_are_marked_invalid():
    memory = EpisodicMemory(capacity=10, n_columns=1, obs_dim=2, action_dim=1, key_dim=2)
    empty = memory.nearest(th.zeros(3, 2), "state", 2)
    assert not empty.valid.any() and th.isinf(empty.distance).all()
    memory.write(0, th.ones(1, 2), th.zeros(1, 1), th.zeros(1), th.tensor([False]))
    result = memory.nearest(th.zeros(1, 2), "state", 2)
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
            th.tensor([[float(rewards[0])], [float(rewards[1])]]),
            th.tensor([[0.1 * rewards[0]], [0.1 * rewards[1]]]),
            th.tensor(rewards, dtype=th.float32),
            th.tensor(ends),
        )
    return memory


def slot(row, col):
    return row * 2 + col


def neighbors_at(*slots):
    index = th.tensor([list(slots)])
    return Neighbors(index=index, distance=th.zeros_like(index, dtype=th.float32), valid=th.ones_like(index, dtype=th.bool))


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
    traj = memory.trajectories(neighbors_at(*cases), length=3)
    assert traj.mask[0].int().tolist() == list(cases.values())
    # B from row 2: the rewards 3, 4, 5 of column 0, across the wrap
    assert traj.rewards[0, 1].tolist() == [3.0, 4.0, 5.0]
    assert traj.observations[0, 1, :, 0].tolist() == [3.0, 4.0, 5.0]
    np.testing.assert_allclose(traj.actions[0, 1, :, 0].numpy(), [0.3, 0.4, 0.5], rtol=1e-6)
    # masked steps are zeroed
    assert traj.rewards[0, 0].tolist() == [2.0, 0.0, 0.0]


def test_discounted_returns_are_hand_computed_sums():
    memory = hand_built_memory()
    traj = memory.trajectories(neighbors_at(slot(2, 0), slot(1, 0), slot(1, 1), slot(3, 1), slot(2, 1)), length=3)
    returns, valid = memory.discounted_returns(traj, horizon=2)
    expected = [3 + GAMMA * 4, 2, 20 + GAMMA * 30, 40 + GAMMA * 50, 30]
    np.testing.assert_allclose(returns[0].numpy(), expected, rtol=1e-6)
    assert valid.all()
    returns3, _ = memory.discounted_returns(traj, horizon=3)
    assert returns3[0, 0].item() == pytest.approx(3 + GAMMA * 4 + GAMMA**2 * 5)


def test_trajectory_cut_hides_the_query_episode_future():
    memory = hand_built_memory()
    episode, _ = memory.slot_meta(th.tensor([slot(2, 0)]))  # episode B
    traj = memory.trajectories(neighbors_at(slot(2, 0)), 3, cut_episode=episode, cut_from_step=th.tensor([2]))
    assert traj.mask[0, 0].int().tolist() == [1, 1, 0]


def test_episode_returns_written_at_episode_end_including_truncation():
    memory = hand_built_memory()
    ret = memory.episode_return
    assert ret[1, 0].item() == pytest.approx(2.0)  # A, last step
    assert ret[1, 1].item() == pytest.approx(20 + GAMMA * 30)  # C (truncated: partial return)
    assert ret[2, 1].item() == pytest.approx(30.0)
    assert math.isnan(ret[2, 0].item()) and math.isnan(ret[3, 1].item())  # B and D are still open
    values, valid = memory.stored_returns(neighbors_at(slot(1, 1), slot(2, 0)))
    assert valid[0].tolist() == [True, False]
    assert values[0, 0].item() == pytest.approx(20 + GAMMA * 30)


def test_projections_are_seeded_gaussians_with_variance_one_over_m():
    a = EpisodicMemory(10, 1, obs_dim=200, action_dim=50, key_dim=10, seed=3)
    b = EpisodicMemory(10, 1, obs_dim=200, action_dim=50, key_dim=10, seed=3)
    c = EpisodicMemory(10, 1, obs_dim=200, action_dim=50, key_dim=10, seed=4)
    assert th.equal(a.state_projection, b.state_projection)
    assert not th.equal(a.state_projection, c.state_projection)
    assert a.state_action_projection.shape == (250, 10)
    assert a.state_action_projection.var().item() == pytest.approx(0.1, rel=0.1)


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
    w = neighbor_weights(
        th.as_tensor(np.where(valid, dist, np.inf), dtype=th.float32), th.as_tensor(valid), weighting, temperature
    )
    np.testing.assert_allclose(w.numpy(), numpy_weights(dist, valid, weighting, temperature), rtol=1e-5, atol=1e-7)
    assert w[2].sum().item() == 0


def test_default_softmin_temperature_makes_weights_scale_free():
    dist = th.tensor([[0.01, 0.02], [0.015, 0.03]])
    valid = th.ones_like(dist, dtype=th.bool)
    assert th.allclose(neighbor_weights(dist, valid), neighbor_weights(dist * 1000, valid))
    assert neighbor_weights(dist, valid)[0, 0] > 0.55  # not uniform, as an untempered softmin would be


def test_default_softmin_weights_of_a_query_do_not_depend_on_the_batch():
    rng = np.random.default_rng(3)
    dist = th.as_tensor(rng.uniform(0.001, 0.2, size=(4, 2)), dtype=th.float32)
    valid = th.ones_like(dist, dtype=th.bool)
    together = neighbor_weights(dist, valid)
    for b in range(4):
        th.testing.assert_close(neighbor_weights(dist[b : b + 1], valid[b : b + 1])[0], together[b])


def test_unknown_weighting_is_refused():
    with pytest.raises(ValueError, match="neighbor_weighting"):
        neighbor_weights(th.zeros(1, 2), th.ones(1, 2, dtype=th.bool), "gaussian")


@pytest.mark.parametrize("upkeep_block", [1, 5, 256])
@pytest.mark.parametrize("key", ["state", "state_action"])
def test_neighbor_cache_equals_brute_force_through_ring_overwrites(key, upkeep_block):
    rng = np.random.default_rng(5)
    cached = EpisodicMemory(
        60, 3, obs_dim=4, action_dim=2, key_dim=3, seed=2, n_neighbors=3, cached_keys=(key,), upkeep_block=upkeep_block
    )
    brute = EpisodicMemory(60, 3, obs_dim=4, action_dim=2, key_dim=3, seed=2)
    for n_writes in (40, 100, 250):  # before, at and well past the first wrap
        state = rng.bit_generator.state
        fill_random(cached, n_writes, rng, end_prob=0.05)
        rng.bit_generator.state = state
        _labels, _steps = fill_random(brute, n_writes, rng, end_prob=0.05)
        slots = th.arange(cached.n_slots)
        fast = cached.slot_neighbors(slots, key)
        episode, step = brute.slot_meta(slots)
        reference = brute.nearest(brute.keys(key), key, 3, episode, step)
        assert th.equal(fast.index, reference.index)
        assert th.equal(fast.valid, reference.valid)
        assert th.allclose(fast.distance, reference.distance)


def test_successor_neighbors_equal_a_search_from_the_next_step():
    rng = np.random.default_rng(6)
    memory = EpisodicMemory(50, 2, obs_dim=3, action_dim=1, key_dim=3, n_neighbors=2, cached_keys=("state",))
    fill_random(memory, 130, rng, end_prob=0.1)
    slots = th.arange(memory.n_slots)
    n_cols = memory.n_columns
    successor = ((slots // n_cols + 1) % memory.capacity) * n_cols + slots % n_cols
    episode, step = memory.slot_meta(slots)
    # a next state: the successor's state within an episode, a fresh point at episode ends
    next_obs = memory.observations.view(-1, 3)[successor].clone()
    ends = (memory.slot_meta(successor)[0] != episode) | (memory.slot_meta(successor)[1] != step + 1)
    next_obs[ends] = th.as_tensor(rng.normal(size=(int(ends.sum()), 3)) * 3 + 5, dtype=th.float32)
    fast = memory.successor_neighbors(slots, next_obs)
    reference = memory.nearest(memory.state_key(next_obs), "state", 2, episode, step + 1)
    assert ends.any() and (~ends).any()
    assert th.equal(fast.index, reference.index)
    assert th.allclose(fast.distance, reference.distance, atol=1e-6)
    # both lists in one pass (what sampling reads), with writes still pending: the same as two passes
    assert memory._pending.numel()
    own, successors = memory.slot_and_successor_neighbors(slots, next_obs)
    apart = memory.slot_neighbors(slots, "state")
    for together, alone in ((own, apart), (successors, fast)):
        assert th.equal(together.index, alone.index) and th.equal(together.valid, alone.valid)
        assert th.equal(together.distance, alone.distance)


def test_state_dict_round_trip_keeps_retrieval_identical():
    rng = np.random.default_rng(7)
    memory = EpisodicMemory(40, 2, obs_dim=3, action_dim=1, key_dim=4, n_neighbors=2, cached_keys=("state", "state_action"))
    fill_random(memory, 70, rng)
    restored = EpisodicMemory.from_state_dict(memory.state_dict())
    queries = th.as_tensor(rng.normal(size=(10, 4)) * 3, dtype=th.float32)
    for key in ("state", "state_action"):
        a, b = memory.nearest(queries, key, 2), restored.nearest(queries, key, 2)
        assert th.equal(a.index, b.index) and th.equal(a.distance, b.distance)
        slots = th.arange(memory.n_slots)
        assert th.equal(memory.slot_neighbors(slots, key).index, restored.slot_neighbors(slots, key).index)


def test_memory_saved_without_the_bounds_slots_gets_its_lists_searched_on_load():
    rng = np.random.default_rng(7)
    memory = EpisodicMemory(40, 2, obs_dim=3, action_dim=1, key_dim=4, n_neighbors=2, cached_keys=("state", "state_action"))
    fill_random(memory, 70, rng)
    state = memory.state_dict()
    older = {name: value for name, value in state.items() if not name.startswith("cache_bound_slot_")}
    restored = EpisodicMemory.from_state_dict(older)
    slots = th.arange(memory.n_slots)
    for key in ("state", "state_action"):
        # searched afresh: full lists (the kept ones may have lost entries to overwrites), the same neighbours
        assert th.equal(restored.slot_neighbors(slots, key).index, memory.slot_neighbors(slots, key).index)
        bounded = th.isfinite(restored.cache_bound[key][: memory.n_slots])
        assert bounded.any() and (restored.cache_bound_slot[key][: memory.n_slots][bounded] >= 0).all()


def test_deferred_cache_rebuild_equals_incremental_updates():
    rng = np.random.default_rng(8)
    incremental = EpisodicMemory(40, 2, obs_dim=3, action_dim=1, key_dim=3, n_neighbors=2, cached_keys=("state",))
    bulk = EpisodicMemory(40, 2, obs_dim=3, action_dim=1, key_dim=3, n_neighbors=2, cached_keys=("state",))
    state = rng.bit_generator.state
    fill_random(incremental, 90, rng)
    rng.bit_generator.state = state
    with bulk.deferred_cache_updates():
        fill_random(bulk, 90, rng)
    slots = th.arange(bulk.n_slots)
    assert th.equal(incremental.slot_neighbors(slots, "state").index, bulk.slot_neighbors(slots, "state").index)
    fill_random(bulk, 30, rng)  # and incremental updates carry on from the rebuilt cache
    episode, step = bulk.slot_meta(slots)
    reference = bulk.nearest(bulk.keys("state"), "state", 2, episode, step)
    assert th.equal(bulk.slot_neighbors(slots, "state").index, reference.index)
