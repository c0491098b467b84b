"""EMAC: Monte-Carlo returns, Q_mem against brute force, the loss, prioritised sampling, DDPG parity,
learning, save/load and bad input. Real gymnasium envs throughout."""

import json
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from refused_spaces import DictObservation, ImageObservation
from stable_baselines3 import DDPG
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from stable_baselines3.td3.policies import TD3Policy

from sb3_ersac import EMAC
from sb3_ersac.emac import EMACReplayBuffer, emac_critic_loss
from sb3_ersac.emac.buffers import PRIORITY_EPS

GAMMA = 0.99
SMALL = dict(learning_starts=100, batch_size=32, buffer_size=2000, policy_kwargs=dict(net_arch=[32, 32]))


class Recorder(BaseCallback):
    """Keeps what the env returned at every step: rewards, dones and whether the end was a time limit."""

    def __init__(self):
        super().__init__()
        self.rewards, self.dones, self.truncated = [], [], []

    def _on_step(self) -> bool:
        self.rewards.append(np.array(self.locals["rewards"], dtype=np.float64))
        self.dones.append(np.array(self.locals["dones"], dtype=bool))
        self.truncated.append(np.array([info.get("TimeLimit.truncated", False) for info in self.locals["infos"]]))
        return True


def two_column_hopper():
    """Column 0 runs until Hopper falls (terminal); column 1 is cut by a 7-step time limit."""
    env = DummyVecEnv([lambda: gym.make("Hopper-v5"), lambda: gym.make("Hopper-v5", max_episode_steps=7)])
    env.seed(0)
    return env


def collect(n_steps, env=None, **kwargs):
    """EMAC's own add path (``learn`` before ``learning_starts``: random actions, no update)."""
    params = dict(SMALL, learning_starts=10_000, seed=0)
    params.update(kwargs)
    model = EMAC("MlpPolicy", env if env is not None else two_column_hopper(), **params)
    recorder = Recorder()
    model.learn(n_steps, callback=recorder)
    return model, np.stack(recorder.rewards), np.stack(recorder.dones), np.stack(recorder.truncated)


def hand_returns(rewards, dones, gamma=GAMMA):
    """Per column: episode id, step in episode and ``G_t = sum_j gamma^j r_{t+j}`` (NaN while open)."""
    n_rows, n_cols = rewards.shape
    returns = np.full((n_rows, n_cols), np.nan)
    episode = np.zeros((n_rows, n_cols), dtype=np.int64)
    step = np.zeros((n_rows, n_cols), dtype=np.int64)
    for col in range(n_cols):
        start, ep = 0, 0
        for t in range(n_rows):
            episode[t, col], step[t, col] = col * 10_000 + ep, t - start
            if dones[t, col]:
                total = 0.0
                for j in range(t, start - 1, -1):
                    total = rewards[j, col] + gamma * total
                    returns[j, col] = total
                start, ep = t + 1, ep + 1
    return returns, episode, step


@pytest.fixture(scope="module")
def filled():
    model, rewards, dones, truncated = collect(120)
    return model, rewards, dones, truncated


# --------------------------------------------------------------------------- returns
def test_monte_carlo_returns_are_written_at_episode_end_per_column(filled):
    model, rewards, dones, truncated = filled
    memory = model.replay_buffer.memory
    assert (dones[:, 0] & ~truncated[:, 0]).any(), "column 0 should have terminal ends"
    assert truncated[:, 1].sum() >= 5, "column 1 should be cut by its time limit"
    expected, _, _ = hand_returns(rewards, dones)
    stored = memory.episode_return[: len(rewards)].astype(np.float64)
    np.testing.assert_array_equal(np.isnan(stored), np.isnan(expected))  # open episodes: no return yet
    np.testing.assert_allclose(stored, expected, rtol=1e-5, atol=1e-4, equal_nan=True)
    # A truncated 7-step episode holds the partial return of its 7 rewards, nothing rolled forward.
    first_cut = int(np.argmax(truncated[:, 1]))
    assert first_cut == 6
    partial = sum(GAMMA**j * rewards[j, 1] for j in range(7))
    assert stored[0, 1] == pytest.approx(partial, rel=1e-5)


