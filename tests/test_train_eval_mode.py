"""SB3's tests/test_train_eval_mode.py for SAC and TD3, with ERSAC and ERTD3: a features extractor of the user's,
with BatchNorm and Dropout, encodes the env observation beside the past-state encoder, trains, and switches
between train and eval mode as under SB3."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_ersac import ERSAC, ERTD3
from sb3_ersac.common.past_block import PastStateExtractor


class FlattenBatchNormDropoutExtractor(BaseFeaturesExtractor):
    """SB3's test extractor: flatten, batch normalisation, dropout."""

    def __init__(self, observation_space: gym.Space):
        super().__init__(observation_space, get_flattened_obs_dim(observation_space))
        self.flatten = nn.Flatten()
        self.batch_norm = nn.BatchNorm1d(self._features_dim)
        self.dropout = nn.Dropout(0.5)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.dropout(self.batch_norm(self.flatten(observations)))


def batch_norm_stats(model, names: tuple[str, ...]) -> list[th.Tensor]:
    """Bias and running mean of the user's BatchNorm in each named network (SB3's clone helpers)."""
    stats = []
    for name in names:
        extractor = getattr(model, name).features_extractor
        assert isinstance(extractor, PastStateExtractor)
        batch_norm = extractor.observation_extractor.batch_norm
        stats += [batch_norm.bias.clone(), batch_norm.running_mean.clone()]
    return stats


SAC_NETWORKS = ("actor", "critic", "critic_target")
TD3_NETWORKS = ("actor", "critic", "actor_target", "critic_target")


def policy_kwargs() -> dict:
    # a fresh dict each time: SB3 writes into the policy_kwargs it is given (use_sde for SAC)
    return dict(net_arch=[16, 16], features_extractor_class=FlattenBatchNormDropoutExtractor)


def test_ersac_train_with_batch_norm():
    model = ERSAC(
        "MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs(), learning_starts=0, tau=0, seed=1, buffer_size=1000
    )
    (
        actor_bias_before, actor_running_mean_before, critic_bias_before, critic_running_mean_before,
        critic_target_bias_before, critic_target_running_mean_before,
    ) = batch_norm_stats(model, SAC_NETWORKS)  # fmt: skip
    model.learn(total_timesteps=200)
    (
        actor_bias_after, actor_running_mean_after, critic_bias_after, critic_running_mean_after,
        critic_target_bias_after, critic_target_running_mean_after,
    ) = batch_norm_stats(model, SAC_NETWORKS)  # fmt: skip

    assert ~th.isclose(actor_bias_before, actor_bias_after).all()
    assert ~th.isclose(actor_running_mean_before, actor_running_mean_after).all()
    assert ~th.isclose(critic_bias_before, critic_bias_after).all()
    # Running stat should be copied even when tau=0
    assert th.isclose(critic_running_mean_before, critic_target_running_mean_before).all()
    assert th.isclose(critic_target_bias_before, critic_target_bias_after).all()
    assert th.isclose(critic_running_mean_after, critic_target_running_mean_after).all()


def test_ertd3_train_with_batch_norm():
    model = ERTD3(
        "MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs(), learning_starts=0, tau=0, seed=1, buffer_size=1000
    )
    (
        actor_bias_before, actor_running_mean_before, critic_bias_before, critic_running_mean_before,
        actor_target_bias_before, _, critic_target_bias_before, _,
    ) = batch_norm_stats(model, TD3_NETWORKS)  # fmt: skip
    model.learn(total_timesteps=200)
    (
        actor_bias_after, actor_running_mean_after, critic_bias_after, critic_running_mean_after,
        actor_target_bias_after, actor_target_running_mean_after, critic_target_bias_after,
        critic_target_running_mean_after,
    ) = batch_norm_stats(model, TD3_NETWORKS)  # fmt: skip

    assert ~th.isclose(actor_bias_before, actor_bias_after).all()
    assert ~th.isclose(actor_running_mean_before, actor_running_mean_after).all()
    assert ~th.isclose(critic_bias_before, critic_bias_after).all()
    assert ~th.isclose(critic_running_mean_before, critic_running_mean_after).all()
    assert th.isclose(actor_target_bias_before, actor_target_bias_after).all()
    # Running stat should be copied even when tau=0
    assert th.isclose(actor_running_mean_after, actor_target_running_mean_after).all()
    assert th.isclose(critic_target_bias_before, critic_target_bias_after).all()
    assert th.isclose(critic_running_mean_after, critic_target_running_mean_after).all()


@pytest.mark.parametrize("model_class, networks", [(ERSAC, SAC_NETWORKS), (ERTD3, TD3_NETWORKS)], ids=["ERSAC", "ERTD3"])
def test_predict_with_dropout_batch_norm(model_class, networks):
    model = model_class("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs(), learning_starts=0, seed=1, buffer_size=1000)
    model.learn(64)  # a memory to act with: the past block is not all-masked
    before = batch_norm_stats(model, networks)
    observation = model.get_env().reset()
    first_prediction, _ = model.predict(observation, deterministic=True)
    for _ in range(5):
        prediction, _ = model.predict(observation, deterministic=True)
        np.testing.assert_allclose(first_prediction, prediction)
    # No change in batch norm params
    for param_before, param_after in zip(before, batch_norm_stats(model, networks), strict=True):
        assert th.isclose(param_before, param_after).all()
