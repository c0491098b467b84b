"""SB3 callbacks for measuring agents: Q-value bias (DESIGN.md section 7) and a CSV copy of the logger.

Both work with any of ERSAC, EMAC and SB3's SAC, TD3 and DDPG, and can be given to rl-zoo3 through the
``callback`` hyperparameter, e.g. ``-params "callback:[{'sb3_ersac.common.callbacks.QBiasCallback': {'eval_freq': 2000}}]"``.
"""

from __future__ import annotations

import csv
import dataclasses
import os
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import CSVOutputFormat
from stable_baselines3.td3 import TD3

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
    """Q(s,a) against the Monte-Carlo return on the states of fresh episodes."""

    q_values: np.ndarray
    mc_returns: np.ndarray
    n_episodes: int

    @property
    def mean(self) -> float:
        return float(np.mean(self.q_values - self.mc_returns))

    @property
    def normalized(self) -> float:
        """Mean of ``bias / max(|MC return|, 10)``: comparable across tasks of different reward scales."""
        return float(np.mean((self.q_values - self.mc_returns) / np.maximum(np.abs(self.mc_returns), 10.0)))

    @property
    def redq_normalized(self) -> tuple[float, float]:
        """REDQ's normalisation (DESIGN.md section 7): per-state bias over the mean ``|MC return|`` of the
        same states; its mean and its std over the states."""
        scale = max(float(np.mean(np.abs(self.mc_returns))), 1e-8)
        per_state = (self.q_values - self.mc_returns) / scale
        return float(np.mean(per_state)), float(np.std(per_state))


def _agent(model: BaseAlgorithm) -> SAC | TD3:
    """``model`` as the SAC- or TD3-family agent it must be; refused in one sentence otherwise."""
    if isinstance(model, (SAC, TD3)):
        return model
    raise ValueError(
        f"Q-bias is defined for SAC- and TD3-family agents (SAC, ERSAC, TD3, DDPG, EMAC); got {type(model).__name__}."
    )


def _ent_coef(model: SAC) -> float:
    if model.log_ent_coef is not None:
        return float(th.exp(model.log_ent_coef.detach()).item())
    return float(model.ent_coef_tensor.item())


def _policy_input(model: BaseAlgorithm, observation: np.ndarray) -> np.ndarray:
    # ERSAC's networks read the expanded state s^e, built from the memory as at act time.
    if getattr(model, "use_past_state", False):
        return model.expand_observation(observation)  # type: ignore[attr-defined]
    return observation


def measure_q_bias(
    model: BaseAlgorithm,
    env: gym.Env,
    n_states: int = 1000,
    max_steps_per_episode: int = 350,
    max_episodes: int = 100,
    seed: int | None = None,
) -> QBias:
    """Roll out fresh episodes with the agent's own policy and compare ``Q(s_t, a_t)`` with the return that followed.

    SAC-family agents act stochastically and the return includes the entropy bonus (their critics estimate
    the soft value of the stochastic policy); TD3-family agents act deterministically. Where there are several
    critics, Q is their minimum, as in the TD target. The first ``max_steps_per_episode`` states of each
    episode count (the return of later states is cut short by the time limit); episodes are collected until
    ``n_states`` states or ``max_episodes`` episodes."""
    agent = _agent(model)
    policy = agent.policy
    q_values: list[np.ndarray] = []
    mc_returns: list[np.ndarray] = []
    n_episodes = 0
    observation, _ = env.reset(seed=seed)
    while sum(len(q) for q in q_values) < n_states and n_episodes < max_episodes:
        inputs: list[np.ndarray] = []
        actions: list[np.ndarray] = []
        log_probs: list[float] = []
        rewards: list[float] = []
        done = False
        while not done:
            network_input = np.asarray(_policy_input(model, observation), dtype=np.float32)
            with th.no_grad():
                obs_tensor = th.as_tensor(network_input, device=agent.device).unsqueeze(0)
                if isinstance(agent, SAC):
                    action, log_prob = agent.actor.action_log_prob(obs_tensor)
                    log_probs.append(float(log_prob.item()))
                else:
                    action = agent.actor(obs_tensor)
            scaled_action = action.cpu().numpy()[0]
            observation, reward, terminated, truncated, _ = env.step(policy.unscale_action(scaled_action))
            inputs.append(network_input)
            actions.append(scaled_action)
            rewards.append(float(reward))
            # A task without a time limit would never end here.
            done = terminated or truncated or len(rewards) >= MAX_EPISODE_STEPS
        n_episodes += 1
        if isinstance(agent, SAC):
            returns = soft_returns_to_go(np.array(rewards), np.array(log_probs), _ent_coef(agent), agent.gamma)
        else:
            returns = discounted_returns_to_go(np.array(rewards), agent.gamma)
        kept = min(len(rewards), max_steps_per_episode)
        with th.no_grad():
            obs_batch = th.as_tensor(np.stack(inputs[:kept]), device=agent.device)
            action_batch = th.as_tensor(np.stack(actions[:kept]), device=agent.device)
            q = th.min(th.cat(agent.critic(obs_batch, action_batch), dim=1), dim=1).values
        q_values.append(q.cpu().numpy().astype(np.float64))
        mc_returns.append(returns[:kept])
        observation, _ = env.reset()
    return QBias(np.concatenate(q_values), np.concatenate(mc_returns), n_episodes)