def test_returns_appear_only_when_the_episode_ends():
    model, _rewards, dones, _ = collect(5)  # column 0: Hopper has not fallen yet (5 random steps)
    memory = model.replay_buffer.memory
    assert not dones[:, 0].any()
    assert np.isnan(memory.episode_return[:5, 0]).all()


# --------------------------------------------------------------------------- Q_mem
def brute_force_q_mem(model, rewards, dones, slots, include_self, temperature):
    """NumPy: own slot (distance 0) plus the nearest other slots by P_sa [s; a], excluding the own
    episode from the own step on; softmin over the neighbours that have a return."""
    buffer = model.replay_buffer
    n_rows, n_cols = rewards.shape
    returns, episode, step = (a.reshape(-1) for a in hand_returns(rewards, dones))
    sa = np.concatenate([buffer.observations[:n_rows], buffer.actions[:n_rows]], axis=-1).reshape(n_rows * n_cols, -1)
    keys = sa.astype(np.float64) @ buffer.memory.state_action_projection.astype(np.float64)
    k = buffer.n_neighbors
    index, distance = [], []
    for slot in slots:
        d = np.linalg.norm(keys - keys[slot], axis=1)
        eligible = ~((episode == episode[slot]) & (step >= step[slot]))
        others = np.flatnonzero(eligible)[np.argsort(d[eligible], kind="stable")]
        chosen = ([slot] + list(others[: k - 1])) if include_self else list(others[:k])
        index.append(chosen)
        distance.append([0.0 if j == slot else d[j] for j in chosen])
    index, distance = np.array(index), np.array(distance)
    g = returns[index]
    valid = ~np.isnan(g)
    if temperature == "query":  # per row, the mean of its own valid distances
        temp = np.sum(np.where(valid, distance, 0), 1, keepdims=True) / np.maximum(valid.sum(1, keepdims=True), 1)
        temp = np.where(temp > 0, temp, 1.0)
    else:
        temp = 1 / math.sqrt(4)
    raw = np.where(valid, np.exp(-distance / temp), 0.0)
    weights = raw / np.maximum(raw.sum(1, keepdims=True), 1e-30)
    return (weights * np.nan_to_num(g)).sum(1), valid.any(1), index


@pytest.mark.parametrize("include_self,temperature,n_neighbors", [(True, "emac", 2), (False, "emac", 2), (True, "query", 3)])
def test_q_mem_matches_a_numpy_brute_force(include_self, temperature, n_neighbors):
    model, rewards, dones, _ = collect(120, include_self=include_self, temperature=temperature, n_neighbors=n_neighbors)
    buffer = model.replay_buffer
    slots = np.random.default_rng(0).choice(rewards.size, size=64, replace=False)
    values, valid = buffer.memory_values(slots)
    expected, expected_valid, expected_index = brute_force_q_mem(model, rewards, dones, slots, include_self, temperature)
    np.testing.assert_array_equal(buffer.neighbors(slots).index, expected_index)
    np.testing.assert_array_equal(valid, expected_valid)
    np.testing.assert_allclose(values, expected, rtol=1e-4, atol=1e-4)
    # Rows of the open episodes exist in the batch and some of them still have a memory value from neighbours.
    open_rows = np.isnan(hand_returns(rewards, dones)[0].reshape(-1)[slots])
    assert open_rows.any()


def test_sample_carries_q_mem_of_the_sampled_slots(filled):
    model, _rewards, _dones, _ = filled
    buffer = model.replay_buffer
    np.random.seed(1)
    batch = buffer.sample(16)
    np.random.seed(1)
    rows = np.random.randint(0, buffer.pos, size=16)
    columns = np.random.randint(0, 2, size=16)
    values, valid = buffer.memory_values(rows * 2 + columns)
    assert batch.memory_values.shape == (16, 1) and batch.memory_valid.shape == (16, 1)
    np.testing.assert_allclose(batch.memory_values.squeeze(1).numpy(), values, rtol=1e-6)
    np.testing.assert_array_equal(batch.memory_valid.squeeze(1).numpy(), valid)
    th.testing.assert_close(batch.observations, th.as_tensor(buffer.observations[rows, columns]))


