"""The one build step that pyproject.toml cannot express: installing ``sb3_ersac_zoo.pth``.

All metadata, the package data and the version live in pyproject.toml. The rl-zoo3 configs are edited in the
top-level ``hyperparams/``, as in rl-zoo3's repository; ``sb3_ersac/hyperparams`` is a symbolic link to it, so a
checkout, an editable install and the wheel (which holds copies of the files) all find them at
``sb3_ersac/hyperparams/<algo>.yml``.
This file stays for one reason. rl-zoo3 has no plugin mechanism, so the literal ``python -m rl_zoo3.train
--algo ersac`` works only if ``sb3_ersac_zoo.pth`` sits at the root of site-packages: one line that runs
``_sb3_ersac_zoo_hook.install()`` (stdlib only) at interpreter start-up. setuptools' pyproject
configuration can place files only inside packages (``package-data``) or relative to the installation
prefix (``data-files``, whose site-packages path differs between Python versions and platforms), so a
file at the wheel's root needs this ``build_py``:

- regular install (wheel): the .pth is copied to the root of ``build_lib``, which becomes the wheel's root;
- editable install (``pip install -e .``, setuptools >= 64): setuptools builds the editable wheel from
  ``install_lib`` (the unpacked wheel) and discards ``build_lib``, so the .pth is written there.

Either way the .pth is listed in the wheel's RECORD, so ``pip uninstall`` removes it.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

PTH_FILE = Path(__file__).resolve().parent / "sb3_ersac_zoo.pth"


class BuildPyWithZooHook(build_py):
    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            self.copy_file(str(PTH_FILE), str(Path(self.get_finalized_command("install").install_lib, PTH_FILE.name)))
        else:
            self.copy_file(str(PTH_FILE), str(Path(self.build_lib, PTH_FILE.name)))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if not getattr(self, "editable_mode", False):
            outputs.append(str(Path(self.build_lib, PTH_FILE.name)))
        return outputs


setup(cmdclass={"build_py": BuildPyWithZooHook})
