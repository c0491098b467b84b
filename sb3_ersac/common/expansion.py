"""``EpisodicExpansion``: the expanded state-reward space for any SB3 off-policy actor-critic.

The paper's expansion is three parts, none of which needs SAC: the episodic replay buffer (expanded
observations ``s^e = [s ; s^p]`` and rewards ``r^e = r + eta * r^p`` in SB3's usual ``ReplayBufferSamples``),
the past-state features extractor, and the act-time expansion in ``predict``. This mixin adds the three to an
algorithm whose ``train()`` reads observations only through its actor and critic networks, so the algorithm's
own losses run unchanged:

.. code-block:: python

    class ERTD3(EpisodicExpansion, TD3):
        policy_aliases = {"MlpPolicy": TD3Policy}

ERSAC, ERTD3, ERTQC and ERCrossQ are built this way. Any other base is refused at class creation in one
sentence that says why (:data:`SUPPORTED_BASES`).
"""

from __future__ import annotations

import io
import json
import pathlib
import warnings
import zipfile
from collections.abc import Iterable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import open_path
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import is_vectorized_observation

from sb3_ersac.common.buffers import EpisodicReplayBuffer, restore_memory_of_loaded_buffer
from sb3_ersac.common.checks import (
    check_bool,
    check_box_spaces,
    check_finite_observation,
    check_neighbors_fit,
    check_no_memory_override,
    check_off_policy_options,
    check_positive_int,
    check_same_settings,
    check_vec_normalize,
    derives_from_contrib,
)
from sb3_ersac.common.memory import EpisodicMemory
from sb3_ersac.common.past_block import PastStateExtractor
from sb3_ersac.common.retrieval import RETRIEVAL_BUFFER_KWARGS, EpisodicRetrieval, retrieval_settings

SelfExpansion = TypeVar("SelfExpansion", bound="EpisodicExpansion")

# What the saved memory was built with: load cannot override these.
MEMORY_SETTINGS = (
    "eta", "n_neighbors", "key_dim", "trajectory_length", "return_horizon", "neighbor_weighting", "reward_key",
    "use_past_state", "past_features_dim", "buffer_size",
)  # fmt: skip
# Not ".pth": SB3 loads every .pth member of the archive as module parameters.
MEMORY_FILE = "episodic_memory.pt"
# The bases whose train() reads observations only through the actor and the critics (and whose policies take a
# features_extractor_class): SB3's SAC and TD3 (DDPG is a TD3), sb3-contrib's TQC and CrossQ.
SUPPORTED_BASES: tuple[tuple[str, str], ...] = (
    ("stable_baselines3", "SAC"),
    ("stable_baselines3", "TD3"),
    ("sb3_contrib", "TQC"),
    ("sb3_contrib", "CrossQ"),
)


def _base_algorithm(cls: type) -> type | None:
    """The first class after :class:`EpisodicExpansion` in ``cls``'s MRO that is an SB3 algorithm."""
    mro = cls.__mro__
    after = mro[mro.index(EpisodicExpansion) + 1 :]
    return next((base for base in after if base is not OffPolicyAlgorithm and hasattr(base, "learn")), None)