def test_without_any_finished_episode_no_row_has_a_memory_value():
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0)  # 200-step episodes: none ends in 50 steps
    model, _, _, _ = collect(50, env=env, return_priority=0.5)
    buffer = model.replay_buffer
    assert buffer.sample_slots(8) is None  # prioritised sampling falls back to uniform
    batch = buffer.sample(32)
    assert (batch.memory_valid == 0).all() and (batch.memory_values == 0).all()
    q = th.randn(32, 1)
    loss, td_loss, memory_loss = emac_critic_loss(q, th.randn(32, 1), batch.memory_values, batch.memory_valid, 0.3)
    assert memory_loss == 0 and loss == pytest.approx(0.7 * td_loss.item())


# --------------------------------------------------------------------------- loss
def test_loss_mixes_td_and_memory_terms_with_alpha():
    rng = np.random.default_rng(0)
    q, y, g = (rng.normal(size=(50, 1)) for _ in range(3))
    mask = (rng.random((50, 1)) < 0.7).astype(np.float64)
    td = np.mean((q - y) ** 2)
    mem = np.sum(mask * (q - g) ** 2) / mask.sum()
    for alpha in (0.0, 0.1, 0.5, 1.0):
        loss, td_loss, memory_loss = emac_critic_loss(*map(th.as_tensor, (q, y, g, mask)), alpha)
        assert td_loss.item() == pytest.approx(td) and memory_loss.item() == pytest.approx(mem)
        assert loss.item() == pytest.approx((1 - alpha) * td + alpha * mem)


def test_train_logs_the_mixed_loss(filled):
    model, _, _, _ = filled
    model.train(gradient_steps=1, batch_size=64)
    logged = model.logger.name_to_value
    td, mem = logged["emac/td_loss"], logged["emac/memory_loss"]
    assert mem > 0 and 0 < logged["emac/memory_valid"] <= 1
    assert logged["train/critic_loss"] == pytest.approx((1 - model.alpha) * td + model.alpha * mem, rel=1e-5)


def test_alpha_zero_trains_exactly_like_stock_ddpg():
    shared = dict(learning_rate=1e-3, learning_starts=100, batch_size=64, buffer_size=5000, seed=3)
    shared["policy_kwargs"] = dict(net_arch=[64, 64])

    def train_and_snapshot(model):
        # Each model runs alone from its own seeding: they share torch's and numpy's global RNG.
        snapshots = []
        for _ in range(2):  # compared twice: the updates match step by step, not just at the end
            model.learn(150, reset_num_timesteps=False)
            snapshots.append({k: v.clone() for k, v in model.policy.state_dict().items()})
        return snapshots

    noise = NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))
    ddpg_snapshots = train_and_snapshot(DDPG("MlpPolicy", "Pendulum-v1", action_noise=noise, **shared))
    emac_snapshots = train_and_snapshot(EMAC("MlpPolicy", "Pendulum-v1", alpha=0.0, **shared))
    for ddpg_params, emac_params in zip(ddpg_snapshots, emac_snapshots):
        assert ddpg_params.keys() == emac_params.keys()
        for name, value in emac_params.items():
            assert th.equal(value, ddpg_params[name]), name


def test_alpha_changes_the_updates():
    def params(alpha):
        model = EMAC("MlpPolicy", "Pendulum-v1", alpha=alpha, seed=3, **SMALL)
        model.learn(300)
        return model.critic.state_dict()

    a, b = params(0.0), params(0.5)
    assert any(not th.equal(a[name], b[name]) for name in a)


