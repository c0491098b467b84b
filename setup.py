"""Build hooks that pyproject.toml cannot express; all metadata is in pyproject.toml.

rl-zoo3 has no plugin mechanism, so ``--algo ersac`` needs ``sb3_ersac_zoo.pth`` in site-packages: one
line that runs ``_sb3_ersac_zoo_hook.install()`` (stdlib only) at start-up. This ``build_py`` ships it:

- regular install (wheel): the .pth goes to the root of ``build_lib``, which becomes the wheel's root,
  and the YAMLs of the top-level ``hyperparams/`` become package data ``sb3_ersac/hyperparams/*.yml``;
- editable install (``pip install -e .``, setuptools >= 64): setuptools builds the editable wheel from
  ``install_lib`` (the unpacked wheel) and discards ``build_lib``, so the .pth is written there; the
  YAMLs are read from the checkout's ``hyperparams/`` (see ``sb3_ersac.zoo.hyperparams_dir``).

Either way the .pth is listed in the wheel's RECORD, so ``pip uninstall`` removes it.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
PTH_FILE = ROOT / "sb3_ersac_zoo.pth"
HYPERPARAMS = ROOT / "hyperparams"


class BuildPyWithZooHook(build_py):
    def _yaml_files(self) -> list[Path]:
        return sorted(HYPERPARAMS.glob("*.yml"))

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            self.copy_file(str(PTH_FILE), str(Path(self.get_finalized_command("install").install_lib, PTH_FILE.name)))
            return
        self.copy_file(str(PTH_FILE), str(Path(self.build_lib, PTH_FILE.name)))
        target = Path(self.build_lib, "sb3_ersac", "hyperparams")
        self.mkpath(str(target))
        for source in self._yaml_files():
            self.copy_file(str(source), str(target / source.name))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if not getattr(self, "editable_mode", False):
            outputs.append(str(Path(self.build_lib, PTH_FILE.name)))
            outputs += [str(Path(self.build_lib, "sb3_ersac", "hyperparams", path.name)) for path in self._yaml_files()]
        return outputs


setup(cmdclass={"build_py": BuildPyWithZooHook})
