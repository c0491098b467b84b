"""ERSAC: Soft Actor-Critic with an episodic memory that expands its state and reward.

Liang, Zhang and Liu, "Episodic Reinforcement Learning with Expanded State-reward Space".
"""

from __future__ import annotations

import io
import pathlib
import warnings
import zipfile
from collections.abc import Iterable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import open_path
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import is_vectorized_observation

from sb3_ersac.common.buffers import EpisodicReplayBuffer, restore_memory_of_loaded_buffer
from sb3_ersac.common.checks import (
    check_box_spaces,
    check_no_memory_override,
    check_off_policy_options,
    check_same_settings,
    check_vec_normalize,
)
from sb3_ersac.common.memory import EpisodicMemory
from sb3_ersac.common.retrieval import RETRIEVAL_BUFFER_KWARGS, EpisodicRetrieval, retrieval_settings
from sb3_ersac.ersac.policies import ERSACPolicy, PastStateExtractor

SelfERSAC = TypeVar("SelfERSAC", bound="ERSAC")

# What the saved memory was built with: load cannot override these.
MEMORY_SETTINGS = (
    "eta", "n_neighbors", "key_dim", "trajectory_length", "return_horizon", "neighbor_weighting", "reward_key",
    "use_past_state", "past_features_dim", "buffer_size",
)  # fmt: skip
# Not ".pth": SB3 loads every .pth member of the archive as module parameters.
MEMORY_FILE = "episodic_memory.pt"


