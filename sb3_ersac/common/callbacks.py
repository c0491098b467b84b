"""SB3 callbacks for measuring agents: Q-value bias (DESIGN.md section 7) and a CSV copy of the logger.

Both work with any of ERSAC, EMAC and SB3's SAC, TD3 and DDPG, and can be given to rl-zoo3 through the
``callback`` hyperparameter, e.g. ``-params "callback:[{'sb3_ersac.common.callbacks.QBiasCallback': {'eval_freq': 2000}}]"``.
"""

from __future__ import annotations

import csv
import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import CSVOutputFormat
from stable_baselines3.common.vec_env import unwrap_vec_normalize
from stable_baselines3.td3 import TD3

from sb3_ersac.common.checks import check_positive_number, derives_from_contrib
from sb3_ersac.common.retrieval import EpisodicRetrieval

MAX_EPISODE_STEPS = 10_000


def discounted_returns_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = sum_k gamma^k r_{t+k}`` to the end of the episode, for every step ``t``."""
    returns = np.zeros(len(rewards), dtype=np.float64)
    running = 0.0
    for t in reversed(range(len(rewards))):
        running = rewards[t] + gamma * running
        returns[t] = running
    return returns


def soft_returns_to_go(rewards: np.ndarray, log_probs: np.ndarray, ent_coef: float, gamma: float) -> np.ndarray:
    """What SAC's critic estimates: ``r_t + sum_{k>=1} gamma^k (r_{t+k} - ent_coef * log pi(a_{t+k}|s_{t+k}))``.

    The entropy term of step ``t`` itself is left out because ``Q(s_t, a_t)`` is conditioned on ``a_t``
    (SB3's target is ``r + gamma * (Q'(s', a') - ent_coef * log pi(a'|s'))``)."""
    soft_values = discounted_returns_to_go(np.asarray(rewards) - ent_coef * np.asarray(log_probs), gamma)
    return soft_values + ent_coef * np.asarray(log_probs)


@dataclass
class QBias:
    """Q(s,a) against the Monte-Carlo return that followed, on the states of fresh episodes.

    ``mc_returns`` are returns of the reward the critic learns (``r + eta r^p`` for ERSAC, ``c r`` for a
    reward-scaled run, ``r`` otherwise: DESIGN.md section 7); ``task_returns`` of the task's own reward;
    ``reward_factor`` is ``mean |critic reward| / mean |task reward|`` over the measured steps."""

    q_values: np.ndarray
    mc_returns: np.ndarray
    n_episodes: int
    task_returns: np.ndarray | None = None
    reward_factor: float = 1.0

    def __post_init__(self) -> None:
        if self.task_returns is None:
            self.task_returns = self.mc_returns

    @property
    def mean(self) -> float:
        """Mean of ``Q - G`` in the critic's units: its estimation error."""
        return float(np.mean(self.q_values - self.mc_returns))

    @property
    def redq_normalized(self) -> tuple[float, float]:
        """REDQ's normalisation (DESIGN.md section 7): per-state bias over the mean ``|MC return|`` of the
        same states; its mean and its std over the states."""
        scale = max(float(np.mean(np.abs(self.mc_returns))), 1e-8)
        per_state = (self.q_values - self.mc_returns) / scale
        return float(np.mean(per_state)), float(np.std(per_state))

    @property
    def task_units_mean(self) -> float:
        """Mean of ``Q / reward_factor - G_task``: the critic brought to the task's units and compared with the
        task's own return. For a run whose critic learns another reward this mostly measures how well that
        factor converts it, not the estimation error: a labelled companion of :attr:`mean`."""
        assert self.task_returns is not None  # set in __post_init__
        return float(np.mean(self.q_values / self.reward_factor - self.task_returns))


def _agent(model: BaseAlgorithm) -> Any:
    """``model`` as the actor-critic it must be: SAC's or TD3's family, or sb3-contrib's TQC or CrossQ (and the
    episodic versions of all of them); refused in one sentence otherwise."""
    if isinstance(model, (SAC, TD3)) or derives_from_contrib(type(model), ("TQC", "CrossQ")):
        return model
    raise ValueError(
        "Q-bias is defined for SAC- and TD3-family agents and sb3-contrib's TQC and CrossQ (SAC, ERSAC, TD3, DDPG, "
        f"EMAC, ERTD3, TQC, ERTQC, CrossQ, ERCrossQ); got {type(model).__name__}."
    )


