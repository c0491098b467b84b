"""A resumable grid of rl-zoo3 training runs: every missing (variant, env, seed), a few at a time.

Each run is the literal ``python -m rl_zoo3.train`` command (:func:`train_command`) with sb3-ersac's packaged
config of its algorithm, written to its own folder::

    <study>/runs/<variant>/<env>/seed<k>/
        train.log                           the run's stdout and stderr
        progress.csv                        SB3's logger (CSVLogCallback), incl. the Q-bias rows
        <algo>/<env>_1/evaluations.npz      rl-zoo3's EvalCallback
        run.json                            written last, atomically: the run counts only once it exists

A folder without ``run.json`` is a run that was stopped half-way: it is deleted and trained again, never
counted. Variants are the algorithms of :data:`ALGORITHMS` (ERSAC, SAC, TD3, DDPG, EMAC, and ER-TD3, TQC,
ER-TQC, CrossQ, ER-CrossQ beside their bases) plus two kinds of derived runs:

* ``sac-rscale``: stock SAC whose rewards are multiplied by the mean reward scale ``|r^e| / |r|`` that the
  ERSAC run of the same env and seed saw (the control for "retrieval helps" against "a larger reward helps");
  it waits for that ERSAC run.
* ``ersac-eta<value>``: ERSAC with ``eta`` overridden (the ablation).
"""

from __future__ import annotations

import ctypes
import datetime
import importlib.metadata
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import yaml

from sb3_ersac.common.callbacks import read_csv_log
from sb3_ersac.study.report import find_runs, recorded_eval_envs
from sb3_ersac.zoo import hyperparams_path

ALGORITHMS = ("ersac", "sac", "td3", "ddpg", "emac", "ertd3", "tqc", "ertqc", "crossq", "ercrossq")
# The algorithms with ERSAC's episodic expansion: they log <algo>/reward_scale and read eta from <algo>.yml.
EXPANDED = ("ersac", "ertd3", "ertqc", "ercrossq")

CODE_ROOT = Path(__file__).resolve().parents[2]  # the folder that holds the sb3_ersac package
CONTROL = "sac-rscale"
ETA_PREFIX = "ersac-eta"


def parse_variant(variant: str) -> tuple[str, float | None]:
    """``(rl-zoo3 algo, eta override)`` of a variant name; raise a one-sentence error for unknown names."""
    if variant in ALGORITHMS:
        return variant, None
    if variant == CONTROL:
        return "sac", None
    if variant.startswith(ETA_PREFIX):
        try:
            eta = float(variant[len(ETA_PREFIX) :])
        except ValueError:
            eta = -1.0
        if eta >= 0:
            return "ersac", eta
    raise ValueError(
        f"Unknown variant {variant!r}: use one of {', '.join(ALGORITHMS)}, {CONTROL}, or {ETA_PREFIX}<value>"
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


def _control_scale(spec: RunSpec, study_dir: Path) -> float | None:
    """The reward scale a control run multiplies rewards by: its ERSAC run's mean; ``None`` for other runs."""
    source = spec.source()
    if source is None:
        return None
    scale = read_run_info(source, study_dir)["reward_scale"]
    if scale is None:
        raise RuntimeError(f"{source.label} logged no reward scale, so {spec.label} cannot be set up.")
    return scale


def train_command(spec: RunSpec, study_dir: Path, extra_params: Sequence[str], control_scale: float | None) -> list[str]:
    """``python -m rl_zoo3.train`` for one run: sb3-ersac's packaged ``<algo>.yml`` (also for sac/td3/ddpg: the
    shared settings of a fair comparison), one torch thread, the run's folder, and through ``-params`` the
    study's callbacks, the ablation's eta and the control's reward scale."""
    folder = spec.folder(study_dir)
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
    if control_scale is not None:
        wrapper = {"sb3_ersac.study.wrappers.ScaleReward": {"scale": control_scale}}
        params.append(f"env_wrapper:{wrapper!r}")
    params += list(extra_params)
    command = [sys.executable, "-m", "rl_zoo3.train", "--algo", spec.algo, "--env", spec.env, "--seed", str(spec.seed)]
    command += ["--eval-freq", str(spec.eval_freq), "--eval-episodes", str(spec.eval_episodes)]
    command += ["--n-eval-envs", str(spec.eval_envs), "-f", str(folder)]
    command += ["--conf-file", str(hyperparams_path(spec.algo)), "--num-threads", "1", "-n", str(spec.n_timesteps)]
    return [*command, "-params", *params]


def _write_run_info(
    spec: RunSpec, study_dir: Path, command: list[str], code: dict, wall_s: float, control_scale: float | None
) -> dict:
    folder = spec.folder(study_dir)
    evaluations = find_runs(folder, spec.algo, spec.env, finished_only=True)
    if not evaluations:
        raise RuntimeError(f"{spec.label} exited cleanly but left no final model and evaluations in {folder}.")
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
        "reward_scale": mean_reward_scale(folder / "progress.csv", spec.algo) if spec.algo in EXPANDED else None,
        "control_scale": control_scale,
        "best_mean_reward": evaluations[-1].best_mean_reward,
        "wall_s": round(wall_s, 1),
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.platform()}",
        "versions": _versions(),
        "code": code,
        "command": command,
    }
    temporary = folder / "run.json.tmp"
    temporary.write_text(json.dumps(info, indent=2) + "\n")
    os.replace(temporary, folder / "run.json")
    return info


