"""EpisodicReplayBuffer: what SAC receives, checked against a NumPy re-computation."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_ersac import EpisodicReplayBuffer
from sb3_ersac.common.past_block import PastBlockLayout

GAMMA, ETA, K, D = 0.99, 0.5, 2, 2


def fill_from_env(buffer: EpisodicReplayBuffer, n_steps: int, seed: int = 0):
    """Random-action rollouts of a real vectorised env; returns the test's own episode labels."""
    env = make_vec_env("Pendulum-v1", n_envs=buffer.n_envs, seed=seed)
    env.action_space.seed(seed)
    labels = np.full((buffer.buffer_size, buffer.n_envs), -1)
    steps = np.zeros_like(labels)
    label, step, next_label = np.arange(buffer.n_envs), np.zeros(buffer.n_envs, dtype=int), buffer.n_envs
    obs = env.reset()
    for _ in range(n_steps):
        actions = np.stack([env.action_space.sample() for _ in range(buffer.n_envs)])
        next_obs, rewards, dones, infos = env.step(actions)
        real_next = next_obs.copy()
        for i, done in enumerate(dones):
            if done:
                real_next[i] = infos[i]["terminal_observation"]
        labels[buffer.pos], steps[buffer.pos] = label, step
        buffer.add(obs, real_next, actions, rewards, dones, infos)
        step = step + 1
        for i in np.flatnonzero(dones):
            label[i], step[i] = next_label, 0
            next_label += 1
        obs = next_obs
    return labels.reshape(-1), steps.reshape(-1)


def reference_neighbors(keys, labels, steps, query, exclude_label, from_step):
    dist = np.sqrt(((keys - query) ** 2).sum(1))
    eligible = (labels >= 0) & ~((labels == exclude_label) & (steps >= from_step))
    order = [i for i in np.argsort(dist, kind="stable") if eligible[i]][:K]
    return order, dist[order]


def reference_trajectory(slot, labels, steps, n_cols, capacity, length, cut_label, cut_step):
    """Slots of the neighbour's own episode from it on, stopping at its end and at the cut."""
    row, col = divmod(slot, n_cols)
    out = []
    for j in range(length):
        s = ((row + j) % capacity) * n_cols + col
        if labels[s] != labels[slot] or steps[s] != steps[slot] + j:
            break
        if labels[s] == cut_label and steps[s] >= cut_step:
            break
        out.append(s)
    return out


@pytest.fixture(scope="module")
def filled():
    env = gym.make("Pendulum-v1")
    buffer = EpisodicReplayBuffer(
        1000, env.observation_space, env.action_space, device="cpu", n_envs=2, eta=ETA, gamma=GAMMA, seed=0
    )
    # SB3 keeps 1000 // 2 = 500 rows per column; 650 rows per column: the ring wraps, 3 episodes per column
    labels, steps = fill_from_env(buffer, 650)
    return buffer, labels, steps


def draw_batch(buffer, batch_size, seed):
    np.random.seed(seed)
    samples = buffer.sample(batch_size)
    np.random.seed(seed)  # the same draws the buffer made: rows, then env columns
    rows = np.random.randint(0, buffer.buffer_size, size=batch_size)
    cols = np.random.randint(0, buffer.n_envs, size=batch_size)
    return samples, rows, cols


def test_sampled_rewards_are_r_plus_eta_times_past_reward(filled):
    buffer, labels, steps = filled
    samples, rows, cols = draw_batch(buffer, 64, seed=1)
    obs = buffer.observations.reshape(-1, 3).astype(np.float64)
    act = buffer.actions.reshape(-1, 1).astype(np.float64)
    rew = buffer.rewards.reshape(-1).astype(np.float64)
    sa_keys = np.concatenate([obs, act], 1) @ buffer.memory.state_action_projection.astype(np.float64)

    past_returns, distances = [], []
    for row, col in zip(rows, cols):
        q = row * 2 + col
        nbrs, dist = reference_neighbors(sa_keys, labels, steps, sa_keys[q], labels[q], steps[q])
        returns = []
        for n in nbrs:
            traj = reference_trajectory(n, labels, steps, 2, 500, D, labels[q], steps[q])
            returns.append(sum(GAMMA**j * rew[s] for j, s in enumerate(traj)))
        past_returns.append(returns)
        distances.append(dist)
    distances = np.array(distances)
    temperature = distances.mean(1, keepdims=True)  # per query; every query has K valid neighbours here
    weights = np.exp(-distances / temperature)
    weights /= weights.sum(1, keepdims=True)
    past_reward = (weights * np.array(past_returns)).sum(1)

    expected = buffer.rewards[rows, cols] + ETA * past_reward
    np.testing.assert_allclose(samples.rewards.numpy().ravel(), expected, rtol=1e-4, atol=1e-4)
    assert samples.rewards.shape == (64, 1)