def _stochastic(agent: Any) -> bool:
    """SAC, TQC and CrossQ: a stochastic actor and a soft critic (entropy terms in the return)."""
    return not isinstance(agent, TD3)


def _critic_value(agent: Any, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """The critic's estimate of ``Q(s, a)``: the minimum over twin critics, as in the TD target; for TQC, whose
    critics give quantiles ``(batch, n_critics, n_quantiles)``, their mean, as its actor loss takes it."""
    values = agent.critic(observations, actions)
    if isinstance(values, th.Tensor):
        return values.mean(dim=(1, 2))
    return th.min(th.cat(values, dim=1), dim=1).values


def _ent_coef(model: Any) -> float:
    if model.log_ent_coef is not None:
        return float(th.exp(model.log_ent_coef.detach()).item())
    return float(model.ent_coef_tensor.item())


def _policy_input(model: BaseAlgorithm, observation: np.ndarray) -> np.ndarray:
    # ERSAC's networks read the expanded state s^e, built from the memory as at act time.
    if getattr(model, "use_past_state", False):
        return model.expand_observation(observation)  # type: ignore[attr-defined]
    return observation


def _critic_rewards(
    model: BaseAlgorithm, actions: list[np.ndarray], rewards: np.ndarray, observations: list[np.ndarray], reward_scale: float
) -> np.ndarray:
    """The rewards the critic learns for the visited steps: ``c r``, and for ERSAC ``r + eta r^p`` with ``r^p``
    retrieved for each visited ``(s, a)`` from the memory as it stands (DESIGN.md section 7)."""
    retrieval = getattr(model, "retrieval", None)
    if isinstance(retrieval, EpisodicRetrieval) and retrieval.eta != 0:
        past = retrieval.past_reward_at(np.stack(observations), np.stack(actions))
        return reward_scale * (rewards + retrieval.eta * past)
    return reward_scale * rewards


def measure_q_bias(
    model: BaseAlgorithm,
    env: gym.Env,
    n_states: int = 1000,
    max_steps_per_episode: int = 350,
    max_episodes: int = 100,
    seed: int | None = None,
    min_episodes: int = 1,
    reward_scale: float = 1.0,
) -> QBias:
    """Roll out fresh episodes with the agent's own policy and compare ``Q(s_t, a_t)`` with the return that followed.

    The return is that of the reward the critic learns (see :class:`QBias`); ``reward_scale``: the factor the
    training env multiplies the task's reward by (a reward wrapper that ``env`` does not have).
    SAC-family agents (and TQC, CrossQ) act stochastically and the return includes the entropy bonus (their
    critics estimate the soft value of the stochastic policy); TD3-family agents act deterministically. Where
    there are several critics, Q is their minimum, as in the TD target; TQC's is the mean of its quantiles. The
    networks are in evaluation mode throughout (CrossQ's batch renormalisation then uses its running statistics).
    The first ``max_steps_per_episode`` states of each
    episode count (the return of later states is cut short by the time limit); episodes are collected until
    both ``n_states`` states and ``min_episodes`` episodes, or ``max_episodes`` episodes.
    The policy's sampling draws from a fork of torch's random state, so measuring leaves training as it was."""
    agent = _agent(model)
    check_positive_number("reward_scale", reward_scale)
    devices = [agent.device] if agent.device.type == "cuda" else []
    was_training = agent.policy.training
    agent.policy.set_training_mode(False)
    try:
        with th.random.fork_rng(devices=devices):
            return _measure(agent, env, n_states, max_steps_per_episode, max_episodes, seed, min_episodes, reward_scale)
    finally:
        agent.policy.set_training_mode(was_training)


def _measure(
    agent: Any,
    env: gym.Env,
    n_states: int,
    max_steps_per_episode: int,
    max_episodes: int,
    seed: int | None,
    min_episodes: int,
    reward_scale: float,
) -> QBias:
    policy = agent.policy
    q_values: list[np.ndarray] = []
    mc_returns: list[np.ndarray] = []
    task_returns: list[np.ndarray] = []
    critic_reward_sum = task_reward_sum = 0.0
    n_episodes = 0
    observation, _ = env.reset(seed=seed)
    while (sum(len(q) for q in q_values) < n_states or n_episodes < min_episodes) and n_episodes < max_episodes:
        observations: list[np.ndarray] = []
        inputs: list[np.ndarray] = []
        actions: list[np.ndarray] = []
        log_probs: list[float] = []
        rewards: list[float] = []
        done = False
        while not done:
            network_input = np.asarray(_policy_input(agent, observation), dtype=np.float32)
            with th.no_grad():
                obs_tensor = th.as_tensor(network_input, device=agent.device).unsqueeze(0)
                if _stochastic(agent):
                    action, log_prob = agent.actor.action_log_prob(obs_tensor)
                    log_probs.append(float(log_prob.item()))
                else:
                    action = agent.actor(obs_tensor)
            scaled_action = action.cpu().numpy()[0]
            observations.append(np.asarray(observation, dtype=np.float32))
            observation, reward, terminated, truncated, _ = env.step(policy.unscale_action(scaled_action))
            inputs.append(network_input)
            actions.append(scaled_action)
            rewards.append(float(reward))
            # A task without a time limit would never end here.
            done = terminated or truncated or len(rewards) >= MAX_EPISODE_STEPS
        n_episodes += 1
        task_rewards = np.array(rewards)
        critic_rewards = _critic_rewards(agent, actions, task_rewards, observations, reward_scale)
        critic_reward_sum += float(np.abs(critic_rewards).sum())
        task_reward_sum += float(np.abs(task_rewards).sum())
        returns, task_return = (_returns_to_go(agent, r, log_probs) for r in (critic_rewards, task_rewards))
        kept = min(len(rewards), max_steps_per_episode)
        with th.no_grad():
            obs_batch = th.as_tensor(np.stack(inputs[:kept]), device=agent.device)
            action_batch = th.as_tensor(np.stack(actions[:kept]), device=agent.device)
            q = _critic_value(agent, obs_batch, action_batch)
        q_values.append(q.cpu().numpy().astype(np.float64))
        mc_returns.append(returns[:kept])
        task_returns.append(task_return[:kept])
        observation, _ = env.reset()
    factor = critic_reward_sum / task_reward_sum if task_reward_sum > 0 else reward_scale
    return QBias(np.concatenate(q_values), np.concatenate(mc_returns), n_episodes, np.concatenate(task_returns), factor)


def _returns_to_go(agent: Any, rewards: np.ndarray, log_probs: list[float]) -> np.ndarray:
    if _stochastic(agent):
        return soft_returns_to_go(rewards, np.array(log_probs), _ent_coef(agent), agent.gamma)
    return discounted_returns_to_go(rewards, agent.gamma)


class QBiasCallback(BaseCallback):
    """Every ``eval_freq`` env steps, log the critic's bias on fresh episodes (DESIGN.md section 7).

    Logged under ``bias/``, in the critic's own units (the return of ``r + eta r^p`` for ERSAC, of
    ``reward_scale * r`` for a reward-scaled run, of ``r`` otherwise): ``mean`` (Q - MC return), ``q_mean``,
    ``mc_return_mean``, ``mc_return_abs_mean``, ``redq_normalized`` and ``redq_normalized_std`` (REDQ's: per-state
    bias over the mean ``|MC return|``, its mean and std). In the task's units, labelled so: ``task_return_mean``
    and ``task_units_mean`` (``Q / reward_factor - task return``), with ``reward_factor``. Also ``n_states`` and
    ``n_episodes``. The episodes run on a separate copy of the training task (its spec without the wrappers,
    so no reward wrapper changes the return), seeded from ``seed`` so every measurement sees new starts.

    :param eval_freq: measure every this many env steps
    :param n_states: states per measurement (about)
    :param max_steps_per_episode: states taken from the start of each episode
    :param max_episodes: cap on episodes per measurement (early policies end episodes fast)
    :param min_episodes: episodes per measurement at least, however many states the first ones gave
    :param reward_scale: the factor by which the training env multiplies the task's reward (a reward-scaling
        wrapper such as the study's control has), so the return is that of the reward the critic learns
    :param seed: seed of the first measurement's first episode
    """

    def __init__(
        self,
        eval_freq: int = 5000,
        n_states: int = 1000,
        max_steps_per_episode: int = 350,
        max_episodes: int = 100,
        min_episodes: int = 10,
        reward_scale: float = 1.0,
        seed: int = 10_000,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        counts = (eval_freq, n_states, max_steps_per_episode, max_episodes, min_episodes)
        if any(not isinstance(count, int) or count < 1 for count in counts):
            raise ValueError(
                "QBiasCallback: eval_freq, n_states, max_steps_per_episode, max_episodes and min_episodes must be "
                f"positive integers; got {counts}."
            )
        if min_episodes > max_episodes:
            raise ValueError(f"QBiasCallback: min_episodes ({min_episodes}) must not exceed max_episodes ({max_episodes}).")
        check_positive_number("QBiasCallback: reward_scale", reward_scale)
        self.eval_freq = eval_freq
        self.n_states = n_states
        self.max_steps_per_episode = max_steps_per_episode
        self.max_episodes = max_episodes
        self.min_episodes = min_episodes
        self.reward_scale = float(reward_scale)
        self.seed = seed
        self.env: gym.Env | None = None
        self._last_measured = 0
        self._n_measurements = 0

    def _init_callback(self) -> None:
        _agent(self.model)
        if unwrap_vec_normalize(self.training_env) is not None:
            raise ValueError(
                "QBiasCallback rolls out the task without VecNormalize, so a model trained on normalised observations "
                "or rewards cannot be measured with it: train without VecNormalize (rl-zoo3: normalize: false)."
            )
        spec = self.training_env.get_attr("spec", indices=[0])[0]
        if spec is None:
            raise ValueError("QBiasCallback needs a training env made from a registered Gymnasium id (its spec is None).")
        # The task with its time limit but without Monitor or reward wrappers: the return is the task's own.
        self.env = gym.make(dataclasses.replace(spec, additional_wrappers=()))

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last_measured >= self.eval_freq:
            self._last_measured = self.num_timesteps
            assert self.env is not None  # made by _init_callback
            bias = measure_q_bias(
                self.model,
                self.env,
                self.n_states,
                self.max_steps_per_episode,
                self.max_episodes,
                seed=self.seed + 1000 * self._n_measurements,
                min_episodes=self.min_episodes,
                reward_scale=self.reward_scale,
            )
            self._n_measurements += 1
            assert bias.task_returns is not None  # set by QBias
            redq_mean, redq_std = bias.redq_normalized
            logged = {
                "mean": bias.mean,
                "q_mean": float(bias.q_values.mean()),
                "mc_return_mean": float(bias.mc_returns.mean()),
                "mc_return_abs_mean": float(np.abs(bias.mc_returns).mean()),
                "redq_normalized": redq_mean,
                "redq_normalized_std": redq_std,
                "task_return_mean": float(bias.task_returns.mean()),
                "task_units_mean": bias.task_units_mean,
                "reward_factor": bias.reward_factor,
                "n_states": len(bias.q_values),
                "n_episodes": bias.n_episodes,
            }
            # SB3 writes the step only in its own dumps; the CSV rows of this one need it too.
            self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
            for name, value in logged.items():
                self.logger.record(f"bias/{name}", value)
            if self.verbose:
                print(f"Q-bias at {self.num_timesteps} steps: {bias.mean:.2f} (REDQ-normalised {redq_mean:.3f})")
            self.logger.dump(self.num_timesteps)
        return True

    def _on_training_end(self) -> None:
        if self.env is not None:
            self.env.close()


class CSVLogCallback(BaseCallback):
    """Also write everything the SB3 logger dumps to ``<folder>/progress.csv``.

    rl-zoo3 configures the logger for stdout (and TensorBoard with ``-tb``) only; the study's report reads
    the CSV. The file is appended to the model's existing logger, so the other outputs are kept."""

    def __init__(self, folder: str, verbose: int = 0):
        super().__init__(verbose)
        self.folder = folder
        self._output: CSVOutputFormat | None = None

    def _on_training_start(self) -> None:
        os.makedirs(self.folder, exist_ok=True)
        self._output = CSVOutputFormat(os.path.join(self.folder, "progress.csv"))
        self.model.logger.output_formats.append(self._output)

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        # rl-zoo3 calls this a second time after learn(); the second call has nothing to do.
        if self._output is not None:
            self.model.logger.output_formats.remove(self._output)
            self._output.close()
            self._output = None


def read_csv_log(progress_csv: str | os.PathLike, columns: tuple[str, ...]) -> list[dict[str, str]]:
    """The rows of a ``progress.csv`` (as :class:`CSVLogCallback` writes it) that have a value in every one of
    ``columns``: SB3 leaves a cell empty where a dump did not record that key. No file: no rows."""
    if not os.path.isfile(progress_csv):
        return []
    with open(progress_csv, newline="") as file:
        return [row for row in csv.DictReader(file) if all(row.get(column) for column in columns)]
