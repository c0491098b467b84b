"""Packaging: one version, and the wheel as a user gets it (built, installed non-editable into a fresh venv).

The slow test is the whole path of ``pip install sb3-ersac[zoo]``: ``python -m build --wheel``, a new venv
without the system's site-packages, ``torch==2.13.0`` first (a bare ``torch`` would pull a CUDA build), then
the wheel; then the literal ``python -m rl_zoo3.train --algo ersac`` and ``python -m rl_zoo3.enjoy`` from a
folder outside the checkout, so that nothing is imported from the source tree.
"""

import importlib.metadata
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

import sb3_ersac

ROOT = Path(__file__).resolve().parents[1]
TORCH = "torch==2.13.0"


def run(args, cwd, env=None, timeout=1200) -> subprocess.CompletedProcess:
    """Run ``args``; fail with the tail of its output if it fails."""
    result = subprocess.run(list(map(str, args)), cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if result.returncode != 0:
        pytest.fail(f"{' '.join(map(str, args))} exited {result.returncode}\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}")
    return result


def test_installed_version_is_the_package_version():
    """pyproject reads the version from ``sb3_ersac.__version__`` ([tool.setuptools.dynamic]): one place."""
    assert importlib.metadata.version("sb3-ersac") == sb3_ersac.__version__


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_trains_and_enjoys_through_rl_zoo3(tmp_path):
    dist = tmp_path / "dist"
    run([sys.executable, "-m", "build", "--wheel", "--outdir", dist, ROOT], ROOT)
    (wheel,) = dist.glob("sb3_ersac-*.whl")

    environment = tmp_path / "venv"
    venv.create(environment, with_pip=True, system_site_packages=False)
    python = environment / "bin" / "python"
    child_env = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    child_env.pop("SB3_ERSAC_NO_ZOO_HOOK", None)
    child_env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    run([python, "-m", "pip", "install", "-q", TORCH], tmp_path, child_env)
    run([python, "-m", "pip", "install", "-q", f"{wheel}[zoo]"], tmp_path, child_env)

    work = tmp_path / "work"  # not the checkout: `python -m` puts the working directory first on sys.path
    work.mkdir()
    where = run([python, "-c", "import sb3_ersac, sys; print(sb3_ersac.__file__); print(sys.prefix)"], work, child_env)
    package_file, prefix = where.stdout.split()
    assert Path(package_file).is_relative_to(environment) and Path(prefix) == environment
    site_packages = Path(package_file).parents[1]
    assert (site_packages / "sb3_ersac_zoo.pth").is_file() and not list(site_packages.glob("__editable__*"))

    train = ["-m", "rl_zoo3.train", "--algo", "ersac", "--env", "Pendulum-v1", "-n", "300", "--seed", "0"]
    train += ["--num-threads", "1", "-params", "learning_starts:100", "buffer_size:1000"]
    trained = run([python, *train], work, child_env)
    assert f"Loading hyperparameters from: {site_packages / 'sb3_ersac' / 'hyperparams' / 'ersac.yml'}" in trained.stdout
    assert (work / "logs" / "ersac" / "Pendulum-v1_1" / "Pendulum-v1.zip").is_file()

    enjoy = ["-m", "rl_zoo3.enjoy", "--algo", "ersac", "--env", "Pendulum-v1", "-f", "logs", "--no-render", "-n", "200"]
    enjoyed = run([python, *enjoy, "--num-threads", "1"], work, child_env)
    assert "Mean reward:" in enjoyed.stdout
    assert "episodic memory is empty" not in enjoyed.stdout + enjoyed.stderr
