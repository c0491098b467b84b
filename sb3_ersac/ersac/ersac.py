"""ERSAC: Soft Actor-Critic with an episodic memory that expands its state and reward.

Liang, Zhang and Liu, "Episodic Reinforcement Learning with Expanded State-reward Space".
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_ersac.common.buffers import EpisodicReplayBuffer
from sb3_ersac.common.expansion import MEMORY_FILE, MEMORY_SETTINGS, EpisodicExpansion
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
