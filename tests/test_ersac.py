"""ERSAC as an SB3 algorithm: reduction to SAC, real envs, VecNormalize, bad input."""

import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from refused_spaces import DictObservation, ImageObservation
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.vec_env import VecNormalize

from sb3_ersac import ERSAC
from sb3_ersac.ersac.policies import ERSACPolicy, PastStateExtractor

SMALL = dict(learning_starts=100, batch_size=32, buffer_size=2000, policy_kwargs=dict(net_arch=[32, 32]))


def test_eta_zero_without_past_state_trains_exactly_like_sac():
    shared = dict(learning_rate=1e-3, learning_starts=100, batch_size=64, buffer_size=5000, ent_coef="auto_0.1", seed=3)

    def train_and_snapshot(model):
        # Each model runs alone from its own seeding: they share torch's and numpy's global RNG.
        snapshots = []
        for _ in range(2):  # compared twice: the updates match step by step, not just at the end
            model.learn(150, reset_num_timesteps=False)
            snapshots.append(({k: v.clone() for k, v in model.policy.state_dict().items()}, model.log_ent_coef.clone()))
        return snapshots

    sac_snapshots = train_and_snapshot(SAC("MlpPolicy", "Pendulum-v1", **shared))
    ersac_snapshots = train_and_snapshot(ERSAC("MlpPolicy", "Pendulum-v1", eta=0.0, use_past_state=False, **shared))
    for (sac_params, sac_ent), (ersac_params, ersac_ent) in zip(sac_snapshots, ersac_snapshots):
        assert sac_params.keys() == ersac_params.keys()
        for name, value in ersac_params.items():
            assert th.equal(value, sac_params[name]), name
        assert th.equal(sac_ent, ersac_ent)


def test_policy_sees_expanded_space_but_model_keeps_env_space():
    model = ERSAC("MlpPolicy", "Pendulum-v1", **SMALL)
    layout = model.replay_buffer.layout
    assert model.observation_space == gym.make("Pendulum-v1").observation_space
    assert model.policy.observation_space.shape == (3 + layout.size,)
    extractors = [model.actor.features_extractor, model.critic.features_extractor, model.critic_target.features_extractor]
    assert all(isinstance(e, PastStateExtractor) for e in extractors)
    assert len({id(e) for e in extractors}) == 3  # actor, critic and target each own one


def test_learns_with_two_envs_and_logs_retrieval_statistics():
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = ERSAC("MlpPolicy", env, seed=0, **SMALL)
    model.learn(300, progress_bar=True)
    model.train(gradient_steps=2, batch_size=32)
    logged = model.logger.name_to_value
    for key in ("ersac/past_reward", "ersac/neighbor_distance", "ersac/valid_neighbors", "ersac/retrieval_time_ms"):
        assert key in logged and np.isfinite(logged[key]), key
    actions, _ = model.predict(env.reset(), deterministic=True)
    assert actions.shape == (2, 1)


@pytest.mark.parametrize("env_id", ["Hopper-v5", "LunarLanderContinuous-v3"])
def test_runs_on_mujoco_and_box2d(env_id):
    model = ERSAC("MlpPolicy", env_id, seed=0, **SMALL)
    model.learn(250)
    assert model.replay_buffer.memory.n_slots == 250
    obs, _ = gym.make(env_id).reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert model.action_space.contains(action)


def test_vec_normalize_reward_normalisation_reaches_the_past_rewards():
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0), norm_obs=False, norm_reward=True)
    model = ERSAC("MlpPolicy", env, seed=0, **SMALL)
    model.learn(300)
    buffer = model.replay_buffer
    np.random.seed(0)
    normalized = buffer.sample(64, env=env)
    np.random.seed(0)
    raw = buffer.sample(64)
    # Pendulum rewards are in [-16, 0]; normalised ones are on the return's scale, so r^e shrinks too
    assert normalized.rewards.abs().mean() < 0.5 * raw.rewards.abs().mean()


def test_vec_normalize_observation_normalisation_is_refused():
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1), norm_obs=True)
    with pytest.raises(ValueError, match="norm_obs=True"):
        ERSAC("MlpPolicy", env)
    model = ERSAC("MlpPolicy", "Pendulum-v1", **SMALL)
    with pytest.raises(ValueError, match="norm_obs=True"):
        model.set_env(env)


