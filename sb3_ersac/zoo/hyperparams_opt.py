"""Optuna search spaces of sb3-ersac's algorithms, for ``python -m rl_zoo3.train --algo ersac -optimize``.

Two spaces, picked per run with ``-params "search_space:'full'"`` (the default) or ``"search_space:'memory'"``
(read by :mod:`sb3_ersac.zoo`, which records the space in every trial's user attribute ``search_space``):

- ``full``: ERSAC searches SAC's space (rl-zoo3's ``sample_sac_params``: gamma, batch size, learning rate,
  train frequency, tau, network size) plus ``eta``, ``n_neighbors``, ``trajectory_length`` and ``key_dim``.
  EMAC, ER-TD3 and ER-TQC get the space of the algorithm they derive from (TD3's, with its action noise; TQC's;
  SAC's for a SAC subclass) plus whichever memory parameters of :data:`MEMORY_PARAMETERS` their constructor
  accepts (EMAC: ``alpha``, ``n_neighbors``, ``key_dim``, ``return_priority``; ER-TD3 and ER-TQC: ERSAC's four).
  ER-CrossQ has no full space: rl-zoo3 has no CrossQ space.
- ``memory``: the episodic knobs alone (:data:`EPISODIC_PARAMETERS`, those the constructor accepts), every
  setting the base algorithm shares with SAC, TD3, ... fixed by the config: a like-for-like comparison with the
  base algorithm run on the same config. Every algorithm of the package has it, ER-CrossQ included.

rl-zoo3 is imported inside the functions: this module is loaded while rl-zoo3 itself is importing.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterable
from typing import Any

import optuna

Sampler = Callable[[optuna.Trial, int, int, dict], dict[str, Any]]

ERSAC_PARAMETERS = ("eta", "n_neighbors", "trajectory_length", "key_dim")
# Every memory parameter of the full space; an algorithm gets those its constructor accepts.
MEMORY_PARAMETERS = (*ERSAC_PARAMETERS, "alpha", "return_priority")
# The episodic knobs of the ``memory`` space (ERSAC's and the expansion's constructor names; EMAC's for EMAC).
EPISODIC_PARAMETERS = (
    *ERSAC_PARAMETERS, "past_features_dim", "neighbor_weighting", "temperature", "return_horizon", "alpha",
    "return_priority",
)  # fmt: skip
SEARCH_SPACES = ("full", "memory")
# The trial user attribute that holds the space a trial was sampled from (set by sb3_ersac.zoo's objective).
SEARCH_SPACE_ATTRIBUTE = "search_space"


def sample_memory_params(
    trial: optuna.Trial, parameters: Iterable[str] = ERSAC_PARAMETERS, eta_high: float = 1.5
) -> dict[str, Any]:
    """The episodic memory's search space (only the names in ``parameters``), as sampled (see :func:`episodic_kwargs`)."""
    suggestions = {
        # ERSAC's past-reward weight. Paper: 0.25 (Hopper) to 1.0 (LunarLanderContinuous), 2.0 in its Fig. 6.
        "eta": lambda: trial.suggest_float("eta", 0.0, eta_high),
        "n_neighbors": lambda: trial.suggest_int("n_neighbors", 1, 8),
        "trajectory_length": lambda: trial.suggest_int("trajectory_length", 1, 5),
        "key_dim": lambda: trial.suggest_categorical("key_dim", [4, 8, 10, 16, 32]),
        "past_features_dim": lambda: trial.suggest_categorical("past_features_dim", [16, 32, 64, 128]),
        # None: trajectory_length steps
        "return_horizon": lambda: trial.suggest_categorical("return_horizon", [None, 1, 3, 5, 10, 20, "episode"]),
        "neighbor_weighting": lambda: trial.suggest_categorical("neighbor_weighting", ["softmin", "inverse", "uniform"]),
        # EMAC: weight of the memory term in the critic loss, and return-prioritised sampling.
        "alpha": lambda: trial.suggest_float("alpha", 0.0, 0.5),
        "return_priority": lambda: trial.suggest_float("return_priority", 0.0, 0.5),
    }
    wanted = set(parameters)
    sampled = {name: suggest() for name, suggest in suggestions.items() if name in wanted}
    # softmin's temperature: per query, the mean of its neighbour distances (scale-free), or a fixed one
    if sampled.get("neighbor_weighting") == "softmin" and "temperature" in wanted:
        if not trial.suggest_categorical("auto_temperature", [True, False]):
            sampled["temperature"] = trial.suggest_float("temperature", 1e-2, 1e2, log=True)
    return sampled


def sample_episodic_params(trial: optuna.Trial, parameters: Iterable[str] = EPISODIC_PARAMETERS) -> dict[str, Any]:
    """The ``memory`` space: model kwargs for the episodic knobs named in ``parameters``, nothing else."""
    return episodic_kwargs(sample_memory_params(trial, parameters, eta_high=2.0))


