"""rl-zoo3 integration: the literal rl-zoo3 commands in subprocesses, the packaged configs, tuning, aggregation.

The subprocess tests need sb3-ersac installed (``pip install -e .`` or ``pip install .``): that is what
puts ``sb3_ersac_zoo.pth`` into site-packages and registers ``ersac`` with rl-zoo3.
"""

import argparse
import importlib.metadata
import importlib.util
import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from tuned_tasks import tuned_ersac_tasks

pytest.importorskip("rl_zoo3")
optuna = pytest.importorskip("optuna")

from sb3_ersac import ERSAC  # noqa: E402
from sb3_ersac.zoo import (  # noqa: E402
    EXPERIMENT_MANAGER_ARGUMENTS,
    RL_ZOO3_PATCHED,
    TESTED_RL_ZOO3,
    hyperparams_dir,
    hyperparams_path,
    open_storage,
    register,
)
from sb3_ersac.zoo.hyperparams_opt import (  # noqa: E402
    EPISODIC_PARAMETERS,
    convert_params,
    samplers,
)

ROOT = Path(__file__).resolve().parents[1]
CHILD_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
CHILD_ENV.pop("SB3_ERSAC_NO_ZOO_HOOK", None)
NO_HOOK_ENV = {**CHILD_ENV, "SB3_ERSAC_NO_ZOO_HOOK": "1"}
THREADS = ["--num-threads", "1"]
TASKS = [
    "Hopper-v5",
    "HalfCheetah-v5",
    "Walker2d-v5",
    "InvertedPendulum-v5",
    "Pusher-v5",
    "LunarLanderContinuous-v3",
    "Pendulum-v1",
]
COMPARED = ["ersac", "sac", "td3", "ddpg"]


def python(args, cwd, env=None, check=True, timeout=600):
    """Run ``python ARGS`` like a user would, in ``cwd``; fail with its output if it fails."""
    result = subprocess.run(
        [sys.executable, *map(str, args)], cwd=cwd, env=env or CHILD_ENV, capture_output=True, text=True, timeout=timeout
    )
    if check and result.returncode != 0:
        pytest.fail(
            f"python {' '.join(map(str, args))} exited {result.returncode}\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
        )
    return result


@pytest.fixture(scope="module")
def installed():
    """The subprocess tests run rl-zoo3 as a user would: they need sb3-ersac's .pth in site-packages."""
    site_packages = [Path(path) for path in sys.path if path.endswith("site-packages")]
    if not any((path / "sb3_ersac_zoo.pth").is_file() for path in site_packages):
        pytest.fail("sb3_ersac_zoo.pth is not installed in this environment: run `pip install -e .` (scripts/setup.sh)")


@pytest.fixture(scope="module")
def trained(installed, tmp_path_factory):
    """The literal ``python -m rl_zoo3.train --algo ersac --env Pendulum-v1 -n 600`` (100 updates after learning_starts)."""
    cwd = tmp_path_factory.mktemp("zoo_train")
    result = python(
        ["-m", "rl_zoo3.train", "--algo", "ersac", "--env", "Pendulum-v1", "-n", "600", "--seed", "0", *THREADS]
        + ["-params", "learning_starts:500"],
        cwd,
    )
    return cwd, result


# --------------------------------------------------------------------------- start-up and registration
def test_startup_imports_only_the_tiny_hook(installed):
    probe = "import json, sys; print(json.dumps(sorted(sys.modules)))"
    result = python(["-X", "importtime", "-c", probe], ROOT)
    modules = set(json.loads(result.stdout))
    assert "_sb3_ersac_zoo_hook" in modules
    heavy = {name for name in modules if name.split(".")[0] in {"torch", "numpy", "sb3_ersac", "rl_zoo3", "optuna", "yaml"}}
    assert heavy == set()
    assert "_sb3_ersac_zoo_hook" in result.stderr  # listed by -X importtime