class EpisodicExpansion(OffPolicyAlgorithm):
    """Mixin (list it before the base algorithm) that gives an off-policy actor-critic ERSAC's episodic memory.

    Every argument but the memory's below is the base algorithm's, passed on unchanged (its defaults too).

    :param policy: The policy model to use (``"MlpPolicy"``)
    :param env: The environment to learn from (if registered in Gym, can be str)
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
    :param base_kwargs: the base algorithm's arguments (``replay_buffer_class`` must be ``None`` or a subclass of
        :class:`~sb3_ersac.common.buffers.EpisodicReplayBuffer`; ``n_steps`` 1; ``optimize_memory_usage`` False)
    """

    replay_buffer: EpisodicReplayBuffer
    retrieval: EpisodicRetrieval  # memory, search, layout and weighting: what acting and sampling read
    # the logger prefix of the retrieval statistics (``<prefix>/reward_scale``, ...)
    log_prefix: ClassVar[str] = "ersac"

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        base = _base_algorithm(cls)
        if base is None or issubclass(base, (SAC, TD3)) or derives_from_contrib(base, ("TQC", "CrossQ")):
            return
        if not issubclass(base, OffPolicyAlgorithm):
            why = "it is on-policy: it has no replay buffer for the episodic memory to live in"
        else:
            why = "its train() is not known to read observations only through an actor and critics with features extractors"
        names = ", ".join(name for _, name in SUPPORTED_BASES)
        raise TypeError(f"EpisodicExpansion cannot extend {base.__name__}: {why}. It extends {names} and their subclasses.")

    def __init__(
        self,
        policy: Any,
        env: GymEnv | str,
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
        **base_kwargs: Any,
    ) -> None:
        name = type(self).__name__
        check_bool("use_past_state", use_past_state)
        check_positive_int("past_features_dim", past_features_dim)
        replay_buffer_class = base_kwargs.get("replay_buffer_class")
        check_off_policy_options(
            name,
            base_kwargs.get("n_steps", 1),
            base_kwargs.get("optimize_memory_usage", False),
            replay_buffer_class,
            EpisodicReplayBuffer,
        )
        env = maybe_make_env(env, base_kwargs.get("verbose", 0))
        if env is not None:
            check_box_spaces(name, env.observation_space, env.action_space)
            check_vec_normalize(name, env)
        base_kwargs["replay_buffer_class"] = replay_buffer_class or EpisodicReplayBuffer
        base_kwargs["_init_setup_model"] = False  # the base's: the model is set up below, with the memory
        super().__init__(policy, env, **base_kwargs)
        check_neighbors_fit(name, n_neighbors, self.buffer_size)
        if isinstance(eta, (int, float)) and eta < 0:
            warnings.warn(
                f"{name} got eta={eta}: a negative weight subtracts the neighbours' returns from the reward, which is "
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
        name = type(self).__name__
        check_box_spaces(name, self.observation_space, self.action_space)
        if self.replay_buffer is None:
            buffer_kwargs = dict(self.replay_buffer_kwargs)
            retrieval_kwargs = {key: buffer_kwargs.pop(key) for key in RETRIEVAL_BUFFER_KWARGS if key in buffer_kwargs}
            # SB3's buffer keeps buffer_size // n_envs rows per env column; the memory has the same slots.
            self.retrieval = EpisodicRetrieval.build(
                max(self.buffer_size // self.n_envs, 1),
                self.n_envs,
                int(np.prod(self.observation_space.shape)),
                int(np.prod(self.action_space.shape)),
                key_dim=self.key_dim,
                gamma=self.gamma,
                seed=self.seed,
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
        self.policy_kwargs = {**self.policy_kwargs, **self._past_state_extractor_kwargs()}
        # Only the policy sees s^e; SB3's env checks and the buffer keep the env's space.
        env_observation_space = self.observation_space
        self.observation_space = self.retrieval.layout.expanded_space()
        try:
            super()._setup_model()
        finally:
            self.observation_space = env_observation_space

    def _past_state_extractor_kwargs(self) -> dict[str, Any]:
        """The policy's ``features_extractor_class`` and ``_kwargs``: a :class:`PastStateExtractor` that composes
        the user's extractor, if one is named, of the env observation with the past-state encoder."""
        layout = self.retrieval.layout
        extractor_kwargs: dict[str, Any] = {
            "obs_dim": layout.obs_dim,
            "action_dim": layout.action_dim,
            "n_neighbors": layout.n_neighbors,
            "trajectory_length": layout.trajectory_length,
            "past_features_dim": self.past_features_dim,
            "env_observation_space": self.observation_space,
        }
        extractor = self.policy_kwargs.get("features_extractor_class", FlattenExtractor)
        user_kwargs = dict(self.policy_kwargs.get("features_extractor_kwargs") or {})
        if not (isinstance(extractor, type) and issubclass(extractor, BaseFeaturesExtractor)):
            raise ValueError(
                f"{type(self).__name__} got features_extractor_class={extractor!r}; pass a subclass of SB3's "
                "BaseFeaturesExtractor (it encodes the env observation, beside the past-state encoder)."
            )
        if issubclass(extractor, PastStateExtractor):  # a model saved with its composed extractor, or a subclass
            return {"features_extractor_class": extractor, "features_extractor_kwargs": {**extractor_kwargs, **user_kwargs}}
        extractor_kwargs.update(observation_extractor_class=extractor, observation_extractor_kwargs=user_kwargs)
        return {"features_extractor_class": PastStateExtractor, "features_extractor_kwargs": extractor_kwargs}

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        check_vec_normalize(type(self).__name__, env)
        super().set_env(env, force_reset)

    def expand_observation(self, observation: np.ndarray) -> np.ndarray:
        """``s^e`` for env observations of shape ``(obs_dim,)`` or ``(n, obs_dim)``."""
        if isinstance(observation, dict):
            raise ValueError(f"{type(self).__name__} expects flat Box observations; got a dict.")
        observation = np.asarray(observation, dtype=np.float32)
        # SB3's own check, against the env's space: wrong shapes get SB3's "Unexpected observation shape"
        vectorized = is_vectorized_observation(observation, self.observation_space)
        if self.retrieval.memory.n_slots == 0 and not self._warned_empty_memory:
            warnings.warn(
                f"{type(self).__name__}'s episodic memory is empty: acting with an all-masked past-state block.",
                stacklevel=3,
            )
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
        if not isinstance(observation, dict):  # a dict gets its own sentence from expand_observation
            check_finite_observation(type(self).__name__, observation)
        if self.use_past_state:
            observation = self.expand_observation(observation)  # type: ignore[arg-type]
        return self.policy.predict(observation, state, episode_start, deterministic)

    def learn(
        self: SelfExpansion,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfExpansion:
        """The base algorithm's ``learn``; TensorBoard runs are named after this class (``ERSAC_<n>``, ...), so
        they stand apart from the base algorithm's."""
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name or type(self).__name__,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        self._record_retrieval_statistics()

    def _record_retrieval_statistics(self) -> None:
        for name, value in self.replay_buffer.pop_retrieval_stats().items():
            self.logger.record(f"{self.log_prefix}/{name}", value)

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
        cls: type[SelfExpansion],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs,
    ) -> SelfExpansion:
        """Load like SB3 and restore the saved episodic memory, so the model acts as before saving.

        The memory's settings (``eta``, ``n_neighbors``, ``key_dim``, ...) and ``buffer_size`` cannot be
        changed here, through ``custom_objects`` or keyword arguments: the saved memory has its own. Values equal to
        the saved ones pass (rl-zoo3's ``-i`` hands the config's settings to ``load``)."""
        # Read the memory first: a zip without one (a stock SAC model, say) gets this sentence, not a TypeError
        with open_path(path, "r", verbose=0, suffix="zip") as file:
            with zipfile.ZipFile(file) as archive:
                if MEMORY_FILE not in archive.namelist():
                    raise ValueError(
                        f"{path} has no {MEMORY_FILE}: it was not saved by {cls.__name__}.save (a model of its base "
                        "algorithm, say), so it cannot act with a memory. Load it with the class that saved it."
                    )
                # the memory settings are plain JSON values in SB3's "data" member
                saved = json.loads(archive.read("data")) if "data" in archive.namelist() else {}
                check_no_memory_override(cls.__name__, MEMORY_SETTINGS, custom_objects, kwargs, saved)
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
        memory = EpisodicMemory.from_state_dict(state)
        rows = self.replay_buffer.buffer_size
        if (memory.capacity, memory.n_columns) != (rows, self.n_envs):  # loaded for another n_envs
            memory = memory.relaid(rows, self.n_envs)
        # the saved rows refill the new buffer, which goes on writing after them; the retrieval reads it
        self.replay_buffer.set_memory(memory)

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
