"""Packaging: one version, and the wheel as a user gets it (built, installed non-editable into a fresh venv).

The first slow test is the whole path of ``pip install sb3-ersac[zoo]``: ``python -m build --wheel``, a new venv
without the system's site-packages, ``torch==2.13.0`` first (a bare ``torch`` would pull a CUDA build), then
the wheel; then the literal ``python -m rl_zoo3.train --algo ersac`` and ``python -m rl_zoo3.enjoy`` from a
folder outside the checkout, so that nothing is imported from the source tree. A quicker one takes the same
path with the wheel unpacked as a site directory of the test's own interpreter, in front of the checkout. The
editable and the regular build run with every warning an error: ``pip install -e .`` prints none.
"""

import importlib.metadata
import os
import shutil
import subprocess
import sys
import venv
import zipfile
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
    run([sys.executable, "-m", "build", "--wheel", "--outdir", dist, copy_sources(tmp_path / "source")], tmp_path)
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


# what the sdist carries: the tree a build starts from
SOURCES = ["sb3_ersac", "hyperparams", "pyproject.toml", "setup.py", "MANIFEST.in", "LICENSE", "README.md"]
SOURCES += ["_sb3_ersac_zoo_hook.py", "sb3_ersac_zoo.pth"]


def copy_sources(destination: Path) -> Path:
    """The checkout's build inputs copied to ``destination`` (links kept as links), so that a build leaves no
    ``build/`` or ``*.egg-info`` in the checkout."""
    destination.mkdir(parents=True)
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, destination / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(ROOT / name, destination / name)
    return destination


@pytest.mark.slow
def test_the_wheel_carries_the_top_level_configs_and_rl_zoo3_reads_them_from_it(tmp_path):
    """The YAMLs are edited in the top-level ``hyperparams/``; the non-editable wheel holds copies at
    ``sb3_ersac/hyperparams/``, and the literal ``python -m rl_zoo3.train --algo ersac`` reads them there."""
    dist = tmp_path / "dist"
    source = copy_sources(tmp_path / "source")
    run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", dist, source], tmp_path, timeout=600)
    (wheel,) = dist.glob("sb3_ersac-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        configs = [name for name in archive.namelist() if name.startswith("sb3_ersac/hyperparams/")]
        packaged = {Path(name).name: archive.read(name) for name in configs}
        archive.extractall(tmp_path / "site")
    assert packaged == {path.name: path.read_bytes() for path in (ROOT / "hyperparams").glob("*.yml")}

    # `-S` and then the wheel's folder as the first site directory: its sb3_ersac_zoo.pth installs the hook and
    # its sb3_ersac is the one imported; this interpreter's site-packages (torch, rl-zoo3) come after it.
    site_packages = [path for path in sys.path if path.endswith("site-packages")]
    start = "import runpy, site, sys\n"
    start += "".join(f"site.addsitedir({str(path)!r})\n" for path in [tmp_path / "site", *site_packages])
    start += "import sb3_ersac; print('package:', sb3_ersac.__file__)\n"
    start += "sys.argv = ['train', *sys.argv[1:]]; runpy.run_module('rl_zoo3.train', run_name='__main__')"
    child_env = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "SB3_ERSAC_NO_ZOO_HOOK")}
    child_env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    work = tmp_path / "work"  # not the checkout
    work.mkdir()
    train = ["--algo", "ersac", "--env", "Pendulum-v1", "-n", "300", "--seed", "0", "--num-threads", "1"]
    train += ["-params", "learning_starts:100", "buffer_size:1000"]
    trained = run([sys.executable, "-S", "-c", start, *train], work, child_env, timeout=600)
    assert f"package: {tmp_path / 'site' / 'sb3_ersac' / '__init__.py'}" in trained.stdout
    assert f"Loading hyperparameters from: {tmp_path / 'site' / 'sb3_ersac' / 'hyperparams' / 'ersac.yml'}" in trained.stdout
    assert (work / "logs" / "ersac" / "Pendulum-v1_1" / "Pendulum-v1.zip").is_file()


@pytest.mark.parametrize("hook", ["build_editable", "build_wheel"])
def test_the_build_emits_no_warning(tmp_path, hook):
    """setuptools reports a layout it has to guess (the editable finder's "folders in your working directory
    with the same name as your package"), deprecated settings and missing files as warnings, which pip prints
    as BuildBackendWarning; ``-W error`` turns each into a failed build."""
    source = copy_sources(tmp_path / "source")
    child_env = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "PYTHONDONTWRITEBYTECODE")}
    built = run(
        [sys.executable, "-W", "error", "-c", f"from setuptools import build_meta; build_meta.{hook}({str(tmp_path)!r})"],
        source,
        child_env,
        timeout=600,
    )
    assert "warning" not in (built.stdout + built.stderr).lower()
