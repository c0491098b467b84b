"""The study's driver on a real Ray cluster started here (`ray start --head` on 127.0.0.1, 2 CPUs): a tiny grid
(Pendulum-v1, 300 steps), a worker killed mid-run, a driver killed and restarted, a second driver refused."""

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray")
pytest.importorskip("rl_zoo3")

from sb3_ersac.study.runner import LOCK_NAME, plan

# the cheapest runs that still log a reward scale (at each evaluation) for the control; no Q-bias measurement
TINY = ["-n", "300", "--eval-freq", "150", "--eval-episodes", "1", "--bias-freq", "1000"]
PARAMS = ["--params", "learning_starts:100", "buffer_size:2000"]
CHILD_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to find the runs' processes")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    """A one-node Ray cluster of 2 CPUs, in its own temp folder (other Rays on this machine are not touched);
    `--block` keeps `ray start` in the foreground, and stopping it stops the processes it started."""
    ray_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths live under it
    port = _free_port()
    command = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--port", str(port)]
    command += ["--node-ip-address", "127.0.0.1", "--num-cpus", "2", "--include-dashboard", "false"]
    command += ["--disable-usage-stats", "--temp-dir", ray_dir, "--block"]
    head = subprocess.Popen(command, env=CHILD_ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in head.stdout:
        lines.append(line)
        if "Ray runtime started" in line:
            break
    else:
        pytest.fail("ray start failed:\n" + "".join(lines))
    try:
        yield f"127.0.0.1:{port}", ray_dir
    finally:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait()


def _driver(study: Path, address: str, algos: list[str], seeds: str) -> list[str]:
    command = [sys.executable, "-m", "sb3_ersac.study", "run", "--algos", *algos, "--envs", "Pendulum-v1"]
    return command + ["--seeds", seeds, *TINY, "--study-dir", str(study), "--address", address, *PARAMS]


def _processes() -> dict[int, tuple[int, list[str]]]:
    """pid -> (parent pid, command line) of every process this user can read."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().decode(errors="replace").split("\0")
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        found[int(entry)] = (int(stat[stat.rindex(")") + 2 :].split()[1]), argv)
    return found


def _training_runs(ray_dir: str) -> list[tuple[int, int, list[str]]]:
    """(rl-zoo3 pid, Ray worker pid, rl-zoo3 command) of the runs training on this cluster: an rl-zoo3
    process whose parent is a Ray worker of a raylet that runs in ``ray_dir``."""
    processes = _processes()
    runs = []
    for pid, (worker, argv) in processes.items():
        if "rl_zoo3.train" not in argv or worker not in processes:
            continue
        raylet = processes.get(processes[worker][0])
        if raylet is not None and any(ray_dir in part for part in raylet[1]):
            runs.append((pid, worker, argv))
    return runs


def _wait_for(condition, timeout: float, what: str, process: subprocess.Popen | None = None):
    deadline = time.time() + timeout
    while True:
        value = condition()
        if value:
            return value
        if process is not None and process.poll() is not None:
            pytest.fail(f"the driver exited ({process.returncode}) before {what}:\n{process.stdout.read()}")
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def _finished_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("[") and ": final reward " in line]