# --------------------------------------------------------------------------- prioritised sampling
def test_prioritised_sampling_draws_in_proportion_to_shifted_returns_to_the_beta():
    beta = 0.5
    model, rewards, dones, _ = collect(80, return_priority=beta)  # 40 rows x 2 columns
    buffer = model.replay_buffer
    returns = hand_returns(rewards, dones)[0].reshape(-1)
    known = ~np.isnan(returns)
    assert known.sum() >= 30 and (~known).any()  # finished episodes and an open one
    expected = np.zeros_like(returns)
    expected[known] = (returns[known] - returns[known].min() + PRIORITY_EPS) ** beta
    expected /= expected.sum()
    np.testing.assert_allclose(buffer.priorities()[: returns.size], expected, rtol=1e-5, atol=1e-12)

    np.random.seed(0)
    n = 200_000
    slots = np.concatenate([buffer.sample_slots(1000) for _ in range(n // 1000)])
    counts = np.bincount(slots, minlength=returns.size)[: returns.size]
    assert counts.sum() == n
    assert counts[~known].sum() == 0  # slots of the running episode are never drawn
    support = expected > 1e-4
    chi2 = np.sum((counts[support] - n * expected[support]) ** 2 / (n * expected[support]))
    dof = support.sum() - 1
    assert chi2 < dof + 5 * math.sqrt(2 * dof), (chi2, dof)  # fixed seed; about 5 sigma above the mean
    # A larger beta moves mass to the high returns: the draws follow the exponent, not just the order.
    top = np.nanargmax(np.where(known, returns, np.nan))
    assert counts[top] / n == pytest.approx(expected[top], rel=0.05)


def test_prioritised_sample_returns_the_drawn_slots():
    model, _, _, _ = collect(60, return_priority=0.5)
    buffer = model.replay_buffer
    np.random.seed(4)
    slots = buffer.sample_slots(32)
    np.random.seed(4)
    batch = buffer.sample(32)
    th.testing.assert_close(batch.observations, th.as_tensor(buffer.observations[slots // 2, slots % 2]))
    values, _ = buffer.memory_values(slots)
    np.testing.assert_allclose(batch.memory_values.squeeze(1).numpy(), values, rtol=1e-6)


def test_prioritised_training_runs_with_two_envs():
    model = EMAC("MlpPolicy", two_column_hopper(), return_priority=0.1, seed=0, **SMALL)
    model.learn(300)
    assert model.replay_buffer.memory.n_slots == 300  # 300 env steps = 150 rows x 2 columns
    assert np.isfinite(model.logger.name_to_value["emac/q_mem"])


# --------------------------------------------------------------------------- SB3 integration
def test_is_an_sb3_ddpg_style_algorithm():
    model = EMAC("MlpPolicy", "Pendulum-v1", **SMALL)
    assert EMAC.policy_aliases["MlpPolicy"] is TD3Policy
    assert model.policy_delay == 1 and model.target_policy_noise == 0 and len(model.critic.q_networks) == 1
    assert isinstance(model.action_noise, NormalActionNoise)
    np.testing.assert_array_equal(model.action_noise._sigma, [0.1])
    assert EMAC("MlpPolicy", "Pendulum-v1", action_noise=None, **SMALL).action_noise is None
    assert model.replay_buffer.memory.key_dim == 4 and model.replay_buffer.memory.cached_keys == ("state_action",)


def test_runs_on_box2d_with_vec_normalize():
    env = VecNormalize(make_vec_env("LunarLanderContinuous-v3", n_envs=2, seed=0), norm_obs=True, norm_reward=True)
    model = EMAC("MlpPolicy", env, seed=0, **SMALL)
    model.learn(400)
    buffer = model.replay_buffer
    np.random.seed(0)
    normalized = buffer.sample(64, env=env)
    np.random.seed(0)
    raw = buffer.sample(64)
    scale = math.sqrt(float(env.ret_rms.var) + env.epsilon)
    th.testing.assert_close(normalized.memory_values, raw.memory_values / scale)
    obs = env.reset()
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (2, 2)


# --------------------------------------------------------------------------- learning
@pytest.mark.slow
def test_emac_learns_inverted_pendulum_within_12000_steps():
    """EMAC, seed 0, defaults with the zoo file's InvertedPendulum-v5 setting (return_priority 0.5),
    reaches a mean evaluation reward of at least 500 within 12 000 steps (10 deterministic episodes;
    a random policy scores under 10).

    Measured on the 2-core development machine (one torch thread, other processes running): seeds 0
    and 1 both 1000.0 +- 0.0, about 245 s each. The study's five EMAC runs on this task (seeds 0-4,
    code 04d29b2, whose training is today's, the zoo settings) all evaluate at 1000 at 12 000 steps.
    Pendulum-v1, the earlier check, does not learn reliably at such budgets: see docs/emac.md.
    """
    model = EMAC("MlpPolicy", "InvertedPendulum-v5", seed=0, return_priority=0.5)
    model.learn(12_000)
    eval_env = Monitor(gym.make("InvertedPendulum-v5"))
    eval_env.reset(seed=100)  # seeded evaluation episodes: the figure is reproducible
    mean_reward, std_reward = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True)
    print(f"EMAC InvertedPendulum-v5 12k steps: {mean_reward:.1f} +- {std_reward:.1f}")
    assert mean_reward >= 500, mean_reward


# --------------------------------------------------------------------------- save/load
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    model = EMAC("MlpPolicy", "Pendulum-v1", seed=0, return_priority=0.5, **dict(SMALL, buffer_size=1000))
    model.learn(500)
    path = tmp_path_factory.mktemp("model") / "emac_pendulum"
    model.save(path)
    return model, path.with_suffix(".zip")


def test_loaded_model_in_a_fresh_process_acts_identically(trained, tmp_path):
    model, path = trained
    env = gym.make("Pendulum-v1")
    env.reset(seed=123)
    obs = np.stack([env.observation_space.sample() for _ in range(20)])
    np.save(tmp_path / "obs.npy", obs)
    expected, _ = model.predict(obs, deterministic=True)
    script = (
        "import json, sys, numpy as np\n"
        "from sb3_ersac import EMAC\n"
        "model = EMAC.load(sys.argv[1])\n"
        "actions, _ = model.predict(np.load(sys.argv[2]), deterministic=True)\n"
        "print(json.dumps({'actions': actions.tolist(), 'alpha': model.alpha, 'noise': type(model.action_noise).__name__}))\n"
    )
    out = subprocess.run([sys.executable, "-c", script, str(path), str(tmp_path / "obs.npy")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    np.testing.assert_array_equal(np.array(result["actions"], dtype=np.float32), expected)
    assert result["alpha"] == model.alpha and result["noise"] == "NormalActionNoise"


def test_replay_buffer_round_trip_keeps_the_memory_and_training_resumes(trained, tmp_path):
    model, path = trained
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = EMAC.load(path, env=gym.make("Pendulum-v1"))
    assert loaded.replay_buffer.memory.n_slots == 0  # the model zip alone carries no memory
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    original, restored = model.replay_buffer, loaded.replay_buffer
    np.testing.assert_array_equal(original.observations, restored.observations)
    for name in ("episode", "step", "episode_return", "rewards", "state_action_projection"):
        np.testing.assert_array_equal(getattr(restored.memory, name), getattr(original.memory, name))
    np.testing.assert_array_equal(restored.memory.keys("state_action"), original.memory.keys("state_action"))
    assert restored.memory.rewards is restored.rewards  # the memory reads the loaded buffer's own arrays
    assert np.array_equal(original.memory.lists["state_action"].index, restored.memory.lists["state_action"].index)
    np.testing.assert_array_equal(original.priorities(), restored.priorities())
    np.random.seed(0)
    before = original.sample(32)
    np.random.seed(0)
    after = restored.sample(32)
    for field in ("observations", "rewards", "memory_values", "memory_valid"):
        assert th.equal(getattr(before, field), getattr(after, field)), field
    # Pendulum-v1 episodes are 200 steps: the one open at save time never gets a return after loading.
    open_at_save = np.isnan(restored.memory.episode_return[:500, 0])
    assert open_at_save.sum() == 100
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.num_timesteps == 700 and restored.memory.n_slots == 700
    assert np.isnan(restored.memory.episode_return[:500, 0][open_at_save]).all()
    assert not np.isnan(restored.memory.episode_return[500:600, 0]).any()  # a new episode ended at step 600


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs,env,message",
    [
        ({}, lambda: gym.make("CartPole-v1"), "needs a Box action space; got Discrete"),
        ({}, lambda: DictObservation(gym.make("Pendulum-v1")), "needs a Box observation space; got Dict"),
        ({}, lambda: ImageObservation(gym.make("Pendulum-v1")), "images are not supported"),
        ({"n_steps": 3}, None, "n_steps=3"),
        ({"optimize_memory_usage": True}, None, "optimize_memory_usage=True"),
        ({"replay_buffer_class": ReplayBuffer}, None, "needs an episodic replay buffer"),
        ({"alpha": 1.5}, None, r"alpha must be a finite number in \[0, 1\]"),
        ({"alpha": -0.1}, None, r"alpha must be a finite number in \[0, 1\]"),
        ({"alpha": float("nan")}, None, "alpha must be a finite number"),
        ({"return_priority": -0.5}, None, "return_priority must be a finite number of at least 0"),
        ({"n_neighbors": 0}, None, "n_neighbors must be an integer of at least 1"),
        ({"key_dim": 0}, None, "key_dim must be an integer of at least 1"),
        ({"key_dim": 2.5}, None, "key_dim must be an integer of at least 1"),
        ({"temperature": 0}, None, "temperature must be one of"),
        ({"action_noise": "ou"}, None, "action_noise must be 'normal'"),
        ({"policy_kwargs": {"n_critics": 2}}, None, "EMAC has one critic"),
        ({"n_neighbors": 500, "buffer_size": 200}, None, "got n_neighbors=500 but buffer_size=200"),
    ],
)
def test_bad_input_gets_one_clear_sentence(kwargs, env, message):
    with pytest.raises(ValueError, match=message):
        EMAC("MlpPolicy", env() if env else "Pendulum-v1", **kwargs)


def test_include_self_that_is_not_a_bool_is_refused():
    with pytest.raises(TypeError, match="include_self must be True or False; got 'no'"):
        EMAC("MlpPolicy", "Pendulum-v1", include_self="no")


def test_loading_another_buffer_type_is_refused(tmp_path):
    ddpg = DDPG("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(net_arch=[8]))
    ddpg.save_replay_buffer(tmp_path / "plain")
    model = EMAC("MlpPolicy", "Pendulum-v1", **SMALL)
    with pytest.raises(ValueError, match="not an EMACReplayBuffer"):
        model.load_replay_buffer(tmp_path / "plain.pkl")


def test_emac_replay_buffer_alone_refuses_bad_spaces():
    with pytest.raises(ValueError, match="needs a Box action space"):
        EMACReplayBuffer(10, gym.spaces.Box(-1, 1, (3,)), gym.spaces.Discrete(2))


def test_a_replay_buffer_saved_with_other_memory_settings_is_refused(tmp_path):
    a = EMAC("MlpPolicy", "Pendulum-v1", **SMALL)
    a.learn(120)
    a.save_replay_buffer(tmp_path / "rb")
    b = EMAC("MlpPolicy", "Pendulum-v1", **{**SMALL, "n_neighbors": 3})
    with pytest.raises(ValueError, match="n_neighbors=2, but this model has n_neighbors=3"):
        b.load_replay_buffer(tmp_path / "rb.pkl")


def test_loading_a_ddpg_zip_gets_one_sentence(tmp_path):
    DDPG("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(net_arch=[8])).save(tmp_path / "ddpg")
    with pytest.raises(ValueError, match="was not saved by EMAC"):
        EMAC.load(tmp_path / "ddpg.zip")
