"""EMAC: DDPG whose critic is also pulled towards Monte-Carlo returns read from an episodic memory.

Kuznetsov and Filchenkov, "Solving Continuous Control with Episodic Memory", IJCAI 2021.
Written from the paper's description on the project's shared episodic memory
(:mod:`sb3_ersac.common.memory`); EMAC's public code was read only to check details.
"""

from __future__ import annotations

import io
import pathlib
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.td3.policies import TD3Policy
from stable_baselines3.td3.td3 import TD3
from torch.nn import functional as F

from sb3_ersac.common.buffers import restore_memory_of_loaded_buffer
from sb3_ersac.common.checks import (
    check_bool,
    check_box_spaces,
    check_neighbors_fit,
    check_number,
    check_off_policy_options,
    check_same_settings,
)
from sb3_ersac.emac.buffers import EMACReplayBuffer
from sb3_ersac.emac.policies import MlpPolicy

SelfEMAC = TypeVar("SelfEMAC", bound="EMAC")

DEFAULT_NOISE_STD = 0.1


def emac_critic_loss(
    current_q: th.Tensor, target_q: th.Tensor, memory_values: th.Tensor, memory_valid: th.Tensor, alpha: float
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """EMAC's critic loss ``(1 - alpha) * TD_loss + alpha * mean (Q(s,a) - Q_mem(s,a))^2``.

    The memory term is the mean over the rows with a memory value (``memory_valid == 1``); it is 0
    when no row has one. Returns ``(loss, td_loss, memory_loss)``.
    """
    td_loss = F.mse_loss(current_q, target_q)
    n_valid = memory_valid.sum()
    memory_loss = ((current_q - memory_values).square() * memory_valid).sum() / n_valid.clamp_min(1.0)
    return (1 - alpha) * td_loss + alpha * memory_loss, td_loss, memory_loss


class EMAC(TD3):
    """
    Episodic Memory Actor-Critic (EMAC) on top of SB3's TD3 class configured as DDPG: one critic,
    no target policy smoothing, the actor and the targets updated every step, and Gaussian
    exploration noise N(0, 0.1^2) by default.

    The replay buffer is an :class:`~sb3_ersac.emac.buffers.EMACReplayBuffer`, also an episodic
    memory keyed by ``P_sa [s; a]`` whose slots hold the discounted Monte-Carlo return of their
    episode from that step on (written when the episode ends; the partial return for a time-limit
    cut). The critic minimises ``(1 - alpha) * TD_loss + alpha * (Q(s,a) - Q_mem(s,a))^2``, where
    ``Q_mem`` is the softmin-weighted mean of the ``n_neighbors`` nearest stored returns. Acting
    does not use the memory.

    Defaults follow EMAC's public settings: ``learning_rate=1e-3``, ``buffer_size=100_000``,
    ``learning_starts=1000``, ``batch_size=256``, 256-256 networks, ``alpha=0.1``, ``n_neighbors=2``,
    ``key_dim=4``.

    :param policy: The policy model to use (``"MlpPolicy"``)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for adam optimizer, or a schedule of the remaining progress
    :param buffer_size: size of the replay buffer, which is also the episodic memory
    :param learning_starts: how many steps of the model to collect transitions for before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1)
    :param gamma: the discount factor (also discounts the stored Monte-Carlo returns)
    :param train_freq: Update the model every ``train_freq`` steps (int or tuple with unit)
    :param gradient_steps: How many gradient steps to do after each rollout (-1: as many as env steps)
    :param action_noise: ``"normal"`` (default): Gaussian noise of std 0.1 on every action dimension;
        an SB3 ``ActionNoise``; or ``None`` for no exploration noise
    :param replay_buffer_class: ``None`` (an :class:`EMACReplayBuffer`) or a subclass of it
    :param replay_buffer_kwargs: Extra keyword arguments of the replay buffer
    :param optimize_memory_usage: must be False (the memory needs every next observation)
    :param n_steps: must be 1
    :param stats_window_size: Window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
        (defaults added: ``n_critics=1``, ``net_arch=[256, 256]``)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators (and the random projection)
    :param device: Device (cpu, cuda, ...) of the networks and of the memory
    :param alpha: weight of the memory term in the critic loss, in [0, 1] (0: DDPG)
    :param n_neighbors: number K of stored returns averaged into ``Q_mem``
    :param key_dim: size of the random-projection key ``P_sa [s; a]``
    :param return_priority: exponent beta of return-prioritised sampling (0: uniform)
    :param include_self: count the sampled transition's own slot as its nearest neighbour (as EMAC's code)
    :param temperature: softmin temperature: ``"emac"`` (EMAC's untempered softmin), ``"query"``
        (per query, the mean of its own neighbour distances, as ERSAC) or a positive number
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    replay_buffer: EMACReplayBuffer

    def __init__(
        self,
        policy: str | type[TD3Policy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 100_000,
        learning_starts: int = 1000,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | str | None = "normal",
        replay_buffer_class: type[EMACReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        alpha: float = 0.1,
        n_neighbors: int = 2,
        key_dim: int = 4,
        return_priority: float = 0.0,
        include_self: bool = True,
        temperature: float | str = "emac",
        _init_setup_model: bool = True,
    ) -> None:
        check_off_policy_options("EMAC", n_steps, optimize_memory_usage, replay_buffer_class, EMACReplayBuffer)
        check_number("alpha", alpha, 0.0, 1.0)
        if isinstance(action_noise, str) and action_noise != "normal":
            raise ValueError(
                f"action_noise must be 'normal', an SB3 ActionNoise or None; got {action_noise!r}. "
                "Pass e.g. NormalActionNoise(mean, sigma) for another noise."
            )
        env = maybe_make_env(env, verbose)
        if env is not None:
            check_box_spaces("EMAC", env.observation_space, env.action_space)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,  # type: ignore[arg-type]  # "normal" is resolved in _setup_model
            replay_buffer_class=replay_buffer_class or EMACReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            # DDPG as a special case of TD3: actor every step, no target policy smoothing.
            policy_delay=1,
            target_policy_noise=0.0,
            target_noise_clip=0.0,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.policy_kwargs.setdefault("n_critics", 1)
        self.policy_kwargs.setdefault("net_arch", [256, 256])
        if self.policy_kwargs["n_critics"] != 1:
            raise ValueError(
                f"EMAC has one critic; got policy_kwargs n_critics={self.policy_kwargs['n_critics']!r}. "
                "Remove n_critics (use TD3 for twin critics)."
            )
        check_bool("include_self", include_self)
        check_neighbors_fit("EMAC", n_neighbors, self.buffer_size)
        self.alpha = float(alpha)
        self.n_neighbors = n_neighbors
        self.key_dim = key_dim
        self.return_priority = return_priority
        self.include_self = include_self
        self.temperature = temperature
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        check_box_spaces("EMAC", self.observation_space, self.action_space)
        if isinstance(self.action_noise, str):  # "normal": N(0, 0.1^2) per action dimension
            n_actions = int(np.prod(self.action_space.shape))
            self.action_noise = NormalActionNoise(np.zeros(n_actions), DEFAULT_NOISE_STD * np.ones(n_actions))
        if self.replay_buffer is None:
            self.replay_buffer = self.replay_buffer_class(
                self.buffer_size,
                self.observation_space,
                self.action_space,
                device=self.device,
                n_envs=self.n_envs,
                optimize_memory_usage=self.optimize_memory_usage,
                n_neighbors=self.n_neighbors,
                key_dim=self.key_dim,
                return_priority=self.return_priority,
                include_self=self.include_self,
                temperature=self.temperature,
                gamma=self.gamma,
                seed=self.seed,
                **self.replay_buffer_kwargs,
            )
        super()._setup_model()

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])

        actor_losses, critic_losses, td_losses, memory_losses = [], [], [], []
        q_values, memory_values, memory_valid = [], [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)

            with th.no_grad():
                # DDPG target y = r + gamma (1 - done) Q'(s', mu'(s')): one critic, no smoothing noise
                next_actions = self.actor_target(data.next_observations)
                next_q = self.critic_target(data.next_observations, next_actions)[0]
                target_q = data.rewards + (1 - data.dones) * self.gamma * next_q

            # Critic: (1 - alpha) TD loss + alpha (Q(s,a) - Q_mem(s,a))^2
            current_q = self.critic(data.observations, data.actions)[0]
            critic_loss, td_loss, memory_loss = emac_critic_loss(
                current_q, target_q, data.memory_values, data.memory_valid, self.alpha
            )
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # Actor: maximise Q(s, mu(s)), every step
            actor_loss = -self.critic.q1_forward(data.observations, self.actor(data.observations)).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
            # Copy running stats, see SB3 GH issue #996
            polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
            polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

            critic_losses.append(critic_loss.item())
            actor_losses.append(actor_loss.item())
            td_losses.append(td_loss.item())
            memory_losses.append(memory_loss.item())
            valid = data.memory_valid.bool()
            q_values.append(current_q.mean().item())
            memory_values.append(data.memory_values[valid].mean().item() if bool(valid.any()) else float("nan"))
            memory_valid.append(data.memory_valid.mean().item())

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("emac/td_loss", np.mean(td_losses))
        self.logger.record("emac/memory_loss", np.mean(memory_losses))
        self.logger.record("emac/q", np.mean(q_values))
        known = [value for value in memory_values if not np.isnan(value)]
        self.logger.record("emac/q_mem", np.mean(known) if known else float("nan"))
        self.logger.record("emac/memory_valid", np.mean(memory_valid))

    def learn(
        self: SelfEMAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "EMAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfEMAC:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    @classmethod
    def load(
        cls: type[SelfEMAC],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs,
    ) -> SelfEMAC:
        """SB3's ``load``; a zip saved by another algorithm (DDPG, say) gets one sentence, not a TypeError."""
        try:
            return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except TypeError as error:
            if "unexpected keyword argument" not in str(error):
                raise
            raise ValueError(
                f"{path} was not saved by EMAC (its replay buffer takes no EMAC setting: {error}). "
                "Load it with the class that saved it."
            ) from error

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """Load a buffer saved by ``save_replay_buffer``, with its memory; the next transitions start new episodes."""
        previous = self.replay_buffer
        super().load_replay_buffer(path, truncate_last_traj)
        try:
            restore_memory_of_loaded_buffer(self, path, EMACReplayBuffer)
            buffer = self.replay_buffer
            saved = {name: getattr(buffer, name) for name in ("n_neighbors", "return_priority", "include_self", "temperature")}
            saved["key_dim"] = buffer.memory.key_dim
            mine = {
                "n_neighbors": self.n_neighbors, "return_priority": float(self.return_priority),
                "include_self": bool(self.include_self), "temperature": self.temperature, "key_dim": self.key_dim,
            }  # fmt: skip
            check_same_settings(path, saved, mine)
        except ValueError:
            self.replay_buffer = previous
            raise
