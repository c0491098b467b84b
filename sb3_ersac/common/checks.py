"""Argument checks shared by ERSAC, EMAC and their replay buffers: each refusal is one sentence that
says what is wrong and what to do."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize


def check_box_spaces(algo: str, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise one clear sentence unless both spaces are flat ``Box`` spaces."""
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"{algo} needs a Box action space; got {action_space}. Use SB3's DQN or PPO for discrete actions.")
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(
            f"{algo} needs a Box observation space; got {observation_space}. "
            "Flatten Dict/Discrete observations with a gymnasium wrapper (e.g. FlattenObservation) first."
        )
    if len(observation_space.shape) != 1:
        raise ValueError(
            f"{algo} needs flat vector observations; got shape {observation_space.shape} (images are not supported). "
            "Wrap the env with gymnasium.wrappers.FlattenObservation or use a vector-state version of the task."
        )


def check_number(name: str, value: Any, low: float = -math.inf, high: float = math.inf) -> None:
    """Raise one sentence unless ``value`` is a finite real number in ``[low, high]``."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or not low <= value <= high:
        if math.isfinite(low) and math.isfinite(high):
            bounds = f" in [{low:g}, {high:g}]"
        elif math.isfinite(low):
            bounds = f" of at least {low:g}"
        else:
            bounds = ""
        raise ValueError(f"{name} must be a finite number{bounds}; got {value!r}.")


def check_memory_usage(algo: str, optimize_memory_usage: bool) -> None:
    """The memory needs every next observation, which SB3's memory-optimised buffer does not keep."""
    if optimize_memory_usage:
        raise ValueError(
            f"{algo} does not support optimize_memory_usage=True: the memory needs every next observation. "
            "Set optimize_memory_usage=False."
        )


def check_positive_number(name: str, value: Any) -> None:
    """Raise one sentence unless ``value`` is a real number above 0 and finite (a reward factor)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number; got {value!r}.")


def derives_from_contrib(cls: type, names: tuple[str, ...]) -> bool:
    """Whether ``cls`` derives from one of sb3-contrib's algorithms named ``names``, without importing sb3-contrib
    (an optional dependency)."""
    return any(base.__name__ in names and base.__module__.startswith("sb3_contrib") for base in cls.__mro__)


def check_positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer of at least 1; got {value!r}.")


def check_bool(name: str, value: Any) -> None:
    """A switch must be a bool: ``"no"`` or ``"False"`` would read as True."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False; got {value!r} ({type(value).__name__}).")


def check_neighbors_fit(algo: str, n_neighbors: Any, buffer_size: int) -> None:
    """K neighbours must fit in the memory, which holds at most ``buffer_size`` transitions."""
    check_positive_int("n_neighbors", n_neighbors)
    if n_neighbors > buffer_size:
        raise ValueError(
            f"{algo} got n_neighbors={n_neighbors} but buffer_size={buffer_size}: the episodic memory holds at most "
            f"{buffer_size} transitions, so most neighbours would always be missing. Use n_neighbors <= buffer_size."
        )


def check_finite_observation(who: str, observation: Any, purpose: str = "act on") -> None:
    """Refuse a NaN or infinite observation: as a memory key it would poison retrieval, and the networks would
    fail deep inside torch."""
    array = np.asarray(observation)
    if array.dtype.kind in "fc" and not np.isfinite(array).all():
        raise ValueError(
            f"{who} got an observation with NaN or inf values to {purpose}, which would poison the episodic memory's "
            "keys: find where it comes from with SB3's VecCheckNan wrapper (VecCheckNan(env, raise_exception=True))."
        )


def check_vec_normalize(algo: str, env: GymEnv | None) -> None:
    """Refuse observation normalisation: keys are computed on raw observations."""
    vec_normalize = unwrap_vec_normalize(env) if isinstance(env, VecEnv) else None
    if vec_normalize is not None and vec_normalize.norm_obs:
        raise ValueError(
            f"{algo} does not support VecNormalize(norm_obs=True): memory keys are computed on raw observations. "
            "Use VecNormalize(env, norm_obs=False, norm_reward=True) or no VecNormalize."
        )


def check_off_policy_options(
    algo: str, n_steps: int, optimize_memory_usage: bool, replay_buffer_class: Any, required: type
) -> None:
    if n_steps != 1:
        raise ValueError(
            f"{algo} does not support n_steps={n_steps}: the episodic memory uses one-step transitions. Set n_steps=1."
        )
    check_memory_usage(algo, optimize_memory_usage)
    if replay_buffer_class is not None and not (
        isinstance(replay_buffer_class, type) and issubclass(replay_buffer_class, required)
    ):
        raise ValueError(
            f"{algo} needs an episodic replay buffer; got replay_buffer_class={replay_buffer_class!r}. "
            f"Leave replay_buffer_class=None (it defaults to {required.__name__}) or pass a subclass of it."
        )


def check_no_memory_override(
    algo: str, names: tuple[str, ...], custom_objects: dict | None, kwargs: dict, saved: dict[str, Any]
) -> None:
    """``load`` must not change a setting the saved memory was built with: the two would disagree. A value equal to
    the saved one (rl-zoo3's ``-i`` passes the config's settings to ``load``) changes nothing and passes."""
    for source in (custom_objects or {}, kwargs):
        for name in names:
            if name in source and (name not in saved or not _same_value(source[name], saved[name])):
                raise ValueError(
                    f"{algo}.load cannot override {name!r} (saved {saved.get(name)!r}, given {source[name]!r}): the "
                    "saved episodic memory was built with the saved value, and the model and its memory would "
                    f"disagree. Load without it, or train a new {algo} with that setting."
                )


def _same_value(given: Any, saved: Any) -> bool:
    # 1 and 1.0 are the same eta; True and 1 are not the same use_past_state
    if isinstance(given, bool) or isinstance(saved, bool):
        return type(given) is type(saved) and given == saved
    return bool(given == saved)


def check_same_settings(path: Any, saved: dict[str, Any], model: dict[str, Any]) -> None:
    """A replay buffer loaded into a model must have been saved with the model's memory settings."""
    for name, value in model.items():
        if saved.get(name) != value:
            raise ValueError(
                f"{path} was saved with {name}={saved.get(name)!r}, but this model has {name}={value!r}: a model and "
                f"its episodic memory must agree. Load it into a model built with {name}={saved.get(name)!r}."
            )