def test_predict_with_an_empty_memory_warns_once():
    model = ERSAC("MlpPolicy", "Pendulum-v1", **SMALL)
    obs, _ = gym.make("Pendulum-v1").reset(seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.predict(obs)
        model.predict(obs)
    assert sum("memory is empty" in str(w.message) for w in caught) == 1


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA GPU")
def test_networks_run_on_cuda_and_the_memory_beside_the_buffer():
    model = ERSAC("MlpPolicy", "Pendulum-v1", device="cuda", **SMALL)
    model.learn(200)
    assert isinstance(model.replay_buffer.memory.keys("state"), np.ndarray)  # the search stays on the CPU
    assert model.replay_buffer.sample(8).observations.device.type == "cuda"


@pytest.mark.parametrize(
    "kwargs,env,message",
    [
        ({}, lambda: gym.make("CartPole-v1"), "needs a Box action space; got Discrete"),
        ({}, lambda: DictObservation(gym.make("Pendulum-v1")), "needs a Box observation space; got Dict"),
        ({}, lambda: ImageObservation(gym.make("Pendulum-v1")), "images are not supported"),
        ({"n_steps": 3}, None, "n_steps=3"),
        ({"optimize_memory_usage": True}, None, "optimize_memory_usage=True"),
        ({"replay_buffer_class": ReplayBuffer}, None, "needs an episodic replay buffer"),
        ({"eta": float("nan")}, None, "eta must be a finite number"),
        ({"eta": "big"}, None, "eta must be a finite number"),
        ({"n_neighbors": 0}, None, "n_neighbors must be an integer of at least 1"),
        ({"key_dim": 0}, None, "key_dim must be an integer of at least 1"),
        ({"trajectory_length": 0}, None, "trajectory_length must be an integer of at least 1"),
        ({"return_horizon": 0}, None, "return_horizon must be an integer"),
        ({"neighbor_weighting": "gaussian"}, None, "neighbor_weighting must be one of"),
        ({"reward_key": "action"}, None, "reward_key must be one of"),
        ({"past_features_dim": 0}, None, "past_features_dim must be an integer of at least 1"),
        ({"past_features_dim": -4}, None, "past_features_dim must be an integer of at least 1"),
        ({"n_neighbors": 500, "buffer_size": 200}, None, "got n_neighbors=500 but buffer_size=200"),
    ],
)
def test_bad_input_gets_one_clear_sentence(kwargs, env, message):
    with pytest.raises(ValueError, match=message):
        ERSAC("MlpPolicy", env() if env else "Pendulum-v1", **kwargs)


@pytest.mark.parametrize("value", ["no", "False", 0, None])
def test_a_switch_that_is_not_a_bool_is_refused(value):
    """Defect: use_past_state="no" was read as True."""
    with pytest.raises(TypeError, match=f"use_past_state must be True or False; got {value!r}"):
        ERSAC("MlpPolicy", "Pendulum-v1", use_past_state=value)


def test_training_with_the_neighbor_cache_equals_training_with_brute_force():
    def train(use_cache):
        model = ERSAC("MlpPolicy", "Pendulum-v1", seed=1, replay_buffer_kwargs={"use_neighbor_cache": use_cache}, **SMALL)
        model.learn(400)
        return model.policy.state_dict()

    fast, brute = train(True), train(False)
    for name, value in fast.items():
        assert th.equal(value, brute[name]), name


def test_predict_accepts_the_shapes_sac_accepts_and_refuses_the_others_with_sb3s_message():
    model = ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=200, learning_starts=10, seed=0)
    model.learn(20)
    assert model.predict(np.zeros(3, np.float32))[0].shape == (1,)
    assert model.predict(np.zeros((1, 3), np.float32))[0].shape == (1, 1)
    assert model.predict(np.zeros((4, 3), np.float32))[0].shape == (4, 1)
    for wrong in (np.zeros(6, np.float32), np.zeros((1, 6), np.float32), np.zeros((3, 1), np.float32), np.zeros(4)):
        with pytest.raises(ValueError, match="Unexpected observation shape"):
            model.predict(wrong)


