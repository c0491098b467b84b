"""ERSAC: Soft Actor-Critic with an episodic memory that expands its state and reward.

Liang, Zhang and Liu, "Episodic Reinforcement Learning with Expanded State-reward Space".
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import polyak_update
from torch.nn import functional as F

from sb3_ersac.common.buffers import EpisodicReplayBuffer
from sb3_ersac.common.expansion import MEMORY_FILE, MEMORY_SETTINGS, EpisodicExpansion
from sb3_ersac.common.past_block import PastStateExtractor
from sb3_ersac.ersac.policies import ERSACPolicy

__all__ = ["ERSAC", "MEMORY_FILE", "MEMORY_SETTINGS"]


class ERSAC(EpisodicExpansion, SAC):
    """
    Episodic control with an expanded state-reward space, on top of SB3's SAC: the paper's algorithm, and
    :class:`~sb3_ersac.common.expansion.EpisodicExpansion` over SAC with the paper's defaults.

    The replay buffer is an :class:`~sb3_ersac.common.buffers.EpisodicReplayBuffer`: every
    sampled transition retrieves its nearest stored transitions by Gaussian random-projection
    keys; their short trajectories are appended to the observation (``s^e = [s ; s^p]``,
    retrieved with the state key ``P_s s``) and their short discounted returns are mixed into the
    reward (``r^e = r + eta * r^p``, retrieved with the state-action key ``P_sa [s; a]``). SAC's
    losses are unchanged. ``predict`` expands env observations with the same memory.

    The past-state encoder is computed once per batch and shared by the actor and the critic
    (:class:`~sb3_ersac.ersac.policies.ERSACPolicy`'s ``share_past_encoder``): the critic's loss trains it, the
    actor reads it detached, so the actor's gradient reaches its own network and not the encoder.

    Defaults follow the paper (Table 2): ``learning_rate=1e-3``, ``buffer_size=100_000``,
    ``learning_starts=1000``, ``ent_coef="auto_0.1"``. ``model.observation_space`` stays the env's;
    only the policy is built on the expanded space.

    :param policy: The policy model to use (``"MlpPolicy"``)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for adam optimizer, or a schedule of the remaining progress
    :param buffer_size: size of the replay buffer, which is also the episodic memory
    :param learning_starts: how many steps of the model to collect transitions for before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1)
    :param gamma: the discount factor (also discounts the neighbours' returns)
    :param train_freq: Update the model every ``train_freq`` steps (int or tuple with unit)
    :param gradient_steps: How many gradient steps to do after each rollout (-1: as many as env steps)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: ``None`` (an :class:`EpisodicReplayBuffer`) or a subclass of it
    :param replay_buffer_kwargs: Extra keyword arguments of the replay buffer
    :param optimize_memory_usage: must be False (the memory needs every next observation)
    :param n_steps: must be 1
    :param ent_coef: Entropy regularization coefficient; ``"auto_0.1"`` learns it from 0.1
    :param target_update_interval: update the target network every ``target_update_interval`` gradient steps
    :param target_entropy: target entropy when learning ``ent_coef``
    :param use_sde: Whether to use generalized State Dependent Exploration (gSDE)
    :param sde_sample_freq: Sample a new noise matrix every n steps when using gSDE
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling during the warm up phase
    :param stats_window_size: Window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators (and the random projections)
    :param device: Device (cpu, cuda, ...) of the networks and of the memory
    :param eta: weight ``eta`` of the past reward in ``r^e = r + eta * r^p`` (0 disables it)
    :param n_neighbors: number K of nearest neighbours per query
    :param key_dim: size of both random-projection keys
    :param trajectory_length: steps d of each neighbour's trajectory in the past-state block
    :param return_horizon: steps of the neighbours' discounted returns ``G_n``; ``None`` means
        ``trajectory_length``; ``"episode"`` uses full episode returns (as EMAC stores them)
    :param neighbor_weighting: ``"softmin"`` (temperature: per query, the mean of its own neighbour distances),
        ``"inverse"`` (``1 / (d^2 + 1e-3)``) or ``"uniform"``
    :param reward_key: ``"state_action"`` (paper) or ``"state"`` (reuse the past-state neighbours)
    :param use_past_state: append the past-state block to the observation (False: the expanded reward alone)
    :param past_features_dim: size of the encoded past-state features
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": ERSACPolicy}

    def __init__(
        self,
        policy: str | type[ERSACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 100_000,
        learning_starts: int = 1000,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[EpisodicReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto_0.1",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        eta: float = 0.5,
        n_neighbors: int = 2,
        key_dim: int = 10,
        trajectory_length: int = 2,
        return_horizon: int | str | None = None,
        neighbor_weighting: str = "softmin",
        reward_key: str = "state_action",
        use_past_state: bool = True,
        past_features_dim: int = 32,
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            env,
            eta=eta,
            n_neighbors=n_neighbors,
            key_dim=key_dim,
            trajectory_length=trajectory_length,
            return_horizon=return_horizon,
            neighbor_weighting=neighbor_weighting,
            reward_key=reward_key,
            use_past_state=use_past_state,
            past_features_dim=past_features_dim,
            _init_setup_model=_init_setup_model,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
        )

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        if not (self.use_past_state and self.policy.share_past_encoder):
            super().train(gradient_steps, batch_size)
            return
        self._train_with_one_encoder_pass(gradient_steps, batch_size)
        self._record_retrieval_statistics()

    def _train_with_one_encoder_pass(self, gradient_steps: int, batch_size: int) -> None:
        """SAC's ``train`` (the same losses, in the same order), with the past-state encoder ``f`` run once per
        batch on ``[s^e_t ; s^e_{t+1}]``; every actor and critic call reads that result, and only the critic's
        loss flows back into ``f``. The target critic runs its own copy of ``f`` on ``s^e_{t+1}``."""
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        actor_extractor, critic_extractor = self.actor.features_extractor, self.critic.features_extractor
        assert isinstance(actor_extractor, PastStateExtractor) and isinstance(critic_extractor, PastStateExtractor)

        ent_coef_losses, ent_coefs = [], []
        actor_losses, critic_losses = [], []
        for gradient_step in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            discounts = getattr(replay_data, "discounts", None)
            discounts = discounts if discounts is not None else self.gamma
            observations, next_observations = replay_data.observations, replay_data.next_observations
            if self.use_sde:
                self.actor.reset_noise()

            # f(s^p_t), f(s^p_{t+1}): (B, F) each, one pass of the critic's encoder
            expanded = preprocess_obs(th.cat([observations, next_observations]), self.policy.observation_space)
            past, next_past = critic_extractor.past_encoder(expanded).chunk(2)
            with actor_extractor.given_past_features(past.detach()):
                actions_pi, log_prob = self.actor.action_log_prob(observations)
            log_prob = log_prob.reshape(-1, 1)

            ent_coef_loss = None
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                assert isinstance(self.target_entropy, float)
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                ent_coef_losses.append(ent_coef_loss.item())
            else:
                ent_coef = self.ent_coef_tensor
            ent_coefs.append(ent_coef.item())
            if ent_coef_loss is not None and self.ent_coef_optimizer is not None:
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()

            with th.no_grad():
                with actor_extractor.given_past_features(next_past.detach()):
                    next_actions, next_log_prob = self.actor.action_log_prob(next_observations)
                next_q_values = th.cat(self.critic_target(next_observations, next_actions), dim=1)
                next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
                next_q_values = next_q_values - ent_coef * next_log_prob.reshape(-1, 1)
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values

            with critic_extractor.given_past_features(past):
                current_q_values = self.critic(observations, replay_data.actions)
            critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
            assert isinstance(critic_loss, th.Tensor)
            critic_losses.append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # the encoder's features from before the critic's step, detached: the actor's loss does not reach f
            with critic_extractor.given_past_features(past.detach()):
                q_values_pi = th.cat(self.critic(observations, actions_pi), dim=1)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
            actor_losses.append(actor_loss.item())
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if len(ent_coef_losses) > 0:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
