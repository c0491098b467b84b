"""A resumable grid of rl-zoo3 training runs on Ray: every missing (variant, env, seed), one CPU each.

Each run is the literal ``python -m rl_zoo3.train`` command (:func:`train_command`) with sb3-ersac's packaged
config of its algorithm. It is a Ray task needing one CPU: by default on a local Ray started with ``workers``
CPUs, or on a cluster given by address. The task trains in a scratch folder of the machine it runs on and
returns the run's files; the driver (the process that runs :func:`run_study`) writes them into the study, so
the workers need no shared filesystem::

    <study>/runs/<variant>/<env>/seed<k>/
        train.log                           the run's stdout and stderr
        progress.csv                        SB3's logger (CSVLogCallback), incl. the Q-bias rows
        <algo>/<env>_1/evaluations.npz      rl-zoo3's EvalCallback (and its args.yml, config.yml, monitor file)
        <algo>/<env>_1/*.zip                the models, only when asked for
        run.json                            written last, atomically: the run counts only once it exists

A folder without ``run.json`` is a run that was stopped half-way: it is deleted and trained again, never
counted. Variants are the algorithms of :data:`ALGORITHMS` (ERSAC, SAC, TD3, DDPG, EMAC, and ER-TD3, TQC,
ER-TQC, CrossQ, ER-CrossQ beside their bases) plus two kinds of derived runs:

* ``sac-rscale``: stock SAC whose rewards are multiplied by the mean reward scale ``|r^e| / |r|`` that the
  ERSAC run of the same env and seed saw (the control for "retrieval helps" against "a larger reward helps");
  its task takes the ERSAC task's reward scale as an argument, so Ray starts it once that run has finished.
* ``ersac-eta<value>``: ERSAC with ``eta`` overridden (the ablation).
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime
import importlib.metadata
import json
import logging
import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml

from sb3_ersac.common.callbacks import read_csv_log
from sb3_ersac.study.report import Run, StudyRun, find_runs, recorded_eval_envs
from sb3_ersac.zoo import hyperparams_path

ALGORITHMS = ("ersac", "sac", "td3", "ddpg", "emac", "ertd3", "tqc", "ertqc", "crossq", "ercrossq")
# The algorithms with ERSAC's episodic expansion: they log <algo>/reward_scale and read eta from <algo>.yml.
EXPANDED = ("ersac", "ertd3", "ertqc", "ercrossq")

# the environment of a training child: one BLAS thread, as it has one torch thread
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
CODE_ROOT = Path(__file__).resolve().parents[2]  # the folder that holds the sb3_ersac package
CONTROL = "sac-rscale"
ETA_PREFIX = "ersac-eta"
# The component ablation "past reward only": ERSAC's expanded reward, no past-state block in the observation.
REWARD_ONLY = "ersac-reward-only"


def parse_variant(variant: str) -> tuple[str, float | None]:
    """``(rl-zoo3 algo, eta override)`` of a variant name; raise a one-sentence error for unknown names."""
    if variant in ALGORITHMS:
        return variant, None
    if variant == CONTROL:
        return "sac", None
    if variant == REWARD_ONLY:
        return "ersac", None
    if variant.startswith(ETA_PREFIX):
        try:
            eta = float(variant[len(ETA_PREFIX) :])
        except ValueError:
            eta = -1.0
        if eta >= 0:
            return "ersac", eta
    raise ValueError(
        f"Unknown variant {variant!r}: use one of {', '.join(ALGORITHMS)}, {CONTROL}, {REWARD_ONLY} or {ETA_PREFIX}<value>"
        f" (e.g. {ETA_PREFIX}0.25)."
    )


def eta_variant(eta: float) -> str:
    return f"{ETA_PREFIX}{eta:g}"


def packaged_setting(algo: str, env: str, key: str):
    """A setting of ``env`` (or the ``default`` block) in sb3-ersac's packaged ``<algo>.yml``."""
    with open(hyperparams_path(algo)) as file:
        config = yaml.safe_load(file)
    block = config.get(env, config.get("default", {}))
    return block.get(key)