def _code_version() -> dict[str, str | bool | None]:
    """Where the children's sb3_ersac lives, its git commit and whether its code differs from it."""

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
    """What a result depends on, as installed where the runner runs (its children use the same interpreter)."""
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


class _Lock:
    """One runner per study folder: two would train the same runs into the same folders."""

    def __init__(self, study_dir: Path):
        self.path = study_dir / "runner.pid"

    def __enter__(self) -> _Lock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_file():
            pid = int(self.path.read_text().strip() or 0)
            if pid and pid != os.getpid() and _alive(pid):
                raise RuntimeError(
                    f"Another runner (pid {pid}) is working on {self.path.parent}; stop it first, use another --study-dir,"
                    " or delete runner.pid if no runner is running."
                )
        self.path.write_text(str(os.getpid()))
        return self

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)


def _die_with_parent() -> None:
    """Linux: a child gets SIGTERM when the runner dies, even by SIGKILL. An orphan would go on writing into
    the folder that the next runner deletes and trains again."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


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


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass
class _Child:
    """A training run in progress: its process, and what its ``run.json`` will record."""

    process: subprocess.Popen
    started: float
    command: list[str]
    code: dict[str, str | bool | None]  # the code as the child imports it (_code_version at its start)
    control_scale: float | None


class _Scheduler:
    """The state of one :func:`run_study` call: what is left, what runs, what failed, what runs cost so far."""

    def __init__(self, specs: Sequence[RunSpec], study_dir: Path, workers: int, extra_params: Sequence[str]):
        self.study_dir = study_dir
        self.workers = workers
        self.extra_params = extra_params
        self.environment = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        self.total = len(specs)
        self.todo = [spec for spec in specs if not is_finished(spec, study_dir)]
        self.running: dict[RunSpec, _Child] = {}
        self.failed: list[RunSpec] = []
        self.walls: dict[str, list[float]] = {}

    def drop_orphans(self) -> None:
        """A control run whose ERSAC run failed cannot start: it fails too."""
        for spec in list(self.todo):
            source = spec.source()
            if source is not None and source in self.failed:
                print(f"cannot start {spec.label}: {source.label} failed", flush=True)
                self.todo.remove(spec)
                self.failed.append(spec)

    def ready(self) -> list[RunSpec]:
        """The runs to start now: not waiting for their ERSAC run, as many as there are free workers."""

        def blocked(spec: RunSpec) -> bool:
            source = spec.source()
            return source is not None and not is_finished(source, self.study_dir)

        return [spec for spec in self.todo if not blocked(spec)][: max(self.workers - len(self.running), 0)]

    def start(self, spec: RunSpec) -> None:
        """Start ``spec`` in a fresh folder (a half-finished one is deleted); a run that cannot be set up fails."""
        self.todo.remove(spec)
        folder = spec.folder(self.study_dir)
        if folder.exists():
            print(f"redoing {spec.label}: its folder has no run.json (stopped half-way)", flush=True)
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        try:
            control_scale = _control_scale(spec, self.study_dir)
            command = train_command(spec, self.study_dir, self.extra_params, control_scale)
        except RuntimeError as error:
            print(f"cannot start {spec.label}: {error}", flush=True)
            self.failed.append(spec)
            return
        log = open(folder / "train.log", "w")
        # `python -m` puts the working directory first on sys.path: run from the code root, so
        # every child trains with the sb3_ersac this runner imported (and run.json names it).
        process = subprocess.Popen(
            command,
            env=self.environment,
            cwd=CODE_ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent,
        )
        log.close()
        # the code as the child imports it, not as it may be by the time the run ends
        self.running[spec] = _Child(process, time.time(), command, _code_version(), control_scale)
        print(f"started {spec.label} ({spec.n_timesteps} steps)", flush=True)

    def collect(self) -> None:
        """Record every child that has exited: ``run.json`` for a clean exit, a failure otherwise."""
        for spec, child in list(self.running.items()):
            if child.process.poll() is None:
                continue
            del self.running[spec]
            wall = time.time() - child.started
            if child.process.returncode != 0:
                log = spec.folder(self.study_dir) / "train.log"
                print(f"FAILED {spec.label} (exit {child.process.returncode}); see {log}", flush=True)
                self.failed.append(spec)
                continue
            try:
                info = _write_run_info(spec, self.study_dir, child.command, child.code, wall, child.control_scale)
            except RuntimeError as error:
                print(f"FAILED {spec.label}: {error}", flush=True)
                self.failed.append(spec)
                continue
            self.walls.setdefault(spec.variant, []).append(wall)
            done = self.total - len(self.todo) - len(self.running) - len(self.failed)
            print(
                f"[{done}/{self.total}] finished {spec.label} in {_duration(wall)}: best mean eval reward "
                f"{info['best_mean_reward']:.1f}; {_estimate(self.todo, self.running, self.walls, self.workers)}",
                flush=True,
            )

    def stop(self) -> None:
        """Terminate the running children and wait for them; their folders stay unfinished."""
        for child in self.running.values():
            child.process.terminate()
        for child in self.running.values():
            child.process.wait()


def run_study(
    specs: Sequence[RunSpec],
    study_dir: str | os.PathLike,
    workers: int | None = None,
    extra_params: Sequence[str] = (),
    poll_s: float = 2.0,
) -> list[RunSpec]:
    """Train every spec that has no ``run.json`` yet, ``workers`` at a time; return the runs that failed.

    Half-finished folders are deleted first. On SIGINT/SIGTERM the running children are stopped and their
    folders left unfinished, to be redone by the next call."""
    # Absolute, because the children run from the code root (below).
    study_dir = Path(study_dir).resolve()
    workers = workers or os.cpu_count() or 1
    with _Lock(study_dir):
        scheduler = _Scheduler(specs, study_dir, workers, extra_params)
        for spec in specs:
            if spec not in scheduler.todo:
                note = check_same_settings(spec, study_dir, extra_params)
                if note:
                    print(note, flush=True)
        print(
            f"study {study_dir}: {len(specs)} runs, {len(specs) - len(scheduler.todo)} already finished, "
            f"{len(scheduler.todo)} to train, {workers} workers",
            flush=True,
        )

        def stop(signum, frame):
            scheduler.stop()
            raise KeyboardInterrupt(f"stopped by signal {signum}; unfinished runs will be redone next time")

        previous = signal.signal(signal.SIGTERM, stop)
        try:
            while scheduler.todo or scheduler.running:
                scheduler.drop_orphans()
                for spec in scheduler.ready():
                    scheduler.start(spec)
                scheduler.collect()
                if scheduler.running:
                    time.sleep(poll_s)
        finally:
            signal.signal(signal.SIGTERM, previous)
            for child in scheduler.running.values():
                child.process.terminate()
                child.process.wait()
    return scheduler.failed


def _estimate(todo: Sequence[RunSpec], running: dict[RunSpec, _Child], walls: dict[str, list[float]], workers: int) -> str:
    """Time left: each remaining run costs the mean wall time of its variant so far (of all runs if new)."""
    every = [wall for values in walls.values() for wall in values]
    if not every:
        return "time left unknown"
    mean_all = sum(every) / len(every)

    def cost(spec: RunSpec) -> float:
        values = walls.get(spec.variant)
        return sum(values) / len(values) if values else mean_all

    left = sum(cost(spec) for spec in todo) + sum(cost(spec) / 2 for spec in running)
    return f"about {_duration(left / workers)} left for {len(todo) + len(running)} runs"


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