def episodic_kwargs(params: dict[str, Any]) -> dict[str, Any]:
    """Sampled episodic parameters -> model kwargs: ERSAC takes a fixed softmin temperature from
    ``replay_buffer_kwargs`` (it has no constructor argument for it)."""
    kwargs = {name: value for name, value in params.items() if name != "auto_temperature"}
    if "temperature" in kwargs:
        kwargs["replay_buffer_kwargs"] = {"temperature": kwargs.pop("temperature")}
    return kwargs


def sample_ersac_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Sampler for ERSAC: rl-zoo3's SAC search space plus ``eta``, ``n_neighbors``, ``trajectory_length``, ``key_dim``."""
    from rl_zoo3.hyperparams_opt import sample_sac_params

    hyperparams = sample_sac_params(trial, n_actions, n_envs, additional_args)
    hyperparams.update(sample_memory_params(trial))
    return hyperparams


def convert_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Trial parameters -> model kwargs (``--trial-id``): rl-zoo3's off-policy converter for a ``full`` trial, whose
    memory params pass through; a ``memory`` trial holds its episodic knobs alone."""
    from rl_zoo3.hyperparams_opt import convert_offpolicy_params

    if "one_minus_gamma" not in sampled_params:  # a "memory" trial
        return episodic_kwargs(sampled_params)
    return convert_offpolicy_params(sampled_params)


def _base_sampler_name(algorithm: type) -> str | None:
    """rl-zoo3's sampler of the algorithm ``algorithm`` derives from; None where rl-zoo3 has none (CrossQ)."""
    from stable_baselines3 import DDPG, SAC, TD3

    if issubclass(algorithm, SAC):
        return "sample_sac_params"
    if issubclass(algorithm, (TD3, DDPG)):
        return "sample_td3_params"
    from sb3_ersac.common.checks import derives_from_contrib

    if derives_from_contrib(algorithm, ("TQC",)):
        return "sample_tqc_params"
    return None


def make_sampler(algorithm: type) -> Sampler | None:
    """The ``full`` sampler of an off-policy algorithm of sb3-ersac (EMAC, ER-TD3, ER-TQC): its base algorithm's space
    plus its memory parameters. None for ER-CrossQ: rl-zoo3 has no CrossQ search space to start from."""
    base_name = _base_sampler_name(algorithm)
    if base_name is None:
        return None
    accepted = [name for name in MEMORY_PARAMETERS if name in inspect.signature(algorithm).parameters]

    def sampler(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
        import rl_zoo3.hyperparams_opt

        hyperparams = getattr(rl_zoo3.hyperparams_opt, base_name)(trial, n_actions, n_envs, additional_args)
        hyperparams.update(sample_memory_params(trial, accepted))
        return hyperparams

    sampler.__name__ = sampler.__qualname__ = f"sample_{algorithm.__name__.lower()}_params"
    sampler.__doc__ = f"Sampler for {algorithm.__name__}: rl-zoo3's {base_name} plus {', '.join(accepted) or 'nothing'}."
    return sampler


def with_search_spaces(name: str, algorithm: type, full: Sampler | None) -> Sampler:
    """The sampler rl-zoo3 calls for ``--algo name``: ``full`` or the ``memory`` space, as the trial's
    ``search_space`` user attribute says (``full`` when it has none)."""
    episodic = [parameter for parameter in EPISODIC_PARAMETERS if parameter in inspect.signature(algorithm).parameters]
    if "neighbor_weighting" in episodic:
        episodic.append("temperature")  # softmin's, through replay_buffer_kwargs

    def sampler(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
        space = trial.user_attrs.get(SEARCH_SPACE_ATTRIBUTE, "full")
        if space == "memory":
            return sample_episodic_params(trial, episodic)
        if full is None:
            raise ValueError(
                f"rl-zoo3 has no search space for the base algorithm of {algorithm.__name__}: tune its episodic "
                "memory alone with -params \"search_space:'memory'\"."
            )
        return full(trial, n_actions, n_envs, additional_args)

    sampler.__name__ = sampler.__qualname__ = f"sample_{name}_params"
    sampler.__doc__ = f"Sampler for {algorithm.__name__}: the full space, or its memory alone ({', '.join(episodic)})."
    return sampler


# --trial-id: every algorithm of sb3-ersac is off-policy, so rl-zoo3's off-policy converter serves them all.
CONVERTERS: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
    name: convert_params for name in ("ersac", "emac", "ertd3", "ertqc", "ercrossq")
}


def samplers(algorithms: dict[str, type]) -> dict[str, Sampler]:
    """Samplers for the algorithms available now (``sb3_ersac.zoo.algorithms()``)."""
    return {
        name: with_search_spaces(name, algorithm, sample_ersac_params if name == "ersac" else make_sampler(algorithm))
        for name, algorithm in algorithms.items()
    }