def test_rl_zoo3_still_has_what_the_start_up_hook_patches():
    """A new rl-zoo3 that moves what the hook patches fails here in one sentence, not deep in a subprocess."""
    import _sb3_ersac_zoo_hook

    assert set(_sb3_ersac_zoo_hook.HOOKS) == set(RL_ZOO3_PATCHED)  # the hook and sb3_ersac.zoo name the same modules
    version = importlib.metadata.version("rl_zoo3")

    def moved(what: str) -> None:
        pytest.fail(
            f"rl-zoo3 {version} {what}, which sb3-ersac's start-up hook patches (tested on rl-zoo3 {TESTED_RL_ZOO3}): "
            "update sb3_ersac/zoo/__init__.py and the list in docs/rl-zoo3.md.",
            pytrace=False,
        )

    for module_name, names in RL_ZOO3_PATCHED.items():
        if importlib.util.find_spec(module_name) is None:
            moved(f"has no module {module_name}")
        module = importlib.import_module(module_name)
        for name in names:
            if not hasattr(module, name):
                moved(f"has no {module_name}.{name}")
            if name != "ExperimentManager" and not isinstance(getattr(module, name), dict):
                moved(f"has {module_name}.{name} as a {type(getattr(module, name)).__name__}, not a dict")
    import rl_zoo3
    from rl_zoo3.exp_manager import ExperimentManager
    from rl_zoo3.utils import ALGOS

    if getattr(rl_zoo3, "ALGOS", None) is not ALGOS:
        moved("no longer re-exports rl_zoo3.utils.ALGOS as rl_zoo3.ALGOS (the dict rl_zoo3.enjoy reads)")
    parameters = inspect.signature(ExperimentManager.__init__).parameters  # the original's, through functools.wraps
    missing = [name for name in EXPERIMENT_MANAGER_ARGUMENTS if name not in parameters]
    if missing:
        moved(f"has no ExperimentManager.__init__ argument {', '.join(missing)}")
    if not callable(getattr(ExperimentManager, "objective", None)):
        moved("has no ExperimentManager.objective (the trial function that -params search_space wraps)")


REGISTRY_PROBE = """
import json, sys
import rl_zoo3.exp_manager as em, rl_zoo3.hyperparams_opt as ho, rl_zoo3.utils as ut
print(json.dumps({
    "algos": {name: cls.__module__ + "." + cls.__name__ for name, cls in ut.ALGOS.items()},
    "samplers": {name: fn.__module__ for name, fn in ho.HYPERPARAMS_SAMPLER.items()},
    "converters": {name: fn.__module__ for name, fn in ho.HYPERPARAMS_CONVERTER.items()},
    "patched": getattr(em.ExperimentManager.__init__, "_sb3_ersac_patched", False),
    "same_dict": ut.ALGOS is __import__("rl_zoo3").ALGOS,
}))
"""


def test_importing_rl_zoo3_registers_ersac_and_leaves_stock_algorithms_alone(installed, tmp_path):
    hooked = json.loads(python(["-c", REGISTRY_PROBE], tmp_path).stdout)
    stock = json.loads(python(["-c", REGISTRY_PROBE], tmp_path, env=NO_HOOK_ENV).stdout)
    assert hooked["algos"]["ersac"] == "sb3_ersac.ersac.ersac.ERSAC"
    assert hooked["samplers"]["ersac"] == hooked["converters"]["ersac"] == "sb3_ersac.zoo.hyperparams_opt"
    assert hooked["patched"] and hooked["same_dict"]
    ours = {"ersac", "emac", "ertd3", "ertqc", "ercrossq"}
    assert "ersac" not in stock["algos"] and not stock["patched"]
    for algo, path in (
        ("ertd3", "sb3_ersac.ertd3.ertd3.ERTD3"),
        ("ertqc", "sb3_ersac.ertqc.ertqc.ERTQC"),
        ("ercrossq", "sb3_ersac.ercrossq.ercrossq.ERCrossQ"),  # its memory-only space (rl-zoo3 has no CrossQ space)
    ):
        assert hooked["algos"][algo] == path
        assert hooked["samplers"][algo] == hooked["converters"][algo] == "sb3_ersac.zoo.hyperparams_opt"
    for key in ("algos", "samplers", "converters"):
        assert {k: v for k, v in hooked[key].items() if k not in ours} == stock[key]
    assert set(hooked["algos"]) - set(stock["algos"]) <= ours
    if importlib.util.find_spec("sb3_ersac.emac") is not None:
        assert hooked["algos"]["emac"] == "sb3_ersac.emac.emac.EMAC"
        assert hooked["samplers"]["emac"] == hooked["converters"]["emac"] == "sb3_ersac.zoo.hyperparams_opt"