@pytest.mark.slow
def test_a_grid_on_a_cluster_survives_a_killed_worker(cluster, tmp_path):
    """ERSAC and its reward-scale control, 2 seeds: the control's task waits on its ERSAC task's result. A Ray
    worker is killed with SIGKILL while its run trains; Ray trains that run again from scratch, once."""
    address, ray_dir = cluster
    driver = subprocess.Popen(
        _driver(tmp_path, address, ["ersac", "sac-rscale"], "0-1"),
        env=CHILD_ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )

    def started_training():
        for pid, worker, argv in _training_runs(ray_dir):
            if (Path(argv[argv.index("-f") + 1]) / argv[argv.index("--algo") + 1]).is_dir():  # rl-zoo3 is writing
                return pid, worker, argv
        return None

    child, worker, argv = _wait_for(started_training, 300, "a run to start training", driver)
    os.kill(worker, signal.SIGKILL)
    scratch = Path(argv[argv.index("-f") + 1])
    output = driver.communicate(timeout=600)[0]
    assert driver.returncode == 0, output
    assert child not in _processes(), "the rl-zoo3 child outlived its killed worker"
    assert not scratch.exists(), "the killed attempt's scratch folder was left behind"

    specs = plan(["ersac", "sac-rscale"], ["Pendulum-v1"], [0, 1])
    lines = _finished_lines(output)
    assert len(lines) == 4 and sorted(line.split("] ")[1].split(":")[0] for line in lines) == sorted(s.label for s in specs)
    assert lines[-1].startswith("[4/4] ") and "0 running, 0 left" in lines[-1], output
    infos = {(s.variant, s.seed): json.loads((s.folder(tmp_path) / "run.json").read_text()) for s in specs}
    for seed in (0, 1):
        # the dependency carried the ERSAC run's own reward scale, retried run or not
        assert infos["sac-rscale", seed]["control_scale"] == infos["ersac", seed]["reward_scale"] > 1.0
    for spec in specs:
        folder = spec.folder(tmp_path)
        # one training from scratch: rl-zoo3's banner once, every evaluation once
        assert (folder / "train.log").read_text().count(f"Seed: {spec.seed}") == 1
        with np.load(folder / spec.algo / "Pendulum-v1_1" / "evaluations.npz") as data:
            assert list(data["timesteps"]) == [150, 300]
            assert infos[spec.variant, spec.seed]["best_mean_reward"] == pytest.approx(data["results"].mean(axis=1).max())
    files = [path.name for path in tmp_path.rglob("*") if path.is_file()]
    assert not [name for name in files if name.endswith(".tmp")], files
    assert not [name for name in files if name.endswith(".zip")], "models came back though --models was not given"
    assert not (tmp_path / LOCK_NAME).exists()


@pytest.mark.slow
def test_a_killed_driver_resumes_and_a_second_driver_is_refused(cluster, tmp_path):
    address, _ = cluster
    command = _driver(tmp_path, address, ["sac", "td3"], "0-1")
    first = subprocess.Popen(command, env=CHILD_ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait_for(lambda: (tmp_path / LOCK_NAME).is_file(), 60, "the driver's lock", first)

    second = subprocess.run(command, env=CHILD_ENV, capture_output=True, text=True, timeout=120)
    assert second.returncode == 2, second.stdout + second.stderr
    refusal = second.stderr.strip()
    assert refusal.count("\n") == 0 and refusal.endswith(".") and refusal.count(". ") == 0, refusal
    assert f"Another driver (pid {first.pid} on this host" in refusal and str(tmp_path) in refusal

    specs = plan(["sac", "td3"], ["Pendulum-v1"], [0, 1])
    records = [spec.folder(tmp_path) / "run.json" for spec in specs]
    _wait_for(lambda: any(record.is_file() for record in records), 400, "a first finished run", first)
    first.kill()
    first.wait()
    finished = {record: record.stat().st_mtime_ns for record in records if record.is_file()}
    assert 0 < len(finished) < 4, "the driver finished the grid before it could be killed"
    # a driver killed while it wrote a run: its files, no run.json
    half = next(spec for spec, record in zip(specs, records) if record not in finished)
    half.folder(tmp_path).mkdir(parents=True)
    (half.folder(tmp_path) / "progress.csv.tmp").write_text("time/total_timesteps\n")

    again = subprocess.run(command, env=CHILD_ENV, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"taking over {tmp_path / LOCK_NAME}: its driver, pid {first.pid} on this host, no longer runs" in again.stdout
    assert f"{len(finished)} already finished, {4 - len(finished)} to train" in again.stdout
    assert f"redoing {half.label}" in again.stdout
    trained = sorted(line.split("] ")[1].split(":")[0] for line in _finished_lines(again.stdout))
    assert trained == sorted(spec.label for spec, record in zip(specs, records) if record not in finished)
    assert {record: record.stat().st_mtime_ns for record in finished} == finished  # not trained again
    assert all(record.is_file() for record in records)
    assert not list(tmp_path.rglob("*.tmp")) and not (tmp_path / LOCK_NAME).exists()


def test_a_stopped_driver_cancels_its_runs_and_writes_none(cluster, tmp_path):
    address, ray_dir = cluster
    command = _driver(tmp_path, address, ["sac"], "0")
    command[command.index("300")] = "5000"
    driver = subprocess.Popen(command, env=CHILD_ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    (child, _, _), *_ = _wait_for(lambda: _training_runs(ray_dir), 300, "the run to start", driver)
    driver.send_signal(signal.SIGTERM)
    output = driver.communicate(timeout=60)[0]
    assert driver.returncode == 130 and "stopped by signal 15; unfinished runs will be redone next time" in output, output
    _wait_for(lambda: child not in _processes(), 30, "the cancelled run's rl-zoo3 process to end")
    assert not (tmp_path / "runs").exists() and not (tmp_path / LOCK_NAME).exists()