def test_expanded_observation_layout(filled):
    buffer, labels, steps = filled
    samples, rows, cols = draw_batch(buffer, 32, seed=2)
    layout = PastBlockLayout(3, 1, K, D)
    assert samples.observations.shape == (32, 3 + layout.size)
    assert samples.next_observations.shape == (32, 3 + layout.size)
    state, past_steps, mask, weights = layout.unpack(samples.observations)
    next_state, next_steps, _next_mask, _ = layout.unpack(samples.next_observations)
    np.testing.assert_array_equal(state.numpy(), buffer.observations[rows, cols])
    np.testing.assert_array_equal(next_state.numpy(), buffer.next_observations[rows, cols])

    obs = buffer.observations.reshape(-1, 3).astype(np.float64)
    act = buffer.actions.reshape(-1, 1)
    s_keys = obs @ buffer.memory.state_projection.astype(np.float64)
    for b, (row, col) in enumerate(zip(rows, cols)):
        q = row * 2 + col
        # s^p(s_t): state-key neighbours without the slot itself and its episode's future
        nbrs, _ = reference_neighbors(s_keys, labels, steps, s_keys[q], labels[q], steps[q])
        for k, n in enumerate(nbrs):
            traj = reference_trajectory(n, labels, steps, 2, 500, D, labels[q], steps[q])
            assert mask[b, k].int().tolist() == [1] * len(traj) + [0] * (D - len(traj))
            for j, s in enumerate(traj):
                np.testing.assert_allclose(past_steps[b, k, j].numpy(), np.r_[obs[s], act[s]], rtol=1e-6)
        assert weights[b].sum().item() == pytest.approx(1.0, abs=1e-5)
        # s^p(s_{t+1}): exclusions start at step t+1, so the slot itself is eligible
        next_key = buffer.next_observations[row, col].astype(np.float64) @ buffer.memory.state_projection.astype(np.float64)
        nbrs, _ = reference_neighbors(s_keys, labels, steps, next_key, labels[q], steps[q] + 1)
        for k, n in enumerate(nbrs):
            np.testing.assert_allclose(next_steps[b, k, 0, :3].numpy(), obs[n], rtol=1e-6)


def test_act_time_expansion_uses_the_whole_memory(filled):
    buffer, _, _ = filled
    env_obs = buffer.observations[10]  # (n_envs, 3)
    expanded = buffer.expand_observations(env_obs)
    layout = buffer.layout
    state, steps_, mask, _weights = layout.unpack(th.as_tensor(expanded))
    np.testing.assert_array_equal(state.numpy(), env_obs)
    # with no exclusion, the nearest stored state of a stored observation is itself
    np.testing.assert_allclose(steps_[:, 0, 0, :3].numpy(), env_obs, rtol=1e-6)
    assert mask[:, :, 0].all()


def test_eta_zero_without_past_state_returns_stock_samples(filled):
    _buffer, _, _ = filled
    env = gym.make("Pendulum-v1")
    plain = EpisodicReplayBuffer(
        1000, env.observation_space, env.action_space, device="cpu", n_envs=2, eta=0.0, use_past_state=False
    )
    fill_from_env(plain, 50)
    np.random.seed(3)
    samples = plain.sample(16)
    np.random.seed(3)
    rows, cols = np.random.randint(0, 50, size=16), np.random.randint(0, 2, size=16)
    np.testing.assert_array_equal(samples.rewards.numpy().ravel(), plain.rewards[rows, cols])
    assert samples.observations.shape == (16, 3)


def test_retrieval_statistics_are_reported(filled):
    buffer, _, _ = filled
    buffer.pop_retrieval_stats()
    buffer.sample(32)
    stats = buffer.pop_retrieval_stats()
    assert set(stats) == {"neighbor_distance", "valid_neighbors", "past_reward", "reward_scale", "retrieval_time_ms"}
    assert stats["valid_neighbors"] == 1.0 and stats["neighbor_distance"] > 0
    assert buffer.pop_retrieval_stats() == {}


def test_neighbor_cache_gives_the_same_batches_as_brute_force(filled):
    buffer, _, _ = filled
    env = gym.make("Pendulum-v1")
    brute = EpisodicReplayBuffer(
        1000, env.observation_space, env.action_space, device="cpu", n_envs=2, eta=ETA, seed=0, use_neighbor_cache=False
    )
    fill_from_env(brute, 650)
    assert brute.memory.cached_keys == () and buffer.memory.cached_keys == ("state", "state_action")
    for seed in range(3):
        np.random.seed(seed)
        fast_batch = buffer.sample(128)
        np.random.seed(seed)
        brute_batch = brute.sample(128)
        for name, fast, slow in zip(fast_batch._fields, fast_batch, brute_batch):
            if fast is not None:
                assert th.equal(fast, slow), name


def test_terminal_next_states_get_an_all_masked_block_and_truncated_ones_are_searched():
    env = gym.make("Hopper-v5")
    buffer = EpisodicReplayBuffer(3000, env.observation_space, env.action_space, device="cpu", eta=ETA, seed=0)
    vec_env = make_vec_env("Hopper-v5", n_envs=1, seed=0)
    obs = vec_env.reset()
    for _ in range(600):  # random Hopper falls after a few dozen steps: many terminal transitions
        action = np.array([vec_env.action_space.sample()])
        next_obs, reward, done, infos = vec_env.step(action)
        real_next = infos[0]["terminal_observation"][None] if done[0] else next_obs
        buffer.add(obs, real_next, action, reward, done, infos)
        obs = next_obs
    np.random.seed(0)
    samples = buffer.sample(512)
    _, _, next_mask, next_weights = buffer.layout.unpack(samples.next_observations)
    terminal = samples.dones.squeeze(1) == 1
    assert terminal.any() and (~terminal).any()
    assert not next_mask[terminal].any() and next_weights[terminal].sum() == 0
    assert next_mask[~terminal][:, :, 0].all()  # every non-terminal next state has K neighbours