def test_experiment_manager_defaults_only_for_our_algorithms(tmp_path):
    from rl_zoo3.exp_manager import ExperimentManager

    register()
    rl_zoo3_dir = Path(sys.modules["rl_zoo3"].__file__).parent
    args = argparse.Namespace()

    def manager(algo, **kwargs):
        return ExperimentManager(args, algo, "Pendulum-v1", str(tmp_path / "logs"), **kwargs)

    assert manager("ersac").config == str(hyperparams_path("ersac"))
    assert manager("ersac", config="mine.yml").config == "mine.yml"  # the user's --conf-file wins
    assert manager("sac").config == str(rl_zoo3_dir / "hyperparams" / "sac.yml")  # stock default untouched
    tuned = manager("ersac", optimize_hyperparameters=True)
    assert tuned.storage == str((tmp_path / "logs" / "ersac" / "optuna.log").resolve())  # a journal file
    assert tuned.study_name == "ersac_Pendulum-v1_nconfig_eval1x5"  # n_timesteps 0: the config's budget
    mine = manager("ersac", optimize_hyperparameters=True, storage="postgresql://host/db", study_name="s")
    assert (mine.storage, mine.study_name) == ("postgresql://host/db", "s")
    with pytest.raises(ValueError, match="holds no -optimize study of ersac on Pendulum-v1"):
        manager("ersac", trial_id=3)
    optuna.create_study(storage=open_storage(tuned.storage), study_name=tuned.study_name)
    trained = manager("ersac", trial_id=3)  # --trial-id reads the one default study, whatever its budget
    assert (trained.storage, trained.study_name) == (tuned.storage, tuned.study_name)
    stock = manager("sac", optimize_hyperparameters=True)
    assert (stock.storage, stock.study_name) == (None, None)


