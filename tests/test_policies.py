"""The past-state encoder against a loop written in the test, and how ERSAC's policy computes and trains it:
once per batch, shared by the actor and the critic, trained by the critic's loss alone."""

import numpy as np
import pytest
import torch as th
from torch.nn import functional as F

from sb3_ersac import ERSAC
from sb3_ersac.common.past_block import PastBlockLayout
from sb3_ersac.ersac.policies import PastStateExtractor

SMALL = dict(learning_starts=100, batch_size=32, buffer_size=1000, policy_kwargs=dict(net_arch=[32, 32]), seed=0)


def test_extractor_is_masked_mean_over_steps_then_weighted_sum_over_neighbours():
    layout = PastBlockLayout(obs_dim=3, action_dim=2, n_neighbors=2, trajectory_length=3)
    extractor = PastStateExtractor(layout.expanded_space(), 3, 2, 2, 3, past_features_dim=8)
    state = th.randn(4, 3)
    steps = th.randn(4, 2, 3, 5)
    mask = th.tensor([[[1, 1, 0], [1, 0, 0]], [[1, 1, 1], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]], [[1, 0, 0], [1, 1, 1]]]).bool()
    weights = th.tensor([[0.7, 0.3], [1.0, 0.0], [0.0, 0.0], [0.4, 0.6]])
    features = extractor(layout.pack(state, steps, mask, weights))
    assert th.equal(features[:, :3], state)
    step_encoder = extractor.past_encoder.step_encoder
    for b in range(4):
        expected = th.zeros(8)
        for k in range(2):
            valid = [step_encoder(steps[b, k, j]) for j in range(3) if mask[b, k, j]]
            if valid:
                expected += weights[b, k] * th.stack(valid).mean(0)
        assert th.allclose(features[b, 3:], expected, atol=1e-6)


def trained(**kwargs) -> ERSAC:
    model = ERSAC("MlpPolicy", "Pendulum-v1", **{**SMALL, **kwargs})
    model.learn(150)
    return model


def fix_batch(model: ERSAC):
    """Every sample() from now on returns this one real batch."""
    batch = model.replay_buffer.sample(model.batch_size)
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    return batch


def test_the_actor_reads_the_critics_past_state_encoder_and_the_target_keeps_its_own():
    model = ERSAC("MlpPolicy", "Pendulum-v1", **SMALL)
    encoder = model.critic.features_extractor.past_encoder
    assert model.actor.features_extractor.past_encoder is encoder
    assert model.critic_target.features_extractor.past_encoder is not encoder
    encoder_parameters = {id(p) for p in encoder.parameters()}
    actor_optimized = {id(p) for group in model.actor.optimizer.param_groups for p in group["params"]}
    critic_optimized = {id(p) for group in model.critic.optimizer.param_groups for p in group["params"]}
    assert not encoder_parameters & actor_optimized
    assert encoder_parameters <= critic_optimized
    # the actor's optimizer has every other actor parameter
    assert actor_optimized == {id(p) for p in model.actor.parameters()} - encoder_parameters
    with pytest.raises(ValueError, match="Pass share_past_encoder=False with it"):
        ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(share_features_extractor=True))


@pytest.mark.parametrize("share, expected_calls", [(True, [1, 1]), (False, [2, 2, 1])], ids=["shared", "per-network"])
def test_a_gradient_step_runs_each_past_state_encoder_once_per_batch(share, expected_calls):
    model = trained(policy_kwargs=dict(net_arch=[32, 32], share_past_encoder=share))
    fix_batch(model)
    networks = [model.critic, model.critic_target] if share else [model.actor, model.critic, model.critic_target]
    calls = [0] * len(networks)
    for i, network in enumerate(networks):
        network.features_extractor.past_encoder.register_forward_hook(lambda *_, i=i: calls.__setitem__(i, calls[i] + 1))
    model.train(gradient_steps=1, batch_size=model.batch_size)
    assert calls == expected_calls


def test_the_critics_loss_alone_trains_the_past_state_encoder():
    """The encoder's gradient after a step equals the gradient of SAC's critic loss, computed here with the stock
    networks on the same batch and the same noise: the actor's loss adds nothing to it."""
    model = trained()
    batch = fix_batch(model)
    encoder = model.critic.features_extractor.past_encoder
    model.policy.set_training_mode(True)
    th.manual_seed(7)
    model.actor.action_log_prob(batch.observations)  # the actor's draw for s_t, as train() makes it first
    ent_coef = th.exp(model.log_ent_coef.detach())
    with th.no_grad():
        next_actions, next_log_prob = model.actor.action_log_prob(batch.next_observations)
        next_q = th.cat(model.critic_target(batch.next_observations, next_actions), dim=1).min(dim=1, keepdim=True)[0]
        target = batch.rewards + (1 - batch.dones) * model.gamma * (next_q - ent_coef * next_log_prob.reshape(-1, 1))
    critic_loss = 0.5 * sum(F.mse_loss(q, target) for q in model.critic(batch.observations, batch.actions))
    expected = th.autograd.grad(critic_loss, list(encoder.parameters()))

    th.manual_seed(7)
    model.train(gradient_steps=1, batch_size=model.batch_size)
    for parameter, gradient in zip(encoder.parameters(), expected, strict=True):
        assert gradient.abs().sum() > 0
        np.testing.assert_allclose(parameter.grad.numpy(), gradient.numpy(), rtol=1e-4, atol=1e-7)