def test_negative_eta_warns_and_tensorboard_runs_are_named_ersac(tmp_path):
    with pytest.warns(UserWarning, match="eta=-0.5"):
        ERSAC("MlpPolicy", "Pendulum-v1", eta=-0.5, buffer_size=100)
    model = ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=200, learning_starts=10, tensorboard_log=str(tmp_path), seed=0)
    model.learn(20)
    assert [p.name for p in tmp_path.iterdir()] == ["ERSAC_1"]


def test_a_features_extractor_of_the_users_encodes_the_env_observation_beside_the_past_state_encoder():
    class Doubled(BaseFeaturesExtractor):
        def __init__(self, observation_space, scale: float = 2.0):
            super().__init__(observation_space, features_dim=2 * observation_space.shape[0])
            self.scale = scale
            self.built_on = observation_space

        def forward(self, observations):
            return th.cat([observations, self.scale * observations], dim=1)

    policy_kwargs = dict(features_extractor_class=Doubled, features_extractor_kwargs=dict(scale=3.0), net_arch=[8])
    model = ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=200, learning_starts=50, policy_kwargs=policy_kwargs, seed=0)
    model.learn(60)
    extractor = model.actor.features_extractor
    assert isinstance(extractor, PastStateExtractor) and isinstance(extractor.observation_extractor, Doubled)
    assert extractor.features_dim == 6 + model.past_features_dim
    assert extractor.observation_extractor.built_on == gym.make("Pendulum-v1").observation_space
    expanded = th.as_tensor(model.expand_observation(np.array([[0.5, -0.5, 1.0]], np.float32)))
    state = expanded[:, :3]
    features = extractor(expanded)
    assert th.equal(features[:, :6], th.cat([state, 3.0 * state], dim=1))
    assert th.equal(features[:, 6:], extractor.past_encoder(expanded))
    with pytest.raises(ValueError, match="pass a subclass of SB3's BaseFeaturesExtractor"):
        ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(features_extractor_class="mlp"))
    model = ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=100, use_past_state=False,
                  policy_kwargs=dict(features_extractor_class=FlattenExtractor))  # fmt: skip
    assert isinstance(model.policy.actor.features_extractor, FlattenExtractor)


class NaNAfter(gym.ObservationWrapper):
    """Pendulum whose observations turn NaN from the ``start``-th step on."""

    def __init__(self, env: gym.Env, start: int) -> None:
        super().__init__(env)
        self.start, self.steps = start, 0

    def observation(self, observation):
        self.steps += 1
        return observation * np.nan if self.steps > self.start else observation


@pytest.mark.parametrize("use_past_state", [True, False])
def test_a_nan_observation_to_act_on_is_refused_naming_vec_check_nan(use_past_state):
    """Defect: a NaN observation failed deep inside torch.distributions.Normal (and would poison the memory's keys)."""
    settings = {**SMALL, "learning_starts": 20}
    model = ERSAC("MlpPolicy", NaNAfter(gym.make("Pendulum-v1"), 30), use_past_state=use_past_state, **settings)
    with pytest.raises(ValueError, match=r"ERSAC got an observation with NaN or inf values to act on.*VecCheckNan"):
        model.predict(np.array([np.inf, 0.0, 0.0], dtype=np.float32))
    model.predict(np.zeros((2, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="EpisodicReplayBuffer got an observation with NaN or inf values to store"):
        model.learn(60)  # NaN from step 30: refused when stored, before anything samples or acts on it


def test_policy_predict_with_an_env_observation_names_the_two_ways_to_act(tmp_path):
    model = ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=200, learning_starts=10, seed=0)
    model.learn(50)
    observations = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    expected, _ = model.predict(observations, deterministic=True)
    expanded = model.expand_observation(observations)
    # a policy saved alone acts on the expanded observations a model with the memory makes, and only on those
    model.policy.save(tmp_path / "policy")
    for policy in (model.policy, ERSACPolicy.load(tmp_path / "policy")):
        for wrong in (observations, observations[0]):
            with pytest.raises(
                ValueError, match=re.escape("model.predict(obs), or model.policy.predict(model.expand_observation(obs))")
            ):
                policy.predict(wrong)
        actions, _ = policy.predict(expanded, deterministic=True)
        np.testing.assert_array_equal(actions, expected)