class ERSAC(SAC):
    """
    Episodic control with an expanded state-reward space, on top of SB3's SAC.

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
    replay_buffer: EpisodicReplayBuffer
    retrieval: EpisodicRetrieval  # memory, search, layout and weighting: what acting and sampling read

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
        check_off_policy_options("ERSAC", n_steps, optimize_memory_usage, replay_buffer_class, EpisodicReplayBuffer)
        env = maybe_make_env(env, verbose)
        if env is not None:
            check_box_spaces("ERSAC", env.observation_space, env.action_space)
            check_vec_normalize("ERSAC", env)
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
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class or EpisodicReplayBuffer,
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
            _init_setup_model=False,
        )
        if isinstance(eta, (int, float)) and eta < 0:
            warnings.warn(
                f"ERSAC got eta={eta}: a negative weight subtracts the neighbours' returns from the reward, which is "
                "almost surely not meant (the paper uses 0.25 to 1). Use eta >= 0.",
                stacklevel=2,
            )
        self.eta = eta
        self.n_neighbors = n_neighbors
        self.key_dim = key_dim
        self.trajectory_length = trajectory_length
        self.return_horizon = return_horizon
        self.neighbor_weighting = neighbor_weighting
        self.reward_key = reward_key
        self.use_past_state = use_past_state
        self.past_features_dim = past_features_dim
        self._warned_empty_memory = False
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        check_box_spaces("ERSAC", self.observation_space, self.action_space)
        if self.replay_buffer is None:
            buffer_kwargs = dict(self.replay_buffer_kwargs)
            retrieval_kwargs = {name: buffer_kwargs.pop(name) for name in RETRIEVAL_BUFFER_KWARGS if name in buffer_kwargs}
            # SB3's buffer keeps buffer_size // n_envs rows per env column; the memory has the same slots.
            self.retrieval = EpisodicRetrieval.build(
                max(self.buffer_size // self.n_envs, 1),
                self.n_envs,
                int(np.prod(self.observation_space.shape)),
                int(np.prod(self.action_space.shape)),
                key_dim=self.key_dim,
                gamma=self.gamma,
                seed=self.seed,
                device=self.device,
                eta=self.eta,
                n_neighbors=self.n_neighbors,
                trajectory_length=self.trajectory_length,
                return_horizon=self.return_horizon,
                neighbor_weighting=self.neighbor_weighting,
                reward_key=self.reward_key,
                use_past_state=self.use_past_state,
                **retrieval_kwargs,
            )
            self.replay_buffer = self.replay_buffer_class(
                self.buffer_size,
                self.observation_space,
                self.action_space,
                device=self.device,
                n_envs=self.n_envs,
                optimize_memory_usage=self.optimize_memory_usage,
                retrieval=self.retrieval,
                **buffer_kwargs,
            )
        if not self.use_past_state:
            super()._setup_model()
            return
        extractor = self.policy_kwargs.get("features_extractor_class", PastStateExtractor)
        if not (isinstance(extractor, type) and issubclass(extractor, PastStateExtractor)):
            raise ValueError(
                f"ERSAC builds its policy on the expanded state, whose features extractor must be a PastStateExtractor; "
                f"got features_extractor_class={extractor!r}. Leave it out (use past_features_dim and net_arch), pass "
                "a subclass of PastStateExtractor, or set use_past_state=False to use any SAC extractor."
            )
        layout = self.retrieval.layout
        self.policy_kwargs = {
            "features_extractor_class": PastStateExtractor,
            "features_extractor_kwargs": {
                "obs_dim": layout.obs_dim,
                "action_dim": layout.action_dim,
                "n_neighbors": layout.n_neighbors,
                "trajectory_length": layout.trajectory_length,
                "past_features_dim": self.past_features_dim,
            },
            **self.policy_kwargs,
        }
        # Only the policy sees s^e; SB3's env checks and the buffer keep the env's space.
        env_observation_space = self.observation_space
        self.observation_space = layout.expanded_space()
        try:
            super()._setup_model()
        finally:
            self.observation_space = env_observation_space

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        check_vec_normalize("ERSAC", env)
        super().set_env(env, force_reset)

    def expand_observation(self, observation: np.ndarray) -> np.ndarray:
        """``s^e`` for env observations of shape ``(obs_dim,)`` or ``(n, obs_dim)``."""
        if isinstance(observation, dict):
            raise ValueError("ERSAC expects flat Box observations; got a dict.")
        observation = np.asarray(observation, dtype=np.float32)
        # SB3's own check, against the env's space: wrong shapes get SB3's "Unexpected observation shape"
        vectorized = is_vectorized_observation(observation, self.observation_space)
        if self.retrieval.memory.n_slots == 0 and not self._warned_empty_memory:
            warnings.warn("ERSAC's episodic memory is empty: acting with an all-masked past-state block.", stacklevel=3)
            self._warned_empty_memory = True
        expanded = self.retrieval.expand_observations(observation.reshape(-1, self.retrieval.layout.obs_dim))
        return expanded if vectorized else expanded[0]

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Get the action for an env observation, expanded with the episodic memory first."""
        if self.use_past_state:
            observation = self.expand_observation(observation)  # type: ignore[arg-type]
        return self.policy.predict(observation, state, episode_start, deterministic)

    def learn(
        self: SelfERSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "ERSAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfERSAC:
        """SAC's ``learn``; TensorBoard runs are named ``ERSAC_<n>``, so they stand apart from SAC's."""
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        for name, value in self.replay_buffer.pop_retrieval_stats().items():
            self.logger.record(f"ersac/{name}", value)

    def _excluded_save_params(self) -> list[str]:
        # the retrieval is saved as its own archive member (see save)
        return [*super()._excluded_save_params(), "_warned_empty_memory", "retrieval"]

    # --------------------------------------------------------------- save/load
    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """Save like SB3, plus the episodic memory that acting needs (``episodic_memory.pt``)."""
        archive_bytes = io.BytesIO()
        super().save(archive_bytes, exclude=exclude, include=include)
        with zipfile.ZipFile(archive_bytes, mode="a") as archive, archive.open(MEMORY_FILE, mode="w") as member:
            th.save(self.retrieval.memory.state_dict(), member)
        with open_path(path, "w", verbose=0, suffix="zip") as file:
            file.write(archive_bytes.getvalue())

    @classmethod
    def load(
        cls: type[SelfERSAC],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs,
    ) -> SelfERSAC:
        """Load like SB3 and restore the saved episodic memory, so the model acts as before saving.

        The memory's settings (``eta``, ``n_neighbors``, ``key_dim``, ...) and ``buffer_size`` cannot be
        overridden here, through ``custom_objects`` or keyword arguments: the saved memory has its own."""
        check_no_memory_override("ERSAC", MEMORY_SETTINGS, custom_objects, kwargs)
        # Read the memory first: a zip without one (a stock SAC model, say) gets this sentence, not a TypeError
        with open_path(path, "r", verbose=0, suffix="zip") as file:
            with zipfile.ZipFile(file) as archive:
                if MEMORY_FILE not in archive.namelist():
                    raise ValueError(
                        f"{path} has no {MEMORY_FILE}: it was not saved by ERSAC.save (a SAC model, say), so it "
                        "cannot act with a memory. Load it with the class that saved it."
                    )
                with archive.open(MEMORY_FILE) as member:
                    state = th.load(io.BytesIO(member.read()), map_location="cpu", weights_only=True)
            file.seek(0)
            model = super().load(file, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        model._restore_memory(state)
        return model

    def _restore_memory(self, state: dict) -> None:
        saved_size = state["capacity"] * state["n_columns"]
        if saved_size != max(self.buffer_size // state["n_columns"], 1) * state["n_columns"]:
            raise ValueError(
                f"The saved memory holds {saved_size} transitions, but the loaded model has buffer_size="
                f"{self.buffer_size}. Load with the saved buffer_size (do not override it)."
            )
        memory = EpisodicMemory.from_state_dict(state, self.device)
        rows = self.replay_buffer.buffer_size
        if (memory.capacity, memory.n_columns) != (rows, self.n_envs):  # loaded for another n_envs
            memory = memory.relaid(rows, self.n_envs)
        self.retrieval.memory = memory  # the buffer reads the same retrieval

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """Load a buffer saved by ``save_replay_buffer``, with its memory, which acting then uses too.

        Refused, and the model left as it was, if the buffer's memory settings differ from the model's."""
        previous = self.replay_buffer
        super().load_replay_buffer(path, truncate_last_traj)
        try:
            restore_memory_of_loaded_buffer(self, path, EpisodicReplayBuffer)
            # the model's own settings are those of the retrieval it had before the load
            check_same_settings(path, retrieval_settings(self.replay_buffer.retrieval), retrieval_settings(self.retrieval))
        except ValueError:
            self.replay_buffer = previous
            raise
        self.retrieval = self.replay_buffer.retrieval

