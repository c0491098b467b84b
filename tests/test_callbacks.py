"""Q-bias and CSV callbacks: the Monte-Carlo returns by hand, zero bias for an exact critic, real short runs."""

import csv
import importlib
import importlib.util

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG, SAC, TD3

from sb3_ersac import EMAC, ERSAC, ERTD3
from sb3_ersac.common.callbacks import (
    CSVLogCallback,
    QBiasCallback,
    discounted_returns_to_go,
    measure_q_bias,
    soft_returns_to_go,
)

GAMMA = 0.9


def test_discounted_returns_by_hand():
    returns = discounted_returns_to_go(np.array([1.0, 2.0, 3.0]), GAMMA)
    # G_2 = 3, G_1 = 2 + 0.9 * 3, G_0 = 1 + 0.9 * 4.7
    np.testing.assert_allclose(returns, [1 + 0.9 * 4.7, 4.7, 3.0])


def test_soft_returns_by_hand():
    rewards, log_probs, alpha = np.array([1.0, 2.0, 3.0]), np.array([-1.0, -2.0, 0.5]), 0.2
    # Q(s_t, a_t) = r_t + gamma * (r_{t+1} - alpha log pi_{t+1}) + gamma^2 * (r_{t+2} - alpha log pi_{t+2}) ...
    g2 = 3.0
    g1 = 2.0 + GAMMA * (3.0 - alpha * 0.5)
    g0 = 1.0 + GAMMA * (2.0 - alpha * -2.0) + GAMMA**2 * (3.0 - alpha * 0.5)
    np.testing.assert_allclose(soft_returns_to_go(rewards, log_probs, alpha, GAMMA), [g0, g1, g2])


class CountdownEnv(gym.Env):
    """Deterministic: reward 1 every step, terminated after ``length`` steps, observation = steps taken / length."""

    def __init__(self, length: int = 7):
        self.length = length
        self.observation_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([self.t / self.length], dtype=np.float32), 1.0, self.t >= self.length, False, {}