# --------------------------------------------------------------------------- the literal commands
def test_train_writes_a_reloadable_model_with_its_memory(trained):
    cwd, result = trained
    assert f"Loading hyperparameters from: {hyperparams_path('ersac')}" in result.stdout
    run = cwd / "logs" / "ersac" / "Pendulum-v1_1"
    config = dict(yaml.load((run / "Pendulum-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    assert (config["eta"], config["n_neighbors"], config["key_dim"], config["trajectory_length"]) == (0.5, 2, 10, 2)
    model = ERSAC.load(run / "Pendulum-v1.zip", device="cpu")
    assert model.num_timesteps == 600 and model.replay_buffer.memory.n_slots == 600
    assert model.buffer_size == 100_000 and model.eta == 0.5
    action, _ = model.predict(np.zeros(3, dtype=np.float32), deterministic=True)
    assert action.shape == (1,)


def test_enjoy_acts_with_the_saved_memory(trained):
    cwd, _ = trained
    result = python(["-m", "rl_zoo3.enjoy", "--algo", "ersac", "--env", "Pendulum-v1", "-f", "logs", "--no-render"]
                    + ["-n", "200", *THREADS], cwd)  # fmt: skip
    assert "Mean reward:" in result.stdout
    assert "episodic memory is empty" not in result.stdout + result.stderr
    # What enjoy.py does for a non-listed algorithm: ALGOS[algo].load(path, custom_objects, device, seed), no buffer_size=1.
    from rl_zoo3 import ALGOS

    register()
    custom_objects = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0, "clip_range": lambda _: 0.0}
    model = ALGOS["ersac"].load(cwd / "logs/ersac/Pendulum-v1_1/Pendulum-v1.zip", custom_objects=custom_objects, seed=0)
    assert model.replay_buffer.memory.n_slots == 600


def test_explicit_entry_points_without_the_hook_and_own_conf_file_wins(trained, tmp_path):
    cwd, _ = trained
    assert "invalid choice: 'ersac'" in python(["-m", "rl_zoo3.train", "--algo", "ersac"], tmp_path, NO_HOOK_ENV, False).stderr
    result = python(["-m", "sb3_ersac.enjoy", "--algo", "ersac", "--env", "Pendulum-v1", "-f", "logs", "--no-render"]
                    + ["-n", "200", *THREADS], cwd, NO_HOOK_ENV)  # fmt: skip
    assert "Mean reward:" in result.stdout
    mine = tmp_path / "mine.yml"
    mine.write_text("Pendulum-v1:\n  n_timesteps: 200\n  policy: 'MlpPolicy'\n  eta: 0.125\n  buffer_size: 500\n")
    python(
        ["-m", "sb3_ersac.train", "--algo", "ersac", "--env", "Pendulum-v1", "--conf-file", mine, *THREADS],
        tmp_path,
        NO_HOOK_ENV,
    )
    model = ERSAC.load(tmp_path / "logs/ersac/Pendulum-v1_1/Pendulum-v1.zip", device="cpu")
    assert (model.eta, model.buffer_size, model.num_timesteps) == (0.125, 500, 200)


@pytest.mark.parametrize("algo", ["ersac", "emac", "ertd3", "ertqc", "ercrossq"])
def test_continue_training_with_i_for_every_algorithm(installed, tmp_path, algo):
    """Defect: rl-zoo3's ``-i`` hands the config's memory settings to ``load``, which refused them even when equal."""
    if algo in ("ertqc", "ercrossq"):
        pytest.importorskip("sb3_contrib")
    train = ["-m", "rl_zoo3.train", "--algo", algo, "--env", "Pendulum-v1", "-n", "300", "--seed", "0", "-f", "logs"]
    python([*train, *THREADS], tmp_path)
    agent = tmp_path / "logs" / algo / "Pendulum-v1_1" / "Pendulum-v1.zip"
    python([*train, *THREADS, "-i", agent], tmp_path)
    assert (tmp_path / "logs" / algo / "Pendulum-v1_2" / "Pendulum-v1.zip").is_file()
    if algo != "emac":  # EMAC's zip holds no memory: its settings may change on load
        changed = python([*train, *THREADS, "-i", agent, "-params", "n_neighbors:3"], tmp_path, check=False)
        assert changed.returncode != 0
        assert "cannot override 'n_neighbors' (saved 2, given 3)" in changed.stderr


def test_stock_sac_still_uses_rl_zoo3_defaults(installed, tmp_path):
    result = python(["-m", "rl_zoo3.train", "--algo", "sac", "--env", "Pendulum-v1", "-n", "150", *THREADS], tmp_path)
    rl_zoo3_yml = Path(sys.modules["rl_zoo3"].__file__).parent / "hyperparams" / "sac.yml"
    assert f"Loading hyperparameters from: {rl_zoo3_yml}" in result.stdout
    saved = yaml.load((tmp_path / "logs/sac/Pendulum-v1_1/Pendulum-v1/config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert dict(saved) == yaml.safe_load(rl_zoo3_yml.read_text())["Pendulum-v1"]


# --------------------------------------------------------------------------- tuning
# One 200-step episode per trial, 10 updates, one evaluation episode.
OPTIMIZE = ["-m", "rl_zoo3.train", "--algo", "ersac", "--env", "Pendulum-v1", "-optimize", "-n", "200", "--eval-episodes", "1"]
OPTIMIZE += ["--no-optim-plots", "--n-startup-trials", "5", "-params", "learning_starts:190", *THREADS]


def test_the_default_study_name_holds_the_tuning_budget(tmp_path):
    """Defect: -optimize with another -n or -params went on with the same study, comparing unlike trials."""
    from rl_zoo3.exp_manager import ExperimentManager

    register()

    def name(**kwargs):
        args = argparse.Namespace()
        manager = ExperimentManager(args, "ersac", "Pendulum-v1", str(tmp_path), optimize_hyperparameters=True, **kwargs)
        return manager.study_name

    base = name(n_timesteps=2000, n_evaluations=2, n_eval_episodes=3)
    assert base == "ersac_Pendulum-v1_n2000_eval2x3"
    assert name(n_timesteps=4000, n_evaluations=2, n_eval_episodes=3) != base
    assert name(n_timesteps=2000, n_evaluations=4, n_eval_episodes=3) != base
    with_params = name(n_timesteps=2000, n_evaluations=2, n_eval_episodes=3, hyperparams={"learning_starts": 100})
    assert with_params.startswith(base + "_params") and with_params != name(
        n_timesteps=2000, n_evaluations=2, n_eval_episodes=3, hyperparams={"learning_starts": 200}
    )
    storage = f"sqlite:///{tmp_path / 'two.db'}"
    for study in (base, with_params):
        optuna.create_study(storage=storage, study_name=study)
    with pytest.raises(ValueError, match="several -optimize studies of ersac on Pendulum-v1"):
        ExperimentManager(argparse.Namespace(), "ersac", "Pendulum-v1", str(tmp_path), storage=storage, trial_id=0)


def test_search_space_is_taken_out_of_params_and_names_the_study(tmp_path):
    from rl_zoo3.exp_manager import ExperimentManager

    register()

    def manager(hyperparams, optimize=True):
        return ExperimentManager(
            argparse.Namespace(), "ersac", "Pendulum-v1", str(tmp_path), optimize_hyperparameters=optimize,
            n_timesteps=2000, n_evaluations=2, n_eval_episodes=3, hyperparams=hyperparams,
        )  # fmt: skip

    memory = manager({"search_space": "memory"})
    assert memory.study_name == "ersac_Pendulum-v1_n2000_eval2x3_memory" and memory.custom_hyperparams is None
    assert manager({"search_space": "full"}).study_name == "ersac_Pendulum-v1_n2000_eval2x3"
    with_params = manager({"search_space": "memory", "learning_starts": 100})
    assert with_params.study_name.startswith(memory.study_name + "_params")
    assert with_params.custom_hyperparams == {"learning_starts": 100}  # the model never sees search_space
    with pytest.raises(ValueError, match="search_space must be one of"):
        manager({"search_space": "sac"})
    with pytest.raises(ValueError, match="chooses what -optimize searches"):
        manager({"search_space": "memory"}, optimize=False)


@pytest.mark.parametrize("algo", ["ersac", "emac", "ertd3", "ertqc", "ercrossq"])
def test_the_memory_space_samples_the_episodic_knobs_alone(algo):
    from rl_zoo3.utils import ALGOS

    register()
    if algo not in ALGOS:
        pytest.skip(f"{algo} needs sb3-contrib")
    sampler = samplers({algo: ALGOS[algo]})[algo]
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=100))
    no_her = {"using_her_replay_buffer": False, "her_kwargs": {}}
    for _ in range(6):
        trial = study.ask()
        trial.set_user_attr("search_space", "memory")
        kwargs = sampler(trial, 1, 1, no_her)
        assert trial.params and set(trial.params) <= set(EPISODIC_PARAMETERS) | {"auto_temperature"}, trial.params
        assert convert_params(trial.params) == kwargs  # --trial-id builds the model the trial trained
        ALGOS[algo]("MlpPolicy", "Pendulum-v1", buffer_size=200, **kwargs)  # every sample is a valid model
    if algo == "ercrossq":
        with pytest.raises(ValueError, match="rl-zoo3 has no search space for the base algorithm of ERCrossQ"):
            sampler(study.ask(), 1, 1, no_her)
    else:
        trial = study.ask()
        sampler(trial, 1, 1, no_her)
        assert "learning_rate" in trial.params  # the full space, without the attribute


def test_optimize_two_trials_in_the_default_journal_study(installed, tmp_path):
    python([*OPTIMIZE, "--n-trials", "2", "--seed", "0"], tmp_path)
    storage = open_storage(str(tmp_path / "logs" / "ersac" / "optuna.log"))
    (study,) = optuna.get_all_study_names(storage)
    assert study.startswith("ersac_Pendulum-v1_n200_eval")
    trials = optuna.load_study(study_name=study, storage=storage).trials
    assert len(trials) == 2 and all(trial.state.is_finished() for trial in trials)
    for trial in trials:
        assert {"eta", "n_neighbors", "trajectory_length", "key_dim", "learning_rate", "batch_size_pow"} <= set(trial.params)
        assert trial.user_attrs["search_space"] == "full"


def test_two_workers_share_one_journal_study_of_the_memory_alone(installed, tmp_path):
    """Two processes on one journal file (what docs/rl-zoo3.md shows) add their trials to one study, each sampled from
    the episodic knobs alone, SAC's settings left to the config."""
    journal = tmp_path / "tuning" / "ersac.log"
    workers = [
        subprocess.Popen(
            [sys.executable, *OPTIMIZE, "-params", "learning_starts:190", "search_space:'memory'", "--n-trials", "2"]
            + ["--storage", journal]
            + ["--study-name", "shared", "--seed", str(seed), "-f", f"logs_{seed}"],
            cwd=tmp_path,
            env=CHILD_ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for seed in (101, 102)  # distinct seeds: with the same seed, TPE would propose the same first trials twice
    ]
    outputs = [worker.communicate(timeout=900)[0] for worker in workers]
    assert [worker.returncode for worker in workers] == [0, 0], "\n".join(output[-3000:] for output in outputs)
    trials = optuna.load_study(study_name="shared", storage=open_storage(str(journal))).trials
    assert sorted(trial.number for trial in trials) == [0, 1, 2, 3]  # 2 + 2
    assert all(trial.state.is_finished() for trial in trials)
    for trial in trials:
        assert trial.user_attrs["search_space"] == "memory"
        assert set(trial.params) <= set(EPISODIC_PARAMETERS) | {"auto_temperature"}, trial.params
        assert {"eta", "n_neighbors", "trajectory_length", "key_dim", "past_features_dim"} <= set(trial.params)


# --------------------------------------------------------------------------- packaged configs
def packaged_configs():
    return sorted(path.stem for path in hyperparams_dir().glob("*.yml"))


def test_packaged_configs_share_the_paper_settings():
    assert {"ersac", "sac", "td3", "ddpg"} <= set(packaged_configs())
    configs = {algo: yaml.safe_load(hyperparams_path(algo).read_text()) for algo in COMPARED}
    shared = ["n_timesteps", "policy", "batch_size", "buffer_size", "learning_starts", "gamma", "tau", "train_freq"]
    shared += ["gradient_steps", "policy_kwargs"]
    for algo, config in configs.items():
        assert set(config) == {"default", *TASKS}, algo
        for task in TASKS:
            entry = config[task]
            reference = configs["ersac"][task]
            assert {key: entry[key] for key in shared} == {key: reference[key] for key in shared}, (algo, task)
            assert entry["learning_rate"] == (3e-4 if algo == "td3" else 1e-3)
            assert entry["batch_size"] == 256 and entry["buffer_size"] == 100_000 and entry["learning_starts"] == 1000
            assert entry["policy_kwargs"] == "dict(net_arch=[256, 256], activation_fn=nn.ReLU)"
            assert entry["n_timesteps"] == (20_000 if task in ("InvertedPendulum-v5", "Pendulum-v1") else 100_000)
            if algo in ("ersac", "sac"):
                assert entry["ent_coef"] == "auto_0.1"
    eta = {"Hopper-v5": 0.25, "LunarLanderContinuous-v3": 1.0}
    tuned = tuned_ersac_tasks()
    for task in TASKS:
        if task in tuned:  # its tuning study's best trial: tests/test_tuning.py checks it
            continue
        entry = configs["ersac"][task]
        assert (entry["n_neighbors"], entry["key_dim"], entry["trajectory_length"]) == (2, 10, 2)
        assert entry["eta"] == eta.get(task, 0.5), task


def config_tasks():
    for algo in packaged_configs():
        for task in yaml.safe_load(hyperparams_path(algo).read_text()):
            if task != "default":
                yield algo, task


@pytest.mark.parametrize("algo,task", list(config_tasks()))
def test_every_packaged_config_builds_and_trains_on_its_tasks(algo, task, tmp_path):
    from rl_zoo3.exp_manager import ExperimentManager
    from rl_zoo3.utils import ALGOS

    algorithms = register()
    if algo in ("ersac", "emac", "ertd3", "ertqc", "ercrossq") and algo not in algorithms:
        pytest.skip(f"{algo} is not importable yet")
    manager = ExperimentManager(
        argparse.Namespace(),
        algo,
        task,
        str(tmp_path / "logs"),
        n_timesteps=12,
        eval_freq=-1,
        hyperparams={"learning_starts": 8, "batch_size": 4},  # a few updates through the config's other settings
        config=str(hyperparams_path(algo)),
        seed=0,
        log_interval=-1,  # train.py's default (the constructor's 0 would mean "log every 0 episodes")
        verbose=0,
        device="cpu",
    )
    model, saved = manager.setup_experiment()
    assert type(model) is ALGOS[algo]
    manager.learn(model)
    assert model.num_timesteps == 12 and model._n_updates > 0
    if algo in ("ersac", "ertd3", "ertqc", "ercrossq"):
        assert model.eta == saved["eta"] and model.replay_buffer.memory.n_slots == 12
