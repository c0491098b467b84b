"""Optuna search spaces of sb3-ersac's algorithms, for ``python -m rl_zoo3.train --algo ersac -optimize``.

ERSAC searches SAC's space (rl-zoo3's ``sample_sac_params``: gamma, batch size, learning rate,
train frequency, tau, network size) plus ``eta``, ``n_neighbors``, ``trajectory_length`` and
``key_dim``. EMAC, ER-TD3 and ER-TQC get the space of the algorithm they derive from (TD3's, with its
action noise; TQC's; SAC's for a SAC subclass) plus whichever memory parameters of
:data:`MEMORY_PARAMETERS` their constructor accepts (EMAC: ``alpha``, ``n_neighbors``, ``key_dim``,
``return_priority``; ER-TD3 and ER-TQC: ERSAC's four). ER-CrossQ has no sampler: rl-zoo3 has no CrossQ space.

rl-zoo3 is imported inside the functions: this module is loaded while rl-zoo3 itself is importing.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterable
from typing import Any

import optuna

Sampler = Callable[[optuna.Trial, int, int, dict], dict[str, Any]]

ERSAC_PARAMETERS = ("eta", "n_neighbors", "trajectory_length", "key_dim")
# Every memory parameter with a search space; an algorithm gets those its constructor accepts.
MEMORY_PARAMETERS = (*ERSAC_PARAMETERS, "alpha", "return_priority")


def sample_memory_params(trial: optuna.Trial, parameters: Iterable[str] = ERSAC_PARAMETERS) -> dict[str, Any]:
    """The episodic memory's search space (only the names in ``parameters``)."""
    suggestions = {
        # ERSAC's past-reward weight. Paper: 0.25 (Hopper) to 1.0 (LunarLanderContinuous).
        "eta": lambda: trial.suggest_float("eta", 0.0, 1.5),
        "n_neighbors": lambda: trial.suggest_int("n_neighbors", 1, 8),
        "trajectory_length": lambda: trial.suggest_int("trajectory_length", 1, 5),
        "key_dim": lambda: trial.suggest_categorical("key_dim", [4, 8, 10, 16, 32]),
        # EMAC: weight of the memory term in the critic loss, and return-prioritised sampling.
        "alpha": lambda: trial.suggest_float("alpha", 0.0, 0.5),
        "return_priority": lambda: trial.suggest_float("return_priority", 0.0, 0.5),
    }
    wanted = set(parameters)
    return {name: suggest() for name, suggest in suggestions.items() if name in wanted}


def sample_ersac_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Sampler for ERSAC: rl-zoo3's SAC search space plus ``eta``, ``n_neighbors``, ``trajectory_length``, ``key_dim``."""
    from rl_zoo3.hyperparams_opt import sample_sac_params

    hyperparams = sample_sac_params(trial, n_actions, n_envs, additional_args)
    hyperparams.update(sample_memory_params(trial))
    return hyperparams


def convert_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Trial parameters -> model kwargs (``--trial-id``): rl-zoo3's off-policy converter; memory params pass through."""
    from rl_zoo3.hyperparams_opt import convert_offpolicy_params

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
    """A sampler for an off-policy algorithm of sb3-ersac (EMAC, ER-TD3, ER-TQC): its base algorithm's space plus
    its memory parameters. None for ER-CrossQ: rl-zoo3 has no CrossQ search space to start from."""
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


# --trial-id: every algorithm of sb3-ersac is off-policy, so rl-zoo3's off-policy converter serves them all.
CONVERTERS: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
    name: convert_params for name in ("ersac", "emac", "ertd3", "ertqc", "ercrossq")
}


def samplers(algorithms: dict[str, type]) -> dict[str, Sampler]:
    """Samplers for the algorithms available now (``sb3_ersac.zoo.algorithms()``)."""
    found: dict[str, Sampler] = {}
    for name, algorithm in algorithms.items():
        if name == "ersac":
            found[name] = sample_ersac_params
        else:
            sampler = make_sampler(algorithm)
            if sampler is not None:
                found[name] = sampler
    return found