class ExactCountdownCritic(th.nn.Module):
    """The true Q of any policy on CountdownEnv: sum_{k < steps left} gamma^k."""

    def __init__(self, length: int, gamma: float):
        super().__init__()
        self.length, self.gamma = length, gamma

    def forward(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        steps_left = th.round(self.length * (1 - observations[:, :1]))
        return ((1 - self.gamma**steps_left) / (1 - self.gamma),)


def test_exact_critic_has_zero_bias():
    env = CountdownEnv(length=7)
    model = DDPG("MlpPolicy", env, gamma=GAMMA, seed=0)
    model.critic = ExactCountdownCritic(7, GAMMA)
    bias = measure_q_bias(model, env, n_states=20, max_steps_per_episode=5, seed=0)
    assert bias.n_episodes == 4 and len(bias.q_values) == 20  # 5 states from each 7-step episode
    np.testing.assert_allclose(bias.q_values, bias.mc_returns, atol=1e-5)
    assert abs(bias.mean) < 1e-5 and bias.reward_factor == 1.0
    np.testing.assert_array_equal(bias.task_returns, bias.mc_returns)
    # and a critic that is off by +2 everywhere is measured as +2
    model.critic = lambda obs, act: (ExactCountdownCritic(7, GAMMA)(obs, act)[0] + 2.0,)
    shifted = measure_q_bias(model, env, n_states=20, max_steps_per_episode=5, seed=0)
    assert shifted.mean == pytest.approx(2.0, abs=1e-5)
    # REDQ's: +2 over the mean |G| of the same states, and no spread since the offset is the same everywhere
    redq_mean, redq_std = shifted.redq_normalized
    assert redq_mean == pytest.approx(2.0 / np.abs(shifted.mc_returns).mean(), rel=1e-5)
    assert redq_std == pytest.approx(0.0, abs=1e-5)


def test_min_episodes_extends_the_measurement():
    env = CountdownEnv(length=7)
    model = DDPG("MlpPolicy", env, gamma=GAMMA, seed=0)
    bias = measure_q_bias(model, env, n_states=20, max_steps_per_episode=5, seed=0, min_episodes=6)
    assert bias.n_episodes == 6 and len(bias.q_values) == 30


def test_reward_scaled_critic_is_measured_in_its_own_units():
    """The control's critic learns c r: its exact Q is c times the task's, and its bias is 0 in its own units."""
    env = CountdownEnv(length=7)
    model = TD3("MlpPolicy", env, gamma=GAMMA, seed=0)
    scale = 1.7
    model.critic = lambda obs, act: (scale * ExactCountdownCritic(7, GAMMA)(obs, act)[0],) * 2
    bias = measure_q_bias(model, env, n_states=14, max_steps_per_episode=7, seed=0, reward_scale=scale)
    task = np.concatenate([discounted_returns_to_go(np.ones(7), GAMMA)] * 2)
    np.testing.assert_allclose(bias.task_returns, task)
    np.testing.assert_allclose(bias.mc_returns, scale * task)
    assert abs(bias.mean) < 1e-5 and abs(bias.task_units_mean) < 1e-5
    assert bias.reward_factor == pytest.approx(scale)
    with pytest.raises(ValueError, match="reward_scale must be a positive finite number"):
        measure_q_bias(model, env, reward_scale=0.0)


def test_ersac_return_is_that_of_its_expanded_reward():
    """ERSAC's critic learns r^e = r + eta r^p: the measured return is that of r^e, r^p retrieved for the visited
    pairs from the memory as it stands. On CountdownEnv (reward 1 every step) with reward_key "state" and K=1, the
    nearest stored state of s_t = t/7 is step t of a stored episode (distance 0), whose 2-step return is 1 + gamma,
    or 1 at the last step, where the trajectory ends with the episode."""
    env = CountdownEnv(length=7)
    eta = 0.5
    model = ERSAC("MlpPolicy", env, gamma=GAMMA, eta=eta, n_neighbors=1, reward_key="state", ent_coef=0.0,
                  learning_starts=10_000, buffer_size=1000, seed=0)  # fmt: skip
    model.learn(70)  # ten stored episodes, no gradient step
    bias = measure_q_bias(model, env, n_states=14, max_steps_per_episode=7, seed=0)
    assert bias.n_episodes == 2
    past_reward = np.array([1 + GAMMA] * 6 + [1.0])
    expanded = 1.0 + eta * past_reward
    np.testing.assert_allclose(bias.mc_returns, np.tile(discounted_returns_to_go(expanded, GAMMA), 2), rtol=1e-6)
    np.testing.assert_allclose(bias.task_returns, np.tile(discounted_returns_to_go(np.ones(7), GAMMA), 2), rtol=1e-6)
    assert bias.reward_factor == pytest.approx(expanded.mean(), rel=1e-6)


def test_measuring_leaves_training_as_it_was():
    """The policy's sampling during a measurement draws from a fork of torch's random state."""

    def trained(callback):
        model = SAC("MlpPolicy", "Pendulum-v1", learning_starts=50, buffer_size=2000, seed=0)
        model.learn(200, callback=callback)
        return th.nn.utils.parameters_to_vector(model.policy.parameters())

    measured = trained(QBiasCallback(eval_freq=100, n_states=50, min_episodes=1))
    assert th.equal(trained(None), measured)


def test_twin_critics_use_the_minimum():
    env = CountdownEnv(length=4)
    model = TD3("MlpPolicy", env, gamma=GAMMA, seed=0)
    exact = ExactCountdownCritic(4, GAMMA)
    model.critic = lambda obs, act: (exact(obs, act)[0] + 3.0, exact(obs, act)[0] - 1.0)
    assert measure_q_bias(model, env, n_states=8, seed=0).mean == pytest.approx(-1.0, abs=1e-5)


CONTRIB = [] if importlib.util.find_spec("sb3_contrib") is None else ["TQC", "CrossQ", "ERTQC", "ERCrossQ"]


@pytest.mark.parametrize("algo", [SAC, TD3, ERSAC, EMAC, ERTD3, *CONTRIB])
def test_callback_logs_bias_to_the_csv(tmp_path, algo):
    if isinstance(algo, str):  # sb3-contrib's, and their episodic versions
        algo = getattr(importlib.import_module("sb3_ersac" if algo.startswith("ER") else "sb3_contrib"), algo)
    kwargs = {"n_neighbors": 2} if algo is ERSAC else {}
    model = algo("MlpPolicy", "Pendulum-v1", learning_starts=50, buffer_size=2000, seed=0, **kwargs)
    measuring = QBiasCallback(eval_freq=150, n_states=200, min_episodes=2)
    model.learn(300, callback=[CSVLogCallback(str(tmp_path)), measuring])
    with open(tmp_path / "progress.csv", newline="") as file:
        rows = [row for row in csv.DictReader(file) if row.get("bias/mean")]
    assert [int(row["time/total_timesteps"]) for row in rows] == [150, 300]
    for row in rows:
        q, mc, bias = float(row["bias/q_mean"]), float(row["bias/mc_return_mean"]), float(row["bias/mean"])
        assert bias == pytest.approx(q - mc, rel=1e-6, abs=1e-6)
        assert int(row["bias/n_states"]) == 400 and int(row["bias/n_episodes"]) == 2  # Pendulum: 200-step episodes
        factor, task = float(row["bias/reward_factor"]), float(row["bias/task_return_mean"])
        assert float(row["bias/task_units_mean"]) == pytest.approx(q / factor - task, rel=1e-5, abs=1e-5)
        assert factor > 1.0 if hasattr(algo, "log_prefix") else factor == 1.0  # the episodic ones learn r^e
        assert -200 * 16.3 <= mc <= 0 if algo in (TD3, EMAC) else np.isfinite(mc)


@pytest.mark.skipif(not CONTRIB, reason="sb3-contrib is not installed")
def test_measuring_crossq_leaves_its_batch_renormalisation_as_it_was():
    """Measured in evaluation mode: the running statistics are read, not updated, and the mode is restored."""
    from sb3_contrib import CrossQ

    model = CrossQ("MlpPolicy", "Pendulum-v1", learning_starts=50, buffer_size=500, seed=0)
    model.learn(100)
    model.policy.set_training_mode(True)
    before = {name: value.clone() for name, value in model.policy.state_dict().items()}
    measure_q_bias(model, gym.make("Pendulum-v1"), n_states=50, seed=0)
    assert model.policy.training
    for name, value in model.policy.state_dict().items():
        assert th.equal(value, before[name]), name


def test_callback_refuses_bad_input():
    with pytest.raises(ValueError, match="positive integers"):
        QBiasCallback(eval_freq=0)
    with pytest.raises(ValueError, match="must not exceed max_episodes"):
        QBiasCallback(min_episodes=20, max_episodes=10)
    with pytest.raises(ValueError, match="reward_scale must be a positive finite number"):
        QBiasCallback(reward_scale=float("nan"))
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    normalized = SAC("MlpPolicy", VecNormalize(make_vec_env("Pendulum-v1")), learning_starts=10, buffer_size=100)
    with pytest.raises(ValueError, match="without VecNormalize"):
        normalized.learn(20, callback=QBiasCallback(eval_freq=10))
    from stable_baselines3 import PPO

    with pytest.raises(ValueError, match="SAC- and TD3-family"):
        measure_q_bias(PPO("MlpPolicy", "Pendulum-v1"), gym.make("Pendulum-v1"))