class QBiasCallback(BaseCallback):
    """Every ``eval_freq`` env steps, log the critic's bias on fresh episodes (DESIGN.md section 7).

    Logged under ``bias/``: ``mean`` (Q - MC return), ``normalized`` (mean of ``bias / max(|MC return|, 10)``),
    ``q_mean``, ``mc_return_mean``, ``mc_return_abs_mean``, ``redq_normalized`` and ``redq_normalized_std`` (REDQ's:
    per-state bias over the mean ``|MC return|``, its mean and std), ``n_states``, ``n_episodes``. The episodes run
    on a separate copy of the training task (its spec without the wrappers, so no reward wrapper changes the
    return), seeded from ``seed`` so every measurement sees new starts.
    For ERSAC, the MC return is that of the env reward, while its critic is trained on ``r + eta r^p``:
    compare ``q_mean`` across algorithms with that in mind.

    :param eval_freq: measure every this many env steps
    :param n_states: states per measurement (about)
    :param max_steps_per_episode: states taken from the start of each episode
    :param max_episodes: cap on episodes per measurement (early policies end episodes fast)
    :param seed: seed of the first measurement's first episode
    """

    def __init__(
        self,
        eval_freq: int = 5000,
        n_states: int = 1000,
        max_steps_per_episode: int = 350,
        max_episodes: int = 100,
        seed: int = 10_000,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if eval_freq < 1 or n_states < 1 or max_steps_per_episode < 1 or max_episodes < 1:
            raise ValueError(
                "QBiasCallback: eval_freq, n_states, max_steps_per_episode and max_episodes must be positive integers."
            )
        self.eval_freq = eval_freq
        self.n_states = n_states
        self.max_steps_per_episode = max_steps_per_episode
        self.max_episodes = max_episodes
        self.seed = seed
        self.env: gym.Env | None = None
        self._last_measured = 0
        self._n_measurements = 0

    def _init_callback(self) -> None:
        _agent(self.model)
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
            )
            self._n_measurements += 1
            # SB3 writes the step only in its own dumps; the CSV rows of this one need it too.
            self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
            self.logger.record("bias/mean", bias.mean)
            self.logger.record("bias/normalized", bias.normalized)
            self.logger.record("bias/q_mean", float(bias.q_values.mean()))
            self.logger.record("bias/mc_return_mean", float(bias.mc_returns.mean()))
            self.logger.record("bias/mc_return_abs_mean", float(np.abs(bias.mc_returns).mean()))
            redq_mean, redq_std = bias.redq_normalized
            self.logger.record("bias/redq_normalized", redq_mean)
            self.logger.record("bias/redq_normalized_std", redq_std)
            self.logger.record("bias/n_states", len(bias.q_values))
            self.logger.record("bias/n_episodes", bias.n_episodes)
            if self.verbose:
                print(f"Q-bias at {self.num_timesteps} steps: {bias.mean:.2f} (normalised {bias.normalized:.3f})")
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
