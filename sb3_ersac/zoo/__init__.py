"""rl-zoo3 integration: ``python -m rl_zoo3.train --algo ersac`` (and ``emac``) after ``pip install sb3-ersac``.

rl-zoo3 has no plugin mechanism: ``--algo`` is checked against the dict ``rl_zoo3.utils.ALGOS``, the
default config is ``rl_zoo3/hyperparams/<algo>.yml`` and ``-optimize`` looks its sampler up in
``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER``. The start-up hook ``_sb3_ersac_zoo_hook`` (installed
with a ``.pth`` file) calls the three ``on_rl_zoo3_*`` functions below right after rl-zoo3 imports the
matching module; :func:`register` does the same explicitly (``python -m sb3_ersac.train``).

What changes in rl-zoo3, and only for sb3-ersac's algorithms:

- ``ALGOS["ersac"]``, ``ALGOS["emac"]``, ``ALGOS["ertd3"]`` and, with sb3-contrib, ``ALGOS["ertqc"]`` and
  ``ALGOS["ercrossq"]``;
- their optuna samplers and converters (:mod:`sb3_ersac.zoo.hyperparams_opt`);
- ``ExperimentManager``: with no ``--conf-file`` their config is sb3-ersac's packaged
  ``hyperparams/<algo>.yml``; with ``-optimize`` (or ``--trial-id``) and no ``--storage`` the study lives
  in a local optuna journal file, ``<log-folder>/<algo>/optuna.log`` (several worker processes may share it),
  named after the algorithm, the env and the tuning budget (``<algo>_<env>_n<steps>_eval<n>x<episodes>``,
  ``_memory`` for the memory-only space, plus a hash of ``-params``), so trials trained with different budgets
  or spaces never share a study, unless ``--study-name`` is given; ``--trial-id`` reads the one such study of
  its algorithm and env. ``-params "search_space:'memory'"`` (taken out of ``-params`` before the model sees
  it) searches the episodic knobs alone (:mod:`sb3_ersac.zoo.hyperparams_opt`).

A ``--conf-file``, ``--storage`` or ``--study-name`` given by the user always wins; stock algorithms
(``sac``, ``td3``, ...) behave exactly as without sb3-ersac.

This module imports nothing heavy at import time: rl-zoo3 calls into it while it is itself importing.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.util
import inspect
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any

__all__ = [
    "EXPERIMENT_MANAGER_ARGUMENTS",
    "RL_ZOO3_PATCHED",
    "TESTED_RL_ZOO3",
    "ZOO_ALGOS",
    "algorithms",
    "default_storage",
    "hyperparams_dir",
    "hyperparams_path",
    "on_rl_zoo3_exp_manager",
    "on_rl_zoo3_hyperparams_opt",
    "on_rl_zoo3_utils",
    "register",
]

# Every algorithm sb3-ersac may provide, with the module and class that implement it.
ZOO_ALGOS: dict[str, tuple[str, str]] = {
    "ersac": ("sb3_ersac.ersac", "ERSAC"),
    "emac": ("sb3_ersac.emac", "EMAC"),
    "ertd3": ("sb3_ersac.ertd3", "ERTD3"),
    "ertqc": ("sb3_ersac.ertqc", "ERTQC"),
    "ercrossq": ("sb3_ersac.ercrossq", "ERCrossQ"),
}

_PATCHED = "_sb3_ersac_patched"

# What the hooks below patch in rl-zoo3: module -> the names they use there (listed in docs/rl-zoo3.md).
# tests/test_zoo.py fails in one sentence if a new rl-zoo3 moves one of them.
TESTED_RL_ZOO3 = "2.9.2"
RL_ZOO3_PATCHED: dict[str, tuple[str, ...]] = {
    "rl_zoo3.utils": ("ALGOS",),
    "rl_zoo3.hyperparams_opt": ("HYPERPARAMS_SAMPLER", "HYPERPARAMS_CONVERTER"),
    "rl_zoo3.exp_manager": ("ExperimentManager",),
}
# The arguments of ExperimentManager.__init__ that on_rl_zoo3_exp_manager reads or fills in.
EXPERIMENT_MANAGER_ARGUMENTS = (
    "algo",
    "env_id",
    "log_folder",
    "config",
    "optimize_hyperparameters",
    "trial_id",
    "storage",
    "study_name",
    "n_timesteps",
    "n_evaluations",
    "n_eval_episodes",
    "hyperparams",
)


def hyperparams_dir() -> Path:
    """Folder of the packaged YAML configs (``ersac.yml``, ``sac.yml``, ``td3.yml``, ``ddpg.yml``, ``emac.yml``):
    ``sb3_ersac/hyperparams/``, package data of a wheel; in a checkout a link to the top-level ``hyperparams/``,
    where they are edited."""
    folder = Path(__file__).resolve().parent.parent / "hyperparams"
    if not (folder / "ersac.yml").is_file():
        raise FileNotFoundError(f"sb3-ersac's hyperparams folder {folder} has no ersac.yml: reinstall sb3-ersac.")
    return folder


def hyperparams_path(algo: str) -> Path:
    """Packaged rl-zoo3 config of ``algo`` (``"ersac"``, ``"sac"``, ``"td3"``, ``"ddpg"``, ``"emac"``)."""
    return hyperparams_dir() / f"{algo.lower()}.yml"


def algorithms() -> dict[str, type]:
    """The algorithms importable now: ``{"ersac": ERSAC}``, plus ``"emac"`` once :mod:`sb3_ersac.emac` exists."""
    found = {}
    for name, (module_name, class_name) in ZOO_ALGOS.items():
        try:
            if importlib.util.find_spec(module_name) is None:
                continue
        except ModuleNotFoundError:
            continue
        try:
            found[name] = getattr(importlib.import_module(module_name), class_name)
        except Exception as error:  # one broken algorithm must not hide the others
            warnings.warn(
                f"sb3-ersac: {module_name}.{class_name} is not usable ({error!r}); --algo {name} is unavailable.",
                RuntimeWarning,
                stacklevel=2,
            )
    return found


def default_storage(log_folder: str, algo: str) -> str:
    """The local optuna journal file of ``-optimize`` when no ``--storage`` is given (the folder is created):
    rl-zoo3 opens a ``--storage`` ending in ``.log`` as a ``JournalStorage``, which several worker processes can
    write at once."""
    folder = Path(log_folder, algo).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    return str(folder / "optuna.log")


def open_storage(storage: str) -> Any:
    """``storage`` as optuna takes it: a journal storage for a ``.log`` path (as rl-zoo3 reads ``--storage``),
    the URL itself otherwise (``sqlite:///...``, ``postgresql://user:pass@host/db``)."""
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    if storage.endswith(".log"):
        return JournalStorage(JournalFileBackend(storage))
    return storage


def tuning_study_name(
    algo: str,
    env_id: str,
    n_timesteps: int | None,
    n_evaluations: int | None,
    n_eval_episodes: int | None,
    hyperparams: dict | None,
    search_space: str = "full",
) -> str:
    """The default ``-optimize`` study: one per budget and search space, so trials trained with different budgets
    (``-n``, ``--n-evaluations``, ``--eval-episodes``, ``-params``) or sampled from different spaces are never
    compared. A budget left to rl-zoo3 (``n_timesteps <= 0``: the config's; ``None``: rl-zoo3's default) is named
    ``config`` / ``auto``."""
    steps = str(n_timesteps) if n_timesteps and n_timesteps > 0 else "config"
    evaluations = "auto" if n_evaluations is None else str(n_evaluations)
    episodes = "auto" if n_eval_episodes is None else str(n_eval_episodes)
    name = f"{algo}_{env_id}_n{steps}_eval{evaluations}x{episodes}"
    if search_space != "full":
        name += f"_{search_space}"
    if hyperparams:
        name += "_params" + hashlib.sha1(repr(sorted(hyperparams.items())).encode()).hexdigest()[:8]
    return name


def find_tuning_study(storage: str, algo: str, env_id: str) -> str:
    """The default study that ``--trial-id`` reads: the one ``-optimize`` study of ``algo`` on ``env_id`` in
    ``storage``; a clear error where there is none or several."""
    import optuna

    prefix = f"{algo}_{env_id}"
    names = [
        name for name in optuna.get_all_study_names(open_storage(storage)) if name == prefix or name.startswith(prefix + "_n")
    ]
    if len(names) == 1:
        return names[0]
    if not names:
        raise ValueError(
            f"--trial-id: {storage} holds no -optimize study of {algo} on {env_id}; run -optimize first, or pass"
            " --storage and --study-name of the study to read."
        )
    raise ValueError(
        f"--trial-id: {storage} holds several -optimize studies of {algo} on {env_id} ({', '.join(sorted(names))}),"
        " one per tuning budget; pass --study-name to say which."
    )


# --------------------------------------------------------------------------- hooks, one per rl-zoo3 module
def on_rl_zoo3_utils(module: ModuleType) -> None:
    """Add sb3-ersac's algorithms to ``rl_zoo3.utils.ALGOS`` (the dict ``--algo`` is checked against)."""
    for name, algorithm in algorithms().items():
        module.ALGOS.setdefault(name, algorithm)


def on_rl_zoo3_hyperparams_opt(module: ModuleType) -> None:
    """Register the optuna samplers (``-optimize``) and converters (``--trial-id``)."""
    from sb3_ersac.zoo.hyperparams_opt import CONVERTERS, samplers

    for name, sampler in samplers(algorithms()).items():
        module.HYPERPARAMS_SAMPLER.setdefault(name, sampler)
        module.HYPERPARAMS_CONVERTER.setdefault(name, CONVERTERS[name])


def on_rl_zoo3_exp_manager(module: ModuleType) -> None:
    """Default config (packaged YAML) and default optuna storage (local SQLite) for sb3-ersac's algorithms."""
    manager = module.ExperimentManager
    original = manager.__init__
    if getattr(original, _PATCHED, False):
        return
    signature = inspect.signature(original)

    @functools.wraps(original)
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        bound = signature.bind(self, *args, **kwargs)
        arguments = bound.arguments
        algo = arguments.get("algo")
        search_space = None
        if algo in ZOO_ALGOS:
            search_space = _take_search_space(arguments)
            if arguments.get("config") is None:
                arguments["config"] = str(hyperparams_path(algo))
            # -optimize, or training with the parameters of a trial (--trial-id) of the default study
            optimize = arguments.get("optimize_hyperparameters", False)
            if optimize or arguments.get("trial_id") is not None:
                env_id = str(arguments.get("env_id"))
                if arguments.get("storage") is None:
                    arguments["storage"] = default_storage(arguments.get("log_folder") or "logs", algo)
                if arguments.get("study_name") is None and optimize:
                    defaults = signature.parameters
                    arguments["study_name"] = tuning_study_name(
                        algo,
                        env_id,
                        arguments.get("n_timesteps", defaults["n_timesteps"].default),
                        arguments.get("n_evaluations", defaults["n_evaluations"].default),
                        arguments.get("n_eval_episodes", defaults["n_eval_episodes"].default),
                        arguments.get("hyperparams"),
                        search_space or "full",
                    )
                elif arguments.get("study_name") is None:
                    arguments["study_name"] = find_tuning_study(arguments["storage"], algo, env_id)
        original(*bound.args, **bound.kwargs)
        if search_space is not None:
            _record_search_space(self, search_space)

    setattr(__init__, _PATCHED, True)
    manager.__init__ = __init__


def _take_search_space(arguments: dict[str, Any]) -> str | None:
    """Take ``search_space`` out of ``-params`` (the model has no such argument): the space of ``-optimize``, ``"full"``
    unless given; None without ``-optimize``."""
    from sb3_ersac.zoo.hyperparams_opt import SEARCH_SPACES

    hyperparams = dict(arguments.get("hyperparams") or {})
    given = "search_space" in hyperparams
    space = hyperparams.pop("search_space", "full")
    if given:
        arguments["hyperparams"] = hyperparams or None
    if not arguments.get("optimize_hyperparameters", False):
        if given:
            raise ValueError(
                f"-params search_space:{space!r} chooses what -optimize searches; add -optimize, or leave it out."
            )
        return None
    if space not in SEARCH_SPACES:
        raise ValueError(
            f"-params search_space must be one of {SEARCH_SPACES} (quoted, as -params evaluates it: "
            f"\"search_space:'memory'\"); got {space!r}."
        )
    return str(space)


def _record_search_space(manager: Any, space: str) -> None:
    """Every trial of this manager records its space in the user attribute the samplers read."""
    from sb3_ersac.zoo.hyperparams_opt import SEARCH_SPACE_ATTRIBUTE

    objective = manager.objective

    @functools.wraps(objective)
    def objective_in_space(trial: Any) -> float:
        trial.set_user_attr(SEARCH_SPACE_ATTRIBUTE, space)
        return objective(trial)

    manager.objective = objective_in_space  # study.optimize(self.objective) finds the instance's first


def register() -> dict[str, type]:
    """Register sb3-ersac's algorithms with rl-zoo3 explicitly (idempotent); returns them.

    Needed only where the start-up hook is not active (``SB3_ERSAC_NO_ZOO_HOOK=1``, or sb3-ersac used from
    a source tree without ``pip install``); ``python -m sb3_ersac.train`` / ``.enjoy`` call it.
    """
    for name, hook in (
        ("rl_zoo3.utils", on_rl_zoo3_utils),
        ("rl_zoo3.hyperparams_opt", on_rl_zoo3_hyperparams_opt),
        ("rl_zoo3.exp_manager", on_rl_zoo3_exp_manager),
    ):
        hook(importlib.import_module(name))
    return algorithms()