def default_eval_freq(env: str) -> int:
    """DESIGN.md section 4: every 1000 env steps, every 100 on InvertedPendulum."""
    return 100 if env.startswith("InvertedPendulum") else 1000


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid."""

    variant: str
    env: str
    seed: int
    n_timesteps: int
    eval_freq: int
    eval_episodes: int
    bias_freq: int
    # Parallel evaluation envs: DESIGN.md section 4's 10 episodes, one batched predict a step instead of ten
    # single ones (benchmarks/evaluation.py); training is the same with any count, so it is not a setting
    # that a resume must match (check_same_settings notes it).
    eval_envs: int = 1

    @property
    def algo(self) -> str:
        return parse_variant(self.variant)[0]

    @property
    def eta(self) -> float | None:
        """The effective eta of an ERSAC-family run (the override, else the packaged config's)."""
        algo, override = parse_variant(self.variant)
        if algo not in EXPANDED:
            return None
        return override if override is not None else float(packaged_setting(algo, self.env, "eta"))

    @property
    def label(self) -> str:
        return f"{self.variant} {self.env} seed {self.seed}"

    def folder(self, study_dir: Path) -> Path:
        return Path(study_dir, "runs", self.variant, self.env, f"seed{self.seed}")

    def source(self) -> RunSpec | None:
        """The ERSAC run whose reward scale this control run needs."""
        if self.variant != CONTROL:
            return None
        return replace(self, variant="ersac")


def is_finished(spec: RunSpec, study_dir: Path) -> bool:
    return (spec.folder(study_dir) / "run.json").is_file()


def read_run_info(spec: RunSpec, study_dir: Path) -> dict:
    return json.loads((spec.folder(study_dir) / "run.json").read_text())


def plan(
    variants: Sequence[str],
    envs: Sequence[str],
    seeds: Sequence[int],
    n_timesteps: int | None = None,
    eval_freq: int | None = None,
    eval_episodes: int = 10,
    bias_freq: int | None = None,
    eval_envs: int = 1,
) -> list[RunSpec]:
    """The grid in seed-major order (all of seed 0 first), so a study stopped early has whole seeds.

    ``None`` budgets come from the packaged configs (n_timesteps) and DESIGN.md (eval_freq); the Q-bias
    is measured ten times per run unless ``bias_freq`` says otherwise. An ablation variant whose eta is the
    task's default is left out (the ``ersac`` run is that point), and a control run brings its ERSAC run."""
    for variant in variants:
        parse_variant(variant)
    if eval_episodes < 1:
        raise ValueError(f"eval_episodes must be a positive integer, got {eval_episodes}.")
    if not 1 <= eval_envs <= eval_episodes:
        raise ValueError(f"eval_envs must be between 1 and eval_episodes ({eval_episodes}), got {eval_envs}.")
    specs: list[RunSpec] = []
    for seed in seeds:
        for env in envs:
            for variant in variants:
                algo, eta = parse_variant(variant)
                if eta is not None and eta == float(packaged_setting("ersac", env, "eta")):
                    continue
                steps = n_timesteps or int(float(packaged_setting(algo, env, "n_timesteps")))
                freq = eval_freq or default_eval_freq(env)
                spec = RunSpec(variant, env, seed, steps, freq, eval_episodes, bias_freq or max(steps // 10, 1), eval_envs)
                source = spec.source()
                for needed in (source, spec):
                    if needed is not None and needed not in specs:
                        specs.append(needed)
    return specs


def mean_reward_scale(progress_csv: Path, algo: str = "ersac") -> float | None:
    """Mean of the ``<algo>/reward_scale`` rows of a run's log: each row is the mean over the updates since
    the previous row, and rows come at a steady interval, so their mean is the run's average factor."""
    column = f"{algo}/reward_scale"
    values = [float(row[column]) for row in read_csv_log(progress_csv, (column,))]
    return sum(values) / len(values) if values else None


def train_command(spec: RunSpec, folder: Path, extra_params: Sequence[str], control_scale: float | None) -> list[str]:
    """``python -m rl_zoo3.train`` for one run into ``folder``: sb3-ersac's packaged ``<algo>.yml`` (also for
    sac/td3/ddpg: the shared settings of a fair comparison), one torch thread, and through ``-params`` the
    study's callbacks, the ablation's eta and the control's reward scale."""
    # the control's critic learns c r: its bias is measured against the return of c r (DESIGN.md section 7)
    bias_kwargs: dict[str, float] = {"eval_freq": spec.bias_freq}
    if control_scale is not None:
        bias_kwargs["reward_scale"] = control_scale
    callbacks = [
        {"sb3_ersac.common.callbacks.CSVLogCallback": {"folder": str(folder)}},
        {"sb3_ersac.common.callbacks.QBiasCallback": bias_kwargs},
    ]
    params = [f"callback:{callbacks!r}"]
    _, eta = parse_variant(spec.variant)
    if eta is not None:
        params.append(f"eta:{eta!r}")
    if spec.variant == REWARD_ONLY:
        params.append("use_past_state:False")
    if control_scale is not None:
        wrapper = {"sb3_ersac.study.wrappers.ScaleReward": {"scale": control_scale}}
        params.append(f"env_wrapper:{wrapper!r}")
    params += list(extra_params)
    command = [sys.executable, "-m", "rl_zoo3.train", "--algo", spec.algo, "--env", spec.env, "--seed", str(spec.seed)]
    command += ["--eval-freq", str(spec.eval_freq), "--eval-episodes", str(spec.eval_episodes)]
    command += ["--n-eval-envs", str(spec.eval_envs), "-f", str(folder)]
    # the config through the installed package (sb3_ersac.zoo), wherever its YAML files live in a checkout
    command += ["--conf-file", str(hyperparams_path(spec.algo)), "--num-threads", "1", "-n", str(spec.n_timesteps)]
    return [*command, "-params", *params]


def _code_version() -> dict[str, str | bool | None]:
    """Where the worker's sb3_ersac lives, its git commit and whether its code differs from it."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=CODE_ROOT, capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    changes = git("status", "--porcelain", "--", "sb3_ersac") if commit else None
    return {"root": str(CODE_ROOT), "commit": commit, "modified": bool(changes) if changes is not None else None}


def _versions() -> dict[str, str]:
    """What a result depends on, as installed on the worker (its rl-zoo3 child uses the same interpreter)."""
    versions = {"python": platform.python_version()}
    for package in ("sb3-ersac", "stable-baselines3", "rl-zoo3", "torch", "gymnasium", "mujoco", "box2d"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = "not installed"
    return versions


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.0f}s"
    minutes = round(seconds / 60)
    return f"{minutes // 60}h{minutes % 60:02d}m" if minutes >= 60 else f"{minutes}m"


# looked up in the worker, not between fork and exec, where another thread of the worker may hold the loader's lock
_PRCTL = ctypes.CDLL(None).prctl if sys.platform.startswith("linux") else None


def _die_with_parent() -> None:
    """Linux: the rl-zoo3 child is killed when its Ray worker dies, even by SIGKILL. An orphan would go on
    training a run that Ray has already handed to another worker."""
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _process_start(pid: int) -> str | None:
    """When ``pid`` started (Linux: clock ticks since boot), to tell a live driver from a reused pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # the command name (field 2) may hold spaces and parentheses: count the fields after its last ")"
    return stat[stat.rindex(")") + 2 :].split()[19]


LOCK_NAME = "study.lock"


class StudyLock:
    """One driver per study folder, also across machines that share it: two would train the same runs into the
    same folders. The lock is a file created exclusively (``O_EXCL``) in the study folder itself, holding the
    driver's host and pid. A lock left by a driver that died on this host is taken over; one from another
    host is refused, since only that host can tell whether its driver still runs."""

    def __init__(self, study_dir: Path, folder_option: str = "--study-dir"):
        self.path = Path(study_dir) / LOCK_NAME
        self.folder_option = folder_option  # named in the refusal: the command-line option that picks the folder
        self.owner = {"host": socket.gethostname(), "pid": os.getpid(), "pid_start": _process_start(os.getpid())}
        self.owner["since"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")

    def __enter__(self) -> StudyLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(3):
            try:
                descriptor = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder(self.path)
                if not self._stale(holder):
                    raise RuntimeError(self._refusal(holder)) from None
                self._take_over(holder)
                continue
            with os.fdopen(descriptor, "w") as file:
                json.dump(self.owner, file)
            return self
        raise RuntimeError(f"Could not take {self.path}: other drivers keep replacing it; start one driver at a time.")

    def __exit__(self, *exc: object) -> None:
        if self._holder(self.path) == self.owner:
            self.path.unlink(missing_ok=True)

    @staticmethod
    def _holder(path: Path) -> dict | None:
        """The lock's content; ``None`` if it is gone. A driver that has just created it may not have written
        it yet: read again for a moment before calling it unreadable."""
        for _ in range(10):
            try:
                return json.loads(path.read_text())
            except FileNotFoundError:
                return None
            except (ValueError, OSError):
                time.sleep(0.1)
        return {}

    def _stale(self, holder: dict | None) -> bool:
        """A driver of this host that no longer runs (its pid is dead, or now another process's)."""
        if holder is None:
            return True  # removed since the create failed: try again
        if holder.get("host") != self.owner["host"] or not isinstance(holder.get("pid"), int):
            return False
        pid = holder["pid"]
        return not _alive(pid) or (holder.get("pid_start") is not None and _process_start(pid) != holder["pid_start"])

    def _take_over(self, holder: dict | None) -> None:
        """Move the stale lock aside, and put it back if it turns out to be a live driver's that replaced it."""
        if holder is None:
            return
        aside = self.path.with_name(f"{LOCK_NAME}.{self.owner['pid']}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return  # another driver took it over first; its new lock is met on the next try
        moved = self._holder(aside)
        if moved != holder:
            with contextlib.suppress(FileExistsError):
                os.link(aside, self.path)
            aside.unlink()
            raise RuntimeError(self._refusal(moved))
        aside.unlink()
        print(f"taking over {self.path}: its driver, pid {holder['pid']} on this host, no longer runs", flush=True)

    def _refusal(self, holder: dict | None) -> str:
        holder = holder or {}
        host, pid = holder.get("host"), holder.get("pid")
        if not host or pid is None:
            return (
                f"{self.path} exists but names no driver: if no driver runs on {self.path.parent}, delete it and start again."
            )
        if host == self.owner["host"]:
            return (
                f"Another driver (pid {pid} on this host, since {holder.get('since')}) is running the study in"
                f" {self.path.parent}: wait for it or stop it, or use another {self.folder_option}."
            )
        return (
            f"Another driver (pid {pid} on host {host}, since {holder.get('since')}) holds {self.path}: wait for it or"
            f" stop it, or use another {self.folder_option}; if no driver runs on {host} any more, delete {self.path}."
        )


RUN_SETTINGS = ("n_timesteps", "eval_freq", "eval_episodes", "bias_freq")


# -params entries that the study itself sets (train_command); the rest came from the user's --params.
_STUDY_PARAMS = ("callback:", "eta:", "env_wrapper:")


def recorded_extra_params(info: dict) -> list[str]:
    """The ``--params`` a finished run was trained with, read back from the command in its ``run.json``."""
    command = list(info.get("command", []))
    given = command[command.index("-params") + 1 :] if "-params" in command else []
    return [param for param in given if not param.startswith(_STUDY_PARAMS)]


def check_same_settings(spec: RunSpec, study_dir: Path, extra_params: Sequence[str] = ()) -> str | None:
    """Refuse to count a finished run that was trained with other settings than the ones asked for,
    ``--params`` included. A run evaluated on another number of envs is kept, with the note returned: the
    envs change which random starts the evaluation episodes get, not their distribution, and not the training."""
    recorded = read_run_info(spec, study_dir)
    differ = [
        f"{name}={recorded.get(name)} (asked: {getattr(spec, name)})"
        for name in RUN_SETTINGS
        if recorded.get(name) != getattr(spec, name)
    ]
    trained_params = recorded_extra_params(recorded)
    if sorted(trained_params) != sorted(extra_params):
        differ.append(f"--params {' '.join(trained_params) or '(none)'} (asked: {' '.join(extra_params) or '(none)'})")
    if differ:
        raise ValueError(
            f"{spec.label} in {study_dir} was trained with {', '.join(differ)}: resume this study with the settings "
            "it was started with (see its run.json files), or use another --study-dir."
        )
    evaluated_on = recorded_eval_envs(recorded)
    if evaluated_on == spec.eval_envs:
        return None
    return f"note: {spec.label} was evaluated on {evaluated_on} env(s), not {spec.eval_envs}; kept (the same training)"


class RunKilled(RuntimeError):
    """The rl-zoo3 child died by a signal (the OOM killer, a stopped machine): not the run's fault, so Ray
    trains it again from scratch, as it does when the worker itself dies."""


# Attempts after the first that Ray gives a run whose worker or rl-zoo3 child was killed.
RETRIES = 3


@contextlib.contextmanager
def _scratch_folder() -> Iterator[Path]:
    """A fresh folder for one attempt at a run on this machine, removed afterwards. The folders of workers
    that were killed (their pid is in the name) are removed by the next attempt."""
    root = Path(tempfile.gettempdir(), f"sb3-ersac-study-{getattr(os, 'getuid', lambda: 'user')()}")
    root.mkdir(exist_ok=True)
    for old in root.iterdir():
        pid = old.name.split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)
    folder = Path(tempfile.mkdtemp(prefix=f"{os.getpid()}-", dir=root))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _is_model(path: Path) -> bool:
    """rl-zoo3's models and what loading them needs (``<env>.zip``, ``best_model.zip``, ``vecnormalize.pkl``)."""
    return path.suffix in (".zip", ".pkl")


def _run_files(folder: Path, models: bool) -> dict[str, bytes]:
    return {
        path.relative_to(folder).as_posix(): path.read_bytes()
        for path in sorted(folder.rglob("*"))
        if path.is_file() and (models or not _is_model(path))
    }


def _final_performance(run: Run, n_timesteps: int) -> float:
    """The report's final performance of a run (:attr:`StudyRun.final`), for the progress line."""
    study_run = StudyRun(
        path=run.path, variant="", algo=run.algo, env=run.env, seed=0, n_timesteps=n_timesteps, eta=None,
        reward_scale=None, info={}, evaluations=run,
    )  # fmt: skip
    return study_run.final


def _train(spec: RunSpec, extra_params: Sequence[str], control_scale: float | None, models: bool) -> dict[str, Any]:
    """One run on a Ray worker: rl-zoo3 in a scratch folder.

    Returns the run's files and, if it trained to the end, its ``run.json`` record (``info``) and final
    performance, else the ``error``. Raises :class:`RunKilled` for Ray to retry the run."""
    source = spec.source()
    if source is not None and control_scale is None:
        return {"error": f"{source.label} logged no reward scale, so this run cannot be set up"}
    environment = {**os.environ, **ONE_THREAD}
    with _scratch_folder() as folder:
        command = train_command(spec, folder, extra_params, control_scale)
        code = _code_version()  # the code as the child imports it, not as it may be by the time the run ends
        started = time.time()
        with open(folder / "train.log", "w") as log:
            # `python -m` puts the working directory first on sys.path: run from the code root, so the
            # child trains with the sb3_ersac this worker imported (and run.json names it).
            returncode = subprocess.run(
                command, env=environment, cwd=CODE_ROOT, stdout=log, stderr=subprocess.STDOUT, preexec_fn=_die_with_parent
            ).returncode
        wall = time.time() - started
        if returncode < 0:
            raise RunKilled(f"rl-zoo3 training {spec.label} on {socket.gethostname()} was killed by signal {-returncode}.")
        files = _run_files(folder, models)
        if returncode != 0:
            return {"error": f"rl-zoo3 exited with {returncode}", "files": files}
        evaluations = find_runs(folder, spec.algo, spec.env, finished_only=True)
        if not evaluations:
            return {"error": "rl-zoo3 exited cleanly but left no final model and evaluations", "files": files}
        scale = mean_reward_scale(folder / "progress.csv", spec.algo) if spec.algo in EXPANDED else None
        info = {
            "variant": spec.variant,
            "algo": spec.algo,
            "env": spec.env,
            "seed": spec.seed,
            "n_timesteps": spec.n_timesteps,
            "eval_freq": spec.eval_freq,
            "eval_episodes": spec.eval_episodes,
            "bias_freq": spec.bias_freq,
            "eval_envs": spec.eval_envs,
            "eta": spec.eta,
            "reward_scale": scale,
            "control_scale": control_scale,
            "best_mean_reward": evaluations[-1].best_mean_reward,
            "wall_s": round(wall, 1),
            "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "host": socket.gethostname(),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.platform()}",
            "versions": _versions(),
            "code": code,
            # as it ran on the worker, into its scratch folder
            "command": command,
        }
        final = _final_performance(evaluations[-1], spec.n_timesteps)
        return {"info": info, "files": files, "final": final}


def _write_atomically(path: Path, data: bytes) -> None:
    """Whole or not at all, on disk before the next file (``run.json`` last) even if the machine stops."""
    temporary = path.with_name(path.name + ".tmp")
    with open(temporary, "wb") as file:
        file.write(data)
        file.flush()
        os.fsync(file.fileno())
    os.replace(temporary, path)


def _write_run(spec: RunSpec, study_dir: Path, result: dict[str, Any]) -> None:
    """The run's files into its folder, then, for a run that trained to the end, its ``run.json``."""
    folder = spec.folder(study_dir)
    if folder.exists():
        shutil.rmtree(folder)
    for name, data in result.get("files", {}).items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_atomically(path, data)
    if "info" in result:
        folder.mkdir(parents=True, exist_ok=True)
        _write_atomically(folder / "run.json", (json.dumps(result["info"], indent=2) + "\n").encode())


def _connect(address: str | None, workers: int) -> tuple[Any, bool]:
    """Ray, and whether this call started it: a local Ray of ``workers`` CPUs, or the cluster at ``address``
    (``auto``, ``host:port``, ``ray://host:port``); a Ray that the caller has already set up is used as is."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("The study runner needs Ray: pip install 'sb3-ersac[study]'.") from None
    if ray.is_initialized():
        return ray, False
    # quiet: the runs' output goes to their train.log; Ray's own warnings still show
    quiet: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address is None:
        # "local": never join some other Ray that happens to run on this machine (ray.init's default)
        ray.init(address="local", num_cpus=workers, include_dashboard=False, **quiet)
    else:
        ray.init(address=address, **quiet)
    return ray, True


@dataclass
class _Grid:
    """The runs one :func:`run_study` call trains, and what they cost so far."""

    total: int
    cpus: int
    queue: list[RunSpec]  # not started yet, in the grid's order
    pending: dict[Any, RunSpec]  # started: the ObjectRef of each run's result -> the run
    failed: list[RunSpec]
    walls: dict[str, list[float]]

    def done(self) -> int:
        return self.total - len(self.queue) - len(self.pending) - len(self.failed)

    def ready(self) -> list[RunSpec]:
        """The runs not started whose ERSAC run, if they have one, is not still to train, in the grid's order."""
        unfinished = set(self.queue) | set(self.pending.values())
        return [spec for spec in self.queue if spec.source() not in unfinished]

    def running(self) -> int:
        """The runs Ray may be training now: those started and those ready to start, at most one per CPU."""
        return min(len(self.pending) + len(self.ready()), self.cpus)

    def left(self) -> int:
        return len(self.queue) + len(self.pending) - self.running()

    def estimate(self) -> str:
        """Time left: each run to go costs the mean wall time of its variant so far (of all runs if new)."""
        every = [wall for values in self.walls.values() for wall in values]
        if not every:
            return "time left unknown"
        mean_all = sum(every) / len(every)

        def cost(spec: RunSpec) -> float:
            values = self.walls.get(spec.variant)
            return sum(values) / len(values) if values else mean_all

        # the running runs are half-way on average
        to_go = [*self.queue, *self.pending.values()]
        left = sum(cost(spec) for spec in to_go) - mean_all / 2 * self.running()
        return f"about {_duration(max(left, 0.0) / self.cpus)} left"


def _start_ready(task: Any, grid: _Grid, study_dir: Path, extra_params: Sequence[str], models: bool) -> None:
    """Start the first ready runs of the queue until every CPU has one. A control run is ready once its ERSAC
    run has finished (its reward scale is then known) and, being next to it in the grid, starts before the
    runs after it: a study stopped early has whole pairs."""
    while len(grid.pending) < grid.cpus:
        ready = grid.ready()
        if not ready:
            return
        spec = ready[0]
        grid.queue.remove(spec)
        source = spec.source()
        scale: float | None = None
        if source is not None:
            if source in grid.failed:
                print(f"FAILED {spec.label}: {source.label} failed", flush=True)
                grid.failed.append(spec)
                continue
            # its ERSAC run has finished, in this call or before, and its run.json holds the scale; None (no
            # scale logged, or a source outside the grid that never ran) makes the task return an error
            scale = read_run_info(source, study_dir)["reward_scale"] if is_finished(source, study_dir) else None
        grid.pending[task.remote(spec, list(extra_params), scale, models)] = spec


def _record(ray: Any, grid: _Grid, spec: RunSpec, ref: Any, study_dir: Path) -> None:
    """Write a finished task's run into the study and print its line."""
    try:
        result = ray.get(ref)
    except ray.exceptions.RayError as error:  # killed more often than RETRIES
        print(f"FAILED {spec.label}: {str(error).strip().splitlines()[-1]}", flush=True)
        grid.failed.append(spec)
        return
    _write_run(spec, study_dir, result)
    if "error" in result:
        log = spec.folder(study_dir) / "train.log"
        print(f"FAILED {spec.label}: {result['error']}" + (f"; see {log}" if log.is_file() else ""), flush=True)
        grid.failed.append(spec)
        return
    wall = result["info"]["wall_s"]
    grid.walls.setdefault(spec.variant, []).append(wall)
    print(
        f"[{grid.done()}/{grid.total}] {spec.label}: final reward {result['final']:.1f} in {_duration(wall)}"
        f" on {result['info']['host']}; {grid.running()} running, {grid.left()} left,"
        f" {grid.estimate()}",
        flush=True,
    )


def _prepare(specs: Sequence[RunSpec], study_dir: Path, extra_params: Sequence[str]) -> list[RunSpec]:
    """The runs left to train. A finished run trained with other settings is refused (``ValueError``); the
    folder of a run stopped half-way is deleted."""
    todo = [spec for spec in specs if not is_finished(spec, study_dir)]
    for spec in specs:
        if spec not in todo:
            note = check_same_settings(spec, study_dir, extra_params)
            if note:
                print(note, flush=True)
    for spec in todo:
        if spec.folder(study_dir).exists():
            print(f"redoing {spec.label}: its folder has no run.json (stopped half-way)", flush=True)
            shutil.rmtree(spec.folder(study_dir))
    finished = len(specs) - len(todo)
    print(f"study {study_dir}: {len(specs)} runs, {finished} already finished, {len(todo)} to train", flush=True)
    return todo


def _train_on_ray(ray: Any, grid: _Grid, study_dir: Path, extra_params: Sequence[str], models: bool) -> None:
    """Train the grid's queue on Ray, one run per CPU, and write each run as it finishes. SIGTERM, like SIGINT,
    stops the driver with a ``KeyboardInterrupt``; the runs started are then cancelled, and nothing of them is
    written."""
    received: list[int] = []

    def stop(signum: int, frame: object) -> None:
        received.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        task = ray.remote(_train).options(num_cpus=1, max_retries=RETRIES, retry_exceptions=[RunKilled])
        _start_ready(task, grid, study_dir, extra_params, models)
        while grid.pending:
            (ref,), _ = ray.wait(list(grid.pending), num_returns=1)
            _record(ray, grid, grid.pending.pop(ref), ref, study_dir)
            _start_ready(task, grid, study_dir, extra_params, models)
    except KeyboardInterrupt:
        # Ray turns an interrupt inside its calls into a bare KeyboardInterrupt: the reason is said here
        by = f" by signal {received[0]}" if received else ""
        raise KeyboardInterrupt(f"stopped{by}; unfinished runs will be redone next time") from None
    finally:
        signal.signal(signal.SIGTERM, previous)
        for ref in grid.pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)


def run_study(
    specs: Sequence[RunSpec],
    study_dir: str | os.PathLike,
    workers: int | None = None,
    extra_params: Sequence[str] = (),
    address: str | None = None,
    models: bool = False,
) -> list[RunSpec]:
    """Train on Ray every spec that has no ``run.json`` yet; return the runs that failed.

    ``address`` ``None`` starts a local Ray with ``workers`` CPUs (default: the CPU count); otherwise it joins
    that cluster. ``models``: also bring back rl-zoo3's models. Half-finished folders are deleted first.
    On SIGINT/SIGTERM the runs in progress are cancelled and nothing of them is written."""
    study_dir = Path(study_dir).resolve()
    with StudyLock(study_dir):
        todo = _prepare(specs, study_dir, extra_params)
        if not todo:
            return []
        ray, started = _connect(address, workers or os.cpu_count() or 1)
        try:
            cpus = max(int(ray.cluster_resources().get("CPU", 1)), 1)
            grid = _Grid(len(specs), cpus, queue=list(todo), pending={}, failed=[], walls={})
            where = f"the Ray cluster at {address}" if address else "a local Ray"
            print(f"training {len(todo)} runs on {where} of {grid.cpus} CPUs, one run per CPU", flush=True)
            _train_on_ray(ray, grid, study_dir, extra_params, models)
        finally:
            if started:
                ray.shutdown()
    return grid.failed


def missing(specs: Sequence[RunSpec], study_dir: str | os.PathLike) -> list[RunSpec]:
    return [spec for spec in specs if not is_finished(spec, Path(study_dir))]


def parse_seeds(text: Sequence[str]) -> list[int]:
    """Seeds from ``0-4`` or ``0 1 2`` (or both); an empty or reversed range is refused, and so is a negative
    seed, which rl-zoo3 would replace by a random one."""
    seeds: list[int] = []
    for part in text:
        found = re.fullmatch(r"(\d+)(?:-(\d+))?", part.strip())
        if found is None:
            raise ValueError(f"--seeds takes seeds (integers from 0) and ranges such as 0-4, got {part!r}.")
        low = int(found[1])
        high = low if found[2] is None else int(found[2])
        if high < low:
            raise ValueError(f"--seeds {part} is an empty range: put the lower seed first, as in {high}-{low}.")
        seeds += range(low, high + 1)
    if not seeds:
        raise ValueError("--seeds names no seed: give some, such as 0-4 or 0 1 2.")
    return seeds
